"""A session's measurements: the frames of a cycle become every joint's angles, velocities,
torsion and status, supervised sample by sample (the supervisor's per-sample checks, in the order
the frames came).

An ordinary running cycle takes the compiled steps (the protocol's decoder, then
host/feedback_cycle.py); any other cycle the Python path below, which supervises event by event
and calls the same per-sample rules (host/sample_rules.py) the compiled step runs
(tests/test_feedback_cycle.py compares the two record for record). The session reads the
results as fresh objects every cycle (q, qd, theta_m, md, torsion_rad, f_sensor, feedback_ok);
it reads, for its context, the session's period index and phase (running, stopping, ...).
"""

from __future__ import annotations

import numpy as np

from mrm_hil.control.filters import DifferentiatorVector
from mrm_hil.host import feedback_cycle, sample_rules
from mrm_hil.host.joint_state import NO_INT
from mrm_hil.host.measurement import EncoderSpec, JointTracker
from mrm_hil.host.states import RUNNING_STATES as _RUNNING
from mrm_hil.host.states import SessionState
from mrm_hil.host.supervisor import OK, Decision, Verdict, worse
from mrm_hil.io.transport import RawFrame
from mrm_hil.protocol import host as events
from mrm_hil.protocol.types import RUN_FLAGS, RUN_FLAGS_MASK, DriveFlag, DriveState

LINK_VELOCITY_CORNER_HZ = 50.0  # the link-side velocity filter (q_d)
MOTOR_VELOCITY_CORNER_HZ = 200.0  # the motor-side velocity filter (theta_m_d / gamma)
_FAULT_FLAG = int(DriveFlag.FAULT)
_BRAKE_FLAG = int(DriveFlag.BRAKE_ENGAGED)


class Measurement:
    """Every joint's measured state, one store (host/joint_state.py) shared by the compiled step
    and the Python path."""

    def __init__(self, session, supervisor, link):
        profile = session.profile
        self.s = session
        self.n = n = profile.n_joints
        self.dt_s = session.dt_s
        self.period_ns = session.period_ns
        self.supervisor = supervisor
        self.link = link
        # The measurement state of every joint (trackers, supervisor counters, velocity filters,
        # the last accepted sample): one store, shared by the compiled steady-state step and
        # the Python path (host/joint_state.py).
        self.joint_state = js = supervisor.joint_state
        self.specs = [
            EncoderSpec(j.motor_encoder_counts_per_rev, j.link_encoder_bits, j.link_encoder_zero_count, j.gear_ratio)
            for j in profile.joints
        ]
        self.trackers = [JointTracker(s, js, i, link.motor_count_bits) for i, s in enumerate(self.specs)]
        self.gammas = [j.gear_ratio for j in profile.joints]
        self.sensor_node = profile.force_sensor.node_id if profile.force_sensor.present else None
        # q and theta_m: copies of the JointState's rows, refreshed each cycle (what the
        # controller, the log and the phases read); the rows below are the store itself.
        js.q_rad[:] = profile.arm.start_pose_rad
        self.q = js.q_rad.tolist()
        self.theta_m = js.theta_m_rad.tolist()
        self.feedback_seen = js.feedback_seen
        self.status_flags = js.status_flags
        self.fault_codes = [0] * n
        self.f_sensor: tuple[float, float] | None = None
        self.f_sensor_fresh = False
        self.q_vel = DifferentiatorVector(n, LINK_VELOCITY_CORNER_HZ, self.dt_s, rows=(js.q_vel_x_prev, js.q_vel_v))
        self.m_vel = DifferentiatorVector(n, MOTOR_VELOCITY_CORNER_HZ, self.dt_s, rows=(js.m_vel_x_prev, js.m_vel_v))
        self.qd = (0.0,) * n
        self.md = (0.0,) * n
        self.md_prev, self.md_prev_k, self.md_k = self.md, 0, 0  # the motor velocity one refresh ago, and when
        self.torsion_rad = tuple([t / g - q for t, g, q in zip(self.theta_m, self.gammas, self.q)])
        self.acks: dict[tuple[int, int], events.Answered] = {}  # (joint, ticket) -> the drive's answer
        self.feedback_ok = [False] * n
        self.fresh_home = js.fresh_home
        self.last_ok_k = js.last_ok_k
        # glob[G_FRESH_T]: arrival of the last set of new samples of every joint (NO_INT: none);
        # glob[G_BLACKOUT]: the time since the set before it (a period: nothing lost), 0 if none now
        self.glob = np.array([NO_INT, 0], np.int64)
        # what the protocol's compiled decoder writes: every joint's sample, the sensor's force
        self.samples = np.zeros((n, len(events.SAMPLE_COLUMNS)), np.int64)
        self.force = np.zeros(2)
        self.feedback_constants = feedback_cycle.FeedbackConstants(profile, self.q_vel, self.m_vel, supervisor,
                                                                   self.dt_s, link.motor_count_bits)
        self.compiled_feedback = True  # False: every cycle on the Python path (tests compare the two)
        self.error_frames = 0
        self.bus_fault_reason: str | None = None  # the error-passive stop's reason (its exit code is 3)

    def warm_up(self) -> None:
        """Load the compiled steps now, not in a real-time loop (no frames, no homed joint:
        nothing changes)."""
        self.steady_step([])
        self._steady_measurement()

    def set_home(self, values: list[int]) -> None:
        """The drives confirmed SET_HOME with these motor counter values: the next sample of each
        re-bases theta_m (no plausibility step against the old count)."""
        for i, value in enumerate(values):
            self.trackers[i].set_home(value)
            self.fresh_home[i] = True

    def homed(self) -> None:
        """Homing done: the motor velocity filters start from the homed motor angles."""
        link_referred = self.motor_positions()
        self.m_vel.reset(link_referred)
        self.joint_state.vel_last_q_rad[:] = self.q
        self.joint_state.vel_last_m_rad[:] = link_referred

    def process(self, frames: list[RawFrame]) -> Decision:
        """The cycle's frames measured and supervised: the compiled step on an ordinary running
        cycle, the Python path on any other; the worst verdict of the cycle."""
        if self.compiled_feedback and self.s.phases.state in _RUNNING and self.steady_step(frames):
            return OK
        return self._process_python(frames)

    def steady_step(self, frames: list[RawFrame]) -> bool:
        """The compiled steps on an ordinary cycle: the protocol's decoder, then the host's
        measurement (host/feedback_cycle.py); False, with nothing changed, for any other (the
        Python path then handles it)."""
        fresh = self.link.steady_decode(frames, self.s.hardware.command_ns, self.samples, self.force)
        if fresh < 0 or self._steady_measurement() != feedback_cycle.DONE:
            return False
        self.feedback_ok = [True] * self.n
        self.f_sensor_fresh = fresh == 1
        if fresh == 1:
            fx, fy = self.force.tolist()
            self.f_sensor = (fx, fy)
        self.refresh()
        return True

    def _steady_measurement(self) -> int:
        c = self.feedback_constants
        js = self.joint_state
        return feedback_cycle.steady_measurement(self.samples, self.s.k, self.s.prev_k, self.period_ns, js.ints, js.floats,
                                                 self.glob, c.ints, c.floats, c.scalars)

    def motor_accel(self) -> list[float]:
        """Link-referred motor acceleration over the last refresh (rad/s^2): for the motor-side
        balance that judges an encoder before a force verdict (not on the hot path)."""
        dt = max(1, self.md_k - self.md_prev_k) * self.dt_s
        return [(a - b) / dt for a, b in zip(self.md, self.md_prev)]

    def refresh(self) -> None:
        # fresh objects every cycle, never changed after: the controller input and the log
        # take them as they are
        self.md_prev, self.md_prev_k, self.md_k = self.md, self.md_k, self.s.k
        js = self.joint_state
        self.q = q = js.q_rad.tolist()
        self.theta_m = theta_m = js.theta_m_rad.tolist()
        self.qd = tuple(js.q_vel_v.tolist())  # the filters' velocity rows (DifferentiatorVector.value)
        self.md = tuple(js.m_vel_v.tolist())
        self.torsion_rad = tuple([t / g - qi for t, g, qi in zip(theta_m, self.gammas, q)])

    @property
    def blackout_ns(self) -> int:
        return int(self.glob[feedback_cycle.G_BLACKOUT])

    def _process_python(self, frames: list[RawFrame]) -> Decision:
        worst: Decision = OK
        got = [False] * self.n  # a sample of the joint accepted this cycle
        corrupt = [False] * self.n  # the joint's measurement frame was unreadable
        self.f_sensor_fresh = False
        worst = self._absorb(frames, got, corrupt, worst)
        for i in range(self.n):
            if self.status_flags[i] & _FAULT_FLAG and self.s.phases.module_must_be_healthy():
                code = self.fault_codes[i]
                name = self.link.fault_name(code)
                worst = worse(worst, self.supervisor.module_fault(i, code, name))
        if self.s.phases.run_flags_required():
            # running or holding: every module enabled, homed, its brake released, no fault or
            # timeout; a module that leaves that state without being asked is stopped for
            for i in range(self.n):
                if got[i] and not self.status_flags[i] & _FAULT_FLAG:
                    worst = worse(worst, self.supervisor.module_state(
                        i, int(self.status_flags[i]), RUN_FLAGS, RUN_FLAGS_MASK, self.s.phases.state.value))
        for i in range(self.n):
            if got[i]:
                self.supervisor.feedback_ok(i)
            elif corrupt[i]:
                pass  # rejected for its checksum and counted there; the last value is held
            elif self.feedback_seen[i]:
                worst = worse(worst, self.supervisor.feedback_missing(i))
        self.feedback_ok = got
        # A new sample of every joint ends a blackout: the time between such samples on the arm
        # (arrival stamps; after a host stall the first answers read are old, the next ones new).
        sample_t = self.joint_state.sample_t_ns.tolist()
        glob = self.glob
        if all(self.last_ok_k[i] == self.s.k and sample_t[i] != NO_INT for i in range(self.n)):
            t = min(sample_t)
            fresh_t = int(glob[feedback_cycle.G_FRESH_T])
            glob[feedback_cycle.G_BLACKOUT] = t - fresh_t if fresh_t != NO_INT else 0
            glob[feedback_cycle.G_FRESH_T] = t
        else:
            glob[feedback_cycle.G_BLACKOUT] = 0
        self._update_velocities()
        self.refresh()
        if self.s.phases.state in (SessionState.running, SessionState.holding):
            worst = worse(worst, self.supervisor.limits(self.q, self.qd))
        elif self.s.phases.state is SessionState.stopping and self.s.phases.stop_bounds is not None:
            # the stop is supervised too: it must not move the arm faster or further than it was
            bounds = self.s.phases.stop_bounds.update(self.s.k - self.s.phases.phase_k0, self.q, self.qd)
            worst = worse(worst, self.supervisor.limits(self.q, self.qd, *bounds))
        return worst

    def _absorb(self, frames: list[RawFrame], got: list[bool], corrupt: list[bool], worst: Decision) -> Decision:
        """The protocol's events of the cycle's frames, supervised in their order (the first of two
        equally severe verdicts names the stop); got, corrupt: per joint, updated."""
        supervisor = self.supervisor
        for ev in self.link.absorb(frames, self.s.hardware.command_ns):
            kind = type(ev)
            if kind is events.Sample:
                i = ev.joint
                got[i] = True
                worst = worse(worst, self._accept_feedback(i, ev, ev.arrival_ns))
                if self.last_ok_k[i] == self.s.k:
                    self.joint_state.sample_t_ns[i] = ev.arrival_ns  # its arrival: the time of the sample
            elif kind is events.Rejected:
                supervisor.frame_rejected(ev.joint)  # stale, reordered or duplicated
            elif kind is events.Corrupt:
                corrupt[ev.joint] = corrupt[ev.joint] or ev.measurement
                worst = worse(worst, supervisor.crc_error(ev.joint))
            elif kind is events.Foreign:
                worst = worse(worst, supervisor.foreign_frame(ev.text))
            elif kind is events.Force:
                self.f_sensor = (ev.fx_n, ev.fy_n)
                self.f_sensor_fresh = True
            elif kind is events.Answered:
                self.acks[(ev.joint, ev.ticket)] = ev
            elif kind is events.BusErrorFrame:
                worst = worse(worst, self._error_frame(ev.frame))
            elif kind is events.DriveLost:
                if self.s.phases.module_must_be_healthy():  # in the stop, the drive's own consumer brakes it
                    worst = worse(worst, supervisor.drive_lost(ev.joint, ev.text))
            elif kind is events.ModuleStatus:
                i = ev.joint
                self.fault_codes[i] = ev.fault_code
                if ev.state == DriveState.FAULT and self.s.phases.module_must_be_healthy():
                    self.status_flags[i] |= _FAULT_FLAG
                elif self.s.phases.run_flags_required() and ev.state != DriveState.ENABLED:
                    worst = worse(worst, supervisor.module_state(
                        i, ev.flags, RUN_FLAGS, RUN_FLAGS_MASK, f"{self.s.phases.state.value} (the drive reports {ev.state.name})"))
        return worst

    def _error_frame(self, raw: RawFrame) -> Decision:
        """Bus-off: the bus is gone, exit 3 at once. Error-passive: a controlled stop while the bus
        still carries frames (exit 3). Warnings, protocol errors, lost arbitration: an event and a
        count; a single bit error on a real bus must not stop the arm without a ramp."""
        info = getattr(raw, "error", None)
        text = info.describe() if info is not None else f"CAN error frame (id 0x{raw.arbitration_id:X})"
        self.error_frames += 1
        if info is None or info.fatal:
            return Decision(Verdict.bus_stop, f"bus: {text}")
        state = getattr(info, "state", None)
        if state is not None and state.value == "error-passive" and self.s.phases.state not in (SessionState.stopping,):
            self.bus_fault_reason = f"bus: {text}"
            return Decision(Verdict.stop, self.bus_fault_reason)
        self.s.log_event("warning", "bus", text)
        return OK

    def _update_velocities(self) -> None:
        """Velocity filters over the time that really passed between samples, per joint
        (sample_rules.advance_velocity): a joint without a new sample holds its velocity."""
        js = self.joint_state
        q_vel, m_vel = self.q_vel, self.m_vel
        for i in range(self.n):
            t = int(js.sample_t_ns[i])
            vel_t = int(js.vel_t_ns[i])
            if t == NO_INT or t == vel_t:
                continue
            xq, xm = float(js.q_rad[i]), float(js.theta_m_rad[i]) / self.gammas[i]
            js.q_vel_x_prev[i], js.q_vel_v[i] = sample_rules.advance_velocity(
                float(js.q_vel_x_prev[i]), float(js.q_vel_v[i]), float(js.vel_last_q_rad[i]), vel_t, xq, t,
                self.period_ns, q_vel.b, q_vel.gain)
            js.m_vel_x_prev[i], js.m_vel_v[i] = sample_rules.advance_velocity(
                float(js.m_vel_x_prev[i]), float(js.m_vel_v[i]), float(js.vel_last_m_rad[i]), vel_t, xm, t,
                self.period_ns, m_vel.b, m_vel.gain)
            js.vel_t_ns[i] = t
            js.vel_last_q_rad[i], js.vel_last_m_rad[i] = xq, xm

    def _accept_feedback(self, i: int, msg, arrival_ns: int) -> Decision:
        tracker = self.trackers[i]
        js = self.joint_state
        flags = msg.flags
        self.status_flags[i] = flags
        decision = OK
        theta_m, q = tracker.peek(msg.motor_count, msg.link_count)
        q_last, theta_m_last = float(js.q_rad[i]), float(js.theta_m_rad[i])
        if self.fresh_home[i]:
            self.fresh_home[i] = False
        elif self.feedback_seen[i] and tracker.homed:
            # the bound scales with the time since the last accepted sample (lost frames, skips)
            elapsed_s = sample_rules.sample_elapsed_s(self.s.k, int(self.last_ok_k[i]), self.dt_s,
                                                      int(js.sample_t_ns[i]), arrival_ns)
            step = self.supervisor.encoder_step(i, q - q_last, (theta_m - theta_m_last) / self.gammas[i], elapsed_s)
            if step.verdict is not Verdict.ok:
                return worse(decision, step)  # implausible: keep the last value
        tracker.commit()
        js.theta_m_rad[i], js.q_rad[i] = theta_m, q
        previous_ok_k = int(self.last_ok_k[i])
        self.last_ok_k[i] = self.s.k
        self.feedback_seen[i] = True
        if tracker.homed:
            torsion = theta_m / self.gammas[i] - q
            decision = worse(decision, self.supervisor.torsion(i, torsion))
            back_to_back = previous_ok_k == self.s.k - 1 and self.s.prev_k == self.s.k - 1
            supervised = self.s.phases.state in (SessionState.running, SessionState.holding) or (
                self.s.phases.state is SessionState.stopping and self.s.phases.phase_step == 0)  # the stop's hold, brakes still open
            if supervised and not flags & _BRAKE_FLAG and back_to_back:
                decision = worse(decision, self.supervisor.torque_consistency(i, torsion, float(js.u_acting_nm[i])))
        return decision

    def motor_positions(self) -> list[float]:
        """Link-referred motor angles theta_m/gamma: what the hold law holds (see control/hold.py)."""
        return [self.theta_m[i] / self.gammas[i] for i in range(self.n)]


"""Emulated joint modules and force sensor: the module side of the protocol around the plant.

EmulatedArm is pure in the sense the core is: it never reads a clock and never touches a bus.
It is given frames with their session time and answers with frames; it is advanced to a time.
EmulatorNode (emulator/node.py) puts it on a bus, in lock-step or in real time.

Each module: BOOT -> DISABLED at power-up (brake engaged, torque off); ENABLE -> ENABLED, only
once homed and with a live host heartbeat; a torque is applied only while ENABLED with its enable
bit set. While ENABLED, a module engages its brake, turns its torque off and goes to FAULT
(category 0 with brake, independent of the host) when it gets no valid torque command for its
command timeout (fault code 1), no host heartbeat for its heartbeat timeout (HOST_LOST), when
the link turns faster than its own speed limit (OVERSPEED), or when a torque command can only
come from a second sender (FOREIGN_COMMAND: an older counter, or the last one with other data).

The frames are the profile's protocol's (its ModuleLink, mrm_hil/protocol/module.py): this file
holds the rules, the link only translates. One implementation of each: a torque command, the
state reports and the module side of a physics step run compiled (emulator/cycle.py), with or
without injected faults, which one layer applies as data between the modules and the bus
(emulator/faults.py); requests (enable, home, brakes, ...) are the Python below. The modules'
state is one store (emulator/modules.py).
"""

from __future__ import annotations

import math

import numpy as np

from mrm_hil.config import Profile
from mrm_hil.emulator import cycle
from mrm_hil.emulator.build import build_human, build_plant
from mrm_hil.emulator.faults import FaultLayer
from mrm_hil.fault_specs import FaultSpec
from mrm_hil.emulator.modules import Module, ModuleArrays
from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.module import DriveRequest, HostAlive, Reply, Setpoints
from mrm_hil.protocol.registry import load_protocol
from mrm_hil.protocol.types import DriveState as ModuleState
from mrm_hil.protocol.types import Request, RequestResult

STATUS_PERIOD_NS = 100_000_000
MODULE_SUPERVISION_TICK_NS = 1_000_000  # a drive's firmware loop checks its timeouts and limits every 1 ms
# A human time origin no session reaches (1e9 s): a waiting human (finite, so its sines stay finite)
HUMAN_WAITING_ORIGIN_S = 1e9


class EmulatedArm:
    """The emulated modules of a profile, with their plant, human and force sensor."""

    def __init__(self, profile: Profile, seed: int, faults: tuple[FaultSpec, ...] = (), human: bool | None = None):
        self.profile = profile
        self.n = profile.n_joints
        self.period_ns = profile.period_ns
        rng = np.random.default_rng([seed, 0xE1])
        human_on = profile.human.present if human is None else human
        self.human = build_human(profile, seed) if human_on else None
        self.plant = build_plant(profile, self.human)
        self._substep_ns = int(round(profile.emulator.substep_s * 1e9))
        # the modules' firmware checks its limits this often, in whole sub-steps (at 1 kHz: a period)
        self._supervision_tick_ns = max(self._substep_ns, min(self.period_ns, MODULE_SUPERVISION_TICK_NS)
                                        // self._substep_ns * self._substep_ns)
        self.t_ns = 0
        self._ma = ma = ModuleArrays(self.n)
        for i, j in enumerate(profile.joints):
            ma.node_id[i] = j.node_id
            ma.timeout_ns[i] = int(j.command_timeout_s * 1e9)
            ma.heartbeat_timeout_ns[i] = int(j.heartbeat_timeout_s * 1e9)
            ma.speed_limit_rad_s[i] = j.module_speed_limit_rad_s
            ma.silence_ns[i] = int(j.silence_damping_after_s * 1e9)
            ma.silence_damping[i] = j.silence_damping_nm_s_per_rad / (j.gear_ratio * j.gear_ratio)
            ma.limit_nm[i] = j.torque_limit_nm
            ma.counts_per_rev[i] = j.motor_encoder_counts_per_rev
            ma.link_bits[i] = j.link_encoder_bits
            ma.link_zero[i] = j.link_encoder_zero_count
            # an incremental counter powers up at an arbitrary value
            ma.counter_offset[i] = int(rng.integers(0, 1 << 32))
        self.modules = [Module(self._ma, i) for i in range(self.n)]
        # the protocol's module side: what a frame asks, and the frames the modules answer with
        self.link = load_protocol(profile.bus.protocol).module_link(profile)
        self._counter_modulus = self.link.command_counter_modulus
        # a torque command as the steady path reads it (per joint), and the compiled paths' rows
        self._setpoint_nm = np.zeros(self.n)
        self._setpoint_enable = np.zeros(self.n, np.int64)
        self._setpoint_addressed = np.zeros(self.n, np.int64)
        self._rows = np.zeros((self.n, 6), dtype=np.int64)
        self._x, self._aux = self.plant.state_arrays()
        self._tau_buffer, self._brake_buffer = self.plant.input_buffers()
        self._by_node = {m.node_id: i for i, m in enumerate(self.modules)}
        fs = profile.emulator.force_sensor  # how it measures; the hardware's description: profile.force_sensor
        self.sensor_present = profile.force_sensor.present
        self.sensor_node = profile.force_sensor.node_id
        self._sensor_rng = np.random.default_rng([seed, 0xF5])
        phase_x, phase_y = self._sensor_rng.uniform(0, 2 * math.pi, 2)
        self._fs = fs
        # cycle.ft_feedback's state: the hand force of the last delay + 1 cycles (rows used, the
        # oldest row, the next noise draw) and the bias drift
        self._sensor_history = np.zeros((fs.delay_cycles + 1, 2))
        self._sensor_ints = np.array([0, 0, 0], np.int64)
        self._noise_block = np.zeros((0, 2))
        self._sensor_bias = np.array([fs.bias_drift_n, 2 * math.pi / fs.bias_period_s, phase_x, phase_y,
                                      1.0 if fs.noise_n > 0 else 0.0])
        self._hand_force = self.plant.force_array()
        self._warm_up()
        self._faults = FaultLayer(faults)  # injected faults, applied between the modules and the bus
        self._silent_mask = np.zeros(self.n, np.int64)
        self._last_applied = [0.0] * self.n
        self.frames_in = 0
        self.frames_out = 0

    def _warm_up(self) -> None:
        """Load the compiled cycle and the integrator before any session time runs (their first
        calls cost ~10 ms from numba's cache): on copies, nothing here changes."""
        ints, floats, x, aux = self._ma.ints.copy(), self._ma.floats.copy(), self._x.copy(), self._aux.copy()
        rows = self._rows.copy()
        cycle.accept_setpoints(0, self._counter_modulus, 0, 0, self._setpoint_nm.copy(), self._setpoint_enable.copy(),
                               np.zeros(self.n, np.int64), ints, floats, x, aux, rows)
        cycle.status_due(0, STATUS_PERIOD_NS, self.link.status_counter_modulus, ints, aux, np.zeros(self.n, np.int64), rows)
        cycle.module_step(0, ints, floats, x, self._tau_buffer.copy(), self._brake_buffer.copy())
        cycle.sensor_force(0.0, np.zeros(2), self._sensor_history.copy(), self._sensor_ints.copy(), np.zeros((1, 2)),
                           self._sensor_bias.copy())
        self.link.warm_up()
        self.plant.warm_up()

    # ----------------------------------------------------------------- faults
    @property
    def faults(self) -> tuple[FaultSpec, ...]:
        return self._faults.faults

    @faults.setter
    def faults(self, faults) -> None:
        self._faults.faults = tuple(faults)

    def set_faults(self, faults: tuple[FaultSpec, ...]) -> None:
        """Replace the injected faults (a separate emulator re-times them per host session)."""
        self._faults = FaultLayer(faults)

    def reset_faults(self) -> None:
        """Forget what the faults did so far (counts used, frozen encoders, held frames)."""
        self._faults.reset()

    # -------------------------------------------------------------- protocol
    def handle(self, arbitration_id: int, data: bytes, now_ns: int) -> list[tuple[int, bytes]]:
        """Answer one received frame; returns the frames to send."""
        self.frames_in += 1
        setpoints = self.link.setpoints_into(arbitration_id, data, self._setpoint_nm, self._setpoint_enable,
                                             self._setpoint_addressed)
        if setpoints is not None:
            out = self._answer_setpoints(*setpoints, now_ns)
            self.frames_out += len(out)
            return out
        t_s = now_ns * 1e-9
        try:
            decoded = self.link.decode(arbitration_id, data)
        except ProtocolError:
            # Modules count bad frames; a module does not answer what it cannot read.
            for m in self.modules:
                m.rejected_commands += 1
            return []
        out: list[tuple[int, bytes]] = []
        faults = self._faults
        for frame in decoded if isinstance(decoded, list) else (decoded,):
            if isinstance(frame, Setpoints):  # a protocol whose setpoints_into left it to decode
                self._setpoint_addressed[:] = 0
                for i, (tau, on) in frame.torque_nm.items():
                    self._setpoint_nm[i], self._setpoint_enable[i], self._setpoint_addressed[i] = tau, on, 1
                out.extend(self._answer_setpoints(frame.counter, frame.key, now_ns))
            elif isinstance(frame, DriveRequest):
                if not (self.faults and faults.silent(frame.joint, t_s)):
                    out.extend(self._on_control(frame.joint, frame, now_ns))
            elif isinstance(frame, HostAlive):
                # Its counter is not checked: a restarted host counts from 0 again, and the heartbeat
                # only says "alive".
                for i, m in enumerate(self.modules):
                    if not (self.faults and faults.silent(i, t_s)):
                        m.last_heartbeat_ns = now_ns
            elif isinstance(frame, Reply):
                if frame.joint is None or not (self.faults and faults.silent(frame.joint, t_s)):
                    out.extend(frame.frames)
        self.frames_out += len(out)
        return out

    def _answer_setpoints(self, counter: int, key: int, now_ns: int) -> list:
        """A readable torque command (the per-joint arrays hold it), taken by the modules it
        addresses (emulator/cycle.py, compiled: the counter rules, the torques, the samples),
        answered by each, then by the force sensor; with faults, through the fault layer."""
        ma = self._ma
        faults = self._faults if self._faults.faults else None
        babbling = False
        if faults is not None:
            t_s = now_ns * 1e-9
            babbling = faults.babbling(t_s)
            faults.deaf(self._setpoint_addressed, t_s)
            faults.set_encoders(ma, self._setpoint_addressed, t_s)
        count = cycle.accept_setpoints(counter, self._counter_modulus, key, now_ns, self._setpoint_nm,
                                       self._setpoint_enable, self._setpoint_addressed, ma.ints, ma.floats, self._x,
                                       self._aux, self._rows)
        out = self.link.feedback_rows(self._rows, count, counter)
        if faults is not None:
            out = faults.answers(ma, self._rows[:count, 0].tolist(), out, t_s, babbling)
        if self.sensor_present and not babbling:
            frame = self._ft_feedback(counter)
            if frame is not None:
                out.append(frame)
        return out

    def _ft_feedback(self, counter: int) -> tuple[int, bytes] | None:
        fs = self._fs
        if fs.noise_n > 0 and self._sensor_ints[2] >= len(self._noise_block):
            # numpy's per-call overhead (~3 us) is larger than the draw: draw in blocks, same stream
            self._noise_block = self._sensor_rng.normal(0.0, fs.noise_n, (1024, 2))
            self._sensor_ints[2] = 0
        finite, fx, fy = cycle.sensor_force(self.t_ns * 1e-9, self._hand_force, self._sensor_history, self._sensor_ints,
                                            self._noise_block, self._sensor_bias)
        if not finite:
            fx, fy = self._sensor_history[self._sensor_ints[1]].tolist()
            raise ProtocolError(f"force sensor: force not finite (hand force {fx}, {fy} N with the sensor's bias and noise)")
        return self.link.force(fx, fy, counter)

    def _on_control(self, i: int, ctl: DriveRequest, now_ns: int) -> list[tuple[int, bytes]]:
        m = self.modules[i]
        result, value = RequestResult.OK, 0
        cmd = ctl.request
        # Requests per state: the module state machine of the docstring above.
        state = m.state
        if cmd == Request.PING:
            value = self.link.protocol_version
        elif cmd == Request.ENABLE:
            # only a homed module with a live host: nobody but a host that homed it may move it
            last_heartbeat = m.last_heartbeat_ns
            host_alive = last_heartbeat is not None and now_ns - last_heartbeat <= m.heartbeat_timeout_ns
            if state is ModuleState.DISABLED and m.homed and host_alive:
                m.state = ModuleState.ENABLED
                m.last_cmd_ns = now_ns  # the timeout runs from the enable
            elif state is not ModuleState.ENABLED:
                result = RequestResult.REJECTED_STATE
        elif cmd == Request.DISABLE:
            if state is ModuleState.ENABLED:
                m.brake_engaged_cmd = True  # brake first, then torque off
                m.state = ModuleState.DISABLED
                m.enable_bit, m.torque_nm = False, 0.0
            elif state is not ModuleState.DISABLED:
                result = RequestResult.REJECTED_STATE
        elif cmd == Request.FAULT_RESET:
            if state is ModuleState.FAULT:
                if self._fault_persists(m):
                    result = RequestResult.REJECTED_STATE
                else:
                    m.state, m.fault_code, m.command_timeout = ModuleState.DISABLED, 0, False
        elif cmd == Request.BRAKE_ENGAGE:
            m.brake_engaged_cmd = True
        elif cmd == Request.BRAKE_RELEASE:
            if state is ModuleState.ENABLED:
                m.brake_engaged_cmd = False
            else:
                result = RequestResult.REJECTED_STATE  # nothing would hold the arm
        elif cmd == Request.SET_HOME:
            if state is ModuleState.DISABLED:
                true_count = math.floor(float(self.plant.theta_m_rad[i]) * m.counts_per_rev / (2 * math.pi))
                m.counter_offset = (ctl.argument - true_count) % (1 << 32)
                m.homed = True
                value = ctl.argument
            else:
                result = RequestResult.REJECTED_STATE
        else:
            result = RequestResult.UNKNOWN_REQUEST
        answer = self.link.answer(i, cmd, result, value, ctl.ticket)
        return [] if answer is None else [answer]

    def _fault_persists(self, m: Module) -> bool:
        return self._faults.module_fault(self._by_node[m.node_id], self.t_ns * 1e-9) is not None

    def periodic(self, now_ns: int) -> list[tuple[int, bytes]]:
        """The state reports due at now_ns (compiled, emulator/cycle.py), and a babbling node's flood."""
        t_s = now_ns * 1e-9
        silent = self._silent_mask
        if self._faults.faults:
            for i in range(self.n):
                silent[i] = self._faults.reports_lost(i, t_s)
        count = cycle.status_due(now_ns, STATUS_PERIOD_NS, self.link.status_counter_modulus, self._ma.ints, self._aux,
                                 silent, self._rows)
        out = self.link.status_rows(self._rows, count) if count else []
        if self._faults.faults:
            out.extend(self._faults.babble(self.period_ns, t_s))
            silent[:] = 0
        self.frames_out += len(out)
        return out

    # ---------------------------------------------------------------- human
    def start_human(self, t_ns: int, from_here: bool = True) -> None:
        """The human starts its handshake at plant time t_ns (a host session's time 0), from the
        hand's present position (from_here) or from where it last started."""
        if self.human is None:
            return
        z0 = self.plant.z[:2] if from_here else None
        self.plant.start_human(t_ns * 1e-9, z0)

    def hold_human(self) -> None:
        """The human holds the hand where it is and waits (no host session is running)."""
        self.start_human(int(HUMAN_WAITING_ORIGIN_S * 1e9))

    # ---------------------------------------------------------------- physics
    def advance_to(self, t_ns: int) -> None:
        """Integrate the plant up to t_ns in whole sub-steps, the modules' own supervision
        (command timeout, heartbeat, speed limit, silence damping, faults) running every
        supervision tick: at most 1 ms, as a drive's firmware loop, whatever the host's rate
        (at 10 Hz a 100 ms step with one check at its start never saw a 20 ms timeout), and at
        most a period (a long advance over periods the host skipped is not one constant torque)."""
        tick = self._supervision_tick_ns
        while t_ns - self.t_ns > tick:
            self._advance_once(self.t_ns + tick)
        self._advance_once(t_ns)

    def applied_torque(self, i: int, t_ns: int, theta_m_d_rad_s: float) -> float:
        """The motor torque module i applies at t_ns (the compiled cycle's rule)."""
        return cycle.applied_torque(self._ma.ints, self._ma.floats, i, t_ns, theta_m_d_rad_s)

    def _advance_once(self, t_ns: int) -> None:
        if self._faults.faults:  # an injected module fault: the module fails before its own supervision
            t_s = self.t_ns * 1e-9
            for i, m in enumerate(self.modules):
                code = self._faults.module_fault(i, t_s)
                if code is not None and m.state is not ModuleState.FAULT:
                    m.fail(code)
        ma = self._ma
        cycle.module_step(self.t_ns, ma.ints, ma.floats, self._x, self._tau_buffer, self._brake_buffer)
        steps = (t_ns - self.t_ns) // self._substep_ns
        if steps > 0:
            self._last_applied = self._tau_buffer.tolist()
            self.plant.advance_buffered(steps * self._substep_ns * 1e-9)
            self.t_ns += steps * self._substep_ns

    def truth(self) -> tuple:
        """Ground truth for /truth, in the field order of log.topics.truth_record_type."""
        p = self.plant
        # the plant's tuples are immutable snapshots: logged as they are, not copied
        return (
            self.t_ns,
            p.q_rad,
            p.qd_rad_s,
            p.theta_m_rad,
            p.tau_f_nm,
            tuple(self._last_applied),
            # task space is (x, y, phi) for 3 joints: the human applies no moment
            (*p.f_h_n, 0.0) if self.n == 3 else p.f_h_n,
            p.z,  # tuples of floats already
            p.z_hd,
            p.brake_engaged,
        )

"""A session's commands: the controller's input from the measurements, its output checked
(finite, inside the drives' torque limits, the estimated interaction force inside its band) and
turned into the next cycle's motor-side torques and enable bits.

The Commander owns what goes out (u_next, enable_next), what went out (u_sent) and the time base of
the controller's steps (a step covers the time the samples span since the last one). The phases
ask it for commands from the session's controller or the hold law; a verdict it cannot act on
itself goes to the PhaseMachine's react().
"""

from __future__ import annotations

from mrm_hil.control.controllers import ControlInput
from mrm_hil.host.joint_state import NO_INT
from mrm_hil.host.states import SessionState
from mrm_hil.host.supervisor import Decision, Verdict
from mrm_hil.model import kinematics
from mrm_hil.model.nominal import nominal_geometry


class Commander:
    """`s` is the session (its period index, controller, core hook, phases), `m` its Measurement."""

    def __init__(self, session, supervisor, measurement):
        profile = session.profile
        self.s = session
        self.m = measurement
        self.supervisor = supervisor
        self.n = n = profile.n_joints
        self.dt_s = session.dt_s
        self.period_ns = session.period_ns
        self.limits_nm = [j.torque_limit_nm for j in profile.joints]
        self.geometry = nominal_geometry(profile)
        self.u_next = [0.0] * n  # the next command, motor side N*m
        self.enable_next = [False] * n
        self.u_sent = [0.0] * n  # the command on the bus now
        self.last_output = None  # the session's controller's last output (None: another law's)
        self.resync_ns = int(profile.control.resync_gap_s * 1e9) if profile.control.resync_gap_s > 0 else None
        self.resync_max_gap = max(1, round(profile.control.resync_gap_s / self.dt_s))
        self.last_control_k: int | None = None
        self.last_control_sample_ns: int | None = None  # the newest joint sample the controller last stepped on
        self.control_sample_ns = NO_INT
        self.command_held_cycles = 0  # running cycles without a new sample of any joint (the command is held)
        self.max_force_n = 0.0

    def torque_off(self) -> None:
        """Zero torque and no enable bit from this cycle's command on."""
        self.u_next, self.enable_next = [0.0] * self.n, [False] * self.n

    def hold_last_command(self) -> None:
        """A running cycle with nothing new from any joint: the last command goes out again, and
        past resync_gap_s the gravity hold at the last measured pose."""
        self.command_held_cycles += 1
        if self.last_control_k is not None and (self.s.k - self.last_control_k) > self.resync_max_gap:
            self.u_next = self.safe_command()

    def sent(self) -> None:
        """The command is on the bus: what acted up to the sample its answers carry is the one before."""
        self.m.joint_state.u_acting_nm[:] = self.u_sent
        self.u_sent = list(self.u_next)

    def control_input(self) -> ControlInput:
        # the time the samples span since the controller last ran, in periods: one, or more after
        # skipped periods or a blackout; by the samples' own times, not the cycles' (a host that
        # stalls after sending reads, next cycle, samples from before its stall). The newest
        # sample: one joint's lost answer must not hold the time base back (its next sample
        # would then count two periods for one)
        sample_ns = max(self.m.joint_state.sample_t_ns.tolist())  # a list's max: numpy's costs ~2 us a call
        self.control_sample_ns = sample_ns
        if self.last_control_k is None:
            gap = 1
        elif sample_ns != NO_INT and self.last_control_sample_ns is not None:
            gap = max(1, round((sample_ns - self.last_control_sample_ns) / self.period_ns))
        else:
            gap = max(1, self.s.k - self.last_control_k)
        if self.resync_ns is not None and gap > self.resync_max_gap:
            # a blackout longer than resync_gap_s is not integrated: the first samples after it
            # are from before it, and the controller re-anchors at the measured state when new
            # ones arrive (a step over the whole 80 ms left the reference 0.03-0.13 rad off)
            gap = 1
        return ControlInput(
            period_index=self.s.k,
            dt_s=gap * self.dt_s,
            q_rad=tuple(self.m.q),
            qd_rad_s=tuple(self.m.qd),
            theta_m_rad=tuple(self.m.theta_m),
            theta_m_d_rad_s=tuple([v * g for v, g in zip(self.m.md, self.m.gammas)]),
            torsion_rad=self.m.torsion_rad,
            f_sensor_n=self.m.f_sensor,
            last_torque_cmd_nm=tuple(self.u_sent),
        )

    def command_from(self, controller, enable: bool, scale: float = 1.0) -> None:
        inp = self.control_input()
        if (
            controller is self.s.controller
            and self.resync_ns is not None
            and self.m.blackout_ns > self.resync_ns
            and hasattr(controller, "resync")
        ):
            # re-anchored at the measured state, the controller's step is one period: the
            # blackout's time is not integrated
            inp = inp._replace(dt_s=self.dt_s)
            controller.resync(inp)
            self.s.log_event("warning", "runtime", f"controller re-anchored at the measured state after a {self.m.blackout_ns / 1e6:.0f} ms blackout")
        self.last_control_k = self.s.k
        self.last_control_sample_ns = self.control_sample_ns if self.control_sample_ns != NO_INT else None
        out = controller.update(inp)
        if self.s.core_hook is not None and controller is self.s.controller:
            out = self.s.core_hook(self.s.k, out)
        self.last_output = out if controller is self.s.controller else None
        torques = list(out.torque_nm)
        verdict = self.supervisor.finite(torques, "torque command")
        if verdict.verdict is not Verdict.ok:
            safe = self.safe_command()
            self.u_next, self.enable_next = safe, [True] * self.n
            if self.s.phases.state not in (SessionState.stopping,):
                self.s.phases.react(verdict)
            return
        for i in range(self.n):
            t = torques[i] * scale
            lim = self.limits_nm[i]
            if t > lim or t < -lim:
                self.supervisor.saturated(i)
                t = lim if t > 0 else -lim
            torques[i] = t
        self.u_next = torques
        self.enable_next = [enable] * self.n
        force = getattr(out, "interaction_force_n", None)
        if force is not None and self.s.phases.state is SessionState.running:
            self.max_force_n = max(self.max_force_n, force)
            d = self.supervisor.interaction_force(force)
            if d.verdict is not Verdict.ok:
                # the root cause first: an encoder that froze or slipped makes a phantom force of
                # the torsion it corrupts; the stop names the encoder, not the force
                suspect = self.supervisor.encoder_suspect(self.m.torsion_rad, self.m.joint_state.u_acting_nm.tolist(),
                                                          self.m.motor_accel())
                if suspect.verdict is not Verdict.ok:
                    d = Decision(suspect.verdict, f"{suspect.reason} (its estimated interaction force {force:.1f} N "
                                 "is not trusted)", suspect.cause)
                self.s.phases.react(d)

    def safe_command(self) -> list[float]:
        """Gravity hold from the nominal model: what the arm needs to stay put."""
        tau_g = kinematics.gravity_torque(self.geometry, self.m.q)
        return [max(-self.limits_nm[i], min(self.limits_nm[i], tau_g[i] / self.m.gammas[i])) for i in range(self.n)]

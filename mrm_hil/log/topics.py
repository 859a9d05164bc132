"""The fixed topics of an mrm-hil session log and their record types.

    /can     CAN_FRAME: every frame, both directions, stamped with the session clock
    /events  EVENT: state changes, faults, warnings (the log writer adds its own: dropped batches)
    /cycle   cycle_record_type(n_joints, extra_fields): one record per executed control cycle
    /truth   truth_record_type(n_joints): emulator ground truth (emulated sessions only)

Per-joint quantities are repeated fields of length n_joints, in joint order 0..n-1, so that
Foxglove paths read ``/cycle.q_rad[0]``. Cartesian quantities of the planar arm are repeated
fields of length ``cartesian_dim`` (x, y[, z]).
"""

from __future__ import annotations

from collections.abc import Iterable

from mrm_hil.errors import LogError
from mrm_hil.log.schema import Field, RecordType

__all__ = [
    "TOPIC_CAN",
    "TOPIC_EVENTS",
    "TOPIC_CYCLE",
    "TOPIC_TRUTH",
    "CAN_FRAME",
    "EVENT",
    "cycle_record_type",
    "truth_record_type",
    "cycle_base_fields",
    "session_record_types",
]

TOPIC_CAN = "/can"
TOPIC_EVENTS = "/events"
TOPIC_CYCLE = "/cycle"
TOPIC_TRUTH = "/truth"

CAN_FRAME = RecordType(
    "CanFrame",
    (
        Field("timestamp_ns", "uint64", unit="ns", doc="session clock when the frame was sent or received"),
        Field("arbitration_id", "uint32", doc="CAN identifier (11 or 29 bit)"),
        Field("is_extended", "bool", doc="29-bit identifier"),
        Field("dlc", "uint32", doc="data length code"),
        Field("data", "bytes", doc="payload"),
        Field("direction", "string", doc='"tx" (host sent) or "rx" (host received)'),
        Field("channel", "string", doc="bus interface:channel the frame was seen on"),
        Field("is_error_frame", "bool", doc="CAN error frame"),
    ),
)

EVENT = RecordType(
    "Event",
    (
        Field("timestamp_ns", "uint64", unit="ns", doc="session clock of the event"),
        Field("kind", "string", doc="machine-readable kind, e.g. state, fault, warning, log_drop"),
        Field("source", "string", doc="who reports it: runtime, safety, module 2, log, ..."),
        Field("message", "string", doc="one line for humans"),
        Field("state", "string", doc="runtime state after the event (enum name), or empty"),
    ),
)


def _per_joint(name: str, unit: str, doc: str, n_joints: int, kind: str = "double") -> Field:
    return Field(name, kind, repeated=True, unit=unit, doc=doc, size=n_joints)  # type: ignore[arg-type]


def _check_n(n_joints: int) -> None:
    if not isinstance(n_joints, int) or isinstance(n_joints, bool) or n_joints < 1:
        raise LogError(f"n_joints must be an int >= 1, got {n_joints!r}")


def cycle_base_fields(n_joints: int) -> tuple[Field, ...]:
    """The /cycle fields every controller has, before its declared terms."""
    _check_n(n_joints)
    n = n_joints
    return (
        Field("period_index", "int64", doc="index k of the period; a skipped period is a gap"),
        Field("t_ns", "int64", unit="ns", doc="session time of the period's deadline"),
        Field("sample_t_ns", "int64", unit="ns", doc="session time the measurements of this record were sampled: "
              "when the TORQUE_CMD they answer went out (the previous cycle's); join with /truth on this"),
        Field("wake_lateness_ns", "int64", unit="ns", doc="wake-up time minus deadline"),
        Field("compute_ns", "int64", unit="ns", doc="time from wake-up to command sent and logged"),
        Field("overruns", "int64", doc="overrun count so far in the session"),
        Field("state", "string", doc="runtime/safety state (enum name)"),
        _per_joint("q_rad", "rad", "link angle (link encoder)", n),
        _per_joint("qd_rad_s", "rad/s", "link speed (filtered)", n),
        _per_joint("theta_m_rad", "rad", "motor angle (motor encoder), link frame after homing", n),
        _per_joint("torsion_rad", "rad", "drive torsion theta_m/gamma - q", n),
        _per_joint("tau_cmd_nm", "N*m", "motor-side torque command sent this cycle", n),
        _per_joint("feedback_ok", "", "a valid feedback frame arrived this cycle", n, kind="bool"),
    )


def _append(base: tuple[Field, ...], extra_fields: Iterable[Field], what: str) -> tuple[Field, ...]:
    extra = tuple(extra_fields)
    names = {f.name for f in base}
    for f in extra:
        if not isinstance(f, Field):
            raise LogError(f"{what}: extra field {f!r} is not a Field")
        if f.name in names:
            raise LogError(f"{what}: extra field {f.name!r} clashes with a field already declared")
        names.add(f.name)
    return base + extra


def cycle_record_type(n_joints: int, extra_fields: Iterable[Field] = ()) -> RecordType:
    """The /cycle record: the base fields, then the fields the controller declares (its terms:
    estimates, s, u1, u2, ...), in the order given. Values are written in this order."""
    return RecordType("Cycle", _append(cycle_base_fields(n_joints), extra_fields, "/cycle"))


def truth_record_type(n_joints: int, cartesian_dim: int = 2, extra_fields: Iterable[Field] = ()) -> RecordType:
    """The /truth record of the emulator (never read by the runtime)."""
    _check_n(n_joints)
    if cartesian_dim not in (2, 3):
        raise LogError(f"cartesian_dim must be 2 or 3, got {cartesian_dim!r}")
    n, c = n_joints, cartesian_dim
    base = (
        Field("t_ns", "int64", unit="ns", doc="session time of the plant state"),
        _per_joint("q_rad", "rad", "true link angle", n),
        _per_joint("qd_rad_s", "rad/s", "true link speed", n),
        _per_joint("theta_m_rad", "rad", "true motor angle, link frame after homing", n),
        _per_joint("tau_f_nm", "N*m", "true flexspline torque delivered to the link", n),
        _per_joint("tau_m_nm", "N*m", "motor torque applied (motor side)", n),
        Field("f_h_n", "double", repeated=True, unit="N", doc="human force at the hand, base frame", size=c),
        Field("z_m", "double", repeated=True, unit="m", doc="hand (end-effector) position, base frame", size=c),
        Field("z_hd_m", "double", repeated=True, unit="m", doc="hidden human intention z_Hd", size=c),
        _per_joint("brake_engaged", "", "module brake engaged", n, kind="bool"),
    )
    return RecordType("Truth", _append(base, extra_fields, "/truth"))


def session_record_types(
    n_joints: int,
    cycle_extra_fields: Iterable[Field] = (),
    *,
    truth: bool = False,
    cartesian_dim: int = 2,
) -> dict[str, RecordType]:
    """The topic table of a session log, ready for LogWriter(record_types=...)."""
    types = {
        TOPIC_CAN: CAN_FRAME,
        TOPIC_EVENTS: EVENT,
        TOPIC_CYCLE: cycle_record_type(n_joints, cycle_extra_fields),
    }
    if truth:
        types[TOPIC_TRUTH] = truth_record_type(n_joints, cartesian_dim)
    return types

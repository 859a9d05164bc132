"""The paper's controllers in the runtime: build them from a profile and adapt them to the session.

The laws are :class:`PaperLaw` objects (the core class, its gains dataclass, the runtime's tuned
defaults, whether it takes the intention estimator); none of them has a name here: the registry
(:mod:`mrm_hil.control.registry`) names each one and passes the name in, which is the key of the
profile's ``[controllers.NAME]`` table and what messages say. ``make_paper_controller(name, law,
profile, calibration)`` is what the registry's factories call. It builds the core controller of
:mod:`mrm_hil.control.controllers` from the profile:

* geometry: the nominal model (:func:`mrm_hil.model.nominal.nominal_geometry`);
* drives: the calibrated drive law stored with the torque table (identified stiffness,
  :mod:`mrm_hil.calibration`), else the nominal one (:func:`mrm_hil.model.nominal.nominal_drive`);
  the table's torsion offsets (homing error) go to the joint-torque estimator;
* motors: :class:`~mrm_hil.control.controllers.MotorParams` from the profile's joints (rotor
  inertia, nominal friction, torque limit);
* gains: ``profile.controllers[name]`` over the law's ``defaults`` over the core's dataclass
  defaults. Every numeric field of the gains dataclass (ProposedGains, DRCGains, DISMCGains,
  JointPDGains) and, for the interaction controllers, of IntentionParams may be set by its field
  name (booleans as 0/1); an unknown key is a ConfigError naming ``controllers.NAME.key``.
  ``f_safe_n`` defaults to the profile's ``safety.force_safe_n``.

Calibration (``calibration`` argument): a :class:`~mrm_hil.control.torque_table.TorqueDatabase` (what
replay passes: the log's ``calibration.npz``), raw npz bytes, a path, or None. None loads the
table of the profile from its default path (:func:`mrm_hil.control.tables.calibration_path`);
when there is none, a ConfigError "no calibration table for profile X: run `mrm-hil calibrate X`".
A controller never calibrates: the caller makes the table first (`mrm-hil run` does, on an
emulated arm: :func:`mrm_hil.calibration.ensure_calibration`). A table recorded for another
plant hash is refused (ConfigError, exit 2).

The adapter (:class:`PaperController`) is the object the runtime sees: ``reset``, ``update``
(returns the core's ControlOutput: ``torque_nm``, ``interaction_force_n``), ``log_fields`` /
``log_values`` (the four estimate fields of mrm_hil.control.factory, then the controller's terms per joint
and its scalars), ``calibration_bytes`` (attached to the log as calibration.npz).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path

from mrm_hil.config import Profile
from mrm_hil.model import compliance, kinematics
from mrm_hil.control.baselines import DISMC, DRC, DISMCGains, DRCGains
from mrm_hil.control.controllers import ControlOutput, MotorParams, ProposedController, ProposedGains
from mrm_hil.control.joint_pd import JointPD, JointPDGains
from mrm_hil.control.estimator import InverseDynamics, dls_transpose
from mrm_hil.control.torque_table import TorqueDatabase
from mrm_hil.control.filters import DEFAULT_FORCE_CUTOFF_HZ, LowPassVector
from mrm_hil.control.intention import IntentionParams
from mrm_hil.errors import ConfigError
from mrm_hil.log.schema import Field
from mrm_hil.model.nominal import nominal_drive, nominal_geometry

__all__ = [
    "PaperLaw",
    "PROPOSED_LAW",
    "DRC_LAW",
    "DISMC_LAW",
    "PD_ESTIMATOR_LAW",
    "motor_params",
    "nominal_drives",
    "gain_keys",
    "resolve_gains",
    "resolve_calibration",
    "make_paper_controller",
    "PaperController",
    "PdEstimatorController",
]

NAN = float("nan")


@dataclass(frozen=True)
class PaperLaw:
    """One of the method's laws as the runtime builds it (the registry gives it its name).

    core: the core controller class; gains: its gains dataclass (every numeric field settable);
    defaults: the runtime's gains where they differ from the dataclass's; intention: it takes
    IntentionParams (the interaction controllers: their keys are settable too); estimator_chain:
    a JointPD with the proposed force estimate logged (:class:`PdEstimatorController`);
    min_joints: the fewest joints it drives.
    """

    core: type
    gains: type
    defaults: Mapping[str, float] = field(default_factory=dict)
    intention: bool = True
    estimator_chain: bool = False
    min_joints: int = 2


#: The runtime's gains where they differ from the core dataclass defaults: the result of the same
#: tuning for each interaction controller (docs/METHOD.md, "Tuning"; docs/EXPERIMENT.md): a 3 x 3
#: grid over (kp, linear gain K) plus 3 points around the best, 8 s handshake, seed 0, rule
#: J = F_rms/min + max_j e_q,rms/min + max_j chattering/min over the grid, no time above F_safe,
#: joint-loop gain margin >= 1.5 and phase margin >= 30 deg (one period delay, +-10 % stiffness).
#: The reference-velocity friction feed-forward (friction_reference_weight, the same for all
#: three) was added after the grid, and k_tau (proposed only) sized for the yield, not tuned.
PROPOSED_LAW = PaperLaw(
    ProposedController, ProposedGains,
    # k_tau sized for the yield (METHOD.md 5): an excess push decays at about
    # (k_tau/kp) J J^T G_H ~ 1 1/s at the start pose (G_H = 300 N/m), with the intention frozen
    {"kp_per_s": 25.0, "k_lin_nm_s_per_rad": 0.4, "k_tau_rad_per_nm_s2": 1.0, "friction_reference_weight": 1.0},
)
DRC_LAW = PaperLaw(DRC, DRCGains, {"kp_per_s": 25.0, "k_lin_nm_s_per_rad": 0.45, "friction_reference_weight": 1.0})
DISMC_LAW = PaperLaw(DISMC, DISMCGains, {"kp_per_s": 25.0, "ki_per_s2": 156.25, "k_lin_nm_s_per_rad": 0.4,
                                         "friction_reference_weight": 1.0})
#: The core JointPD (kp/kd, gravity and inertia feed-forward) with the proposed estimate logged
PD_ESTIMATOR_LAW = PaperLaw(JointPD, JointPDGains, {}, intention=False, estimator_chain=True, min_joints=1)

# ------------------------------------------------------------------------------ profile -> core


def motor_params(profile: Profile) -> tuple[MotorParams, ...]:
    """Nominal motor-side parameters of every joint (the controller's model, not the truth)."""
    return tuple(
        MotorParams(
            motor_inertia_kg_m2=j.motor_inertia_kg_m2,
            viscous_nm_s_per_rad=j.friction.viscous_nm_s_per_rad,
            coulomb_nm=j.friction.coulomb_nm,
            stribeck_nm=j.friction.stribeck_nm,
            stribeck_s2_per_rad2=j.friction.stribeck_s2_per_rad2,
            torque_limit_nm=j.torque_limit_nm,
        )
        for j in profile.joints
    )


def nominal_drives(profile: Profile):
    return tuple(nominal_drive(profile, i) for i in range(profile.n_joints))


def _settable(cls) -> dict[str, type]:
    out = {}
    for f in fields(cls):
        t = f.type if isinstance(f.type, type) else {"float": float, "int": int, "bool": bool}.get(str(f.type))
        if t in (float, int, bool):
            out[f.name] = t
    return out


#: Settings of the adapter itself (not of the core controller). estimator_tare: re-zero the
#: torsion offsets when the running phase starts (1) or keep the calibration's (0); not given:
#: automatic, i.e. keep them on the emulated arm, whose power-up state and hence homing repeat
#: exactly from session to session, and tare on a real arm, whose homing differs per power-up
#: (docs/METHOD.md §4.1).
ADAPTER_DEFAULTS: dict[str, float | None] = {"estimator_tare": None}


def gain_keys(law: PaperLaw) -> dict[str, str]:
    """Keys a profile's [controllers.NAME] table may set -> where they go ("gains" / "intention" /
    "adapter")."""
    keys = {k: "adapter" for k in ADAPTER_DEFAULTS}
    keys.update({k: "gains" for k in _settable(law.gains)})
    if law.intention:
        for k in _settable(IntentionParams):
            keys.setdefault(k, "intention")
    return keys


def _convert(profile: Profile, name: str, key: str, kind: type, value: float):
    where = f"profile {profile.name}: controllers.{name}.{key}"
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be a finite number, got {value!r}")
    if kind is bool:
        if value not in (0.0, 1.0):
            raise ConfigError(f"{where}: a switch, give 0 or 1 (got {value!r})")
        return bool(value)
    if kind is int:
        if value != int(value):
            raise ConfigError(f"{where}: must be a whole number (got {value!r})")
        return int(value)
    return float(value)


def resolve_gains(profile: Profile, name: str, law: PaperLaw):
    """(gains dataclass, IntentionParams or None) from the profile's [controllers.NAME] table over
    the law's defaults."""
    cls = law.gains
    keys = gain_keys(law)
    given = dict(law.defaults)
    table = profile.controllers.get(name, {})
    unknown = sorted(set(table) - set(keys))
    if unknown:
        raise ConfigError(
            f"profile {profile.name}: controllers.{name}.{unknown[0]}: unknown gain (known: {', '.join(sorted(keys))})"
        )
    given.update(table)
    gains_kw, intent_kw = {}, {}
    g_types = _settable(cls)
    i_types = _settable(IntentionParams)
    for key, value in given.items():
        if keys[key] == "adapter":
            continue
        if keys[key] == "gains":
            gains_kw[key] = _convert(profile, name, key, g_types[key], float(value))
        else:
            intent_kw[key] = _convert(profile, name, key, i_types[key], float(value))
    if "f_safe_n" in g_types and "f_safe_n" not in gains_kw:
        gains_kw["f_safe_n"] = profile.safety.force_safe_n
    try:
        gains = cls(**gains_kw)
        intention = IntentionParams(**intent_kw) if law.intention else None
    except (ValueError, TypeError) as e:
        raise ConfigError(f"profile {profile.name}: controllers.{name}: {e}") from e
    return gains, intention


def adapter_options(profile: Profile, name: str) -> dict[str, bool | None]:
    table = {**ADAPTER_DEFAULTS, **{k: v for k, v in profile.controllers.get(name, {}).items() if k in ADAPTER_DEFAULTS}}
    return {k: None if v is None else _convert(profile, name, k, bool, float(v)) for k, v in table.items()}


def _tare(profile: Profile, name: str, emulated: bool | None) -> bool:
    given = adapter_options(profile, name)["estimator_tare"]
    if given is not None:
        return given
    if emulated is None:
        emulated = profile.bus.interface == "virtual"
    return not emulated


# ------------------------------------------------------------------------------ calibration


def resolve_calibration(profile: Profile, calibration=None, *, required: bool = True,
                        emulated: bool | None = None) -> TorqueDatabase | None:
    """The profile's torque table (see the module docstring); None only if not required and absent."""
    from mrm_hil.control import tables

    if calibration is None:
        found = tables.find_table(profile)
        if found is not None:
            return tables.load_calibration(profile, found)
        if not required:
            return None
        # a session never calibrates by itself: `mrm-hil run` (or ensure_calibration) makes the table first
        raise ConfigError(tables.missing_message(profile, tables.calibration_path(profile)))
    if isinstance(calibration, TorqueDatabase):
        tables.check_table(profile, calibration, "given to the session")
        return calibration
    if isinstance(calibration, (bytes, bytearray)):
        return tables.database_from_bytes(profile, bytes(calibration), "given to the session")
    if isinstance(calibration, (str, Path)):
        return tables.load_calibration(profile, Path(calibration))
    if hasattr(calibration, "database"):  # a CalibrationResult
        return resolve_calibration(profile, calibration.database, required=required, emulated=emulated)
    raise ConfigError(f"calibration: expected a torque table, npz bytes or a path, got {type(calibration).__name__}")


def drives_for(profile: Profile, database: TorqueDatabase | None):
    """The drive law the estimator uses: the calibrated one stored with the table, else nominal."""
    if database is not None and database.drives is not None:
        return database.drives
    return nominal_drives(profile)


# ------------------------------------------------------------------------------ adapter

# term name -> (log field name, unit, doc)
_TERM_FIELDS = {
    "tau_db": ("tau_db_nm", "N*m", "static torque from the offline table tau_db(q, sgn q_d)"),
    "tau_ext": ("tau_ext_nm", "N*m", "interaction torque estimate tau_db - (tau_f_hat - M q_hat_dd - C q_d)"),
    "q_hat_d": ("q_hat_d_rad_s", "rad/s", "reference velocity (critically damped filter state)"),
    "q_hat_dd": ("q_hat_dd_rad_s2", "rad/s^2", "reference acceleration (critically damped filter)"),
    "e_q": ("e_q_rad", "rad", "tracking error q - q_hat"),
    "e_q_d": ("e_q_d_rad_s", "rad/s", "velocity error v - q_hat_d (v from the motor encoder)"),
    "e_tau": ("e_tau_nm", "N*m", "force dead-zone term J^T (f_d - f_ext)"),
    "int_e_tau": ("int_e_tau_nm_s", "N*m*s", "integral of e_tau"),
    "s": ("s_rad_s", "rad/s", "sliding variable"),
    "u1": ("u1_nm", "N*m", "model term (friction + torque feed-forward), motor side"),
    "u2": ("u2_nm", "N*m", "robust/adaptive (or super-twisting) term, motor side"),
    "u3": ("u3_nm", "N*m", "rotor-inertia term, motor side"),
    "int_e_q": ("int_e_q", "rad*s", "integral of e_q (DISMC)"),
    "w_st": ("w_st_nm", "N*m", "super-twisting integral state (DISMC)"),
    "q_ref": ("q_ref_rad", "rad", "PD reference"),
    "qd_ref": ("qd_ref_rad_s", "rad/s", "PD reference velocity"),
    "qdd_ref": ("qdd_ref_rad_s2", "rad/s^2", "PD reference acceleration"),
    "u_pd": ("u_pd_nm", "N*m", "PD feedback term, motor side"),
    "u_ff": ("u_ff_nm", "N*m", "PD feed-forward (gravity, inertia), motor side"),
}
# scalar prefix -> (log field, unit, doc); axis groups (x, y[, phi]) become one repeated field
_SCALAR_GROUPS = {
    "f_d": ("f_d_n", "N", "force inside the safe band, f_ext * min(1, F_safe/|f_ext|)"),
    "z": ("z_m", "m", "hand pose from the link encoders (forward kinematics)"),
}
_SCALAR_SINGLE = {
    "f_norm": ("f_norm_n", "N", "|f_ext| (force components) the controller acts on"),
    "force_limited": ("force_limited", "", "1 while |f_ext| > F_safe (dead zone active)"),
    "eq13_clamped": ("eq13_clamped", "", "joints whose eq. 13 tan argument was clamped this cycle"),
    "trajectory_t_s": ("trajectory_t_s", "s", "time along the PD trajectory"),
}


def estimate_fields(n: int) -> list[Field]:
    """The four estimate fields every controller logs first."""
    c = 3 if n == 3 else 2
    return [
        Field("q_hat_rad", "double", repeated=True, unit="rad", doc="joint reference the controller tracks (intention q_hat)", size=n),
        Field("tau_f_hat_nm", "double", repeated=True, unit="N*m", doc="estimated joint torque (compliance model)", size=n),
        Field("f_ext_hat_n", "double", repeated=True, unit="N", doc="estimated interaction force at the hand", size=c),
        Field("z_hd_hat_m", "double", repeated=True, unit="m", doc="estimated human intention", size=c),
    ]


class PaperController:
    """Adapter between a core controller and the runtime (see the module docstring)."""

    def __init__(self, core, database: TorqueDatabase | None = None, tare: bool = False, name: str | None = None):
        self.core = core
        self.tare = tare
        self.tare_offsets_rad = None
        # the registry's name when it built the adapter; code that builds one itself says so
        self.name = name or f"injected:{type(self).__name__}({type(core).__name__})"
        self.n = core.n
        self.task_dim = 3 if self.n == 3 else 2
        self.database = database
        names = tuple(core.term_names)
        snames = tuple(core.scalar_names)
        self._i_tau = names.index("tau_f_hat")
        self._i_qhat = names.index("q_hat") if "q_hat" in names else names.index("q_ref")
        axes = ("x", "y", "phi")[: self.task_dim]
        self._s_f = tuple(snames.index(f"f_ext_{a}") for a in axes) if f"f_ext_{axes[0]}" in snames else None
        self._s_z = tuple(snames.index(f"z_hd_hat_{a}") for a in axes) if f"z_hd_hat_{axes[0]}" in snames else None
        self._term_idx = [k for k in range(len(names)) if k not in (self._i_tau, self._i_qhat)]
        groups = []
        singles = []
        for prefix in _SCALAR_GROUPS:
            if f"{prefix}_{axes[0]}" in snames:
                groups.append((prefix, tuple(snames.index(f"{prefix}_{a}") for a in axes)))
        for s in snames:
            if s in _SCALAR_SINGLE:
                singles.append((s, snames.index(s)))
        self._groups = groups
        self._singles = singles
        fl = estimate_fields(self.n)
        for k in self._term_idx:
            t = names[k]
            fname, unit, doc = _TERM_FIELDS.get(t, (t, "", t))
            fl.append(Field(fname, "double", repeated=True, unit=unit, doc=doc, size=self.n))
        for prefix, _ in groups:
            fname, unit, doc = _SCALAR_GROUPS[prefix]
            fl.append(Field(fname, "double", repeated=True, unit=unit, doc=doc, size=self.task_dim))
        for s, _ in singles:
            fname, unit, doc = _SCALAR_SINGLE[s]
            fl.append(Field(fname, "double", unit=unit, doc=doc))
        self._fields = fl
        self._nan_n = [NAN] * self.n
        self._nan_c = [NAN] * self.task_dim
        self.last_output: ControlOutput | None = None

    # ---------------------------------------------------------------- runtime interface
    @property
    def calibration_bytes(self) -> bytes | None:
        return None if self.database is None else self.database.to_bytes()

    def reset(self, inp) -> None:
        if self.tare:
            self._tare(inp)
        self.core.reset(inp)

    def resync(self, inp) -> None:
        """After a loop blackout: the core continues from the measured state (no new tare: a
        human may be pushing now)."""
        self.core.resync(inp)

    def _tare(self, inp) -> None:
        """Re-zero the torsion offsets at the start of the running phase (arm at rest, nobody
        pushing): the offset that makes tau_f_hat equal the table's static torque at this pose."""
        est = self.core.torque_estimator
        db = self.database
        q = inp.q_rad
        zero = (0.0,) * self.n
        tau_ref = db.lookup(q, zero) if db is not None else kinematics.gravity_torque(self.core.geometry, q)
        offs = [inp.torsion_rad[i] - compliance.torsion_from_torque(est.drives[i], tau_ref[i]) for i in range(self.n)]
        self.tare_offsets_rad = tuple(offs)
        est.set_offsets(offs)

    def update(self, inp) -> ControlOutput:
        out = self.core.update(inp)
        self.last_output = out
        return out

    def log_fields(self) -> list[Field]:
        return list(self._fields)

    def log_values(self, out) -> tuple:
        if out is None or not hasattr(out, "terms"):
            vals = [self._nan_n, self._nan_n, self._nan_c, self._nan_c]
            vals += [self._nan_n] * len(self._term_idx)
            vals += [self._nan_c] * len(self._groups)
            vals += [NAN] * len(self._singles)
            return tuple(vals)
        terms = out.terms
        sc = out.scalars
        f = [sc[i] for i in self._s_f] if self._s_f is not None else self._extra_force(out)
        zh = [sc[i] for i in self._s_z] if self._s_z is not None else self._nan_c
        vals = [terms[self._i_qhat], terms[self._i_tau], f, zh]
        vals += [terms[k] for k in self._term_idx]
        vals += [[sc[i] for i in idx] for _, idx in self._groups]
        vals += [sc[i] for _, i in self._singles]
        return tuple(vals)

    def _extra_force(self, out):
        return self._nan_c

    # ---------------------------------------------------------------- conveniences
    def set_alpha(self, alpha_m_per_n_s: float) -> None:
        """Intention adaptation gain of the core controller (0 freezes the intention)."""
        self.core.set_alpha(alpha_m_per_n_s)


class PdEstimatorController(PaperController):
    """Core JointPD (trajectory or hold) plus the proposed estimator chain, logged, not used.

    f_ext_hat = J^-T (tau_db(q, q_d) - tau_f_hat + M(q) qdd_ref + C(q, q_d) q_d), low-passed as in
    the intention reference (8 Hz), so that a PD session (calibration sweeps, force tests) logs
    the same estimate the proposed controller acts on. ``supervise_force`` False reports no
    interaction force to the runtime's supervisor (calibration: no human, no table yet).
    """

    def __init__(self, core: JointPD, database: TorqueDatabase | None = None, supervise_force: bool = True,
                 force_cutoff_hz: float = DEFAULT_FORCE_CUTOFF_HZ, dt_s: float = 1e-3, tare: bool = True,
                 name: str | None = None):
        super().__init__(core, database, tare, name)
        self.geometry = core.geometry
        self._invdyn = InverseDynamics(core.geometry)
        self._filter = LowPassVector(self.task_dim, force_cutoff_hz, dt_s)
        self.supervise_force = supervise_force
        self._f = tuple(self._nan_c)

    def reset(self, inp) -> None:
        super().reset(inp)
        self._filter.reset()

    def update(self, inp):
        out = self.core.update(inp)
        q, qd = inp.q_rad, inp.qd_rad_s
        tau = out.terms[0]
        qdd = out.terms[3]
        tdb = self.database.lookup(q, qd) if self.database is not None else kinematics.gravity_torque(self.geometry, q)
        model = self._invdyn(q, qd, qdd)
        text = [tdb[i] - tau[i] + model[i] for i in range(self.n)]
        jac = kinematics.jacobian(self.geometry, q)
        f = dls_transpose(jac, text, 0.02, 0.01)
        self._f = self._filter.update(f)
        fn = math.hypot(self._f[0], self._f[1])
        out = out._replace(interaction_force_n=fn if self.supervise_force else None)
        self.last_output = out
        return out

    def _extra_force(self, out):
        return list(self._f)


# ------------------------------------------------------------------------------ factory


def build_core(name: str, law: PaperLaw, profile: Profile, database: TorqueDatabase | None, gains=None,
               intention=None):
    """The core controller of the law for the profile (drives from the table if it carries them);
    gains and intention: instead of those of the profile's [controllers.NAME] table."""
    g, i = resolve_gains(profile, name, law)
    gains = g if gains is None else gains
    intention = i if intention is None else intention
    geom = nominal_geometry(profile)
    drives = drives_for(profile, database)
    motors = motor_params(profile)
    dt = profile.period_ns * 1e-9
    if law.intention:
        core = law.core(geom, drives, motors, gains, intention, database, dt)
    else:
        core = law.core(geom, drives, motors, gains)
    if database is not None and database.torsion_offset_rad is not None:
        core.torque_estimator.set_offsets(database.torsion_offset_rad)
    return core


def check_controller(name: str, law: PaperLaw, profile: Profile) -> None:
    """What make_paper_controller refuses before anything runs (ConfigError): an arm it cannot
    drive, a bad [controllers.NAME] table. `run` and `profile check` ask it before calibrating."""
    if profile.n_joints < law.min_joints:
        raise ConfigError(f"controller {name}: needs 2 or 3 joints, profile {profile.name} has {profile.n_joints}")
    resolve_gains(profile, name, law)


def make_paper_controller(name: str, law: PaperLaw, profile: Profile, calibration=None, *,
                          alpha_m_per_n_s: float | None = None, emulated: bool | None = None,
                          needs_table: bool = True):
    """The runtime controller of the law, named `name` (the registry's name: its log says it).

    emulated: whether the session drives the in-process emulator (the estimator's tare follows
    it); None decides from the profile's bus (virtual: emulated). needs_table: a missing table is
    an error (else the estimate falls back on the gravity model)."""
    check_controller(name, law, profile)
    database = resolve_calibration(profile, calibration, required=needs_table, emulated=emulated)
    core = build_core(name, law, profile, database)
    tare = _tare(profile, name, emulated)
    if law.estimator_chain:
        return PdEstimatorController(core, database, dt_s=profile.period_ns * 1e-9, tare=tare, name=name)
    adapter = PaperController(core, database, tare=tare, name=name)
    if alpha_m_per_n_s is not None:
        adapter.set_alpha(alpha_m_per_n_s)
    return adapter

"""The controller registry: every controller a session can run, in one table.

:data:`BUILTIN` is the one list of the controllers mrm-hil ships. Each entry
(:class:`ControllerSpec`) gives the controller's name, a one-line description, its gains model
(the dataclass or pydantic model whose fields are the settable gains, with their defaults), its
factory ``(profile, calibration, emulated) -> controller``, whether it needs the torque table,
and the estimation chain it runs (:class:`Estimation`: none, or torque estimate -> f_ext ->
intention, and whether f_ext is the force sensor's). Everything that lists, checks or builds
controllers reads this module: the profile's names (:func:`check_profile`, :func:`load_profile`),
the session's controller (:func:`build`, through :func:`mrm_hil.control.factory.make_controller`),
`profile check` and docs/PROFILE.md (:func:`controller_gains`), the CLI's option checks and help
texts (:func:`spec`, :func:`help_text`), bench, experiment (:func:`interaction_names`) and replay.

Third-party controllers, found on demand, never at import:

* the entry-point group ``mrm_hil.controllers`` (importlib.metadata): ``name = "pkg.mod:obj"``;
* a ``MODULE:ATTR`` path given as the controller's name (``--controller pkg.mod:MyController``,
  ``control.controller = "pkg.mod:MyController"``, a ``[controllers."pkg.mod:MyController"]``
  table): the module is imported from sys.path, and the path is the controller's name in the log.

The object found is either a :class:`ControllerSpec` (full control: its factory gets the table
and the emulated flag; the name it is found under replaces its own) or a controller class (any
callable) implementing :class:`Controller`, called as ``cls(profile)``, or ``cls(profile, gains)``
when it has a ``Gains`` attribute (a dataclass or pydantic model: ``gains`` is it built from the
profile's ``[controllers.NAME]`` table over its defaults); its docstring's first line is its
description, an optional ``estimation`` attribute its :class:`Estimation`. A plugin that cannot be
imported, is not one of these, or whose factory raises, is a one-line ConfigError naming it (exit
2), the original error chained (``--debug`` shows it).

Names: a registered name is lower case (``[a-z][a-z0-9_-]*``); a built-in name wins over a plugin
registering the same one. A session logs the name it built the controller under; an injected
controller (``Session(controller=...)``: calibration's recorder, tests) logs its ``name``
attribute, else ``injected:<class>`` (:func:`injected_name`), and replay refuses a name the
registry cannot build.

Why the profile's names are checked here and not in mrm_hil/config.py: config is below control in
the layers (a profile loads and validates on its own), so it checks only a name's form
(:func:`mrm_hil.config.controller_name_problem`). Whether the registry knows the name is checked
where a profile meets the registry: :func:`load_profile` (what the CLI's commands load a profile
with), :func:`check_profile` and :func:`build` (every session that builds its controller).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol, Sequence, runtime_checkable

from mrm_hil import plugins
from mrm_hil.errors import ConfigError, MrmHilError

if TYPE_CHECKING:  # the laws are imported where they are used: listing names (a CLI's help) loads none
    from mrm_hil.config import Profile
    from mrm_hil.control.controllers import ControlInput
    from mrm_hil.control.paper import PaperLaw
    from mrm_hil.log.schema import Field

__all__ = [
    "ENTRY_POINT_GROUP", "Controller", "ControllerOutput", "Estimation", "ControllerSpec", "Gain", "BUILTIN",
    "builtin_names", "plugin_names", "names", "spec", "build", "check", "check_profile", "load_profile",
    "controller_gains", "interaction_names", "injected_name", "help_text", "estimate_fields", "model_gains",
]

ENTRY_POINT_GROUP = "mrm_hil.controllers"
#: How the log names an injected controller without a name of its own: injected:<class>
INJECTED_PREFIX = "injected:"


def estimate_fields(n: int) -> list[Field]:
    """The four /cycle fields every built-in controller logs first (NaN where it has no such
    estimate): q_hat_rad, tau_f_hat_nm, f_ext_hat_n, z_hd_hat_m; inspect, plot and experiment read
    them by name. A plugin should log them too."""
    from mrm_hil.control.paper import estimate_fields as fields

    return fields(n)


# =============================================================================== the interface


class ControllerOutput(Protocol):
    """What ``update`` returns: ``torque_nm``, the motor-side command of every joint (N*m, the
    session clamps it to the modules' limits and refuses a non-finite one with a safe hold).
    Optional: ``interaction_force_n`` (float or None), |f_ext| at the hand for the supervisor's
    force limits (safety.force_hard_limit_n) and the live status."""

    torque_nm: Sequence[float]


@runtime_checkable
class Controller(Protocol):
    """What a Session calls on its controller (mrm_hil/host/session.py). A controller is
    deterministic (the same inputs give the same outputs bit for bit: replay depends on it) and
    never reads a clock (time is ``inp.period_index * inp.dt_s``).

    Optional members, used where present:

    * ``name: str``: the name the log records for an injected controller (else ``injected:<class>``);
    * ``calibration_bytes: bytes | None``: the torque table it uses, attached to the log as
      calibration.npz (replay hands it back as the ``calibration`` argument of the factory);
    * ``resync(inp)``: after a loop blackout longer than control.resync_gap_s, called instead
      of the next ``update``'s usual step: continue from the measured state (no pull back to
      where the reference stopped); ``update(inp)`` follows in the same cycle.
    """

    def reset(self, inp: ControlInput) -> None:
        """The running phase starts (arm at rest, brakes released): start from this state."""

    def update(self, inp: ControlInput) -> ControllerOutput:
        """One control period: the measurements of this cycle in, the command out."""

    def log_fields(self) -> list[Field]:
        """The fields it adds to every /cycle record (asked once, before the log opens); start
        with :func:`estimate_fields` so that inspect, plot and experiment find the estimates."""

    def log_values(self, out: ControllerOutput | None) -> tuple:
        """The values of log_fields() for the cycle's output, in that order (out is None in the
        cycles before the controller first ran: NaN then)."""


@dataclass(frozen=True)
class Estimation:
    """The estimation chain a controller runs. torque: the drive-torque estimate tau_f_hat from the
    torsion (eq. 13); f_ext: where the interaction force at the hand comes from ("estimate":
    tau_db - tau_f_hat + model through J^-T; "sensor": the F/T sensor; None: none); intention: the
    human-intention estimator and the reference it makes."""

    torque: bool = False
    f_ext: str | None = None
    intention: bool = False

    @property
    def force_sensor(self) -> bool:
        """It reads the force sensor (drc, dismc)."""
        return self.f_ext == "sensor"

    def text(self) -> str:
        """e.g. "torque estimate -> f_ext -> intention", "none"."""
        if self.f_ext == "sensor":
            chain = "f_ext from the force sensor" + (" -> intention" if self.intention else "")
            return ("torque estimate (logged); " if self.torque else "") + chain
        stages = [s for s, on in (("torque estimate", self.torque), ("f_ext", self.f_ext == "estimate"),
                                  ("intention", self.intention)) if on]
        return " -> ".join(stages) or "none"


@dataclass(frozen=True)
class Gain:
    """One settable gain of a controller for a profile, as `run --controller NAME` resolves it."""

    key: str
    value: float | int | bool | None  # None: decided by the session (estimator_tare)
    source: str  # "profile", "default" or the profile field it follows (safety.force_safe_n)
    part: str  # where it goes: the core's gains dataclass, IntentionParams, the adapter, run's pd


Factory = Callable[["Profile", Any, "bool | None"], Controller]


@dataclass(frozen=True)
class ControllerSpec:
    """One entry of the registry (see the module docstring).

    name, description (one line), gains (the gains model: dataclass or pydantic model, or a function
    returning it, called when it is needed; None: no gains), factory(profile, calibration, emulated) -> controller (calibration: a TorqueDatabase,
    npz bytes, a path or None; emulated: the session drives the emulated arm, None: decided from
    the profile's bus), needs_table (`run` makes the torque table before it starts), estimation,
    label (short, for tables and figures). settings(profile) -> [Gain]: every key a
    [controllers.NAME] table may set with the value in use (and ConfigError for a table the
    factory refuses); None: the gains model's fields. check(profile): what the factory refuses
    before anything runs (an arm it cannot drive, a bad table); None: settings. law: a function
    returning the method's law behind it (mrm_hil/control/paper.py PaperLaw), for experiment's
    stability analysis; None: not analysed. The built-ins' laws and gains models load on use.
    """

    name: str
    description: str
    gains: type | Callable[[], type] | None
    factory: Factory
    needs_table: bool = False
    estimation: Estimation = Estimation()
    label: str = ""
    settings: Callable[[Profile], list[Gain]] | None = None
    check: Callable[[Profile], None] | None = None
    law: Callable[[], PaperLaw] | None = None

    @property
    def title(self) -> str:
        return self.label or self.name

    def gains_model(self) -> type | None:
        """The gains model (loaded now for a built-in)."""
        g = self.gains
        return g if g is None or isinstance(g, type) else g()

    def paper_law(self) -> PaperLaw | None:
        return None if self.law is None else self.law()

    def gain_rows(self, profile: Profile) -> list[Gain]:
        if self.settings is not None:
            return self.settings(profile)
        model = self.gains_model()
        if model is None:
            return []
        values = model_gains(profile, self.name, model)
        table = profile.controllers.get(self.name, {})
        return [Gain(key, getattr(values, key), "profile" if key in table else "default", model.__name__)
                for key in _model_defaults(model)]

    def check_profile(self, profile: Profile) -> None:
        """ConfigError for what the factory would refuse of this profile, before anything runs."""
        if self.check is not None:
            self.check(profile)
        else:
            self.gain_rows(profile)


# =============================================================================== the built-ins


def _paper_rows(profile: Profile, name: str, law: PaperLaw) -> list[Gain]:
    from mrm_hil.control import paper

    gains, intention = paper.resolve_gains(profile, name, law)
    table = profile.controllers.get(name, {})
    parts = {"gains": (gains, law.gains.__name__), "intention": (intention, "IntentionParams")}
    rows = []
    keys = paper.gain_keys(law)
    for where in ("gains", "intention", "adapter"):
        for key, kind in keys.items():
            if kind != where:
                continue
            if where == "adapter":
                value = paper.adapter_options(profile, name)[key]  # None: automatic (decided by the session)
                part = "adapter"
            else:
                obj, part = parts[where]
                value = getattr(obj, key)
            if key in table:
                source = "profile"
            elif key == "f_safe_n":
                source = "safety.force_safe_n"
            else:
                source = "default"
            rows.append(Gain(key, value, source, part))
    return rows


def _paper(name: str, description: str, law_attr: str, estimation: Estimation, label: str,
           needs_table: bool = True) -> ControllerSpec:
    """An entry of one of the method's laws: `law_attr` names its PaperLaw in mrm_hil/control/paper.py."""

    def law() -> PaperLaw:
        from mrm_hil.control import paper

        return getattr(paper, law_attr)

    def factory(profile: Profile, calibration=None, emulated: bool | None = None):
        from mrm_hil.control.paper import make_paper_controller

        return make_paper_controller(name, law(), profile, calibration, emulated=emulated, needs_table=needs_table)

    def check(profile: Profile) -> None:
        from mrm_hil.control.paper import check_controller

        check_controller(name, law(), profile)

    return ControllerSpec(
        name=name, description=description, gains=lambda: law().gains, factory=factory, needs_table=needs_table,
        estimation=estimation, label=label, settings=lambda profile: _paper_rows(profile, name, law()), check=check,
        law=law,
    )


def _pd(name: str, description: str, label: str) -> ControllerSpec:
    """run's pd law (mrm_hil/control/pd.py) under `name`."""

    def rows(profile: Profile) -> list[Gain]:
        from mrm_hil.control.pd import checked_pd_gains

        table = profile.controllers.get(name, {})
        return [Gain(key, value, "profile" if key in table else "default", "JointPdController")
                for key, value in checked_pd_gains(profile, name).items()]

    def factory(profile: Profile, calibration=None, emulated: bool | None = None):
        from mrm_hil.control.pd import make_pd

        return make_pd(profile, name)

    def gains() -> type:
        from mrm_hil.control.pd import PdGains

        return PdGains

    return ControllerSpec(name=name, description=description, gains=gains, factory=factory, label=label, settings=rows)


_SENSORLESS = Estimation(torque=True, f_ext="estimate", intention=True)
_SENSOR_FED = Estimation(torque=True, f_ext="sensor", intention=True)

#: The controllers mrm-hil ships: the one list of their names (docs/PROFILE.md, `run --help`).
BUILTIN: tuple[ControllerSpec, ...] = (
    _paper("proposed", "the paper's torque-sensorless pHRI controller: the intention it estimates from the drive "
           "torsion, tracked with a force dead zone (METHOD.md 5)", "PROPOSED_LAW", _SENSORLESS,
           "proposed (sensorless)"),
    _paper("drc", "baseline: decentralized robust control tracking the intention estimated from the F/T sensor's "
           "force (METHOD.md 6)", "DRC_LAW", _SENSOR_FED, "DRC (F/T sensor)"),
    _paper("dismc", "baseline: integral sliding mode with super-twisting, fed by the F/T sensor (METHOD.md 6)",
           "DISMC_LAW", _SENSOR_FED, "DISMC (F/T sensor)"),
    _pd("pd", "joint PD with gravity feed-forward holding the start pose (the safety layer's hold law with settable "
        "stiffness and damping, on the motor encoder)", "joint PD"),
    _paper("pd-estimator", "the method's joint PD (JointPD: kp/kd, gravity and inertia feed-forward) holding the "
           "start pose, the proposed torque and force estimate logged, not acted on", "PD_ESTIMATOR_LAW",
           Estimation(torque=True, f_ext="estimate"), "joint PD + estimate"),
)

_BY_NAME: dict[str, ControllerSpec] = {s.name: s for s in BUILTIN}
_LOADED: dict[str, ControllerSpec] = {}  # plugins, loaded once per process


# =============================================================================== lookups


def builtin_names() -> tuple[str, ...]:
    return tuple(_BY_NAME)


def plugin_names() -> tuple[str, ...]:
    """Names registered in the entry-point group (not loaded), built-in names left out, sorted."""
    return tuple(name for name in plugins.names(ENTRY_POINT_GROUP) if name not in _BY_NAME)


def names() -> tuple[str, ...]:
    """Every registered name: the built-ins, then the installed plugins'."""
    return builtin_names() + plugin_names()


def interaction_names() -> tuple[str, ...]:
    """The built-in interaction controllers (their chain reaches the intention): what the
    comparison experiment runs by default."""
    return tuple(s.name for s in BUILTIN if s.estimation.intention)


def help_text() -> str:
    """The --controller option's help: every built-in name, and the plugins' ways in."""
    return (f"{' | '.join(builtin_names())}, an installed plugin's name (entry-point group {ENTRY_POINT_GROUP}) "
            "or MODULE:ATTR of a controller class or ControllerSpec.")


def _known() -> str:
    return f"known: {', '.join(names())}; or MODULE:ATTR"


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def spec(name: str, where: str | None = None) -> ControllerSpec:
    """The entry registered as `name`: a built-in, an installed plugin (loaded now) or a
    MODULE:ATTR path (imported now). `where` starts the messages (default "controller 'NAME'";
    the CLI gives "--controller 'NAME'"). ConfigError, one line, for a name of a wrong form, an
    unknown name and a plugin that fails to load."""
    from mrm_hil.config import controller_name_problem

    where = where or f"controller {name!r}"
    problem = controller_name_problem(name)
    if problem:
        raise ConfigError(f"{where}: {problem} ({_known()})")
    found = _BY_NAME.get(name) or _LOADED.get(name)
    if found is None and name.startswith(INJECTED_PREFIX):
        raise ConfigError(f"{where}: an injected controller's name (given to the Session by code, not built by the "
                          f"registry): nothing can rebuild it")
    if found is None:
        found = _from_path(name, where) if ":" in name else _from_entry_point(name, where)
        _LOADED[name] = found
    return found


def _from_path(name: str, where: str) -> ControllerSpec:
    module_name, _, attr = name.partition(":")
    try:
        obj = importlib.import_module(module_name)
    except Exception as e:
        raise ConfigError(f"{where}: cannot import module {module_name}: {_one_line(e)}") from e
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as e:
            raise ConfigError(f"{where}: module {module_name} has no attribute {attr}") from e
    return _as_spec(name, obj, where)


def _from_entry_point(name: str, where: str) -> ControllerSpec:
    try:
        entry_point = plugins.find_entry_point(ENTRY_POINT_GROUP, name)
    except plugins.AmbiguousEntryPoint as e:
        raise ConfigError(f"{where}: registered more than once in {ENTRY_POINT_GROUP}: {', '.join(e.targets)}") from None
    if entry_point is None:
        raise ConfigError(f"{where}: unknown controller ({_known()})")
    try:
        obj = entry_point.load()
    except Exception as e:
        raise ConfigError(f"{where}: plugin {entry_point.value} failed to load: {_one_line(e)}") from e
    return _as_spec(name, obj, f"{where} ({entry_point.value})")


def _is_gains_model(obj) -> bool:
    from pydantic import BaseModel

    return isinstance(obj, type) and (dataclasses.is_dataclass(obj) or issubclass(obj, BaseModel))


def _as_spec(name: str, obj, where: str) -> ControllerSpec:
    if isinstance(obj, ControllerSpec):
        return dataclasses.replace(obj, name=name)
    if not callable(obj):
        raise ConfigError(f"{where}: is a {type(obj).__name__}, neither a controller class nor a ControllerSpec")
    gains = getattr(obj, "Gains", None)
    if gains is not None and not _is_gains_model(gains):
        raise ConfigError(f"{where}: its Gains is not a dataclass or pydantic model")
    estimation = getattr(obj, "estimation", None)
    if estimation is not None and not isinstance(estimation, Estimation):
        raise ConfigError(f"{where}: its estimation is not a mrm_hil.control.registry.Estimation")

    def factory(profile: Profile, calibration=None, emulated: bool | None = None):
        if gains is None:
            return obj(profile)
        return obj(profile, model_gains(profile, name, gains))

    doc = (getattr(obj, "__doc__", None) or "").strip().splitlines()
    return ControllerSpec(name=name, description=doc[0] if doc else f"plugin {name}", gains=gains, factory=factory,
                          estimation=estimation or Estimation(), label=str(getattr(obj, "label", "") or ""))


# =============================================================================== gains models


def _model_defaults(model) -> dict[str, Any]:
    """field -> default of a gains model (dataclass or pydantic); a field without one is required."""
    if dataclasses.is_dataclass(model):
        out = {}
        for f in dataclasses.fields(model):
            if f.default is not dataclasses.MISSING:
                out[f.name] = f.default
            elif f.default_factory is not dataclasses.MISSING:
                out[f.name] = f.default_factory()
            else:
                out[f.name] = None
        return out
    return {key: (None if f.is_required() else f.get_default(call_default_factory=True))
            for key, f in model.model_fields.items()}


def model_gains(profile: Profile, name: str, model):
    """The gains model built from the profile's [controllers.NAME] table over its defaults; an
    unknown key or a value it refuses is a ConfigError naming controllers.NAME(.key)."""
    defaults = _model_defaults(model)
    table = profile.controllers.get(name, {})
    unknown = sorted(set(table) - set(defaults))
    if unknown:
        raise ConfigError(f"profile {profile.name}: controllers.{name}.{unknown[0]}: unknown gain "
                          f"(known: {', '.join(sorted(defaults)) or 'none'})")
    values = {k: v for k, v in {**defaults, **table}.items() if v is not None or k in table}
    try:
        return model(**values)
    except (TypeError, ValueError) as e:  # pydantic's ValidationError is a ValueError
        raise ConfigError(f"profile {profile.name}: controllers.{name}: {_one_line(e)}") from e


# =============================================================================== profile and session


def check_profile(profile: Profile) -> None:
    """ConfigError unless the registry knows control.controller and every [controllers.NAME]."""
    spec(profile.control.controller, f"profile {profile.name}: control.controller {profile.control.controller!r}")
    for key in profile.controllers:
        spec(key, f"profile {profile.name}: controllers.{key}")


def load_profile(name_or_path) -> Profile:
    """:func:`mrm_hil.config.load_profile`, then :func:`check_profile`: the loader of every command
    that runs or checks a controller (config alone can check only the names' form)."""
    from mrm_hil import config

    profile = config.load_profile(name_or_path)
    check_profile(profile)
    return profile


def check(name: str, profile: Profile, where: str | None = None) -> ControllerSpec:
    """What building `name` for the profile would refuse, before anything runs (a calibration):
    an unknown name, an arm it cannot drive, a bad [controllers.NAME] table. Returns the entry."""
    entry = spec(name, where)
    check_profile(profile)
    entry.check_profile(profile)
    return entry


def build(name: str, profile: Profile, calibration=None, *, emulated: bool | None = None) -> Controller:
    """The controller registered as `name` for the profile (the session's controller). A plugin
    whose factory fails, or whose object lacks the Controller interface, is a ConfigError naming it."""
    entry = spec(name)
    check_profile(profile)
    if name in _BY_NAME:
        return entry.factory(profile, calibration, emulated)
    try:
        controller = entry.factory(profile, calibration, emulated)
    except MrmHilError:
        raise
    except Exception as e:
        raise ConfigError(f"controller {name!r}: building it failed: {_one_line(e)}") from e
    missing = [m for m in ("reset", "update", "log_fields", "log_values") if not callable(getattr(controller, m, None))]
    if missing:
        raise ConfigError(f"controller {name!r}: {type(controller).__name__} lacks {', '.join(missing)} "
                          "(mrm_hil.control.registry.Controller)")
    return controller


def injected_name(controller) -> str:
    """The name the log records for a controller given to the Session: its `name`, else
    injected:<class>."""
    name = getattr(controller, "name", None)
    return name if isinstance(name, str) and name else f"{INJECTED_PREFIX}{type(controller).__name__}"


def controller_gains(profile: Profile) -> dict[str, list[Gain]]:
    """Every built-in controller's gains for `profile` (and those of any other controller the
    profile names), as `run --controller NAME` resolves them, refusing what run refuses (the
    ConfigError of run for a bad [controllers.NAME] table): `profile check` and docs/PROFILE.md."""
    check_profile(profile)
    entries = list(BUILTIN)
    for name in (profile.control.controller, *profile.controllers):
        if name not in _BY_NAME and all(e.name != name for e in entries):
            entries.append(spec(name))
    return {e.name: e.gain_rows(profile) for e in entries}

"""Bad input never ends in a traceback (issue 14, item 4): a bad profile, option, fault spec or
path is one line on stderr with a documented exit code (README "Exit codes": 2 arguments or
profile, 3 bus, 5 log or an output that cannot be written), refused before a session starts.

Every command runs through the console entry point, mrm_hil.cli.main(), in this process: typer's
CliRunner catches whatever a command raises (its "Traceback" never reaches the output), and its
usage errors are typer's multi-line boxes, not main()'s one line. Here an exception other than
SystemExit propagates out of cli() and fails the test with its traceback.

The first half: one case for each input of the issue, each of which failed before (a traceback,
a wrong exit code, or accepted). The second half: properties over profile fields, the options
of run, emulate, plot, export, inspect and bench, and fault specs. Their inputs are all bad (a
valid one would start a session): a bad input that got through would show as a session that
ran, i.e. exit code 0.
"""

from __future__ import annotations

import io
import itertools
import json
import math
import os
import re
import sys
import warnings
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from unittest import mock

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mrm_hil.cli import main
from mrm_hil.config import Profile, load_profile
from _session_logs import make_lockstep_log

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
MRM2_TOML = (resources.files("mrm_hil.profiles") / "mrm2.toml").read_text()
MRM2 = load_profile("mrm2").model_dump(mode="json")


@dataclass
class Outcome:
    code: int
    stdout: str
    stderr: str

    @property
    def lines(self) -> list[str]:
        return self.stderr.splitlines()


def cli(*args: str) -> Outcome:
    """`mrm-hil ARGS` through main(), in this process; any exception but SystemExit propagates.
    A warning counts as the stderr line the CLI would print for it (pytest would hide it)."""
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with mock.patch.object(sys, "argv", ["mrm-hil", *map(str, args)]), redirect_stdout(out), redirect_stderr(err), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            main()
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    shown = "".join(f"{w.filename}:{w.lineno}: {w.category.__name__}: {w.message}\n" for w in caught)
    return Outcome(code, out.getvalue(), err.getvalue() + shown)


def refused(o: Outcome, codes=(2,), *texts: str) -> str:
    """The one line of a refusal, checked: its code, one line on stderr, the texts it names."""
    assert o.code in codes, f"exit {o.code} (wanted {codes}); stderr: {o.stderr!r}; stdout tail: {o.stdout[-300:]!r}"
    assert len(o.lines) == 1, f"{len(o.lines)} lines on stderr: {o.stderr!r}"
    line = o.lines[0]
    assert line.startswith("mrm-hil: error: "), line
    for text in texts:
        assert text in line, f"{text!r} not in {line!r}"
    return line


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    """Paths of every kind a bad path argument is made of."""
    root = tmp_path_factory.mktemp("bad-input")
    a_file = root / "a-file"
    a_file.write_text("not a folder\n")
    empty = root / "empty.mcap"
    empty.write_bytes(b"")
    garbage = root / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + os.urandom(64))
    return {"root": root, "file": a_file, "empty": empty, "garbage": garbage}


@pytest.fixture(scope="module")
def read_only(tmp_path_factory):
    """A folder nobody may create files in: chmod 555, or sysfs for root (root passes every
    permission check, sysfs still refuses new files and folders)."""
    if os.geteuid() != 0:
        folder = tmp_path_factory.mktemp("read-only")
        folder.chmod(0o555)
        yield folder
        folder.chmod(0o755)
    else:
        folder = Path("/sys")
        probe = folder / "mrm-hil-probe"
        try:
            probe.mkdir()
        except OSError:
            yield folder
        else:
            probe.rmdir()
            pytest.skip("no read-only folder here (root, and /sys accepts folders)")


@pytest.fixture(scope="module")
def free_port():
    """A UDP port the kernel calls free now (a refused emulate never opens it)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def session_log(tmp_path_factory):
    return make_lockstep_log(tmp_path_factory, "test-bad-input-log", 0.2)


def _profile_file(folder: Path, name: str, change) -> Path:
    data = json.loads(json.dumps(MRM2))
    change(data)
    path = folder / f"{name}.json"
    path.write_text(json.dumps(data))
    return path


def _set(path: str, value):
    def change(data):
        *head, last = path.split(".")
        node = data
        for key in head:
            node = node[int(key)] if isinstance(node, list) else node[key]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return change


RUN = ("--lockstep", "--controller", "pd", "--duration", "0.05")  # what a refused run would have run


# ============================================================================ the cases


@pytest.mark.parametrize("duration", ["inf", "1e308"])
def test_run_refuses_an_endless_duration(places, duration):
    o = cli("run", "mrm2", "--lockstep", "--duration", duration, "--log", places["root"] / "endless.mcap")
    refused(o, (2,), "--duration", "at most 604800 s")


def test_run_refuses_a_negative_seed(places):
    refused(cli("run", "mrm2", *RUN, "--seed", "-1", "--log", places["root"] / "seed.mcap"), (2,), "--seed -1", ">= 0")


@pytest.mark.parametrize("where", ["proc", "under-a-file", "read-only"])
def test_run_refuses_a_log_it_cannot_create(places, read_only, where):
    log = {"proc": Path("/proc/no-such-folder/a.mcap"), "under-a-file": places["file"] / "a.mcap",
           "read-only": read_only / "sub" / "a.mcap"}[where]
    line = refused(cli("run", "mrm2", *RUN, "--log", log), (5,), str(log))
    if where == "under-a-file":
        assert f"{places['file']} is a file" in line


@pytest.mark.parametrize("where", ["a-file", "under-a-file", "read-only"])
def test_plot_refuses_an_out_folder_it_cannot_create(places, read_only, session_log, where):
    out = {"a-file": places["file"], "under-a-file": places["file"] / "figs", "read-only": read_only / "figs"}[where]
    refused(cli("plot", session_log, "--out", out), (5,), f"figures to {out}")


def test_plot_help_is_help():
    o = cli("plot", "--help")
    assert o.code == 0 and "--field" in o.stdout and o.stderr == ""


def test_experiment_refuses_a_read_only_out(read_only):
    refused(cli("experiment", "mrm2", "--duration", "0.1", "--out", read_only / "exp"), (5,), str(read_only / "exp"))


def test_emulate_refuses_truth_under_proc(free_port):
    truth = Path("/proc/no-such-folder/truth.mcap")
    o = cli("emulate", "mrm2", "--bus", f"udp_multicast:239.74.163.77:{free_port}", "--duration", "0.2", "--truth", truth)
    refused(o, (5,), f"truth log {truth}")


def test_emulate_refuses_the_in_process_virtual_bus():
    # a separate process on python-can's virtual bus runs alone: nothing else can reach it
    # (--duration only keeps the code before this change from running until stopped)
    refused(cli("emulate", "mrm2", "--duration", "0.2"), (2,), "--bus", "virtual")
    refused(cli("emulate", "mrm2", "--bus", "virtual:x", "--duration", "0.2"), (2,), "--bus virtual:x")


def test_bench_refuses_a_negative_soak():
    # the other options only keep the code before this change quick
    o = cli("bench", "--soak", "-5", "--duration", "0.1", "--lockstep-s", "0", "--wake-cycles", "10", "--buses", "virtual")
    refused(o, (2,), "--soak -5")


@pytest.mark.parametrize("args, text", [
    (("--lockstep", "no-such-profile"), "profile no-such-profile"),
    (("--lockstep", "mrm2", "--lockstep-s", "0"), "--lockstep-s: 0: a sampled run needs some simulated time"),
    (("--lockstep", "mrm2", "--controller", "nope"), "controller 'nope': unknown controller"),
    (("--lockstep", " , "), "--lockstep: give at least one profile"),
], ids=["profile", "no-time", "controller", "empty"])
def test_bench_lockstep_profile_refuses_bad_options_before_it_measures(args, text):
    refused(cli("bench", *args), (2,), text)


@pytest.mark.parametrize("args, text", [
    (("--vary", "nonsense"), "--vary 'nonsense': expected PATH=V1,V2,..."),
    (("--profile", "mrm2", "--vary", "human.nope=1,2", "--no-ray"), "vary.human.nope: the profile has no field 'nope'"),
    (("--no-ray",), "sweep: give a SPEC or --profile"),
    (("--profile", "mrm2", "--no-ray", "--workers", "2"), "--workers 2 with --no-ray"),
    (("no-such-spec.toml",), "sweep SPEC no-such-spec.toml: no such file"),
], ids=["vary-form", "vary-field", "nothing", "workers", "spec-file"])
def test_sweep_refuses_bad_input_before_any_session(args, text):
    refused(cli("sweep", *args), (2,), text)


@pytest.mark.parametrize("option", ["--lockstep-profiles", "--session-profile"])
def test_bench_refuses_an_unknown_profile_before_it_measures(option):
    o = cli("bench", option, "no-such-profile", "--duration", "0.1", "--wake-cycles", "10", "--buses", "virtual")
    refused(o, (2,), f"{option}: profile no-such-profile")


@pytest.mark.parametrize("name, change, texts", [
    ("tiny-link", _set("arm.link_length_m", [1e-9, 0.3]), ("joints.0", "diverges")),
    ("huge-link", _set("arm.link_length_m", [1e9, 0.3]), ("arm:", "torque cap")),
    ("negative-emulator-seed", _set("emulator.seed", -1), ("emulator.seed",)),
    ("bool-node-id", _set("joints.0.node_id", True), ("joints.0.node_id", "valid integer")),
    ("safe-above-hard-limit", _set("safety.force_safe_n", 50.0), ("safety.force_safe_n", "below force_hard_limit_n")),
    ("name-with-dots", _set("name", "../elsewhere"), ("name: '../elsewhere'",)),
    ("name-with-slash", _set("name", "a/b"), ("name: 'a/b'",)),
    ("gear-ratio-1", lambda d: [j.update(gear_ratio=1.0) for j in d["joints"]], ("gear_ratio: 1 is too low", "integrate")),
])
def test_profile_values_are_refused(places, name, change, texts):
    path = _profile_file(places["root"], name, change)
    refused(cli("profile", "check", path), (2,), f"profile {path}", *texts)


@pytest.mark.parametrize("depth", [50, 100_000])  # within the parsers' recursion limit, and beyond
def test_a_deeply_nested_profile_is_refused(places, depth):
    path = places["root"] / f"deep-{depth}.json"
    path.write_text('{"name": "mrm2", "controllers": ' + "[" * depth + "]" * depth + "}")
    refused(cli("profile", "check", path), (2,), "nested deeper")


@pytest.mark.parametrize("name, table", [("pd", {"bogus_gain": 1.0}), ("proposed", {"kp": 1.0})])
def test_profile_check_refuses_the_gains_run_refuses(places, name, table):
    from mrm_hil.control.factory import make_controller
    from mrm_hil.errors import ConfigError

    path = _profile_file(places["root"], f"gains-{name}", _set("controllers", {name: table}))
    with pytest.raises(ConfigError) as run_says:  # what `run --controller NAME` refuses it with
        make_controller(name, load_profile(path))
    line = refused(cli("profile", "check", path), (2,), "unknown gain")
    assert line == f"mrm-hil: error: {run_says.value}"


@pytest.mark.parametrize("spec, key", [("babble:rate=inf", "rate"), ("encoder-jump:size=inf", "size"),
                                       ("module-fault:code=999", "code")])
def test_bad_fault_values_are_refused(places, spec, key):
    refused(cli("run", "mrm2", *RUN, "--fault", spec, "--log", places["root"] / "fault.mcap"), (2,), repr(spec), key)
    path = _profile_file(places["root"], "fault", _set("emulator.faults", [spec]))
    refused(cli("profile", "check", path), (2,), "emulator.faults", key)


def test_the_gear_ratio_bound_is_where_the_plant_diverges():
    """The stability bound the profile check refuses below (mrm2: 1.72, RK4 at 0.2 ms, stiffest
    drives) lies just above where the emulated plant really blows up: falling freely from the
    start pose, gear ratio 1.6 is NaN within 2 s, 1.8 stays finite for 2 s."""
    from mrm_hil.emulator.build import true_plant_params
    from mrm_hil.emulator.integrity import profile_plant_problem
    from mrm_hil.emulator.plant import Plant

    mrm2 = load_profile("mrm2")

    def geared(g: float) -> Profile:
        return mrm2.model_copy(update={"joints": tuple(j.model_copy(update={"gear_ratio": g}) for j in mrm2.joints)})

    def falls_finite(g: float) -> bool:
        p = geared(g)
        plant = Plant(true_plant_params(p), tuple(p.arm.start_pose_rad))
        for _ in range(2000):
            plant.advance(1e-3, (0.0, 0.0), (False, False))
            if not all(math.isfinite(v) for v in plant.q_rad + plant.theta_m_d_rad_s):
                return False
        return True

    problem = profile_plant_problem(geared(1.6))
    assert problem and float(re.search(r"gear ratios >= ([0-9.]+)", problem).group(1)) == pytest.approx(1.72, abs=0.02)
    assert profile_plant_problem(geared(1.8)) is None
    assert not falls_finite(1.6) and falls_finite(1.8)


# ============================================================================ properties


def _schema_leaves(schema: dict, node, path: tuple, defs: dict):
    """(path, schema, value) of every value of the resolved profile, tables and arrays included."""
    nullable = False
    if "anyOf" in schema:
        options = [s for s in schema["anyOf"] if s.get("type") != "null"]
        nullable = len(options) < len(schema["anyOf"])
        schema = options[0]
    if "$ref" in schema:
        schema = {**defs[schema["$ref"].rsplit("/", 1)[1]], **{k: v for k, v in schema.items() if k != "$ref"}}
    schema = {**schema, "nullable": nullable}
    yield path, schema, node
    if schema.get("type") == "object" and "properties" in schema and isinstance(node, dict):
        for key, sub in schema["properties"].items():
            if key in node:
                yield from _schema_leaves(sub, node[key], path + (key,), defs)
    elif schema.get("type") == "array" and isinstance(node, list):
        for i, value in enumerate(node):
            yield from _schema_leaves(schema.get("items", {}), value, path + (i,), defs)


_SCHEMA = Profile.model_json_schema()
LEAVES = list(_schema_leaves(_SCHEMA, MRM2, (), _SCHEMA["$defs"]))[1:]

# values the emulated plant cannot integrate or carry (its own checks, not the schema's bounds)
_PHYSICS = {
    "tiny": (1e-300, 1e-12),
    # (a light upper arm under a forearm is fine: only the outer link's own inertia may not vanish)
    "tiny_paths": [r"arm\.link_length_m\.\d", r"arm\.link_mass_kg\.1", r"joints\.\d\.motor_inertia_kg_m2"],
    "huge": (1e12, 1e300, 1.7e308),
    # (not k_f0 alone: the wave generator's compliance in series keeps the drive soft enough)
    "huge_paths": [r"arm\.link_length_m\.\d", r"arm\.link_mass_kg\.\d",
                   r"joints\.\d\.friction\.viscous_nm_s_per_rad", r"emulator\.structural_damping_nm_s_per_rad",
                   r"arm\.link_viscous_nm_s_per_rad", r"human\.stiffness_n_per_m", r"human\.damping_ns_per_m"],
}
_BAD_NAMES = ["../elsewhere", "a/b", "", ".hidden", "-rf", "x" * 65, "two words"]


def _bad_values(path: tuple, schema: dict, value) -> list:
    """Values that no profile may hold at `path`."""
    text = ".".join(map(str, path))
    kind = schema.get("type")
    out: list = [{"nested": {"table": 1}}]
    if not schema["nullable"]:
        out.append(None)
    if kind in ("number", "integer"):
        out += ["1", "", True, [value], math.inf, -math.inf, math.nan]
        if kind == "integer":
            out += [1.5, float(value)]
        lo = schema.get("minimum", schema.get("exclusiveMinimum"))
        hi = schema.get("maximum", schema.get("exclusiveMaximum"))
        step = 1 if kind == "integer" else None
        if "exclusiveMinimum" in schema:
            out.append(schema["exclusiveMinimum"])
        if "exclusiveMaximum" in schema:
            out.append(schema["exclusiveMaximum"])
        if lo is not None:
            out += [lo - (step or max(1.0, abs(lo))), -10**30 if kind == "integer" else -1e300]
        if hi is not None:
            out += [hi + (step or max(1.0, abs(hi))), 10**30 if kind == "integer" else 1e300]
        for size in ("tiny", "huge"):
            if any(re.fullmatch(p, text) for p in _PHYSICS[f"{size}_paths"]):
                out += list(_PHYSICS[size])
    elif kind == "boolean":
        out += [1, 0, "true", [value]]
    elif kind == "string":
        out += [1, 1.5, True, [value]]
        if "enum" in schema:
            out += ["sideways", str(value).upper()]
        if text == "name":
            out += _BAD_NAMES
        if re.fullmatch(r"emulator\.faults\.\d+", text):
            out += ["meteor", "babble:rate=inf"]
    elif kind == "array":
        out += [1.0, "x", [[v] for v in value] or [[1.0]]]
        if value and text not in ("emulator.faults",):
            out += [value[:-1], value + value[-1:]]
        if text == "emulator.faults":
            out += [["module-fault:code=999"], ["drop-feedback:joint=3"]]
    elif kind == "object":
        out += [1.0, "x", [value]]
    return out


BAD_PROFILE_CHANGES = [(path, bad) for path, schema, value in LEAVES for bad in _bad_values(path, schema, value)]
_OBJECT_PATHS = [path for path, schema, _ in LEAVES if schema.get("type") == "object" and path[-1:] != ("controllers",)]


def _changed(path: tuple, value) -> dict:
    data = json.loads(json.dumps(MRM2))
    *head, last = path
    node = data
    for key in head:
        node = node[key]
    node[last] = value
    return data


@st.composite
def bad_profiles(draw) -> str:
    """JSON text of a profile with one bad value (wrong type, out of range, non-finite, a physics
    the plant cannot integrate, nested, an unknown key or controller, a bad name, fault or table)."""
    how = draw(st.sampled_from(["value", "value", "value", "unknown key", "nested", "controllers"]))
    if how == "value":
        path, bad = draw(st.sampled_from(BAD_PROFILE_CHANGES))
        return json.dumps(_changed(path, bad))
    if how == "unknown key":
        path = draw(st.sampled_from([(), *_OBJECT_PATHS]))
        data = json.loads(json.dumps(MRM2))
        node = data
        for key in path:
            node = node[key]
        node[draw(st.sampled_from(["gear_ratoi", "extra", "Name", "rate"]))] = 1.0
        return json.dumps(data)
    if how == "nested":
        path = draw(st.sampled_from([p for p, _, _ in LEAVES]))
        depth = draw(st.integers(7, 5000))
        return json.dumps(_changed(path, "@@nest@@")).replace('"@@nest@@"', "[" * depth + "]" * depth)
    name = draw(st.sampled_from(["proposed", "drc", "dismc", "pd", "nosuch", ""]))
    key = draw(st.sampled_from(["kp", "bogus", "stiffness", "K"]))
    value = draw(st.sampled_from([1.0, math.inf, math.nan, "1", True]))
    return json.dumps(_changed(("controllers",), {name: {key: value}}))


@FAST
@given(text=bad_profiles())
def test_property_a_bad_profile_is_one_line_exit_2(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("p") / "bad.json"
    path.write_text(text)
    refused(cli("profile", "check", path), (2,), "profile ")


_TOML_VALUE = re.compile(r"^(\w+) = (\S.*?)(\s+#.*)?$", re.M)
_TOML_LINES = [m for m in _TOML_VALUE.finditer(MRM2_TOML) if not m.group(2).startswith("{")]


@FAST
@given(line=st.sampled_from(_TOML_LINES), data=st.data())
def test_property_a_bad_toml_value_is_one_line_exit_2(tmp_path_factory, line, data):
    value = line.group(2)
    if value.startswith('"'):
        bad = ["1", "true", "[ \"a\" ]", "{ a = 1 }"]
    elif value in ("true", "false"):
        bad = ["1", '"true"', "[ true ]"]
    elif value.startswith("["):
        bad = ["1.0", '"x"', "[ [ 1.0 ] ]", "[ ]"]
    else:
        bad = ["true", '"1"', "[ 1.0 ]", "{ a = 1.0 }", "inf", "-inf", "nan", "1e400"]
    text = MRM2_TOML[: line.start(2)] + data.draw(st.sampled_from(bad)) + MRM2_TOML[line.end(2):]
    path = tmp_path_factory.mktemp("t") / "bad.toml"
    path.write_text(text)
    refused(cli("profile", "check", path), (2,), "profile ")


_FLOAT_KEYS = ("at", "duration", "rate", "size")
_INT_KEYS = ("joint", "count")


@st.composite
def bad_fault_specs(draw) -> str:
    from mrm_hil.drivers.mrmcan.codec import FaultCode
    from mrm_hil.fault_specs import FaultKind

    kinds = [k.value for k in FaultKind]
    how = draw(st.sampled_from(["kind", "item", "float", "int", "code"]))
    if how == "kind":
        return draw(st.text(min_size=0, max_size=12).filter(lambda t: t.partition(":")[0].strip() not in kinds))
    kind = draw(st.sampled_from(kinds))
    if how == "item":
        item = draw(st.sampled_from(["nokey", "=1", "speed=1", "at", "at==1", "AT=1", "joint:1"]))
    elif how == "float":
        item = f"{draw(st.sampled_from(_FLOAT_KEYS))}={draw(st.sampled_from(['inf', '-inf', 'nan', '-1', '1e400', 'x', '', '1,5']))}"
    elif how == "int":
        item = f"{draw(st.sampled_from(_INT_KEYS))}={draw(st.sampled_from(['0', '-1', '1.5', 'x', '', 'inf', '3']))}"
        if item.endswith("=3") and item.startswith("count"):
            item = "joint=3"  # mrm2 has 2 joints
    else:
        codes = {int(c) for c in FaultCode if c is not FaultCode.NONE}
        item = f"code={draw(st.integers(-10**6, 10**6).filter(lambda c: c not in codes))}"
    return f"{kind}:{item}"


@FAST
@given(spec=bad_fault_specs())
def test_property_a_bad_fault_spec_is_refused_before_the_session(tmp_path_factory, spec):
    log = tmp_path_factory.mktemp("f") / "s.mcap"
    refused(cli("run", "mrm2", *RUN, "--fault", spec, "--log", log), (2,), "--fault")
    assert not log.exists()


NUMBERS = ["inf", "-inf", "nan", "x", "", "1e400"]
_fresh = itertools.count()  # an output of its own per call: a bad input let through must not hit "exists"


def _bad_path_kinds(places, read_only, suffix: str) -> list[Path]:
    return [places["file"] / f"x{suffix}", places["file"] / "sub" / f"x{suffix}", Path(f"/proc/no-such/x{suffix}"),
            read_only / "sub" / f"x{suffix}"]


def _option_cases(places, read_only, log: Path | None, udp_port: int | None) -> dict:
    """command -> (the arguments a refused call would have run with, {option: bad values},
    exit codes that option's refusal may have)."""
    root = places["root"]
    n = next(_fresh)
    bad_log_paths = _bad_path_kinds(places, read_only, ".mcap") + [root, read_only / "x.mcap"]
    bad_logs = [root / "missing.mcap", root, places["empty"], places["garbage"], places["file"]]
    cases = {
        "run": (["run", "mrm2", *RUN, "--log", root / f"run-{n}.mcap"], {
            "--duration": NUMBERS + ["0", "-1", "1e308", "604801"],
            "--rate": NUMBERS + ["0", "5", "4001", "-1"],
            "--spin-window": NUMBERS + ["-1", "1"],
            "--seed": ["-1", "-99999999999999999999", "1.5", "x", ""],
            "--controller": ["nope", "", "PD"],
            "--log": bad_log_paths,
            "--fifo": ["0", "100", "x"],
            "--cpu": ["-1", "x"],
        }),
        "plot": (["plot", log, "--out", root / f"figs-{n}"], {
            "LOG": bad_logs,
            "--out": _bad_path_kinds(places, read_only, "") + [places["file"]],
            "--field": ["", "nosuch", "q_rad[99]", "/nosuch.q_rad", "[", "q_rad[", "/cycle.nosuch"],
            "--topic": ["/nosuch", "cycle"],
            "--figure": ["", "nosuch", "Position"],
            "--truth": bad_logs,
        }),
        "export": (["export", log, "--format", "csv", "--out", root / f"x-{n}.csv"], {
            "LOG": bad_logs,
            "--format": ["", "xls", "CSV2"],
            "--topic": ["/nosuch", "cycle"],
            "--direction": ["", "sideways"],
            "--time": ["", "moon"],
            "--out": _bad_path_kinds(places, read_only, ".csv") + [root, log],
        }),
        "inspect": (["inspect", log], {"LOG": bad_logs, "--truth": bad_logs}),
        "bench": (["bench", "--duration", "0.05", "--lockstep-s", "0", "--wake-cycles", "5", "--buses", "virtual"], {
            "--duration": NUMBERS + ["0", "-1", "1e308"],
            "--soak": NUMBERS + ["-5", "1e308"],
            "--lockstep-s": NUMBERS + ["-1"],
            "--wake-cycles": ["0", "-1", "x", "1.5"],
            "--port": ["0", "-1", "65535", "70000", "x"],
            "--buses": ["", ",", "can", "virtual,x"],
            "--controller": ["nope", ""],
            "--soak-controller": ["nope"],
            "--soak-profile": ["nosuch", places["garbage"], root],
            "--soak-rate": NUMBERS + ["0", "-1", "5"],
            "--spin-window": NUMBERS + ["-1", "1"],
            "--out": _bad_path_kinds(places, read_only, ".jsonl") + [root],
        }),
    }
    if udp_port is not None:
        cases["emulate"] = (["emulate", "mrm2", "--bus", f"udp_multicast:239.74.163.78:{udp_port}", "--duration", "0.05"], {
            "--duration": NUMBERS + ["0", "-1", "1e308"],
            "--rate": NUMBERS + ["0", "5", "-1"],
            "--seed": ["-1", "1.5", "x"],
            "--fault": ["meteor", "babble:rate=inf", "module-fault:code=999", "drop-feedback:joint=3"],
            "--truth": _bad_path_kinds(places, read_only, ".mcap") + [root],
            "--bus": ["virtual", "virtual:x", ":x"],
            "--fifo": ["0", "100"],
            "--cpu": ["-1"],
        })
    return cases


def _with(args: list, option: str, value) -> list:
    """args with one option (or the LOG argument) set to value."""
    args = list(args)
    if option == "LOG":
        args[1] = value
    elif option in args:
        args[args.index(option) + 1] = value
    else:
        args += [option, value]
    return args


def _option_property(command: str, places, read_only, session_log, udp_port, data) -> None:
    base, options = _option_cases(places, read_only, session_log, udp_port)[command]
    option = data.draw(st.sampled_from(sorted(options)), label="option")
    value = data.draw(st.sampled_from(options[option]), label="value")
    # a bad --bus is a bus error (3); every other bad option an argument (2) or an output (5)
    refused(cli(*_with(base, option, value)), (2, 3) if option == "--bus" else (2, 5))


@pytest.mark.parametrize("command", ["run", "plot", "export", "inspect", "bench"])
@FAST
@given(data=st.data())
def test_property_a_bad_option_is_one_line(places, read_only, session_log, command, data):
    _option_property(command, places, read_only, session_log, None, data)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_property_a_bad_emulate_option_is_one_line(places, read_only, session_log, free_port, data):
    _option_property("emulate", places, read_only, session_log, free_port, data)

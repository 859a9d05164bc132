"""The controller registry (mrm_hil/control/registry.py): the one table of controller names, and the
plugins it finds (a MODULE:ATTR path, the entry-point group mrm_hil.controllers). A controller
defined in tests/ (tests/_plugin_controller.py) runs from the CLI, its log names it, replay
rebuilds it bit for bit; what the registry cannot build is refused with one line, exit 2."""

from __future__ import annotations

import ast
import io
import json
import os
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from unittest import mock

import pytest

from mrm_hil.cli import main
from mrm_hil.config import load_profile
from mrm_hil.control import registry
from mrm_hil.errors import ConfigError
from mrm_hil.log import open_log

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
PLUGIN = "_plugin_controller:HoldStill"


def _subprocess_cli(*args, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return subprocess.run([sys.executable, "-m", "mrm_hil.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def _cli(*args) -> tuple[int, str, list[str]]:
    """`mrm-hil ARGS` through main() in this process (tests/ is on sys.path): (exit code, stdout,
    stderr lines)."""
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with mock.patch.object(sys, "argv", ["mrm-hil", *map(str, args)]), redirect_stdout(out), redirect_stderr(err):
        try:
            main()
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    return code, out.getvalue(), err.getvalue().splitlines()


def _one_line_exit_2(code: int, lines: list[str], *texts: str) -> str:
    assert code == 2, (code, lines)
    assert len(lines) == 1, lines
    assert lines[0].startswith("mrm-hil: error: "), lines[0]
    for text in texts:
        assert text in lines[0], (text, lines[0])
    return lines[0]


# ============================================================================ a plugin from the CLI


def test_a_module_attr_controller_runs_is_logged_inspected_and_replays_bit_for_bit(tmp_path):
    log = tmp_path / "plugin.mcap"
    done = _subprocess_cli("run", "mrm2", "--lockstep", "--duration", "0.5", "--controller", PLUGIN, "--log", log,
                           "--json", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1])["state"] == "stopped"
    assert open_log(log).session["controller"] == PLUGIN
    code, out, _ = _cli("inspect", log, "--json")
    assert code == 0 and json.loads(out)["controller"] == PLUGIN
    # a fresh process imports the plugin again from PYTHONPATH and replays it
    done = _subprocess_cli("replay", log, "--json", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout)
    assert report["identical"] is True and report["controller"] == PLUGIN
    assert report["cycles_replayed"] == report["cycles_logged"] > 500


def test_a_plugins_gains_come_from_its_table(mrm2):
    p = mrm2.with_overrides(controllers={PLUGIN: {"stiffness_nm_per_rad": 123.0}})
    ctrl = registry.build(PLUGIN, p)
    assert (ctrl.gains.stiffness_nm_per_rad, ctrl.gains.damping_nm_s_per_rad) == (123.0, 12.0)
    rows = registry.controller_gains(p)[PLUGIN]
    assert [(g.key, g.value, g.source) for g in rows] == [("stiffness_nm_per_rad", 123.0, "profile"),
                                                           ("damping_nm_s_per_rad", 12.0, "default")]
    with pytest.raises(ConfigError, match=r"controllers\._plugin_controller:HoldStill\.stiff: unknown gain"):
        registry.build(PLUGIN, mrm2.with_overrides(controllers={PLUGIN: {"stiff": 1.0}}))


def test_a_profile_may_name_a_plugin_and_profile_check_shows_its_gains(tmp_path):
    path = tmp_path / "plugged.toml"
    path.write_text(f'extends = "mrm2"\nname = "plugged"\n[control]\ncontroller = "{PLUGIN}"\n'
                    f'[controllers."{PLUGIN}"]\ndamping_nm_s_per_rad = 5.0\n')
    code, out, lines = _cli("profile", "check", path)
    assert code == 0, lines
    assert f"controller in use: {PLUGIN}" in out and "hold the joints" in out
    data = json.loads(out[: out.rindex("}") + 1])
    assert data["controllers"][PLUGIN] == {"stiffness_nm_per_rad": 300.0, "damping_nm_s_per_rad": 5.0}


# ============================================================================ refusals: one line, exit 2


@pytest.mark.parametrize("name, texts", [
    ("nope", ["--controller 'nope'", "unknown controller", "pd-estimator"]),
    ("PD", ["--controller 'PD'", "not a controller name"]),
    ("_no_such_module_here:X", ["cannot import module _no_such_module_here", "ModuleNotFoundError"]),
    ("_plugin_controller:Missing", ["module _plugin_controller has no attribute Missing"]),
    ("_plugin_controller:NOT_A_CONTROLLER", ["is a int, neither a controller class nor a ControllerSpec"]),
    ("_plugin_controller:Exploding", ["'_plugin_controller:Exploding': building it failed",
                                      "RuntimeError: the plugin's own bug"]),
])
def test_an_unknown_or_broken_controller_is_one_line_exit_2(tmp_path, name, texts):
    log = tmp_path / "x.mcap"
    code, _, lines = _cli("run", "mrm2", "--lockstep", "--duration", "0.05", "--controller", name, "--log", log)
    _one_line_exit_2(code, lines, *texts)
    assert not log.exists()


def test_a_module_that_fails_to_import_is_named_with_its_error(tmp_path, monkeypatch):
    (tmp_path / "_bad_plugin_module.py").write_text("raise ImportError('needs a library nobody installed')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    code, _, lines = _cli("run", "mrm2", "--lockstep", "--controller", "_bad_plugin_module:X")
    _one_line_exit_2(code, lines, "cannot import module _bad_plugin_module",
                     "ImportError: needs a library nobody installed")


def test_a_profile_with_an_unknown_controller_table_is_refused(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text('extends = "mrm2"\nname = "typo"\n[controllers.proposd]\nkp_per_s = 20.0\n')
    code, _, lines = _cli("profile", "check", path)
    _one_line_exit_2(code, lines, "profile typo: controllers.proposd: unknown controller")
    code, _, lines = _cli("run", path, "--lockstep", "--controller", "pd")
    _one_line_exit_2(code, lines, "controllers.proposd: unknown controller")


# ============================================================================ entry points


def _install_entry_points(folder: Path, monkeypatch, entries: dict[str, str]) -> None:
    """A distribution on sys.path whose metadata registers `entries` in mrm_hil.controllers."""
    dist = folder / "mrm_hil_test_plugins-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: mrm-hil-test-plugins\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[mrm_hil.controllers]\n" + "".join(f"{name} = {target}\n" for name, target in entries.items()))
    monkeypatch.syspath_prepend(str(folder))


def test_entry_point_plugins_are_found_listed_and_a_broken_one_is_named(tmp_path, monkeypatch, mrm2):
    _install_entry_points(tmp_path, monkeypatch, {"hold-still-ep": PLUGIN, "broken-ep": "_no_such_module_ep:X"})
    assert {"hold-still-ep", "broken-ep"} <= set(registry.plugin_names())
    assert registry.names()[: len(registry.BUILTIN)] == registry.builtin_names()
    entry = registry.spec("hold-still-ep")
    assert entry.name == "hold-still-ep" and entry.description.startswith("hold the joints")
    assert type(registry.build("hold-still-ep", mrm2)).__name__ == "HoldStill"
    with pytest.raises(ConfigError) as e:
        registry.spec("broken-ep")
    text = str(e.value)
    assert "\n" not in text and "'broken-ep'" in text and "_no_such_module_ep:X failed to load" in text
    assert isinstance(e.value.__cause__, ModuleNotFoundError)  # chained, never swallowed
    code, _, lines = _cli("run", "mrm2", "--lockstep", "--controller", "broken-ep")
    _one_line_exit_2(code, lines, "--controller 'broken-ep'", "failed to load")


# ============================================================================ injected controllers


def test_an_injected_controller_is_logged_by_its_class_and_replay_refuses_it(tmp_path, mrm2, channel):
    from _plugin_controller import HoldStill

    from mrm_hil.host.session import Session, SessionOptions

    p = mrm2.with_overrides(bus={"channel": channel})
    log = tmp_path / "injected.mcap"
    ctrl = HoldStill(p, HoldStill.Gains())
    result = Session(p, SessionOptions(controller="pd", duration_s=0.2, lockstep=True, log_path=log),
                     controller=ctrl).run()
    assert result.exit_code == 0, result.reason
    assert open_log(log).session["controller"] == "injected:HoldStill"
    code, _, lines = _cli("replay", log)
    _one_line_exit_2(code, lines, "cannot replay controller 'injected:HoldStill'", "injected controller")


def test_the_calibration_recorder_and_a_moving_pd_do_not_claim_a_registered_name(mrm2):
    from mrm_hil.calibration import _Recorder
    from mrm_hil.control.factory import JointPdController

    assert _Recorder.name not in registry.names()
    moving = JointPdController(mrm2, 400.0, 10.0, trajectory=lambda t: ((0.0, 0.0), (0.0, 0.0)))
    assert registry.injected_name(moving) == "injected:JointPdController"
    assert registry.injected_name(registry.build("pd", mrm2)) == "pd"


# ============================================================================ the one list


def test_every_registered_name_is_in_run_help():
    code, out, _ = _cli("run", "--help")
    assert code == 0
    text = " ".join(out.split())
    for name in registry.names():
        assert name in text, name
    assert "MODULE:ATTR" in text


def test_the_registry_is_the_one_list_of_controller_names():
    """No module of mrm_hil but the registry lists or compares controller names: no tuple, list,
    set or dict of two or more built-in names, no comparison with one (name == "pd",
    name in ("drc", "dismc")). The registry's own table is its entries."""
    names = set(registry.builtin_names())
    found = []
    for path in sorted((ROOT / "mrm_hil").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
                hits = [e.value for e in node.elts if isinstance(e, ast.Constant) and e.value in names]
                listed = len(hits) >= 2
            elif isinstance(node, ast.Dict):
                hits = [k.value for k in node.keys if isinstance(k, ast.Constant) and k.value in names]
                listed = len(hits) >= 2
            elif isinstance(node, ast.Compare):
                hits = [e.value for e in (node.left, *node.comparators) if isinstance(e, ast.Constant) and e.value in names]
                listed = bool(hits)
            else:
                continue
            if listed:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {hits}")
    assert not found, "controller names listed outside mrm_hil/control/registry.py:\n" + "\n".join(found)
    # and the literal tuple of the interaction controllers is nowhere, the registry's table included
    text = {p: p.read_text(encoding="utf-8") for p in (ROOT / "mrm_hil").rglob("*.py")}
    assert not [p for p, t in text.items() if '("proposed", "drc", "dismc"' in t]
    assert registry.interaction_names() == ("proposed", "drc", "dismc")


def test_each_entry_says_what_it_needs(mrm2):
    for entry in registry.BUILTIN:
        assert entry.description and "\n" not in entry.description
        model = entry.gains_model()
        assert model is not None
        assert isinstance(entry.estimation, registry.Estimation)
        rows = entry.gain_rows(mrm2)
        assert rows and len({g.key for g in rows}) == len(rows)
    by = {e.name: e for e in registry.BUILTIN}
    assert not by["pd"].needs_table and by["pd"].estimation.text() == "none"
    assert by["proposed"].needs_table and by["proposed"].estimation.text() == "torque estimate -> f_ext -> intention"
    assert by["drc"].estimation.force_sensor and not by["proposed"].estimation.force_sensor
    # the two PD laws are two names: run's pd (stiffness/damping) and the method's JointPD (kp/kd)
    assert {f for f in by["pd"].gains_model().__dataclass_fields__} == {"stiffness_nm_per_rad", "damping_nm_s_per_rad"}
    assert "kp_nm_per_rad" in by["pd-estimator"].gains_model().__dataclass_fields__


def test_the_pd_estimator_logs_its_name_and_the_force_estimate(mrm2, tmp_path, channel):
    from mrm_hil.control.paper import PdEstimatorController
    from mrm_hil.host.session import Session, SessionOptions

    import _method_support as ms

    p = mrm2.with_overrides(bus={"channel": channel})
    table = ms.gravity_table(p)
    ctrl = registry.build("pd-estimator", p, table)
    assert isinstance(ctrl, PdEstimatorController) and ctrl.name == "pd-estimator"
    log = tmp_path / "pde.mcap"
    result = Session(p, SessionOptions(controller="pd-estimator", duration_s=0.3, lockstep=True, log_path=log,
                                       calibration=table)).run()
    assert result.exit_code == 0, result.reason
    lg = open_log(log)
    assert lg.session["controller"] == "pd-estimator"
    assert "calibration.npz" in lg.attachments


def test_load_profile_of_the_registry_checks_what_config_cannot(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('extends = "mrm2"\nname = "c"\n[control]\ncontroller = "mpc"\n')
    assert load_profile(path).control.controller == "mpc"  # config: the form only
    with pytest.raises(ConfigError, match=r"profile c: control.controller 'mpc': unknown controller"):
        registry.load_profile(path)
    path.write_text('extends = "mrm2"\nname = "c"\n[control]\ncontroller = "Not A Name"\n')
    with pytest.raises(ConfigError, match=r"control.controller: not a controller name"):
        load_profile(path)

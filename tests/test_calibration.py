"""Calibration: the automatic calibration of `mrm-hil run` on a fresh machine, the identified
stiffness against the emulator's truth, the table file (hash, drives, offsets, refusal when
stale), the default paths, the `calibrate` command's report, the profile's gains table, and the
adapter's log layout."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

import _method_support as ms
from _waits import EVENT_TIMEOUT_S
from mrm_hil import calibration as cal
from mrm_hil.cli import app
from mrm_hil.config import load_profile
from mrm_hil.control.factory import make_controller
from mrm_hil.control.paper import estimate_fields
from mrm_hil.model import compliance
from mrm_hil.control.controllers import ControlInput
from mrm_hil.control.torque_table import TorqueDatabase
from mrm_hil.emulator.build import true_drives
from mrm_hil.errors import ConfigError
from mrm_hil.control import paper, registry


def resolve_gains(profile, name):
    """(gains, IntentionParams) of a registered paper controller, as its factory resolves them."""
    return paper.resolve_gains(profile, name, registry.spec(name).paper_law())


runner = CliRunner()
# one xdist worker for the modules that share tests/_method_support.py's calibrations (cached per process)
pytestmark = pytest.mark.xdist_group("calibration")


@pytest.fixture(autouse=True)
def _calibration_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("MRM_HIL_CALIBRATION_DIR", str(tmp_path / "calibration"))
    monkeypatch.setenv("MRM_HIL_AUTO_CALIBRATE", "0")


@pytest.mark.slow
def test_run_on_a_fresh_machine_calibrates_once_then_reuses_the_table(tmp_path, monkeypatch):
    """`mrm-hil run mrm2` (default controller: proposed) with no table: an emulated profile is
    calibrated automatically, says so, writes the table under the user path and runs; the next
    run finds the table and does not calibrate again. The table is attached to the log."""
    monkeypatch.setenv("MRM_HIL_AUTO_CALIBRATE", "1")
    chan = ms.channel("fresh")
    log = tmp_path / "run.mcap"
    result = runner.invoke(app, ["run", "mrm2", "--lockstep", "--duration", "0.3", "--bus", f"virtual:{chan}",
                                 "--log", str(log), "--json"])
    assert result.exit_code == 0, result.output
    assert "calibrating the emulated arm first" in result.stderr
    p = load_profile("mrm2")
    table = Path(tmp_path / "calibration" / f"mrm2-{p.plant_hash}.npz")
    assert table.is_file()
    db = cal.load_calibration(p, table)
    ms._calibrations.setdefault("default", _Loaded(db))  # later tests reuse this calibration
    from mrm_hil.log.reader import open_log

    attached = open_log(log).attachments["calibration.npz"]
    assert TorqueDatabase.from_bytes(attached).content_hash() == db.content_hash()
    again = runner.invoke(app, ["run", "mrm2", "--lockstep", "--duration", "0.1", "--bus", f"virtual:{ms.channel('again')}",
                                "--log", str(tmp_path / "again.mcap"), "--json"])
    assert again.exit_code == 0, again.output
    assert "calibrating" not in again.stderr


class _Loaded:
    """A calibration read back from its table (what the tests need of a CalibrationResult)."""

    def __init__(self, db: TorqueDatabase):
        self.database = db
        self.info = db.info


@pytest.mark.slow
def test_identified_stiffness_within_3_percent_of_the_truth():
    """Static holds against the gravity torque: each drive's low-torque stiffness within 3 % of the
    emulator's true drive (the nominal is 5-7 % off); c_f is not resolved by mrm2's gravity
    torques (|tau| < 10 N*m bends the arctan by less than the encoder resolution), which the
    report says."""
    res = ms.calibrated("default")
    p = load_profile("mrm2")
    truth = true_drives(p)
    for i, j in enumerate(res.info["joints"]):
        k_true = compliance.low_torque_stiffness(truth[i])
        assert j["identified_stiffness_nm_per_rad"] == pytest.approx(k_true, rel=0.03), j
        assert abs(j["nominal_stiffness_nm_per_rad"] / k_true - 1) > 0.03  # the calibration mattered
        assert j["stiffness_identified"]
        assert not j["c_f_resolved"] and "not resolved" in j["c_f_message"]
        assert j["c_f_per_nm"] == p.joints[i].drive.c_f_per_nm  # kept nominal
    # the identified law is what the estimator gets
    db = res.database
    assert db.drives is not None and len(db.torsion_offset_rad) == 2
    ctrl = make_controller("proposed", p, db)
    assert ctrl.core.torque_estimator.drives == db.drives
    g = res.info["grid"]
    assert min(g["coverage"]) > 0.85


@pytest.mark.slow
def test_calibration_reports_where_it_is_for_the_progress_bar():
    """on_step: session time rising to the trajectory's length, each hold named "hold k of N"
    in order, then the sweep (what `mrm-hil calibrate` and a first `run` show with an ETA).
    A short plan (3 holds, a 3.2 s sweep): the steps, not the fit, are the subject."""
    p = ms.profile("mrm2", "cal-steps")
    full = cal.default_plan(p)
    plan = cal.default_plan(p, hold_poses=full.hold_poses[:3], sweep_duration_s=3.2)
    steps = []
    cal.run_calibration(p, plan, on_step=lambda *step: steps.append(step))
    times = [t for t, _, _ in steps]
    total = steps[0][1]
    assert total == pytest.approx(cal.planned_duration_s(p, plan))
    assert times == sorted(times) and times[-1] > 0.95 * total and all(s[1] == total for s in steps)
    seen = list(dict.fromkeys(what for _, _, what in steps))
    holds = [what for what in seen if what.startswith("hold")]
    assert holds == ["hold 1 of 3", "hold 2 of 3", "hold 3 of 3"], seen
    assert seen.index("hold 3 of 3") < seen.index("workspace sweep")


def test_three_joint_wrist_stiffness_is_reported_unobservable():
    """mrm3's wrist carries < 0.3 N*m of gravity: its stiffness is not identifiable from holds;
    the fit keeps the nominal law and says why (synthetic holds, no session)."""
    from mrm_hil.control.stiffness import StiffnessIdentifier
    from mrm_hil.model.nominal import nominal_geometry
    from mrm_hil.control.paper import nominal_drives
    from mrm_hil.model import kinematics

    p = load_profile("mrm3")
    geom = nominal_geometry(p)
    drives = nominal_drives(p)
    ident = StiffnessIdentifier(geom, drives)
    for pose in cal.default_plan(p).hold_poses:
        tau = kinematics.gravity_torque(geom, pose)
        ident.add_hold(pose, [compliance.torsion_from_torque(d, t) for d, t in zip(drives, tau)])
    fit = ident.fit()
    assert fit.joints[0].stiffness_identified
    assert not fit.joints[2].stiffness_identified
    assert "not identified" in fit.joints[2].stiffness_message


@pytest.mark.slow
def test_calibrate_command_prints_nominal_identified_and_true(tmp_path, monkeypatch):
    """The command's plumbing (the run itself is the cached one): table written where asked,
    the report shows nominal, identified and true stiffness and the c_f verdict."""
    res = ms.calibrated("default")
    fake = cal.CalibrationResult(res.database, None, (), (), None, cal.default_plan(load_profile("mrm2")),
                                 res.info["simulated_s"], res.info["wall_s"], res.info["holds"])
    monkeypatch.setattr(cal, "run_calibration", lambda *a, **k: fake)
    out = tmp_path / "t.npz"
    r = runner.invoke(app, ["calibrate", "mrm2", "--out", str(out)])
    assert r.exit_code == 0, r.output
    for word in ("nominal", "identified", "true", "c_f not resolved", "table written to"):
        assert word in r.stdout
    assert cal.load_calibration(load_profile("mrm2"), out).content_hash() == res.database.content_hash()
    r = runner.invoke(app, ["calibrate", "mrm2", "--out", str(out), "--json"])
    assert r.exit_code == 0
    info = json.loads(r.stdout)
    assert info["table"] == str(out) and len(info["joints"]) == 2


def _gravity_table_for(profile, hash_text):
    return ms.gravity_table(profile).with_profile_hash(hash_text)


def _profile_file(tmp_path, **extra) -> Path:
    text = (Path(__file__).parents[1] / "profiles" / "mrm2.toml").read_text()
    lines = [f'{k} = "{v}"' for k, v in extra.items()]
    # top-level keys go before the first table
    head, sep, rest = text.partition("\n[")
    path = tmp_path / "mine.toml"
    path.write_text(head + "\n" + "\n".join(lines) + "\n" + sep + rest)
    return path


def test_stale_table_is_refused_with_exit_2_and_one_line(tmp_path):
    """A table recorded for another plant hash: `run` refuses it (ConfigError, exit 2, one line)."""
    stale = tmp_path / "stale.npz"
    prof_path = _profile_file(tmp_path, calibration_path=str(stale))
    p = load_profile(prof_path)
    cal.save_calibration(_gravity_table_for(p, "0123456789abcdef"), stale)
    r = runner.invoke(app, ["run", str(prof_path), "--lockstep", "--duration", "0.1",
                            "--bus", f"virtual:{ms.channel('stale')}", "--log", str(tmp_path / "s.mcap")])
    assert r.exit_code == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "stale" in err[0] and "0123456789abcdef" in err[0] and p.plant_hash in err[0]
    # the same profile with a matching table runs
    cal.save_calibration(_gravity_table_for(p, p.plant_hash), stale)
    r = runner.invoke(app, ["run", str(prof_path), "--lockstep", "--duration", "0.1",
                            "--bus", f"virtual:{ms.channel('fresh-ok')}", "--log", str(tmp_path / "ok.mcap")])
    assert r.exit_code == 0, r.output


def test_missing_table_without_auto_calibration_names_the_command():
    p = ms.profile(tag="missing")
    with pytest.raises(ConfigError) as e:
        make_controller("proposed", p)
    assert str(e.value).startswith("no calibration table for profile mrm2: run `mrm-hil calibrate mrm2`")
    # pd needs no table: the joint PD with the default gains
    from mrm_hil.control.factory import JointPdController

    pd = make_controller("pd", p)
    assert isinstance(pd, JointPdController) and getattr(pd, "calibration_bytes", None) is None
    assert (pd._hold.kp, pd._hold.kd) == (200.0, 10.0)


def test_default_path_rules(tmp_path, monkeypatch):
    p = load_profile("mrm2")
    assert cal.calibration_path(p) == tmp_path / "calibration" / f"mrm2-{p.plant_hash}.npz"
    monkeypatch.delenv("MRM_HIL_CALIBRATION_DIR")
    # not relative to the working folder: the user's cache folder (XDG_CACHE_HOME on Linux)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cal.calibration_path(p) == tmp_path / "xdg" / "mrm-hil" / "calibration" / f"mrm2-{p.plant_hash}.npz"
    monkeypatch.chdir(tmp_path)
    assert cal.calibration_path(p) == tmp_path / "xdg" / "mrm-hil" / "calibration" / f"mrm2-{p.plant_hash}.npz"
    named = p.with_overrides(calibration_path=str(tmp_path / "{name}-{plant_hash}.table.npz"))
    assert cal.calibration_path(named) == tmp_path / f"mrm2-{p.plant_hash}.table.npz"
    # gains and the human do not invalidate a table; the drive's truth does
    assert p.with_overrides(controllers={"proposed": {"kp_per_s": 10.0}}).plant_hash == p.plant_hash
    assert p.with_overrides(emulator={"hysteresis_nm": 0.1}).plant_hash != p.plant_hash


def test_tables_saved_at_once_by_two_writers_are_always_whole(tmp_path):
    """Two writers saving the same table path at once (two xdist workers calibrating, two
    sessions on a fresh machine): a reader only ever finds one whole table or the other, and no
    temporary file is left."""
    import threading

    p = load_profile("mrm2")
    lo = tuple(j.position_min_rad for j in p.joints)
    hi = tuple(j.position_max_rad for j in p.joints)
    tables = [TorqueDatabase.from_function(lo, hi, (9, 9), lambda q, s=scale: (s * q[0], s * q[1]), profile_hash=p.plant_hash)
              for scale in (1.0, 2.0)]
    hashes = {t.content_hash() for t in tables}
    assert len(hashes) == 2
    path = tmp_path / "shared" / f"mrm2-{p.plant_hash}.npz"
    cal.save_calibration(tables[0], path)
    stop = threading.Event()
    errors = []

    def writer(table):
        try:
            while not stop.is_set():
                cal.save_calibration(table, path)
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=writer, args=(t,), daemon=True) for t in tables]
    for t in threads:
        t.start()
    try:
        seen = {cal.load_calibration(p, path).content_hash() for _ in range(300)}
    finally:
        stop.set()
        for t in threads:
            t.join(EVENT_TIMEOUT_S)
    assert errors == []
    assert seen <= hashes and seen
    assert sorted(f.name for f in path.parent.iterdir()) == [path.name]


@pytest.mark.slow
def test_table_round_trip_keeps_drives_offsets_and_report():
    db = ms.calibrated("default").database
    back = TorqueDatabase.from_bytes(db.to_bytes(), expected_profile_hash=db.profile_hash)
    assert back.content_hash() == db.content_hash()
    assert back.drives == db.drives and back.torsion_offset_rad == db.torsion_offset_rad
    assert back.info == db.info
    q = (-1.6, 1.5)
    assert back.lookup(q, (0.1, -0.1)) == db.lookup(q, (0.1, -0.1))
    with pytest.raises(ConfigError):
        TorqueDatabase.from_bytes(db.to_bytes(), expected_profile_hash="feedfacefeedface")
    with pytest.raises(ConfigError):
        TorqueDatabase.from_bytes(b"not an npz")


def test_gains_come_from_the_profile_and_unknown_keys_are_refused():
    p = load_profile("mrm2")
    g, i = resolve_gains(p.with_overrides(controllers={"proposed": {"kp_per_s": 12.0, "alpha_m_per_n_s": 0.02}}), "proposed")
    assert g.kp_per_s == 12.0 and i.alpha_m_per_n_s == 0.02
    assert g.f_safe_n == p.safety.force_safe_n
    g, _ = resolve_gains(p, "drc")
    assert g.kp_per_s == 25.0  # the runtime's tuned default (paper.DEFAULT_GAINS)
    for bad, where in (({"kp": 1.0}, "controllers.proposed.kp"), ({"inertial_feedforward": 0.5}, "inertial_feedforward"),
                       ({"kp_per_s": -1.0}, "controllers.proposed")):
        with pytest.raises(ConfigError) as e:
            resolve_gains(p.with_overrides(controllers={"proposed": bad}), "proposed")
        assert where in str(e.value)
    with pytest.raises(ConfigError) as e:
        make_controller("dismc", p.with_overrides(controllers={"dismc": {"k_tau_rad_per_nm_s2": 1.0}}))
    assert "controllers.dismc.k_tau_rad_per_nm_s2" in str(e.value)


@pytest.mark.parametrize("name, n", [("proposed", 2), ("drc", 2), ("dismc", 2), ("pd-estimator", 2), ("proposed", 3), ("dismc", 3)])
def test_log_fields_start_with_the_estimates_and_values_match(name, n):
    p = load_profile("mrm2" if n == 2 else "mrm3")
    ctrl = make_controller(name, p, ms.gravity_table(p))
    fields = ctrl.log_fields()
    assert fields[:4] == estimate_fields(n)
    names = [f.name for f in fields]
    assert len(set(names)) == len(names)
    q = tuple(p.arm.start_pose_rad)
    inp = ControlInput(0, 1e-3, q, (0.0,) * n, tuple(100.0 * v for v in q), (0.0,) * n, (1e-4,) * n,
                       (0.5, -0.5), (0.0,) * n)
    ctrl.reset(inp)
    out = ctrl.update(inp._replace(period_index=1))
    vals = ctrl.log_values(out)
    nan = ctrl.log_values(None)
    assert len(vals) == len(fields) == len(nan)
    for f, v, w in zip(fields, vals, nan):
        if f.repeated:
            assert len(v) == f.size == len(w), f.name
            assert all(math.isnan(x) for x in w)
        else:
            assert isinstance(v, float) and math.isnan(w)
    assert out.torque_nm and (name == "pd" or out.interaction_force_n is not None)
    expected_bytes = ctrl.calibration_bytes
    assert expected_bytes is not None and TorqueDatabase.from_bytes(expected_bytes).profile_hash == p.plant_hash

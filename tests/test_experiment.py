"""`mrm-hil experiment`: the same handshake with each controller, the comparison table (Markdown
and CSV, one row per controller), the figures (PNG), the stability section, and the same metrics
as `mrm-hil inspect --json` of each log."""

from __future__ import annotations

import csv
import json

import pytest
from typer.testing import CliRunner

import _method_support as ms
from mrm_hil import calibration as cal
from mrm_hil.cli import app
from mrm_hil.config import load_profile

runner = CliRunner()
# one xdist worker for the modules that share tests/_method_support.py's calibrations (cached per process)
pytestmark = pytest.mark.xdist_group("calibration")


@pytest.mark.slow
def test_experiment_writes_table_figures_and_matches_inspect(tmp_path, monkeypatch):
    monkeypatch.setenv("MRM_HIL_CALIBRATION_DIR", str(tmp_path / "calibration"))
    monkeypatch.setenv("MRM_HIL_AUTO_CALIBRATE", "0")
    p = load_profile("mrm2")
    cal.save_calibration(ms.calibrated("default").database, cal.calibration_path(p))
    out = tmp_path / "exp"
    r = runner.invoke(app, ["experiment", "mrm2", "--out", str(out), "--duration", "2.5", "--seed", "3",
                            "--bus", f"virtual:{ms.channel('experiment')}"])
    assert r.exit_code == 0, r.output
    assert "calibrating" not in r.output  # the table was found
    md = (out / "comparison.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| ") and "controller" not in line]
    assert len(rows) == 3 and "proposed" in rows[0] and "DRC" in rows[1] and "DISMC" in rows[2]
    with (out / "comparison.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert [t["controller"] for t in table] == ["proposed", "drc", "dismc"]
    for col in ("tracking_rms_mrad_j1", "intention_rms_mm", "torque_est_rms_nm_j2", "force_rms_n", "force_peak_n",
                "force_above_safe_pct", "control_torque_rms_mnm_j1", "chattering_index_mnm_j2"):
        assert all(t[col] != "" for t in table), col
    for name in ("torque_estimate", "torque_reversal", "intention", "tracking", "control_torque", "force"):
        png = out / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    stab = (out / "stability.md").read_text()
    assert "| proposed |" in stab and "link-side velocity" in stab and "Intention loop" in stab
    metrics = json.loads((out / "comparison.json").read_text())["metrics"]
    for name in ("proposed", "drc", "dismc"):
        rep = runner.invoke(app, ["inspect", str(out / "logs" / f"{name}.mcap"), "--json"])
        assert rep.exit_code == 0, rep.output
        m = json.loads(rep.stdout)["metrics"]
        for key in ("force_rms_n", "force_above_safe_share", "intention_rms_mm", "torque_est_rms_nm",
                    "tracking_rms_rad", "chattering_index_nm"):
            assert m[key] == pytest.approx(metrics[name][key]), (name, key)
        row = next(t for t in table if t["controller"] == name)
        assert float(row["force_rms_n"]) == pytest.approx(m["force_rms_n"])


def test_comparison_rows_and_table_carry_every_metric_in_its_unit():
    """The table's own arithmetic (no session): joint values as _j1, _j2 scaled to mrad / mN·m, the
    share above F_safe as a percentage, missing and non-finite values as "-", one row each."""
    from mrm_hil.tools.experiment import comparison_rows, markdown_table

    metrics = {
        "proposed": {"tracking_rms_rad": [0.0012, 0.0034], "control_torque_rms_nm": [0.05, 0.25],
                     "force_above_safe_share": 0.004, "force_rms_n": 3.25, "force_peak_n": 7.0, "window_s": 1.5},
        "drc": {"tracking_rms_rad": [float("nan"), 0.002], "force_rms_n": None},
    }
    rows = comparison_rows(metrics)
    assert [r["controller"] for r in rows] == ["proposed", "drc"]
    p, d = rows
    assert p["tracking_rms_mrad_j1"] == pytest.approx(1.2) and p["tracking_rms_mrad_j2"] == pytest.approx(3.4)
    assert p["control_torque_rms_mnm_j2"] == pytest.approx(250.0)
    assert p["force_above_safe_pct"] == pytest.approx(0.4) and p["force_rms_n"] == 3.25 and p["window_s"] == 1.5
    assert "tracking_rms_mrad_j3" not in p and d["force_rms_n"] is None and d["force_peak_n"] is None
    table = markdown_table(rows, force_safe_n=7.5).splitlines()
    assert len(table) == 2 + 2 and "F_safe = 7.5 N" in table[0]
    assert table[2].startswith("| proposed (sensorless) | 1.20 / 3.40 ;") and "| 3.25 / 7.00 | 0.40 |" in table[2]
    assert table[3].startswith("| DRC (F/T sensor) | - / 2.00 ;") and "| - / - |" in table[3]

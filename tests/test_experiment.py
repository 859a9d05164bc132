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

"""docs/PYTHON.md's code blocks run, in order, in one namespace, in a fresh folder: the page a
notebook user copies from stays true."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

PAGE = Path(__file__).resolve().parent.parent / "docs" / "PYTHON.md"
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def test_the_page_has_code():
    assert len(BLOCK.findall(PAGE.read_text())) >= 4


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_every_code_block_runs(tmp_path, monkeypatch):
    # the page's sessions run the proposed controller: its calibration table goes to tmp_path
    # (not the user's cache), the logs to ./logs of the fresh folder
    monkeypatch.setenv("MRM_HIL_CALIBRATION_DIR", str(tmp_path / "calibration"))
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "docs_python"}
    for number, code in enumerate(BLOCK.findall(PAGE.read_text()), 1):
        try:
            exec(compile(code, f"docs/PYTHON.md block {number}", "exec"), namespace)
        except Exception as e:  # noqa: BLE001 - name the block that broke
            raise AssertionError(f"docs/PYTHON.md block {number} failed: {type(e).__name__}: {e}") from e
    assert (tmp_path / "logs" / "notebook.mcap").is_file()

"""The layers of mrm_hil hold: `lint-imports` checks pyproject.toml's import-linter contracts (no
module imports a layer above its own, no import cycle between sibling modules at any level), and
the protocol drivers import nothing of mrm_hil but its errors, the plug-in finder and the protocol
interface they implement (nothing of the host, the emulator or the profile)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    done = subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
                           "sys.exit(lint_imports_command())"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert "0 broken" in done.stdout


def test_drivers_import_only_the_ground_of_mrm_hil():
    wrong = []
    for path in sorted((ROOT / "drivers").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            for name in names:
                if name.startswith("mrm_hil") and not name.startswith(("mrm_hil.errors", "mrm_hil.plugins", "mrm_hil.protocol", "mrm_hil.drivers")):
                    wrong.append(f"{path.relative_to(ROOT)}:{node.lineno}: imports {name}")
    assert not wrong, "\n".join(wrong)

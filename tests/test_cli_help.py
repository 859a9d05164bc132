"""Every command's --help works: exit 0, a usage line, no traceback (rich once read an option's
text `[/topic.]field[[i]]` as markup and `mrm-hil plot --help` ended in a traceback)."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from mrm_hil.cli import app


# typer >= 0.2x builds on a click of its own (not the click package): duck-typed below
def _command_paths(command, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    paths = [path]
    if hasattr(command, "commands"):
        for name, sub in sorted(command.commands.items()):
            paths += _command_paths(sub, path + (name,))
    return paths


ROOT = typer.main.get_command(app)
PATHS = _command_paths(ROOT)


def test_the_walk_finds_every_command():
    names = {" ".join(p) for p in PATHS}
    # a floor, not a list to keep in sync: the walk itself must reach nested groups
    assert {"run", "emulate", "calibrate", "experiment", "inspect", "plot", "export", "replay", "busload",
            "bench", "profile", "profile check"} <= names


@pytest.mark.parametrize("path", PATHS, ids=lambda p: " ".join(p) or "mrm-hil")
def test_help_of_every_command(path):
    result = CliRunner().invoke(app, [*path, "--help"], terminal_width=100)
    assert result.exit_code == 0, result.output
    assert result.exception is None, repr(result.exception)
    assert "Usage:" in result.output and "Traceback" not in result.output
    # every option's help text is shown as written (no markup eaten): each --option appears
    command = ROOT
    for name in path:
        command = command.commands[name]
    for param in command.params:
        if type(param).__name__.endswith("Option") and not param.hidden:
            assert param.opts[0] in result.output, f"{param.opts[0]} missing from {' '.join(path)} --help"

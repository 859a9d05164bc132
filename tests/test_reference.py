"""The generated references (mrm_hil/cli/reference.py): docs/PROFILE.md and docs/CLI.md are what the
generator renders now from the models and the typer app, and the generator covers all of them."""

from __future__ import annotations

import typing

import pytest
import typer
import typer.main
from pydantic import BaseModel
from typer.testing import CliRunner

from mrm_hil.cli import reference
from mrm_hil.cli import app
from mrm_hil.config import Profile


@pytest.mark.parametrize("path", [reference.PROFILE_DOC, reference.CLI_DOC], ids=["PROFILE.md", "CLI.md"])
def test_committed_docs_are_what_the_generator_renders(path):
    target = reference.ROOT / path
    assert target.is_file(), f"{path} is missing: regenerate with `{reference.REGENERATE}`"
    assert target.read_text(encoding="utf-8") == reference.rendered()[path], (
        f"{path} is stale (the models, the profiles or the CLI changed): regenerate with `{reference.REGENERATE}`"
    )


def _models(model=Profile, seen=None):
    seen = {} if seen is None else seen
    seen[model.__name__] = model
    for field in model.model_fields.values():
        for tp in _types(field.annotation):
            if isinstance(tp, type) and issubclass(tp, BaseModel) and tp.__name__ not in seen:
                _models(tp, seen)
    return seen


def _types(annotation):
    yield annotation
    for arg in typing.get_args(annotation):
        yield from _types(arg)


def test_every_field_of_every_model_is_described_and_documented():
    text = reference.profile_markdown()
    models = _models()
    assert {"BusConfig", "ControlConfig", "ArmConfig", "JointConfig", "DriveConfig", "FrictionConfig",
            "EmulatorConfig", "ForceSensorConfig", "HumanConfig", "SafetyConfig"} <= set(models)
    for model in models.values():
        for name, field in model.model_fields.items():
            assert field.description and len(field.description) > 3, f"{model.__name__}.{name} has no description"
            assert f"| `{name}` |" in text, f"{model.__name__}.{name} is not in PROFILE.md"
    for title in ("## Top level", "## [bus]", "## [control]", "## [arm]", "## [[joints]]", "## [joints.drive]",
                  "## [joints.friction]", "## [force_sensor]", "## [emulator]", "## [emulator.force_sensor]", "## [human]", "## [safety]",
                  "## [controllers.NAME]", "### [controllers.proposed]", "### [controllers.pd]", "## extends"):
        assert f"\n{title}\n" in text, title


def test_profile_rows_give_type_unit_default_and_range():
    text = reference.profile_markdown()
    assert "| `bitrate_bps` | integer | bit/s | `1000000` | \\>= 10000, \\<= 1000000 |" in text
    assert "| `link_length_m` | array of float | m | required | each \\> 0 |" in text
    assert ('| `controller` | string |  | `"proposed"` | one of "proposed", "drc", "dismc", "pd", "pd-estimator", a '
            "plugin's name (entry-point group mrm_hil.controllers) or MODULE:ATTR |") in text
    assert '| `force_reaction` | string |  | `"stop"` | one of "stop", "compliant_hold" |' in text
    assert "| `node_id` | integer |  | required | \\>= 1, \\<= 127 |" in text
    assert "| `f_safe_n` | float | N | `safety.force_safe_n` |" in text
    assert "| `stiffness_nm_per_rad` | float | N·m/rad | `200.0` | `JointPdController` |" in text


@pytest.mark.parametrize("name, unit", [
    ("speed_limit_rad_s", "rad/s"), ("k_f0_nm_per_rad", "N·m/rad"), ("damping_ns_per_m", "N·s/m"),
    ("kp_per_s", "1/s"), ("motor_inertia_kg_m2", "kg·m²"), ("c_f_per_nm", "1/(N·m)"),
    ("link_viscous_nm_s_per_rad", "N·m·s/rad"), ("k_tau_rad_per_nm_s2", "rad/(N·m·s²)"), ("int_e_q_max_rad_s", "rad·s"),
    ("eps_s_rad_per_s", "rad/s"), ("bitrate_bps", "bit/s"), ("drift_rel", "fraction"), ("gear_ratio", ""),
    ("k1_nm_per_sqrt_rad_per_s", ""), ("node_id", ""),
])
def test_units_from_name_suffixes(name, unit):
    assert reference.unit_of(name) == unit


def _commands(command, path):
    yield path, command
    for name, sub in getattr(command, "commands", {}).items():
        yield from _commands(sub, f"{path} {name}")


def test_cli_doc_has_every_command_and_option():
    text = reference.cli_markdown()
    for path, command in _commands(typer.main.get_command(app), "mrm-hil"):
        assert f" {path}\n" in text, path
        for param in command.params:
            for opt in param.opts if param.param_type_name == "option" else ():
                assert f"`{opt}`" in text, f"{path} {opt}"


def test_every_help_text_renders_and_every_help_screen_opens():
    """typer renders help as rich markup: text that is not valid markup (e.g. "[/topic.]field[[i]]")
    made `--help` crash. Every command's --help exits 0."""
    from rich.markup import render

    runner = CliRunner()
    for path, command in _commands(typer.main.get_command(app), "mrm-hil"):
        for text in [command.help] + [getattr(p, "help", None) for p in command.params]:
            if text:
                render(text)  # raises MarkupError for markup rich cannot read
        result = runner.invoke(app, path.split()[1:] + ["--help"])
        assert result.exit_code == 0, (path, result.output, result.exception)


def test_markup_that_rich_cannot_read_does_not_break_the_generator():
    odd = typer.Typer(add_completion=False)

    @odd.command()
    def plot(field: str = typer.Option("q_rad", help="[/topic.]field[[i]] | <x> *y*"),
             style: bool = typer.Option(False, "--style/--no-style", help="[bold]bold[/bold] text")) -> None:
        """Plot [/topic.]field[[i]]."""

    text = reference.cli_markdown(odd, prog="odd")
    assert "[/topic.]field[[i]] \\| \\<x\\> \\*y\\*" in text  # as written, escaped for a table cell
    assert "| bold text |" in text  # valid markup: as --help shows it
    assert "Plot [/topic.]field[[i]]." in text


def test_check_mode_reports_stale_files(tmp_path, capsys):
    assert reference.main(["--check", "--root", str(tmp_path)]) == 1
    assert f"regenerate with `{reference.REGENERATE}`" in capsys.readouterr().err
    assert reference.main(["--root", str(tmp_path)]) == 0
    assert reference.main(["--check", "--root", str(tmp_path)]) == 0
    assert (tmp_path / reference.PROFILE_DOC).read_text() == reference.profile_markdown()

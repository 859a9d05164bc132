"""Generated references: docs/PROFILE.md from the profile models, docs/CLI.md from the typer app.

``python -m mrm_hil.cli.reference`` writes both (``--check`` only compares them, exit 1 when stale);
tests/test_reference.py fails when the committed files differ from what this module renders now.
Nothing here is written by hand per field or per command: PROFILE.md walks the pydantic models of
mrm_hil/config.py (every field's type, unit, default, allowed range and description) and the
controllers of the registry and their gains (mrm_hil/control/registry.py); CLI.md walks the click command
tree typer builds from mrm_hil.cli.app (every command, argument and option with its help).

Also here, for `mrm-hil profile check` and PROFILE.md alike: :func:`controller_gains`, the gains
every controller runs with for a profile and where each value comes from.
"""

from __future__ import annotations

import argparse
import enum
import math
import re
import sys
import types
import typing
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from mrm_hil.control.gains import Gain, controller_gains
from mrm_hil.config import EXTENDS_RULES, Profile, load_profile, shipped_profiles

__all__ = ["Gain", "controller_gains", "unit_of", "profile_markdown", "cli_markdown", "write_docs", "main",
           "REGENERATE"]

#: The command that regenerates both files (named by the tests' failure message).
REGENERATE = "python -m mrm_hil.cli.reference"

ROOT = Path(__file__).resolve().parents[2]
PROFILE_DOC = Path("docs") / "PROFILE.md"
CLI_DOC = Path("docs") / "CLI.md"

#: What a gain left out means where its default is no number (mrm_hil/control/paper.py ADAPTER_DEFAULTS).
AUTOMATIC = {"estimator_tare": "kept (0) on the emulated arm, whose homing repeats; re-zeroed (1) on a real arm"}



# =============================================================================== gains in use


# =============================================================================== units

_UNIT_TOKENS = {
    "s": "s", "s2": "s²", "hz": "Hz", "nm": "N·m", "n": "N", "ns": "N·s", "m": "m", "m2": "m²", "rad": "rad",
    "rad2": "rad²", "rad3": "rad³", "kg": "kg", "bps": "bit/s", "mps2": "m/s²", "rev": "rev", "counts": "counts",
    "bits": "bits", "cycles": "cycles", "rel": "fraction",
}


def unit_of(name: str) -> str:
    """The unit a name's suffix states ("" where it states none): speed_limit_rad_s -> rad/s,
    k_f0_nm_per_rad -> N·m/rad, damping_ns_per_m -> N·s/m, kp_per_s -> 1/s, motor_inertia_kg_m2 -> kg·m².

    The project's convention: tokens after the quantity, "per" divides; without "per" a trailing
    _s after another unit is a rate (rad_s: rad/s) except in an integral (int_...: rad·s); in the
    numerator "s" only closes a product (nm_s: N·m·s). A suffix that needs more (two "per", a
    sqrt) gives ""."""
    tokens = name.lower().split("_")
    best = None
    for start in range(len(tokens) - 1, 0, -1):
        text = _parse_unit(tokens[start:], integral=tokens[0] == "int")
        if text is None:
            break
        best = (start, text)
    if best is None:
        return ""
    start, text = best
    if tokens[start - 1] in ("per", "sqrt"):
        return ""
    return text


def _parse_unit(tokens: list[str], integral: bool) -> str | None:
    if tokens.count("per") > 1:
        return None
    if "per" in tokens:
        i = tokens.index("per")
        num, den = tokens[:i], tokens[i + 1:]
        if not den:
            return None
    else:
        num, den = tokens, []
    if not all(t in _UNIT_TOKENS for t in num + den):
        return None
    if "rel" in num + den and tokens != ["rel"]:
        return None
    if any(t == "s" for t in num[:-1]):  # "s_rad" is no unit of this project
        return None
    if not den and len(num) > 1 and num[-1] == "s" and not integral:
        num, den = num[:-1], ["s"]  # a rate: rad_s
    top = "·".join(_UNIT_TOKENS[t] for t in num) or "1"
    if not den:
        return top
    bottom = "·".join(_UNIT_TOKENS[t] for t in den)
    return f"{top}/({bottom})" if "·" in bottom else f"{top}/{bottom}"


# =============================================================================== PROFILE.md


def _md(text: str) -> str:
    """Text for a Markdown table cell: nothing in it is taken for markup, HTML or a cell end."""
    out = str(text).replace("\\", "\\\\")
    # `code` stays code where the backticks pair up; brackets only matter before "(" (a link)
    for ch in "|*<>" + ("" if out.count("`") % 2 == 0 else "`"):
        out = out.replace(ch, "\\" + ch)
    out = " ".join(out.replace("](", "]\\(").split())
    return "\\" + out if out.startswith("[") else out  # "[x]: y" at a line's start would define a link


def _code(text: str) -> str:
    text = str(text)
    fence = "``" if "`" in text else "`"
    pad = " " if text.startswith("`") or text.endswith("`") else ""
    return f"{fence}{pad}{text}{pad}{fence}".replace("|", "\\|")


def _number(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if value == math.pi:
            return "3.141592653589793 (pi)"
        if value == -math.pi:
            return "-3.141592653589793 (-pi)"
        return repr(value)
    return str(value)


def _toml(value) -> str:
    if value is None:
        return "absent"
    if isinstance(value, enum.Enum):
        return _toml(value.value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{}" if not value else "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    return _number(value)


def _bound(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _range_of(metadata) -> str:
    parts = []
    for item in metadata:
        for attr, sign in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            value = getattr(item, attr, None)
            if value is not None:
                parts.append(f"{sign} {_bound(value)}")
    return ", ".join(parts)


def _unwrap(annotation):
    """(the type, its constraints) of Annotated[...] (pydantic keeps them inside tuple[...])."""
    if typing.get_origin(annotation) is typing.Annotated:
        base, *extra = typing.get_args(annotation)
        metadata = []
        for item in extra:
            metadata.extend(getattr(item, "metadata", None) or [item])
        return base, metadata
    return annotation, []


def _is_model(tp) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def _describe_type(annotation) -> tuple[str, str]:
    """(type text, allowed values) of a field's annotation, its top-level constraints apart."""
    tp, metadata = _unwrap(annotation)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            text, allowed = _describe_type(rest[0])
            return text, allowed
    if origin is typing.Literal:
        return "string", "one of " + ", ".join(_toml(a) for a in args)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "string", "one of " + ", ".join(_toml(m.value) for m in tp)
    if origin is tuple:
        element = args[0]
        inner, inner_meta = _unwrap(element)
        if _is_model(inner):
            return "array of tables", ""
        text, allowed = _describe_type(inner)
        bound = _range_of(inner_meta)
        allowed = ", ".join(x for x in (allowed, bound) if x)
        return f"array of {text}", f"each {allowed}" if allowed else ""
    if origin is dict:
        value_type = args[1]
        if typing.get_origin(value_type) is dict:
            return f"tables of {_describe_type(typing.get_args(value_type)[1])[0]}", ""
        return f"table of {_describe_type(value_type)[0]}", ""
    if _is_model(tp):
        return "table", ""
    names = {str: "string", int: "integer", float: "float", bool: "boolean"}
    return names.get(tp, getattr(tp, "__name__", str(tp))), _range_of(metadata)


@dataclass
class _Section:
    title: str  # the TOML header: [bus], [[joints]], [joints.drive], "Top level"
    model: type
    path: str  # dotted: bus, joints, joints.drive ("" for the top level)


def _sections(model=Profile, path: str = "", array: bool = False) -> list[_Section]:
    title = "Top level" if not path else (f"[[{path}]]" if array else f"[{path}]")
    out = [_Section(title, model, path)]
    for name, field in model.model_fields.items():
        tp, _ = _unwrap(field.annotation)
        sub = f"{path}.{name}" if path else name
        if _is_model(tp):
            out += _sections(tp, sub)
        elif typing.get_origin(tp) is tuple and _is_model(_unwrap(typing.get_args(tp)[0])[0]):
            out += _sections(_unwrap(typing.get_args(tp)[0])[0], sub, array=True)
    return out


def _default_text(field, annotation) -> str:
    if field.default_factory is not None:
        value = field.default_factory()
    elif field.default is PydanticUndefined:
        return "required"
    else:
        value = field.default
    tp, _ = _unwrap(annotation)
    if _is_model(tp):
        return "see below"
    if value is None:
        return "absent"
    return _code(_toml(value))


def _section_table(section: _Section, sections: dict[str, _Section]) -> list[str]:
    lines = ["| key | type | unit | default | allowed | meaning |", "|---|---|---|---|---|---|"]
    for name, field in section.model.model_fields.items():
        annotation = field.annotation
        type_text, allowed = _describe_type(annotation)
        allowed = ", ".join(x for x in (allowed, _range_of(field.metadata)) if x)
        sub = f"{section.path}.{name}" if section.path else name
        if sub in sections:
            type_text = f"{type_text} {sections[sub].title}"
        extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
        if extra.get("allowed") == "controller registry":  # config cannot list them: it is below control
            allowed = _registered_controllers()
        unit = extra.get("unit", unit_of(name))
        lines.append(f"| {_code(name)} | {_md(type_text)} | {_md(unit)} | {_default_text(field, annotation)} | "
                     f"{_md(allowed)} | {_md(field.description or '')} |")
    return lines


def _registered_controllers() -> str:
    from mrm_hil.control.registry import ENTRY_POINT_GROUP, builtin_names

    return (f"one of {', '.join(_toml(n) for n in builtin_names())}, a plugin's name (entry-point group "
            f"{ENTRY_POINT_GROUP}) or MODULE:ATTR")


def _doc_of(model) -> str:
    doc = model.__doc__ or ""
    if model.__doc__ == BaseModel.__doc__:
        return ""
    return " ".join(doc.split())


def _gain_sections() -> list[str]:
    from mrm_hil.config import _validate

    base = load_profile("mrm2").model_dump(mode="json")
    base["controllers"] = {}
    profile = _validate(base, "profile mrm2 (no gains)")
    from mrm_hil.control.registry import spec

    lines = []
    for name, gains in controller_gains(profile).items():
        entry = spec(name)
        parts = sorted({g.part for g in gains}, key=[g.part for g in gains].index)
        est = entry.estimation
        lines += ["", f"### [controllers.{name}]", "",
                  _md(entry.description[:1].upper() + entry.description[1:]) + ". "
                  f"Torque table: {'needed (`run` calibrates an emulated arm first)' if entry.needs_table else 'none'}. "
                  f"Estimation: {_md(est.text())}{'; reads the force sensor' if est.force_sensor else ''}.", "",
                  f"Goes to: {', '.join(_code(p) for p in parts)}.", "",
                  "| key | type | unit | default | goes to |", "|---|---|---|---|---|"]
        for g in gains:
            if g.value is None or isinstance(g.value, bool):
                kind = "switch (0 or 1)"
            else:
                kind = "integer" if isinstance(g.value, int) else "float"
            if g.source == "safety.force_safe_n":
                default = "`safety.force_safe_n`"
            elif g.value is None:
                default = "automatic: " + _md(AUTOMATIC.get(g.key, "decided by the session"))
            else:
                default = _code(_toml(int(g.value) if isinstance(g.value, bool) else g.value))
            lines.append(f"| {_code(g.key)} | {kind} | {_md(unit_of(g.key))} | {default} | {_code(g.part)} |")
    return lines


def profile_markdown() -> str:
    """docs/PROFILE.md: every table and field of a profile, from the models."""
    sections = _sections()
    by_path = {s.path: s for s in sections}
    lines = [
        "<!-- Generated from the models of mrm_hil/config.py by `" + REGENERATE + "`: edit the models' "
        "descriptions, not this file (tests/test_reference.py fails when it is stale). -->",
        "",
        "# Profile reference",
        "",
        "A profile is a TOML file describing the bus, the control loop, the arm and each joint module, the "
        "emulator's truth, the emulated human, the safety limits and the controllers' gains. Give a shipped "
        "profile's name or a file's path to any command; `mrm-hil profile check PROFILE` validates it and prints it "
        "resolved (every default filled in, every controller's gains in use, the protocol and the calibration "
        "table). Unknown keys, NaN or inf, a value of the wrong type (no conversion: `\"100\"` is not a number, "
        "`true` is not 1) and a value outside its range are refused with one line naming the field (exit 2).",
        "",
        "Shipped profiles:",
        "",
    ]
    for name in shipped_profiles():
        prof = load_profile(name)
        lines.append(f"- `{name}`: {_md(prof.description)}" + (f" (extends `{prof.extends}`)" if prof.extends else ""))
    lines += [
        "",
        "In the tables: *unit* is the one the key's suffix states (`_s`, `_hz`, `_nm_per_rad`, ...; where a name "
        "states none the meaning says it); *allowed* gives the range checked when the profile is loaded; "
        "*default* is used where the key is left out (*required*: no default).",
        "",
        "## extends",
        "",
        "`extends = \"NAME\"` at the top of a profile: " + _md(EXTENDS_RULES),
        "",
        "A missing parent and a cycle (a extends b extends a) are one-line errors naming the files. For "
        "example, a profile that is mrm2 with a longer command timeout on the elbow and a higher loss limit:",
        "",
        "```toml",
        'extends = "mrm2"',
        'name = "mrm2-patient"',
        "",
        "[[joints]]",
        'name = "elbow"            # the joint of mrm2 this table overrides',
        "command_timeout_s = 0.05",
        "",
        "[safety]",
        "feedback_loss_limit = 10",
        "```",
        "",
        "The resolved profile (and so its hash and plant hash) is the same as that of the same values written "
        "out in full; profiles/mrm2-vm.toml is such a file.",
    ]
    for section in sections:
        lines += ["", f"## {section.title}", ""]
        doc = _doc_of(section.model)
        if doc:
            lines += [_md(doc), ""]
        lines += _section_table(section, by_path)
    lines += [
        "",
        "## [controllers.NAME]",
        "",
        _md(Profile.model_fields["controllers"].description) + ". NAME is a controller the registry knows "
        "(mrm_hil/control/registry.py, the one table of them: the built-in ones below, an installed plugin's, or a "
        "plugin's MODULE:ATTR as a quoted key, `[controllers.\"pkg.mod:MyController\"]`, whose keys are the fields "
        "of its gains model); each key below may be set (`run --controller NAME` refuses any other key, and so does "
        "`profile check`). Their meaning: the gains dataclasses in mrm_hil/control/controllers.py (proposed), baselines.py (drc, dismc) and joint_pd.py, IntentionParams in "
        "mrm_hil/control/intention.py, run's pd in mrm_hil/control/pd.py; the defaults are the runtime's (the laws' "
        "defaults in mrm_hil/control/paper.py, docs/METHOD.md \"Tuning\") over the dataclasses'.",
    ]
    lines += _gain_sections()
    return "\n".join(lines) + "\n"


# =============================================================================== CLI.md


def _plain_help(text: str | None) -> str:
    """A help text as `--help` shows it: typer renders rich markup ([bold]...[/bold]); text that is
    not valid markup (e.g. "[/topic.]field[[i]]") is shown as written rather than failing here."""
    text = (text or "").strip()
    if not text:
        return ""
    try:
        from rich.markup import render

        return render(text).plain
    except Exception:  # rich's MarkupError, or rich missing: the text as written
        return text


def _param_type(param) -> str:
    bare = getattr(param, "bare_type", None)
    if callable(bare):  # typer >= 0.2x (its own click)
        name = str(bare())
        if name.startswith("list[") and name.endswith("]"):
            name = name[5:-1]
    else:  # click's ParamType
        kind = getattr(param, "type", None)
        choices = getattr(kind, "choices", None)
        if choices:
            return "one of " + ", ".join(map(str, choices))
        name = getattr(kind, "name", "") or ""
    return {"str": "text", "text": "text", "int": "integer", "integer": "integer", "integer range": "integer",
            "float": "float", "float range": "float", "bool": "boolean", "boolean": "boolean", "Path": "path",
            "path": "path"}.get(name, name)


def _param_range(param) -> str:
    kind = getattr(param, "type", None)
    low = getattr(param, "min", None)
    high = getattr(param, "max", None)
    if low is None and high is None:
        low, high = getattr(kind, "min", None), getattr(kind, "max", None)
    parts = [f">= {low}" if low is not None else "", f"<= {high}" if high is not None else ""]
    return ", ".join(p for p in parts if p)


def _param_default(param) -> str:
    if getattr(param, "required", False):
        return "required"
    default = param.default
    if callable(default):
        return "computed"
    if getattr(param, "is_flag", False):
        secondary = list(getattr(param, "secondary_opts", []) or [])
        if secondary:
            if default is None:
                return "neither (decided at run time)"
            return _code(param.opts[0] if default else secondary[0])
        return "off" if not default else "on"
    if default is None or default == [] or default == ():
        return "–"
    if isinstance(default, enum.Enum):
        default = default.value
    if isinstance(default, (list, tuple)):
        return ", ".join(_code(str(v)) for v in default)
    return _code(str(default))


def _is_argument(param) -> bool:
    return getattr(param, "param_type_name", "") == "argument" or type(param).__name__.endswith("Argument")


def _usage(path: str, command) -> str:
    pieces = [path, "[OPTIONS]"]
    for p in command.params:
        if not _is_argument(p):
            continue
        name = (p.metavar or p.name or "").upper()
        if getattr(p, "nargs", 1) == -1:
            name += "..."
        pieces.append(name if getattr(p, "required", False) else f"[{name}]")
    if hasattr(command, "commands"):
        pieces.append("COMMAND [ARGS]...")
    return " ".join(pieces)


def _visible_commands(group) -> list[tuple[str, object]]:
    return [(name, cmd) for name, cmd in group.commands.items() if not getattr(cmd, "hidden", False)]


def _command_lines(path: str, command) -> list[str]:
    level = "#" * min(2 + path.count(" "), 4)
    lines = ["", f"{level} {path}", "", f"`{_usage(path, command)}`", ""]
    help_text = _plain_help(command.help)
    if help_text:
        lines += [_md(help_text), ""]
    arguments = [p for p in command.params if _is_argument(p) and not getattr(p, "hidden", False)]
    options = [p for p in command.params if not _is_argument(p) and not getattr(p, "hidden", False)]
    if arguments:
        lines += ["| argument | type | meaning |", "|---|---|---|"]
        for p in arguments:
            required = "" if getattr(p, "required", False) else f" (optional, default {_param_default(p)})"
            lines.append(f"| {_code((p.metavar or p.name).upper())} | {_md(_param_type(p))} | "
                         f"{_md(_plain_help(getattr(p, 'help', None)))}{required} |")
        lines.append("")
    if options:
        lines += ["| option | type | default | meaning |", "|---|---|---|---|"]
        for p in options:
            names = " / ".join(", ".join(_code(o) for o in group)
                               for group in (p.opts, getattr(p, "secondary_opts", []) or []) if group)
            kind = "flag" if getattr(p, "is_flag", False) else _param_type(p)
            if getattr(p, "multiple", False):
                kind += ", repeatable"
            bounds = _param_range(p)
            if bounds:
                kind += f" ({bounds})"
            lines.append(f"| {names} | {_md(kind)} | {_param_default(p)} | {_md(_plain_help(getattr(p, 'help', None)))} |")
        lines.append("")
    if hasattr(command, "commands"):
        lines += ["| command | what it does |", "|---|---|"]
        for name, sub in _visible_commands(command):
            first = _plain_help(sub.help).split("\n\n")[0].split(". ")[0].rstrip(".") + "."
            lines.append(f"| [{_md(name)}](#{_anchor(f'{path} {name}')}) | {_md(first)} |")
    return lines


def _anchor(title: str) -> str:
    """GitHub's anchor of a heading: lower case, spaces to '-', punctuation but '-' and '_' dropped."""
    return "".join(ch for ch in title.lower().replace(" ", "-") if ch.isalnum() or ch in "-_")


def cli_markdown(app=None, prog: str = "mrm-hil") -> str:
    """docs/CLI.md: every command and subcommand of the typer app, from typer's click tree."""
    import typer.main

    if app is None:
        from mrm_hil.cli import app
    root = typer.main.get_command(app)
    lines = [
        "<!-- Generated from the typer app (mrm_hil.cli.app) by `" + REGENERATE + "`: edit the commands' help, "
        "not this file (tests/test_reference.py fails when it is stale). -->",
        "",
        "# Command line reference",
        "",
        "Every command also takes `--help`. Errors are one line on stderr, `mrm-hil: error: ...`, with the exit "
        "codes of README \"Exit codes\" (2: arguments or profile, 3: bus or driver, 4: safety stop, 5: log).",
    ]

    def walk(path: str, command) -> None:
        lines.extend(_command_lines(path, command))
        for name, sub in _visible_commands(command) if hasattr(command, "commands") else []:
            walk(f"{path} {name}", sub)

    walk(prog, root)
    return re.sub(r"\n{3,}", "\n\n", "\n".join(lines)).rstrip("\n") + "\n"


# =============================================================================== writing


def rendered() -> dict[Path, str]:
    """{path relative to the repository: its content as generated now}."""
    return {PROFILE_DOC: profile_markdown(), CLI_DOC: cli_markdown()}


def stale(root: Path = ROOT) -> list[Path]:
    """The generated files under `root` that differ from what the generator renders now."""
    out = []
    for path, text in rendered().items():
        target = root / path
        if not target.is_file() or target.read_text(encoding="utf-8") != text:
            out.append(path)
    return out


def write_docs(root: Path = ROOT) -> list[Path]:
    """Write docs/PROFILE.md and docs/CLI.md under `root`; returns the paths written."""
    written = []
    for path, text in rendered().items():
        target = root / path
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text, encoding="utf-8")
        written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mrm_hil.cli.reference", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 when a file is stale")
    parser.add_argument("--root", type=Path, default=ROOT, help="repository folder (default: this checkout)")
    args = parser.parse_args(argv)
    if args.check:
        old = stale(args.root)
        for path in old:
            print(f"{path}: stale; regenerate with `{REGENERATE}`", file=sys.stderr)
        return 1 if old else 0
    for path in write_docs(args.root):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

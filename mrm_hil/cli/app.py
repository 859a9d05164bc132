"""The mrm-hil typer app, its one-line error handling and the helpers every command module uses.

Every command maps the project's errors to a one-line message on stderr and the exit codes of
README's "Exit codes" (2 arguments/profile, 3 bus/driver, 4 safety stop, 5 log); --debug shows tracebacks.
"""

from __future__ import annotations

import functools
import sys

import typer

from mrm_hil.errors import MrmHilError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Hardware-in-the-loop runtime for modular robot manipulators on CAN (emulated arm included).",
    pretty_exceptions_enable=False,
)
profile_app = typer.Typer(no_args_is_help=True, help="Validate and show profiles.")
app.add_typer(profile_app, name="profile")

_DEBUG = {"on": False}


def _profile_help() -> str:
    from mrm_hil.profiles import shipped_names

    return f"A profile: a .toml file, or a shipped one by name ({', '.join(shipped_names())})."


#: The PROFILE argument's help text of every command.
PROFILE_HELP = _profile_help()


def _fail(message: str, code: int) -> None:
    typer.echo(f"mrm-hil: error: {message}", err=True)
    raise typer.Exit(code)


def handles_errors(fn):
    """One-line errors with the project's exit codes instead of tracebacks."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except MrmHilError as e:
            if _DEBUG["on"]:
                raise
            _fail(str(e), e.exit_code)
        except KeyboardInterrupt:
            _fail("interrupted", 130)

    return wrapper


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks of errors.")) -> None:
    _DEBUG["on"] = debug


# typer >= 0.2x vendors its own copy of click (and no longer installs click): catch typer's
# exceptions, and a standalone click's too where one is installed and used.
try:
    import click as _click

    _EXITS = tuple({_click.exceptions.Exit, typer.Exit})
    _ABORTS = tuple({_click.exceptions.Abort, typer.Abort})
except ImportError:
    _EXITS = (typer.Exit,)
    _ABORTS = (typer.Abort,)


def main() -> None:
    """Console entry point: usage errors exit 2 with one line, project errors with their codes."""
    try:
        rc = app(standalone_mode=False)  # non-standalone: returns typer.Exit's code, raises the rest
    except _EXITS as e:
        sys.exit(e.exit_code)
    except _ABORTS:
        typer.echo("mrm-hil: aborted", err=True)
        sys.exit(130)
    except MrmHilError as e:
        typer.echo(f"mrm-hil: error: {e}", err=True)
        sys.exit(e.exit_code)
    except Exception as e:  # click's or typer's vendored click's ClickException / UsageError
        if not (hasattr(e, "format_message") and hasattr(e, "exit_code")):
            raise
        usage = any(c.__name__ == "UsageError" for c in type(e).__mro__)
        ctx = getattr(e, "ctx", None)
        sub = ctx.command_path.split(" ", 1)[1] if usage and ctx and " " in ctx.command_path else ""
        hint = f" (see: mrm-hil {sub + ' ' if sub else ''}--help)" if usage else ""
        typer.echo(f"mrm-hil: error: {e.format_message()}{hint}", err=True)
        sys.exit(2 if usage else e.exit_code)
    sys.exit(rc if isinstance(rc, int) else 0)

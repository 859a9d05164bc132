"""The mrm-hil command line: thin typer commands over the package, one module per group.

Every command maps the project's errors to a one-line message on stderr and the exit codes of
README's "Exit codes" (2 arguments/profile, 3 bus/driver, 4 safety stop, 5 log); --debug shows
tracebacks. app.py holds the app and the error handling; each command module adds its commands.
"""

from mrm_hil.cli import logs as _logs
from mrm_hil.cli import method as _method
from mrm_hil.cli import realtime as _realtime
from mrm_hil.cli import session as _session  # noqa: F401 - its commands register on import
from mrm_hil.cli import sweep as _sweep
from mrm_hil.cli.app import PROFILE_HELP, app, handles_errors, main

_realtime.register(app)
_logs.register(app)
_method.register(app)
_sweep.register(app)

__all__ = ["app", "main", "handles_errors", "PROFILE_HELP"]

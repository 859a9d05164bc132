"""Folders that outputs go into (logs, truth logs, figures, experiment results, bench lines).

One rule for every command: a folder is made on demand, with its parents, and a folder that cannot
be made or written is a LogError (exit 5) naming the output and why, before any work whose result
would have nowhere to go (a session, a calibration, an experiment).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from mrm_hil.errors import LogError

__all__ = ["output_folder"]


def output_folder(folder: str | Path, what: str) -> Path:
    """Make `folder` (and its parents) and check a file can be created in it; `what` names the
    output in the error, e.g. "log logs/a.mcap" or "figures to out/"."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise LogError(f"cannot write {what}: {_why_no_folder(folder, e)}") from None
    # mkdir succeeds on an existing folder whatever its permissions (and root passes every
    # permission check while /proc and /sys still refuse files): only creating a file tells
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise LogError(f"cannot write {what}: folder {folder} is not writable ({e.strerror or e})") from None
    return folder


def _why_no_folder(folder: Path, error: OSError) -> str:
    # the nearest existing ancestor says more than errno: "Not a directory" names no path
    for ancestor in (folder, *folder.parents):
        if ancestor.exists():
            if not ancestor.is_dir():
                return f"{ancestor} is a file, not a folder"
            break
    return f"cannot create folder {folder} ({error.strerror or error})"

"""The torque tables' files: where a profile's table lives, finding, loading (checked against the
profile's plant hash) and saving it atomically. The controllers read them (control/paper.py); the
calibration writes them (mrm_hil/calibration.py).

Default file: ``profile.calibration_path`` if the profile names one (``{name}`` and
``{plant_hash}`` are substituted; a relative path is relative to the working directory), else
``$MRM_HIL_CALIBRATION_DIR/<name>-<plant_hash>.npz`` with the user's cache folder
(``~/.cache/mrm-hil/calibration`` on Linux) as the default directory.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

from mrm_hil.config import Profile
from mrm_hil.control.torque_table import TorqueDatabase
from mrm_hil.errors import ConfigError


def calibration_dir() -> Path:
    """$MRM_HIL_CALIBRATION_DIR, else <the user's cache folder>/calibration (~/.cache/mrm-hil/
    calibration on Linux): the same tables whatever folder a command runs from."""
    from mrm_hil.kernels import user_cache_dir

    return Path(os.environ.get("MRM_HIL_CALIBRATION_DIR") or user_cache_dir() / "calibration")


def calibration_path(profile: Profile) -> Path:
    """Where the profile's table lives (see the module docstring)."""
    if profile.calibration_path:
        try:
            text = profile.calibration_path.format(name=profile.name, plant_hash=profile.plant_hash)
        except (KeyError, IndexError, ValueError) as e:
            raise ConfigError(f"profile {profile.name}: calibration_path: bad placeholder ({e})") from e
        return Path(text).expanduser()
    return calibration_dir() / f"{profile.name}-{profile.plant_hash}.npz"


def find_table(profile: Profile) -> Path | None:
    """The profile's table: its default path, else (without an explicit calibration_path) any
    table of the same plant hash in the calibration directory (e.g. mrm2-vm shares mrm2's plant)."""
    path = calibration_path(profile)
    if path.is_file():
        return path
    if not profile.calibration_path and path.parent.is_dir():
        same = sorted(path.parent.glob(f"*-{profile.plant_hash}.npz"))
        if same:
            return same[0]
    return None


def missing_message(profile: Profile, path: Path) -> str:
    others = sorted(p.name for p in path.parent.glob(f"{profile.name}-*.npz")) if path.parent.is_dir() else []
    hint = f"; {', '.join(others)} in {path.parent} belong to other plant hashes" if others else ""
    return (f"no calibration table for profile {profile.name}: run `mrm-hil calibrate {profile.name}` "
            f"(or mrm_hil.calibration.ensure_calibration(profile) from Python; expected {path}{hint})")


def check_table(profile: Profile, db: TorqueDatabase, what: str) -> None:
    """Refuse a table of another plant (stale) or another number of joints (ConfigError)."""
    if db.n != profile.n_joints:
        raise ConfigError(f"calibration table {what} has {db.n} joints, profile {profile.name} has {profile.n_joints}")
    if db.profile_hash != profile.plant_hash:
        raise ConfigError(
            f"calibration table {what} is stale: recorded for plant hash {db.profile_hash or '(none)'}, "
            f"profile {profile.name} has {profile.plant_hash}: run `mrm-hil calibrate {profile.name}`"
        )


def database_from_bytes(profile: Profile, data: bytes, what: str) -> TorqueDatabase:
    try:
        db = TorqueDatabase.from_bytes(data)
    except ConfigError as e:
        raise ConfigError(f"calibration table {what}: {e}") from e
    check_table(profile, db, what)
    return db


def load_calibration(profile: Profile, path: Path | None = None) -> TorqueDatabase:
    path = calibration_path(profile) if path is None else Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(missing_message(profile, path)) from None
    except OSError as e:
        raise ConfigError(f"calibration table {path}: cannot read ({e.strerror})") from e
    return database_from_bytes(profile, data, str(path))


def save_calibration(db: TorqueDatabase, path: Path) -> Path:
    """Write atomically: a temporary file of this writer's own in the same folder, renamed over
    the target. Two processes saving the same table at once (two test workers, two sessions
    calibrating on a fresh machine) each rename a whole file; a reader sees one or the other,
    never a mix, and no temporary file is left behind."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # created exclusively under a name no other writer uses, with the mode any new file gets
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb") as f:
            f.write(db.to_bytes())
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise ConfigError(f"calibration table {path}: cannot write ({e.strerror})") from e
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return path

"""A wheel (not an editable install) carries the drivers, the DBC and the profiles, and runs."""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_installs_and_runs_from_outside_the_checkout(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", str(dist), str(ROOT)],
        check=True, capture_output=True, text=True,
    )
    wheel = next(dist.glob("mrm_hil-*.whl"))
    env_dir = tmp_path / "venv"
    # system site-packages: the dependencies already installed here, so no download is needed
    venv.EnvBuilder(system_site_packages=True, with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--force-reinstall", str(wheel)], check=True, capture_output=True)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    # a cache folder of this test's own, as a new user's (XDG_CACHE_HOME: platformdirs on Linux)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NUMBA_CACHE_DIR", "MRM_HIL_CALIBRATION_DIR")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")
    where = subprocess.run(
        [str(py), "-c", "import mrm_hil, mrm_hil.drivers.mrmcan as m; print(mrm_hil.__file__); print(m.PROTOCOL.dbc_path)"],
        cwd=outside, env=env, check=True, capture_output=True, text=True,
    ).stdout.split()
    assert str(env_dir) in where[0], f"imported the checkout, not the wheel: {where[0]}"
    assert where[1].endswith("mrmcan.dbc") and str(env_dir) in where[1]
    run = subprocess.run(
        [str(env_dir / "bin" / "mrm-hil"), "run", "mrm2", "--lockstep", "--duration", "1", "--controller", "pd"],
        cwd=outside, env=env, capture_output=True, text=True, timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    logs = list((outside / "logs").glob("mrm2-pd-*.mcap"))
    assert len(logs) == 1
    # the first run compiled the kernels, said so, and cached them in the user's cache folder,
    # never in site-packages (which may be read-only; as root here a chmod would not show it)
    assert "compiling the numba kernels" in run.stderr and str(tmp_path / "cache" / "mrm-hil" / "numba") in run.stderr
    cached = list((tmp_path / "cache" / "mrm-hil" / "numba").rglob("*.nbi"))
    assert len(cached) >= 10, cached
    package = Path(where[0]).parent
    assert not list(package.rglob("*.nbi")) and not list(package.rglob("*.nbc"))
    again = subprocess.run(
        [str(env_dir / "bin" / "mrm-hil"), "run", "mrm2", "--lockstep", "--duration", "1", "--controller", "pd"],
        cwd=outside, env=env, capture_output=True, text=True, timeout=300,
    )
    assert again.returncode == 0 and "compiling" not in again.stderr, again.stderr


def test_the_package_data_a_wheel_carries_is_in_the_tree():
    """What the wheel test installs, checked without building one: every package the setuptools
    configuration names has its folder, and the data files it ships (the DBC, the protocol notes,
    the shipped profiles) exist where its package-data patterns look."""
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = config["package-dir"]

    def folder(package: str) -> Path:
        for prefix in sorted(dirs, key=len, reverse=True):  # the longest mapped prefix wins
            if package == prefix or package.startswith(prefix + "."):
                rest = package[len(prefix):].lstrip(".")
                return ROOT / dirs[prefix] / Path(*rest.split(".")) if rest else ROOT / dirs[prefix]
        return ROOT / Path(*package.split("."))

    for package in config["packages"]:
        assert (folder(package) / "__init__.py").is_file(), package
    for package, patterns in config["package-data"].items():
        for pattern in patterns:
            assert list(folder(package).glob(pattern)), (package, pattern)
    assert (folder("mrm_hil.drivers.mrmcan") / "mrmcan.dbc").is_file()
    assert {p.stem for p in folder("mrm_hil.profiles").glob("*.toml")} >= {"mrm2", "mrm3", "mrm2-vm"}

"""Shipped robot/session profiles (package data, found by name)."""

from importlib import resources


def shipped_names() -> list[str]:
    """The names of the shipped profiles (their files without .toml), sorted."""
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".toml"))

"""Scenario files (``scenarios/*.toml``): schema, validation and loading.

``load("leader-follow")`` finds a scenario by name in the repository's ``scenarios/``
folder; ``load("path/to/file.toml")`` reads a file.  Errors are :class:`ScenarioError`
and name the offending key."""

from __future__ import annotations

import tomllib
from pathlib import Path

from .schema import Scenario, ScenarioError, parse

__all__ = ["Scenario", "ScenarioError", "parse", "load", "resolve", "SCENARIO_DIR"]

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"


def resolve(name_or_path: str | Path) -> Path:
    """A scenario name (``leader-follow``) or a path to a TOML file → the file's path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError("", f"scenario file not found: {p}")
        return p
    cand = SCENARIO_DIR / f"{name_or_path}.toml"
    if cand.is_file():
        return cand
    known = ", ".join(sorted(f.stem for f in SCENARIO_DIR.glob("*.toml")))
    raise ScenarioError("", f"no scenario named {name_or_path!r} (known: {known})")


def load(name_or_path: str | Path) -> Scenario:
    path = resolve(name_or_path)
    try:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("", f"not valid TOML: {e}", str(path)) from None
    return parse(table, str(path))

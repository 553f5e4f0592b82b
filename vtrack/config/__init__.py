"""Scenario files (``vtrack/config/scenarios/*.toml``): schema, validation and loading.

``load("leader-follow")`` finds a scenario by name among the shipped ones
(``vtrack/config/scenarios/``, package data); ``load("path/to/file.toml")`` reads a file.  Errors are :class:`ScenarioError`
and name the offending key."""

from __future__ import annotations

import tomllib
from pathlib import Path

from .schema import Scenario, ScenarioError, parse

__all__ = ["Scenario", "ScenarioError", "parse", "load", "load_table", "dumps", "resolve",
           "SCENARIO_DIR"]

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"  # package data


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


def load_table(name_or_path: str | Path) -> tuple[dict, Path]:
    """The scenario file's raw TOML table and its path (not validated)."""
    path = resolve(name_or_path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f), path
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("", f"not valid TOML: {e}", str(path)) from None
    except UnicodeDecodeError as e:
        raise ScenarioError("", f"not UTF-8 text (byte {e.start}: {e.reason}); a scenario "
                            "is a UTF-8 TOML file", str(path)) from None
    except OSError as e:
        raise ScenarioError("", f"cannot be read: {e.strerror or e}", str(path)) from None


def load(name_or_path: str | Path) -> Scenario:
    table, path = load_table(name_or_path)
    return parse(table, str(path))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        import json
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps(table: dict, _prefix: str = "") -> str:
    """A scenario table back to TOML (scalars, arrays, tables, arrays of tables): what
    ``sitl run`` writes as the run folder's ``scenario.toml``."""
    lines, subs = [], []
    for k, v in table.items():
        if isinstance(v, dict):
            subs.append((k, v, False))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            subs.append((k, v, True))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v, many in subs:
        name = f"{_prefix}.{k}" if _prefix else k
        for item in (v if many else [v]):
            out += f"\n[[{name}]]\n" if many else f"\n[{name}]\n"
            out += dumps(item, name)
    return out

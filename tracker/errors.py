"""Errors a user sees: each names the file, field or parameter and what was expected."""

from __future__ import annotations

from pathlib import Path

from pydantic import ValidationError


class ConfigError(ValueError):
    """A configuration or data-set file is invalid."""


class DataError(ValueError):
    """Input data (images, videos, poses, truth) is missing or unusable."""


def format_validation_error(path: str | Path, exc: ValidationError) -> str:
    """One line per problem: 'FILE: field.path: what was expected (got VALUE)'."""
    lines = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"])
        if e["type"] == "value_error":
            # a validator's own check: its message says what it expected and got (a model
            # validator's names the fields itself: no location)
            lines.append(f"{path}: {loc + ': ' if loc else ''}{e['msg'].removeprefix('Value error, ')}")
            continue
        loc = loc or "(top level)"
        got = e.get("input")
        got_s = repr(got)
        if len(got_s) > 60:
            got_s = got_s[:57] + "..."
        lines.append(f"{path}: {loc}: {e['msg']} (got {got_s})")
    return "\n".join(lines)


def yaml_problem(exc: Exception) -> str:
    """A YAML parser error in one line: where it broke and why (PyYAML's text spans lines)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    return f"at line {mark.line + 1} column {mark.column + 1}: {problem}" if mark is not None else problem


def load_yaml_file(path: str | Path, what: str, error: type[ValueError] = ConfigError) -> object:
    """Parse a YAML file; a missing or malformed file is `error` naming the file and `what` it is."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} not found")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise error(f"{path}: invalid YAML {yaml_problem(exc)}") from None


def load_json_file(path: str | Path, what: str, error: type[ValueError] = ConfigError) -> object:
    """Parse a JSON file; a missing or malformed file is `error` naming the file, `what` it
    is, and where the JSON breaks."""
    import json

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise error(f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None


def length_scale(doc: dict, path: str | Path, error: type[ValueError] = DataError) -> float:
    """A YAML document's `units:` (m, the default, or mm) as the factor to metres."""
    units = doc.get("units", "m")
    if units not in ("m", "mm"):
        raise error(f"{path}: units: expected 'm' or 'mm', got {units!r}")
    return 1e-3 if units == "mm" else 1.0

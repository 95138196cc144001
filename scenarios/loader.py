"""Load a scenario: built-in name or file, ``extends`` inheritance, ``--set`` overrides, validation.

Built-in scenarios are the ``*.toml`` files of this package. A file may say ``extends = "paper-sim1"``
and give only what differs (tables merge key by key; arrays and scalars replace). ``--set key=value``
overrides address dotted keys; ``outer.X`` and ``inner.X`` are short for the active method's
``controllers.<method>.outer.X``. Values are parsed as TOML (``0.1``, ``true``, ``[1, 2]``, ``"ftc"``);
a bare word is taken as a string.
"""

from __future__ import annotations

import copy
import math
from importlib import resources
from pathlib import Path
from typing import Any

import tomllib

from quadfleet.errors import ScenarioError
from quadfleet.scenarios.schema import METHODS, validate

DEFAULT_SCENARIO = "paper-sim1"


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with quadfleet."""
    return sorted(p.name[:-5] for p in resources.files("quadfleet.scenarios").iterdir() if p.name.endswith(".toml"))


def _read_toml(text: str, source: str) -> dict:
    try:
        return tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, or an integer literal beyond Python's digit limit
        raise ScenarioError(source, "<file>", f"malformed TOML: {exc}") from None


def _read_source(name_or_path: str) -> tuple[dict, str]:
    path = Path(name_or_path)
    if name_or_path in builtin_names():
        text = resources.files("quadfleet.scenarios").joinpath(f"{name_or_path}.toml").read_text()
        return _read_toml(text, f"scenario '{name_or_path}'"), name_or_path
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ScenarioError("scenario", name_or_path, "no such file")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError("scenario", name_or_path, f"cannot read file: {exc}") from None
        return _read_toml(text, str(path)), str(path)
    raise ScenarioError(
        "scenario", name_or_path, f"neither a file nor a built-in scenario ({', '.join(builtin_names())})"
    )


def deep_merge(base: dict, over: dict) -> dict:
    """Tables merge recursively; every other value in ``over`` replaces the one in ``base``."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _resolve_extends(raw: dict, source: str, depth: int = 0) -> dict:
    parent = raw.get("extends")
    if parent is None:
        return raw
    if not isinstance(parent, str):
        raise ScenarioError("extends", parent, "expected the name of a built-in scenario or a file path")
    if depth > 8:
        raise ScenarioError("extends", parent, "inheritance is nested too deeply (a cycle?)")
    base, base_source = _read_source(parent)
    base = _resolve_extends(base, base_source, depth + 1)
    merged = deep_merge(base, {k: v for k, v in raw.items() if k != "extends"})
    return merged


def parse_value(text: str) -> Any:
    """A --set value: TOML syntax, or a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except ValueError:  # TOMLDecodeError, or an integer literal beyond Python's digit limit
        return text


def apply_override(sc: dict, assignment: str) -> None:
    """Apply one ``key=value`` override in place; unknown paths are errors."""
    if "=" not in assignment:
        raise ScenarioError("--set", assignment, "expected key=value")
    key, text = assignment.split("=", 1)
    key = key.strip()
    value = parse_value(text.strip())
    parts = key.split(".")
    if parts[0] in ("outer", "inner") and len(parts) == 2:
        method = sc.get("method")
        parts = ["controllers", str(method), parts[0], parts[1]]
    node = sc
    for i, part in enumerate(parts[:-1]):
        if part == "controllers" and i == 0:
            node = node.setdefault("controllers", {})
            continue
        if parts[0] == "controllers" and i in (1, 2):
            if i == 1 and part not in METHODS:
                raise ScenarioError(key, value, f"unknown method '{part}' (methods: {', '.join(METHODS)})")
            node = node.setdefault(part, {})
            continue
        if not isinstance(node, dict) or part not in node or not isinstance(node[part], dict):
            raise ScenarioError(key, value, "unknown scenario key")
        node = node[part]
    last = parts[-1]
    in_gain_table = parts[0] == "controllers" and len(parts) == 4
    if not in_gain_table and last not in node:
        raise ScenarioError(key, value, "unknown scenario key")
    node[last] = value


def load_scenario(name_or_path: str | None = None, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """The merged, overridden and validated scenario (a plain nested dict of TOML values)."""
    raw, source = _read_source(name_or_path or DEFAULT_SCENARIO)
    sc = _resolve_extends(raw, source)
    for assignment in overrides:
        apply_override(sc, assignment)
    check_integer_range(sc)
    validate(sc)
    return sc


INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def check_integer_range(node: Any, field: str = "") -> None:
    """TOML integers are 64-bit; ``tomllib`` accepts any size, which numpy and float() cannot take."""
    if isinstance(node, dict):
        for key, value in node.items():
            check_integer_range(value, f"{field}.{key}" if field else str(key))
    elif isinstance(node, list):
        for i, value in enumerate(node, start=1):
            check_integer_range(value, f"{field}[{i}]")
    elif isinstance(node, int) and not isinstance(node, bool) and not INT64_MIN <= node <= INT64_MAX:
        digits = len(str(abs(node)))
        raise ScenarioError(field, f"<integer of {digits} digits>", "out of the 64-bit integer range of TOML")


# --- writing the resolved scenario back as TOML (stored in every log) ---------------------------------


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    if hasattr(value, "tolist"):
        return _fmt(value.tolist())
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_fmt(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def dumps(sc: dict) -> str:
    """Serialise a scenario dict as TOML (round-trips through ``tomllib``)."""
    lines: list[str] = []

    def emit(table: dict, prefix: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and not _is_table_array(v)}
        for k, v in scalars.items():
            lines.append(f"{k} = {_fmt(v)}")
        for k, v in table.items():
            if isinstance(v, dict):
                name = f"{prefix}{k}"
                lines.append("")
                lines.append(f"[{name}]")
                emit(v, name + ".")
            elif _is_table_array(v):
                for item in v:
                    lines.append("")
                    lines.append(f"[[{prefix}{k}]]")
                    emit(item, f"{prefix}{k}.")

    emit(sc, "")
    return "\n".join(lines).strip() + "\n"

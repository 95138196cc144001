"""Load a scenario: built-in name or file, ``extends`` inheritance, ``--set`` overrides, validation.

Built-in scenarios are the ``*.toml`` files of this package. A file may say ``extends = "paper-sim1"``
and give only what differs (tables merge key by key; arrays and scalars replace); a relative path in
``extends`` is relative to the folder of the file that says it (not the working directory), and a
built-in scenario extends built-in scenarios only. ``--set key=value`` overrides address dotted keys;
``outer.X`` and ``inner.X`` are short for the active method's ``controllers.<method>.outer.X``. Values
are parsed as TOML (``0.1``, ``true``, ``[1, 2]``, ``"ftc"``); a bare word is taken as a string.

Everything that can be known before t = 0 is checked here (``scenarios.schema.validate`` and
``scenarios.checks``), so a run never starts on input it will reject. :func:`scenario_files` lists the
files of an ``extends`` chain (an output must never overwrite one of them), :func:`dumps` writes a
scenario back as TOML that reads back to the same values, every string included.
"""

from __future__ import annotations

import copy
import math
import re
from importlib import resources
from pathlib import Path
from typing import Any

import tomllib

from quadfleet.errors import ScenarioError
from quadfleet.scenarios.checks import MAX_STEPS, check_before_running
from quadfleet.scenarios.schema import METHODS, validate

DEFAULT_SCENARIO = "paper-sim1"
#: how many files an ``extends`` chain may have
MAX_EXTENDS_DEPTH = 8


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with quadfleet."""
    return sorted(p.name[:-5] for p in resources.files("quadfleet.scenarios").iterdir() if p.name.endswith(".toml"))


def _read_toml(text: str, source: str) -> dict:
    try:
        return tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, or an integer literal beyond Python's digit limit
        raise ScenarioError(source, "<file>", f"malformed TOML: {exc}") from None


def _locate(name_or_path: str, folder: Path | None, field: str) -> Path | None:
    """The file ``name_or_path`` names (``None``: a built-in scenario), relative to ``folder`` if given."""
    if name_or_path in builtin_names():
        return None
    path = Path(name_or_path)
    if folder is not None and not path.is_absolute():
        path = folder / path
    try:
        exists, is_file = path.exists(), path.is_file()
    except OSError as exc:  # a name too long, a loop of links
        raise ScenarioError(field, name_or_path, exc.strerror or str(exc)) from None
    if path.suffix == ".toml" or exists:
        if not is_file:
            where = f" (relative to '{folder}', the folder of the file that extends it)" if folder else ""
            raise ScenarioError(field, name_or_path, f"no such file{where}")
        return path
    raise ScenarioError(field, name_or_path, f"neither a file nor a built-in scenario ({', '.join(builtin_names())})")


def _read_source(
    name_or_path: str, folder: Path | None = None, field: str = "scenario"
) -> tuple[dict, str, Path | None]:
    """(table, label, file or None for a built-in) of a scenario name or file (relative to ``folder``)."""
    path = _locate(name_or_path, folder, field)
    if path is None:
        text = resources.files("quadfleet.scenarios").joinpath(f"{name_or_path}.toml").read_text()
        return _read_toml(text, f"scenario '{name_or_path}'"), name_or_path, None
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(field, name_or_path, f"cannot read file: {exc}") from None
    return _read_toml(text, str(path)), str(path), path


def deep_merge(base: dict, over: dict) -> dict:
    """Tables merge recursively; every other value in ``over`` replaces the one in ``base``."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _resolve_extends(raw: dict, file: Path | None, chain: list[Path], builtin: bool = False) -> dict:
    """``raw`` merged over what it extends; the files of the chain are appended to ``chain``.

    ``file``: the file ``raw`` was read from (None: a built-in scenario, which extends built-ins only).
    """
    parent = raw.get("extends")
    if parent is None:
        return raw
    if not isinstance(parent, str):
        raise ScenarioError("extends", parent, "expected the name of a built-in scenario or a file path")
    if len(chain) >= MAX_EXTENDS_DEPTH:
        raise ScenarioError("extends", parent, f"more than {MAX_EXTENDS_DEPTH} files extend each other")
    if builtin and parent not in builtin_names():
        raise ScenarioError("extends", parent, "a built-in scenario extends built-in scenarios only")
    base, _, base_file = _read_source(parent, None if file is None else file.parent, "extends")
    if base_file is not None:
        seen = [c.resolve() for c in chain]
        if base_file.resolve() in seen:
            cycle = " -> ".join(str(c) for c in (*chain, base_file))
            raise ScenarioError("extends", parent, f"the files extend each other in a cycle ({cycle})")
        chain.append(base_file)
    base = _resolve_extends(base, base_file, chain, builtin=builtin or base_file is None)
    return deep_merge(base, {k: v for k, v in raw.items() if k != "extends"})


def scenario_files(name_or_path: str | None) -> list[Path]:
    """The files a scenario is read from: the file itself, then every file of its ``extends`` chain
    (built-in scenarios are not files); raises ScenarioError as :func:`load_scenario` does."""
    raw, _, file = _read_source(name_or_path or DEFAULT_SCENARIO)
    chain = [] if file is None else [file]
    _resolve_extends(raw, file, chain, builtin=file is None)
    return chain


def protected_files(name_or_path: str | None) -> list[tuple[Path, str]]:
    """(file, what it is) of every file of a scenario's chain, for outputs that must never replace one
    (``quadfleet.files.check_destination``); empty if the scenario cannot be read (reported elsewhere)."""
    try:
        files = scenario_files(name_or_path)
    except ScenarioError:
        return []
    return [
        (f, "the scenario file itself" if k == 0 else f"'{f}', a scenario file it extends") for k, f in enumerate(files)
    ]


def parse_value(text: str) -> Any:
    """A --set value: TOML syntax, or a bare string."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # bytes of the command line that are not UTF-8
        raise ScenarioError("--set", text.encode("utf-8", "backslashreplace").decode(), "not valid UTF-8") from None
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


def load_scenario(
    name_or_path: str | None = None, overrides: list[str] | tuple[str, ...] = (), max_steps: int | None = MAX_STEPS
) -> dict:
    """The merged, overridden and validated scenario (a plain nested dict of TOML values).

    Checked as far as anything can be before t = 0 (``scenarios.checks.check_before_running``);
    ``max_steps``: the largest number of communication steps a run may have (None: no limit).
    """
    raw, _, file = _read_source(name_or_path or DEFAULT_SCENARIO)
    sc = _resolve_extends(raw, file, [] if file is None else [file], builtin=file is None)
    for assignment in overrides:
        apply_override(sc, assignment)
    check_integer_range(sc)
    validate(sc)
    check_before_running(sc, max_steps)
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


#: what a TOML basic string must escape besides the backslash and the quote: every control character
#: (U+0000-U+001F, U+007F); tab, newline and the others with a short form get it
_SHORT_ESCAPES = {"\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r", '"': '\\"', "\\": "\\\\"}
_NEEDS_ESCAPE = re.compile(r'[\x00-\x1f\x7f"\\]')
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def toml_string(text: str) -> str:
    """``text`` as a TOML basic string that ``tomllib`` reads back exactly (any character a TOML string
    can hold: newlines, quotes, backslashes, control characters, any Unicode)."""
    body = _NEEDS_ESCAPE.sub(lambda m: _SHORT_ESCAPES.get(m.group(), f"\\u{ord(m.group()):04X}"), text)
    return f'"{body}"'


def toml_key(key: str) -> str:
    """A key as TOML writes it: bare if it can be, else quoted."""
    return key if _BARE_KEY.match(key) else toml_string(key)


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
        return toml_string(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    if hasattr(value, "tolist"):
        return _fmt(value.tolist())
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{toml_key(str(k))} = {_fmt(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def dumps(sc: dict) -> str:
    """Serialise a scenario dict as TOML (round-trips through ``tomllib``)."""
    lines: list[str] = []

    def emit(table: dict, prefix: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and not _is_table_array(v)}
        for k, v in scalars.items():
            lines.append(f"{toml_key(k)} = {_fmt(v)}")
        for k, v in table.items():
            if isinstance(v, dict):
                name = f"{prefix}{toml_key(k)}"
                lines.append("")
                lines.append(f"[{name}]")
                emit(v, name + ".")
            elif _is_table_array(v):
                for item in v:
                    lines.append("")
                    lines.append(f"[[{prefix}{toml_key(k)}]]")
                    emit(item, f"{prefix}{toml_key(k)}.")

    emit(sc, "")
    return "\n".join(lines).strip() + "\n"

"""Property-based hardening of the scenario path (docs/faults.md, "Hardening"): mutated scenario files never crash.

Hypothesis starts from the built-in ``paper-sim1`` TOML, mutates it (deletes keys, changes types, puts
random numbers, strings, arrays and tables into random fields, adds unknown keys, breaks the TOML
syntax, writes ``extends`` files, including one that extends itself) and runs
``quadfleet run FILE --set duration=0.01 -q -o OUT`` in-process through click's ``CliRunner`` with
``catch_exceptions=False``. Every outcome must be one of:

* exit 0 and a finished log at OUT;
* exit 1 and a finished log (the run diverged or a component failed; the log says why);
* exit 2, exactly one line ``error: ...`` on stderr and no file at OUT.

A traceback (any exception escaping the command) fails the test with the example that caused it.

Scenarios that are valid but merely slow (a communication step below 0.1 ms, hundreds of RK4
sub-steps) are skipped with ``assume``: they are correct input, just not a 10 ms smoke run.
"""

from __future__ import annotations

import copy
import math
import os
import tempfile
import warnings
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
import tomllib

hypothesis = pytest.importorskip("hypothesis")
from click.testing import CliRunner  # noqa: E402
from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from quadfleet.cli.main import main  # noqa: E402
from quadfleet.errors import ScenarioError  # noqa: E402
from quadfleet.runlog.reader import read_log  # noqa: E402
from quadfleet.scenarios.loader import dumps, load_scenario  # noqa: E402

BASE_TEXT = resources.files("quadfleet.scenarios").joinpath("paper-sim1.toml").read_text()
BASE = tomllib.loads(BASE_TEXT)
#: backends that would build FMUs (minutes): never generated as values
SLOW_VALUES = {"fmu2", "fmu3"}


def all_paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into the scenario's tables and array elements (tables, arrays and leaves)."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append(prefix + (k,))
            out += all_paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append(prefix + (i,))
            out += all_paths(v, prefix + (i,))
    return out


PATHS = all_paths(BASE)


def get(node: Any, path: tuple) -> Any:
    for p in path:
        node = node[p]
    return node


def exists(node: Any, path: tuple) -> bool:
    try:
        get(node, path)
        return True
    except (KeyError, IndexError, TypeError):
        return False


TABLE_PATHS = [()] + [p for p in PATHS if isinstance(get(BASE, p), dict)]

# --- value strategies ------------------------------------------------------------------------------------
special_numbers = st.sampled_from(
    [
        0,
        -1,
        1,
        2,
        7,
        10**6,
        -(10**6),
        2**63 - 1,
        -(2**63),
        10**30,
        10**400,
        0.0,
        -0.0,
        1e-300,
        5e-324,
        1e300,
        -1e300,
        0.5,
        1.5,
        -2.5,
        math.inf,
        -math.inf,
        math.nan,
    ]
)
scalars = st.one_of(
    st.integers(min_value=-(10**9), max_value=10**9),
    st.floats(allow_nan=True, allow_infinity=True),
    special_numbers,
    st.booleans(),
    st.text(max_size=12).filter(lambda s: s not in SLOW_VALUES),
    st.sampled_from(
        [
            "",
            "paper-sim1",
            "physical",
            "aftntsc",
            "ccfc",
            "ftc",
            "thrust",
            "force",
            "jacobi",
            "gauss-seidel",
            "per-vehicle",
            "fleet",
            "native",
            "all",
            "neighbours",
            "x" * 300,
        ]
    ),
)
values = st.recursive(
    scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=7),
        st.dictionaries(st.text(min_size=1, max_size=6), children, max_size=3),
    ),
    max_leaves=14,
)
number_lists = st.lists(st.lists(st.floats(-100, 100), min_size=0, max_size=5), min_size=0, max_size=8)


def perturbed(value: Any, factor: float, shift: int) -> Any:
    """Numbers scaled (floats) or shifted (integers), recursively through arrays; other values as they are."""
    if isinstance(value, bool) or isinstance(value, str):
        return value
    if isinstance(value, int):
        return value + shift
    if isinstance(value, float):
        return value * factor
    if isinstance(value, list):
        return [perturbed(v, factor, shift) for v in value]
    if isinstance(value, dict):
        return {k: perturbed(v, factor, shift) for k, v in value.items()}
    return value


def retype(value: Any) -> list[Any]:
    """Same content, other TOML types."""
    return [str(value), [value], {"value": value}, [[value]], True, value if isinstance(value, str) else "text"]


@st.composite
def mutation(draw) -> tuple:
    kind = draw(st.sampled_from(["delete", "set", "set", "retype", "add", "shape", "swap", "perturb", "perturb"]))
    if kind == "add":
        return (kind, draw(st.sampled_from(TABLE_PATHS)), draw(st.text(min_size=1, max_size=8)), draw(values))
    path = draw(st.sampled_from(PATHS))
    if kind == "set":
        return (kind, path, draw(values))
    if kind == "retype":
        return (kind, path, draw(st.integers(0, 5)))
    if kind == "shape":
        return (kind, path, draw(number_lists))
    if kind == "swap":
        return (kind, path, draw(st.sampled_from(PATHS)))
    if kind == "perturb":  # keep the type, change the number: reaches the deeper (component) checks
        return (
            kind,
            path,
            draw(st.sampled_from([-1.0, 0.0, 0.5, 2.0, 10.0, 1e3, -1e-3, 1e300, 1e-300])),
            draw(st.integers(-3, 3)),
        )
    return (kind, path)


def apply(sc: dict, m: tuple) -> None:
    kind, path = m[0], m[1]
    if kind == "add":
        if exists(sc, path) and isinstance(get(sc, path), dict):
            get(sc, path)[m[2]] = m[3]
        return
    if not path or not exists(sc, path):
        return
    parent, key = get(sc, path[:-1]), path[-1]
    if kind == "delete":
        del parent[key]
    elif kind == "set":
        parent[key] = m[2]
    elif kind == "retype":
        parent[key] = retype(parent[key])[m[2]]
    elif kind == "shape":
        parent[key] = m[2]
    elif kind == "swap" and exists(sc, m[2]):
        parent[key] = copy.deepcopy(get(sc, m[2]))
    elif kind == "perturb":
        parent[key] = perturbed(parent[key], m[2], m[3])


@st.composite
def text_damage(draw, text: str) -> str:
    kind = draw(st.sampled_from(["none", "none", "truncate", "drop_line", "insert", "duplicate_line"]))
    lines = text.splitlines(keepends=True)
    if kind == "truncate":
        return text[: draw(st.integers(0, len(text)))]
    if kind == "drop_line" and lines:
        del lines[draw(st.integers(0, len(lines) - 1))]
    elif kind == "duplicate_line" and lines:
        i = draw(st.integers(0, len(lines) - 1))
        lines.insert(i, lines[i])
    elif kind == "insert":
        pos = draw(st.integers(0, len(text)))
        return (
            text[:pos]
            + draw(st.sampled_from(["[", "]", "=", '"', "\n", "[[x]]\n", "{", "\x00", "é", "#"]))
            + text[pos:]
        )
    return "".join(lines)


@st.composite
def scenario_file(draw) -> tuple[str, str]:
    """(style, text) of a mutated scenario."""
    style = draw(st.sampled_from(["full", "full", "extends", "self", "raw"]))
    if style == "raw":  # arbitrary text, mostly not TOML at all
        return style, draw(st.one_of(st.text(max_size=200), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
    if style == "self":  # a file that extends itself: the loader must see the cycle
        return style, 'extends = "@SELF@"\nduration = 1.0\n'
    if style == "extends":
        override: dict = {}
        for _ in range(draw(st.integers(0, 3))):
            path = draw(st.sampled_from([p for p in PATHS if all(isinstance(k, str) for k in p)]))
            node = override
            for k in path[:-1]:
                node = node.setdefault(k, {}) if isinstance(node.get(k, {}), dict) else {}
            node[path[-1]] = draw(values)
        parent = draw(st.sampled_from(["paper-sim1", "paper-sim1", "physical", "no-such-scenario", "", 7]))
        override = {"extends": parent, **override}
        return style, draw(text_damage(dumps(override)))
    sc = copy.deepcopy(BASE)
    for m in draw(st.lists(mutation(), min_size=1, max_size=4)):
        apply(sc, m)
    return style, draw(text_damage(dumps(sc)))


def slow_but_valid(path: Path) -> bool:
    """A scenario that loads but would take long for a smoke run (tiny step, many sub-steps, FMUs)."""
    try:
        sc = load_scenario(str(path), ["duration=0.01"])
    except ScenarioError:
        return False
    timing = sc["timing"]
    backends = [sc["plant"].get("backend"), sc["leader"].get("backend")]
    for tables in sc.get("controllers", {}).values():
        backends += [t.get("backend") for t in tables.values() if isinstance(t, dict)]
    return (
        timing["step"] < 1e-4
        or timing["plant_substeps"] > 50
        or len(sc["fleet"]["initial_position"]) > 50
        or any(b in SLOW_VALUES for b in backends)
    )


def check_outcome(path: Path, out: Path) -> None:
    runner = CliRunner()
    # a Python warning is one more stderr line in a real process (pytest would swallow it): record them all
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = runner.invoke(
            main, ["run", str(path), "--set", "duration=0.01", "-q", "-o", str(out)], catch_exceptions=False
        )
    assert res.exit_code in (0, 1, 2), (res.exit_code, res.output)
    if res.exit_code == 2:
        lines = res.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
        assert not caught, [f"{w.filename}:{w.lineno}: {w.message}" for w in caught]
        assert not out.exists(), "bad input must leave no file behind"
        return
    assert out.is_file(), res.output
    log = read_log(out, {})
    assert log.complete and log.run is not None, (res.exit_code, log.warnings)
    status = log.run["status"]
    if res.exit_code == 0:
        assert status == "completed", log.run
    else:
        assert status in ("diverged", "component_error"), log.run
        assert res.stderr.strip(), "a failed run says why on stderr"


#: bounded for the suite; QUADFLEET_FUZZ_EXAMPLES=5000 for a longer hunt
MAX_EXAMPLES = int(os.environ.get("QUADFLEET_FUZZ_EXAMPLES", "200"))


@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large],
)
@given(scenario_file())
def test_mutated_scenarios_never_crash(case):
    style, text = case
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.toml"
        text = text.replace("@SELF@", str(path))
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        assume(not slow_but_valid(path))
        check_outcome(path, Path(tmp) / "out.mcap")


def test_the_unmutated_base_runs():
    """The starting point itself is a clean run (so the property above is not vacuous)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "base.toml"
        path.write_text(BASE_TEXT)
        out = Path(tmp) / "out.mcap"
        res = CliRunner().invoke(
            main, ["run", str(path), "--set", "duration=0.01", "-q", "-o", str(out)], catch_exceptions=False
        )
        assert res.exit_code == 0 and out.is_file()
        out.unlink()  # run never replaces a log without --overwrite
        check_outcome(path, out)


@pytest.mark.parametrize(
    "override, field",
    [
        ('order = [0, "inner", "plant", "leader"]', "timing.order"),  # TypeError in sorted()
        (f"plant_substeps = {10**400}", "timing.plant_substeps"),  # beyond 64 bits: OverflowError in float()
        (f"step = {'9' * 5000}", "malformed TOML"),  # beyond Python's 4300-digit int limit: ValueError
    ],
)
def test_found_crashes_in_timing_are_input_errors(override, field):
    """Regression cases the fuzzer found (fixed in scenarios/schema.py and scenarios/loader.py)."""
    text = f'extends = "paper-sim1"\n[timing]\n{override}\n'
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "case.toml"
        path.write_text(text)
        res = CliRunner().invoke(
            main, ["run", str(path), "-q", "-o", str(Path(tmp) / "o.mcap")], catch_exceptions=False
        )
        assert res.exit_code == 2 and field in res.stderr and len(res.stderr.splitlines()) == 1, res.stderr


@pytest.mark.parametrize(
    "assignment, field",
    [
        ("log.scene_rate=1e-320", "log.scene_rate"),  # int(round(inf)) in the runner
        ("safety.vehicle_radius=1e300", "safety.vehicle_radius"),  # squared in the safety monitor
        (f"fleet.mass=[{10**400}, 1, 1, 1, 1, 1]", "fleet.mass[1]"),
        (f"outer.k1={10**400}", "controllers.aftntsc.outer.k1"),  # would reach the component's float()
        ("fleet.initial_quaternion=[[1e200, 0, 0, 0]] * 6", "fleet.initial_quaternion"),
    ],
)
def test_found_crashes_in_overrides_are_input_errors(assignment, field):
    assignment = assignment.replace("[[1e200, 0, 0, 0]] * 6", "[" + ", ".join(["[1e200, 0, 0, 0]"] * 6) + "]")
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = Path(tmp) / "o.mcap"
        res = CliRunner().invoke(
            main, ["run", "--set", "duration=0.01", "--set", assignment, "-q", "-o", str(out)], catch_exceptions=False
        )
        assert res.exit_code == 2 and not out.exists(), res.output
        assert res.stderr.startswith(f"error: {field}") and len(res.stderr.splitlines()) == 1, res.stderr
        assert not caught, [str(w.message) for w in caught]

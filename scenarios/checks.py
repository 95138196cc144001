"""Checks of a validated scenario that a run would otherwise only fail at t = 0 or later.

``scenarios.schema.validate`` checks each field on its own (types, shapes, ranges, the graph reaching
every follower); :func:`check_before_running` adds the rules that combine fields with the components'
parameter tables, so that a run never starts (and never replaces an earlier log) on input it will
reject:

- **step count**: the duration is a whole number of communication steps, and not more than
  ``max_steps`` of them (:data:`MAX_STEPS` by default: ``timing.step = 1e-12`` would be 10^10 steps
  and hundreds of GB of log; ``--max-steps`` raises the limit);
- **gain tables of the methods the scenario does not fly** (``controllers.<method>.outer`` / ``.inner``;
  a Monte Carlo study or a later ``--set method=...`` may fly them): every key must be a parameter of
  the method's component (``cosim.builder.controller_classes(method)``, its ``PARAMETERS``) and its value
  of the parameter's kind, choices and minimum. The active method's tables are checked in full, with
  the components' own messages, when its components are built, which the runner does before anything
  is written (cross-parameter rules included);
- **filter time constants against the step** each loop takes (``timing.step`` times the loop's rate):
  :data:`STEP_LIMITS`, the stability limits the AFTNTSC loops enforce when they step.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from quadfleet.errors import ScenarioError

#: the largest number of communication steps a run may have unless the caller raises it (``--max-steps``):
#: 10^7 steps are 10^4 s at the paper's 1 ms step, a log of ~70 GB for six followers
MAX_STEPS = 10_000_000

#: (method, loop, parameter) -> (factor, strict): the loop steps with h = timing.step x rate and needs
#: h <= factor x parameter (strict: h < factor x parameter). These mirror the checks the components make
#: in their step (tests/test_before_running.py runs the components on both sides of each limit):
#: the AFTNTSC outer loop refuses a step above its equivalent-control filter constant tau, the inner
#: loop one outside (0, 2 tau) (forward Euler on its switching-term filter).
STEP_LIMITS: dict[tuple[str, str, str], tuple[float, bool]] = {
    ("aftntsc", "outer", "tau"): (1.0, False),
    ("aftntsc", "inner", "tau"): (2.0, True),
}

#: keys of a gain table that are not gains (which implementation runs the loop: ``cosim.builder``)
NOT_GAINS = ("backend",)


def step_count(duration: float, step: float) -> int:
    """The number of communication steps of ``duration``; ScenarioError unless it is a whole number."""
    ratio = duration / step
    if not math.isfinite(ratio):
        raise ScenarioError("duration", duration, f"is too long for communication steps of {step} s")
    n = int(round(ratio))
    if n < 1 or abs(n * step - duration) > 1e-9 * max(1.0, duration):
        raise ScenarioError("duration", duration, f"must be a whole number of communication steps ({step} s)")
    return n


def _check_gain(field: str, spec: Any, value: Any) -> None:
    """``value`` against a ``ParameterSpec``: its kind, choices and minimum (shapes are the component's)."""
    kind = spec.kind
    if kind in ("float", "int"):
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or (kind == "int" and isinstance(value, float))
        ):
            raise ScenarioError(field, value, "expected an integer" if kind == "int" else "expected a number")
        if not math.isfinite(value):
            raise ScenarioError(field, value, "must be finite")
        values = np.array([value], dtype=float)
    elif kind == "bool":
        if not isinstance(value, bool):
            raise ScenarioError(field, value, "expected true or false")
        return
    elif kind == "str":
        if not isinstance(value, str):
            raise ScenarioError(field, value, "expected a string")
        if spec.choices is not None and value not in spec.choices:
            raise ScenarioError(field, value, f"must be one of {', '.join(spec.choices)}")
        return
    else:  # array
        try:
            values = np.array(value, dtype=float).reshape(-1)
        except (TypeError, ValueError, OverflowError):
            raise ScenarioError(field, value, "expected an array of numbers") from None
        if not np.all(np.isfinite(values)):
            raise ScenarioError(field, value, "every entry must be finite")
    if spec.minimum is not None:
        bad = values <= spec.minimum if spec.exclusive_minimum else values < spec.minimum
        if np.any(bad):
            rel = ">" if spec.exclusive_minimum else ">="
            raise ScenarioError(field, value, f"must be {rel} {spec.minimum:g}")


def check_gain_tables(sc: dict) -> None:
    """Every key of the inactive methods' gain tables is a parameter of that method's loop, with a valid
    value (the active method's are checked by its components when they are built)."""
    from quadfleet.cosim.builder import controller_classes

    for method, tables in (sc.get("controllers") or {}).items():
        if method == sc.get("method"):
            continue
        outer_cls, inner_cls = controller_classes(method)
        for loop, cls in (("outer", outer_cls), ("inner", inner_cls)):
            gains = tables.get(loop) or {}
            specs = {spec.name: spec for spec in cls.PARAMETERS}
            for key, value in gains.items():
                if key in NOT_GAINS:
                    continue
                field = f"controllers.{method}.{loop}.{key}"
                if key not in specs:
                    known = ", ".join(sorted(specs))
                    raise ScenarioError(field, value, f"unknown parameter of the {method} {loop} loop ({known})")
                _check_gain(field, specs[key], value)


def check_step_limits(sc: dict) -> None:
    """The active method's filter constants (:data:`STEP_LIMITS`) against the step each loop takes."""
    from quadfleet.cosim.builder import controller_classes

    method = sc["method"]
    step = float(sc["timing"]["step"])
    classes = dict(zip(("outer", "inner"), controller_classes(method)))
    for (m, loop, name), (factor, strict) in STEP_LIMITS.items():
        if m != method:
            continue
        gains = (sc.get("controllers") or {}).get(method, {}).get(loop, {})
        defaults = {spec.name: spec.default for spec in classes[loop].PARAMETERS}
        value = gains.get(name, defaults.get(name))
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            continue  # a malformed value is reported by the component with its own message
        rate = int(sc["timing"]["rates"][loop])
        h = step * rate
        if (h >= factor * value) if strict else (h > factor * value):
            shown = f"{loop}.{name}" if name in gains else f"{loop}.{name} (default)"
            limit = f"{factor:g} x {name}" if factor != 1 else name
            rel = "<" if strict else "<="
            raise ScenarioError(
                shown,
                value,
                f"the {loop} loop steps every {h:g} s (timing.step {step:g} s x rate {rate}) and needs h {rel} "
                f"{limit} = {factor * value:g} s: raise {loop}.{name} or shorten the step",
            )


def check_before_running(sc: dict, max_steps: int | None = MAX_STEPS) -> None:
    """Every rule above, for a scenario that ``schema.validate`` accepted; ScenarioError on the first."""
    duration, step = float(sc["duration"]), float(sc["timing"]["step"])
    n = step_count(duration, step)
    if max_steps is not None and max_steps > 0 and n > max_steps:
        raise ScenarioError(
            "duration",
            sc["duration"],
            f"is {n:,} steps of timing.step = {step:g} s, more than the limit of {max_steps:,} steps "
            "(--max-steps raises it)",
        )
    check_gain_tables(sc)
    check_step_limits(sc)

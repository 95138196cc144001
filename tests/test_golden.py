"""Golden-reference regression test of the native co-simulation (guards the performance work).

Short runs of the built-in scenarios through ``cosim.builder.build_system`` + ``cosim.master.Master``
(plant, leader, outer and inner loop; no logging) are compared at a few dozen communication points with
references stored in ``tests/data/golden_<case>.npz``: the plant state ``[p, v, Q, w]`` and **every**
output of every component (the controllers' commands and all their internals, the integer ``branch``
flags exactly). The cases cover each method (AFTNTSC, CCFC, FTC), both actuation modes (Mode D force,
Mode C thrust with the attitude-command shaper), an active obstacle band with the barrier clamp, the
inter-vehicle repulsion band (active from t = 0 in Simulation I: followers 1 and 6 start 2.29 m apart),
a start on the formation (every surface patch in its "all inside" branch), the singular-strip options
and the connectivity barrier.

Tolerance 1e-12, relative and absolute, on each recorded fleet array as a whole
(``max |a - r| <= 1e-12 max |r| + 1e-12`` per key and point), not bit-identity: the small matrix products
of the plant and the controllers go through BLAS, whose kernels (SIMD width, blocking, FMA) OpenBLAS
picks per CPU, and numpy's ``power`` / ``arctan`` loops are dispatched per CPU too (AVX-512 SVML, AVX2,
baseline), so the order of floating-point summation and the last bit of those functions, and with them
the last bits of the results, differ between machines. Element-wise relative comparison would not
survive that: a one-ulp change grows to ~1e-13 relative in 1 s of closed-loop sliding-mode control, and
``rate_desired_dot`` (a difference quotient over one step, ``/h``) and the small components of a large
thrust vector magnify it further. Measured by forcing other kernels on the reference machine
(``OPENBLAS_CORETYPE=Haswell|SandyBridge|Nehalem|SkylakeX|Zen``, ``NPY_DISABLE_CPU_FEATURES`` down to
the SSE baseline): every case passes, the largest deviation is 0.28 of this tolerance, while an
element-wise 1e-12 check fails there. On the machine that wrote the references the results are
bit-identical (``QUADFLEET_GOLDEN_EXACT=1`` requires that).

Regenerate the references (only after a deliberate change of the results, with the reason in the commit)::

    QUADFLEET_REGENERATE_GOLDEN=1 python -m pytest tests/test_golden.py
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from quadfleet.cosim.builder import build_system
from quadfleet.cosim.master import Master
from quadfleet.scenarios.loader import load_scenario

DATA = Path(__file__).parent / "data"
REGENERATE = os.environ.get("QUADFLEET_REGENERATE_GOLDEN") == "1"
EXACT = os.environ.get("QUADFLEET_GOLDEN_EXACT") == "1"
RTOL = ATOL = 1e-12

#: the formation offsets D_j of paper-sim1, used to place the fleet on or near its formation
OFFSETS = np.array(
    [[0.5, 6.0, 3.0], [0.5, 3.0, 6.0], [-0.75, -6.0, -2.0], [-0.25, -3.0, 4.0], [-0.2, 6.0, -3.0], [0.2, -2.0, -7.0]]
)
LEADER_V = [-0.1 / (2.0 * np.pi), 2.5, 0.5]  # v0(0) of the default leader


def _toml(a) -> str:
    """A --set value for an array."""
    return str(np.asarray(a, dtype=float).tolist())


def _obstacle_window() -> list[str]:
    """Fleet in formation around obstacle 1 ([0.004, 50, 10], band 1.5-2.5 m), moving with the leader.

    Leader origin [0, 44, 7]: follower 1's formation point is 0.5 m from the obstacle centre (inside the
    inner radius, so the clamp acts when it gets there); follower 1 starts 2.0 m and follower 5 1.8 m from
    the centre (inside the band), 2.69 m apart (inside the repulsion band); as the fleet moves at 2.5 m/s
    pairs enter and leave the bands during the window.
    """
    origin = np.array([0.0, 44.0, 7.0])
    p = origin + OFFSETS
    p[0] = [0.00414942916985869, 48.0, 10.0]
    p[4] = [0.00414942916985869, 50.0, 11.8]
    return [
        f"leader.origin={_toml(origin)}",
        f"fleet.initial_position={_toml(p)}",
        f"fleet.initial_velocity={_toml([LEADER_V] * 6)}",
    ]


def _on_formation() -> list[str]:
    """Start exactly on the formation with the leader's velocity, level: e_p = e_v = 0 at t = 0."""
    return [
        f"fleet.initial_position={_toml(OFFSETS)}",
        f"fleet.initial_velocity={_toml([LEADER_V] * 6)}",
        f"fleet.initial_quaternion={_toml([[0.0, 0.0, 0.0, 1.0]] * 6)}",
    ]


@dataclass(frozen=True)
class Case:
    scenario: str
    overrides: tuple[str, ...]
    duration: float  # s
    every: int  # record every k-th communication point


CASES: dict[str, Case] = {
    "sim1": Case("paper-sim1", (), 1.0, 50),
    "ccfc": Case("paper-sim1-ccfc", (), 1.0, 50),
    "ftc": Case("paper-sim1-ftc", (), 1.0, 50),
    "physical": Case("physical", (), 0.5, 25),
    "obstacle": Case("paper-sim1", tuple(_obstacle_window()), 1.0, 50),
    "obstacle_ftc": Case("paper-sim1-ftc", tuple(_obstacle_window()), 0.5, 25),
    "ccfc_thrust": Case("paper-sim1-ccfc", ("actuation=thrust",), 0.5, 25),
    "on_formation": Case("paper-sim1", tuple(_on_formation()), 0.5, 25),
    "strip": Case(
        "paper-sim1",
        (
            "outer.singular_mode=strip",
            "outer.y_initial=on_manifold",
            "inner.singular_mode=strip",
            "inner.strip_literal_sign=true",
        ),
        0.5,
        25,
    ),
    "attraction_literal": Case(
        "paper-sim1",
        (
            "outer.attraction_weight=[0.001, 0.0015, 0.0015]",
            "outer.lump_gravity=true",
            "inner.lump_known=true",
            "avoidance.repulsion_pairs=neighbours",
        ),
        0.5,
        25,
    ),
}


def simulate(case: Case) -> dict[str, np.ndarray]:
    """Run ``case`` natively; return the recorded arrays (leading axis: the recorded points).

    Keys: ``t`` (s), ``plant.state`` (the (N, 13) plant state) and ``<component>.<output>`` for every
    output of every component, recorded after initialisation and after every ``every``-th step.
    """
    sc = load_scenario(case.scenario, [f"duration={case.duration}", *case.overrides])
    system = build_system(sc)
    master = Master(system)
    master.initialize(0.0)
    comps = system.components
    n_steps = int(round(case.duration / system.step))
    rows: dict[str, list[np.ndarray]] = {}

    def record() -> None:
        rows.setdefault("t", []).append(np.array(master.time))
        rows.setdefault("plant.state", []).append(comps["plant"].state_vector())
        for name in sorted(comps):
            for key, value in comps[name].outputs.items():
                rows.setdefault(f"{name}.{key}", []).append(np.array(value, copy=True))

    record()
    for k in range(1, n_steps + 1):
        master.step()
        if k % case.every == 0:
            record()
    master.terminate()
    return {k: np.stack(v) for k, v in rows.items()}


def golden_path(name: str) -> Path:
    return DATA / f"golden_{name}.npz"


def regenerate(names: list[str] | None = None) -> None:
    """Write the reference files for ``names`` (default: every case) with the code as it is now."""
    DATA.mkdir(exist_ok=True)
    for name in names or list(CASES):
        np.savez_compressed(golden_path(name), **simulate(CASES[name]))


def compare(actual: dict[str, np.ndarray], reference: dict[str, np.ndarray], exact: bool = False) -> list[str]:
    """Every mismatch (beyond the tolerance, or any bit if ``exact``) as a message naming key, time and size."""
    problems = []
    missing = sorted(set(reference) ^ set(actual))
    if missing:
        problems.append(f"keys differ: {missing}")
    t = reference["t"]
    for key in sorted(set(reference) & set(actual)):
        a, r = actual[key], reference[key]
        if a.shape != r.shape:
            problems.append(f"{key}: shape {a.shape} != reference {r.shape}")
            continue
        if r.dtype.kind in "iub" or exact:
            bad = (a != r).reshape(len(r), -1).any(axis=1)
        else:
            # per recorded point, on the whole fleet array: max |a - r| <= RTOL max |r| + ATOL
            diff = np.abs(a - r).reshape(len(r), -1).max(axis=1, initial=0.0)
            bad = diff > RTOL * np.abs(r).reshape(len(r), -1).max(axis=1, initial=0.0) + ATOL
        if np.any(bad):
            first = int(np.argmax(bad))
            err = np.abs(a.astype(float) - r.astype(float)).max()
            problems.append(f"{key}: differs from t = {t[first]:.3f} s on (max |diff| = {err:.3e})")
    return problems


@pytest.mark.parametrize("name", list(CASES))
def test_matches_golden_reference(name: str) -> None:
    """Plant states and every component output agree with the stored reference (1e-12)."""
    if REGENERATE:
        regenerate([name])
    path = golden_path(name)
    if not path.exists():
        pytest.fail(f"missing {path}: run with QUADFLEET_REGENERATE_GOLDEN=1 on the reference code")
    with np.load(path) as f:
        reference = {k: f[k] for k in f.files}
    actual = simulate(CASES[name])
    problems = compare(actual, reference, exact=EXACT)
    assert not problems, "\n".join(problems)


def test_cases_exercise_the_branches_they_are_meant_to() -> None:
    """The references really contain the situations the cases are named after (else they guard nothing)."""
    with np.load(golden_path("obstacle")) as f:
        A = f["outer.avoidance"]
        p = f["plant.state"][:, :, :3]
    d = np.sqrt(np.sum((p - np.array([0.00414942916985869, 50.0, 10.0])) ** 2, axis=-1))
    assert np.any((d > 1.5) & (d < 2.5)), "no follower in obstacle 1's band"
    assert np.any(np.abs(A) > 0.0) and np.any(np.all(A == 0.0, axis=-1)), "avoidance never or always active"
    with np.load(golden_path("strip")) as f:
        assert np.any(f["outer.branch"] == 1) or np.any(f["inner.branch"] == 1), "strip branch never taken"
    with np.load(golden_path("physical")) as f:
        assert np.any(f["outer.rate_desired"] != 0.0), "Mode C shaper produced no desired rate"
    with np.load(golden_path("on_formation")) as f:
        y0 = f["outer.rho"][0]
        assert np.all(np.abs(y0) < 0.01), "on_formation does not start on the formation"


def test_comparison_detects_a_change() -> None:
    """The comparison itself fails on a perturbation above the tolerance and on a flipped branch flag."""
    with np.load(golden_path("sim1")) as f:
        ref = {k: f[k] for k in f.files}
    same = {k: v.copy() for k, v in ref.items()}
    assert compare(same, ref, exact=True) == []
    nudged = {k: v.copy() for k, v in ref.items()}
    nudged["inner.torque"][-1, 2, 1] *= 1.0 + 1e-10
    assert any("inner.torque" in p for p in compare(nudged, ref))
    tiny = {k: v.copy() for k, v in ref.items()}
    tiny["inner.torque"][-1, 2, 1] *= 1.0 + 1e-14
    assert compare(tiny, ref) == [] and compare(tiny, ref, exact=True) != []
    flipped = {k: v.copy() for k, v in ref.items()}
    flipped["outer.branch"][3, 0] += 1
    assert any("outer.branch" in p for p in compare(flipped, ref))

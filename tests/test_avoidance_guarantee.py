"""The avoidance guarantee of eq. (5) over perturbed starts (a short Table 1 study, through the Python API).

The barrier keeps every pair that starts outside the inner radius ``R_d`` outside it. Starts are drawn
as in Table 1 (U[-0.5, 0.5] m per axis around Simulation I), so a pair may start inside ``R_d``: then it
must never come closer than where it started. The closest approaches happen in the first 0.4 s (pair
2-3 closing during the fixed-time transient), so a 1 s window suffices. The former default (the barrier
held below r + 0.1 (R - r)) lets run 9 of the seed-1 study come to 0.99 m: the last test shows that the
check sees it. Run 6 of the seed-2 study starts with pair 1-6 at 1.44 m, inside R_d.
"""

from __future__ import annotations

import pytest

import quadfleet

R_D = 1.5  # paper-sim1's repulsion inner radius


def closest_approaches(tmp_path, overrides: dict, seed: int = 1) -> list[dict]:
    study = quadfleet.montecarlo(
        runs=10,
        methods=("aftntsc",),
        seed=seed,
        output=tmp_path / "mc",
        overrides={"duration": 1.0, **overrides},
        keep_logs=False,
        workers=2,
    )
    assert [r["status"] for r in study.runs] == ["completed"] * 10
    return [r["min_separation"] for r in study.runs]


def violations(minima: list[dict]) -> list[dict]:
    """Runs whose closest pair came inside R_d after t = 0."""
    return [m for m in minima if m["value_m"] < R_D and m["time_s"] > 0.0]


@pytest.mark.parametrize("seed", [1, 2])
def test_no_aftntsc_pair_enters_the_inner_radius(tmp_path, seed):
    minima = closest_approaches(tmp_path, {}, seed)
    assert violations(minima) == []
    assert min(m["value_m"] for m in minima) < 1.6  # the study does bring pairs close to R_d
    if seed == 2:  # the start inside R_d is pushed out, never further in
        assert minima[5]["value_m"] < R_D and minima[5]["time_s"] == 0.0


def test_the_check_sees_the_former_clamp_break_the_guarantee(tmp_path):
    minima = closest_approaches(tmp_path, {"avoidance.barrier_clamp": 0.1, "avoidance.barrier_extension": "constant"})
    bad = violations(minima)
    assert bad and min(m["value_m"] for m in bad) < 1.0

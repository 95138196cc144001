"""Simulation II sampling (analysis/sampling.py): bounds, unit quaternions, the documented draw order, seeds, and the
same initial states for every method of a study."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from quadfleet.analysis.montecarlo import StudySettings, prepare_study
from quadfleet.analysis.sampling import (
    InitialStateDraws,
    draw_initial_states,
    quaternion_from_vector_part,
)
from quadfleet.scenarios.loader import load_scenario

NOMINAL = np.array(load_scenario("paper-sim1")["fleet"]["initial_position"], dtype=float)


def test_quaternion_from_vector_part_hand_values():
    q = quaternion_from_vector_part(np.array([[0.6, 0.0, 0.0], [0.0, 0.0, 0.0], [1 / 3, 1 / 3, 1 / 3]]))
    assert np.array_equal(q[0], [0.6, 0.0, 0.0, 0.8])
    assert np.array_equal(q[1], [0.0, 0.0, 0.0, 1.0])
    assert q[2, 3] == pytest.approx(math.sqrt(2.0 / 3.0), abs=1e-15)  # the corner of the cube: η = √(2/3)
    with pytest.raises(ValueError):
        quaternion_from_vector_part(np.array([0.8, 0.8, 0.0]))


def test_bounds_unit_norm_and_eta_range():
    d = draw_initial_states(NOMINAL, 500, seed=7)
    assert d.position_offset.shape == (500, 6, 3) and d.quaternion.shape == (500, 6, 4)
    assert np.all(np.abs(d.position_offset) <= 0.5)
    assert np.all(np.abs(d.initial_position - NOMINAL) <= 0.5 + 1e-12)
    assert np.all(np.abs(d.quaternion[..., :3]) <= 1 / 3)
    norms = np.sqrt((d.quaternion**2).sum(-1))
    assert np.max(np.abs(norms - 1.0)) < 1e-15
    eta = d.quaternion[..., 3]
    assert np.all(eta >= math.sqrt(2.0 / 3.0) - 1e-15) and np.all(eta <= 1.0)
    # the samples fill the ranges: U[-a, a] has mean 0 and variance a²/3 (9000 samples per quantity)
    assert d.position_offset.mean() == pytest.approx(0.0, abs=0.01)
    assert d.position_offset.var() == pytest.approx(0.25 / 3, rel=0.03)
    assert d.quaternion[..., :3].var() == pytest.approx((1 / 9) / 3, rel=0.03)
    assert np.abs(d.position_offset).max() > 0.499 and np.abs(d.quaternion[..., :3]).max() > 0.333


def test_the_documented_draw_order_with_scalar_draws():
    """Run by run: 18 position offsets (follower by follower, x y z), then 18 quaternion vector components."""
    d = draw_initial_states(NOMINAL, 3, seed=11)
    rng = np.random.Generator(np.random.PCG64(11))
    for r in range(3):
        for j in range(6):
            for a in range(3):
                assert d.position_offset[r, j, a] == rng.uniform(-0.5, 0.5)
        for j in range(6):
            for c in range(3):
                assert d.quaternion[r, j, c] == rng.uniform(-1 / 3, 1 / 3)


def test_reproducible_with_the_seed_and_prefix_stable():
    a, b = draw_initial_states(NOMINAL, 4, seed=3), draw_initial_states(NOMINAL, 4, seed=3)
    assert np.array_equal(a.position_offset, b.position_offset) and np.array_equal(a.quaternion, b.quaternion)
    c = draw_initial_states(NOMINAL, 4, seed=4)
    assert not np.array_equal(a.position_offset, c.position_offset)
    small = draw_initial_states(NOMINAL, 2, seed=3)  # the first runs of a larger study are the smaller study
    assert np.array_equal(small.position_offset, a.position_offset[:2])
    assert np.array_equal(small.quaternion, a.quaternion[:2])


def test_json_round_trip_is_exact():
    d = draw_initial_states(NOMINAL, 3, seed=5)
    back = InitialStateDraws.from_dict(json.loads(json.dumps(d.to_dict())))
    assert back.seed == 5 and back.runs == 3 and back.followers == 6
    assert np.array_equal(back.position_offset, d.position_offset)
    assert np.array_equal(back.quaternion, d.quaternion)
    assert np.array_equal(back.initial_position, d.initial_position)


@pytest.mark.parametrize(
    "kwargs",
    [{"runs": 0, "seed": 1}, {"runs": 2, "seed": -1}, {"runs": 2, "seed": 1, "vector_half_width": 0.6}],
)
def test_invalid_arguments(kwargs):
    with pytest.raises(ValueError):
        draw_initial_states(NOMINAL, **kwargs)


def test_every_method_flies_the_same_initial_states(tmp_path):
    study = prepare_study(StudySettings(methods=("aftntsc", "ftc", "ccfc"), runs=3, seed=9), tmp_path)
    draws = draw_initial_states(NOMINAL, 3, seed=9)
    assert len(study.tasks) == 9 and [t.index for t in study.tasks] == list(range(9))
    for t in study.tasks:
        fleet = t.scenario["fleet"]
        assert t.scenario["method"] == t.method
        assert np.array_equal(np.array(fleet["initial_position"]), draws.initial_position[t.run - 1])
        assert np.array_equal(np.array(fleet["initial_quaternion"]), draws.quaternion[t.run - 1])
        assert t.scenario["duration"] == 15.0  # the runs last the window by default
    # apart from the method, the name and the method's gains nothing differs between the methods' runs
    a, b = study.tasks[0].scenario, study.tasks[3].scenario
    strip = lambda sc: {k: v for k, v in sc.items() if k not in ("method", "name")}
    assert strip(a) == strip(b)


def test_seed_defaults_to_the_scenario_seed(tmp_path):
    study = prepare_study(StudySettings(methods=("ccfc",), runs=1, overrides=("seed=42",)), tmp_path)
    assert study.seed == 42
    assert np.array_equal(study.draws.position_offset, draw_initial_states(NOMINAL, 1, seed=42).position_offset)

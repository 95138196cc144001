"""The Mode C braking-distance safety filter (components/safety_filter.py, docs/safety.md).

The barrier and the demand are checked by hand with floats, the projection on small fleets against the
written-out pair constraints, and the filter inside an outer loop through its ports. (The physical
scenario's 75 s safety figures are a benchmark's business, not a test's.)
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers.outer_cases import E3, NO_OBSTACLES, G, feed, num, started

from quadfleet.components import safety_filter as sf
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.components.outer_ccfc import OuterCcfc
from quadfleet.errors import ScenarioError

R, AB, TAU, ALPHA = 2.0, 8.0, 0.1, 5.0


def hover(n: int, m=1.0) -> np.ndarray:
    return np.tile([0.0, 0.0, G], (n, 1)) * np.reshape(m, (-1, 1))


def run(U, p, v, mass=None) -> tuple[np.ndarray, np.ndarray]:
    """The filter on every ordered pair; returns the filtered U and the ``active`` flags."""
    n = len(U)
    mass = np.ones(n) if mass is None else np.asarray(mass, dtype=float)
    rows, cols = np.nonzero(~np.eye(n, dtype=bool))
    params = sf.SafetyParams(True, R, AB, TAU, ALPHA, rows.astype(np.int64), cols.astype(np.int64))
    out = np.array(U, dtype=float)
    active = np.zeros(n)
    sf.filter_thrust_vectors(params, out, np.asarray(p, dtype=float), np.asarray(v, dtype=float), mass, G,
                             np.zeros((n, 3)), active)  # fmt: skip
    return out, active


# --- the barrier and its demand, by hand ------------------------------------------------------------------------
def test_braking_barrier_by_hand():
    # h = d - R - tau v_c - v_c^2 / (2 a_b) = 5 - 2 - 0.4 - 1 = 1.6; a separating pair counts as v_c = 0
    assert num(sf.braking_barrier(5.0, 4.0, R, AB, TAU)) == pytest.approx(1.6, rel=1e-15)
    assert num(sf.braking_barrier(5.0, -3.0, R, AB, TAU)) == 3.0


def test_separation_demand_by_hand():
    # b = (v_c - alpha h)/(tau + v_c/a_b) - v_perp^2/d = (4 - 8)/(0.1 + 0.5) - 2/5
    b = num(sf.separation_demand(5.0, 4.0, 2.0, R, AB, TAU, ALPHA))
    assert b == pytest.approx(-4.0 / 0.6 - 0.4, rel=1e-14)
    # on h >= 0 the demand stays below a_b
    for d, v_c in ((2.0, 0.0), (3.0, 2.0), (10.0, 9.0)):
        if num(sf.braking_barrier(d, v_c, R, AB, TAU)) >= 0.0:
            assert num(sf.separation_demand(d, v_c, 0.0, R, AB, TAU, ALPHA)) < AB


def test_barrier_rate_formula():
    """``h' = -v_c + (tau + v_c/a_b)(s + |v_perp|^2/d)`` along a relative motion with constant acceleration."""
    r0, w0, acc = np.array([3.0, 1.0, -0.5]), np.array([-2.0, 0.5, 0.3]), np.array([1.5, -0.7, 2.0])

    def h_of(t):
        r, w = r0 + w0 * t + 0.5 * acc * t * t, w0 + acc * t
        d = float(np.linalg.norm(r))
        return num(sf.braking_barrier(d, -(r @ w) / d, R, AB, TAU))

    d = np.linalg.norm(r0)
    n = r0 / d
    v_c = -(n @ w0)
    analytic = -v_c + (TAU + v_c / AB) * (n @ acc + (w0 @ w0 - v_c * v_c) / d)
    eps = 1e-5
    assert (h_of(eps) - h_of(-eps)) / (2 * eps) == pytest.approx(analytic, rel=1e-8)


# --- the projection --------------------------------------------------------------------------------------------
def head_on(speed: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([[0.0, 0.0, 0.0], [2.5, 0.0, 0.0]]), np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]])


#: d = 2.5, v_c = 6: h = 2.5 - 2 - 0.6 - 36/16 = -2.35, b = (6 + 5 * 2.35)/(0.1 + 6/8)
B_HEAD_ON = (6.0 + ALPHA * 2.35) / (TAU + 6.0 / AB)


def test_a_closing_pair_gets_a_separating_correction():
    p, v = head_on(3.0)
    Uf, active = run(hover(2), p, v)
    np.testing.assert_array_equal(active, [1.0, 1.0])
    # each takes half the demand along n = (p_j - p_i)/d: follower 1 pushed to -x, follower 2 to +x
    np.testing.assert_allclose(Uf, [[B_HEAD_ON / 2, 0.0, G], [-B_HEAD_ON / 2, 0.0, G]], rtol=1e-14, atol=1e-14)
    a = G * E3 - Uf  # m = 1
    n = (p[0] - p[1]) / 2.5
    assert n @ (a[0] - a[1]) == pytest.approx(B_HEAD_ON, rel=1e-14)  # on the CBF boundary
    assert a[0] @ n > 0.0 and a[1] @ -n > 0.0  # both accelerate away from each other


def test_only_the_deficit_is_added_and_the_masses_scale_it():
    p, v = head_on(3.0)
    m = np.array([2.0, 0.5])
    U = hover(2, m)
    U[0, 0] += 2.0 * 4.0  # a_1 = [-4, 0, 0]: already separating at 4 m/s^2
    Uf, active = run(U, p, v, mass=m)
    np.testing.assert_allclose(Uf[0], [2.0 * (B_HEAD_ON / 2 - 4.0) + 8.0, 0.0, 2.0 * G], rtol=1e-14)
    np.testing.assert_allclose(Uf[1], [-0.5 * B_HEAD_ON / 2, 0.0, 0.5 * G], rtol=1e-14)
    assert active.all()


@pytest.mark.parametrize(
    "case",
    ["separating", "satisfied", "slow and distant"],
)
def test_pairs_that_need_nothing_get_nothing(case):
    if case == "separating":
        p, v = head_on(-3.0)
        U = hover(2) + [[30.0, 0.0, 0.0], [-30.0, 0.0, 0.0]]  # even while accelerating towards each other
    elif case == "satisfied":
        p, v = head_on(3.0)
        U = hover(2) + [[B_HEAD_ON / 2 + 0.1, 0.0, 0.0], [-(B_HEAD_ON / 2 + 0.1), 0.0, 0.0]]
    else:
        p, v = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]), np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
        U = hover(2)
    Uf, active = run(U, p, v)
    np.testing.assert_array_equal(Uf, U)
    np.testing.assert_array_equal(active, 0.0)


def pair_constraints_by_hand(U, p, v, mass):
    """Every ordered pair's half-constraint ``n^T a_j >= b/2`` written out (no gate), corrections summed."""
    n = len(U)
    out = np.array(U, dtype=float)
    a = G * E3 - U / mass[:, None]
    for j in range(n):
        for i in range(n):
            r, w = p[j] - p[i], v[j] - v[i]
            d = np.linalg.norm(r)
            if i == j or -(r @ w) / d <= 0.0:
                continue
            v_c = -(r @ w) / d
            h = d - R - TAU * v_c - v_c * v_c / (2.0 * AB)
            b = (v_c - ALPHA * h) / (TAU + v_c / AB) - max(w @ w - v_c * v_c, 0.0) / d
            delta = 0.5 * b - (r / d) @ a[j]
            if delta > 0.0:
                out[j] -= mass[j] * delta * r / d
    return out


@pytest.mark.parametrize("scale", [1.5, 4.0, 12.0])
def test_random_fleets_against_the_pair_constraints_by_hand(scale):
    rng = np.random.default_rng(7)
    changed = 0
    for _ in range(30):
        p = rng.normal(size=(6, 3)) * scale
        v = rng.normal(size=(6, 3)) * 3.0
        m = rng.uniform(0.5, 2.0, 6)
        U = hover(6, m) + rng.normal(size=(6, 3)) * 10.0
        Uf, active = run(U, p, v, mass=m)
        want = pair_constraints_by_hand(U, p, v, m)
        np.testing.assert_allclose(Uf, want, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(active > 0.0, np.any(want != U, axis=1))
        changed += int(np.count_nonzero(active))
    assert changed > 0


# --- in an outer loop ----------------------------------------------------------------------------------------------
#: two followers at their slots 3 m apart on the x axis, closing at 6 m/s; gentle gains: U within the limits
PAIR = {"n_agents": 2, "adjacency": [[0.0, 1.0], [1.0, 0.0]], "pinning": [1.0, 1.0],
        "offsets": [[0.0, 3.0, 0.0], [3.0, 3.0, 0.0]], "mass": [1.0, 1.0], "actuation": "thrust",
        "gamma0": 0.5, "gamma1": 0.2, "repulsion_weight": [0.0] * 3, **NO_OBSTACLES}  # fmt: skip
CLOSING = {"position": np.array([[0.0, 3.0, 0.0], [3.0, 3.0, 0.0]]), "velocity": np.array([[3.0, 0.0, 0.0],
           [-3.0, 0.0, 0.0]]), "leader_position": np.zeros(3), "leader_velocity": np.zeros(3),
           "leader_acceleration": np.zeros(3)}  # fmt: skip


def test_the_outer_loop_filters_a_closing_pair_and_marks_it_limited():
    plain = started(OuterCcfc, PAIR, CLOSING).outputs
    safe = started(OuterCcfc, {**PAIR, "safety_filter": True}, CLOSING).outputs
    np.testing.assert_array_equal(safe["branch"], [2, 2])
    assert np.all(plain["branch"] == 0)
    push = safe["thrust_vector"] - plain["thrust_vector"]  # the acceleration change is -push/m
    assert -push[0, 0] < 0.0 < -push[1, 0]  # follower 1 brakes towards -x, follower 2 towards +x
    np.testing.assert_allclose(push[:, 1:], 0.0, atol=1e-12)  # along the line of the pair only
    apart = {**CLOSING, "velocity": -CLOSING["velocity"]}
    separating = started(OuterCcfc, {**PAIR, "safety_filter": True}, apart).outputs
    free = started(OuterCcfc, PAIR, apart).outputs
    for name, value in free.items():
        np.testing.assert_array_equal(separating[name], value, err_msg=name)


def test_force_actuation_ignores_the_filter():
    params = {**PAIR, "actuation": "force"}
    plain = started(OuterCcfc, params, CLOSING).outputs
    safe = started(OuterCcfc, {**params, "safety_filter": True}, CLOSING).outputs
    for name, value in plain.items():
        np.testing.assert_array_equal(safe[name], value, err_msg=name)


def test_aftntsc_freezes_its_adaptation_while_the_filter_acts():
    gentle = {"k1": 0.0, "k2": 0.0, "iota1": 0.01, "mu": 0.0, "lam1": 0.0, "lam2": 0.0}  # U within the limits
    params = {**{k: v for k, v in PAIR.items() if not k.startswith("gamma")}, **gentle}
    plain = started(OuterAftntsc, params, CLOSING)
    plain.do_step(0.0, 1e-3)
    np.testing.assert_array_equal(plain.outputs["branch"], [0, 0])
    c = started(OuterAftntsc, {**params, "safety_filter": True}, CLOSING)
    before = {k: np.array(v) for k, v in c.outputs.items()}
    c.do_step(0.0, 1e-3)
    np.testing.assert_array_equal(c.outputs["branch"], [2, 2])
    for name in ("y", "n_gain", "sigma"):
        np.testing.assert_array_equal(c.outputs[name], before[name], err_msg=name)
    plain.do_step(1e-3, 1e-3)
    assert np.all(plain.outputs["y"][:, 0] != 0.0)  # without the filter y integrates


def test_closed_loop_the_pair_keeps_its_distance():
    """Point masses under the CCFC outer loop (ideal attitude: the applied force is U), 6 m apart and
    closing at 6 m/s (h > 0 at the start): the filter stops the pair outside the kept distance R; without it
    they come within 0.6 m."""
    params = {**PAIR, "offsets": [[0.0, 3.0, 0.0], [6.0, 3.0, 0.0]]}
    start = {**CLOSING, "position": np.array(params["offsets"])}

    def closest(params: dict) -> float:
        c = started(OuterCcfc, params, start)
        p, v = start["position"].copy(), start["velocity"].copy()
        nearest = np.inf
        for k in range(2000):
            feed(c, {"position": p, "velocity": v})
            c.do_step(k * 1e-3, 1e-3)
            a = G * E3 - c.outputs["thrust_vector"]
            p, v = p + 1e-3 * v + 0.5e-6 * a, v + 1e-3 * a
            nearest = min(nearest, float(np.linalg.norm(p[0] - p[1])))
        return nearest

    assert closest({**params, "safety_filter": True}) > R
    assert closest(params) < 0.3 * R


def test_bad_safety_parameters_name_the_field():
    with pytest.raises(ScenarioError) as err:
        OuterAftntsc("outer", {"actuation": "thrust", "safety_filter": True, "safety_brake": 0.0})
    assert err.value.field == "outer.safety_brake" and err.value.value == 0.0
    with pytest.raises(ScenarioError) as err:
        OuterCcfc("outer", {"safety_latency": -0.1})
    assert err.value.field == "outer.safety_latency"

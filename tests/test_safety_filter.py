"""Tests of the Mode C braking-distance safety filter (components/safety_filter.py, docs/safety.md)."""

import copy

import numpy as np
import pytest

from quadfleet.components import attitude_command as ac
from quadfleet.components import safety_filter as sf
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.cosim.builder import build_system
from quadfleet.cosim.master import Master
from quadfleet.errors import ScenarioError
from quadfleet.scenarios.loader import load_scenario

G = 9.8
R, AB, TAU, ALPHA = 2.0, 8.0, 0.1, 5.0
RNG = np.random.default_rng(7)


def hover(n: int, m: float = 1.0) -> np.ndarray:
    return np.tile([0.0, 0.0, m * G], (n, 1))


def run(U, p, v, mass=None, pair_mask=None):
    mass = np.ones(len(U)) if mass is None else mass
    return sf.filter_thrust_vector(U, p, v, mass, G, R, AB, TAU, ALPHA, pair_mask)


# --- the barrier and its demand, hand values ------------------------------------------------------------
def test_braking_barrier_hand_values():
    # h = 5 - 2 - 0.1*4 - 16/16 = 1.6; a separating pair (v_c < 0) keeps h = d - R
    np.testing.assert_allclose(sf.braking_barrier(np.array([5.0, 5.0]), np.array([4.0, -3.0]), R, AB, TAU), [1.6, 3.0])


def test_separation_demand_hand_value():
    # b = (v_c - alpha h)/(tau + v_c/a_b) - v_perp^2/d = (4 - 8)/(0.1 + 0.5) - 2/5
    b = sf.separation_demand(np.array([5.0]), np.array([4.0]), np.array([2.0]), R, AB, TAU, ALPHA)
    np.testing.assert_allclose(b, [-4.0 / 0.6 - 0.4], rtol=1e-14)


def test_barrier_rate_formula_matches_finite_difference():
    # h' = -v_c + (tau + v_c/a_b)(s + |v_perp|^2/d) along a relative motion with constant acceleration
    r0, w0, acc = np.array([3.0, 1.0, -0.5]), np.array([-2.0, 0.5, 0.3]), np.array([1.5, -0.7, 2.0])

    def h_of(t):
        r = r0 + w0 * t + 0.5 * acc * t * t
        w = w0 + acc * t
        d = np.linalg.norm(r)
        return sf.braking_barrier(d, -(r @ w) / d, R, AB, TAU)

    d = np.linalg.norm(r0)
    n = r0 / d
    v_c = -(n @ w0)
    v_perp2 = w0 @ w0 - v_c * v_c
    s = n @ acc
    analytic = -v_c + (TAU + v_c / AB) * (s + v_perp2 / d)
    eps = 1e-5
    np.testing.assert_allclose((h_of(eps) - h_of(-eps)) / (2 * eps), analytic, rtol=1e-8)


# --- the projection -------------------------------------------------------------------------------------
def head_on(speed: float):
    p = np.array([[0.0, 0.0, 0.0], [2.5, 0.0, 0.0]])
    v = np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]])
    return p, v


def test_closing_pair_gets_the_designed_relative_acceleration():
    # d = 2.5, v_c = 6: h = 2.5 - 2 - 0.6 - 36/16 = -2.35, b = (6 + 5 * 2.35)/(0.1 + 6/8) = 20.882...
    p, v = head_on(3.0)
    U = hover(2)
    Uf, active = run(U, p, v)
    b = (6.0 + ALPHA * 2.35) / (TAU + 6.0 / AB)
    assert active.tolist() == [True, True]
    np.testing.assert_allclose(Uf, [[b / 2, 0.0, G], [-b / 2, 0.0, G]], rtol=1e-14, atol=1e-14)
    a = G * np.array([0.0, 0.0, 1.0]) - Uf  # m = 1
    n = (p[0] - p[1]) / 2.5
    np.testing.assert_allclose(n @ (a[0] - a[1]), b, rtol=1e-14)  # s = b exactly: on the CBF boundary
    np.testing.assert_array_equal(U, hover(2))  # the input is not modified


def test_only_the_deficit_is_added_and_masses_scale_it():
    # follower 1 already separates at 4 m/s^2 (a = g e3 - U/m): the correction is b/2 - 4 along n (x m)
    p, v = head_on(3.0)
    m = np.array([2.0, 0.5])
    U = hover(2) * m[:, None]
    U[0, 0] += 2.0 * 4.0  # a_1 = [-4, 0, 0]: away from follower 2
    Uf, active = run(U, p, v, mass=m)
    b = (6.0 + ALPHA * 2.35) / (TAU + 6.0 / AB)
    np.testing.assert_allclose(Uf[0], [2.0 * b / 2, 0.0, 2.0 * G], rtol=1e-14)
    np.testing.assert_allclose(Uf[1], [-0.5 * b / 2, 0.0, 0.5 * G], rtol=1e-14)
    assert active.all()


def test_separating_pair_is_untouched():
    p, v = head_on(-3.0)  # moving apart
    U = hover(2) + [[30.0, 0.0, 0.0], [-30.0, 0.0, 0.0]]  # even while accelerating towards each other
    Uf, active = run(U, p, v)
    assert Uf is U and not active.any()


def test_satisfied_constraint_is_untouched():
    p, v = head_on(3.0)
    b = (6.0 + ALPHA * 2.35) / (TAU + 6.0 / AB)
    U = hover(2) + [[b / 2 + 0.1, 0.0, 0.0], [-(b / 2 + 0.1), 0.0, 0.0]]  # already separating harder
    Uf, active = run(U, p, v)
    assert Uf is U and not active.any()


def test_slow_distant_pair_is_untouched():
    p = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    v = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    Uf, active = run(hover(2), p, v)
    assert not active.any()
    np.testing.assert_array_equal(Uf, hover(2))


def test_pair_mask_excludes_pairs():
    p, v = head_on(3.0)
    Uf, active = run(hover(2), p, v, pair_mask=np.zeros((2, 2), dtype=bool))
    assert not active.any()


def brute_force(U, p, v, mass):
    """Every ordered pair without the gate (reference for the gated evaluation)."""
    n = len(U)
    out = U.astype(float).copy()
    a = G * np.array([0.0, 0.0, 1.0]) - U / mass[:, None]
    for j in range(n):
        for i in range(n):
            if i == j:
                continue
            r, w = p[j] - p[i], v[j] - v[i]
            d = np.linalg.norm(r)
            v_c = -(r @ w) / d
            if v_c <= 0.0:
                continue
            b = sf.separation_demand(d, v_c, max(w @ w - v_c * v_c, 0.0), R, AB, TAU, ALPHA)
            delta = 0.5 * b - (r / d) @ a[j]
            if delta > 0.0:
                out[j] -= mass[j] * delta * r / d
    return out


@pytest.mark.parametrize("scale", [1.5, 4.0, 12.0])
def test_gated_evaluation_equals_all_pairs(scale):
    for _ in range(40):
        n = 6
        p = RNG.normal(size=(n, 3)) * scale
        v = RNG.normal(size=(n, 3)) * 3.0
        m = RNG.uniform(0.5, 2.0, n)
        U = hover(n) * m[:, None] + RNG.normal(size=(n, 3)) * 10.0
        Uf, active = run(U, p, v, mass=m)
        want = brute_force(U, p, v, m)
        np.testing.assert_allclose(Uf, want, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(active, np.any(want != U, axis=1))


# --- in the shaper and the outer loop -------------------------------------------------------------------
SAFETY = {"radius": R, "a_brake": AB, "latency": TAU, "alpha": ALPHA}


def test_shaper_marks_filtered_followers_as_limited_and_snapshots():
    p, v = head_on(3.0)
    Q = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    plain = ac.AttitudeCommandShaper(2, 1.0, G)
    safe = ac.AttitudeCommandShaper(2, 1.0, G, safety=SAFETY)
    U = hover(2)
    plain.initialize(U, Q)
    safe.initialize(U, Q, p, v)
    assert not plain.step(U, Q, 1e-3)[4].any()
    snap = copy.deepcopy(safe)
    first = safe.step(U, Q, 1e-3, p, v)
    assert first[4].all() and safe.safety_active.all()
    assert safe.U_limited[0, 0] > 0.0 > safe.U_limited[1, 0]  # pushed apart
    again = snap.step(U, Q, 1e-3, p, v)
    for x, y in zip(first, again):
        np.testing.assert_array_equal(x, y)
    # without positions the filter is not applied: the same as the plain shaper
    other = ac.AttitudeCommandShaper(2, 1.0, G, safety=SAFETY)
    other.initialize(U, Q)
    plain2 = ac.AttitudeCommandShaper(2, 1.0, G)
    plain2.initialize(U, Q)
    for x, y in zip(other.step(U, Q, 1e-3), plain2.step(U, Q, 1e-3)):
        np.testing.assert_array_equal(x, y)


def test_bad_safety_parameter_is_a_scenario_error():
    with pytest.raises(ScenarioError, match="safety_brake"):
        OuterAftntsc("outer", {"actuation": "thrust", "safety_filter": True, "safety_brake": 0.0})


def test_force_actuation_ignores_the_filter():
    a = OuterAftntsc("outer", {"safety_filter": True})
    assert a._command.shaper is None


def test_physical_pair_2_3_stays_apart_over_3_s():
    """Closed loop: without the filter followers 2 and 3 cross at 0.53 m (t = 0.67 s)."""
    sc = load_scenario("physical", ["duration=3"])
    system = build_system(sc)
    master = Master(system)
    master.initialize(0.0)
    plant, outer = system.components["plant"], system.components["outer"]
    assert outer._command.shaper.safety is not None  # on by default in the physical scenario
    iu = np.triu_indices(6, 1)
    d23, d_all = np.inf, np.inf
    for k in range(3000):
        master.step()
        p = plant.outputs["position"]
        d23 = min(d23, float(np.linalg.norm(p[1] - p[2])))
        d_all = min(d_all, float(np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))[iu].min()))
        if k == 1500:  # snapshot, step, restore, step again: identical outputs
            snap = outer.get_state()
            outer.do_step(master.time, 1e-3)
            first = {n: x.copy() for n, x in outer.outputs.items()}
            outer.set_state(snap)
            outer.do_step(master.time, 1e-3)
            for n, x in outer.outputs.items():
                np.testing.assert_array_equal(x, first[n])
            outer.set_state(snap)
    assert d23 > 1.5
    assert d_all > 1.5

"""The AFTNTSC outer loop (components/outer_aftntsc.py) through its ports, against the paper's formulas.

The law of eq. 8-29 is written out here once more, independently of the laws (:func:`law_by_hand`), for a
two-follower fleet; the closed-loop identity (with the plant ``m v_dot = m g e3 - U`` the surface follows
the reaching law) is checked by finite differences of the ``rho`` output along the plant's motion.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers.outer_cases import (
    E3,
    GRID,
    NO_OBSTACLES,
    TWO,
    G,
    feed,
    leader,
    outputs,
    random_inputs,
    started,
    two_followers,
)

from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.errors import ComponentError, ScenarioError

H = 1e-3


# --- the law written out ----------------------------------------------------------------------------------------
def patch(r: float, nu: float) -> float:
    """``c(r) = r^(-1/2)`` above ``nu``, the C1 polynomial ``(5/4) nu^(-1/2) - (1/4) nu^(-5/2) r^2`` below."""
    return r**-0.5 if r >= nu else 1.25 * nu**-0.5 - 0.25 * nu**-2.5 * r * r


def patch_slope(r: float, nu: float) -> float:
    return -0.5 * r**-1.5 if r >= nu else -0.5 * nu**-2.5 * r


def phi_exact(y: float) -> tuple[float, float]:
    """``phi = 2 sgn(y) sqrt(arctan|y|)(1 + y^2)`` and ``phi' = (1 + 4|y| arctan|y|)/sqrt(arctan|y|)``."""
    a = np.arctan(abs(y))
    return float(np.sign(y) * 2.0 * np.sqrt(a) * (1.0 + y * y)), float((1.0 + 4.0 * abs(y) * a) / np.sqrt(a))


def phi_by_hand(y: float, eps: float) -> tuple[float, float]:
    """``phi`` with the odd cubic ``c1 y + c3 y^3`` on ``|y| < eps`` matching value and slope at ``eps``."""
    if abs(y) >= eps:
        return phi_exact(y)
    p, dp = phi_exact(eps)
    c1, c3 = np.linalg.solve([[eps, eps**3], [1.0, 3.0 * eps**2]], [p, dp])
    return c1 * y + c3 * y**3, c1 + 3.0 * c3 * y * y


def reaching_by_hand(rho: np.ndarray, n: float, P: dict) -> np.ndarray:
    """Eq. 27-29: ``n sgn(rho) + ((L1/4)|rho|^2 + L2 2^(-3/4) theta(|rho|)) rho``."""
    r = float(np.linalg.norm(rho))
    return n * np.sign(rho) + (0.25 * P["lam1"] * r * r + P["lam2"] * 2.0**-0.75 * patch(r, P["nu0"])) * rho


def law_by_hand(P: dict, x: dict, y: np.ndarray, n: np.ndarray, A=None, b=None, held=None) -> dict:
    """rho, y_dot and U of every follower (eq. 6-9, 11, 23-29) without avoidance.

    ``A``, ``b``: the graph in use (default the parameters'); ``held[(j, i)] = (p_i, v_i)``: what receiver j
    has of sender i instead of the current values. ``P["singular_mode"] == "strip"``: the exact phi and, per
    axis in the strip ``|y_k| < eps``, off the manifold ``|rho_k| > nu_s`` the push ``-n sgn(y_dot_k)`` and no
    singular term, on it the bounded singular term ``-iota^2 phi phi'``.
    """
    A = np.asarray(P["adjacency"] if A is None else A, dtype=float)
    b = np.asarray(P["pinning"] if b is None else b, dtype=float)
    D, m = np.asarray(P["offsets"], dtype=float), np.asarray(P["mass"], dtype=float)
    p, v = x["position"], x["velocity"]
    p0, v0, a0 = x["leader_position"], x["leader_velocity"], x["leader_acceleration"]
    k1, k2, nu, iota = P["k1"], P["k2"], P["nu_e"], P["iota1"]
    strip = P["singular_mode"] == "strip"
    eps = 0.0 if strip else P["eps_y"]
    out = {"rho": np.zeros((len(b), 3)), "y_dot": np.zeros((len(b), 3)), "U": np.zeros((len(b), 3))}
    for j in range(len(b)):
        e_p, e_v = b[j] * (p[j] - D[j] - p0), b[j] * (v[j] - v0)
        for i in range(len(b)):
            if A[j, i] != 0.0:
                p_i, v_i = (held or {}).get((j, i), (p[i], v[i]))
                e_p = e_p + A[j, i] * ((p[j] - D[j]) - (p_i - D[i]))
                e_v = e_v + A[j, i] * (v[j] - v_i)
        d_bar = A[j].sum() + b[j]
        if d_bar == 0.0:  # hears nobody: no law (the component hovers)
            out["U"][j] = np.nan
            continue
        r = float(np.linalg.norm(e_p))
        core = k1 * r * e_p + k2 * patch(r, nu) * e_p
        J1 = r * np.eye(3) + np.outer(e_p, e_p) / r
        Jg = patch(r, nu) * np.eye(3) + patch_slope(r, nu) / r * np.outer(e_p, e_p)
        beta1 = (k1 * J1 + k2 * Jg) @ e_v
        y_dot = e_v + core
        phi = np.zeros(3)
        singular = np.zeros(3)
        in_strip = np.abs(y[j]) < P["strip_epsilon"] if strip else np.zeros(3, dtype=bool)
        for k in range(3):
            if in_strip[k]:
                phi[k] = phi_exact(y[j, k])[0] if y[j, k] != 0.0 else 0.0
            else:
                phi[k], slope = phi_by_hand(y[j, k], eps)
                singular[k] = iota * slope * y_dot[k]
        rho = y_dot + iota * phi
        reach = reaching_by_hand(rho, n[j], P)
        for k in np.flatnonzero(in_strip):
            if abs(rho[k]) > P["strip_nu"]:
                reach[k] = -n[j] * np.sign(y_dot[k])
            else:
                a = np.arctan(abs(y[j, k]))
                singular[k] = (
                    -iota * iota * 2.0 * np.sign(y[j, k]) * (1.0 + y[j, k] ** 2) * (1.0 + 4.0 * abs(y[j, k]) * a)
                )
        gravity = 0.0 if P["lump_gravity"] else d_bar * G
        bracket = gravity * E3 - b[j] * a0 + beta1 + singular + reach
        out["rho"][j], out["y_dot"][j], out["U"][j] = rho, y_dot, m[j] / d_bar * bracket
    return out


def dual_layer_by_hand(P: dict, n: float, sigma: float, f_bar_next: np.ndarray, h: float) -> tuple[float, float]:
    """Eq. 20-22 by forward Euler: ``chi = n - |F_bar|/beta - mu`` (the updated F_bar), the overshoot-free
    gain step and the dead-banded second layer, both projected on their caps."""
    chi = n - np.linalg.norm(f_bar_next) / P["beta"] - P["mu"]
    step = min(h * (P["sigma0"] + sigma) * (abs(chi) ** 3 + abs(chi) ** 0.5), abs(chi))
    new_n = float(np.clip(n - np.sign(chi) * step, 0.0, P["n_max"]))
    rate = abs(chi) ** 4 + abs(chi) ** 1.5 if abs(chi) > P["chi0"] else 0.0
    return new_n, float(np.clip(sigma + h * P["gamma"] * rate, 0.0, P["sigma_max"]))


# --- parameters and ports ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "params, field, value",
    [
        ({"mu": 25.0}, "outer.mu", 25.0),
        ({"attraction_inner_radius": 20.0}, "outer.attraction_outer_radius", 18.0),
        ({"attraction_weight": [0.1, 0.0, 0.0], "barrier_clamp": 0.0}, "outer.barrier_clamp", 0.0),
        ({"singular_mode": "exact"}, "outer.singular_mode", "exact"),
        ({"y_initial": "random"}, "outer.y_initial", "random"),
        ({"iota1": 0.0}, "outer.iota1", 0.0),
        ({"tau": -0.1}, "outer.tau", -0.1),
        ({"lump_gravity": 1}, "outer.lump_gravity", 1),
        ({"kappa1": 10.0}, "outer.kappa1", 10.0),
        ({"attraction_weight": [0.1, 0.0]}, "outer.attraction_weight", [0.1, 0.0]),
        ({"pinning": [0.0] * 6}, "outer.pinning", [0.0] * 6),
        ({"on_link_failure": "retry"}, "outer.on_link_failure", "retry"),
        ({"tilt_max_deg": 90.0}, "outer.tilt_max_deg", 90.0),
    ],
)
def test_bad_parameters_name_the_field_and_the_value(params, field, value):
    with pytest.raises(ScenarioError) as err:
        OuterAftntsc("outer", params)
    assert err.value.field == field
    assert err.value.value == value
    assert str(value) in str(err.value)


def test_ports():
    c = OuterAftntsc("outer", {"n_agents": 2, **two_followers()})
    inputs = {v.name: v for v in c.variables if v.causality == "input"}
    assert list(inputs) == ["position", "velocity", "quaternion", "leader_position", "leader_velocity",
                            "leader_acceleration", "link_active", "leader_link_active"]  # fmt: skip
    assert [v.name for v in inputs.values() if not v.required] == ["link_active", "leader_link_active"]
    np.testing.assert_array_equal(c.inputs["link_active"], np.ones((2, 2)))  # unconnected: the fixed graph
    np.testing.assert_array_equal(c.inputs["leader_link_active"], np.ones(2))
    shapes = {v.name: v.shape for v in c.variables if v.causality == "output"}
    assert shapes == {
        "thrust_vector": (2, 3), "thrust": (2,), "attitude_desired": (2, 4), "rate_desired": (2, 3),
        "rate_desired_dot": (2, 3), "rho": (2, 3), "y": (2, 3), "y_dot": (2, 3), "n_gain": (2,),
        "sigma": (2,), "switch_filtered": (2, 3), "avoidance": (2, 3), "branch": (2,),
    }  # fmt: skip
    assert c.variable("branch").dtype == "int64" and c.variable("avoidance").unit == "m/s"
    np.testing.assert_array_equal(c.outputs["n_gain"], [1.5, 1.5])  # start value mu
    assert c.KIND == "outer" and c.FEEDTHROUGH and c.OUTPUTS_AT == "start"


# --- hover, and the law by hand ---------------------------------------------------------------------------------
def test_zero_formation_errors_command_hover():
    """In formation (exact binary values: every error is exactly 0) U = (m/d_bar)(d_bar g e3 - b v0_dot)."""
    mass = [1.0, 2.0, 0.5, 1.0, 1.5, 1.0]
    p0, v0, a0 = np.array([0.5, 2.25, -1.0]), np.array([0.0, 2.5, 0.5]), np.array([0.125, 0.0, 0.0])
    c = started(OuterAftntsc, {"offsets": GRID, "mass": mass, **NO_OBSTACLES})
    h = 1.0 / 128.0
    for k in range(5):
        t = k * h
        x = {"position": p0 + v0 * t + GRID, "velocity": np.tile(v0, (6, 1)), "leader_position": p0 + v0 * t,
             "leader_velocity": v0, "leader_acceleration": a0}  # fmt: skip
        feed(c, x)
        c.do_step(t, h)
        d_bar, b = np.array([3.0, 2, 2, 3, 2, 2]), np.array([1.0, 0, 0, 1, 0, 0])
        want = np.array(mass)[:, None] * (G * E3 - (b / d_bar)[:, None] * a0)
        np.testing.assert_allclose(c.outputs["thrust_vector"], want, rtol=1e-15, atol=1e-15)
        np.testing.assert_array_equal(c.outputs["rho"], 0.0)
        np.testing.assert_allclose(c.outputs["thrust"], np.linalg.norm(want, axis=1), rtol=1e-15)
        np.testing.assert_array_equal(c.outputs["attitude_desired"], np.tile([0.0, 0.0, 0.0, 1.0], (6, 1)))
        np.testing.assert_array_equal(c.outputs["rate_desired"], 0.0)
        np.testing.assert_array_equal(c.outputs["rate_desired_dot"], 0.0)
        np.testing.assert_array_equal(c.outputs["n_gain"], 1.5)  # chi = 0: the gain stays at mu
        np.testing.assert_array_equal(c.outputs["branch"], 0)


def test_near_formation_the_command_is_hover_plus_the_switching_term():
    """Rounded errors of 1e-16 m: U - hover is the adaptive gain's ``(m/d_bar) n sgn(rho)``, nothing else."""
    p0, v0, a0 = leader(3.3)
    offsets = np.array(OuterAftntsc.parameter_defaults()["offsets"])
    x = {"position": p0 + offsets, "velocity": np.tile(v0, (6, 1)), "leader_position": p0, "leader_velocity": v0,
         "leader_acceleration": a0}  # fmt: skip
    c = started(OuterAftntsc, {}, x)
    d_bar, b = np.array([3.0, 2, 2, 3, 2, 2]), np.array([1.0, 0, 0, 1, 0, 0])
    hover = G * E3 - (b / d_bar)[:, None] * a0
    switching = (1.5 / d_bar)[:, None] * np.sign(c.outputs["rho"])
    assert np.abs(c.outputs["rho"]).max() < 1e-13 and np.any(switching != 0.0)
    np.testing.assert_allclose(c.outputs["thrust_vector"], hover + switching, rtol=0.0, atol=1e-11)


def test_the_law_by_hand_on_two_followers():
    """Eq. 8-29 written out: the first two commands (y = 0, then y = h y_dot with the adapted n)."""
    P = OuterAftntsc("outer", two_followers(tau=1.0)).params
    h = 0.25
    c = started(OuterAftntsc, two_followers(tau=1.0), TWO)
    want = law_by_hand(P, TWO, np.zeros((2, 3)), np.full(2, 1.5))
    np.testing.assert_allclose(c.outputs["rho"], want["rho"], rtol=1e-13)
    np.testing.assert_allclose(c.outputs["y_dot"], want["y_dot"], rtol=1e-13)
    np.testing.assert_allclose(c.outputs["thrust_vector"], want["U"], rtol=1e-13)
    np.testing.assert_allclose(c.outputs["thrust"], np.linalg.norm(want["U"], axis=1), rtol=1e-13)
    np.testing.assert_array_equal(c.outputs["y"], 0.0)
    c.do_step(0.0, h)  # samples the same inputs: the same command, then y, F_bar, n, sigma to t = h
    np.testing.assert_allclose(c.outputs["thrust_vector"], want["U"], rtol=1e-13)
    x1 = {**TWO, "position": TWO["position"] + [[0.2, -0.1, 0.0], [0.0, 0.3, -0.2]]}
    feed(c, x1)
    c.do_step(h, h)
    y1 = h * want["y_dot"]
    f_bar1 = h / 1.0 * 1.5 * np.sign(want["rho"])
    np.testing.assert_allclose(c.outputs["y"], y1, rtol=1e-14)
    np.testing.assert_allclose(c.outputs["switch_filtered"], f_bar1, rtol=1e-14)
    n1 = np.empty(2)
    for j in range(2):
        n1[j], sigma1 = dual_layer_by_hand(P, 1.5, 0.0, f_bar1[j], h)
        assert c.outputs["sigma"][j] == pytest.approx(sigma1, rel=1e-13)
    np.testing.assert_allclose(c.outputs["n_gain"], n1, rtol=1e-13)
    assert np.abs(y1).min() < P["eps_y"] < np.abs(y1).max()  # both branches of phi
    want = law_by_hand(P, x1, y1, n1)
    np.testing.assert_allclose(c.outputs["rho"], want["rho"], rtol=1e-12)
    np.testing.assert_allclose(c.outputs["thrust_vector"], want["U"], rtol=1e-12)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])


def test_lump_gravity_drops_exactly_m_g_e3():
    x = {**TWO, "position": TWO["position"] + [[0.0, 0.0, 0.0], [-4.0, 0.0, 0.2]]}  # in the repulsion band
    U = started(OuterAftntsc, two_followers(), x).outputs
    lumped = started(OuterAftntsc, two_followers(lump_gravity=True), x).outputs
    assert np.any(U["avoidance"] != 0.0)
    np.testing.assert_allclose(U["thrust_vector"] - lumped["thrust_vector"], [[0.0, 0.0, G], [0.0, 0.0, 2.0 * G]],
                               rtol=1e-12, atol=1e-12)  # fmt: skip
    np.testing.assert_array_equal(U["rho"], lumped["rho"])


# --- the closed-loop identity ---------------------------------------------------------------------------------
def moved(x: dict, j: int, U: np.ndarray, mass: np.ndarray, s: float) -> dict:
    """The inputs ``s`` later: follower j under ``m v_dot = m g e3 - U_j``, the others at constant velocity
    (neighbours at rest: no acceleration), the leader with its constant acceleration."""
    acc = np.zeros_like(x["position"])
    acc[j] = G * E3 - U[j] / mass[j]
    a0 = x["leader_acceleration"]
    return {
        **x,
        "position": x["position"] + s * x["velocity"] + 0.5 * s * s * acc,
        "velocity": x["velocity"] + s * acc,
        "leader_position": x["leader_position"] + s * x["leader_velocity"] + 0.5 * s * s * a0,
        "leader_velocity": x["leader_velocity"] + s * a0,
    }


def rate_along_the_plant(c, x: dict, j: int, name: str, t: float, dt: float = 1e-5) -> tuple[np.ndarray, dict]:
    """d/dt of output ``name`` (row j) along :func:`moved`, by forward differences over one step of the
    component (y advances by its own rate) with one Richardson step; and the outputs at t."""
    snap = c.get_state()
    mass = np.asarray(c.params["mass"])
    rates = []
    for step in (dt, dt / 2.0):
        c.set_state(snap)
        feed(c, x)
        c.do_step(t, step)
        at_t = outputs(c)
        feed(c, moved(x, j, at_t["thrust_vector"], mass, step))
        c.do_step(t + step, step)
        rates.append((c.outputs[name][j] - at_t[name][j]) / step)
    c.set_state(snap)
    return 2.0 * rates[1] - rates[0], at_t


def warmed_up(params: dict, x: dict, steps: int = 30):
    """A component after ``steps`` steps on ``x``: y inside and outside phi's patch, n above mu."""
    c = started(OuterAftntsc, params, x)
    for k in range(steps):
        c.do_step(k * H, H)
    return c


BAND = {"obstacle_centers": [[1.5, 0.2, 1.9]], "obstacle_inner_radius": [1.5], "obstacle_outer_radius": [2.5]}


@pytest.mark.parametrize("band", [False, True], ids=["free", "obstacle band"])
def test_closed_loop_surface_follows_the_reaching_law(band):
    """With ``m v_dot = m g e3 - U`` the surface's rate is ``-n sgn(rho) - coef(rho) rho`` (eq. 27)."""
    params = two_followers(**(BAND if band else {}))
    c = warmed_up(params, TWO)
    assert (np.abs(c.outputs["avoidance"]).max() > 0.0) == band
    for j in range(2):
        fd, at_t = rate_along_the_plant(c, TWO, j, "rho", 30 * H)
        target = -reaching_by_hand(at_t["rho"][j], at_t["n_gain"][j], c.params)
        assert at_t["n_gain"][j] > 1.5
        # Richardson-extrapolated differences: ~1e-7 relative; a wrong term of the law is off by O(1)
        np.testing.assert_allclose(fd, target, rtol=0.0, atol=1e-6 * np.abs(target).max())


def test_closed_loop_identity_needs_the_gravity_term():
    """The check is not vacuous: with ``lump_gravity`` the surface's rate misses ``d_bar g e3`` (left to n)."""
    c = warmed_up(two_followers(lump_gravity=True), TWO)
    fd, at_t = rate_along_the_plant(c, TWO, 1, "rho", 30 * H)
    target = -reaching_by_hand(at_t["rho"][1], at_t["n_gain"][1], c.params)
    np.testing.assert_allclose(fd - target, [0.0, 0.0, G], atol=1e-5)  # d_bar = 1: + g on the z axis


# --- the adaptive gain -----------------------------------------------------------------------------------------
def fly(c, x: dict, steps: int, h: float = H, record=None) -> None:
    """Point masses ``m v_dot = m g e3 - U`` under the outer loop (U held per step, exact integration), the
    leader at its constant velocity; ``record(k, outputs)`` after every step."""
    m = np.asarray(c.params["mass"])[:, None]
    p, v = x["position"].copy(), x["velocity"].copy()
    for k in range(steps):
        t = k * h
        feed(c, {"position": p, "velocity": v, "leader_position": x["leader_position"] + t * x["leader_velocity"],
                 "leader_velocity": x["leader_velocity"], "leader_acceleration": np.zeros(3)})  # fmt: skip
        c.do_step(t, h)
        if record is not None:
            record(k, outputs(c))
        a = G * E3 - c.outputs["thrust_vector"] / m
        p, v = p + h * v + 0.5 * h * h * a, v + h * a


def test_dual_layer_gain_rises_while_reaching_and_falls_when_sliding():
    """Each step's n and sigma are eq. 20-22 of the previous step's outputs. Closed loop: n rises while
    |F_bar| / beta exceeds n - mu (reaching: F_bar ~ n sgn(rho)) and falls once rho chatters about 0 (F_bar,
    the average of n sgn(rho), becomes the small equivalent control)."""
    P = OuterAftntsc("outer", two_followers()).params
    c = started(OuterAftntsc, two_followers(), TWO)
    history = []

    def record(k, now):
        if history:
            before = history[-1]
            for j in range(2):
                n, sigma = dual_layer_by_hand(P, before["n_gain"][j], before["sigma"][j], now["switch_filtered"][j], H)
                assert now["n_gain"][j] == pytest.approx(n, rel=1e-13, abs=1e-15), k
                assert now["sigma"][j] == pytest.approx(sigma, rel=1e-13, abs=1e-15), k
        history.append(now)

    fly(c, {**TWO, "leader_acceleration": np.zeros(3)}, 400, record=record)
    gains = np.array([o["n_gain"] for o in history])
    top = gains.argmax(axis=0)
    assert np.all(gains.max(axis=0) > 10.0) and np.all(top < 150)
    assert np.all(np.diff(gains[:50], axis=0) >= 0.0)  # reaching: chi < 0 from the first step on
    assert np.all(gains[-1] < 0.25 * gains.max(axis=0)) and np.all(gains[-1] >= 0.0)
    assert np.all(np.diff([o["sigma"] for o in history], axis=0) >= 0.0)  # the second layer only grows


# --- options --------------------------------------------------------------------------------------------------
def test_on_manifold_start_gives_rho_zero():
    c = started(OuterAftntsc, {"y_initial": "on_manifold"})
    plain = started(OuterAftntsc, {})
    assert np.abs(plain.outputs["rho"]).max() > 10.0  # the paper's initial positions: large errors
    np.testing.assert_allclose(c.outputs["rho"], 0.0, atol=1e-10 * np.abs(plain.outputs["rho"]).max())
    np.testing.assert_array_equal(c.outputs["y_dot"], plain.outputs["y_dot"])
    iota, eps = c.params["iota1"], c.params["eps_y"]
    phi = np.array([[phi_by_hand(yk, eps)[0] for yk in row] for row in c.outputs["y"]])
    np.testing.assert_allclose(iota * phi, -c.outputs["y_dot"], rtol=1e-12, atol=1e-12)
    assert c.outputs["thrust"].max() < 0.5 * plain.outputs["thrust"].max()  # no first-step spike


def test_strip_mode_branch_and_push():
    """Inside the strip |y_k| < eps off the manifold |rho_k| > nu_s: no singular term, the reaching term is
    ``-n sgn(y_dot_k)``, so ``y_ddot_k = n sgn(y_dot_k)`` pushes y through; branch 1; F_bar is fed the push."""
    params = two_followers(singular_mode="strip")
    P = OuterAftntsc("outer", params).params
    c = started(OuterAftntsc, params, TWO)
    np.testing.assert_array_equal(c.outputs["branch"], [1, 1])  # y(0) = 0: every axis in the strip
    y_dot = c.outputs["y_dot"].copy()
    assert np.all(np.abs(c.outputs["rho"]) > P["strip_nu"])  # rho = y_dot: off the manifold on every axis
    want = law_by_hand(P, TWO, np.zeros((2, 3)), np.full(2, 1.5))
    np.testing.assert_allclose(c.outputs["thrust_vector"], want["U"], rtol=1e-13)
    for j in range(2):
        fd, at_t = rate_along_the_plant(c, TWO, j, "y_dot", 0.0)
        np.testing.assert_allclose(fd, at_t["n_gain"][j] * np.sign(at_t["y_dot"][j]), rtol=1e-7)
    c.do_step(0.0, H)
    c.do_step(H, H)
    np.testing.assert_allclose(c.outputs["switch_filtered"], H / P["tau"] * -1.5 * np.sign(y_dot), rtol=1e-14)


def test_strip_mode_on_the_manifold_and_outside_the_strip():
    """Later steps: the by-hand law with the strip's per-axis cases, and branch 1 exactly while some axis
    is in the strip."""
    params = two_followers(singular_mode="strip", strip_epsilon=0.02, strip_nu=0.5, tau=0.1)
    P = OuterAftntsc("outer", params).params
    c = started(OuterAftntsc, params, TWO)
    seen = set()
    for k in range(40):
        c.do_step(k * 0.01, 0.01)
        y, rho = c.outputs["y"], c.outputs["rho"]
        want = law_by_hand(P, TWO, y, c.outputs["n_gain"])
        np.testing.assert_allclose(c.outputs["thrust_vector"], want["U"], rtol=1e-12, err_msg=f"step {k}")
        in_strip = np.abs(y) < P["strip_epsilon"]
        np.testing.assert_array_equal(c.outputs["branch"], np.where(in_strip.any(axis=1), 1, 0))
        off = in_strip & (np.abs(rho) > P["strip_nu"])
        seen |= {"off"} if off.any() else set()
        seen |= {"on"} if (in_strip & ~off).any() else set()
        seen |= {"outside"} if (~in_strip).any() else set()
    assert seen == {"off", "on", "outside"}


def test_attraction_pulls_neighbours_towards_each_other():
    """f3 (.) B~(|p_j - p_i|) (p_j - p_i) is subtracted from A: 15 m apart, inside the (13, 18) m band."""
    f3 = np.array([0.01, 0.02, 0.03])
    x = {**TWO, "position": np.array([[0.0, 0.0, 0.0], [12.0, 9.0, 0.0]]), "velocity": np.zeros((2, 3))}
    c = started(OuterAftntsc, two_followers(attraction_weight=f3.tolist()), x)
    d, r, R = 15.0, 13.0, 18.0
    B = 4.0 * (R * R - r * r) * (d * d - r * r) / (R * R - d * d) ** 3
    rel = x["position"][0] - x["position"][1]
    np.testing.assert_allclose(c.outputs["avoidance"], [-f3 * B * rel, f3 * B * rel], rtol=1e-13)
    assert c.outputs["avoidance"][0] @ (x["position"][1] - x["position"][0]) > 0.0  # follower 1 towards 2
    assert np.all(started(OuterAftntsc, two_followers(), x).outputs["avoidance"] == 0.0)  # off by default
    c.set_input("link_active", [[1.0, 0.0], [0.0, 1.0]])  # drop: a failed link also drops its attraction
    c.do_step(0.0, H)
    np.testing.assert_array_equal(c.outputs["avoidance"], 0.0)


def test_a_step_longer_than_the_filter_constant_is_refused():
    c = started(OuterAftntsc, two_followers(), TWO)
    before = outputs(c)
    with pytest.raises(ComponentError, match=r"h = 0\.05 s exceeds the filter time constant tau = 0\.02 s") as err:
        c.do_step(0.0, 0.05)
    assert err.value.component == "outer"
    for k, v in before.items():
        np.testing.assert_array_equal(c.outputs[k], v, err_msg=k)
    c.do_step(0.0, 0.02)  # h = tau is allowed


# --- link failures --------------------------------------------------------------------------------------------
CUT = np.array([[1.0, 0.0], [0.0, 1.0]])  # the one edge 1-2 down


def test_drop_isolated_follower_hovers_and_freezes_its_adaptation():
    """Edge 1-2 down under "drop": follower 2 hears nobody (branch 3, U = m (g e3 - A_dot), y, n, sigma,
    F_bar frozen); follower 1 runs the law with the leader alone (d_bar = 1)."""
    P = OuterAftntsc("outer", two_followers()).params
    c = started(OuterAftntsc, two_followers(), TWO)
    for k in range(3):
        c.do_step(k * H, H)
    c.set_input("link_active", CUT)
    c.do_step(3 * H, H)  # the internals of t3 (advanced by the last nominal step), held from now on
    frozen = {k: v[1].copy() for k, v in outputs(c).items() if k in ("y", "n_gain", "sigma", "switch_filtered")}
    for k in range(3, 8):
        if k > 3:
            c.do_step(k * H, H)
        np.testing.assert_array_equal(c.outputs["branch"], [0, 3])
        np.testing.assert_array_equal(c.outputs["thrust_vector"][1], [0.0, 0.0, 2.0 * G])  # no band: A_dot = 0
        for name, value in frozen.items():
            np.testing.assert_array_equal(c.outputs[name][1], value, err_msg=name)
        want = law_by_hand(P, TWO, c.outputs["y"], c.outputs["n_gain"], A=np.zeros((2, 2)))
        np.testing.assert_allclose(c.outputs["thrust_vector"][0], want["U"][0], rtol=1e-12)
    c.set_input("link_active", np.ones((2, 2)))
    c.do_step(8 * H, H)
    np.testing.assert_array_equal(c.outputs["y"][1], frozen["y"])  # resumes from the pre-outage state
    c.do_step(9 * H, H)
    assert np.all(c.outputs["y"][1] != frozen["y"])


def test_drop_isolated_follower_keeps_the_avoidance_and_gravity():
    """Hover with avoidance: ``U = m (g e3 - A_dot)`` (A_dot: the rate of the ``avoidance`` output A along the
    velocities), also with ``lump_gravity`` (an isolated vehicle must not fall)."""
    x = {**TWO, "position": TWO["position"] + [[0.0, 0.0, 0.0], [-4.0, 0.0, 0.2]]}  # 2.1 m: repulsion band
    s = 1e-6
    for lump in (False, True):
        c = started(OuterAftntsc, two_followers(lump_gravity=lump), x)
        c.set_input("link_active", CUT)
        A = []
        for k, shift in enumerate((-s, s, 0.0)):
            c.set_input("position", x["position"] + shift * x["velocity"])
            c.do_step(k * H, H)
            A.append(c.outputs["avoidance"][1].copy())
            assert c.outputs["branch"][1] == 3
        A_dot = (A[1] - A[0]) / (2.0 * s)
        assert np.abs(A_dot).max() > 1e-3
        np.testing.assert_allclose(c.outputs["thrust_vector"][1] - 2.0 * G * E3, -2.0 * A_dot, rtol=0.0, atol=1e-8)


def test_hold_uses_the_last_delivered_values_and_keeps_adapting():
    """Edge 1-2 down under "hold": each receiver uses the other's state of the last step the link was up
    (law by hand with those values), the graph weights stay, nobody is isolated, y and n keep adapting."""
    P = OuterAftntsc("outer", two_followers(on_link_failure="hold")).params
    c = started(OuterAftntsc, two_followers(on_link_failure="hold"), TWO)
    rng = np.random.default_rng(1)
    xs = [{**TWO, "position": TWO["position"] + rng.normal(scale=0.1, size=(2, 3)),
           "velocity": TWO["velocity"] + rng.normal(scale=0.1, size=(2, 3))} for _ in range(8)]  # fmt: skip
    for k, x in enumerate(xs):
        feed(c, x)
        c.set_input("link_active", CUT if k >= 3 else np.ones((2, 2)))
        before = outputs(c)
        c.do_step(k * H, H)
        last = xs[min(k, 2)]  # the values of step 2 while the link is down from step 3
        held = {(0, 1): (last["position"][1], last["velocity"][1]), (1, 0): (last["position"][0], last["velocity"][0])}
        want = law_by_hand(P, x, c.outputs["y"], c.outputs["n_gain"], held=held)
        np.testing.assert_allclose(c.outputs["rho"], want["rho"], rtol=1e-12, err_msg=f"step {k}")
        np.testing.assert_allclose(c.outputs["thrust_vector"], want["U"], rtol=1e-12, err_msg=f"step {k}")
        np.testing.assert_array_equal(c.outputs["branch"], [0, 0])
        if k > 3:
            assert np.all(c.outputs["y"] != before["y"]) and np.all(c.outputs["n_gain"] != before["n_gain"])


# --- actuation thrust ------------------------------------------------------------------------------------------
def test_thrust_actuation_limits_and_freezes_the_limited_followers():
    """Conditional integration: while a limit acts (branch 2) y, n and sigma hold; F_bar keeps filtering."""
    # both 6 m off their slots: follower 1 (pinned) has a 6 m error, follower 2 (relative to 1) a 2 cm one
    off = np.array([[6.0, 0.0, 0.0], [6.01, -0.02, 0.01]])
    x = {**TWO, "position": np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0]]) + off, "velocity": np.zeros((2, 3))}
    c = started(OuterAftntsc, two_followers(actuation="thrust"), x)
    np.testing.assert_array_equal(c.outputs["branch"], [2, 0])
    for k in range(4):
        before = outputs(c)
        c.do_step(k * H, H)
        np.testing.assert_array_equal(c.outputs["branch"], [2, 0])
        for name in ("y", "n_gain", "sigma"):
            np.testing.assert_array_equal(c.outputs[name][0], before[name][0], err_msg=name)
        if k > 0:
            np.testing.assert_allclose(c.outputs["y"][1], before["y"][1] + H * before["y_dot"][1], rtol=1e-14)
            assert np.all(c.outputs["switch_filtered"][0] != before["switch_filtered"][0])
    U, mg = c.outputs["thrust_vector"], np.array([1.0, 2.0]) * G
    assert np.all(U[:, 2] >= 0.2 * mg - 1e-12) and np.all(U[:, 2] <= 4.0 * mg + 1e-12)
    assert np.all(np.hypot(U[:, 0], U[:, 1]) <= np.tan(np.radians(60.0)) * U[:, 2] * (1 + 1e-12))
    np.testing.assert_allclose(np.linalg.norm(c.outputs["attitude_desired"], axis=1), 1.0, rtol=1e-14)


# --- state -------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [{"actuation": "force"}, {"actuation": "thrust"},
                                    {"on_link_failure": "hold", "singular_mode": "strip"}])  # fmt: skip
def test_state_round_trip(params):
    rng = np.random.default_rng(2)
    offsets = np.array(OuterAftntsc.parameter_defaults()["offsets"])
    x = random_inputs(rng, offsets=offsets, spread=1.0)
    c = started(OuterAftntsc, params, x)
    cut = np.ones((6, 6))
    cut[0, 1] = cut[1, 0] = 0.0
    xs = [{**random_inputs(rng, offsets=offsets, spread=1.0), "link_active": cut if k > 6 else np.ones((6, 6))}
          for k in range(12)]  # fmt: skip
    for k in range(5):
        feed(c, xs[k])
        c.do_step(k * H, H)
    snap = c.get_state()
    runs = []
    for _ in range(2):
        c.set_state(snap)
        run = []
        for k in range(5, 12):
            feed(c, xs[k])
            c.do_step(k * H, H)
            run.append(outputs(c))
        runs.append(run)
    for a, b in zip(*runs):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert not np.array_equal(runs[0][0]["switch_filtered"], runs[0][-1]["switch_filtered"])
    fresh = OuterAftntsc("outer", params)  # a new instance restored from the snapshot continues the same
    fresh.set_state(c.get_state())
    for comp in (c, fresh):
        comp.do_step(12 * H, H)
    for name, value in c.outputs.items():
        np.testing.assert_array_equal(fresh.outputs[name], value, err_msg=name)

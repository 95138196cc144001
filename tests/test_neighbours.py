"""The Verlet list of the inter-vehicle pairs (components/neighbours.py) and the avoidance sums over it
(components/avoidance.py), against brute force: every pair by distance, and the sums over all pairs
with the barrier of eq. (5) written out here."""

from __future__ import annotations

import numpy as np
import pytest

from quadfleet.components import avoidance as av
from quadfleet.components import neighbours as nb
from quadfleet.components.barrier import BarrierFloor

F1 = np.array([0.001, 0.0015, 0.0015])
F2 = np.array([0.002, 0.001, 0.003])
R_IN, R_OUT = 1.5, 3.0


def cloud(n: int, seed: int, per_m3: float = 1 / 8.0) -> tuple[np.ndarray, np.ndarray]:
    """n random positions at a density that puts several pairs in the band and some below the clamp floor."""
    rng = np.random.default_rng(seed)
    side = (n / per_m3) ** (1.0 / 3.0)
    return rng.uniform(0.0, side, (n, 3)), rng.normal(size=(n, 3))


def all_pairs(n: int) -> np.ndarray:
    return np.ones((n, n)) - np.eye(n)


def distances(p: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1))


def listed(pairs: nb.PairList) -> list[tuple[int, int]]:
    count = int(pairs.count[0])
    return list(zip(pairs.rows[:count].tolist(), pairs.cols[:count].tolist()))


def built(p: np.ndarray, weights: np.ndarray, reach: float) -> nb.PairList:
    pairs = nb.new_pair_list(len(p), weights)
    nb.build_pairs(pairs, p, weights, reach)
    return pairs


def assert_covers(pairs: nb.PairList, p: np.ndarray, weights: np.ndarray, radius: float) -> None:
    """The list holds every weighted pair closer than ``radius``, each once, in row-major order."""
    got = listed(pairs)
    assert got == sorted(set(got))
    d = distances(p)
    want = {(j, i) for j, i in zip(*np.nonzero((d < radius) & (weights != 0.0)))}
    assert want <= set(got)
    assert all(weights[j, i] != 0.0 for j, i in got)


# --- the list -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 6, 17, 100])
def test_build_pairs_is_every_weighted_pair_within_reach_row_major(n):
    for seed in range(3):
        p, _ = cloud(n, seed)
        rng = np.random.default_rng(seed)
        W = (rng.random((n, n)) < 0.6) * rng.uniform(0.5, 2.0, (n, n))
        np.fill_diagonal(W, 0.0)
        for weights in (all_pairs(n), W):
            reach = R_OUT + nb.DEFAULT_SKIN
            pairs = built(p, weights, reach)
            d = distances(p)
            want = [(j, i) for j in range(n) for i in range(n) if weights[j, i] != 0.0 and d[j, i] < reach]
            assert listed(pairs) == want
            np.testing.assert_array_equal(pairs.reference, p)
    if n == 100:  # the fleets do have pairs inside and outside the reach
        assert 0 < len(want) < n * (n - 1) // 2


def test_new_pair_list_is_empty_and_large_enough():
    W = all_pairs(5)
    pairs = nb.new_pair_list(5, W)
    assert pairs.count[0] == -1 and len(pairs.rows) == 20 and pairs.reference.shape == (5, 3)
    p = np.zeros((5, 3))  # every pair at distance 0: the list is full
    nb.build_pairs(pairs, p, W, 1.0)
    assert len(listed(pairs)) == 20


def test_refresh_rebuilds_only_after_a_move_of_half_the_skin():
    n, skin = 40, 0.5
    p, _ = cloud(n, 21)
    W = all_pairs(n)
    pairs = nb.new_pair_list(n, W)
    nb.refresh_pairs(pairs, p, W, R_OUT, skin)  # never built: builds
    np.testing.assert_array_equal(pairs.reference, p)
    first = listed(pairs)
    moved = p.copy()
    moved[7] += [0.0, 0.98 * skin / 2, 0.0]
    nb.refresh_pairs(pairs, moved, W, R_OUT, skin)
    np.testing.assert_array_equal(pairs.reference, p)  # kept
    assert listed(pairs) == first
    moved[7] += [0.0, 0.04 * skin / 2, 0.0]  # now 1.02 skin / 2 from where it was built
    nb.refresh_pairs(pairs, moved, W, R_OUT, skin)
    np.testing.assert_array_equal(pairs.reference, moved)  # rebuilt from here
    assert_covers(pairs, moved, W, R_OUT + skin)


@pytest.mark.parametrize("n", [30, 100])
def test_refreshed_list_always_covers_the_radius_along_a_random_walk(n):
    """At every step the (possibly stale) list holds every pair within R_c; it is rebuilt exactly when some
    vehicle has moved skin / 2 since the last build, and rarely."""
    skin = nb.DEFAULT_SKIN
    rng = np.random.default_rng(n)
    p, _ = cloud(n, 9)
    W = all_pairs(n)
    pairs = nb.new_pair_list(n, W)
    rebuilds = 0
    steps = 120  # rebuilds at steps 0, 48 and 98 for N = 100, 0 and 63 for N = 30
    for _ in range(steps):
        p = p + rng.normal(scale=0.01, size=p.shape)  # about 1.7 cm per step and vehicle
        reference = pairs.reference.copy()
        due = pairs.count[0] < 0 or np.max(np.linalg.norm(p - reference, axis=1)) >= skin / 2
        nb.refresh_pairs(pairs, p, W, R_OUT, skin)
        rebuilt = not np.array_equal(pairs.reference, reference)
        assert rebuilt == due
        rebuilds += rebuilt
        assert_covers(pairs, p, W, R_OUT)
    assert 1 < rebuilds < steps // 20


# --- the avoidance sums ---------------------------------------------------------------------------------
def reference_barrier(d: np.ndarray, r, R, floor: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """B and dB/dd of eq. (5) above the floor d_f = r + fraction (R - r), 0 outside (r, R); below d_f
    B(d_f) + tangent B'(d_f) (d - d_f) with slope tangent B'(d_f); written out."""
    fraction, tangent = floor
    edge = r + fraction * (R - r)
    de = np.maximum(d, edge)
    inside = (de > r) & (de < R)
    with np.errstate(all="ignore"):
        B = 4.0 * (R**2 - r**2) * (R**2 - de**2) / (de**2 - r**2) ** 3
        dB = -8.0 * de * (R**2 - r**2) * (3.0 * R**2 - r**2 - 2.0 * de**2) / (de**2 - r**2) ** 4
    B, dB = np.where(inside, B, 0.0), np.where(inside, dB, 0.0)
    return B + tangent * dB * (d - de), np.where(d >= edge, dB, tangent * dB)


def reference_sum(rel_p, rel_v, weight, r, R, clamp):
    """sum over the last-but-one axis of w B(|x|) x and its rate w [B u + (B'/|x|)(x.u) x]; (N, M, 3) -> (N, 3)."""
    d = np.linalg.norm(rel_p, axis=-1)
    B, dB = reference_barrier(d, r, R, clamp)
    radial = np.where(d > 0.0, dB / np.where(d > 0.0, d, 1.0), 0.0) * np.sum(rel_p * rel_v, axis=-1)
    term = weight[..., None] * B[..., None] * rel_p
    rate = weight[..., None] * (B[..., None] * rel_v + radial[..., None] * rel_p)
    return term.sum(axis=1), rate.sum(axis=1)


def reference_avoidance(p, v, centers, inner, outer, weights, clamp):
    """A, A_dot of every follower by the sums over all obstacles and all vehicle pairs."""
    n = len(p)
    A, A_dot = np.zeros((n, 3)), np.zeros((n, 3))
    for k in range(len(centers)):
        t, r = reference_sum((p - centers[k])[:, None, :], v[:, None, :], np.ones((n, 1)), inner[k], outer[k], clamp)
        A += F1 * t
        A_dot += F1 * r
    t, r = reference_sum(p[:, None, :] - p[None, :, :], v[:, None, :] - v[None, :, :], weights, R_IN, R_OUT, clamp)
    return A + F2 * t, A_dot + F2 * r


def law_avoidance(p, v, centers, inner, outer, weights, clamp, pairs=None, skin=nb.DEFAULT_SKIN):
    n = len(p)
    ob = av.obstacle_pairs(np.asarray(centers, dtype=float).reshape(-1, 3), np.asarray(inner), np.asarray(outer), n)
    rep = av.Repulsion(R_IN, R_OUT, weights, skin)
    pairs = nb.new_pair_list(n, weights) if pairs is None else pairs
    A, A_dot = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    av.avoidance(ob, rep, pairs, F1, F2, BarrierFloor(*map(float, clamp)), p, v, av.new_avoidance_work(n), A, A_dot)
    return A, A_dot


def assert_close(got: np.ndarray, ref: np.ndarray) -> None:
    """Equal to 1e-12 relative to the largest entry (the sums differ in their order of addition only)."""
    scale = max(1.0, float(np.abs(ref).max()))
    np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-12 * scale)


def obstacles_near(p: np.ndarray, k: int, seed: int):
    rng = np.random.default_rng(seed)
    centers = p[rng.choice(len(p), k, replace=False)] + 1.8
    return centers, np.full(k, 1.5), rng.choice([2.0, 2.5, 3.0], k)


@pytest.mark.parametrize("n", [2, 6, 17, 100])
@pytest.mark.parametrize("clamp", [(0.1, 0.0), (0.0, 0.0), (0.05, 1.0)])
def test_avoidance_is_the_sum_over_all_obstacles_and_pairs(n, clamp):
    for seed in range(3):
        p, v = cloud(n, seed)
        centers, inner, outer = obstacles_near(p, min(n, 4), seed)
        rng = np.random.default_rng(seed + 50)
        W = (rng.random((n, n)) < 0.5) * rng.random((n, n))  # asymmetric weights w_ji
        np.fill_diagonal(W, 0.0)
        for weights in (all_pairs(n), W):
            A, A_dot = law_avoidance(p, v, centers, inner, outer, weights, clamp)
            ref_A, ref_A_dot = reference_avoidance(p, v, centers, inner, outer, weights, clamp)
            assert_close(A, ref_A)
            assert_close(A_dot, ref_A_dot)
    if n == 100:  # the fleets exercise the band and the region below the clamp floor (1.65 m)
        d = distances(p)[np.triu_indices(n, 1)]
        assert np.sum(d < R_OUT) > n and np.sum(d < R_IN + 0.1 * (R_OUT - R_IN)) > n // 10
        assert np.abs(ref_A).max() > 0.0


def test_avoidance_over_a_stale_list_along_a_random_walk():
    """The list the sums run over is refreshed inside ``avoidance``: its age never changes the sums."""
    n = 60
    rng = np.random.default_rng(31)
    p, v = cloud(n, 32)
    centers, inner, outer = obstacles_near(p, 3, 33)
    W = all_pairs(n)
    pairs = nb.new_pair_list(n, W)
    for _ in range(40):
        p = p + 0.02 * v + rng.normal(scale=0.005, size=p.shape)
        A, A_dot = law_avoidance(p, v, centers, inner, outer, W, (0.1, 0.0), pairs=pairs)
        ref_A, ref_A_dot = reference_avoidance(p, v, centers, inner, outer, W, (0.1, 0.0))
        assert_close(A, ref_A)
        assert_close(A_dot, ref_A_dot)


def test_avoidance_rate_is_the_time_derivative():
    """A central difference of A along p + t v (pairs and obstacles in their bands, above the floor) is A_dot."""
    p = np.array([[0.0, 0.0, 0.0], [2.2, 0.3, -0.2], [0.4, 2.4, 0.5], [9.0, 9.0, 9.0]])
    v = np.array([[0.3, -0.2, 0.1], [-0.5, 0.1, 0.2], [0.2, -0.4, -0.3], [0.0, 0.0, 1.0]])
    centers, inner, outer = np.array([[9.0, 11.0, 9.0]]), np.array([1.5]), np.array([2.5])
    eps = 1e-6
    W = all_pairs(4)
    plus = law_avoidance(p + eps * v, v, centers, inner, outer, W, (0.1, 0.0))[0]
    minus = law_avoidance(p - eps * v, v, centers, inner, outer, W, (0.1, 0.0))[0]
    A_dot = law_avoidance(p, v, centers, inner, outer, W, (0.1, 0.0))[1]
    assert np.abs(A_dot).min(axis=1).max() > 0.0 and np.all(np.abs(A_dot).max(axis=1) > 0.0)
    np.testing.assert_allclose((plus - minus) / (2 * eps), A_dot, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("n", [2, 30])
def test_pair_just_inside_the_outer_radius_is_found(n):
    """At d = R - ulp, B ~ 0 but B' != 0: A_dot is not 0 and the list must not lose the pair."""
    p = np.zeros((n, 3))
    p[:, 0] = 10.0 * np.arange(n)  # every other pair far apart
    p[1] = [np.nextafter(R_OUT, 0.0), 0.0, 0.0]
    v = np.zeros((n, 3))
    v[1] = [-1.0, 0.5, 0.0]
    none = np.zeros((0, 3))
    A, A_dot = law_avoidance(p, v, none, [], [], all_pairs(n), (0.1, 0.0))
    ref = reference_avoidance(p, v, none, [], [], all_pairs(n), (0.1, 0.0))
    assert np.abs(ref[1][0]).max() > 1e-4
    assert_close(A_dot, ref[1])
    assert_close(A, ref[0])
    p[1, 0] = R_OUT  # exactly on the edge: inactive
    A, A_dot = law_avoidance(p, v, none, [], [], all_pairs(n), (0.1, 0.0))
    assert not A.any() and not A_dot.any()


def test_coincident_and_far_apart():
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    v = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    none = np.zeros((0, 3))
    for clamp in ((0.1, 0.0), (0.0, 0.0), (0.05, 1.0)):
        A, A_dot = law_avoidance(p, v, none, [], [], all_pairs(3), clamp)
        ref_A, ref_A_dot = reference_avoidance(p, v, none, [], [], all_pairs(3), clamp)
        np.testing.assert_array_equal(A, ref_A)  # B(floor) times a zero vector
        assert np.all(np.isfinite(A_dot))
        assert_close(A_dot, ref_A_dot)
    A, A_dot = law_avoidance(p[[0, 2]], v[[0, 2]], none, [], [], all_pairs(2), (0.1, 0.0))
    assert not A.any() and not A_dot.any()


def test_obstacles_only_and_nothing_in_reach():
    far = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    vf = np.ones((2, 3))
    c1 = np.array([[0.0, 2.0, 0.0]])
    A, A_dot = law_avoidance(far, vf, c1, [1.5], [2.5], all_pairs(2), (0.1, 0.0))
    ref_A, ref_A_dot = reference_avoidance(far, vf, c1, [1.5], [2.5], all_pairs(2), (0.1, 0.0))
    assert np.abs(ref_A[0]).max() > 0.0 and not ref_A[1].any()
    assert_close(A, ref_A)
    assert_close(A_dot, ref_A_dot)
    A, A_dot = law_avoidance(far, vf, np.zeros((0, 3)), [], [], all_pairs(2), (0.1, 0.0))
    np.testing.assert_array_equal(A, 0.0)
    np.testing.assert_array_equal(A_dot, 0.0)


# --- through the outer loop -----------------------------------------------------------------------------
@pytest.mark.parametrize("n", [6, 40])
def test_outer_loop_avoidance_output_is_the_all_pairs_sum_in_a_generated_run(n):
    """In a grid_scenario run the outer loop's ``avoidance`` output is the all-pairs sum of its inputs."""
    from quadfleet.cosim.builder import build_system
    from quadfleet.cosim.master import Master
    from quadfleet.scenarios.generator import grid_scenario

    sc = grid_scenario(n, duration=2.0, placement="paths")  # obstacles at t = 0.5, 1, 1.5 s: near at once
    system = build_system(sc)
    master = Master(system)
    master.initialize(0.0)
    outer = system.components["outer"]
    P = outer.params
    W = all_pairs(n) if P["repulsion_pairs"] == "all" else P["adjacency"]
    obstacle_steps = vehicle_steps = 0
    for _ in range(8):
        master.run(20)
        p, v = outer.inputs["position"], outer.inputs["velocity"]
        obstacles = (P["obstacle_centers"], P["obstacle_inner_radius"], P["obstacle_outer_radius"])
        d = distances(p)[np.triu_indices(n, 1)]
        vehicle_steps += np.any(d < P["repulsion_outer_radius"])
        obstacle_steps += np.any(np.linalg.norm(p[:, None] - obstacles[0][None], axis=-1) < obstacles[2])
        ref = reference_outer(p, v, *obstacles, W, P)
        assert_close(outer.outputs["avoidance"], ref)
    master.terminate()
    assert obstacle_steps > 0 and (vehicle_steps > 0 or n < 10)  # N = 6 starts with no pair in the band


def reference_outer(p, v, centers, inner, outer, W, P) -> np.ndarray:
    """The outer loop's A (its own weights and radii) by the all-pairs sums."""
    n = len(p)
    A = np.zeros((n, 3))
    f1, f2 = np.asarray(P["obstacle_weight"]), np.asarray(P["repulsion_weight"])
    clamp = (P["barrier_clamp"], 1.0 if P["barrier_extension"] == "tangent" else 0.0)
    for k in range(len(centers)):
        A += f1 * reference_sum((p - centers[k])[:, None], v[:, None], np.ones((n, 1)), inner[k], outer[k], clamp)[0]
    rel = p[:, None, :] - p[None, :, :]
    r, R = P["repulsion_inner_radius"], P["repulsion_outer_radius"]
    return A + f2 * reference_sum(rel, v[:, None] - v[None, :], W, r, R, clamp)[0]


def test_a_small_aftntsc_run_does_not_import_scipy():
    """Start-up: scipy.sparse, .spatial and .special (~0.25 s of imports) only where needed (large fleets,
    the settling-time bound, tools); numba itself loads ``scipy`` and its BLAS bindings (scipy.linalg)."""
    import subprocess
    import sys

    code = (
        "import sys, tempfile, os; from quadfleet.cosim.runner import run_scenario; "
        "HEAVY = [['scipy', m] for m in ('sparse', 'spatial', 'special')]; "
        "from quadfleet.scenarios.loader import load_scenario; d = tempfile.mkdtemp(); "
        "sc = load_scenario('paper-sim1', ['duration=0.01']); "
        "run_scenario(sc, os.path.join(d, 'a.mcap'), handle_signals=False); "
        "print(sorted(m for m in sys.modules if m.split('.')[:2] in HEAVY)[:3])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"

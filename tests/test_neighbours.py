"""Sparse (neighbour-search) APF, contact check and consensus products against their dense references."""

from __future__ import annotations

import numpy as np
import pytest

from quadfleet.components import avoidance, formation, neighbours

WEIGHT = np.array([0.001, 0.0015, 0.0015])
R_IN, R_OUT = 1.5, 3.0


def cloud(n: int, seed: int, per_m3: float = 1 / 8.0) -> tuple[np.ndarray, np.ndarray]:
    """n random positions at a density that puts several pairs in the band and some in the clamp region."""
    rng = np.random.default_rng(seed)
    side = (n / per_m3) ** (1.0 / 3.0)
    return rng.uniform(0.0, side, (n, 3)), rng.normal(size=(n, 3))


def all_pairs(n: int) -> np.ndarray:
    return np.ones((n, n)) - np.eye(n)


def assert_close(got: np.ndarray, ref: np.ndarray) -> None:
    """Equal to 1e-12 relative to the largest entry (the sums differ only in their order)."""
    scale = max(1.0, float(np.abs(ref).max()))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * scale)


def pair_distances(p: np.ndarray) -> np.ndarray:
    a, b = np.triu_indices(len(p), 1)
    return np.sqrt(np.sum((p[a] - p[b]) ** 2, axis=1))


@pytest.mark.parametrize("n", [2, 6, 16, 17, 60, 400])
@pytest.mark.parametrize("clamp", [0.1, 0.0])
def test_equals_dense_all_pairs(n, clamp):
    """Both pair sources (upper triangle for n <= 16, k-d tree above) give the dense sums."""
    for seed in range(3):
        p, v = cloud(n, seed)
        ref = avoidance.vehicle_apf(p, v, all_pairs(n), R_IN, R_OUT, WEIGHT, clamp)
        got = neighbours.vehicle_apf_sparse(p, v, R_IN, R_OUT, WEIGHT, clamp)
        assert_close(got[0], ref[0])
        assert_close(got[1], ref[1])
    if n >= 60:  # the configurations really exercise the band and the clamp region (floor 1.65 m)
        d = pair_distances(p)
        assert np.sum(d < R_OUT) > n and np.sum(d < R_IN + 0.1 * (R_OUT - R_IN)) > n // 10


@pytest.mark.parametrize("n", [6, 60])
def test_equals_dense_with_weights(n):
    """pair_mask: asymmetric weights w_ji (and a 0/1 adjacency) as the dense pair_weights matrix."""
    rng = np.random.default_rng(7)
    p, v = cloud(n, 3, per_m3=1 / 4.0)
    W = (rng.random((n, n)) < 0.5) * rng.random((n, n))
    np.fill_diagonal(W, 0.0)
    adj = (W + W.T > 0.6).astype(float)
    np.fill_diagonal(adj, 0.0)
    for mask in (W, adj):
        ref = avoidance.vehicle_apf(p, v, mask, R_IN, R_OUT, WEIGHT, 0.1)
        got = neighbours.vehicle_apf_sparse(p, v, R_IN, R_OUT, WEIGHT, 0.1, pair_mask=mask)
        assert_close(got[0], ref[0])
        assert_close(got[1], ref[1])
        assert np.abs(ref[0]).max() > 0.0


@pytest.mark.parametrize("n", [2, 30])
def test_pair_just_inside_the_outer_radius_is_found(n):
    """At d = R - ulp, B-hat ~ 0 but B-hat' != 0: A_dot is not 0 and the tree must not lose the pair."""
    p = np.zeros((n, 3))
    p[:, 0] = 10.0 * np.arange(n)  # every other pair far apart
    p[1] = [np.nextafter(R_OUT, 0.0), 0.0, 0.0]
    v = np.zeros((n, 3))
    v[1] = [-1.0, 0.5, 0.0]
    ref = avoidance.vehicle_apf(p, v, all_pairs(n), R_IN, R_OUT, WEIGHT, 0.1)
    got = neighbours.vehicle_apf_sparse(p, v, R_IN, R_OUT, WEIGHT, 0.1)
    assert np.abs(ref[1][0]).max() > 1e-4
    assert_close(got[1], ref[1])
    p[1, 0] = R_OUT  # exactly on the edge: inactive in both
    assert not np.any(neighbours.vehicle_apf_sparse(p, v, R_IN, R_OUT, WEIGHT, 0.1)[1])


def test_coincident_and_far_apart():
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    v = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    for clamp in (0.1, 0.0):
        ref = avoidance.vehicle_apf(p, v, all_pairs(3), R_IN, R_OUT, WEIGHT, clamp)
        got = neighbours.vehicle_apf_sparse(p, v, R_IN, R_OUT, WEIGHT, clamp)
        np.testing.assert_array_equal(got[0], ref[0])
        assert np.all(np.isfinite(got[1]))
        assert_close(got[1], ref[1])
    A, A_dot = neighbours.vehicle_apf_sparse(p[[0, 2]], v[[0, 2]], R_IN, R_OUT, WEIGHT, 0.1)
    assert not A.any() and not A_dot.any()


def test_a_dot_is_the_time_derivative():
    """Central difference of A along p + t v (pairs inside the band, outside the clamp) gives A_dot."""
    p = np.array([[0.0, 0.0, 0.0], [2.2, 0.3, -0.2], [0.4, 2.4, 0.5], [9.0, 9.0, 9.0]])
    v = np.array([[0.3, -0.2, 0.1], [-0.5, 0.1, 0.2], [0.2, -0.4, -0.3], [0.0, 0.0, 1.0]])
    eps = 1e-6
    plus = neighbours.vehicle_apf_sparse(p + eps * v, v, R_IN, R_OUT, WEIGHT, 0.1)[0]
    minus = neighbours.vehicle_apf_sparse(p - eps * v, v, R_IN, R_OUT, WEIGHT, 0.1)[0]
    A_dot = neighbours.vehicle_apf_sparse(p, v, R_IN, R_OUT, WEIGHT, 0.1)[1]
    assert np.abs(A_dot[:3]).min() > 0.0
    np.testing.assert_allclose((plus - minus) / (2 * eps), A_dot, rtol=1e-6, atol=1e-10)


def test_avoidance_sparse_equals_dense_obstacles_plus_repulsion():
    n = 120
    p, v = cloud(n, 11)
    rng = np.random.default_rng(5)
    centers = p[rng.choice(n, 4, replace=False)] + 1.8
    inner, outer = np.full(4, 1.5), np.array([2.5, 2.5, 3.0, 2.0])
    ref_o = avoidance.obstacle_apf(p, v, centers, inner, outer, WEIGHT, 0.1)
    ref_v = avoidance.vehicle_apf(p, v, all_pairs(n), R_IN, R_OUT, WEIGHT, 0.1)
    A, A_dot = neighbours.avoidance_sparse(p, v, centers, inner, outer, WEIGHT, R_IN, R_OUT, WEIGHT, 0.1)
    assert np.abs(ref_o[0]).max() > 0.0
    assert_close(A, ref_o[0] + ref_v[0])
    assert_close(A_dot, ref_o[1] + ref_v[1])
    # obstacles only (repulsion out of reach), repulsion only (no obstacles), nothing at all
    far = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    vf = np.ones((2, 3))
    c1 = np.array([[0.0, 2.0, 0.0]])
    A, A_dot = neighbours.avoidance_sparse(far, vf, c1, inner[:1], outer[:1], WEIGHT, R_IN, R_OUT, WEIGHT, 0.1)
    ref = avoidance.obstacle_apf(far, vf, c1, inner[:1], outer[:1], WEIGHT, 0.1)
    np.testing.assert_array_equal(A, ref[0])
    np.testing.assert_array_equal(A_dot, ref[1])
    none = neighbours.avoidance_sparse(
        far, vf, np.zeros((0, 3)), np.zeros(0), np.zeros(0), WEIGHT, R_IN, R_OUT, WEIGHT, 0.1
    )
    assert none == (None, None)


def test_close_pairs_tree_and_brute_force_agree():
    p, _ = cloud(200, 2)
    a, b = neighbours.close_pairs(p, R_OUT)
    found = set(zip(a.tolist(), b.tolist()))
    ia, ib = np.triu_indices(200, 1)
    d = pair_distances(p)
    assert {(i, j) for i, j, x in zip(ia, ib, d) if x < R_OUT} <= found
    assert all(x <= R_OUT * (1 + 1e-6) for x in d[[k for k, pair in enumerate(zip(ia, ib)) if pair in found]])
    assert all(i < j for i, j in found) and len(found) == len(a)


def test_closest_pair():
    p, _ = cloud(300, 4, per_m3=1 / 30.0)
    d = pair_distances(p)
    ia, ib = np.triu_indices(300, 1)
    k = int(np.argmin(d))
    i, j, dist = neighbours.closest_pair(p, 2.0 * d[k])
    assert (i, j) == (ia[k], ib[k]) and dist == pytest.approx(d[k], rel=1e-15)
    assert neighbours.closest_pair(p, d[k]) is None  # strictly closer than the radius only
    assert neighbours.closest_pair(p[:1], 1.0) is None


def test_sparse_consensus_matrix_and_local_errors():
    rng = np.random.default_rng(3)
    n = 50
    adj = np.zeros((n, n))
    idx = np.arange(n - 1)
    adj[idx, idx + 1] = adj[idx + 1, idx] = rng.uniform(0.5, 2.0, n - 1)
    adj[0, 9] = adj[9, 0] = 1.0
    pin = np.zeros(n)
    pin[[0, 25]] = [1.0, 0.5]
    H = neighbours.consensus_matrix_sparse(adj, pin)
    np.testing.assert_array_equal(H.toarray(), formation.consensus_matrix(adj, pin))
    assert H.nnz == n + 2 * n  # diagonal plus both directions of the n - 1 + 1 edges
    p, v, D = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    p0, v0 = rng.normal(size=3), rng.normal(size=3)
    ref = formation.local_errors(p, v, adj, pin, D, p0, v0)
    got = neighbours.local_errors_sparse(H, p, v, D, p0, v0)
    assert_close(got[0], ref[0])
    assert_close(got[1], ref[1])


@pytest.mark.parametrize("n", [1, 5, 16, 150])
def test_neighbour_lists(n):
    """CSR lists: every pair within the radius in both rows, ascending, no self-pairs, nothing far away."""
    p, _ = cloud(n, 8)
    indptr, indices = neighbours.neighbour_lists(p, R_OUT)
    assert indptr.shape == (n + 1,) and indptr[0] == 0 and indptr[-1] == len(indices)
    d = np.sqrt(np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1))
    for j in range(n):
        row = indices[indptr[j] : indptr[j + 1]]
        assert np.all(np.diff(row) > 0) and j not in row
        want = np.flatnonzero((d[j] < R_OUT) & (np.arange(n) != j))
        assert set(want) <= set(row.tolist())
        assert np.all(d[j, row] <= R_OUT * (1 + 1e-6))


def test_verlet_lists_stay_a_superset_and_rebuild_rarely():
    """Along a random walk the cached lists always hold every pair within the radius (ascending rows)."""
    rng = np.random.default_rng(12)
    p, _ = cloud(80, 9)
    vl = neighbours.VerletLists(R_OUT, 0.5)
    calls = 0
    for _ in range(300):
        p = p + rng.normal(scale=0.01, size=p.shape)  # ~1.7 cm per step and row
        indptr, indices = vl.lists(p)
        calls += 1
        d = np.sqrt(np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1))
        for j in range(len(p)):
            row = indices[indptr[j] : indptr[j + 1]]
            assert np.all(np.diff(row) > 0)
            assert set(np.flatnonzero((d[j] < R_OUT) & (np.arange(len(p)) != j))) <= set(row.tolist())
    assert 1 < vl.rebuilds < calls // 5
    # a jump beyond half the skin forces a rebuild, and a new fleet size too
    before = vl.rebuilds
    p[0] += 0.3
    vl.lists(p)
    assert vl.rebuilds == before + 1
    vl.lists(p[:10])
    assert vl.rebuilds == before + 2
    with pytest.raises(ValueError):
        neighbours.VerletLists(R_OUT, 0.0)


@pytest.mark.parametrize("n", [6, 40])
def test_outer_loop_avoidance_equals_the_dense_reference_in_a_generated_run(n):
    """In a grid_scenario run the outer loop's A output is the all-pairs APF of its inputs (1e-12).

    Guards whichever avoidance path the outer loop takes for this N (dense gate, sparse search, numba).
    """
    from quadfleet.cosim.builder import build_system
    from quadfleet.cosim.master import Master
    from quadfleet.scenarios.generator import grid_scenario

    sc = grid_scenario(n, duration=2.0, placement="paths")  # obstacles at t = 0.5, 1, 1.5 s: near at once
    system = build_system(sc)
    master = Master(system)
    master.initialize(0.0)
    outer = system.components["outer"]
    P = outer.params
    W = all_pairs(n)
    obstacle_steps = vehicle_steps = 0
    for _ in range(10):
        master.run(20)
        p, v = outer.inputs["position"], outer.inputs["velocity"]
        ref_o = avoidance.obstacle_apf(
            p, v, P["obstacle_centers"], P["obstacle_inner_radius"], P["obstacle_outer_radius"],
            P["obstacle_weight"], P["barrier_clamp"],
        )  # fmt: skip
        ref_v = avoidance.vehicle_apf(
            p, v, W, P["repulsion_inner_radius"], P["repulsion_outer_radius"], P["repulsion_weight"], P["barrier_clamp"]
        )
        assert_close(outer.outputs["avoidance"], ref_o[0] + ref_v[0])
        obstacle_steps += np.count_nonzero(ref_o[0]) > 0
        vehicle_steps += np.count_nonzero(ref_v[0]) > 0
    master.terminate()
    assert obstacle_steps > 0 and (vehicle_steps > 0 or n < 10)  # N = 6 starts with no pair in the band


def test_csr_arrays_of_a_dense_matrix_are_scipys():
    """The numpy conversion of a dense H gives scipy's sorted CSR arrays exactly (entries, order, dtypes)."""
    import scipy.sparse

    rng = np.random.default_rng(11)
    for n in (1, 6, 17):
        H = rng.normal(size=(n, n)) * (rng.uniform(size=(n, n)) < 0.4)
        ref = scipy.sparse.csr_array(H)
        ref.sort_indices()
        for got in (neighbours.csr_arrays(H), neighbours.csr_arrays(scipy.sparse.csr_array(H))):
            for a, b in zip(got, (ref.indptr, ref.indices, ref.data)):
                assert np.array_equal(a, b)
            assert [a.dtype for a in got] == [np.int64, np.int64, np.float64]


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

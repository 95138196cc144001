"""The outer loops' switch to the neighbour-search forms at scale (issue 6, docs/scaling.md).

From ``outer_common.SPARSE_MIN_AGENTS`` followers ``OuterSetup`` keeps ``H`` in CSR and takes the avoidance
from a neighbour search, and the compiled AFTNTSC kernel loops over CSR ``H`` and Verlet neighbour lists.
The references are the dense forms of the same code (the threshold raised above N, monkeypatched) and,
for the kernel, the former all-pairs loops (a CSR ``H`` holding every entry, zeros included, and lists of
every i: the same arithmetic as ``for i in range(N)``). The compiled forms must agree bit for bit, the
numpy forms to 1e-12 of the largest entry (the sparse sums add the same terms in another order).
"""

from __future__ import annotations

import numpy as np
import pytest

from quadfleet.components import jit, neighbours, outer_common
from quadfleet.components.ccfc import OuterCcfc
from quadfleet.components.formation import consensus_matrix
from quadfleet.components.ftc import OuterFtc
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.components.outer_common import NEIGHBOUR_SKIN, SPARSE_MIN_AGENTS

N = 40
H_STEP = 0.001
CLASSES = [OuterAftntsc, OuterCcfc, OuterFtc]
KERNEL_OUTPUTS = ("U", "rho", "y", "y_dot", "n", "sigma", "f_bar", "avoidance", "switch")


@pytest.fixture
def kernel_path(monkeypatch):
    """The numba kernels for the components built in the test."""
    pytest.importorskip("numba")
    monkeypatch.setenv("QUADFLEET_NUMBA", "1")
    jit.reset()
    yield jit.kernels()
    jit.reset()


def dense_forms(monkeypatch) -> None:
    """Components built from now on in this test use the dense forms at any N (the reference)."""
    monkeypatch.setattr(outer_common, "SPARSE_MIN_AGENTS", 10**9)


def assert_close(got: np.ndarray, ref: np.ndarray, what: str = "") -> None:
    """Equal to 1e-12 relative to the largest entry (the sums differ only in their order)."""
    scale = max(1.0, float(np.abs(ref).max(initial=0.0)))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * scale, err_msg=what)


def fleet_params(rng: np.random.Generator, n: int = N, **extra) -> dict:
    """A connected graph (ring plus chords, non-integer symmetric weights), 3 pins, 4 obstacles."""
    ring = np.roll(np.eye(n), 1, axis=1)
    mask = (ring + ring.T) > 0
    chords = np.triu(rng.random((n, n)) < 2.0 / n, 2)
    mask |= chords | chords.T
    W = rng.uniform(0.5, 2.0, (n, n))
    A = np.where(mask, (W + W.T) / 2.0, 0.0)
    np.fill_diagonal(A, 0.0)
    pin = np.zeros(n)
    pin[[0, n // 3, 2 * n // 3]] = [1.0, 0.7, 1.3]
    return {
        "n_agents": n,
        "adjacency": A,
        "pinning": pin,
        "offsets": rng.normal(scale=3.0, size=(n, 3)),
        "mass": rng.uniform(0.8, 1.2, n),
        "obstacle_centers": rng.uniform(0.0, 6.0, (4, 3)),
        "obstacle_inner_radius": np.full(4, 0.8),
        "obstacle_outer_radius": np.full(4, 2.0),
        **extra,
    }


def fleet_state(rng: np.random.Generator, n: int = N) -> dict[str, np.ndarray]:
    """A dense cloud (1 follower per 8 m^3): many pairs in the repulsion band, some in its clamp region."""
    side = (8.0 * n) ** (1.0 / 3.0)
    q = rng.normal(size=(n, 4)) * 0.05 + [0.0, 0.0, 0.0, 1.0]
    q /= np.sqrt((q * q).sum(1))[:, None]
    lead = rng.normal(size=(3, 3))
    return {
        "position": rng.uniform(0.0, side, (n, 3)),
        "velocity": rng.normal(size=(n, 3)),
        "quaternion": q,
        "leader_position": lead[0],
        "leader_velocity": lead[1],
        "leader_acceleration": lead[2],
    }


def walk(rng: np.random.Generator, x: dict[str, np.ndarray], scale: float = 0.02) -> dict[str, np.ndarray]:
    """The next step's inputs: positions moved by ~``scale`` m, everything else perturbed a little."""
    y = {k: v + rng.normal(scale=0.01, size=v.shape) for k, v in x.items()}
    y["position"] = x["position"] + rng.normal(scale=scale, size=x["position"].shape)
    y["quaternion"] = x["quaternion"]
    return y


def started(cls, params: dict, x: dict[str, np.ndarray]):
    c = cls("outer", params)
    for name, value in x.items():
        c.set_input(name, value)
    c.enter_initialization_mode(0.0)
    c.exit_initialization_mode()
    return c


def outputs(c) -> dict[str, np.ndarray]:
    return {k: np.array(v) for k, v in c.outputs.items()}


def pair_distances(p: np.ndarray) -> np.ndarray:
    a, b = np.triu_indices(len(p), 1)
    return np.sqrt(np.sum((p[a] - p[b]) ** 2, axis=1))


# --- the switch itself --------------------------------------------------------------------------------------
def test_threshold_and_forms():
    """Dense below SPARSE_MIN_AGENTS, CSR and no (N, K + N) gate from it; H holds the dense entries exactly."""
    rng = np.random.default_rng(1)
    below = OuterCcfc("x", fleet_params(rng, SPARSE_MIN_AGENTS - 1))._setup
    assert not below.sparse and isinstance(below.H, np.ndarray) and below._gate is not None
    params = fleet_params(rng, SPARSE_MIN_AGENTS)
    at = OuterCcfc("x", params)._setup
    assert at.sparse and at._gate is None and at.H.has_sorted_indices
    dense = consensus_matrix(params["adjacency"], params["pinning"])
    np.testing.assert_array_equal(at.H.toarray(), dense)
    assert at.H.nnz == np.count_nonzero(dense) < dense.size // 4


# --- OuterSetup: the sparse forms against the dense forms -----------------------------------------------------
@pytest.mark.parametrize(("pairs", "clamp"), [("all", 0.1), ("all", 0.0), ("neighbours", 0.1)])
def test_outer_setup_equals_the_dense_forms(monkeypatch, pairs, clamp):
    """local_errors (H xi) and avoidance_or_none at N = 40: sparse vs dense, to 1e-12; None where both are 0."""
    rng = np.random.default_rng(2)
    params = fleet_params(rng, repulsion_pairs=pairs, barrier_clamp=clamp)
    sparse = OuterCcfc("x", params)._setup
    dense_forms(monkeypatch)
    dense = OuterCcfc("x", params)._setup
    assert sparse.sparse and not dense.sparse
    vehicles = obstacles = 0
    for _ in range(20):
        x = fleet_state(rng)
        for got, ref in zip(sparse.local_errors(x, None), dense.local_errors(x, None), strict=True):
            assert_close(got, ref, "local errors")
        got, ref = sparse.avoidance_or_none(x["position"], x["velocity"]), dense.avoidance(x["position"], x["velocity"])
        assert got[0] is not None
        assert_close(got[0], ref[0], "A")
        assert_close(got[1], ref[1], "A_dot")
        d = pair_distances(x["position"])
        vehicles += np.count_nonzero(d < params.get("repulsion_outer_radius", 3.0))
        obstacles += np.count_nonzero(np.sum((x["position"][:, None] - params["obstacle_centers"]) ** 2, -1) < 4.0)
    assert vehicles > 20 * N and obstacles > 20  # the band (and the clamp region) really is exercised
    far = 50.0 * np.arange(N)[:, None] * np.ones(3) + 100.0  # nobody near anybody: exactly nothing
    assert sparse.avoidance_or_none(far, np.ones((N, 3))) == (None, None)
    assert dense.avoidance_or_none(far, np.ones((N, 3))) == (None, None)


def test_active_graph_is_csr_with_the_dense_entries(monkeypatch):
    """apply_links ("drop"): the active H (an isolated follower's row empty) equals the dense one bit for bit."""
    rng = np.random.default_rng(3)
    params = fleet_params(rng)
    sparse = OuterCcfc("x", params)._setup
    dense_forms(monkeypatch)
    dense = OuterCcfc("x", params)._setup
    nominal = sparse.H
    la = np.ones((N, N))
    la[rng.random((N, N)) < 0.1] = 0.0
    iso = 5  # every link into follower 5 down (not pinned): isolated
    la[iso] = 0.0
    lb = np.ones(N)
    lb[N // 3] = 0.0
    for s in (sparse, dense):
        assert not s.apply_links(la, lb)
    np.testing.assert_array_equal(sparse.H.toarray(), dense.H)
    np.testing.assert_array_equal(sparse.d_bar, dense.d_bar)
    np.testing.assert_array_equal(sparse.isolated, dense.isolated)
    assert sparse.isolated[iso] and sparse.H.indptr[iso + 1] == sparse.H.indptr[iso]
    x = fleet_state(rng)
    e_s, e_d = sparse.local_errors(x, None), dense.local_errors(x, None)
    assert not e_s[0][iso].any() and not e_s[1][iso].any()
    assert_close(e_s[0], e_d[0])
    assert_close(e_s[1], e_d[1])
    assert sparse.apply_links(np.ones((N, N)), np.ones(N)) and sparse.H is nominal


# --- the components, numpy path -------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("mode", ["drop", "hold"])
def test_components_equal_the_dense_forms_through_an_outage(numpy_path, monkeypatch, cls, mode):
    """Each outer loop at N = 40, sparse vs dense, stepped on the same inputs: every output to 1e-12.

    Links cut on steps 4-9 (edges, a leader link, every link of one follower): "drop" runs on the active
    CSR graph, "hold" on the fixed CSR graph with the held messages (the (N, N, 6) held copies).
    """
    rng = np.random.default_rng(4)
    params = fleet_params(rng, on_link_failure=mode)
    x = fleet_state(rng)
    sparse = started(cls, params, x)
    dense_forms(monkeypatch)
    dense = started(cls, params, x)
    assert sparse._setup.sparse and not dense._setup.sparse
    cut = np.ones((N, N))
    cut[rng.random((N, N)) < 0.1] = 0.0
    cut[7] = 0.0
    lead_cut = np.ones(N)
    lead_cut[0] = 0.0
    for k in range(12):
        x = walk(rng, x)
        outage = 4 <= k < 10
        x["link_active"] = cut if outage else np.ones((N, N))
        x["leader_link_active"] = lead_cut if outage else np.ones(N)
        for c in (sparse, dense):
            for name, value in x.items():
                c.set_input(name, value)
            c.do_step(k * H_STEP, H_STEP)
        if outage and mode == "hold":
            assert sparse._hold.stale
        got, ref = outputs(sparse), outputs(dense)
        for name in ref:
            if ref[name].dtype.kind == "f":
                assert_close(got[name], ref[name], f"step {k}: {name}")
            else:
                np.testing.assert_array_equal(got[name], ref[name], err_msg=f"step {k}: {name}")
        if outage and mode == "drop":
            assert got["branch"][7] == outer_common.BRANCH_NO_LINK


@pytest.mark.parametrize("path", ["numpy", "numba"])
def test_snapshot_restore_at_scale(request, path):
    """Sparse OuterAftntsc (N = 40): snapshot, step, restore, step again -> identical outputs (Verlet cache too)."""
    request.getfixturevalue("numpy_path" if path == "numpy" else "kernel_path")
    rng = np.random.default_rng(5)
    x = fleet_state(rng)
    c = started(OuterAftntsc, fleet_params(rng), x)
    assert c._setup.sparse and (c._kernels is not None) == (path == "numba")
    xs = [x]
    for _ in range(25):
        xs.append(walk(rng, xs[-1], scale=0.05))
    for k in range(5):
        c.set_input("position", xs[k]["position"])
        c.set_input("velocity", xs[k]["velocity"])
        c.do_step(k * H_STEP, H_STEP)
    snap = c.get_state()

    def run() -> list[dict[str, np.ndarray]]:
        res = []
        for k in range(5, 26):
            for name, value in xs[k].items():
                c.set_input(name, value)
            c.do_step(k * H_STEP, H_STEP)
            res.append(outputs(c))
        return res

    first = run()
    c.set_state(snap)  # the Verlet lists now belong to the later positions: a valid superset or a rebuild
    again = run()
    for a, b in zip(first, again, strict=True):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)


# --- the compiled kernel ---------------------------------------------------------------------------------------
def kernel_args(c, H_ptr, H_idx, H_val, nb_ptr, nb_idx) -> tuple[tuple, dict[str, np.ndarray]]:
    """The arguments OuterAftntsc._step_compiled passes, with the given graph and lists; fresh output buffers."""
    s, inp = c._setup, c.inputs
    n = s.n
    out = {k: np.zeros((n, 3)) for k in KERNEL_OUTPUTS if k not in ("n", "sigma")}
    out["n"], out["sigma"] = np.zeros(n), np.zeros(n)
    args = (
        inp["position"], inp["velocity"], inp["leader_position"], inp["leader_velocity"], inp["leader_acceleration"],
        H_ptr, H_idx, H_val, s.offsets, s.obstacle_centers, s.obstacle_inner, s.obstacle_outer, s.pair_weights,
        nb_ptr, nb_idx, c._known, c._k_pin, c._k_m_over_d, s.obstacle_weight, s.repulsion_weight, c._k_eval,
        np.array(c.y), np.array(c.n_gain), np.array(c.sigma), np.array(c.f_bar),
        out["U"], out["rho"], out["y"], out["y_dot"], out["n"], out["sigma"], out["f_bar"], out["avoidance"],
        out["switch"],
    )  # fmt: skip
    return args, out


def all_entries(n: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR (indptr, indices) of every (j, i), i = 0..n-1: the loops ``for i in range(n)`` of the dense kernel."""
    return n * np.arange(n + 1, dtype=np.int64), np.tile(np.arange(n, dtype=np.int64), n)


@pytest.mark.parametrize("pairs", ["all", "neighbours"])
def test_kernel_with_csr_and_verlet_lists_equals_the_dense_kernel(kernel_path, pairs):
    """outer_evaluate at N = 40 with CSR H and neighbour / Verlet lists == the all-entries loops, bit for bit."""
    kernels = kernel_path
    rng = np.random.default_rng(6)
    x = fleet_state(rng)
    params = fleet_params(rng, repulsion_pairs=pairs, y_initial="on_manifold")
    c = started(OuterAftntsc, params, x)
    s = c._setup
    Hd = consensus_matrix(params["adjacency"], params["pinning"])
    ptr_all, idx_all = all_entries(N)
    dense_graph = (ptr_all, idx_all, Hd.ravel().copy(), ptr_all, idx_all)
    H_csr = (s.H.indptr.astype(np.int64), s.H.indices.astype(np.int64), s.H.data)
    verlet = neighbours.VerletLists(s.repulsion_outer, NEIGHBOUR_SKIN)
    compared = rebuilt = 0
    for _ in range(30):
        x = walk(rng, x, scale=0.05)
        for name, value in x.items():
            c.set_input(name, value)
        ref_args, ref = kernel_args(c, *dense_graph)
        kernels.outer_evaluate(*ref_args)
        fresh = neighbours.neighbour_lists(x["position"], s.repulsion_outer)
        before = verlet.rebuilds
        for graph in (H_csr + fresh, H_csr + verlet.lists(x["position"]), c._kernel_graph()):
            args, got = kernel_args(c, *graph)
            kernels.outer_evaluate(*args)
            for name in KERNEL_OUTPUTS:
                np.testing.assert_array_equal(got[name], ref[name], err_msg=name)
            compared += 1
        rebuilt += verlet.rebuilds > before
        assert len(fresh[1]) < N * N // 4  # the lists really are sparse
    assert np.abs(ref["avoidance"]).max() > 0.0 and 1 < rebuilt < 30
    assert compared == 90


@pytest.mark.parametrize("path", ["numba", "numpy"])
def test_generated_run_bit_identical_on_the_kernels_and_close_on_numpy(monkeypatch, path):
    """grid_scenario(40), 0.4 s with the avoidance active: every final output, sparse vs dense forms.

    Numba kernels: bit for bit (the Verlet lists rebuilt along the way). numpy: to 1e-12 of the largest entry.
    """
    from quadfleet.cosim.builder import build_system
    from quadfleet.cosim.master import Master
    from quadfleet.scenarios.generator import grid_scenario

    if path == "numba":
        pytest.importorskip("numba")
    monkeypatch.setenv("QUADFLEET_NUMBA", "1" if path == "numba" else "0")

    def run(threshold: int) -> tuple[dict[str, np.ndarray], object]:
        monkeypatch.setattr(outer_common, "SPARSE_MIN_AGENTS", threshold)
        jit.reset()
        system = build_system(grid_scenario(N, duration=0.4, placement="paths"))
        master = Master(system)
        master.initialize(0.0)
        outer = system.components["outer"]
        active = 0
        for _ in range(20):
            master.run(20)
            active += bool(np.any(outer.outputs["avoidance"]))
        res = {f"{n}.{k}": np.array(v) for n, comp in system.components.items() for k, v in comp.outputs.items()}
        master.terminate()
        assert active >= 15  # the avoidance is on at (nearly) every sample
        return res, outer

    try:
        got, outer = run(SPARSE_MIN_AGENTS)
        ref, _ = run(10**9)
    finally:
        jit.reset()
    assert outer._setup.sparse and (outer._kernels is not None) == (path == "numba")
    if path == "numba":
        assert outer._k_lists.rebuilds > 1
    for name in ref:
        if path == "numba" or ref[name].dtype.kind != "f":
            np.testing.assert_array_equal(got[name], ref[name], err_msg=name)
        else:
            assert_close(got[name], ref[name], name)

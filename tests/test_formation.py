"""The formation graph, its messages and the local formation errors (components/formation.py, eq. 6-7).

The errors are checked against the neighbour sums written out in the test,
``e_pj = sum_i a_ji (xi_j - xi_i) + b_j xi_j`` with ``xi_j = p_j - p0 - D_j`` and
``e_vj = sum_i a_ji (v_j - v_i) + b_j (v_j - v0)``, for the fixed graph, for the active graph of
``drop`` and for the held messages of ``hold``.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers.laws import arr, element

from quadfleet.components import formation as fm

N = 7


def random_graph(seed: int, symmetric: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A weighted adjacency (a_ji at row j, column i, a ring plus random chords) and pinning gains."""
    rng = np.random.default_rng(seed)
    A = np.zeros((N, N))
    for j in range(N):
        A[j, (j + 1) % N] = rng.uniform(0.5, 2.0)
    A[rng.random((N, N)) < 0.25] = 1.5
    np.fill_diagonal(A, 0.0)
    if symmetric:
        A = np.maximum(A, A.T)
    b = np.zeros(N)
    b[[0, 4]] = [1.0, 0.5]
    return A, b


def random_fleet(seed: int):
    """p, v (N, 3) and the leader's p0, v0, a0 (3,)."""
    rng = np.random.default_rng(seed)
    p, v = rng.normal(size=(N, 3)) * 3, rng.normal(size=(N, 3))
    return p, v, rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)


def neighbour_sums(A, b, p, v, D, p0, v0) -> tuple[np.ndarray, np.ndarray]:
    """e_p, e_v of eq. (6)-(7) as neighbour sums over the weights ``A`` (p, v may be what each link carries:
    ``p[j, i]`` is then the position follower j has of follower i)."""
    p_of = (lambda j, i: p[j, i]) if p.ndim == 3 else (lambda j, i: p[i])
    v_of = (lambda j, i: v[j, i]) if v.ndim == 3 else (lambda j, i: v[i])
    own_p = np.array([p[j, j] for j in range(N)]) if p.ndim == 3 else p
    own_v = np.array([v[j, j] for j in range(N)]) if v.ndim == 3 else v
    e_p, e_v = np.zeros((N, 3)), np.zeros((N, 3))
    for j in range(N):
        xi_j = own_p[j] - p0[j] - D[j]
        e_p[j] = b[j] * xi_j
        e_v[j] = b[j] * (own_v[j] - v0[j])
        for i in range(N):
            if A[j, i] != 0.0:
                xi_i = p_of(j, i) - p0[j] - D[i]
                e_p[j] += A[j, i] * (xi_j - xi_i)
                e_v[j] += A[j, i] * (own_v[j] - v_of(j, i))
    return e_p, e_v


class Link:
    """A graph with its message memory, stepped like the outer loops step it."""

    def __init__(self, A, b, hold: bool):
        self.g = fm.graph_of(A, b, hold)
        self.m = fm.new_messages(N, len(self.g.rows))

    def start(self, p, v, p0, v0, a0) -> None:
        fm.start_messages(self.g, self.m, p, v, p0, v0, a0)

    def receive(self, up, leader_up, p, v, p0, v0, a0) -> None:
        fm.receive(self.g, self.m, up, leader_up, p, v, p0, v0, a0)

    def errors(self, p, v, D) -> tuple[np.ndarray, np.ndarray]:
        e_p, e_v = np.full((N, 3), np.nan), np.full((N, 3), np.nan)
        fm.local_errors(self.g, self.m, p, v, D, e_p, e_v)
        return e_p, e_v


def all_up() -> tuple[np.ndarray, np.ndarray]:
    return np.ones((N, N)), np.ones(N)


def test_graph_of_lists_the_edges_row_major():
    A, b = random_graph(1, symmetric=False)
    g = fm.graph_of(A, b, False)
    pairs = [(j, i) for j in range(N) for i in range(N) if A[j, i] != 0.0]
    assert list(zip(g.rows.tolist(), g.cols.tolist())) == pairs
    np.testing.assert_array_equal(g.weights, [A[j, i] for j, i in pairs])
    np.testing.assert_array_equal(g.pinning, b)
    assert g.rows.dtype == np.int64 and g.cols.dtype == np.int64


@pytest.mark.parametrize("symmetric", [True, False])
@pytest.mark.parametrize("hold", [True, False])
def test_local_errors_are_the_neighbour_sums(symmetric, hold):
    A, b = random_graph(2, symmetric)
    p, v, p0, v0, a0 = random_fleet(3)
    D = np.random.default_rng(4).normal(size=(N, 3))
    link = Link(A, b, hold)
    link.start(p, v, p0, v0, a0)
    link.receive(*all_up(), p, v, p0, v0, a0)
    e_p, e_v = link.errors(p, v, D)
    want_p, want_v = neighbour_sums(A, b, p, v, D, np.tile(p0, (N, 1)), np.tile(v0, (N, 1)))
    np.testing.assert_allclose(e_p, want_p, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(e_v, want_v, rtol=1e-13, atol=1e-13)
    # the matrix form e_p = (H (x) I3) xi with H = L + diag(b)
    H = np.diag(A.sum(axis=1) + b) - A
    np.testing.assert_allclose(e_p, H @ (p - p0 - D), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(link.m.degree, A.sum(axis=1) + b)
    np.testing.assert_array_equal(link.m.weights, link.g.weights)


def test_local_errors_vanish_on_the_formation():
    A, b = random_graph(5)
    _, _, p0, v0, a0 = random_fleet(6)
    D = np.random.default_rng(7).normal(size=(N, 3))
    p, v = p0 + D, np.tile(v0, (N, 1))
    link = Link(A, b, False)
    link.receive(*all_up(), p, v, p0, v0, a0)
    e_p, e_v = link.errors(p, v, D)
    np.testing.assert_allclose(e_p, 0.0, atol=1e-13)
    np.testing.assert_allclose(e_v, 0.0, atol=1e-13)


def test_drop_zeroes_the_weights_of_failed_links():
    A, b = random_graph(8)
    p, v, p0, v0, a0 = random_fleet(9)
    D = np.zeros((N, 3))
    rng = np.random.default_rng(10)
    up = (rng.random((N, N)) < 0.6).astype(float)
    leader_up = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])  # follower 1 loses the leader
    link = Link(A, b, hold=False)
    link.start(p, v, p0, v0, a0)
    link.receive(up, leader_up, p, v, p0, v0, a0)
    active = A * up
    b_t = b * leader_up
    np.testing.assert_array_equal(link.m.weights, [active[j, i] for j, i in zip(link.g.rows, link.g.cols)])
    np.testing.assert_array_equal(link.m.pinning, b_t)
    np.testing.assert_allclose(link.m.degree, active.sum(axis=1) + b_t, rtol=1e-15)
    e_p, e_v = link.errors(p, v, D)
    want_p, want_v = neighbour_sums(active, b_t, p, v, D, np.tile(p0, (N, 1)), np.tile(v0, (N, 1)))
    np.testing.assert_allclose(e_p, want_p, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(e_v, want_v, rtol=1e-13, atol=1e-13)
    # the links come back: the fixed graph again
    link.receive(*all_up(), p, v, p0, v0, a0)
    np.testing.assert_array_equal(link.m.weights, link.g.weights)
    np.testing.assert_array_equal(link.m.degree, A.sum(axis=1) + b)


def test_drop_of_every_link_leaves_a_follower_hearing_nobody():
    A, b = random_graph(11)
    p, v, p0, v0, a0 = random_fleet(12)
    up = np.ones((N, N))
    up[2, :] = 0.0  # follower 3 hears no neighbour (and is not pinned)
    link = Link(A, b, hold=False)
    link.receive(up, np.ones(N), p, v, p0, v0, a0)
    assert link.m.degree[2] == 0.0 and np.all(np.delete(link.m.degree, 2) > 0.0)
    e_p, e_v = link.errors(p, v, np.zeros((N, 3)))
    np.testing.assert_array_equal(e_p[2], 0.0)
    np.testing.assert_array_equal(e_v[2], 0.0)


def test_hold_keeps_the_message_of_the_last_step_the_link_was_up():
    """Over a few steps with links failing and recovering, each edge carries the sender's values of the
    last step its link was up (t0's for a link down since t0), the leader links likewise; the weights are
    those of the fixed graph throughout."""
    A, b = random_graph(13)
    rng = np.random.default_rng(14)
    p, v, p0, v0, a0 = random_fleet(15)
    D = rng.normal(size=(N, 3))
    link = Link(A, b, hold=True)
    link.start(p, v, p0, v0, a0)
    held_p = np.broadcast_to(p, (N, N, 3)).copy()  # held_p[j, i]: what j has of i
    held_v = np.broadcast_to(v, (N, N, 3)).copy()
    held_leader = [np.tile(x, (N, 1)) for x in (p0, v0, a0)]
    never = np.zeros((N, N), dtype=bool)
    never[3, :] = True  # follower 4 has heard nobody since t0
    for step in range(5):
        p, v, p0, v0, a0 = random_fleet(100 + step)
        up = (rng.random((N, N)) < 0.5).astype(float)
        up[never] = 0.0
        leader_up = (rng.random(N) < 0.5).astype(float)
        link.receive(up, leader_up, p, v, p0, v0, a0)
        for j in range(N):
            for i in range(N):
                if up[j, i]:
                    held_p[j, i], held_v[j, i] = p[i], v[i]
            if leader_up[j]:
                for held, now in zip(held_leader, (p0, v0, a0)):
                    held[j] = now
            held_p[j, j], held_v[j, j] = p[j], v[j]  # a follower's own state is always current
        edges = list(zip(link.g.rows, link.g.cols))
        np.testing.assert_array_equal(link.m.position, [held_p[j, i] for j, i in edges])
        np.testing.assert_array_equal(link.m.velocity, [held_v[j, i] for j, i in edges])
        for got, held in zip((link.m.leader_position, link.m.leader_velocity, link.m.leader_acceleration),
                             held_leader):  # fmt: skip
            np.testing.assert_array_equal(got, held)
        np.testing.assert_array_equal(link.m.weights, link.g.weights)
        np.testing.assert_array_equal(link.m.pinning, b)
        np.testing.assert_array_equal(link.m.degree, A.sum(axis=1) + b)
        e_p, e_v = link.errors(p, v, D)
        want_p, want_v = neighbour_sums(A, b, held_p, held_v, D, held_leader[0], held_leader[1])
        np.testing.assert_allclose(e_p, want_p, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(e_v, want_v, rtol=1e-13, atol=1e-12)
    t0_p, _, _, _, _ = random_fleet(15)
    for q, (j, i) in enumerate(zip(link.g.rows, link.g.cols)):
        if j == 3:
            np.testing.assert_array_equal(link.m.position[q], t0_p[i])


def test_leader_feedforward_is_the_pinned_leader_acceleration():
    A, b = random_graph(16)
    p, v, p0, v0, a0 = random_fleet(17)
    link = Link(A, b, hold=False)
    leader_up = np.ones(N)
    leader_up[4] = 0.0
    link.receive(np.ones((N, N)), leader_up, p, v, p0, v0, a0)
    for j in range(N):
        want = b[j] * leader_up[j] * a0
        np.testing.assert_allclose(arr(fm.leader_feedforward(link.m, element(j))), want, rtol=1e-15)


def test_unreachable_followers():
    chain = np.zeros((5, 5))
    for j in range(4):
        chain[j, j + 1] = chain[j + 1, j] = 1.0
    assert fm.unreachable_followers(chain, np.array([0.0, 0.0, 1.0, 0.0, 0.0])) == []
    assert fm.unreachable_followers(chain, np.array([1.0, 0.0, 0.0, 0.0, 0.0])) == []
    assert fm.unreachable_followers(chain, np.zeros(5)) == [0, 1, 2, 3, 4]
    split = chain.copy()
    split[1, 2] = split[2, 1] = 0.0  # {1, 2} and {3, 4, 5}
    assert fm.unreachable_followers(split, np.array([1.0, 0.0, 0.0, 0.0, 0.0])) == [2, 3, 4]
    assert fm.unreachable_followers(split, np.array([0.0, 0.0, 0.0, 0.0, 0.3])) == [0, 1]
    assert fm.unreachable_followers(split, np.array([0.0, 1.0, 0.0, 1.0, 0.0])) == []
    lone = np.zeros((3, 3))
    lone[0, 1] = lone[1, 0] = 2.0
    assert fm.unreachable_followers(lone, np.array([1.0, 0.0, 0.0])) == [2]

"""Tests of the link-failure process (components/links.py): Markov statistics, schedule, seeding, state.

Every test runs in both modes of the laws (``QUADFLEET_NUMBA=0`` for the numpy path).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadfleet.components.links import (
    LinkNetwork,
    edge_chains,
    markov_update,
    scripted,
    transition_probability,
)
from quadfleet.errors import ScenarioError


def complete(n: int) -> np.ndarray:
    return np.ones((n, n)) - np.eye(n)


def ring(n: int) -> np.ndarray:
    A = np.zeros((n, n))
    for i in range(n):
        A[i, (i + 1) % n] = A[(i + 1) % n, i] = 1.0
    return A


def make(t0: float = 0.0, **params) -> LinkNetwork:
    net = LinkNetwork("links", params)
    net.enter_initialization_mode(t0)
    net.exit_initialization_mode()
    return net


def run(net: LinkNetwork, steps: int, h: float, t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(link_active, leader_link_active) after each step: (steps, N, N), (steps, N)."""
    n = net.params["n_agents"]
    links = np.empty((steps, n, n))
    leader = np.empty((steps, n))
    for k in range(steps):
        net.do_step(t0 + k * h, h)
        links[k] = net.outputs["link_active"]
        leader[k] = net.outputs["leader_link_active"]
    return links, leader


def sojourns(series: np.ndarray, value: bool) -> np.ndarray:
    """Lengths (in steps) of the completed runs of ``value`` in a bool series (first and last run dropped)."""
    x = series.astype(np.int8)
    change = np.flatnonzero(np.diff(x)) + 1
    bounds = np.concatenate([[0], change, [len(x)]])
    lengths = np.diff(bounds)[1:-1]
    starts = bounds[1:-2]
    return lengths[x[starts] == int(value)]


# --- the laws, called with floats ------------------------------------------------------------------------
def test_transition_probability_and_update_by_hand():
    assert float(transition_probability(0.0, 0.01)) == 0.0
    assert float(transition_probability(2.0, 0.01)) == pytest.approx(1.0 - math.exp(-0.02), rel=1e-15)
    # up: fails iff u < p_f = 0.1; down: recovers iff u < p_r = 0.2
    cases = [(True, 0.05, False), (True, 0.1, True), (True, 0.5, True), (False, 0.05, True), (False, 0.2, False)]
    for up, u, want in cases:
        assert bool(markov_update(up, u, 0.1, 0.2)) is want, (up, u)
    # rates 0: p_f = 0 never fails (u >= 0 always), p_r = 0 never recovers (u < 0 never)
    assert bool(markov_update(True, 0.0, 0.0, 0.0)) and not bool(markov_update(False, 0.0, 0.0, 0.0))


def test_schedule_row_boundaries_by_hand():
    eps = 1e-9
    assert float(scripted(0.1, 0.2, 0.1)) == 1.0  # [t_start, t_end): the start is covered
    assert float(scripted(0.1, 0.2, 0.1 - 0.5 * eps)) == 1.0  # within 1e-9 of the start: reached
    assert float(scripted(0.1, 0.2, 0.1 - 2 * eps)) == 0.0
    assert float(scripted(0.1, 0.2, 0.2)) == 0.0  # the end is not
    assert float(scripted(0.1, 0.2, 0.2 - 0.5 * eps)) == 0.0  # within 1e-9 of the end: reached
    assert float(scripted(0.1, 0.2, 0.2 - 2 * eps)) == 1.0
    assert float(scripted(0.3, 0.3, 0.3)) == 0.0  # an empty interval covers nothing


def test_edge_chains_layout():
    A = ring(4)
    pairs = edge_chains(A, symmetric=True)
    np.testing.assert_array_equal(pairs, [[0, 1], [0, 3], [1, 2], [2, 3]])  # upper triangle, row-major
    directed = edge_chains(A, symmetric=False)
    np.testing.assert_array_equal(directed, np.argwhere(A != 0.0))  # every entry, row-major
    assert len(directed) == 8


# --- statistics -----------------------------------------------------------------------------------------
LAMBDA_F, LAMBDA_R, H, STEPS = 1.0, 3.0, 0.01, 40_000


@pytest.fixture(scope="module")
def long_run():
    """45 independent edges (complete graph of 10) and 10 leader links over 400 s at h = 10 ms."""
    n = 10
    net = make(
        n_agents=n,
        adjacency=complete(n),
        pinning=np.ones(n),
        failure_rate=LAMBDA_F,
        repair_rate=LAMBDA_R,
        leader_failure_rate=0.5,
        leader_repair_rate=0.5,
        seed=12345,
    )
    links, leader = run(net, STEPS, H)
    iu = np.triu_indices(n, 1)
    return links[:, iu[0], iu[1]] > 0.5, leader > 0.5, links


def test_long_horizon_failure_fraction(long_run):
    edges, leader, _ = long_run
    # stationary down fraction lambda_f / (lambda_f + lambda_r) = 0.25 (+ O(h): p_f/(p_f+p_r) = 0.2519);
    # 45 chains x 400 s: the standard error of the mean is ~0.002
    down = 1.0 - edges.mean()
    assert down == pytest.approx(LAMBDA_F / (LAMBDA_F + LAMBDA_R), abs=0.01)
    pf, pr = transition_probability(LAMBDA_F, H), transition_probability(LAMBDA_R, H)
    assert down == pytest.approx(pf / (pf + pr), abs=0.008)
    # leader links: 0.5 / (0.5 + 0.5); 10 chains x 400 s, standard error ~0.008
    assert 1.0 - leader.mean() == pytest.approx(0.5, abs=0.04)


def test_mean_up_and_down_durations(long_run):
    edges, _, _ = long_run
    ups = np.concatenate([sojourns(edges[:, c], True) for c in range(edges.shape[1])])
    downs = np.concatenate([sojourns(edges[:, c], False) for c in range(edges.shape[1])])
    assert len(ups) > 5000 and len(downs) > 5000
    # a sojourn lasts ceil(E / h) steps, E ~ Exp(lambda): mean h / (1 - exp(-lambda h)) = 1/lambda + h/2 + ...
    for d, lam, n in ((ups, LAMBDA_F, len(ups)), (downs, LAMBDA_R, len(downs))):
        mean = d.mean() * H
        expected = H / transition_probability(lam, H)
        assert mean == pytest.approx(expected, rel=4.0 / math.sqrt(n))  # 4 standard errors (cv of Exp = 1)
        # memoryless: P(sojourn > n h) = exp(-lambda n h) exactly; check at n h = 1/lambda
        n_steps = int(round(1.0 / (lam * H)))
        assert np.mean(d > n_steps) == pytest.approx(math.exp(-lam * n_steps * H), abs=0.02)
        assert d.min() >= 1


def test_symmetric_edges_fail_as_a_whole_and_off_graph_is_one(long_run):
    _, _, links = long_run
    np.testing.assert_array_equal(links, np.transpose(links, (0, 2, 1)))
    n = links.shape[1]
    assert np.all(links[:, np.arange(n), np.arange(n)] == 1.0)  # off the graph (the diagonal): always 1
    net = make(adjacency=ring(6), failure_rate=5.0, repair_rate=5.0)
    ring_links, _ = run(net, 500, 0.01)
    off = ring(6) == 0.0
    assert np.all(ring_links[:, off] == 1.0)
    assert set(np.unique(ring_links)) <= {0.0, 1.0}


def test_directed_links_fail_independently():
    net = make(adjacency=ring(6), failure_rate=2.0, repair_rate=2.0, symmetric=False, seed=3)
    links, _ = run(net, 4000, 0.01)
    a, b = links[:, 0, 1], links[:, 1, 0]
    differ = np.mean(a != b)
    # independent chains with pi_down = 1/2: P(a != b) = 1/2
    assert differ == pytest.approx(0.5, abs=0.1)


def test_directed_adjacency_accepted_when_not_symmetric():
    A = np.zeros((3, 3))
    A[0, 1] = A[1, 2] = A[2, 0] = 1.0
    net = make(n_agents=3, adjacency=A, pinning=[1.0, 0.0, 0.0], symmetric=False, failure_rate=50.0, seed=2)
    links, _ = run(net, 200, 0.01)
    assert np.all(links[:, A == 0.0] == 1.0) and 0.0 < links[:, 0, 1].mean() < 1.0


# --- schedule ---------------------------------------------------------------------------------------
def test_scripted_schedule_exact():
    h = 0.001
    schedule = [
        [0.1, 0.25, 1, 2],  # edge 1-2 down for k in [100, 250)
        [0.2, 0.3, 4, 0],  # leader link of follower 4 down for k in [200, 300)
        [0.0, 0.05, 3, 4],  # edge 3-4 down from t0 to k = 50
        [0.1995, 0.2005, 6, 1],  # between grid points: down only at k = 200
    ]
    net = make(schedule=schedule)  # rates 0: only the schedule acts
    np.testing.assert_array_equal(net.outputs["link_active"][[2, 3], [3, 2]], [0.0, 0.0])  # at t0
    expected_down_total = 0
    for k in range(1, 400):
        net.do_step((k - 1) * h, h)  # outputs now at t_k = k h
        L, b = net.outputs["link_active"], net.outputs["leader_link_active"]
        want = np.ones((6, 6))
        if 100 <= k < 250:
            want[0, 1] = want[1, 0] = 0.0
        if k < 50:
            want[2, 3] = want[3, 2] = 0.0
        if k == 200:
            want[5, 0] = want[0, 5] = 0.0
        want_b = np.ones(6)
        if 200 <= k < 300:
            want_b[3] = 0.0
        np.testing.assert_array_equal(L, want, err_msg=f"k = {k}")
        np.testing.assert_array_equal(b, want_b, err_msg=f"k = {k}")
        expected_down_total += int((want == 0).sum() + (want_b == 0).sum())
    assert expected_down_total == 2 * 150 + 2 * 49 + 2 * 1 + 100


def test_schedule_directed_entry_only_and_combines_with_markov():
    net = make(schedule=[[0.0, 1.0, 2, 3]], symmetric=False)
    assert net.outputs["link_active"][1, 2] == 0.0 and net.outputs["link_active"][2, 1] == 1.0
    # with random failures too, a scripted-down link stays down whatever its chain does
    net = make(schedule=[[0.0, 1.0, 2, 3]], failure_rate=5.0, repair_rate=5.0, seed=9)
    links, _ = run(net, 999, 0.001)
    assert np.all(links[:, 1, 2] == 0.0)
    assert 0.0 < links[:, 0, 1].mean() < 1.0


@pytest.mark.parametrize(
    "params, field, value, message",
    [
        ({"schedule": [[0.0, 1.0, 1, 3]]}, "schedule[1]", [0.0, 1.0, 1.0, 3.0], "not an edge"),
        ({"schedule": [[0.0, 1.0, 1, 2], [0.0, 1.0, 2, 0]]}, "schedule[2]", [0.0, 1.0, 2.0, 0.0], "no leader link"),
        ({"schedule": [[1.0, 0.5, 1, 2]]}, "schedule[1]", [1.0, 0.5, 1.0, 2.0], "t_end"),
        ({"schedule": [[0.0, 1.0, 7, 1]]}, "schedule[1]", [0.0, 1.0, 7.0, 1.0], "i runs from 1 to 6"),
        ({"schedule": [[0.0, 1.0, 1.5, 2]]}, "schedule[1]", [0.0, 1.0, 1.5, 2.0], "whole follower numbers"),
        ({"schedule": [0.0, 1.0, 1, 2]}, "schedule", [0.0, 1.0, 1.0, 2.0], "rows"),
        ({"adjacency": np.eye(6)}, "adjacency", np.eye(6).tolist(), "diagonal"),
        ({"adjacency": 0.5 * ring(6)}, "adjacency", (0.5 * ring(6)).tolist(), "0 or 1"),
        ({"adjacency": ring(5)}, "adjacency", ring(5).tolist(), "6x6"),
        ({"pinning": [1.0, 0.0]}, "pinning", [1.0, 0.0], r"\(6,\)"),
        ({"failure_rate": -1.0}, "failure_rate", -1.0, ">= 0"),
        ({"leader_repair_rate": "fast"}, "leader_repair_rate", "fast", "number"),
        ({"seed": -1}, "seed", -1, ">= 0"),
        ({"seed": 1.5}, "seed", 1.5, "integer"),
        ({"symmetric": 1}, "symmetric", 1, "true or false"),
    ],
)
def test_bad_parameters_name_the_field_and_value(params, field, value, message):
    with pytest.raises(ScenarioError, match=message) as info:
        LinkNetwork("links", params)
    assert info.value.field == f"links.{field}"
    assert info.value.value == value


def test_a_directed_adjacency_must_be_declared():
    A = np.zeros((3, 3))
    A[0, 1] = A[1, 2] = A[2, 0] = 1.0
    with pytest.raises(ScenarioError, match="symmetric") as info:
        LinkNetwork("links", {"n_agents": 3, "adjacency": A, "pinning": [1.0, 0.0, 0.0]})
    assert info.value.field == "links.adjacency" and info.value.value == A.tolist()


def test_empty_schedule_forms():
    for empty in ([], np.zeros((0, 4))):
        net = make(schedule=empty)
        assert net.params["schedule"].shape == (0, 4)


# --- reproducibility and state --------------------------------------------------------------------
def test_deterministic_with_the_seed_and_independent_of_the_other_rates():
    kw = dict(failure_rate=2.0, repair_rate=2.0, leader_failure_rate=1.0, leader_repair_rate=1.0)
    a, la = run(make(seed=7, **kw), 2000, 0.005)
    b, lb = run(make(seed=7, **kw), 2000, 0.005)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(la, lb)
    c, _ = run(make(seed=8, **kw), 2000, 0.005)
    assert not np.array_equal(a, c)
    # the edge chains use the same draws whatever the leader rates are (one uniform per chain per step)
    d, _ = run(make(seed=7, **{**kw, "leader_failure_rate": 0.0}), 2000, 0.005)
    np.testing.assert_array_equal(a, d)


def test_snapshot_restore_continues_the_same_stream():
    kw = dict(failure_rate=3.0, repair_rate=3.0, leader_failure_rate=2.0, seed=5, schedule=[[0.4, 0.6, 2, 3]])
    net = make(**kw)
    h = 0.001
    run(net, 500, h)
    snap = net.get_state()
    first, first_b = run(net, 300, h, t0=0.5)
    states = net.chain_states()
    net.set_state(snap)
    assert net.time == pytest.approx(0.5)
    again, again_b = run(net, 300, h, t0=0.5)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first_b, again_b)
    for x, y in zip(states, net.chain_states()):
        np.testing.assert_array_equal(x, y)
    other = make(**kw)  # a fresh instance restored from the snapshot
    other.set_state(snap)
    elsewhere, elsewhere_b = run(other, 300, h, t0=0.5)
    np.testing.assert_array_equal(first, elsewhere)
    np.testing.assert_array_equal(first_b, elsewhere_b)
    # the snapshot is a copy: stepping after it does not change it
    net.set_state(snap)
    np.testing.assert_array_equal(run(net, 300, h, t0=0.5)[0], first)


def test_one_uniform_per_chain_per_step_from_the_seeded_stream():
    """Chain c at step k moves on the k-th array of PCG64(seed).random(E + L): edges first, then leaders."""
    kw = dict(failure_rate=4.0, repair_rate=6.0, leader_failure_rate=3.0, leader_repair_rate=5.0, seed=77)
    net = make(**kw)
    h = 0.01
    pf, pr = float(transition_probability(4.0, h)), float(transition_probability(6.0, h))
    lpf, lpr = float(transition_probability(3.0, h)), float(transition_probability(5.0, h))
    stream = np.random.Generator(np.random.PCG64(77))
    pairs = edge_chains(ring(6), symmetric=True)
    pinned = [0, 3]
    up = np.ones(len(pairs), dtype=bool)
    lead = np.ones(len(pinned), dtype=bool)
    switches = 0
    for k in range(500):
        net.do_step(k * h, h)
        u = stream.random(len(pairs) + len(pinned))
        new_up = np.where(up, u[: len(pairs)] >= pf, u[: len(pairs)] < pr)
        new_lead = np.where(lead, u[len(pairs) :] >= lpf, u[len(pairs) :] < lpr)
        switches += int(np.sum(new_up != up) + np.sum(new_lead != lead))
        up, lead = new_up, new_lead
        np.testing.assert_array_equal(net.outputs["link_active"][pairs[:, 0], pairs[:, 1]], up)
        np.testing.assert_array_equal(net.outputs["link_active"][pairs[:, 1], pairs[:, 0]], up)
        np.testing.assert_array_equal(net.outputs["leader_link_active"][pinned], lead)
    assert switches > 100  # the chains do move (about 0.05 switches per chain and step)


def test_reinitialisation_restarts_the_sequence():
    net = make(failure_rate=3.0, repair_rate=3.0, seed=11)
    a, _ = run(net, 500, 0.002)
    net.enter_initialization_mode(0.0)
    net.exit_initialization_mode()
    b, _ = run(net, 500, 0.002)
    np.testing.assert_array_equal(a, b)


def test_timing_class():
    assert LinkNetwork.FEEDTHROUGH is False and LinkNetwork.OUTPUTS_AT == "end"
    net = make()
    assert net.variable("link_active").shape == (6, 6) and net.variable("leader_link_active").unit == "1"

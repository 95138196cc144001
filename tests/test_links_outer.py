"""Link failures in the outer loops (docs/faults.md, "drop the neighbour").

The outer loop fed ``link_active`` / ``leader_link_active`` must compute, at every step, exactly the law
of a component built with the reduced graph (same state, same inputs); with every link up it must be the
fixed-graph law bit for bit; a follower hearing nobody hovers (U = m g e3 - m a_av, branch 3).
"""

from __future__ import annotations

import hashlib
import json
import timeit

import numpy as np
import pytest
from click.testing import CliRunner

from quadfleet.cli.main import main
from quadfleet.components import jit
from quadfleet.components.ccfc import OuterCcfc
from quadfleet.components.ftc import OuterFtc
from quadfleet.components.links import LinkNetwork
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.components.outer_common import ring_adjacency
from quadfleet.runlog import foxglove
from quadfleet.runlog.reader import read_log


@pytest.fixture(scope="module", autouse=True)
def _numpy_reference_path(numpy_reference):
    """Bit-for-bit comparisons: the native side on the FMUs' numpy path (conftest ``numpy_reference``)."""


H = 0.01
N = 6
RING = ring_adjacency(N)
PIN = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])
CLASSES = [OuterAftntsc, OuterCcfc, OuterFtc]
LINK_INPUTS = ("link_active", "leader_link_active")
MASS = 1.0  # the outer loops' default mass (kg)
G = 9.8  # the outer loops' default gravity (m/s^2)


def feed(rng: np.random.Generator, *comps) -> None:
    """The same random plant and leader state into every component (positions spread over ~±4 m)."""
    p = rng.normal(scale=4.0, size=(N, 3))
    v = rng.normal(size=(N, 3))
    q = rng.normal(size=(N, 4)) * 0.05 + [0.0, 0.0, 0.0, 1.0]
    q /= np.sqrt((q * q).sum(1))[:, None]
    lead = rng.normal(size=(3, 3))
    for c in comps:
        c.set_input("position", p)
        c.set_input("velocity", v)
        c.set_input("quaternion", q)
        c.set_input("leader_position", lead[0])
        c.set_input("leader_velocity", lead[1])
        c.set_input("leader_acceleration", lead[2])


def started(cls, params: dict, rng: np.random.Generator | None = None):
    c = cls("outer", params)
    if rng is not None:
        feed(rng, c)
    c.enter_initialization_mode(0.0)
    c.exit_initialization_mode()
    return c


def copy_state(src, dst) -> None:
    """dst gets src's internal state, inputs and outputs, except the link inputs (dst keeps its own)."""
    snap = src.get_state()
    for name in LINK_INPUTS:
        snap["inputs"].pop(name)
    dst.set_state(snap)


def outputs(c) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in c.outputs.items()}


def assert_outputs_equal(a: dict, b: dict, where: str) -> None:
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{where}: output {k}")


# --- the scripted cut of edge 1-2 on [0.2, 0.4): the law with the edge removed ------------------------
@pytest.mark.parametrize("actuation", ["force", "thrust"])
@pytest.mark.parametrize("cls", CLASSES)
def test_scripted_cut_equals_the_reduced_graph_law(cls, actuation):
    rng = np.random.default_rng(7)
    reduced_A = RING.copy()
    reduced_A[0, 1] = reduced_A[1, 0] = 0.0
    par = {"actuation": actuation}
    net = LinkNetwork("links", {"n_agents": N, "schedule": [[0.2, 0.4, 1, 2]]})
    net.enter_initialization_mode(0.0)
    net.exit_initialization_mode()
    live = started(cls, par, np.random.default_rng(1))
    full = started(cls, par, np.random.default_rng(1))  # the fixed ring, link inputs unconnected
    cut = started(cls, {**par, "adjacency": reduced_A}, np.random.default_rng(1))
    down_steps = 0
    for k in range(50):
        t = k * H
        feed(rng, live)
        live.set_input("link_active", net.outputs["link_active"])
        live.set_input("leader_link_active", net.outputs["leader_link_active"])
        is_down = 0.2 - 1e-9 <= t < 0.4 - 1e-9
        assert (net.outputs["link_active"][0, 1] == 0.0) == is_down
        ref = cut if is_down else full
        copy_state(live, ref)
        live.do_step(t, H)
        ref.do_step(t, H)
        assert_outputs_equal(live.outputs, ref.outputs, f"t = {t:.2f}")
        net.do_step(t, H)
        down_steps += is_down
    assert down_steps == 20


@pytest.mark.parametrize("cls", CLASSES)
def test_lost_leader_link_equals_the_unpinned_law(cls):
    """Follower 4 loses the leader: the law with b_4 = 0 (still reachable through follower 1)."""
    pin = PIN.copy()
    pin[3] = 0.0
    live = started(cls, {}, np.random.default_rng(3))
    ref = started(cls, {"pinning": pin}, np.random.default_rng(3))
    lead = np.ones(N)
    lead[3] = 0.0
    live.set_input("leader_link_active", lead)
    rng = np.random.default_rng(4)
    for k in range(5):
        feed(rng, live)
        copy_state(live, ref)
        live.do_step(k * H, H)
        ref.do_step(k * H, H)
        assert_outputs_equal(live.outputs, ref.outputs, f"step {k}")


@pytest.mark.parametrize("cls", CLASSES)
def test_all_links_up_through_the_active_path_is_bit_identical(cls):
    """An off-graph 0 sends the step through the active-graph code: same H, same d_bar, same bits."""
    live = started(cls, {}, np.random.default_rng(5))
    ref = started(cls, {}, np.random.default_rng(5))
    la = np.ones((N, N))
    la[0, 3] = 0.0  # (1, 4) is not an edge of the ring
    live.set_input("link_active", la)
    rng = np.random.default_rng(6)
    for k in range(5):
        feed(rng, live)
        copy_state(live, ref)
        live.do_step(k * H, H)
        ref.do_step(k * H, H)
        assert not live._setup.links_nominal
        assert_outputs_equal(live.outputs, ref.outputs, f"step {k}")


def test_links_back_up_restore_the_fixed_graph_constants():
    c = started(OuterAftntsc, {}, np.random.default_rng(8))
    s = c._setup
    H0, d0, known0 = s.H, s.d_bar, c._known
    la = np.ones((N, N))
    la[0, 1] = la[1, 0] = 0.0
    c.set_input("link_active", la)
    c.do_step(0.0, H)
    assert s.H is not H0 and s.d_bar[0] == 2.0 and s.d_bar[1] == 1.0  # pinned 1: b + a_16; 2: a_23
    np.testing.assert_array_equal(c._known[:, 2], s.d_bar * G)
    c.set_input("link_active", np.ones((N, N)))
    c.do_step(H, H)
    assert s.H is H0 and s.d_bar is d0 and c._known is known0 and s.links_nominal


@pytest.mark.parametrize("cls", CLASSES)
def test_initialisation_with_a_link_down_and_again_on_the_same_instance(cls):
    """Outputs at t0 with edge 1-2 down are the reduced-graph law's, also after a re-initialisation."""
    reduced_A = RING.copy()
    reduced_A[0, 1] = reduced_A[1, 0] = 0.0
    la = np.ones((N, N))
    la[0, 1] = la[1, 0] = 0.0
    c = cls("outer", {})
    feed(np.random.default_rng(20), c)
    c.set_input("link_active", la)
    ref = started(cls, {"adjacency": reduced_A}, np.random.default_rng(20))
    for _ in range(2):
        c.enter_initialization_mode(0.0)
        c.exit_initialization_mode()
        assert_outputs_equal(c.outputs, ref.outputs, "t0")
        c.do_step(0.0, H)  # leaves the active graph cached for the second initialisation


# --- a follower that hears nobody ------------------------------------------------------------------------
def isolate_follower_2(c) -> None:
    la = np.ones((N, N))
    la[1, [0, 2]] = la[[0, 2], 1] = 0.0  # edges 1-2 and 2-3 down; follower 2 is unpinned
    c.set_input("link_active", la)


@pytest.mark.parametrize("cls", [OuterCcfc, OuterFtc])
def test_isolated_follower_hovers_with_avoidance(cls):
    c = started(cls, {}, np.random.default_rng(9))
    rng = np.random.default_rng(10)
    isolate_follower_2(c)
    for k in range(3):
        feed(rng, c)
        c.inputs["position"][1] = c.inputs["position"][2] + [0.0, 0.0, 2.0]  # inside the repulsion band
        c.do_step(k * H, H)
        a_av = c.outputs["avoidance"][1]
        assert np.any(a_av != 0.0)
        np.testing.assert_allclose(c.outputs["thrust_vector"][1], MASS * (np.array([0, 0, G]) - a_av), rtol=1e-15)
        assert c.outputs["branch"][1] == 3
        assert np.all(c.outputs["branch"][[0, 2, 3, 4, 5]] == 0)
        assert np.all(np.isfinite(c.outputs["thrust_vector"]))


def test_isolated_aftntsc_follower_hovers_and_freezes_its_adaptation():
    c = started(OuterAftntsc, {}, np.random.default_rng(11))
    rng = np.random.default_rng(12)
    feed(rng, c)
    c.do_step(0.0, H)  # one nominal step: non-trivial y, n, sigma, F_bar
    isolate_follower_2(c)
    far = np.array([[0, 0, 0], [40, 0, 0], [0, 40, 0], [0, 0, 40], [40, 40, 0], [0, 40, 40]], dtype=float)
    c.set_input("position", far)  # no avoidance band active: A = A_dot = 0
    before = (c.y[1].copy(), c.n_gain[1], c.sigma[1], c.f_bar[1].copy())
    for k in range(1, 4):
        c.do_step(k * H, H)
        np.testing.assert_array_equal(c.outputs["thrust_vector"][1], [0.0, 0.0, MASS * G])
        assert c.outputs["branch"][1] == 3
        np.testing.assert_array_equal(c.y[1], before[0])
        assert c.n_gain[1] == before[1] and c.sigma[1] == before[2]
        np.testing.assert_array_equal(c.f_bar[1], before[3])
    assert np.all(np.isfinite(c.outputs["thrust_vector"]))
    assert not np.array_equal(c.y[0], before[0])  # the others go on


@pytest.mark.parametrize("cls", CLASSES)
def test_snapshot_restore_with_links_down(cls):
    c = started(cls, {"actuation": "thrust"}, np.random.default_rng(13))
    isolate_follower_2(c)
    c.do_step(0.0, H)
    snap = c.get_state()
    c.set_input("link_active", np.ones((N, N)))  # the restore must bring the link inputs back too
    c.do_step(H, H)
    c.set_state(snap)
    c.do_step(H, H)
    first = outputs(c)
    c.set_state(snap)
    c.do_step(H, H)
    assert_outputs_equal(first, outputs(c), "after restore")
    assert c.outputs["branch"][1] == 3


# --- the optional numba kernels: the numpy path while a link is down -------------------------------------
def test_compiled_path_falls_back_to_numpy_while_a_link_is_down(monkeypatch):
    pytest.importorskip("numba")
    monkeypatch.setenv("QUADFLEET_NUMBA", "1")
    jit.reset()
    try:
        fast = started(OuterAftntsc, {}, np.random.default_rng(14))
        assert fast._kernels is not None
    finally:
        monkeypatch.setenv("QUADFLEET_NUMBA", "0")  # back to the module's numpy reference path
        jit.reset()
    ref = started(OuterAftntsc, {}, np.random.default_rng(14))
    la = np.ones((N, N))
    la[0, 1] = la[1, 0] = 0.0
    fast.set_input("link_active", la)
    ref.set_input("link_active", la)
    rng = np.random.default_rng(15)
    for k in range(3):
        feed(rng, fast)
        copy_state(fast, ref)
        fast.do_step(k * H, H)
        ref.do_step(k * H, H)
        assert_outputs_equal(fast.outputs, ref.outputs, f"step {k}")  # both numpy: identical bits
    fast.set_input("link_active", np.ones((N, N)))
    ref.set_input("link_active", np.ones((N, N)))
    copy_state(fast, ref)
    fast.do_step(3 * H, H)
    ref.do_step(3 * H, H)
    np.testing.assert_allclose(fast.outputs["thrust_vector"], ref.outputs["thrust_vector"], rtol=1e-9, atol=1e-9)


# --- speed -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", CLASSES)
def test_link_check_costs_little_when_every_link_is_up(cls):
    c = started(cls, {}, np.random.default_rng(16))
    s = c._setup
    la, lb = c.inputs["link_active"], c.inputs["leader_link_active"]
    per_call = min(timeit.repeat(lambda: s.apply_links(la, lb), number=2000, repeat=3)) / 2000
    assert per_call < 10e-6


# --- end to end through the CLI ---------------------------------------------------------------------------
def run_cli(*args: str) -> int:
    return CliRunner().invoke(main, list(args), catch_exceptions=False).exit_code


def test_cli_run_with_random_link_failures_is_deterministic_and_logs_the_links(tmp_path):
    digests = []
    for k in range(2):
        out = tmp_path / f"r{k}.mcap"
        code = run_cli(
            "run", "--quiet", "--set", "method=ccfc", "--set", "faults.links.failure_rate=0.5",
            "--set", "duration=2", "-o", str(out),
        )  # fmt: skip
        assert code == 0
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    log = read_log(tmp_path / "r0.mcap", {"/signals/links": ["link_active"], "/signals/outer": ["branch"]})
    la = log.series["/signals/links"]["link_active"]
    assert la.shape == (2001, N, N)  # from t0, like the plant (OUTPUTS_AT = "end")
    assert np.any(la[:, RING > 0] == 0.0)  # some edge went down at 0.5/s over 2 s
    np.testing.assert_array_equal(la[:, RING == 0], 1.0)
    assert np.all(la == np.swapaxes(la, 1, 2))  # symmetric failures
    # the scene draws the active graph: one segment per active edge and active leader link
    from mcap.reader import make_reader

    with open(tmp_path / "r0.mcap", "rb") as f:
        scenes = [m for _s, _c, m in make_reader(f).iter_messages(topics=["/scene"])]
    lb = read_log(tmp_path / "r0.mcap", {"/signals/links": ["leader_link_active"]}).series["/signals/links"]
    for m in scenes:
        k = int(round((m.log_time - foxglove.parse_start_time(foxglove.DEFAULT_START_TIME)) / 1e6))  # ms = step
        (ent,) = [e for e in json.loads(m.data)["entities"] if e["id"] == "links"]
        expected = np.count_nonzero(np.triu(RING * la[k], 1)) + np.count_nonzero(PIN * lb["leader_link_active"][k])
        assert len(ent["lines"][0]["points"]) == 2 * expected


def test_cli_run_aftntsc_with_link_failures_runs(tmp_path):
    """The brief's command (AFTNTSC default): runs to the end or stops on the safety monitor, no crash."""
    out = tmp_path / "a.mcap"
    code = run_cli("run", "--quiet", "--set", "faults.links.failure_rate=0.5", "--set", "duration=2", "-o", str(out))
    assert code in (0, 1)
    log = read_log(out, {"/signals/links": ["link_active", "leader_link_active"]})
    assert "/signals/links" in log.series

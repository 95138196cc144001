"""Link failures under ``on_link_failure = "hold"``: the receiver keeps the last value it got (docs/faults.md).

The expected values are built independently of :class:`LinkHold`: by hand-written neighbour sums on a
small graph, and by a fixed-graph component (every link up) whose inputs are patched with the sender's
state of the last step the link delivered, at the rows of the receivers that lost it.
"""

from __future__ import annotations

import hashlib
import timeit

import numpy as np
import pytest
from click.testing import CliRunner

from quadfleet.cli.main import main
from quadfleet.components import jit
from quadfleet.components.ccfc import OuterCcfc
from quadfleet.components.formation import held_local_errors, local_errors
from quadfleet.components.ftc import OuterFtc
from quadfleet.components.links import LinkNetwork
from quadfleet.components.outer_aftntsc import OuterAftntsc, attraction_apf
from quadfleet.components.outer_common import LinkHold, ring_adjacency
from quadfleet.cosim.builder import build_system, resolved_scenario
from quadfleet.errors import ScenarioError
from quadfleet.runlog.reader import read_log
from quadfleet.scenarios.loader import load_scenario

H = 0.001
N = 6
CLASSES = [OuterAftntsc, OuterCcfc, OuterFtc]
LINK_INPUTS = ("link_active", "leader_link_active")
LEADER_INPUTS = ("leader_position", "leader_velocity", "leader_acceleration")
HOLD = {"on_link_failure": "hold"}
#: formation offsets 20 m apart, far from the default obstacles: no avoidance band is ever active, so a
#: follower's command depends only on its own state and its local errors (and, with attraction, its neighbours)
BASE = np.array([[0, 0, 0], [20, 0, 0], [40, 0, 0], [0, 20, 0], [20, 20, 0], [40, 20, 0]], dtype=float)
#: one step's rounding: the held law is ``H xi + W (fresh - held)``, the patched reference ``H xi'``
RTOL = 1e-12


@pytest.fixture(autouse=True)
def _numpy_path(numpy_path):
    """The numpy reference path (the kernels agree only to rounding; conftest ``numpy_path``)."""


def sample(rng: np.random.Generator) -> dict[str, np.ndarray]:
    q = rng.normal(size=(N, 4)) * 0.05 + [0.0, 0.0, 0.0, 1.0]
    q /= np.sqrt((q * q).sum(1))[:, None]
    lead = rng.normal(size=(3, 3))
    return {
        "position": lead[0] + BASE + rng.normal(scale=0.5, size=(N, 3)),  # near the formation: moderate commands
        "velocity": rng.normal(size=(N, 3)),
        "quaternion": q,
        "leader_position": lead[0],
        "leader_velocity": lead[1],
        "leader_acceleration": lead[2],
    }


def feed(c, x: dict[str, np.ndarray]) -> None:
    for name, value in x.items():
        c.set_input(name, value)


def started(cls, params: dict, x: dict[str, np.ndarray]):
    c = cls("outer", {"offsets": BASE, **params})
    feed(c, x)
    c.enter_initialization_mode(0.0)
    c.exit_initialization_mode()
    return c


def network(schedule: list) -> LinkNetwork:
    net = LinkNetwork("links", {"n_agents": N, "schedule": schedule})
    net.enter_initialization_mode(0.0)
    net.exit_initialization_mode()
    return net


def controller_state(snap: dict) -> dict:
    """A snapshot of the live component for a fixed-graph reference: no link inputs, no hold memory."""
    snap = {**snap, "inputs": dict(snap["inputs"]), "state": dict(snap["state"])}
    for name in LINK_INPUTS:
        snap["inputs"].pop(name)
    snap["state"].pop("_hold", None)
    return snap


def reference_step(ref, snap: dict, x: dict[str, np.ndarray], t: float) -> dict[str, np.ndarray]:
    ref.set_state(controller_state(snap))
    feed(ref, x)
    ref.do_step(t, H)
    return {k: v.copy() for k, v in ref.outputs.items()}


def assert_rows(live: dict, ref: dict, rows: list[int], exact: bool, where: str) -> None:
    for k in live:
        a, b = live[k][rows], ref[k][rows]
        if exact:
            np.testing.assert_array_equal(a, b, err_msg=f"{where}: {k}")
        else:
            np.testing.assert_allclose(a, b, rtol=RTOL, atol=RTOL * max(1.0, np.abs(b).max()), err_msg=f"{where}: {k}")


# --- the pure math, by hand on a small graph ------------------------------------------------------------------
def hand_errors(A, b, D, p, v, P, V, P0, V0):
    """e_pj = sum_i a_ji((p_j - D_j) - (P[j,i] - D_i)) + b_j((p_j - D_j) - P0[j]) and the same for v, by loops."""
    n = len(b)
    e_p, e_v = np.zeros((n, 3)), np.zeros((n, 3))
    for j in range(n):
        for i in range(n):
            e_p[j] += A[j, i] * ((p[j] - D[j]) - (P[j, i] - D[i]))
            e_v[j] += A[j, i] * (v[j] - V[j, i])
        e_p[j] += b[j] * ((p[j] - D[j]) - P0[j])
        e_v[j] += b[j] * (v[j] - V0[j])
    return e_p, e_v


def test_held_local_errors_match_the_neighbour_sums():
    rng = np.random.default_rng(0)
    A = np.array([[0, 1, 1, 0], [1, 0, 1, 0], [1, 1, 0, 1], [0, 0, 1, 0]], dtype=float) * 0.5
    b = np.array([2.0, 0.0, 0.0, 1.0])
    D, p, v, p0, v0 = (
        rng.normal(size=(4, 3)),
        rng.normal(size=(4, 3)),
        rng.normal(size=(4, 3)),
        *rng.normal(size=(2, 3)),
    )
    e_p, e_v = local_errors(p, v, A, b, D, p0, v0)
    # messages held: 1 <- 2, 3 <- 1, 3 <- 4 and the leader link of 4
    held = {(0, 1): rng.normal(size=6), (2, 0): rng.normal(size=6), (2, 3): rng.normal(size=6)}
    lead = rng.normal(size=6)
    P, V = np.broadcast_to(p, (4, 4, 3)).copy(), np.broadcast_to(v, (4, 4, 3)).copy()
    P0, V0 = np.tile(p0, (4, 1)), np.tile(v0, (4, 1))
    W = np.zeros((4, 4))
    fresh, old = [], []
    for k, ((j, i), x) in enumerate(held.items()):
        P[j, i], V[j, i] = x[:3], x[3:]
        W[j, k] = A[j, i]
        fresh.append(np.concatenate([p[i], v[i]]))
        old.append(x)
    P0[3], V0[3] = lead[:3], lead[3:]
    W[3, 3] = b[3]
    fresh.append(np.concatenate([p0, v0]))
    old.append(lead)
    got = held_local_errors(e_p, e_v, W, np.array(fresh), np.array(old))
    want = hand_errors(A, b, D, p, v, P, V, P0, V0)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(got[0][1], e_p[1])  # follower 2 holds nothing: its bits are untouched


def test_link_hold_keeps_the_value_of_the_last_step_the_link_delivered():
    """Path 1-2-3, leader -> 1. The hold's errors equal the neighbour sums with the values expected by hand."""
    A = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=float)
    b = np.array([1.0, 0.0, 0.0])
    D = np.zeros((3, 3))
    rng = np.random.default_rng(1)
    steps = [rng.normal(size=(3, 3)) for _ in range(8)]  # p at steps 0..7 (v = 2 p, the leader = row sums)
    msg = [(p, 2.0 * p, p.sum(0), 2.0 * p.sum(0), 3.0 * p.sum(0)) for p in steps]
    up = np.ones((3, 3))
    cut_12 = up.copy()
    cut_12[0, 1] = cut_12[1, 0] = 0.0
    cut_23 = up.copy()
    cut_23[1, 2] = cut_23[2, 1] = 0.0
    lead_up, lead_down = np.ones(3), np.array([0.0, 1.0, 1.0])
    # step: (link_active, leader_link_active) -> what each down message holds (the step it was last delivered)
    script = [
        (cut_23, lead_up),  # 0 = t0: 2-3 down from the start: holds the t0 value
        (cut_23, lead_down),  # 1: 2-3 still t0; the leader link of 1 holds step 0
        (up, lead_up),  # 2: all up
        (cut_12, lead_up),  # 3: 1-2 holds step 2
        (cut_12, lead_down),  # 4: 1-2 still step 2; the leader link holds step 3
        (cut_23 * cut_12, lead_down),  # 5: 1-2 step 2, 2-3 step 4, leader step 3
        (cut_23, lead_down),  # 6: 1-2 back up; 2-3 step 4, leader step 3
        (cut_12 * cut_23, lead_up),  # 7: 1-2 down again: step 6; 2-3 step 4
    ]
    last_up = {5: {(0, 1): 2, (1, 0): 2, (1, 2): 4, (2, 1): 4}}
    expected_hold = [
        ({(1, 2): 0, (2, 1): 0}, None),
        ({(1, 2): 0, (2, 1): 0}, 0),
        ({}, None),
        ({(0, 1): 2, (1, 0): 2}, None),
        ({(0, 1): 2, (1, 0): 2}, 3),
        (last_up[5], 3),
        ({(1, 2): 4, (2, 1): 4}, 3),
        ({(0, 1): 6, (1, 0): 6, (1, 2): 4, (2, 1): 4}, None),
    ]
    hold = LinkHold(A, b)
    for k, ((la, lb), (held, lead_step)) in enumerate(zip(script, expected_hold, strict=True)):
        p, v, p0, v0, a0 = msg[k]
        if k == 0:
            hold.reset(p, v, p0, v0, a0)
        all_up = hold.update(la, lb, p, v, p0, v0, a0)
        assert all_up == (k == 2)
        e_p, e_v = hold.correct(*local_errors(p, v, A, b, D, p0, v0))
        P, V = np.broadcast_to(p, (3, 3, 3)).copy(), np.broadcast_to(v, (3, 3, 3)).copy()
        for (j, i), s in held.items():
            P[j, i], V[j, i] = msg[s][0][i], msg[s][1][i]
        P0, V0, acc = np.tile(p0, (3, 1)), np.tile(v0, (3, 1)), np.tile(a0, (3, 1))
        if lead_step is not None:
            P0[0], V0[0], acc[0] = msg[lead_step][2], msg[lead_step][3], msg[lead_step][4]
        want_p, want_v = hand_errors(A, b, D, p, v, P, V, P0, V0)
        np.testing.assert_allclose(e_p, want_p, rtol=1e-13, atol=1e-13, err_msg=f"step {k}")
        np.testing.assert_allclose(e_v, want_v, rtol=1e-13, atol=1e-13, err_msg=f"step {k}")
        np.testing.assert_array_equal(np.broadcast_to(hold.leader_acceleration(a0), (3, 3)), acc)
        got_P, got_V = hold.neighbour_states()
        np.testing.assert_array_equal(got_P[A > 0], P[A > 0])
        np.testing.assert_array_equal(got_V[A > 0], V[A > 0])


def test_attraction_with_the_current_neighbour_states_is_the_plain_one():
    rng = np.random.default_rng(2)
    p, v = BASE + rng.normal(size=(N, 3)), rng.normal(size=(N, 3))
    args = (ring_adjacency(N), 13.0, 18.0, np.array([0.01, 0.02, 0.03]), 0.1)
    plain = attraction_apf(p, v, *args)
    same = attraction_apf(p, v, *args, np.broadcast_to(p, (N, N, 3)).copy(), np.broadcast_to(v, (N, N, 3)).copy())
    assert np.any(plain[0] != 0.0)
    for a, b in zip(plain, same, strict=True):
        np.testing.assert_array_equal(a, b)


# --- the components: a scripted cut of edge 1-2 on [0.2, 0.4) -------------------------------------------------
CASES = [
    (OuterAftntsc, "force", {}),
    (OuterAftntsc, "thrust", {}),
    (OuterAftntsc, "force", {"attraction_weight": [0.001, 0.001, 0.001]}),  # neighbour positions, held
    (OuterCcfc, "force", {}),
    (OuterCcfc, "thrust", {}),
    (OuterFtc, "force", {}),
    (OuterFtc, "thrust", {}),
]


@pytest.mark.parametrize("cls, actuation, extra", CASES)
def test_scripted_cut_holds_the_senders_state_of_the_last_delivered_step(cls, actuation, extra):
    """During the cut follower 1 uses follower 2's state of t = 0.199 s and vice versa; outside it, and at
    the rows of the others throughout, the law is the fixed-graph law bit for bit."""
    rng = np.random.default_rng(7)
    par = {"actuation": actuation, **extra}
    x = sample(rng)
    live = started(cls, {**par, **HOLD}, x)
    ref = started(cls, par, x)  # fixed graph, link inputs unconnected
    net = network([[0.2, 0.4, 1, 2]])
    frozen = None
    down_steps = 0
    for k in range(450):
        t = k * H
        x = sample(rng)
        feed(live, x)
        live.set_input("link_active", net.outputs["link_active"])
        live.set_input("leader_link_active", net.outputs["leader_link_active"])
        snap = live.get_state()
        live.do_step(t, H)
        got = {k_: v.copy() for k_, v in live.outputs.items()}
        nominal = reference_step(ref, snap, x, t)
        is_down = 0.2 - 1e-9 <= t < 0.4 - 1e-9
        assert (net.outputs["link_active"][0, 1] == 0.0) == is_down
        if not is_down:
            assert_rows(got, nominal, list(range(N)), True, f"t = {t:.3f}")
            if k == 199:
                frozen = x
        else:
            down_steps += 1
            assert_rows(got, nominal, [2, 3, 4, 5], True, f"t = {t:.3f}, uninvolved followers")
            for receiver, sender in ((0, 1), (1, 0)):
                patched = {**x, "position": x["position"].copy(), "velocity": x["velocity"].copy()}
                patched["position"][sender] = frozen["position"][sender]
                patched["velocity"][sender] = frozen["velocity"][sender]
                want = reference_step(ref, snap, patched, t)
                assert_rows(got, want, [receiver], False, f"t = {t:.3f}, receiver {receiver + 1}")
                assert np.any(got["thrust_vector"][receiver] != nominal["thrust_vector"][receiver])
        net.do_step(t, H)
    assert down_steps == 200
    assert live._setup.links_nominal and live._setup.isolated is None  # "hold" never switches the graph


@pytest.mark.parametrize("cls", CLASSES)
def test_lost_leader_link_holds_p0_v0_and_the_feed_forward(cls):
    """Follower 4's leader link down on [0.2, 0.25): it uses p0, v0, v0_dot of t = 0.199 s."""
    rng = np.random.default_rng(8)
    x = sample(rng)
    live = started(cls, HOLD, x)
    ref = started(cls, {}, x)
    net = network([[0.2, 0.25, 4, 0]])
    for k in range(260):
        t = k * H
        x = sample(rng)
        feed(live, x)
        live.set_input("leader_link_active", net.outputs["leader_link_active"])
        snap = live.get_state()
        live.do_step(t, H)
        got = {k_: v.copy() for k_, v in live.outputs.items()}
        nominal = reference_step(ref, snap, x, t)
        if net.outputs["leader_link_active"][3] == 1.0:
            assert_rows(got, nominal, list(range(N)), True, f"t = {t:.3f}")
            frozen = x
        else:
            assert 0.2 - 1e-9 <= t < 0.25
            assert_rows(got, nominal, [0, 1, 2, 4, 5], True, f"t = {t:.3f}")
            want = reference_step(ref, snap, {**x, **{n: frozen[n] for n in LEADER_INPUTS}}, t)
            assert_rows(got, want, [3], False, f"t = {t:.3f}, follower 4")
        net.do_step(t, H)


@pytest.mark.parametrize("cls", CLASSES)
def test_link_down_from_t0_holds_the_initial_state(cls):
    """Edge 1-2 down from t0: the outputs at t0 are the fixed-graph law's (the memory starts with the t0
    state); at the next step follower 1 uses follower 2's state of t0."""
    rng = np.random.default_rng(9)
    x0 = sample(rng)
    la = np.ones((N, N))
    la[0, 1] = la[1, 0] = 0.0
    live = cls("outer", {"offsets": BASE, **HOLD})
    feed(live, x0)
    live.set_input("link_active", la)
    live.enter_initialization_mode(0.0)
    live.exit_initialization_mode()
    ref = started(cls, {}, x0)
    assert_rows(live.outputs, ref.outputs, list(range(N)), False, "t0")
    x1 = sample(rng)
    feed(live, x1)
    snap = live.get_state()
    live.do_step(0.0, H)
    patched = {**x1, "position": x1["position"].copy(), "velocity": x1["velocity"].copy()}
    patched["position"][1], patched["velocity"][1] = x0["position"][1], x0["velocity"][1]
    assert_rows(live.outputs, reference_step(ref, snap, patched, 0.0), [0], False, "receiver 1")


@pytest.mark.parametrize("cls", CLASSES)
def test_hold_with_every_link_up_is_the_fixed_graph_law_bit_for_bit(cls):
    rng = np.random.default_rng(10)
    x = sample(rng)
    hold, drop = started(cls, HOLD, x), started(cls, {}, x)
    la = np.ones((N, N))
    for k in range(20):
        x = sample(rng)
        feed(hold, x)
        feed(drop, x)
        if k == 10:
            la[0, 3] = 0.0  # (1, 4) is off the graph: an "outage" that holds nothing
            hold.set_input("link_active", la)
        hold.do_step(k * H, H)
        drop.do_step(k * H, H)
        assert_rows(hold.outputs, drop.outputs, list(range(N)), True, f"step {k}")
    assert not hold._hold.stale


# --- snapshots ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", CLASSES)
def test_snapshot_restore_during_an_outage(cls):
    rng = np.random.default_rng(11)
    c = started(cls, {**HOLD, "actuation": "thrust"}, sample(rng))
    net = network([[0.002, 0.006, 1, 2], [0.004, 0.008, 4, 0]])
    xs = [sample(rng) for _ in range(10)]

    def step(k):
        feed(c, xs[k])
        c.set_input("link_active", net.outputs["link_active"])
        c.set_input("leader_link_active", net.outputs["leader_link_active"])
        c.do_step(k * H, H)
        net.do_step(k * H, H)
        return {k_: v.copy() for k_, v in c.outputs.items()}

    for k in range(3):
        step(k)
    assert c._hold.stale
    snaps = (c.get_state(), net.get_state())
    first = [step(k) for k in range(3, 10)]  # the pattern changes twice, then every link is back
    c.set_state(snaps[0])
    net.set_state(snaps[1])
    again = [step(k) for k in range(3, 10)]
    for k, (a, b) in enumerate(zip(first, again, strict=True)):
        assert_rows(a, b, list(range(N)), True, f"step {k + 3}")
    assert "_hold" in c.get_state()["state"]


# --- the optional numba kernels: the numpy path while a link is held ------------------------------------------
def test_compiled_path_keeps_the_memory_and_falls_back_to_numpy_during_an_outage(monkeypatch):
    pytest.importorskip("numba")
    rng = np.random.default_rng(13)
    x = sample(rng)
    monkeypatch.setenv("QUADFLEET_NUMBA", "1")
    jit.reset()
    try:
        fast = started(OuterAftntsc, HOLD, x)
        assert fast._kernels is not None
    finally:
        monkeypatch.setenv("QUADFLEET_NUMBA", "0")  # back to the numpy reference path
        jit.reset()
    ref = started(OuterAftntsc, HOLD, x)
    assert ref._kernels is None
    la = np.ones((N, N))
    xs = [sample(rng) for _ in range(6)]
    for k, x in enumerate(xs):
        if k == 3:
            la[0, 1] = la[1, 0] = 0.0
        for c in (fast, ref):
            feed(c, x)
            c.set_input("link_active", la)
        ref.set_state(fast.get_state())
        fast.do_step(k * H, H)
        ref.do_step(k * H, H)
        if k < 3:  # compiled: the same law to rounding
            np.testing.assert_allclose(fast.outputs["thrust_vector"], ref.outputs["thrust_vector"], rtol=1e-9)
        else:  # both numpy, holding follower 2's state of step 2 at follower 1 and vice versa
            assert_rows(fast.outputs, ref.outputs, list(range(N)), True, f"step {k}")
            np.testing.assert_array_equal(fast._hold._held[0, 1, :3], xs[2]["position"][1])
            np.testing.assert_array_equal(fast._hold._held[1, 0, 3:], xs[2]["velocity"][0])


# --- the default and the scenario switch ----------------------------------------------------------------------
def test_drop_is_the_default():
    for cls in CLASSES:
        c = cls("outer", {})
        assert c.params["on_link_failure"] == "drop" and c._hold is None and "_hold" not in c.STATE
    system = build_system(load_scenario("paper-sim1", ["faults.links.schedule=[[0.2, 0.4, 1, 2]]"]))
    assert system.components["outer"].params["on_link_failure"] == "drop"


def write_scenario(tmp_path, body: str):
    path = tmp_path / "hold.toml"
    path.write_text('extends = "paper-sim1"\n' + body)
    return path


def test_faults_links_on_failure_sets_the_outer_parameter(tmp_path):
    path = write_scenario(tmp_path, '[faults.links]\non_failure = "hold"\n')
    sc = load_scenario(str(path), ["faults.links.schedule=[[0.2, 0.4, 1, 2]]"])
    system = build_system(sc)
    outer = system.components["outer"]
    assert outer.params["on_link_failure"] == "hold" and "_hold" in outer.STATE
    assert "on_failure" not in system.components["links"].params  # a property of the receiver, not the network
    assert resolved_scenario(sc, system)["controllers"]["aftntsc"]["outer"]["on_link_failure"] == "hold"
    plain = build_system(load_scenario("paper-sim1", ["faults.links.schedule=[[0.2, 0.4, 1, 2]]"]))
    for key, value in plain.components["outer"].params.items():
        if key != "on_link_failure":
            np.testing.assert_array_equal(outer.params[key], value, err_msg=key)
    # faults.links.on_failure is the one switch: a gain table that agrees is fine, one that disagrees an error
    sc = load_scenario(str(path), ["outer.on_link_failure=hold"])
    assert build_system(sc).components["outer"].params["on_link_failure"] == "hold"
    sc = load_scenario(None, ["method=ftc", "outer.on_link_failure=hold"])  # paper-sim1: on_failure = "drop"
    with pytest.raises(ScenarioError) as info:
        build_system(sc)
    assert info.value.field == "controllers.ftc.outer.on_link_failure" and "faults.links.on_failure" in str(info.value)
    sc = load_scenario(None, ["method=ftc", "faults.links.on_failure=hold"])
    assert build_system(sc).components["outer"].params["on_link_failure"] == "hold"


def test_bad_on_failure_is_a_scenario_error(tmp_path):
    path = write_scenario(tmp_path, '[faults.links]\non_failure = "sometimes"\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    assert info.value.field == "faults.links.on_failure" and info.value.value == "sometimes"
    assert "drop, hold" in str(info.value)
    with pytest.raises(ScenarioError) as info:
        build_system(load_scenario(None, ["outer.on_link_failure=often"]))
    assert info.value.field == "outer.on_link_failure"


def run_cli(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return res.exit_code, res.stderr


def test_cli_bad_on_failure_exits_2_without_a_log(tmp_path):
    out = tmp_path / "bad.mcap"
    path = write_scenario(tmp_path, '[faults.links]\non_failure = "hold"\n')
    code, stderr = run_cli("run", str(path), "--quiet", "--set", "faults.links.on_failure=maybe", "-o", str(out))
    assert code == 2
    assert stderr.startswith("error: ") and "faults.links.on_failure" in stderr and "maybe" in stderr
    assert len(stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_run_with_hold_is_deterministic(tmp_path):
    """paper-sim1 (AFTNTSC) with edge 1-2 scripted down on [0.2, 0.4) s: two runs give the same bytes; the
    plant state equals the "drop" run's up to the cut and differs during it."""
    path = write_scenario(tmp_path, '[faults.links]\non_failure = "hold"\n')
    cut = ["--set", "faults.links.schedule=[[0.2, 0.4, 1, 2]]", "--set", "duration=0.45"]
    digests = []
    for k in range(2):
        out = tmp_path / f"hold{k}.mcap"
        code, _ = run_cli("run", str(path), "--quiet", *cut, "-o", str(out))
        assert code == 0
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    drop = tmp_path / "drop.mcap"
    assert run_cli("run", "--quiet", *cut, "-o", str(drop))[0] in (0, 1)
    topics = {"/signals/plant": ["position"], "/signals/links": ["link_active"]}
    hold_log, drop_log = read_log(tmp_path / "hold0.mcap", topics), read_log(drop, topics)
    hp, dp = hold_log.series["/signals/plant"]["position"], drop_log.series["/signals/plant"]["position"]
    assert hold_log.series["/signals/links"]["link_active"][300, 0, 1] == 0.0
    np.testing.assert_array_equal(hp[:201], dp[:201])  # the plant at t_k reflects the commands before t_k
    assert np.any(hp[202:300] != dp[202:300])


# --- speed ----------------------------------------------------------------------------------------------------
def test_hold_bookkeeping_is_cheap():
    rng = np.random.default_rng(12)
    hold = LinkHold(ring_adjacency(N), np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0]))
    x = sample(rng)
    msg = [x[k] for k in ("position", "velocity", *LEADER_INPUTS)]
    hold.reset(*msg)
    up, lead = np.ones((N, N)), np.ones(N)
    per_call = min(timeit.repeat(lambda: hold.update(up, lead, *msg), number=2000, repeat=3)) / 2000
    assert per_call < 15e-6  # ~3 us: the all-up check and the copy of the last messages

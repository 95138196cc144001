"""Link failures under ``on_link_failure = "hold"``: the receiver keeps the last value it got (docs/faults.md).

The expected values are built independently of the outer loops' message memory: by neighbour sums
written out by hand on a small graph, and by a fixed-graph component (every link up) whose inputs are
patched with the sender's state of the last step the link delivered, at the rows of the receivers that
lost it. Then the scenario switch ``faults.links.on_failure``.
"""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from helpers.outer_cases import (
    CLASSES,
    E3,
    GRID,
    LEADER_INPUTS,
    NO_OBSTACLES,
    G,
    assert_outputs,
    controller_snapshot,
    feed,
    local_errors_by_hand,
    outputs,
    random_inputs,
    started,
)

from quadfleet.cli.main import main
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.components.outer_ccfc import OuterCcfc
from quadfleet.cosim.builder import build_system, resolved_scenario
from quadfleet.errors import ScenarioError
from quadfleet.runlog.reader import read_log
from quadfleet.scenarios.loader import load_scenario

H = 0.001
N = 6
HOLD = {"on_link_failure": "hold", "offsets": GRID, **NO_OBSTACLES}  # 20 m apart: no avoidance band
RTOL = 1e-12  # the held law and the patched reference round the same differences in another order


def sample(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return random_inputs(rng, N, GRID, spread=0.5)


def reference_step(ref, snap: dict, x: dict, t: float) -> dict[str, np.ndarray]:
    """One step of the fixed-graph ``ref`` from the live component's state, on the inputs ``x``."""
    ref.set_state(snap)
    feed(ref, x)
    ref.do_step(t, H)
    return outputs(ref)


def patched(x: dict, sender: int, old: dict) -> dict:
    """``x`` with the sender's position and velocity of ``old``."""
    y = {**x, "position": x["position"].copy(), "velocity": x["velocity"].copy()}
    y["position"][sender], y["velocity"][sender] = old["position"][sender], old["velocity"][sender]
    return y


# --- the timing of the hold, by hand ------------------------------------------------------------------------------
def test_the_hold_keeps_the_value_of_the_last_step_the_link_delivered():
    """Path 1-2-3 (weights 0.5 and 2), leader -> 1 (b = 1.5); CCFC's memoryless force law by hand with the
    values each down link held, over a script of link states."""
    A = np.array([[0.0, 0.5, 0.0], [0.5, 0.0, 2.0], [0.0, 2.0, 0.0]])
    b = np.array([1.5, 0.0, 0.0])
    D = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    m = np.array([1.0, 2.0, 0.5])
    params = {"n_agents": 3, "adjacency": A, "pinning": b, "offsets": D, "mass": m, "on_link_failure": "hold",
              **NO_OBSTACLES}  # fmt: skip
    rng = np.random.default_rng(1)
    xs = [{"position": D + rng.normal(size=(3, 3)), "velocity": rng.normal(size=(3, 3)),
           "leader_position": rng.normal(size=3), "leader_velocity": rng.normal(size=3),
           "leader_acceleration": rng.normal(size=3)} for _ in range(8)]  # fmt: skip
    up = np.ones((3, 3))
    cut_12, cut_23 = up.copy(), up.copy()
    cut_12[0, 1] = cut_12[1, 0] = 0.0
    cut_23[1, 2] = cut_23[2, 1] = 0.0
    lead_up, lead_down = np.ones(3), np.array([0.0, 1.0, 1.0])
    # (link_active, leader_link_active, {(receiver, sender): step it holds}, step the leader link holds)
    script = [
        (cut_23, lead_up, {(1, 2): 0, (2, 1): 0}, None),  # t0: 2-3 down from the start holds the t0 values
        (cut_23, lead_down, {(1, 2): 0, (2, 1): 0}, 0),  # 2-3 still t0; the leader link holds step 0
        (up, lead_up, {}, None),  # every link back
        (cut_12, lead_up, {(0, 1): 2, (1, 0): 2}, None),
        (cut_12, lead_down, {(0, 1): 2, (1, 0): 2}, 3),
        (cut_12 * cut_23, lead_down, {(0, 1): 2, (1, 0): 2, (1, 2): 4, (2, 1): 4}, 3),
        (cut_23, lead_down, {(1, 2): 4, (2, 1): 4}, 3),  # 1-2 back up
        (cut_12 * cut_23, lead_up, {(0, 1): 6, (1, 0): 6, (1, 2): 4, (2, 1): 4}, None),  # 1-2 down again
    ]
    c = OuterCcfc("outer", params)
    for k, (la, lb, held, lead_step) in enumerate(script):
        x = xs[k]
        feed(c, x)
        c.set_input("link_active", la)
        c.set_input("leader_link_active", lb)
        if k == 0:
            c.enter_initialization_mode(0.0)
            c.exit_initialization_mode()
        else:
            c.do_step(k * H, H)
        P, V = np.broadcast_to(x["position"], (3, 3, 3)).copy(), np.broadcast_to(x["velocity"], (3, 3, 3)).copy()
        for (j, i), s in held.items():
            P[j, i], V[j, i] = xs[s]["position"][i], xs[s]["velocity"][i]
        P0, V0 = np.tile(x["leader_position"], (3, 1)), np.tile(x["leader_velocity"], (3, 1))
        a0 = np.tile(x["leader_acceleration"], (3, 1))
        if lead_step is not None:
            old = xs[lead_step]
            P0[0], V0[0], a0[0] = old["leader_position"], old["leader_velocity"], old["leader_acceleration"]
        e_p, e_v = local_errors_by_hand(A, b, D, x["position"], x["velocity"], None, None, P=P, V=V, P0=P0, V0=V0)
        d_bar = A.sum(1) + b  # the weights stay those of the fixed graph
        want = (m / d_bar)[:, None] * (d_bar[:, None] * G * E3 - b[:, None] * a0 + 15.0 * e_p + 15.0 * e_v)
        np.testing.assert_allclose(c.outputs["thrust_vector"], want, rtol=1e-13, err_msg=f"step {k}")
        np.testing.assert_array_equal(c.outputs["branch"], 0)  # nobody is ever isolated under hold


# --- the outer loops: a cut of edge 1-2 ------------------------------------------------------------------------------
CASES = [
    (OuterAftntsc, "force", {}),
    (OuterAftntsc, "thrust", {}),
    (OuterAftntsc, "force", {"attraction_weight": [0.001, 0.001, 0.001]}),  # the held neighbour positions
    *[(cls, actuation, {}) for cls in CLASSES[1:] for actuation in ("force", "thrust")],
]


@pytest.mark.parametrize("cls, actuation, extra", CASES)
def test_a_cut_holds_the_senders_state_of_the_last_delivered_step(cls, actuation, extra):
    """Edge 1-2 down on steps 20-39: follower 1 uses follower 2's state of step 19 and vice versa; the
    other rows throughout, and every row outside the cut, are the fixed-graph law bit for bit."""
    rng = np.random.default_rng(7)
    par = {"actuation": actuation, **extra, **HOLD}
    live = started(cls, par, sample(rng))
    ref = cls("outer", {**par, "on_link_failure": "drop"})  # fixed graph, every link up
    cut = np.ones((N, N))
    cut[0, 1] = cut[1, 0] = 0.0
    frozen = None
    for k in range(45):
        t = k * H
        x = sample(rng)
        feed(live, x)
        down = 20 <= k < 40
        live.set_input("link_active", cut if down else np.ones((N, N)))
        snap = controller_snapshot(live)
        live.do_step(t, H)
        got = outputs(live)
        nominal = reference_step(ref, snap, x, t)
        if not down:
            assert_outputs(got, nominal, where=f"step {k}")
            frozen = x
            continue
        assert_outputs(got, nominal, rows=[2, 3, 4, 5], where=f"step {k}, uninvolved followers")
        for receiver, sender in ((0, 1), (1, 0)):
            want = reference_step(ref, snap, patched(x, sender, frozen), t)
            assert_outputs(got, want, rows=[receiver], rtol=RTOL, where=f"step {k}, receiver {receiver + 1}")
            assert np.any(got["thrust_vector"][receiver] != nominal["thrust_vector"][receiver])


@pytest.mark.parametrize("cls", CLASSES)
def test_a_lost_leader_link_holds_p0_v0_and_the_feed_forward(cls):
    """Follower 4's leader link down on steps 5-9: it uses p0, v0 and v0_dot of step 4."""
    rng = np.random.default_rng(8)
    live = started(cls, HOLD, sample(rng))
    ref = cls("outer", {**HOLD, "on_link_failure": "drop"})
    lead = np.ones(N)
    lead[3] = 0.0
    for k in range(12):
        x = sample(rng)
        feed(live, x)
        down = 5 <= k < 10
        live.set_input("leader_link_active", lead if down else np.ones(N))
        snap = controller_snapshot(live)
        live.do_step(k * H, H)
        got = outputs(live)
        nominal = reference_step(ref, snap, x, k * H)
        if not down:
            assert_outputs(got, nominal, where=f"step {k}")
            frozen = x
            continue
        assert_outputs(got, nominal, rows=[0, 1, 2, 4, 5], where=f"step {k}")
        want = reference_step(ref, snap, {**x, **{n: frozen[n] for n in LEADER_INPUTS}}, k * H)
        assert_outputs(got, want, rows=[3], rtol=RTOL, where=f"step {k}, follower 4")


@pytest.mark.parametrize("cls", CLASSES)
def test_a_link_down_from_t0_holds_the_initial_state(cls):
    """The memory starts with the t0 state: the outputs at t0 are the fixed-graph law's, and at the next
    step follower 1 uses follower 2's state of t0."""
    rng = np.random.default_rng(9)
    x0 = sample(rng)
    cut = np.ones((N, N))
    cut[0, 1] = cut[1, 0] = 0.0
    live = cls("outer", HOLD)
    feed(live, x0)
    live.set_input("link_active", cut)
    live.enter_initialization_mode(0.0)
    live.exit_initialization_mode()
    ref = started(cls, {**HOLD, "on_link_failure": "drop"}, x0)
    assert_outputs(outputs(live), outputs(ref), rtol=RTOL, where="t0")
    x1 = sample(rng)
    feed(live, x1)
    snap = controller_snapshot(live)
    live.do_step(0.0, H)
    assert_outputs(outputs(live), reference_step(ref, snap, patched(x1, 1, x0), 0.0), rows=[0], rtol=RTOL)


@pytest.mark.parametrize("cls", CLASSES)
def test_every_link_up_is_the_drop_law_bit_for_bit(cls):
    rng = np.random.default_rng(10)
    x = sample(rng)
    hold, drop = started(cls, HOLD, x), started(cls, {**HOLD, "on_link_failure": "drop"}, x)
    la = np.ones((N, N))
    for k in range(12):
        x = sample(rng)
        if k == 6:
            la[0, 3] = 0.0  # (1, 4) is off the graph: an "outage" that holds nothing
            hold.set_input("link_active", la)
        for c in (hold, drop):
            feed(c, x)
            c.do_step(k * H, H)
        assert_outputs(outputs(hold), outputs(drop), where=f"step {k}")


@pytest.mark.parametrize("cls", CLASSES)
def test_nobody_is_isolated_under_hold(cls):
    """Every link of follower 2 down: no hover, no branch 3; it regulates on the held values."""
    rng = np.random.default_rng(14)
    live = started(cls, HOLD, sample(rng))
    la = np.ones((N, N))
    la[1, [0, 2]] = la[[0, 2], 1] = 0.0
    live.set_input("link_active", la)
    x = sample(rng)
    feed(live, x)
    live.do_step(0.0, H)
    assert np.all(live.outputs["branch"] != 3)
    assert np.abs(live.outputs["thrust_vector"][1] - G * E3).max() > 0.1  # not the hover command


@pytest.mark.parametrize("cls", CLASSES)
def test_snapshot_restore_during_an_outage(cls):
    rng = np.random.default_rng(11)
    c = started(cls, {**HOLD, "actuation": "thrust"}, sample(rng))
    xs = [sample(rng) for _ in range(10)]
    cut = np.ones((N, N))
    cut[0, 1] = cut[1, 0] = 0.0
    lead = np.ones(N)
    lead[3] = 0.0

    def step(k):
        feed(c, xs[k])
        c.set_input("link_active", cut if 2 <= k < 6 else np.ones((N, N)))
        c.set_input("leader_link_active", lead if 4 <= k < 8 else np.ones(N))
        c.do_step(k * H, H)
        return outputs(c)

    for k in range(3):
        step(k)
    snap = c.get_state()
    first = [step(k) for k in range(3, 10)]  # the pattern changes twice, then every link is back
    c.set_state(snap)
    again = [step(k) for k in range(3, 10)]
    for k, (a, b) in enumerate(zip(first, again, strict=True)):
        assert_outputs(a, b, where=f"step {k + 3}")


# --- the default and the scenario switch ----------------------------------------------------------------------------
def test_drop_is_the_default():
    for cls in CLASSES:
        assert cls("outer", {}).params["on_link_failure"] == "drop"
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
    assert outer.params["on_link_failure"] == "hold"
    assert "on_failure" not in system.components["links"].params  # a property of the receiver, not the network
    assert resolved_scenario(sc, system)["controllers"]["aftntsc"]["outer"]["on_link_failure"] == "hold"
    plain = build_system(load_scenario("paper-sim1", ["faults.links.schedule=[[0.2, 0.4, 1, 2]]"]))
    for key, value in plain.components["outer"].params.items():
        if key != "on_link_failure":
            np.testing.assert_array_equal(outer.params[key], value, err_msg=key)
    # faults.links.on_failure is the one switch: a gain table that agrees is fine, one that disagrees an error
    sc = load_scenario(str(path), ["outer.on_link_failure=hold"])
    assert build_system(sc).components["outer"].params["on_link_failure"] == "hold"
    with pytest.raises(ScenarioError) as info:
        build_system(load_scenario(None, ["outer.on_link_failure=hold"]))  # paper-sim1: on_failure = "drop"
    assert info.value.field == "controllers.aftntsc.outer.on_link_failure"
    assert "faults.links.on_failure" in str(info.value)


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


def test_cli_run_with_hold_is_deterministic_and_equals_drop_up_to_the_cut(tmp_path):
    """paper-sim1 with edge 1-2 scripted down on [0.05, 0.1) s: two "hold" runs give the same bytes; the
    plant equals the "drop" run's up to the cut and differs during it."""
    path = write_scenario(tmp_path, '[faults.links]\non_failure = "hold"\n')
    cut = ["--set", "faults.links.schedule=[[0.05, 0.1, 1, 2]]", "--set", "duration=0.1"]
    logs = []
    for k in range(2):
        out = tmp_path / f"hold{k}.mcap"
        assert run_cli("run", str(path), "--quiet", *cut, "-o", str(out))[0] == 0
        logs.append(out.read_bytes())
    assert logs[0] == logs[1]
    drop = tmp_path / "drop.mcap"
    assert run_cli("run", "--quiet", *cut, "-o", str(drop))[0] == 0
    topics = {"/signals/plant": ["position"], "/signals/links": ["link_active"]}
    hold_log, drop_log = read_log(tmp_path / "hold0.mcap", topics), read_log(drop, topics)
    hp, dp = hold_log.series["/signals/plant"]["position"], drop_log.series["/signals/plant"]["position"]
    assert hold_log.series["/signals/links"]["link_active"][75, 0, 1] == 0.0
    np.testing.assert_array_equal(hp[:51], dp[:51])  # the plant at t_k reflects the commands before t_k
    assert np.any(hp[52:] != dp[52:])

"""Link failures in the outer loops under "drop" (docs/faults.md): scripted link states through the ports.

A failed link drops the neighbour from the law (the active graph ``a_ji link_ji``, ``b_j leader_link_j``):
the outer loop fed ``link_active`` / ``leader_link_active`` gives what a component built with the reduced
graph gives; every link up is the fixed-graph law; a follower hearing nobody hovers with its avoidance
(branch 3).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from helpers.outer_cases import CLASSES, E3, G, assert_outputs, controller_snapshot, feed, outputs, started

from quadfleet.cli.main import main
from quadfleet.components.outer import ring_adjacency
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.runlog import foxglove
from quadfleet.runlog.reader import read_log

H = 0.01
N = 6
RING = ring_adjacency(N)
PIN = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])
MODES = [(cls, actuation) for cls in CLASSES for actuation in ("force", "thrust")]
IDS = [f"{cls.__name__}-{actuation}" for cls, actuation in MODES]


def sample(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random plant and leader states, positions spread over about +-4 m (avoidance bands active)."""
    q = rng.normal(size=(N, 4)) * 0.05 + [0.0, 0.0, 0.0, 1.0]
    lead = rng.normal(size=(3, 3))
    return {
        "position": rng.normal(scale=4.0, size=(N, 3)),
        "velocity": rng.normal(size=(N, 3)),
        "quaternion": q / np.sqrt((q * q).sum(1))[:, None],
        "leader_position": lead[0],
        "leader_velocity": lead[1],
        "leader_acceleration": lead[2],
    }


def without_edge_12() -> tuple[np.ndarray, np.ndarray]:
    """The ring without edge 1-2, and the link state that cuts it."""
    reduced = RING.copy()
    reduced[0, 1] = reduced[1, 0] = 0.0
    cut = np.ones((N, N))
    cut[0, 1] = cut[1, 0] = 0.0
    return reduced, cut


# --- a cut edge: the reduced graph's law -------------------------------------------------------------------------
@pytest.mark.parametrize("cls, actuation", MODES, ids=IDS)
def test_a_cut_edge_is_the_reduced_graph_law(cls, actuation):
    """Edge 1-2 down from t0 for 15 steps, on the same inputs as a component built without the edge: the
    same outputs at every step (internal states included: they evolve alike)."""
    reduced, cut = without_edge_12()
    rng = np.random.default_rng(7)
    x = sample(rng)
    live = cls("outer", {"actuation": actuation})
    live.set_input("link_active", cut)
    feed(live, x)
    live.enter_initialization_mode(0.0)
    live.exit_initialization_mode()
    ref = started(cls, {"actuation": actuation, "adjacency": reduced}, x)
    assert_outputs(live.outputs, ref.outputs, where="t0")
    banded = 0
    for k in range(15):
        x = sample(rng)
        for c in (live, ref):
            feed(c, x)
            c.do_step(k * H, H)
        assert_outputs(live.outputs, ref.outputs, where=f"step {k}")
        banded += bool(np.any(live.outputs["avoidance"] != 0.0))
    assert banded > 3


@pytest.mark.parametrize("cls, actuation", MODES, ids=IDS)
def test_links_back_up_give_the_fixed_graph_law(cls, actuation):
    """Before and after a cut of edge 1-2 the outputs are the fixed graph's (a component of the same graph
    with the live one's state); during it only followers 1 and 2 differ."""
    _, cut = without_edge_12()
    rng = np.random.default_rng(8)
    live = started(cls, {"actuation": actuation}, sample(rng))
    ref = cls("outer", {"actuation": actuation})
    for k in range(12):
        x = sample(rng)
        feed(live, x)
        live.set_input("link_active", cut if 4 <= k < 8 else np.ones((N, N)))
        ref.set_state(controller_snapshot(live))
        live.do_step(k * H, H)
        ref.do_step(k * H, H)
        if 4 <= k < 8:
            assert_outputs(live.outputs, ref.outputs, rows=[2, 3, 4, 5], where=f"step {k}")
            assert np.all(np.any(live.outputs["thrust_vector"][:2] != ref.outputs["thrust_vector"][:2], axis=1))
        else:
            assert_outputs(live.outputs, ref.outputs, where=f"step {k}")


@pytest.mark.parametrize("cls", CLASSES)
def test_a_lost_leader_link_is_the_unpinned_law(cls):
    """Follower 4 loses the leader (still reachable through follower 1 and the ring): the law with b_4 = 0."""
    pin = PIN.copy()
    pin[3] = 0.0
    lead = np.ones(N)
    lead[3] = 0.0
    rng = np.random.default_rng(3)
    x = sample(rng)
    live = cls("outer", {})
    live.set_input("leader_link_active", lead)
    feed(live, x)
    live.enter_initialization_mode(0.0)
    live.exit_initialization_mode()
    ref = started(cls, {"pinning": pin}, x)
    for k in range(5):
        assert_outputs(live.outputs, ref.outputs, where=f"step {k}")
        x = sample(rng)
        for c in (live, ref):
            feed(c, x)
            c.do_step(k * H, H)


@pytest.mark.parametrize("cls", CLASSES)
def test_entries_off_the_graph_are_ignored(cls):
    """A 0 at (1, 4), not an edge of the ring: the fixed-graph law, bit for bit."""
    la = np.ones((N, N))
    la[0, 3] = la[3, 0] = 0.0
    rng = np.random.default_rng(5)
    x = sample(rng)
    live, ref = started(cls, {}, x), started(cls, {}, x)
    live.set_input("link_active", la)
    for k in range(5):
        x = sample(rng)
        for c in (live, ref):
            feed(c, x)
            c.do_step(k * H, H)
        assert_outputs(live.outputs, ref.outputs, where=f"step {k}")


@pytest.mark.parametrize("cls", CLASSES)
def test_initialisation_with_a_link_down_also_after_a_reinitialisation(cls):
    reduced, cut = without_edge_12()
    x = sample(np.random.default_rng(20))
    c = cls("outer", {})
    feed(c, x)
    c.set_input("link_active", cut)
    ref = started(cls, {"adjacency": reduced}, x)
    for _ in range(2):
        c.enter_initialization_mode(0.0)
        c.exit_initialization_mode()
        assert_outputs(c.outputs, ref.outputs, where="t0")
        c.do_step(0.0, H)


# --- a follower that hears nobody ------------------------------------------------------------------------------------
def isolate_follower_2(c) -> None:
    la = np.ones((N, N))
    la[1, [0, 2]] = la[[0, 2], 1] = 0.0  # edges 1-2 and 2-3 down; follower 2 is not pinned
    c.set_input("link_active", la)


@pytest.mark.parametrize("cls", CLASSES[1:])
def test_isolated_follower_hovers_with_its_avoidance(cls):
    """The baselines: ``U = m (g e3 - a_av)`` (hold the velocity, keep the sensing-based avoidance)."""
    rng = np.random.default_rng(9)
    c = started(cls, {"mass": [1.0, 1.5, 1.0, 1.0, 1.0, 1.0]}, sample(rng))
    isolate_follower_2(c)
    for k in range(3):
        x = sample(rng)
        x["position"][1] = x["position"][2] + [0.0, 0.0, 2.0]  # inside the repulsion band of follower 3
        feed(c, x)
        c.do_step(k * H, H)
        a_av = c.outputs["avoidance"][1]
        assert np.any(a_av != 0.0)
        np.testing.assert_allclose(c.outputs["thrust_vector"][1], 1.5 * (G * E3 - a_av), rtol=1e-15)
        np.testing.assert_array_equal(c.outputs["branch"], [0, 3, 0, 0, 0, 0])


@pytest.mark.parametrize("actuation", ["force", "thrust"])
def test_isolated_aftntsc_follower_hovers_and_holds_its_internals(actuation):
    """AFTNTSC: hover ``U = m (g e3 - A_dot)`` (here A = 0: no band) and y, n, sigma, F_bar held; the
    others adapt on."""
    rng = np.random.default_rng(11)
    c = started(OuterAftntsc, {"actuation": actuation}, sample(rng))
    feed(c, sample(rng))
    c.do_step(0.0, H)  # one nominal step: non-trivial internals
    isolate_follower_2(c)
    far = 40.0 * np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1]], dtype=float)
    c.set_input("position", far)  # nobody in a band: A = A_dot = 0
    c.do_step(H, H)
    first = outputs(c)
    for k in range(2, 5):
        c.do_step(k * H, H)
        assert c.outputs["branch"][1] == 3
        if actuation == "force":
            np.testing.assert_array_equal(c.outputs["thrust_vector"][1], [0.0, 0.0, G])
        for name in ("y", "n_gain", "sigma", "switch_filtered"):
            np.testing.assert_array_equal(c.outputs[name][1], first[name][1], err_msg=name)
    assert not np.array_equal(c.outputs["switch_filtered"][0], first["switch_filtered"][0])


@pytest.mark.parametrize("cls", CLASSES)
def test_snapshot_restore_with_links_down(cls):
    c = started(cls, {"actuation": "thrust"}, sample(np.random.default_rng(13)))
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
    assert_outputs(outputs(c), first, where="after restore")
    assert c.outputs["branch"][1] == 3


# --- end to end ------------------------------------------------------------------------------------------------------
def test_cli_run_with_random_link_failures_is_deterministic_and_logs_the_links(tmp_path):
    """A short paper-sim1 run with random failures: two runs give the same bytes; the links are logged
    from t0 (symmetric, 1 off the graph) and the scene draws the active graph."""
    logs = []
    for k in range(2):
        out = tmp_path / f"r{k}.mcap"
        args = ["run", "--quiet", "--set", "faults.links.failure_rate=2.0", "--set", "duration=0.3", "-o", str(out)]
        result = CliRunner().invoke(main, args, catch_exceptions=False)
        assert result.exit_code == 0
        logs.append(out.read_bytes())
    assert logs[0] == logs[1]
    path = tmp_path / "r0.mcap"
    log = read_log(path, {"/signals/links": ["link_active", "leader_link_active"], "/signals/outer": ["branch"]})
    la = log.series["/signals/links"]["link_active"]
    assert la.shape == (301, N, N)
    assert np.any(la[:, RING > 0] == 0.0)  # some edge went down
    np.testing.assert_array_equal(la[:, RING == 0], 1.0)
    assert np.all(la == np.swapaxes(la, 1, 2))
    from mcap.reader import make_reader

    lb = log.series["/signals/links"]["leader_link_active"]
    with open(path, "rb") as f:
        scenes = [m for _s, _c, m in make_reader(f).iter_messages(topics=["/scene"])]
    assert scenes
    for m in scenes:
        # log times run from the log's start time; ms = step index
        k = int(round((m.log_time - foxglove.parse_start_time(foxglove.DEFAULT_START_TIME)) / 1e6))
        (entity,) = [e for e in json.loads(m.data)["entities"] if e["id"] == "links"]
        expected = np.count_nonzero(np.triu(RING * la[k], 1)) + np.count_nonzero(PIN * lb[k])
        assert len(entity["lines"][0]["points"]) == 2 * expected

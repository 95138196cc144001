"""The generated N-follower scenario: lattice, graph, pins, initial positions, obstacles, CLI, a short run."""

from __future__ import annotations

import numpy as np
import pytest
import tomllib
from click.testing import CliRunner

from quadfleet.cli.main import main
from quadfleet.components.leader import leader_state
from quadfleet.cosim.builder import build_system
from quadfleet.cosim.runner import run_scenario
from quadfleet.errors import ScenarioError
from quadfleet.scenarios.generator import (
    grid_scenario,
    lattice_edges,
    lattice_indices,
    lattice_shape,
    spread_pins,
    travel_frame,
)
from quadfleet.scenarios.loader import dumps, load_scenario
from quadfleet.scenarios.schema import adjacency_matrix, validate

SIZES = [1, 6, 24, 96, 384]


def pair_distances(p: np.ndarray) -> np.ndarray:
    a, b = np.triu_indices(len(p), 1)
    return np.sqrt(np.sum((p[a] - p[b]) ** 2, axis=1))


def nominal_path_distances(sc: dict) -> np.ndarray:
    """(K, N) smallest distance from each obstacle centre to each follower's nominal path p0(t) + D_j.

    Sampled every 5 ms over the window in which the path passes the obstacle (the straight-line crossing
    time +- 3 s), with the leader's exact trajectory (sine included).
    """
    ld = {k: np.array(sc["leader"][k], dtype=float) for k in ("origin", "velocity", "sine_amplitude", "sine_frequency")}
    D = np.array(sc["formation"]["offsets"])
    speed2 = ld["velocity"] @ ld["velocity"]
    out = []
    for ob in sc["obstacles"]:
        c = np.array(ob["center"])
        t_cross = (c - ld["origin"] - D) @ ld["velocity"] / speed2  # (N,)
        dt = np.arange(-3.0, 3.0, 0.005)
        t = t_cross[:, None] + dt[None, :]  # (N, T)
        p0 = (
            ld["origin"]
            + ld["velocity"] * t[..., None]
            + ld["sine_amplitude"] * np.sin(ld["sine_frequency"] * t[..., None])
        )
        rel = p0 + D[:, None, :] - c
        out.append(np.sqrt(np.sum(rel * rel, axis=-1)).min(axis=1))
    return np.array(out)


def test_lattice_shape_and_indices():
    assert lattice_shape(1) == (1, 1, 1)
    assert lattice_shape(8) == (2, 2, 2)
    assert lattice_shape(27) == (3, 3, 3)
    assert lattice_shape(384) == (8, 7, 7)
    for n in (2, 5, 6, 24, 96, 100, 384, 1000):
        na, nb, nc = lattice_shape(n)
        assert na * nb * nc >= n > na * nb * (nc - 1)
        idx = lattice_indices(n)
        assert len({tuple(r) for r in idx}) == n  # distinct slots
    np.testing.assert_array_equal(
        lattice_indices(6), [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [1, 0, 1]]
    )
    # 2x2x2 box minus two slots: 12 cube edges minus the 5 touching slots 6 and 7 (0-based)
    np.testing.assert_array_equal(
        lattice_edges(lattice_indices(6)), [[0, 1], [0, 2], [0, 4], [1, 3], [1, 5], [2, 3], [4, 5]]
    )


def test_spread_pins():
    idx = lattice_indices(8)
    np.testing.assert_array_equal(spread_pins(idx, 2), [0, 7])  # the opposite corner of the cube
    np.testing.assert_array_equal(spread_pins(idx, 1), [0])
    assert len(spread_pins(lattice_indices(384), 7)) == 7


def test_travel_frame_is_orthonormal_with_e_a_along_the_velocity():
    for v in ([0.0, 2.5, 0.5], [3.0, 0.0, 0.0], [0.0, 0.0, 0.0]):
        F = travel_frame(np.array(v))
        np.testing.assert_allclose(F @ F.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(F) == pytest.approx(1.0)
        if any(v):
            np.testing.assert_allclose(F[0], np.array(v) / np.linalg.norm(v))


@pytest.mark.parametrize("n", SIZES)
def test_layout(n):
    sc = grid_scenario(n)
    assert validate(sc) == n
    assert sc["name"] == f"grid-{n}"
    edges = np.array(sc["graph"]["edges"]).reshape(-1, 2)
    A = adjacency_matrix(n, sc["graph"]["edges"])
    assert A.sum(axis=1).max() <= 6 and len(edges) <= 3 * n  # O(N) edges
    assert len(np.unique(np.sort(edges, axis=1), axis=0)) == len(edges)
    assert len(sc["graph"]["pinned"]) == min(n, max(2, round(n ** (1 / 3))))
    D = np.array(sc["formation"]["offsets"])
    np.testing.assert_allclose(D.mean(axis=0), 0.0, atol=1e-12)  # centred on the leader
    p = np.array(sc["fleet"]["initial_position"])
    p0 = leader_state(
        0.0, *(np.array(sc["leader"][k]) for k in ("origin", "velocity", "sine_amplitude", "sine_frequency"))
    )[0]
    assert np.sqrt(np.sum((p - p0 - D) ** 2, axis=1)).max() <= 1.0  # perturbation radius
    if n > 1:
        dD = pair_distances(D)
        assert dD.min() == pytest.approx(4.0)  # lattice spacing, outside the (1.5, 3) m band
        # every edge joins lattice neighbours at exactly the spacing
        e = edges - 1
        np.testing.assert_allclose(np.sqrt(np.sum((D[e[:, 0]] - D[e[:, 1]]) ** 2, axis=1)), 4.0)
        assert pair_distances(p).min() > sc["avoidance"]["repulsion_inner_radius"]
    for key in ("mass", "inertia", "initial_velocity", "initial_quaternion", "initial_angular_velocity"):
        assert len(sc["fleet"][key]) == n
    # obstacles along the path, every follower's nominal path outside their outer radius
    assert len(sc["obstacles"]) == 3
    d = nominal_path_distances(sc)
    assert d.min() >= sc["obstacles"][0]["outer_radius"]
    ahead = [(np.array(o["center"]) - p0) @ np.array(sc["leader"]["velocity"]) for o in sc["obstacles"]]
    assert all(x > 0 for x in ahead) and ahead == sorted(ahead)


@pytest.mark.parametrize("n", [6, 96])
def test_obstacles_on_the_paths(n):
    sc = grid_scenario(n, placement="paths", obstacles=2)
    d = nominal_path_distances(sc)
    r_in, r_out = sc["obstacles"][0]["inner_radius"], sc["obstacles"][0]["outer_radius"]
    for row in d:  # each obstacle: some followers pass through its band, none through its inner radius
        assert np.any(row < r_out) and row.min() > r_in


def test_seed_moves_only_the_initial_positions():
    a, b, c = grid_scenario(24, seed=1), grid_scenario(24, seed=1), grid_scenario(24, seed=2)
    assert a == b
    assert a["fleet"]["initial_position"] != c["fleet"]["initial_position"]
    for key in ("graph", "formation", "obstacles", "avoidance", "controllers"):
        assert a[key] == c[key]
    assert (a["seed"], c["seed"]) == (1, 2)


def test_toml_round_trip_and_build(tmp_path):
    sc = grid_scenario(24)
    text = dumps(sc)
    assert tomllib.loads(text) == sc
    path = tmp_path / "grid.toml"
    path.write_text(text)
    assert load_scenario(str(path)) == sc
    system = build_system(sc)
    assert system.components["outer"].params["n_agents"] == 24


def test_short_run_completes(tmp_path):
    sc = grid_scenario(24, duration=0.05)
    res = run_scenario(sc, tmp_path / "grid.mcap", handle_signals=False)
    assert res.status == "completed" and res.steps == 50


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"followers": 0}, "followers"),
        ({"followers": 6, "spacing": 2.9}, "spacing"),
        ({"followers": 6, "perturbation": 1.25}, "perturbation"),
        ({"followers": 6, "perturbation": -0.1}, "perturbation"),
        ({"followers": 6, "pinned": 7}, "pinned"),
        ({"followers": 6, "placement": "random"}, "placement"),
        ({"followers": 6, "obstacles": -1}, "obstacles"),
        ({"followers": 6, "seed": -1}, "seed"),
        ({"followers": 6.0}, "followers"),
    ],
)
def test_bad_values(kwargs, field):
    with pytest.raises(ScenarioError) as err:
        grid_scenario(**kwargs)
    assert err.value.field == field


def test_cli_writes_a_scenario_that_runs(tmp_path):
    runner = CliRunner()
    out = tmp_path / "g.toml"
    res = runner.invoke(main, ["scenario", "grid", "--followers", "6", "--seed", "3", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert tomllib.loads(out.read_text()) == grid_scenario(6, seed=3)
    res = runner.invoke(main, ["scenario", "grid", "-n", "6"])
    assert res.exit_code == 0 and tomllib.loads(res.output)["name"] == "grid-6"
    res = runner.invoke(main, ["scenario", "grid", "-n", "6", "--spacing", "2"])
    assert res.exit_code == 2 and "spacing" in res.output
    log = tmp_path / "g.mcap"
    res = runner.invoke(main, ["run", str(out), "--set", "duration=0.02", "-q", "-o", str(log)])
    assert res.exit_code == 0, res.output
    assert log.stat().st_size > 0


def test_a_fleet_beyond_the_limit_is_refused():
    with pytest.raises(ScenarioError, match="followers = 100000000: at most"):
        grid_scenario(100_000_000)

"""The runner's SafetyMonitor: same stop decisions and messages as the plain all-pairs test, at every call.

The monitor skips the plain test when a displacement bound proves that no crash is possible (see its
docstring). These tests drive it and :class:`PlainMonitor` (the plain test as it was, kept here as the
reference) with the same position sequences and require, call by call, the same outcome: no exception,
or a DivergenceError with the same text. The sequences include touching at exactly the limit (no stop:
the test is strict) and one ulp inside it, crossings between two calls, ties, non-finite positions,
fleets above the k-d tree size, carried-over margins, and the recorded trajectory of paper-sim1 with
limits placed at its closest approaches.
"""

from __future__ import annotations

import numpy as np
import pytest

from quadfleet.cosim import runner, safety
from quadfleet.cosim.runner import run_scenario
from quadfleet.cosim.safety import SafetyMonitor
from quadfleet.errors import DivergenceError
from quadfleet.scenarios.loader import load_scenario


class PlainMonitor:
    """The plain monitor: the (N, K) and upper-triangle broadcasts on every call."""

    def __init__(self, sc: dict):
        obs = sc["obstacles"]
        self.centers = np.array([o["center"] for o in obs], dtype=float).reshape(-1, 3)
        self.body = np.array([o["body_radius"] for o in obs], dtype=float)
        self.body2 = self.body**2
        self.pair_limit = 2.0 * float(sc["safety"]["vehicle_radius"])
        n = len(sc["fleet"]["initial_position"])
        self.iu = np.triu_indices(n, 1)
        self.check_pairs = self.pair_limit > 0 and len(self.iu[0]) > 0
        # what the step loop reads (cosim.recording.movement_watch): margins that never hold, so the loop
        # hands every point to this plain test
        self.reference = np.zeros((n, 3))
        self.margins = np.array([-np.inf, -np.inf])

    def check(self, t: float, p: np.ndarray) -> None:
        if len(self.centers):
            rel = p[:, None, :] - self.centers[None, :, :]
            d2 = (rel * rel).sum(-1)
            if (d2 < self.body2).any():
                j, k = map(int, np.argwhere(d2 < self.body2)[0])
                raise DivergenceError(
                    t,
                    f"follower {j + 1} crashed into obstacle {k + 1} "
                    f"(distance {np.sqrt(d2[j, k]):.3f} m < body radius {self.body[k]} m)",
                )
        if self.check_pairs:
            diff = p[self.iu[0]] - p[self.iu[1]]
            d2 = (diff * diff).sum(-1)
            m = int(d2.argmin())
            if d2[m] < self.pair_limit**2:
                i, j = int(self.iu[0][m]) + 1, int(self.iu[1][m]) + 1
                raise DivergenceError(
                    t, f"followers {i} and {j} collided (distance {np.sqrt(d2[m]):.3f} m < {self.pair_limit} m)"
                )


def scenario(n: int, obstacles=(), vehicle_radius: float = 0.25) -> dict:
    """The parts of a scenario the monitor reads: ``obstacles`` as (center, body_radius) pairs."""
    return {
        "obstacles": [{"center": list(c), "body_radius": float(b)} for c, b in obstacles],
        "safety": {"vehicle_radius": vehicle_radius},
        "fleet": {"initial_position": [[0.0, 0.0, 0.0]] * n},
    }


def outcome(monitor, t: float, p: np.ndarray) -> str | None:
    try:
        monitor.check(t, p)
    except DivergenceError as exc:
        return str(exc)
    return None


def compare(sc: dict, frames, h: float = 0.001) -> tuple[list[str | None], SafetyMonitor]:
    """Feed both monitors every frame (continuing after a stop); require equal outcomes call by call."""
    new, plain = SafetyMonitor(sc), PlainMonitor(sc)
    seen = []
    for k, p in enumerate(frames):
        p = np.array(p, dtype=float)
        got, want = outcome(new, k * h, p), outcome(plain, k * h, p)
        assert got == want, f"call {k}: monitor {got!r}, plain test {want!r}"
        seen.append(want)
    return seen, new


def approach(start: np.ndarray, end: np.ndarray, steps: int) -> list[np.ndarray]:
    """Frames moving linearly from ``start`` to ``end`` (both included), then holding ``end`` exactly."""
    w = np.linspace(0.0, 1.0, steps)[:, None, None]
    frames = list(start[None] + w * (end - start)[None])
    frames[-1] = end.copy()
    return frames


def test_pair_touching_exactly_at_the_limit_then_one_ulp_inside():
    # contact distance 2 r = 0.5, 0.5^2 = 0.25 exactly: at d = 0.5 the strict test does not stop
    sc = scenario(3, vehicle_radius=0.25)
    start = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 9.0, 0.0]])
    touch = start.copy()
    touch[1, 0] = 0.5
    inside = touch.copy()
    inside[1, 0] = np.nextafter(0.5, 0.0)
    frames = approach(start, touch, 400) + [touch, inside, touch, inside]  # calls 0-399, 400, ..., 403
    seen, mon = compare(sc, frames)
    assert seen[:401] == [None] * 401 and seen[402] is None
    assert seen[401].endswith("t = 0.401000 s: followers 1 and 2 collided (distance 0.500 m < 0.5 m)")
    assert seen[403].endswith("t = 0.403000 s: followers 1 and 2 collided (distance 0.500 m < 0.5 m)")
    assert mon.exact_pair_checks < 100  # the bound skipped most of the approach


def test_both_followers_closing_in_symmetrically():
    sc = scenario(2, vehicle_radius=0.25)
    start = np.array([[-1.5, 0.0, 0.0], [1.5, 0.0, 0.0]])
    touch = np.array([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]])  # difference exactly 0.5
    # 0.25 + (0.25 - 1 ulp) rounds to 0.5 (a tie, to even): two ulps give 0.5 - 1 ulp
    inside = np.array([[-0.25, 0.0, 0.0], [np.nextafter(np.nextafter(0.25, 0.0), 0.0), 0.0, 0.0]])
    seen, _ = compare(sc, approach(start, touch, 300) + [inside])
    assert seen[:300] == [None] * 300 and "followers 1 and 2 collided" in seen[300]


def test_obstacle_body_touched_exactly_then_one_ulp_inside():
    sc = scenario(2, obstacles=[((0.0, 0.0, 0.0), 0.5)], vehicle_radius=0.0)
    start = np.array([[3.0, 0.0, 0.0], [0.0, 7.0, 0.0]])
    touch = np.array([[0.5, 0.0, 0.0], [0.0, 7.0, 0.0]])
    inside = np.array([[np.nextafter(0.5, 0.0), 0.0, 0.0], [0.0, 7.0, 0.0]])
    seen, mon = compare(sc, approach(start, touch, 500) + [touch, inside])
    assert seen[:501] == [None] * 501
    assert seen[501].endswith(
        "t = 0.501000 s: follower 1 crashed into obstacle 1 (distance 0.500 m < body radius 0.5 m)"
    )
    assert mon.exact_obstacle_checks < 100 and mon.exact_pair_checks == 0


def test_crossing_between_calls_is_not_a_crash_landing_inside_is():
    # a follower that jumps through a body between two calls was outside at both: neither test stops
    sc = scenario(2, obstacles=[((10.0, 0.0, 0.0), 0.5)], vehicle_radius=0.1)
    a = np.array([[8.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    b = np.array([[12.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    c = np.array([[10.2, 0.1, 0.0], [0.0, 5.0, 0.0]])
    # followers swapping places through each other between calls: never closer than 0.2 at a call
    d = np.array([[0.0, 5.0, 0.0], [12.0, 0.0, 0.0]])
    seen, _ = compare(sc, [a, b, a, b, d, b, c])
    assert seen[:6] == [None] * 6 and "follower 1 crashed into obstacle 1" in seen[6]


def grazing_mismatches(seed: int, trials: int) -> int:
    """Calls where the monitor and the plain test disagree, over random grazing approaches.

    Each trial tests a follower at distance D from an obstacle (or two followers D apart), then moves it
    (them) straight in, to within a few ulps of the body radius (contact distance) on either side: the
    second call is decided by the bound, right at the edge of what its rounding slack covers.
    """
    rng = np.random.default_rng(seed)
    bad = 0
    for _ in range(trials):
        u = rng.normal(size=3)
        u /= np.sqrt(u @ u)
        c, b = rng.uniform(-50.0, 50.0, 3), rng.uniform(0.1, 2.0)
        land = b * (1.0 + int(rng.integers(-4, 5)) * 2.0**-53)
        far = c + 100.0
        frames = [np.array([c + (b + rng.uniform(1e-6, 0.2)) * u, far]), np.array([c + land * u, far])]
        sc = scenario(2, obstacles=[(c, b)], vehicle_radius=0.0)
        new, plain = SafetyMonitor(sc), PlainMonitor(sc)
        bad += sum(outcome(new, 0.0, p) != outcome(plain, 0.0, p) for p in frames)
        q, limit = rng.uniform(-50.0, 50.0, 3), rng.uniform(0.1, 1.0)
        d0, land = limit + rng.uniform(1e-6, 0.2), limit * (1.0 + int(rng.integers(-4, 5)) * 2.0**-53)
        frames = [np.array([q - 0.5 * d * u, q + 0.5 * d * u]) for d in (d0, land)]
        sc = scenario(2, vehicle_radius=0.5 * limit)
        new, plain = SafetyMonitor(sc), PlainMonitor(sc)
        bad += sum(outcome(new, 0.0, p) != outcome(plain, 0.0, p) for p in frames)
    return bad


def test_grazing_approaches_at_the_edge_of_the_rounding_slack():
    assert grazing_mismatches(1, 3000) == 0


def test_grazing_cases_reject_the_bound_without_its_slack(monkeypatch):
    # the same cases with the bound taken at face value (no slack): some crashes one ulp inside are missed
    # or some touches reported, so the cases above are sharp enough to test the slack
    monkeypatch.setattr(safety, "MONITOR_SLACK", 0.0)
    monkeypatch.setattr(safety, "MONITOR_TINY", 0.0)
    assert grazing_mismatches(1, 3000) > 0


def test_obstacle_reported_before_pairs_and_first_in_index_order():
    obstacles = [((0.0, 0.0, 0.0), 1.0), ((5.0, 0.0, 0.0), 1.0)]
    sc = scenario(4, obstacles=obstacles, vehicle_radius=0.5)
    safe = np.array([[0.0, 3.0, 0.0], [5.0, 3.0, 0.0], [0.0, -3.0, 0.0], [5.0, -3.0, 0.0]])
    both = np.array([[0.0, 3.0, 0.0], [5.0, 0.5, 0.0], [0.0, -0.5, 0.0], [5.0, 0.9, 0.0]])  # 2, 3, 4 inside
    seen, _ = compare(sc, [safe, safe, both])
    assert "follower 2 crashed into obstacle 2" in seen[2]


def test_ties_name_the_first_pair_in_index_order():
    for n in (4, SafetyMonitor.TREE_MIN_FOLLOWERS + 12):  # all-pairs and k-d tree forms
        grid = np.array([[3.0 * i, 0.0, 0.0] for i in range(n)])
        tied = grid.copy()
        tied[n - 1, 0] = tied[n - 2, 0] + 0.25  # the last two and the first two at 0.25 m
        tied[1, 0] = 0.25
        seen, _ = compare(scenario(n, vehicle_radius=0.2), [grid, tied])
        assert seen[1] is not None and "followers 1 and 2 collided (distance 0.250 m" in seen[1]


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_non_finite_positions_follow_the_plain_semantics():
    # a NaN row: the plain pair test's argmin picks the NaN and does not stop, even with a touching pair;
    # the obstacle test still stops for another follower inside a body
    for n in (4, SafetyMonitor.TREE_MIN_FOLLOWERS + 2):
        sc = scenario(n, obstacles=[((100.0, 0.0, 0.0), 1.0)], vehicle_radius=0.2)
        p = np.array([[3.0 * i, 0.0, 0.0] for i in range(n)])
        touching = p.copy()
        touching[1, 0] = 0.1
        nan = touching.copy()
        nan[n - 1] = np.nan
        inf = touching.copy()
        inf[n - 1, 1] = inf[n - 2, 1] = np.inf  # inf - inf = NaN in that pair
        crash = nan.copy()
        crash[2] = [100.5, 0.0, 0.0]
        seen, _ = compare(sc, [p, nan, p, nan, inf, touching, crash, p])
        assert seen[:5] == [None] * 5
        assert "followers 1 and 2 collided" in seen[5] and "follower 3 crashed into obstacle 1" in seen[6]
        assert seen[7] is None


def test_disabled_checks_never_stop():
    far = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # coincident followers, but no contact radius
    seen, mon = compare(scenario(2, vehicle_radius=0.0), [far] * 5)
    assert seen == [None] * 5 and mon.exact_pair_checks == 0 and mon.exact_obstacle_checks == 0
    seen, _ = compare(scenario(1, obstacles=[((0.0, 0.0, 0.0), 0.5)]), [np.zeros((1, 3)), np.ones((1, 3))])
    assert seen[0] is not None and seen[1] is None


@pytest.mark.parametrize("n", [2, 6, 16, 17, SafetyMonitor.TREE_MIN_FOLLOWERS + 1, 90])
def test_random_near_crash_walks_match_the_plain_test(n):
    """Fleets drifting together through a field of obstacles; limits set near the closest approaches."""
    rng = np.random.default_rng(1000 + n)
    side = int(np.ceil(n ** (1 / 3)))
    lattice = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    p0 = 1.2 * lattice + rng.normal(0.0, 0.05, (n, 3))
    steps = 600
    v = rng.normal(0.0, 2.0, (n, 3)) - 0.6 * (p0 - p0.mean(0))  # contracting, with random drift
    jolts = rng.normal(0.0, 0.002, (steps, n, 3))
    frames = [p0]
    for k in range(1, steps):
        frames.append(frames[-1] + 0.001 * v + jolts[k])
    frames = np.array(frames)
    # obstacles placed next to the path of some followers in the second half of the walk
    centers = frames[rng.integers(steps // 2, steps, 4), rng.integers(0, n, 4)] + rng.normal(0.0, 0.05, (4, 3))
    iu = np.triu_indices(n, 1)
    pair_d = np.sqrt(((frames[:, iu[0]] - frames[:, iu[1]]) ** 2).sum(-1)).min(1)
    obs_d = np.sqrt(((frames[:, :, None, :] - centers[None, None]) ** 2).sum(-1)).min(1).min(1)
    # limits crossed in about a tenth of the frames each
    radius = 0.5 * float(np.sort(pair_d)[steps // 10])
    body = float(np.sort(obs_d)[steps // 10])
    sc = scenario(n, obstacles=[(c, body) for c in centers], vehicle_radius=radius)
    seen, mon = compare(sc, frames)
    stops = [s for s in seen if s is not None]
    assert 0 < len(stops) < steps
    assert any("crashed into obstacle" in s for s in stops) and any("collided" in s for s in stops)


def test_paper_sim1_trajectory_with_limits_at_its_closest_approaches():
    """The recorded first 2 s of paper-sim1 (followers 1 and 6 close in to 2.27 m), contact limits
    placed at and around the closest pair distance it reaches, and a body radius at the distance the
    fleet would reach an obstacle placed on follower 3's path."""
    from quadfleet.cosim.builder import build_system
    from quadfleet.cosim.master import Master

    sc = load_scenario("paper-sim1", ["duration=2"])
    system = build_system(sc)
    master = Master(system)
    master.initialize(0.0)
    pos = system.components["plant"].outputs["position"]
    frames = [pos.copy()]
    for _ in range(2000):
        master.step()
        frames.append(pos.copy())
    frames = np.array(frames)
    iu = np.triu_indices(6, 1)
    diff = frames[:, iu[0]] - frames[:, iu[1]]
    d2 = (diff * diff).sum(-1).min(1)
    centre = frames[1500, 2] + np.array([0.0, 0.3, 0.0])
    rel = frames[:, 2] - centre
    o2 = (rel * rel).sum(-1).min()
    for k in (100, 900, 1700):
        limit = float(np.sqrt(np.sort(d2)[k]))
        for radius in (0.5 * limit, 0.5 * np.nextafter(limit, 0.0), 0.5 * np.nextafter(limit, 9.0)):
            for body in (float(np.sqrt(o2)), 0.0):
                obstacles = [(centre, body)] if body else []
                compare(scenario(6, obstacles, radius), frames)
    # and with the scenario's own limits nothing stops
    seen, mon = compare(sc, frames)
    assert seen == [None] * 2001 and mon.exact_pair_checks + mon.exact_obstacle_checks < 60


def test_run_stops_at_the_same_step_with_the_same_reason(tmp_path, monkeypatch):
    """End to end: a vehicle radius at which followers 1 and 6 touch during the first 0.5 s; the run with
    the plain monitor stops at the same step with the same reason and writes the same bytes."""
    sc = load_scenario("paper-sim1", ["duration=0.5", "safety.vehicle_radius=1.1435"])
    res = run_scenario(sc, tmp_path / "new.mcap", handle_signals=False)
    monkeypatch.setattr(runner, "SafetyMonitor", PlainMonitor)
    plain = run_scenario(sc, tmp_path / "plain.mcap", handle_signals=False)
    assert res.status == plain.status == "diverged"
    assert "followers 1 and 6 collided" in res.reason
    assert (res.reason, res.steps, res.t_end) == (plain.reason, plain.steps, plain.t_end)
    assert (tmp_path / "new.mcap").read_bytes() == (tmp_path / "plain.mcap").read_bytes()


def test_close_pairs_equal_the_all_pairs_broadcast():
    rng = np.random.default_rng(7)
    for n in (5, 16, 40, 200):
        p = rng.uniform(0.0, 0.8 * n ** (1 / 3), (n, 3))
        a, b, d2 = safety.close_pairs(p, 1.0)
        assert np.all(a < b)
        iu = np.triu_indices(n, 1)
        diff = p[iu[0]] - p[iu[1]]
        full = (diff * diff).sum(-1)
        index = {(i, j): m for m, (i, j) in enumerate(zip(*iu))}
        got = {(int(i), int(j)): x for i, j, x in zip(a, b, d2)}
        for (i, j), x in got.items():
            assert x == full[index[(i, j)]]  # bit for bit
        within = {(int(i), int(j)) for i, j, x in zip(*iu, full) if x <= 1.0}
        assert within <= set(got)  # every pair within the radius is a candidate

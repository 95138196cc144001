"""Metrics on series with known answers: closed-form fixed-time decay, planted minima, Remark 6 statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadfleet.analysis import metrics
from quadfleet.analysis.metrics import (
    convergence_time,
    formation_error_series,
    min_obstacle_distance,
    min_pair_separation,
    peak,
    per_obstacle_minima,
    population_statistics,
    residual,
    settling,
)
from quadfleet.components.sliding import settling_time_fixed_time

# ẋ = −a x^{3/2} − b x^{1/2} (p = 3/2, q = 1/2, so k = (p − q)/(1 − q) = 2) has the closed form
#   √x(t) = √(b/a) tan(θ0 − ½√(ab) t),  θ0 = atan(√(a x0 / b)),
# reaching 0 at T(x0) = 2 θ0 / √(ab); the time to fall from x0 to δ is T(x0) − T(δ).
A, B = 2.0, 3.0


def fixed_time_solution(t: np.ndarray, x0: float) -> np.ndarray:
    theta = math.atan(math.sqrt(A * x0 / B)) - 0.5 * math.sqrt(A * B) * t
    return np.where(theta > 0, (B / A) * np.tan(np.maximum(theta, 0.0)) ** 2, 0.0)


def time_to_zero(x: float) -> float:
    return 2.0 * math.atan(math.sqrt(A * x / B)) / math.sqrt(A * B)


def test_closed_form_solves_the_ode_and_matches_the_settling_time_formula():
    t = np.linspace(0.0, 0.5, 5001)
    x = fixed_time_solution(t, 4.0)
    dxdt = np.gradient(x, t)
    rhs = -A * x**1.5 - B * np.sqrt(x)
    assert np.max(np.abs(dxdt[5:-5] - rhs[5:-5])) < 1e-3 * np.max(np.abs(rhs))
    # the same T(x0) from the hypergeometric formula of components/sliding.py
    assert time_to_zero(4.0) == pytest.approx(settling_time_fixed_time(4.0, A, B, 1.5, 0.5), rel=1e-10)


@pytest.mark.parametrize("dt", [1e-3, 1e-2])
def test_convergence_time_of_the_fixed_time_decay(dt):
    t = np.arange(0.0, 3.0 + dt / 2, dt)
    x0s = [4.0, 9.0, 1.0]  # three followers: the slowest one (x0 = 9) sets T_c
    err = np.stack([fixed_time_solution(t, x0) for x0 in x0s], axis=1)
    delta = 0.1
    expected = time_to_zero(9.0) - time_to_zero(delta)
    t_grid = convergence_time(t, err, delta, window=2.5, interpolate=False)
    assert expected <= t_grid < expected + dt + 1e-12  # the first sample after the last one above δ
    t_lin = convergence_time(t, err, delta, window=2.5)
    assert t_lin == pytest.approx(expected, abs=0.02 * dt)  # linear interpolation of the last crossing
    assert t_lin <= t_grid


def test_enters_and_stays_ignores_a_crossing_that_comes_back():
    # piecewise linear: 1 -> crosses 0.1 at t = 0.9, rises back to 0.3 at 1.5, crosses 0.1 again at 2.5
    t = np.round(np.arange(0.0, 4.0001, 0.05), 10)
    e = np.interp(t, [0.0, 0.95, 1.5, 3.0, 4.0], [1.0, 0.05, 0.3, 0.0, 0.0])
    assert convergence_time(t, e, 0.1) == pytest.approx(2.5, abs=1e-12)
    assert convergence_time(t, e, 0.1, interpolate=False) == pytest.approx(2.5, abs=1e-12)  # 2.5 is a sample
    # with a window that ends inside the first dip, the first crossing is the answer
    assert convergence_time(t, e, 0.1, window=1.0) == pytest.approx(0.9, abs=1e-12)


def test_excursion_after_the_window_does_not_count_and_before_it_does():
    t = np.arange(0.0, 20.0001, 0.01)
    e = np.exp(-t)
    e[(t > 16.0) & (t < 17.0)] = 1.0  # an obstacle encounter after the 15 s window
    s = settling(t, e, 0.1, window=15.0)
    assert s.time == pytest.approx(math.log(10.0), abs=1e-4)
    assert s.window_complete and s.window_end == pytest.approx(15.0)
    assert settling(t, e, 0.1, window=18.0).time == pytest.approx(17.0, abs=0.011)


def test_never_settles_short_window_nan_and_already_settled():
    t = np.arange(0.0, 10.0001, 0.01)
    s = settling(t, np.full_like(t, 0.5), 0.1, window=15.0)
    assert s.time is None and "above the threshold" in s.reason
    assert not s.window_complete and s.window_end == pytest.approx(10.0)  # the log is shorter than the window
    e = np.exp(-t)
    e[-1] = np.nan
    assert settling(t, e, 0.1).time is None  # a non-finite last sample is not settled
    e = np.exp(-t)
    e[500] = np.nan  # a NaN in the middle counts as above δ
    assert convergence_time(t, e, 0.1, interpolate=False) == pytest.approx(t[501])
    assert convergence_time(t + 2.0, np.full_like(t, 0.01), 0.1) == pytest.approx(2.0)  # below from the start
    assert settling(np.array([]), np.array([]), 0.1).time is None


def test_hold_time_tells_a_dip_at_the_end_of_the_window_from_convergence():
    """E = (1 - cos t) / 2 oscillates across δ = 0.1 (within it while |t - 2πk| < acos 0.8); a 13 s
    window ends inside the dip around 4π, which without a hold would be "convergence" at 4π - acos 0.8."""
    t = np.arange(0.0, 20.0001, 0.001)
    e = 0.5 * (1.0 - np.cos(t))
    dip = 4.0 * math.pi - math.acos(0.8)
    assert settling(t, e, 0.1, window=13.0).time == pytest.approx(dip, abs=1e-6)
    assert settling(t, e, 0.1, window=13.0, hold=1.0).time == pytest.approx(dip, abs=1e-6)  # held 1.077 s
    s = settling(t, e, 0.1, window=13.0, hold=2.0 * math.pi)
    assert s.time is None and "not shown to converge" in s.reason and "last 1.077 s" in s.reason
    # an error that converged long before the window ends is not affected
    t2 = np.arange(0.0, 15.0001, 0.01)
    c = np.exp(-t2)
    assert settling(t2, c, 0.1, window=15.0, hold=2.0 * math.pi).time == settling(t2, c, 0.1, window=15.0).time
    # within δ throughout a window shorter than the hold: not shown to have converged
    assert settling(t2, np.full_like(t2, 0.01), 0.1, window=5.0, hold=6.0).time is None


def test_residual_is_the_max_over_the_interval():
    t = np.arange(0.0, 15.0001, 0.5)
    e = np.where(t >= 10.0, 1e-4 * (1 + np.cos(t)), 1.0)
    assert residual(t, e, 10.0, 15.0) == pytest.approx(np.max(1e-4 * (1 + np.cos(t[t >= 10.0]))))
    assert residual(t, e, 20.0, 30.0) is None


def test_formation_error_series_matches_the_definition():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(7, 4, 3))
    p0 = rng.normal(size=(7, 3))
    D = rng.normal(size=(4, 3))
    xi = formation_error_series(p, p0, D)
    for k in range(7):
        for j in range(4):
            assert np.allclose(xi[k, j], p[k, j] - p0[k] - D[j])


def _linear_pass_positions(t: np.ndarray) -> np.ndarray:
    """Four followers; 2 and 4 pass each other with closest approach 0.8 m at t = 3 (planted minimum)."""
    n = len(t)
    p = np.zeros((n, 4, 3))
    p[:, 0] = [0.0, 0.0, 0.0]
    p[:, 1, 0] = 10.0 + (t - 3.0)
    p[:, 1, 1] = 20.0
    p[:, 2] = [-20.0, 0.0, 5.0]
    p[:, 3, 0] = 10.0 - (t - 3.0)
    p[:, 3, 1] = 20.8
    return p


def test_min_pair_separation_planted_minimum(monkeypatch):
    t = np.arange(0.0, 6.0001, 0.01)
    p = _linear_pass_positions(t)
    m = min_pair_separation(t, p)
    assert m.value_m == pytest.approx(0.8, abs=1e-12)
    assert m.pair == (2, 4) and m.time_s == pytest.approx(3.0)
    assert m.to_dict() == {"value_m": m.value_m, "pair": [2, 4], "time_s": m.time_s}
    monkeypatch.setattr(metrics, "BLOCK", 7)  # the block loop gives the same answer
    assert min_pair_separation(t, p) == m


def test_min_pair_separation_equals_brute_force_and_skips_nan():
    rng = np.random.default_rng(2)
    t = np.arange(50) * 0.1
    p = rng.normal(scale=3.0, size=(50, 5, 3))
    p[10, 2] = np.nan
    best = (np.inf, None, None)
    for k in range(50):
        for i in range(5):
            for j in range(i + 1, 5):
                d = np.linalg.norm(p[k, i] - p[k, j])
                if np.isfinite(d) and d < best[0]:
                    best = (d, (i + 1, j + 1), t[k])
    m = min_pair_separation(t, p)
    assert m.value_m == pytest.approx(best[0]) and m.pair == best[1] and m.time_s == pytest.approx(best[2])
    assert min_pair_separation(t, p[:, :1]) is None


def test_min_obstacle_distance_planted_pass():
    t = np.arange(0.0, 100.0001, 0.01)
    p = np.zeros((len(t), 3, 3))
    p[:, :, 1] = 2.5 * t[:, None]
    p[:, 0, 0] = 5.0
    p[:, 1, 0] = 0.7  # follower 2 passes 0.7 m from obstacle 2's centre at t = 40 (y = 100)
    p[:, 2, 0] = -3.0
    centers = np.array([[10.0, 50.0, 0.0], [0.0, 100.0, 0.0], [0.0, 500.0, 0.0]])
    m = min_obstacle_distance(t, p, centers)
    assert (m.value_m, m.follower, m.obstacle) == (pytest.approx(0.7), 2, 2)
    assert m.time_s == pytest.approx(40.0)
    per = per_obstacle_minima(t, p, centers)
    assert [o.obstacle for o in per] == [1, 2, 3]
    assert per[0].value_m == pytest.approx(5.0) and per[0].follower == 1 and per[0].time_s == pytest.approx(20.0)
    assert per[2].value_m == pytest.approx(math.hypot(500.0 - 250.0, 0.7)) and per[2].follower == 2
    assert min_obstacle_distance(t, p, np.zeros((0, 3))) is None


def test_peak_with_follower_time_and_start():
    t = np.arange(0.0, 10.0001, 0.1)
    thrust = np.full((len(t), 3), 9.8)
    thrust[0, 1] = 2800.0
    thrust[60, 2] = -15.0  # magnitudes count
    assert peak(t, thrust) == metrics.Peak(2800.0, 2, 0.0)
    assert peak(t, thrust, start=1.0) == metrics.Peak(15.0, 3, pytest.approx(6.0))
    torque = np.zeros((len(t), 2, 3))
    torque[30, 0] = [3.0, 4.0, 0.0]
    assert peak(t, torque).value == pytest.approx(5.0) and peak(t, torque).follower == 1


def test_population_statistics_divides_by_n():
    s = population_statistics([1.0, 2.0, 3.0, 4.0])
    assert s.mean == 2.5
    assert s.variance == pytest.approx(1.25)  # not the sample variance 1.6667
    assert (s.n, s.failures, s.min, s.max) == (4, 0, 1.0, 4.0)
    s = population_statistics([4.7, None, 4.9, math.nan, 4.8])
    assert s.n == 3 and s.failures == 2
    assert s.mean == pytest.approx(4.8) and s.variance == pytest.approx(0.02 / 3)
    empty = population_statistics([None])
    assert empty.failures == 1 and math.isnan(empty.mean)


@pytest.mark.parametrize("value, n", [(3.3, 3), (4.7, 20), (0.1, 7), (16.01, 100), (1.1, 20)])
def test_population_statistics_of_equal_values_is_exact(value, n):
    # the rounded mean of these is off by an ulp (3.3 x 3 -> 3.2999999999999994), and the plain two-pass
    # variance around it is 1.97e-31 instead of 0: equal values must give the value and exactly 0
    s = population_statistics([value] * n + [None])
    assert (s.n, s.failures, s.mean, s.variance, s.min, s.max) == (n, 1, value, 0.0, value, value)


def test_population_statistics_corrected_two_pass_on_known_numbers():
    # a large offset with a small spread: 1e9 + (1, 2, 3, 4) has variance exactly 1.25 (= that of 1..4)
    s = population_statistics([1e9 + 1.0, 1e9 + 2.0, 1e9 + 3.0, 1e9 + 4.0])
    assert s.mean == 1e9 + 2.5 and s.variance == 1.25
    # two values a, b: variance (b - a)^2 / 4; 0.1 and 0.3 -> 0.01 (to rounding of the inputs)
    s = population_statistics([0.1, 0.3])
    assert s.variance == pytest.approx(0.01, rel=1e-14) and s.mean == pytest.approx(0.2, rel=1e-15)
    assert s.min <= s.mean <= s.max

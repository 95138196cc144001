"""The avoidance barrier of eq. (5) and the connectivity barrier (components/barrier.py), called with floats.

The closed forms are evaluated in exact rational arithmetic at the very float arguments (``Fraction``), so
the laws are held to a few ulps everywhere in the band, also where ``d`` is within a hair of a radius
and the differences of squares cancel.
"""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np
import pytest
from helpers.laws import arr, num, tup

from quadfleet.components import barrier as br

BANDS = [(1.5, 2.5), (1.0, 3.0), (0.3, 0.7), (2.0, 2.2)]


def exact_barrier(d: float, r: float, R: float) -> float:
    """B(d; r, R) = 4 (R^2 - r^2)(R^2 - d^2) / (d^2 - r^2)^3 on r < d < R, 0 elsewhere, correctly rounded."""
    d, r, R = Fraction(d), Fraction(r), Fraction(R)
    if not r < d < R:
        return 0.0
    return float(4 * (R * R - r * r) * (R * R - d * d) / (d * d - r * r) ** 3)


def exact_slope(d: float, r: float, R: float) -> float:
    """dB/dd = -8 d (R^2 - r^2)(3 R^2 - r^2 - 2 d^2) / (d^2 - r^2)^4 on the band, 0 elsewhere."""
    d, r, R = Fraction(d), Fraction(r), Fraction(R)
    if not r < d < R:
        return 0.0
    return float(-8 * d * (R * R - r * r) * (3 * R * R - r * r - 2 * d * d) / (d * d - r * r) ** 4)


def exact_connectivity(d: float, r: float, R: float) -> tuple[float, float]:
    """B~(d) = 4 (R^2 - r^2)(d^2 - r^2) / (R^2 - d^2)^3 for d > r (0 below) and its slope."""
    d, r, R = Fraction(d), Fraction(r), Fraction(R)
    if d <= r:
        return 0.0, 0.0
    K = R * R - r * r
    value = 4 * K * (d * d - r * r) / (R * R - d * d) ** 3
    slope = 8 * d * K * (R * R + 2 * d * d - 3 * r * r) / (R * R - d * d) ** 4
    return float(value), float(slope)


def near_radii(r: float, R: float) -> list[float]:
    """Distances across the band, down to a hair from either radius."""
    inner = [r * (1 + 1e-6), r + 1e-3, r * (1 + 1e-9), r * (1 + 1e-12), math.nextafter(r, R), r + 1e-8]
    outer = [R * (1 - 1e-6), R - 1e-3, R * (1 - 1e-9), math.nextafter(R, r)]
    return inner + list(np.linspace(r, R, 23)[1:-1]) + outer


def band_interior(r: float, R: float, n: int = 9) -> np.ndarray:
    return np.linspace(r + 0.05 * (R - r), R - 0.05 * (R - r), n)


# --- eq. (5) ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("r, R", BANDS)
def test_barrier_is_its_closed_form_across_the_band_and_at_the_radii(r, R):
    for d in near_radii(r, R):
        want = exact_barrier(d, r, R)
        assert want > 0.0
        assert num(br.barrier(d, r, R)) == pytest.approx(want, rel=1e-14), d


@pytest.mark.parametrize("r, R", BANDS)
def test_barrier_slope_is_its_closed_form_across_the_band_and_at_the_radii(r, R):
    for d in near_radii(r, R):
        assert num(br.barrier_slope(d, r, R)) == pytest.approx(exact_slope(d, r, R), rel=1e-14), d


@pytest.mark.parametrize("r, R", BANDS)
def test_barrier_is_zero_outside_the_band(r, R):
    for d in (0.0, 0.5 * r, math.nextafter(r, 0.0), r, R, math.nextafter(R, 2 * R), 2.0 * R, 1e3):
        assert num(br.barrier(d, r, R)) == 0.0
        assert num(br.barrier_slope(d, r, R)) == 0.0
        assert num(br.potential(d, r, R)) == 0.0


@pytest.mark.parametrize(
    "d, expected",
    [(2.4, 0.181), (2.2, 1.30), (2.0, 6.72), (1.8, 49.6), (1.7, 205.0), (1.6, 1982.0), (1.55, 1.74e4), (1.52, 2.86e5)],
)
def test_barrier_table_of_the_obstacle_band(d, expected):
    """B(d; 1.5, 2.5) to the three digits of the table."""
    assert num(br.barrier(d, 1.5, 2.5)) == pytest.approx(expected, rel=5e-3)


@pytest.mark.parametrize(
    "d, expected, half_unit",
    [(2.4, 0.0007, 5e-5), (2.2, 0.004, 5e-4), (2.0, 0.020, 5e-4), (1.8, 0.134, 5e-4), (1.7, 0.52, 5e-3),
     (1.6, 4.76, 5e-3), (1.55, 40.4, 5e-2), (1.52, 652.0, 0.5)],
)  # fmt: skip
def test_barrier_force_row_of_the_table(d, expected, half_unit):
    """The force row f B(d) d with f = 0.0015, to the printed digits."""
    assert 0.0015 * num(br.barrier(d, 1.5, 2.5)) * d == pytest.approx(expected, abs=half_unit)


def test_barrier_by_hand():
    # B(2; 1.5, 2.5) = 4 (6.25 - 2.25)(6.25 - 4) / (4 - 2.25)^3 = 36 / 5.359375
    assert num(br.barrier(2.0, 1.5, 2.5)) == pytest.approx(36.0 / 5.359375, rel=1e-15)
    # B'(2) = -8 * 2 * 4 * (18.75 - 2.25 - 8) / 1.75^4 = -544 / 9.37890625
    assert num(br.barrier_slope(2.0, 1.5, 2.5)) == pytest.approx(-544.0 / 9.37890625, rel=1e-15)


@pytest.mark.parametrize("r, R", BANDS)
def test_barrier_slope_is_the_derivative(r, R):
    for d in band_interior(r, R):
        h = 1e-7 * d
        fd = (num(br.barrier(d + h, r, R)) - num(br.barrier(d - h, r, R))) / (2 * h)
        assert num(br.barrier_slope(d, r, R)) == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize("r, R", BANDS)
def test_potential_has_slope_minus_d_times_the_barrier(r, R):
    """V(d) = ((R^2 - d^2) / (d^2 - r^2))^2: dV/dd = -d B(d), V(R) = 0."""
    for d in band_interior(r, R):
        dF, rF, RF = Fraction(d), Fraction(r), Fraction(R)
        want = float(((RF * RF - dF * dF) / (dF * dF - rF * rF)) ** 2)
        assert num(br.potential(d, r, R)) == pytest.approx(want, rel=1e-14)
        h = 1e-7 * d
        fd = (num(br.potential(d + h, r, R)) - num(br.potential(d - h, r, R))) / (2 * h)
        assert fd == pytest.approx(-d * num(br.barrier(d, r, R)), rel=1e-6)
    assert num(br.potential(math.nextafter(R, r), r, R)) == pytest.approx(0.0, abs=1e-12)


# --- near the inner radius: the floor ----------------------------------------------------------------
def floored(d, r, R, fraction, tangent):
    B, dB = br.floored_barrier(d, r, R, br.BarrierFloor(fraction, tangent))
    return num(B), num(dB)


@pytest.mark.parametrize("fraction", [0.05, 0.1, 0.3])
def test_constant_floor_holds_the_barrier_below_it(fraction):
    r, R = 1.5, 2.5
    edge = r + fraction * (R - r)
    frozen = num(br.barrier(edge, r, R))
    for d in (0.0, 0.5, r, r + 1e-9, 0.5 * (r + edge), math.nextafter(edge, 0.0)):
        assert floored(d, r, R, fraction, 0.0) == (frozen, 0.0)
    for d in (edge, edge + 1e-6, 2.0, 2.4, R, 3.0):
        assert floored(d, r, R, fraction, 0.0) == (num(br.barrier(d, r, R)), num(br.barrier_slope(d, r, R)))


@pytest.mark.parametrize("r, R", BANDS)
@pytest.mark.parametrize("fraction", [0.02, 0.05, 0.3])
def test_tangent_floor_continues_along_the_tangent(r, R, fraction):
    """Below the floor B(d_f) + B'(d_f) (d - d_f) with slope B'(d_f), from the exact closed forms; it keeps
    growing as d falls (also inside r) and meets the printed function at d_f with its slope (C1)."""
    edge = r + fraction * (R - r)
    B0, S0 = exact_barrier(edge, r, R), exact_slope(edge, r, R)
    below = [0.0, 0.5 * r, r, r * (1 + 1e-9), 0.5 * (r + edge), math.nextafter(edge, 0.0)]
    values = []
    for d in below:
        B, dB = floored(d, r, R, fraction, 1.0)
        assert B == pytest.approx(B0 + S0 * (d - edge), rel=1e-13)
        assert dB == pytest.approx(S0, rel=1e-13)
        values.append(B)
    assert all(a > b for a, b in zip(values, values[1:])) and values[-1] >= B0
    for d in (edge, math.nextafter(edge, R), 0.5 * (edge + R), math.nextafter(R, r), R, 2 * R):
        assert floored(d, r, R, fraction, 1.0) == (num(br.barrier(d, r, R)), num(br.barrier_slope(d, r, R)))


@pytest.mark.parametrize("r, R", BANDS)
@pytest.mark.parametrize("tangent", [0.0, 1.0])
def test_floored_barrier_is_the_closed_form_down_to_its_floor(r, R, tangent):
    """At and above a floor a hair above r (1e-9 of the band) the barrier is eq. (5) to a few ulps."""
    fraction = 1e-9
    edge = r + fraction * (R - r)
    for d in [edge, edge * (1 + 1e-12), edge * (1 + 1e-9), r * (1 + 1e-6), r + 1e-3, *band_interior(r, R)]:
        B, dB = floored(d, r, R, fraction, tangent)
        assert B == pytest.approx(exact_barrier(d, r, R), rel=1e-13)
        assert dB == pytest.approx(exact_slope(d, r, R), rel=1e-13)


@pytest.mark.parametrize("tangent", [0.0, 1.0])
def test_floor_zero_is_the_printed_function(tangent):
    """Fraction 0 is eq. (5) as printed in both modes, 0 inside r included."""
    r, R = 1.5, 2.5
    for d in [0.0, 1.0, r, *near_radii(r, R), R, 3.0]:
        assert floored(d, r, R, 0.0, tangent) == (num(br.barrier(d, r, R)), num(br.barrier_slope(d, r, R)))


# --- one pair's avoidance vector -----------------------------------------------------------------------
def term(rel_p, rel_v, r=1.5, R=2.5, fraction=0.1, tangent=0.0) -> tuple[np.ndarray, np.ndarray]:
    a, b = br.barrier_term(tup(rel_p), tup(rel_v), r, R, br.BarrierFloor(fraction, tangent))
    return arr(a), arr(b)


def test_barrier_term_is_B_times_the_relative_position():
    rng = np.random.default_rng(3)
    for _ in range(10):
        rel = rng.normal(size=3)
        rel *= rng.uniform(1.0, 3.0) / np.linalg.norm(rel)
        B, _ = br.floored_barrier(float(np.linalg.norm(rel)), 1.5, 2.5, br.BarrierFloor(0.1, 0.0))
        np.testing.assert_allclose(term(rel, (0.0, 0.0, 0.0))[0], num(B) * rel, rtol=1e-15)
    np.testing.assert_array_equal(term((3.0, 0.0, 0.0), (1.0, 1.0, 1.0))[0], 0.0)  # outside the band


def test_barrier_term_rate_is_the_time_derivative_along_a_moving_pair():
    """d/dt [B(|x(t)|) x(t)] for x(t) = x0 + t u, in the band, below the floor (held or along the tangent),
    and out of the band."""
    dt = 1e-7
    cases = [
        ([2.0, 0.3, -0.2], [-0.5, 0.1, 0.2]),  # in the band, closing in
        ([0.4, 1.6, 0.5], [0.2, -0.4, -0.3]),  # close to the floor (1.6 m)
        ([0.3, 0.2, 1.4], [1.0, 0.5, -0.2]),  # below the floor: B frozen, the rate B u
        ([0.0, 0.0, 2.45], [0.3, 0.0, 1.0]),  # near the outer radius, leaving
    ]
    for (x0, u), tangent in itertools.product(cases, (0.0, 1.0)):
        x0, u = np.array(x0), np.array(u)
        fd = (term(x0 + dt * u, u, tangent=tangent)[0] - term(x0 - dt * u, u, tangent=tangent)[0]) / (2 * dt)
        rate = term(x0, u, tangent=tangent)[1]
        assert np.abs(rate).max() > 0.0
        np.testing.assert_allclose(rate, fd, rtol=1e-6, atol=1e-9 * np.abs(rate).max())


def test_barrier_term_of_coincident_points_is_finite():
    value, rate = term((0.0, 0.0, 0.0), (1.0, -2.0, 0.5))
    np.testing.assert_array_equal(value, 0.0)
    B = num(br.barrier(1.6, 1.5, 2.5))
    np.testing.assert_allclose(rate, B * np.array([1.0, -2.0, 0.5]), rtol=1e-15)


# --- the connectivity barrier --------------------------------------------------------------------------
@pytest.mark.parametrize("r, R", BANDS)
def test_connectivity_barrier_is_its_closed_form(r, R):
    clamp = 1e-9  # the ceiling a hair below R, where the barrier is largest
    ceiling = R - clamp * (R - r)
    for d in [*near_radii(r, R)[:-1], ceiling, math.nextafter(ceiling, r)]:
        B, dB = br.connectivity_barrier(d, r, R, clamp)
        want_B, want_dB = exact_connectivity(d, r, R)
        assert num(B) == pytest.approx(want_B, rel=1e-14), d
        assert num(dB) == pytest.approx(want_dB, rel=1e-14), d
    for d in (0.0, 0.5 * r, r):
        assert [num(x) for x in br.connectivity_barrier(d, r, R, clamp)] == [0.0, 0.0]


def test_connectivity_barrier_slope_and_clamp():
    r, R, clamp = 1.5, 3.0, 0.1
    ceiling = R - clamp * (R - r)
    for d in np.linspace(1.6, ceiling - 0.01, 9):
        h = 1e-7 * d
        value = lambda x: num(br.connectivity_barrier(x, r, R, clamp)[0])
        fd = (value(d + h) - value(d - h)) / (2 * h)
        assert num(br.connectivity_barrier(d, r, R, clamp)[1]) == pytest.approx(fd, rel=1e-6)
    frozen = num(br.connectivity_barrier(ceiling, r, R, clamp)[0])
    assert frozen == pytest.approx(exact_connectivity(ceiling, r, R)[0], rel=1e-14)
    for d in (math.nextafter(ceiling, R), 2.9, R, 4.0, 100.0):
        B, dB = br.connectivity_barrier(d, r, R, clamp)
        assert num(B) == frozen and num(dB) == 0.0


def test_connectivity_term_rate_is_the_time_derivative():
    r, R, clamp = 1.5, 3.0, 0.1
    dt = 1e-7
    for x0, u in (([2.0, 0.3, -0.2], [0.5, 0.1, 0.2]), ([0.4, 2.4, 0.5], [0.2, -0.4, -0.3])):
        x0, u = np.array(x0), np.array(u)
        f = lambda x, u=u: arr(br.connectivity_term(tup(x), tup(u), r, R, clamp)[0])
        fd = (f(x0 + dt * u) - f(x0 - dt * u)) / (2 * dt)
        value, rate = (arr(a) for a in br.connectivity_term(tup(x0), tup(u), r, R, clamp))
        B = exact_connectivity(float(np.linalg.norm(x0)), r, R)[0]
        np.testing.assert_allclose(value, B * x0, rtol=1e-14)
        np.testing.assert_allclose(rate, fd, rtol=1e-6, atol=1e-9 * np.abs(rate).max())

"""The avoidance barrier of eq. (5), its derivative, and the velocity-level avoidance term of one pair.

    B(d; r, R)  = 4 (R^2 - r^2)(R^2 - d^2) / (d^2 - r^2)^3     on r < d < R, 0 elsewhere      (eq. 5)
    B'(d; r, R) = -8 d (R^2 - r^2)(3 R^2 - r^2 - 2 d^2) / (d^2 - r^2)^4

Every difference of squares is evaluated as a product, ``d^2 - r^2 = (d - r)(d + r)`` (and
``3 R^2 - r^2 - 2 d^2 = (R^2 - r^2) + 2 (R^2 - d^2)``): ``d - r`` is exact where it is small, so the
barrier keeps full relative accuracy a hair from either radius, where ``d * d - r * r`` would cancel
(a relative error of ``1e-16 r^2 / (d^2 - r^2)``, cubed: 1e-10 at d = r (1 + 1e-6), tens of percent one ulp above r).

The printed integral of B does not exist and the printed division by the velocity is singular, so the
avoidance acts through the velocity-level vector ``B(|r|) r`` of each pair and its exact time derivative
(docs/deviations.md). Below the floor ``d_f = r + fraction (R - r)`` (:class:`BarrierFloor`) the barrier
continues along its tangent at ``d_f`` (it keeps growing, linearly, as ``d`` falls, and stays finite and
active inside ``r``) or holds its value at ``d_f``; ``fraction = 0`` is the printed function.

The connectivity barrier of the attraction term (the mirror image: zero below ``r``, unbounded at the
communication radius ``R``) is ``B~(d) = 4 (R^2 - r^2)(d^2 - r^2) / (R^2 - d^2)^3``, evaluated at
``min(d, R - fraction (R - r))``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components.kernel import law, select
from quadfleet.components.vec import add3, dot3, scale3


@law
def barrier(d, r, R):
    """``B(d; r, R)`` of eq. (5) on ``r < d < R``, 0 elsewhere."""
    inside = np.logical_and(d > r, d < R)
    base = select(inside, (d - r) * (d + r), 1.0)
    return select(inside, 4.0 * ((R - r) * (R + r)) * ((R - d) * (R + d)) / (base * base * base), 0.0)


@law
def barrier_slope(d, r, R):
    """``dB/dd`` on ``r < d < R``, 0 elsewhere."""
    inside = np.logical_and(d > r, d < R)
    base = select(inside, (d - r) * (d + r), 1.0)
    K = (R - r) * (R + r)
    return select(inside, -8.0 * d * K * (K + 2.0 * ((R - d) * (R + d))) / (base * base) ** 2, 0.0)


class BarrierFloor(NamedTuple):
    """Where and how the barrier leaves eq. (5) near its inner radius ``r``."""

    fraction: float  # the floor d_f = r + fraction (R - r); 0: the printed barrier
    tangent: float  # 1: continue along the tangent at d_f below it; 0: hold B(d_f) there (slope 0)


@law
def floored_barrier(d, r, R, floor: BarrierFloor):
    """``(B, dB/dd)``: eq. (5) at or above ``d_f = r + fraction (R - r)``; below it
    ``B(d_f) + tangent B'(d_f) (d - d_f)`` with slope ``tangent B'(d_f)``."""
    edge = r + floor.fraction * (R - r)
    below = d < edge
    d_eff = select(below, edge, d)
    slope = barrier_slope(d_eff, r, R)
    return barrier(d_eff, r, R) + floor.tangent * slope * (d - d_eff), select(below, floor.tangent * slope, slope)


@law
def barrier_term(rel_p, rel_v, r, R, floor: BarrierFloor):
    """One pair's avoidance vector ``B(|rel_p|) rel_p`` and its time derivative.

    ``rel_p`` = p_j - c (an obstacle centre or another vehicle), ``rel_v`` its rate; the derivative is
    ``B rel_v + (B'/d) (rel_p . rel_v) rel_p``.
    """
    d = np.sqrt(dot3(rel_p, rel_p))
    B, dB = floored_barrier(d, r, R, floor)
    radial = dB / select(d > 0.0, d, 1.0) * dot3(rel_p, rel_v)
    return scale3(B, rel_p), add3(scale3(B, rel_v), scale3(radial, rel_p))


@law
def connectivity_barrier(d, r, R, clamp: float):
    """``(B~, dB~/dd)``: ``4 (R^2 - r^2)(d^2 - r^2) / (R^2 - d^2)^3`` for ``d > r`` (0 below), at
    ``min(d, R - clamp (R - r))``; ``dB~/dd = 8 d (R^2 - r^2)(R^2 + 2 d^2 - 3 r^2) / (R^2 - d^2)^4``, 0 where
    the clamp acts. ``clamp`` in (0, 1): the barrier is infinite at ``R``."""
    ceiling = R - clamp * (R - r)
    clamped = d > ceiling
    de = select(clamped, ceiling, d)
    active = de > r
    K = (R - r) * (R + r)
    w = (R - de) * (R + de)
    above = (de - r) * (de + r)
    B = select(active, 4.0 * K * above / (w * w * w), 0.0)
    slope = 8.0 * de * K * (K + 2.0 * above) / (w * w * w * w)
    return B, select(np.logical_and(active, np.logical_not(clamped)), slope, 0.0)


@law
def connectivity_term(rel_p, rel_v, r, R, clamp: float):
    """One neighbour pair's attraction vector ``B~(|rel_p|) rel_p`` and its time derivative."""
    d = np.sqrt(dot3(rel_p, rel_p))
    B, dB = connectivity_barrier(d, r, R, clamp)
    radial = dB / select(d > 0.0, d, 1.0) * dot3(rel_p, rel_v)
    return scale3(B, rel_p), add3(scale3(B, rel_v), scale3(radial, rel_p))


@law
def potential(d, r, R):
    """``V(d) = ((R^2 - d^2)/(d^2 - r^2))^2`` on ``(r, R)``, 0 for ``d >= R``: ``dV/dd = -d B(d)``."""
    inside = np.logical_and(d > r, d < R)
    base = select(inside, (d - r) * (d + r), 1.0)
    return select(inside, ((R - d) * (R + d) / base) ** 2, 0.0)

"""Simulation II initial states: the seeded draws every method of a Monte Carlo study shares.

Per run and follower j:

- position ``p_j(0) = p_j^nominal + u_j``, ``u_j ~ U[−0.5, 0.5]³`` (independent per axis);
- attitude ``q_j ~ U[−1/3, 1/3]³`` (the vector part), ``η_j = √(1 − ‖q_j‖²)``: a unit quaternion
  ``[q1 q2 q3 η]`` (scalar last, as everywhere in quadfleet) by construction, with η ∈ [√(2/3), 1]
  exactly as the paper prints (‖q_j‖² ≤ 3·(1/3)² = 1/3), rotation angles up to 70.5°. Not renormalised:
  the vector part stays exactly as drawn.

Draw order (fixed, part of the reproducibility contract): one ``numpy.random.Generator(PCG64(seed))``
for the whole study; for run 1, 2, ..., R in turn: first the position offsets of all followers
(follower 1 x, y, z, then follower 2, ...: an (N, 3) array in C order), then the quaternion vector
parts in the same order. Runs are drawn one after the other, so the first R runs of a larger study are
the R runs of a smaller one with the same seed. The same draws are used for every method (common random
numbers: the methods are compared on identical initial states).

Velocities and body rates are not drawn (v(0) = ω(0) = 0 in the paper; the scenario's values are kept).

:class:`LazyDraws` gives the same draws run by run without computing the others: every draw is one
64-bit output of the PCG64 stream (a uniform double), so run r's draws start 6 N outputs into the
stream per earlier run, and ``PCG64.advance`` jumps there. A study of 100,000 runs holds none of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: half width of the uniform position perturbation per axis (m), the paper's ±0.5 m
POSITION_HALF_WIDTH = 0.5
#: half width of the uniform draw of each quaternion vector component: η ∈ [√(2/3), 1] as printed
VECTOR_HALF_WIDTH = 1.0 / 3.0
GENERATOR = "numpy.random.Generator(PCG64(seed))"
DRAW_ORDER = (
    "for each run in turn: position offsets (N x 3, follower by follower, x y z), "
    "then quaternion vector parts (N x 3, follower by follower, q1 q2 q3); eta = sqrt(1 - |q|^2)"
)


def quaternion_from_vector_part(v: np.ndarray) -> np.ndarray:
    """[q1 q2 q3 η] with η = √(1 − ‖q‖²) ≥ 0 for vector parts ``v`` (..., 3) of norm ≤ 1."""
    v = np.asarray(v, dtype=float)
    s = (v * v).sum(axis=-1)
    if np.any(s > 1.0):
        raise ValueError("a quaternion vector part has norm > 1")
    return np.concatenate([v, np.sqrt(1.0 - s)[..., None]], axis=-1)


@dataclass(frozen=True)
class InitialStateDraws:
    """The draws of a study: R runs of N followers (arrays indexed [run, follower, component])."""

    seed: int
    nominal_position: np.ndarray  # (N, 3) m
    position_offset: np.ndarray  # (R, N, 3) m
    quaternion: np.ndarray  # (R, N, 4) [q1 q2 q3 η]
    position_half_width: float = POSITION_HALF_WIDTH
    vector_half_width: float = VECTOR_HALF_WIDTH

    @property
    def runs(self) -> int:
        return self.position_offset.shape[0]

    @property
    def followers(self) -> int:
        return self.position_offset.shape[1]

    @property
    def initial_position(self) -> np.ndarray:
        """p_j(0) = p_j^nominal + u_j, (R, N, 3)."""
        return self.nominal_position[None, :, :] + self.position_offset

    def run(self, r: int) -> tuple[np.ndarray, np.ndarray]:
        """(position offset (N, 3), quaternion (N, 4)) of run ``r`` (0-based)."""
        return self.position_offset[r], self.quaternion[r]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record of the draws (floats written with full precision round-trip exactly)."""
        pos = self.initial_position
        return {
            "seed": self.seed,
            "generator": GENERATOR,
            "numpy": np.__version__,
            "order": DRAW_ORDER,
            "position_half_width_m": self.position_half_width,
            "vector_half_width": self.vector_half_width,
            "runs": self.runs,
            "followers": self.followers,
            "nominal_position": self.nominal_position.tolist(),
            "draws": [
                {
                    "run": r + 1,
                    "position_offset": self.position_offset[r].tolist(),
                    "initial_position": pos[r].tolist(),
                    "initial_quaternion": self.quaternion[r].tolist(),
                }
                for r in range(self.runs)
            ],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InitialStateDraws:
        """The inverse of :meth:`to_dict`."""
        draws = d["draws"]
        return cls(
            seed=int(d["seed"]),
            nominal_position=np.array(d["nominal_position"], dtype=float).reshape(-1, 3),
            position_offset=np.array([x["position_offset"] for x in draws], dtype=float).reshape(len(draws), -1, 3),
            quaternion=np.array([x["initial_quaternion"] for x in draws], dtype=float).reshape(len(draws), -1, 4),
            position_half_width=float(d["position_half_width_m"]),
            vector_half_width=float(d["vector_half_width"]),
        )


def draw_initial_states(
    nominal_position: np.ndarray,
    runs: int,
    seed: int,
    position_half_width: float = POSITION_HALF_WIDTH,
    vector_half_width: float = VECTOR_HALF_WIDTH,
) -> InitialStateDraws:
    """The Simulation II draws of ``runs`` runs around ``nominal_position`` (N, 3), in the order above.

    ``vector_half_width`` must be ≤ 1/√3 so that every vector part has norm ≤ 1.
    """
    nominal = np.array(nominal_position, dtype=float)
    if nominal.ndim != 2 or nominal.shape[1] != 3 or not np.all(np.isfinite(nominal)):
        raise ValueError(f"nominal positions must be a finite (N, 3) array, got shape {nominal.shape}")
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if position_half_width < 0.0 or not 0.0 <= vector_half_width <= 1.0 / math.sqrt(3.0):
        raise ValueError("half widths must be >= 0 and the quaternion one <= 1/sqrt(3)")
    rng = np.random.Generator(np.random.PCG64(seed))
    n = nominal.shape[0]
    offsets = np.empty((runs, n, 3))
    vectors = np.empty((runs, n, 3))
    for r in range(runs):  # once per run at set-up, not in a simulation step path
        offsets[r] = rng.uniform(-position_half_width, position_half_width, size=(n, 3))
        vectors[r] = rng.uniform(-vector_half_width, vector_half_width, size=(n, 3))
    return InitialStateDraws(
        seed=int(seed),
        nominal_position=nominal,
        position_offset=offsets,
        quaternion=quaternion_from_vector_part(vectors),
        position_half_width=float(position_half_width),
        vector_half_width=float(vector_half_width),
    )


class LazyDraws:
    """The draws of :func:`draw_initial_states` for any run, computed when asked for (O(N) memory).

    ``run(r)`` (0-based) gives the same position offsets and quaternion as the eager draws' run r,
    bit for bit (tests/test_sampling.py): the generator is advanced past the 6 N uniform doubles of
    each earlier run (two (N, 3) draws per run, one 64-bit output each).
    """

    def __init__(
        self,
        nominal_position: np.ndarray,
        runs: int,
        seed: int,
        position_half_width: float = POSITION_HALF_WIDTH,
        vector_half_width: float = VECTOR_HALF_WIDTH,
    ):
        draw_initial_states(nominal_position, 1, seed, position_half_width, vector_half_width)  # the checks
        if runs < 1:
            raise ValueError(f"runs must be >= 1, got {runs}")
        self.seed = int(seed)
        self.nominal_position = np.array(nominal_position, dtype=float)
        self.runs = int(runs)
        self.position_half_width = float(position_half_width)
        self.vector_half_width = float(vector_half_width)

    @property
    def followers(self) -> int:
        return self.nominal_position.shape[0]

    def run(self, r: int) -> tuple[np.ndarray, np.ndarray]:
        """(position offset (N, 3), quaternion (N, 4)) of run ``r`` (0-based)."""
        if not 0 <= r < self.runs:
            raise IndexError(f"run {r} of {self.runs}")
        n = self.followers
        bits = np.random.PCG64(self.seed)
        bits.advance(r * 6 * n)
        rng = np.random.Generator(bits)
        offset = rng.uniform(-self.position_half_width, self.position_half_width, size=(n, 3))
        vector = rng.uniform(-self.vector_half_width, self.vector_half_width, size=(n, 3))
        return offset, quaternion_from_vector_part(vector)

    def initial_position_of(self, r: int) -> np.ndarray:
        return self.nominal_position + self.run(r)[0]

    def eager(self) -> InitialStateDraws:
        """Every run's draws at once (for small studies and tests: memory R x N)."""
        return draw_initial_states(
            self.nominal_position, self.runs, self.seed, self.position_half_width, self.vector_half_width
        )

    @property
    def position_offset(self) -> np.ndarray:
        return self.eager().position_offset

    @property
    def quaternion(self) -> np.ndarray:
        return self.eager().quaternion

    @property
    def initial_position(self) -> np.ndarray:
        return self.eager().initial_position

    def header(self) -> dict[str, Any]:
        """:meth:`InitialStateDraws.to_dict` without its ``draws`` (written before them, run by run)."""
        return {
            "seed": self.seed,
            "generator": GENERATOR,
            "numpy": np.__version__,
            "order": DRAW_ORDER,
            "position_half_width_m": self.position_half_width,
            "vector_half_width": self.vector_half_width,
            "runs": self.runs,
            "followers": self.followers,
            "nominal_position": self.nominal_position.tolist(),
        }

    def entry(self, r: int) -> dict[str, Any]:
        """One run's entry of ``draws`` in :meth:`InitialStateDraws.to_dict`."""
        offset, quaternion = self.run(r)
        return {
            "run": r + 1,
            "position_offset": offset.tolist(),
            "initial_position": (self.nominal_position + offset).tolist(),
            "initial_quaternion": quaternion.tolist(),
        }

"""Stochastic and scripted communication-link failures of the formation graph (issue 7, item 1).

Every communication link of the graph is a two-state (up/down) Markov chain advanced on the
communication grid ``t_k = t0 + k h``:

* a follower–follower edge fails with rate ``failure_rate`` and is repaired with rate ``repair_rate``
  (per second); a leader link (follower j hears node 0, ``pinning[j] > 0``) with
  ``leader_failure_rate`` / ``leader_repair_rate``;
* per step an up link goes down with probability ``p_f = 1 - exp(-lambda_f h)`` and a down link comes
  back with ``p_r = 1 - exp(-lambda_r h)``. This is the continuous-time chain whose state changes are
  observed on the grid: a sojourn lasts ``ceil(E / h)`` steps with ``E ~ Exp(lambda)``, i.e.
  ``P(sojourn > n h) = exp(-lambda n h)`` exactly, and every state lasts at least one step. Its
  stationary down fraction is ``p_f / (p_f + p_r) = lambda_f / (lambda_f + lambda_r) + O(h)``
  (docs/faults.md);
* a scripted ``schedule`` (rows ``[t_start, t_end, i, j]``, 1-based, ``j = 0`` the leader link of
  follower i) forces a link down on ``[t_start, t_end)``, on top of the random process.

A link delivers iff its chain is up and no schedule row covers the time. With ``symmetric = true`` an
undirected edge is one chain (both directions fail together); with ``symmetric = false`` every
directed entry ``a_ij`` (receiver i, sender j) is its own chain.

Randomness: one ``numpy.random.Generator(PCG64(seed))`` owned by the component; every step draws one
uniform per chain, in a fixed order (edges first: the upper triangle in row-major order, or every
off-diagonal entry in row-major order when directed; then the leader links by follower number), even
when every rate is 0. The sequence of states is therefore a function of ``seed``, the graph and the
step only, independent of every other component and of the rates of the other chains.
"""

from __future__ import annotations

import math

import numpy as np

from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.errors import ScenarioError

#: grid times are sums of floating-point steps: a schedule boundary within this of a grid point is on it
TIME_EPS = 1e-9


def _ring(n: int) -> list[list[float]]:
    """Undirected ring 1-2-...-n-1 (the default graph of spec §1.4 for n = 6)."""
    A = np.zeros((n, n))
    idx = np.arange(n)
    A[idx, (idx + 1) % n] = 1.0
    A[(idx + 1) % n, idx] = 1.0
    return A.tolist()


def transition_probability(rate: float, h: float) -> float:
    """1 - exp(-rate h): probability that a link with the given rate (1/s) switches within one step."""
    return -math.expm1(-rate * h)


def edge_chains(adjacency: np.ndarray, symmetric: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Markov chains of the follower graph and the matrix entries each one drives.

    Returns ``(pairs, entry_rows, entry_cols)``: ``pairs`` (E, 2) the (row, col) of each chain (0-based:
    upper triangle row-major if ``symmetric``, every nonzero off-diagonal entry row-major otherwise),
    ``entry_rows``/``entry_cols`` (E,) or (2E,) the entries of ``link_active`` of chain ``c`` at
    positions ``c`` (and ``E + c`` for the mirrored entry when symmetric).
    """
    A = np.asarray(adjacency) != 0.0
    if symmetric:
        rows, cols = np.nonzero(np.triu(A, 1))
        pairs = np.stack([rows, cols], axis=1)
        return pairs, np.concatenate([rows, cols]), np.concatenate([cols, rows])
    off = A & ~np.eye(A.shape[0], dtype=bool)
    rows, cols = np.nonzero(off)
    return np.stack([rows, cols], axis=1), rows, cols


def markov_update(up: np.ndarray, uniforms: np.ndarray, p_fail: float, p_repair: float) -> np.ndarray:
    """One grid step of independent two-state chains: up stays up iff u >= p_fail; down recovers iff u < p_repair.

    ``up`` bool (M,), ``uniforms`` (M,) in [0, 1): a new bool array.
    """
    return np.where(up, uniforms >= p_fail, uniforms < p_repair)


def scripted_down(schedule: np.ndarray, incidence: np.ndarray, t: float) -> np.ndarray:
    """Which chains a schedule forces down at grid time ``t`` (bool (M,)).

    ``schedule`` (R, 4) rows ``[t_start, t_end, i, j]``; ``incidence`` (R, M) bool, row r marks the
    chain of schedule row r. Row r is active on ``[t_start, t_end)`` (boundaries within ``TIME_EPS`` of
    ``t`` count as reached).
    """
    active = (schedule[:, 0] <= t + TIME_EPS) & (t < schedule[:, 1] - TIME_EPS)
    return active @ incidence


class LinkNetwork(Component):
    """Two-state Markov (and scripted) failures of every graph edge and leader link (module docstring).

    Outputs, at ``t0`` after initialisation and at ``t + h`` after ``do_step(t, h)``:

    * ``link_active`` (N, N) float 0/1: ``a_ij(t) / a_ij``, 1 where the entry (receiver i, sender j)
      delivers and also 1 off the graph, so ``adjacency * link_active`` is the active graph;
    * ``leader_link_active`` (N,): 1 where follower j hears the leader (and for unpinned followers),
      so ``pinning * leader_link_active`` is the active pinning.

    Timing: a discrete-time stochastic process, ``FEEDTHROUGH = False``, ``OUTPUTS_AT = "end"`` (like
    the plant and the leader): in the Gauss-Seidel order it goes **after** the controllers so that they
    read the link state at ``t_k`` (docs/faults.md). Every link is up at ``t0`` unless scripted down.
    """

    KIND = "links"
    FEEDTHROUGH = False
    OUTPUTS_AT = "end"
    STATE = ("_rng", "_up", "_leader_up")
    PARAMETERS = (
        ParameterSpec("n_agents", 6, "1", "number of followers N", kind="int", minimum=1),
        ParameterSpec("adjacency", _ring(6), "1", "0/1 follower adjacency a_ij (N, N)", kind="array"),
        ParameterSpec(
            "pinning",
            [1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            "1",
            "leader pinning b_j (N,); b_j > 0 is a leader link",
            kind="array",
            minimum=0.0,
        ),
        ParameterSpec("failure_rate", 0.0, "1/s", "failure rate of an up follower-follower link", minimum=0.0),
        ParameterSpec("repair_rate", 1.0, "1/s", "repair rate of a down follower-follower link", minimum=0.0),
        ParameterSpec("leader_failure_rate", 0.0, "1/s", "failure rate of an up leader link", minimum=0.0),
        ParameterSpec("leader_repair_rate", 1.0, "1/s", "repair rate of a down leader link", minimum=0.0),
        ParameterSpec("seed", 0, "1", "seed of the component's PCG64 generator", kind="int", minimum=0),
        ParameterSpec(
            "schedule",
            [],
            "1",
            "scripted outages: rows [t_start, t_end, i, j] (s, s, 1-based; j = 0: leader link of i), "
            "link down on [t_start, t_end)",
            kind="array",
        ),
        ParameterSpec("symmetric", True, "1", "an undirected edge fails as a whole (one chain per edge)", kind="bool"),
    )

    # --- parameters -----------------------------------------------------------------------------
    def _validate_parameters(self) -> None:
        p = self.params
        n = p["n_agents"]
        f = lambda field: f"{self.name}.{field}"
        A = p["adjacency"]
        if A.shape != (n, n):
            raise ScenarioError(f("adjacency"), A.tolist(), f"expected shape {n}x{n} for n_agents = {n}")
        if not np.all((A == 0.0) | (A == 1.0)):
            raise ScenarioError(f("adjacency"), A.tolist(), "entries must be 0 or 1")
        if np.any(np.diag(A) != 0.0):
            raise ScenarioError(f("adjacency"), A.tolist(), "diagonal must be zero (no self-loops)")
        if p["symmetric"] and not np.array_equal(A, A.T):
            raise ScenarioError(f("adjacency"), A.tolist(), "must be symmetric when symmetric = true")
        b = p["pinning"]
        if b.shape != (n,):
            raise ScenarioError(f("pinning"), b.tolist(), f"expected shape ({n},) for n_agents = {n}")
        S = p["schedule"]
        if S.size == 0:
            S = np.zeros((0, 4))
        if S.ndim != 2 or S.shape[1] != 4:
            raise ScenarioError(f("schedule"), S.tolist(), f"expected rows [t_start, t_end, i, j], got shape {S.shape}")
        for r, (t_start, t_end, i, j) in enumerate(S, start=1):
            row = S[r - 1].tolist()
            where = f"{f('schedule')}[{r}]"
            if t_end < t_start:
                raise ScenarioError(where, row, "t_end must not be before t_start")
            if i != round(i) or j != round(j):
                raise ScenarioError(where, row, "i and j must be whole follower numbers")
            i, j = int(i), int(j)
            if not 1 <= i <= n or not 0 <= j <= n:
                raise ScenarioError(where, row, f"i runs from 1 to {n}, j from 0 (the leader) to {n}")
            if j == 0 and not b[i - 1] > 0.0:
                raise ScenarioError(where, row, f"follower {i} has no leader link (pinning = 0)")
            if j > 0 and A[i - 1, j - 1] == 0.0:
                raise ScenarioError(where, row, f"{i}-{j} is not an edge of the graph")
        p["schedule"] = S
        self._setup()

    def _setup(self) -> None:
        """Chain layout and the schedule's incidence matrix (constants for the run)."""
        p = self.params
        pairs, self._ent_rows, self._ent_cols = edge_chains(p["adjacency"], p["symmetric"])
        self._n_edges = len(pairs)
        self._mirrored = bool(p["symmetric"])  # each chain drives entries (i, j) and (j, i)
        self._pinned = np.flatnonzero(p["pinning"] > 0.0)
        self._n_leader = len(self._pinned)
        # schedule row -> chain (edges 0..E-1, leader links E..E+L-1)
        chain_of_pair = {(int(r), int(c)): k for k, (r, c) in enumerate(pairs)}
        leader_chain = {int(j): self._n_edges + k for k, j in enumerate(self._pinned)}
        S = p["schedule"]
        inc = np.zeros((len(S), self._n_edges + self._n_leader), dtype=bool)
        for r, (_, _, i, j) in enumerate(S):
            i, j = int(i) - 1, int(j) - 1
            if j < 0:
                inc[r, leader_chain[i]] = True
            elif p["symmetric"]:
                inc[r, chain_of_pair[(min(i, j), max(i, j))]] = True
            else:
                inc[r, chain_of_pair[(i, j)]] = True
        self._incidence = inc
        self._scripted = len(S) > 0
        self._h_cached: float | None = None
        self._probs = (0.0, 0.0, 0.0, 0.0)

    def _declare(self) -> list[Variable]:
        n = self.params["n_agents"]
        return [
            var("link_active", "output", (n, n), "1", "a_ij(t)/a_ij: 1 where entry (i, j) delivers", start=1.0),
            var("leader_link_active", "output", (n,), "1", "1 where follower j hears the leader", start=1.0),
        ]

    # --- lifecycle --------------------------------------------------------------------------------
    def _initialize(self, t0: float) -> None:
        self._rng = np.random.Generator(np.random.PCG64(self.params["seed"]))
        self._up = np.ones(self._n_edges, dtype=bool)
        self._leader_up = np.ones(self._n_leader, dtype=bool)
        self._write(t0)

    def _probabilities(self, h: float) -> tuple[float, float, float, float]:
        if h != self._h_cached:
            p = self.params
            self._probs = (
                transition_probability(p["failure_rate"], h),
                transition_probability(p["repair_rate"], h),
                transition_probability(p["leader_failure_rate"], h),
                transition_probability(p["leader_repair_rate"], h),
            )
            self._h_cached = h
        return self._probs

    def _step(self, t: float, h: float) -> None:
        pf, pr, lpf, lpr = self._probabilities(h)
        ne = self._n_edges
        u = self._rng.random(ne + self._n_leader)
        self._up = markov_update(self._up, u[:ne], pf, pr)
        self._leader_up = markov_update(self._leader_up, u[ne:], lpf, lpr)
        self._write(t + h)

    def _write(self, t: float) -> None:
        """Outputs at grid time t from the chain states and the schedule."""
        ne = self._n_edges
        if self._scripted:
            down = scripted_down(self.params["schedule"], self._incidence, t)
            edges = self._up & ~down[:ne]
            leader = self._leader_up & ~down[ne:]
        else:
            edges, leader = self._up, self._leader_up
        if self._mirrored:
            edges = np.concatenate([edges, edges])
        self.outputs["link_active"][self._ent_rows, self._ent_cols] = edges
        self.outputs["leader_link_active"][self._pinned] = leader

    # --- inspection -------------------------------------------------------------------------------
    def chain_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the Markov states (edges in chain order, leader links by follower), without the schedule."""
        return self._up.copy(), self._leader_up.copy()

"""Stochastic and scripted communication-link failures of the formation graph (docs/faults.md).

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

Randomness: one ``numpy.random.Generator(PCG64(seed))`` owned by the component (in the kernel data's
``state``); every step draws one uniform per chain as one array, in a fixed order (edges first: the
upper triangle in row-major order, or every off-diagonal entry in row-major order when directed; then
the leader links by follower number), even when every rate is 0. The sequence of states is therefore a
function of ``seed``, the graph and the step only, independent of every other component and of the
rates of the other chains. The laws run compiled or on numpy columns (``quadfleet.components.kernel``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.kernel import fill_uniform, inline_law, law, rows, scatter_add, select
from quadfleet.errors import ScenarioError

#: grid times are sums of floating-point steps: a schedule boundary within this of a grid point is on it
TIME_EPS = 1e-9


def _ring(n: int) -> list[list[float]]:
    """Undirected ring 1-2-...-n-1 (the default graph for n = 6)."""
    A = np.zeros((n, n))
    idx = np.arange(n)
    A[idx, (idx + 1) % n] = 1.0
    A[(idx + 1) % n, idx] = 1.0
    return A.tolist()


def edge_chains(adjacency: np.ndarray, symmetric: bool) -> np.ndarray:
    """The Markov chains of the follower graph: (E, 2) int64, the (row, col) entry of each chain (0-based).

    ``symmetric``: the upper triangle in row-major order (chain c also drives the mirrored entry (col,
    row)); otherwise every nonzero off-diagonal entry in row-major order.
    """
    A = np.asarray(adjacency) != 0.0
    if symmetric:
        chosen = np.triu(A, 1)
    else:
        chosen = A & ~np.eye(A.shape[0], dtype=bool)
    r, c = np.nonzero(chosen)
    return np.stack([r, c], axis=1).astype(np.int64)


# --- laws -----------------------------------------------------------------------------------------------
@law
def transition_probability(rate: float, h: float):
    """``1 - exp(-rate h)`` (as ``-expm1(-rate h)``): the probability that a chain of this rate (1/s)
    switches within one step."""
    return -np.expm1(-rate * h)


@inline_law
def markov_update(up, u, p_fail, p_repair):
    """One grid step of a two-state chain from a uniform ``u`` in [0, 1): an up link stays up iff
    ``u >= p_fail``, a down link recovers iff ``u < p_repair``."""
    return select(up, u >= p_fail, u < p_repair)


@inline_law
def scripted(start, end, t):
    """1.0 if a schedule row ``[start, end)`` covers grid time ``t`` (a boundary within :data:`TIME_EPS` of
    ``t`` counts as reached), else 0.0."""
    return select(np.logical_and(start <= t + TIME_EPS, t < end - TIME_EPS), 1.0, 0.0)


class LinkParams(NamedTuple):
    entry_rows: np.ndarray  # int64 (E,): edge chain c drives link_active[entry_rows[c], entry_cols[c]]
    entry_cols: np.ndarray  # int64 (E,)
    mirrored: bool  # symmetric: chain c also drives link_active[entry_cols[c], entry_rows[c]]
    pinned: np.ndarray  # int64 (L,): the follower of leader chain l
    failure_rate: float  # 1/s
    repair_rate: float
    leader_failure_rate: float
    leader_repair_rate: float
    schedule_start: np.ndarray  # (R,) s
    schedule_end: np.ndarray  # (R,) s
    schedule_chain: np.ndarray  # int64 (R,): the chain of each row (edges 0..E-1, leader links E..E+L-1)


class LinkState(NamedTuple):
    rng: np.random.Generator  # PCG64(seed): one uniform per chain per step
    up: np.ndarray  # bool (E,) the edge chains, without the schedule
    leader_up: np.ndarray  # bool (L,) the leader chains


class LinkOutputs(NamedTuple):
    link_active: np.ndarray  # (N, N)
    leader_link_active: np.ndarray  # (N,)


class LinkInputs(NamedTuple):
    pass


class LinkWork(NamedTuple):
    uniforms: np.ndarray  # (E + L,) the step's draws
    down: np.ndarray  # (E + L,) the number of schedule rows forcing each chain down
    probabilities: np.ndarray  # (5,) [h, p_f, p_r, leader p_f, leader p_r] of the last step size (h = NaN: none)


class LinkData(NamedTuple):
    params: LinkParams
    state: LinkState
    inputs: LinkInputs
    outputs: LinkOutputs
    work: LinkWork


@law
def write_links(d: LinkData, t: float) -> None:
    """The outputs at grid time ``t``: 1 where a chain is up and no schedule row covers ``t``, else 0."""
    p, s, w, y = d.params, d.state, d.work, d.outputs
    ne = s.up.shape[0]
    w.down[:] = 0.0
    if p.schedule_chain.shape[0] > 0:
        for r in rows(0, p.schedule_chain.shape[0]):
            scatter_add(w.down, p.schedule_chain[r], scripted(p.schedule_start[r], p.schedule_end[r], t))
    down_edges, down_leader = w.down[:ne], w.down[ne:]
    for c in rows(0, ne):
        value = select(np.logical_and(s.up[c], down_edges[c] == 0.0), 1.0, 0.0)
        y.link_active[p.entry_rows[c], p.entry_cols[c]] = value
        if p.mirrored:
            y.link_active[p.entry_cols[c], p.entry_rows[c]] = value
    for c in rows(0, s.leader_up.shape[0]):
        y.leader_link_active[p.pinned[c]] = select(np.logical_and(s.leader_up[c], down_leader[c] == 0.0), 1.0, 0.0)


@law
def links_initialize(d: LinkData, t0: float) -> int:
    """Every chain up (the component restarts the stream from the seed); the outputs at t0."""
    s = d.state
    for c in rows(0, s.up.shape[0]):
        s.up[c] = True
    for c in rows(0, s.leader_up.shape[0]):
        s.leader_up[c] = True
    write_links(d, t0)
    return 0


@law
def links_step(d: LinkData, t: float, h: float) -> int:
    """One uniform per chain (edges, then leader links), every chain one grid step on; the outputs at t + h."""
    p, s, w = d.params, d.state, d.work
    prob = w.probabilities
    if prob[0] != h:
        prob[0] = h
        prob[1] = transition_probability(p.failure_rate, h)
        prob[2] = transition_probability(p.repair_rate, h)
        prob[3] = transition_probability(p.leader_failure_rate, h)
        prob[4] = transition_probability(p.leader_repair_rate, h)
    ne = s.up.shape[0]
    fill_uniform(s.rng, w.uniforms)
    u_edges, u_leader = w.uniforms[:ne], w.uniforms[ne:]
    for c in rows(0, ne):
        s.up[c] = markov_update(s.up[c], u_edges[c], prob[1], prob[2])
    for c in rows(0, s.leader_up.shape[0]):
        s.leader_up[c] = markov_update(s.leader_up[c], u_leader[c], prob[3], prob[4])
    write_links(d, t + h)
    return 0


dispatch.register(LinkData, links_initialize, links_step)


class LinkNetwork(Component):
    """Two-state Markov (and scripted) failures of every graph edge and leader link (module docstring).

    Outputs, at ``t0`` after initialisation and at ``t + h`` after ``do_step(t, h)``:

    * ``link_active`` (N, N) float 0/1: ``a_ij(t) / a_ij``, 1 where the entry (receiver i, sender j)
      delivers and also 1 off the graph, so ``adjacency * link_active`` is the active graph;
    * ``leader_link_active`` (N,): 1 where follower j hears the leader (and for unpinned followers),
      so ``pinning * leader_link_active`` is the active pinning.

    Timing: a discrete-time stochastic process, ``FEEDTHROUGH = False``, ``OUTPUTS_AT = "end"`` (like
    the plant and the leader): in the Gauss-Seidel order it goes **after** the controllers so that they
    read the link state at ``t_k`` (docs/faults.md). Every link is up at ``t0`` unless scripted down;
    ``exit_initialization_mode()`` restarts the random stream from ``seed``.
    """

    KIND = "links"
    FEEDTHROUGH = False
    OUTPUTS_AT = "end"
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

    def _declare(self) -> list[Variable]:
        n = self.params["n_agents"]
        return [
            var("link_active", "output", (n, n), "1", "a_ij(t)/a_ij: 1 where entry (i, j) delivers", start=1.0),
            var("leader_link_active", "output", (n,), "1", "1 where follower j hears the leader", start=1.0),
        ]

    def _build(self) -> LinkData:
        p = self.params
        symmetric = bool(p["symmetric"])
        pairs = edge_chains(p["adjacency"], symmetric)
        pinned = np.flatnonzero(p["pinning"] > 0.0).astype(np.int64)
        ne, nl = len(pairs), len(pinned)
        # schedule row -> chain (edges 0..E-1, leader links E..E+L-1)
        chain_of_pair = {(int(r), int(c)): k for k, (r, c) in enumerate(pairs)}
        leader_chain = {int(j): ne + k for k, j in enumerate(pinned)}
        S = p["schedule"]
        chains = []
        for _, _, i, j in S:
            i, j = int(i) - 1, int(j) - 1
            if j < 0:
                chains.append(leader_chain[i])
            else:
                chains.append(chain_of_pair[(min(i, j), max(i, j)) if symmetric else (i, j)])
        params = LinkParams(
            entry_rows=np.ascontiguousarray(pairs[:, 0]),
            entry_cols=np.ascontiguousarray(pairs[:, 1]),
            mirrored=symmetric,
            pinned=pinned,
            failure_rate=float(p["failure_rate"]),
            repair_rate=float(p["repair_rate"]),
            leader_failure_rate=float(p["leader_failure_rate"]),
            leader_repair_rate=float(p["leader_repair_rate"]),
            schedule_start=np.ascontiguousarray(S[:, 0], dtype=float),
            schedule_end=np.ascontiguousarray(S[:, 1], dtype=float),
            schedule_chain=np.array(chains, dtype=np.int64),
        )
        self._seeded = np.random.PCG64(p["seed"]).state
        state = LinkState(
            np.random.Generator(np.random.PCG64(p["seed"])), np.ones(ne, dtype=bool), np.ones(nl, dtype=bool)
        )
        work = LinkWork(np.zeros(ne + nl), np.zeros(ne + nl), np.array([np.nan, 0.0, 0.0, 0.0, 0.0]))
        return LinkData(params, state, LinkInputs(), self.ports(LinkOutputs, "output"), work)

    def exit_initialization_mode(self) -> None:
        """Restart the random stream from ``seed``, then every link up (FMI exitInitializationMode)."""
        self.kernel_data.state.rng.bit_generator.state = self._seeded
        super().exit_initialization_mode()

    # --- inspection -------------------------------------------------------------------------------
    def chain_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the Markov states (edges in chain order, leader links by follower), without the schedule."""
        s = self.kernel_data.state
        return s.up.copy(), s.leader_up.copy()

"""What every outer (formation) loop shares: parameters, their validation, ports, avoidance, command output.

The outer loops (``OuterAftntsc``, ``OuterCcfc``, ``OuterFtc``) differ only in how they compute the
thrust vector ``U_j`` (N, force on the body ``-U``; hover ``U = m g e3``). Everything around that is here,
so that the contract of ``docs/architecture.md`` is implemented once:

- :func:`outer_parameter_specs` — the shared :class:`ParameterSpec` tuple (graph, offsets, masses,
  gravity, actuation mode, obstacle and repulsion bands, weights, barrier clamp, Mode C shaper limits);
- :func:`validate_outer_parameters` — the cross-checks (shapes against ``n_agents``, symmetric
  non-negative adjacency with zero diagonal, a pinned follower, every follower reachable from the
  leader, inner radius < outer radius, ...), raising :class:`ScenarioError` naming the field;
- :func:`outer_variables` — the shared input/output ports (method internals are appended by the caller);
- :class:`OuterSetup` — the constants derived from the parameters (``d_bar``, pair weights, ...), the
  avoidance APF of spec §2.3 (R-a) with a cheap distance gate, and the consensus force structure
  ``U = (m/d_bar)[d_bar g e3 - b v0_dot - e_v_dot_des]`` of spec §2.7 / §5; from
  :data:`SPARSE_MIN_AGENTS` followers ``H`` is CSR and the avoidance a neighbour search
  (``components/neighbours.py``), O(N) per step (docs/scaling.md);
- :class:`LinkHold` — the receiver's memory of the last message every link delivered, for
  ``on_link_failure = "hold"`` (docs/faults.md; the default "drop" switches to the active graph in
  :meth:`OuterSetup.apply_links` instead);
- :class:`CommandOutput` — the output step ``U -> outputs``: actuation ``force`` (Mode D) writes ``U``,
  ``|U|``, ``Q_d = [0,0,0,1]`` and zero desired rates; actuation ``thrust`` (Mode C) runs ``U`` through
  :class:`~quadfleet.components.attitude_command.AttitudeCommandShaper`;
- :func:`attach_link_hold` — an outer loop's receiver memory ("hold") and its place in ``STATE``;
- :class:`ConsensusOuterLoop` — the whole component frame of the baselines (CCFC, FTC): they give only
  their desired error acceleration.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from quadfleet.components import jit
from quadfleet.components import legacy_avoidance as avoidance
from quadfleet.components import legacy_formation as formation
from quadfleet.components import legacy_neighbours as neighbours
from quadfleet.components.attitude_command import AttitudeCommandShaper, vecdot
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.errors import ScenarioError

if TYPE_CHECKING:
    import scipy.sparse

#: spec §4.1 obstacles ``p_bk`` (x = leader x at t = 20, 40, 60 s)
DEFAULT_OBSTACLES = [
    [-0.1 * math.sin(10.0 / math.pi), 50.0, 10.0],
    [-0.1 * math.sin(20.0 / math.pi), 106.0, 23.5],
    [-0.1 * math.sin(30.0 / math.pi), 159.0, 39.5],
]
#: spec §4.2: printed D1..D6 with D5 = [-0.2, 6, -3] (the printed D5 lies 0.70 m from D1)
DEFAULT_OFFSETS = [
    [0.5, 6.0, 3.0],
    [0.5, 3.0, 6.0],
    [-0.75, -6.0, -2.0],
    [-0.25, -3.0, 4.0],
    [-0.2, 6.0, -3.0],
    [0.2, -2.0, -7.0],
]
AVOIDANCE_WEIGHT = [0.001, 0.0015, 0.0015]  # f1 = f2 of spec §4.1
#: what a failed link means to the receiver (parameter ``on_link_failure``, docs/faults.md): "drop" the
#: neighbour from the law (the active graph), or "hold" the last value it delivered (zero-order hold)
LINK_FAILURE_MODES = ("drop", "hold")
#: from this many followers :class:`OuterSetup` takes the neighbour-search forms (``H`` in CSR, the avoidance
#: from the pairs within the bands, ``neighbours.avoidance_sparse``): O(N) per step instead of O(N^2); the
#: numpy gate and the sparse search cost the same near N = 32 (docs/scaling.md)
SPARSE_MIN_AGENTS = 32
#: skin (m) of the neighbour lists the compiled AFTNTSC outer kernel keeps across steps (``neighbours.VerletLists``)
NEIGHBOUR_SKIN = 0.5


def ring_adjacency(n: int) -> np.ndarray:
    """Undirected unit-weight ring 1-2-...-n-1 (spec §1.4 default graph for n = 6)."""
    A = np.zeros((n, n))
    if n > 1:
        idx = np.arange(n)
        A[idx, (idx + 1) % n] = 1.0
        A[(idx + 1) % n, idx] = 1.0
    return A


def outer_parameter_specs() -> tuple[ParameterSpec, ...]:
    """The parameters every outer loop accepts (contract of docs/architecture.md), spec defaults."""
    return (
        ParameterSpec("n_agents", 6, "1", "number of followers N", kind="int", minimum=1),
        ParameterSpec(
            "adjacency",
            ring_adjacency(6).tolist(),
            "1",
            "follower graph a_ji (N x N, symmetric, zero diagonal); default ring 1-2-3-4-5-6-1",
            kind="array",
            shape=(-1, -1),
            minimum=0.0,
        ),
        ParameterSpec(
            "pinning",
            [1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            "1",
            "leader pinning gains b_j (N,); default leader -> followers 1 and 4",
            kind="array",
            shape=(-1,),
            minimum=0.0,
        ),
        ParameterSpec("offsets", DEFAULT_OFFSETS, "m", "formation offsets D_j (N, 3)", kind="array", shape=(-1, 3)),
        ParameterSpec(
            "mass",
            [1.0] * 6,
            "kg",
            "follower masses m_j (N,)",
            kind="array",
            shape=(-1,),
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec("gravity", 9.8, "m/s2", "gravity g (e3 points down)", minimum=0.0, exclusive_minimum=True),
        ParameterSpec(
            "actuation",
            "force",
            "",
            "force: U applied directly (Mode D); thrust: T and Q_d through the shaper (Mode C)",
            kind="str",
            choices=("force", "thrust"),
        ),
        ParameterSpec("obstacle_centers", DEFAULT_OBSTACLES, "m", "obstacle centres p_bk (K, 3)", kind="array"),
        ParameterSpec(
            "obstacle_inner_radius",
            [1.5] * 3,
            "m",
            "obstacle inner radii R_b (K,)",
            kind="array",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec(
            "obstacle_outer_radius",
            [2.5] * 3,
            "m",
            "obstacle outer radii R_a (K,)",
            kind="array",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec(
            "repulsion_inner_radius",
            1.5,
            "m",
            "inter-vehicle inner radius R_d",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec(
            "repulsion_outer_radius",
            3.0,
            "m",
            "inter-vehicle outer radius R_c",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec(
            "obstacle_weight",
            AVOIDANCE_WEIGHT,
            "1",
            "obstacle APF weight f1 (3,)",
            kind="array",
            shape=(3,),
            minimum=0.0,
        ),
        ParameterSpec(
            "repulsion_weight",
            AVOIDANCE_WEIGHT,
            "1",
            "repulsion APF weight f2 (3,)",
            kind="array",
            shape=(3,),
            minimum=0.0,
        ),
        ParameterSpec(
            "repulsion_pairs",
            "all",
            "",
            "all: w_ji = 1 for every i != j (default); neighbours: w_ji = a_ji (as printed)",
            kind="str",
            choices=("all", "neighbours"),
        ),
        ParameterSpec("barrier_clamp", 0.1, "1", "d_eff = max(d, r + clamp (R - r)) in B-hat (spec §1.5)", minimum=0.0),
        ParameterSpec("thrust_min_factor", 0.2, "1", "Mode C: U_z >= factor m g", minimum=0.0),
        ParameterSpec("thrust_max_factor", 4.0, "1", "Mode C: U_z <= factor m g", minimum=0.0, exclusive_minimum=True),
        ParameterSpec(
            "tilt_max_deg",
            60.0,
            "deg",
            "Mode C: |U_xy| <= tan(tilt_max) U_z",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec(
            "command_filter_omega",
            80.0,
            "rad/s",
            "Mode C: Q_d command filter bandwidth",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec(
            "command_attitude",
            "filtered",
            "",
            "Mode C: attitude command = filter output Qbar (filtered) or the raw extraction of U (raw)",
            kind="str",
            choices=("filtered", "raw"),
        ),
        ParameterSpec(
            "command_filter_zeta",
            1.0,
            "1",
            "Mode C: Q_d command filter damping",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec(
            "safety_filter",
            False,
            "",
            "Mode C: braking-distance CBF filter on U before the limits (docs/safety.md; ignored in force)",
            kind="bool",
        ),
        ParameterSpec(
            "safety_radius", 2.0, "m", "Mode C safety filter: kept distance R", minimum=0.0, exclusive_minimum=True
        ),
        ParameterSpec(
            "safety_brake",
            8.0,
            "m/s2",
            "Mode C safety filter: relative braking a_b",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec("safety_latency", 0.1, "s", "Mode C safety filter: attitude latency tau", minimum=0.0),
        ParameterSpec(
            "safety_alpha", 5.0, "1/s", "Mode C safety filter: CBF rate alpha", minimum=0.0, exclusive_minimum=True
        ),
        ParameterSpec(
            "on_link_failure",
            "drop",
            "",
            "a failed link (link_active = 0): drop the neighbour from the law (active graph H(t)) or hold the "
            "last value it delivered (fixed H; docs/faults.md)",
            kind="str",
            choices=LINK_FAILURE_MODES,
        ),
    )


def unreachable_followers(adjacency: np.ndarray, pinning: np.ndarray) -> list[int]:
    """0-based followers with no graph path from a pinned follower (breadth-first search)."""
    n = len(pinning)
    seen = np.asarray(pinning) > 0.0
    todo = deque(np.flatnonzero(seen).tolist())
    while todo:
        j = todo.popleft()
        for i in np.flatnonzero(adjacency[j] > 0.0):
            if not seen[i]:
                seen[i] = True
                todo.append(int(i))
    return [j for j in range(n) if not seen[j]]


def validate_outer_parameters(name: str, params: dict[str, Any]) -> None:
    """Cross-checks of the shared outer parameters; raise ScenarioError naming ``name.field``.

    Also normalises an empty obstacle set to shapes (0, 3) and (0,) in ``params``.
    """
    n = params["n_agents"]
    f = lambda field: f"{name}.{field}"
    A = params["adjacency"]
    if A.shape != (n, n):
        raise ScenarioError(f("adjacency"), A.tolist(), f"expected shape {n}x{n} for n_agents = {n}")
    if np.any(np.diag(A) != 0.0):
        raise ScenarioError(f("adjacency"), A.tolist(), "diagonal must be zero (no self-loops)")
    if not np.array_equal(A, A.T):
        raise ScenarioError(f("adjacency"), A.tolist(), "must be symmetric (undirected graph)")
    for field, shape in (("pinning", (n,)), ("offsets", (n, 3)), ("mass", (n,))):
        if params[field].shape != shape:
            raise ScenarioError(
                f(field),
                params[field].tolist(),
                f"expected shape {shape} for n_agents = {n}, got {params[field].shape}",
            )
    b = params["pinning"]
    if not np.any(b > 0.0):
        raise ScenarioError(f("pinning"), b.tolist(), "at least one follower must be pinned to the leader")
    lost = unreachable_followers(A, b)
    if lost:
        raise ScenarioError(
            f("adjacency"),
            A.tolist(),
            "follower(s) "
            + ", ".join(str(j + 1) for j in lost)
            + " not reachable from the leader through the graph (pinned: "
            + ", ".join(str(j + 1) for j in np.flatnonzero(b > 0.0))
            + ")",
        )
    C = params["obstacle_centers"]
    if C.size == 0:
        C = params["obstacle_centers"] = np.zeros((0, 3))
    if C.ndim != 2 or C.shape[1] != 3:
        raise ScenarioError(f("obstacle_centers"), C.tolist(), f"expected shape Kx3, got {C.shape}")
    k = C.shape[0]
    for field in ("obstacle_inner_radius", "obstacle_outer_radius"):
        r = params[field]
        if r.size == 0:
            r = params[field] = np.zeros(0)
        if r.shape != (k,):
            raise ScenarioError(f(field), r.tolist(), f"expected shape ({k},) for {k} obstacle centre(s)")
    ri, ro = params["obstacle_inner_radius"], params["obstacle_outer_radius"]
    bad = np.flatnonzero(ri >= ro)
    if bad.size:
        j = int(bad[0])
        raise ScenarioError(
            f("obstacle_inner_radius"),
            ri.tolist(),
            f"obstacle {j + 1}: inner radius {ri[j]} must be smaller than obstacle_outer_radius {ro[j]}",
        )
    if params["repulsion_inner_radius"] >= params["repulsion_outer_radius"]:
        raise ScenarioError(
            f("repulsion_inner_radius"),
            params["repulsion_inner_radius"],
            f"must be smaller than repulsion_outer_radius {params['repulsion_outer_radius']}",
        )
    if params["barrier_clamp"] >= 1.0:
        raise ScenarioError(f("barrier_clamp"), params["barrier_clamp"], "must be < 1 (fraction of R - r)")
    if params["thrust_min_factor"] >= params["thrust_max_factor"]:
        raise ScenarioError(
            f("thrust_min_factor"),
            params["thrust_min_factor"],
            f"must be smaller than thrust_max_factor {params['thrust_max_factor']}",
        )
    if params["tilt_max_deg"] >= 90.0:
        raise ScenarioError(f("tilt_max_deg"), params["tilt_max_deg"], "must be < 90")


def outer_variables(n: int) -> list[Variable]:
    """Shared outer-loop ports: the six inputs, the five command outputs, ``avoidance``, ``branch``, and the
    two optional link inputs of :func:`link_variables`."""
    return [
        var("position", "input", (n, 3), "m", "follower positions p_j"),
        var("velocity", "input", (n, 3), "m/s", "follower velocities v_j"),
        var(
            "quaternion",
            "input",
            (n, 4),
            "1",
            "follower attitudes Q_j = [q1 q2 q3 eta]",
            [0.0, 0.0, 0.0, 1.0],
        ),
        var("leader_position", "input", (3,), "m", "virtual leader position p0"),
        var("leader_velocity", "input", (3,), "m/s", "virtual leader velocity v0"),
        var("leader_acceleration", "input", (3,), "m/s2", "virtual leader acceleration v0_dot"),
        var("thrust_vector", "output", (n, 3), "N", "thrust vector U_j (limited in actuation thrust)"),
        var("thrust", "output", (n,), "N", "scalar thrust T_j (|U_j| in actuation force)"),
        var(
            "attitude_desired",
            "output",
            (n, 4),
            "1",
            "desired attitude Q_d ([0,0,0,1] in actuation force)",
            [0.0, 0.0, 0.0, 1.0],
        ),
        var("rate_desired", "output", (n, 3), "rad/s", "desired body rate w_d"),
        var("rate_desired_dot", "output", (n, 3), "rad/s2", "desired body angular acceleration w_d_dot"),
        var("avoidance", "output", (n, 3), "m/s2", "APF avoidance vector A_j / a_av,j (spec §2.3, §5)"),
        var(
            "branch",
            "output",
            (n,),
            "1",
            "0 nominal, 2 command limited (Mode C), 3 every link down (hover, docs/faults.md)",
            0,
            dtype="int64",
        ),
    ] + link_variables(n)


def link_variables(n: int) -> list[Variable]:
    """The optional link-state inputs (docs/faults.md): unconnected they stay 1, the fixed graph."""
    return [
        var(
            "link_active",
            "input",
            (n, n),
            "1",
            "1 where follower j receives neighbour i (entry j, i), 1 off the graph (components/links.py)",
            1.0,
            required=False,
        ),
        var(
            "leader_link_active",
            "input",
            (n,),
            "1",
            "1 where follower j receives the leader, 1 for unpinned followers (components/links.py)",
            1.0,
            required=False,
        ),
    ]


#: branch value of a follower whose every link is down (no information: hover, docs/faults.md)
BRANCH_NO_LINK = 3


def write_limited_branch(branch: np.ndarray, limited: np.ndarray | None, isolated: np.ndarray | None = None) -> None:
    """``branch`` = 2 where a Mode C limit is active, else 0 (``limited`` None: actuation force, none);
    3 where ``isolated`` (every link of the follower down, :meth:`OuterSetup.apply_links`)."""
    if limited is None:
        branch.fill(0)
    else:
        branch[...] = np.where(limited, 2, 0)
    if isolated is not None:
        branch[isolated] = BRANCH_NO_LINK


class LinkHold:
    """Zero-order hold of the last message every link delivered (``on_link_failure = "hold"``, docs/faults.md).

    A failed link delivers nothing; the receiver keeps using the last value it got. For receiver j and
    sender i the law uses the position and velocity of i of the last step at which entry (j, i) of
    ``link_active`` delivered, and for the leader link of j the ``p0``, ``v0``, ``v0_dot`` of the last step
    it delivered (:func:`formation.held_local_errors`); the receiver's own state is always current, and
    ``H``, ``d_bar`` stay those of the fixed graph (nobody is ever isolated). Timing: at step k a link
    that is down does not deliver the value of ``t_k``; the held value is the one of the last step it was
    up, or of the initialisation ``t0`` for a link that has been down since ``t0`` (the memory starts with
    the state at ``t0``).

    Cost: while every link is up the only work is the copy of the current messages (the "last state",
    (N, 6) and (9,)), and the law is the fixed-graph law bit for bit. Per-receiver copies
    (``held`` (N, N, 6), ``held_leader`` (N, 9)) are written only for the entries that go down, when the
    link pattern changes; a steady outage costs the copy plus one (N, M) x (M, 6) product for the M
    messages that are held. A link delivers iff its entry is non-zero (``LinkNetwork`` gives 0/1); entries
    off the graph are ignored. List the attribute holding this object in the component's ``STATE``.
    """

    def __init__(self, adjacency: np.ndarray, pinning: np.ndarray):
        n = self.n = len(pinning)
        self._adjacency = adjacency
        self._pinning = pinning
        self._edges = adjacency != 0.0
        self._pinned = pinning > 0.0
        self._last = np.zeros((n, 6))  # [p, v] of every follower at the last step
        self._last_leader = np.zeros(9)  # [p0, v0, v0_dot] at the last step
        self._held = np.zeros((n, n, 6))  # [p, v] of sender i as last delivered to receiver j (read where down)
        self._held_leader = np.zeros((n, 9))  # [p0, v0, v0_dot] as last delivered to follower j
        self._end_outage()

    def _end_outage(self) -> None:
        """Every link up: no held message in use."""
        n = self.n
        self._links: tuple[np.ndarray, np.ndarray] | None = None  # the link inputs of the current outage
        self._down = np.zeros((n, n), dtype=bool)
        self._leader_down = np.zeros(n, dtype=bool)
        self._senders = np.zeros(0, dtype=np.int64)
        self._leader_rows = np.zeros(0, dtype=np.int64)
        self._weights = np.zeros((n, 0))
        self._held_messages = np.zeros((0, 6))
        self._held_acceleration = np.zeros((0, 3))
        self._fresh = np.zeros((0, 6))
        #: some message in use is a held one (the local errors need :meth:`correct`)
        self.stale = False

    def reset(self, p: np.ndarray, v: np.ndarray, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray) -> None:
        """Start the memory at ``t0``: every link is taken to have delivered the state at ``t0``."""
        self._end_outage()
        self._held.fill(0.0)
        self._held_leader.fill(0.0)
        self._store(p, v, p0, v0, a0)

    def _store(self, p: np.ndarray, v: np.ndarray, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray) -> None:
        last, lead = self._last, self._last_leader
        last[:, :3] = p
        last[:, 3:] = v
        lead[:3] = p0
        lead[3:6] = v0
        lead[6:] = a0

    def update(
        self,
        link_active: np.ndarray,
        leader_link_active: np.ndarray,
        p: np.ndarray,
        v: np.ndarray,
        p0: np.ndarray,
        v0: np.ndarray,
        a0: np.ndarray,
    ) -> bool:
        """Receive the messages of this step; True when every link is up (the fixed-graph law applies).

        Call once per step (and at initialisation, after :meth:`reset`) with the current inputs, before
        :meth:`correct` / :meth:`leader_acceleration`.
        """
        last = self._links
        if not (
            last is not None  # the same outage as at the last step: nothing to switch
            and not np.count_nonzero(link_active != last[0])
            and not np.count_nonzero(leader_link_active != last[1])
        ):
            if not np.count_nonzero(link_active != 1.0) and not np.count_nonzero(leader_link_active != 1.0):
                if last is not None:
                    self._end_outage()
                self._store(p, v, p0, v0, a0)
                return True
            self._switch(link_active, leader_link_active)  # reads the last step's messages: store after
        self._store(p, v, p0, v0, a0)
        return False

    def _switch(self, link_active: np.ndarray, leader_link_active: np.ndarray) -> None:
        """A new link pattern: hold the last step's message on every link that has just gone down."""
        n = self.n
        down = self._edges & (link_active == 0.0)
        leader_down = self._pinned & (leader_link_active == 0.0)
        jj, ii = np.nonzero(down & ~self._down)
        self._held[jj, ii] = self._last[ii]  # delivered at the last step, not at this one
        self._held_leader[leader_down & ~self._leader_down] = self._last_leader
        self._down, self._leader_down = down, leader_down
        self._links = (link_active.copy(), leader_link_active.copy())
        dj, di = np.nonzero(down)
        dl = np.flatnonzero(leader_down)
        nd, m = len(dj), len(dj) + len(dl)
        W = np.zeros((n, m))
        W[dj, np.arange(nd)] = self._adjacency[dj, di]
        W[dl, np.arange(nd, m)] = self._pinning[dl]
        self._weights = W
        self._senders = di
        self._leader_rows = dl
        self._held_messages = np.concatenate([self._held[dj, di], self._held_leader[dl, :6]])
        self._held_acceleration = self._held_leader[dl, 6:]
        self._fresh = np.zeros((m, 6))
        self.stale = m > 0

    def correct(self, e_p: np.ndarray, e_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The local errors with the held messages (:func:`formation.held_local_errors`); unchanged if none."""
        if not self.stale:
            return e_p, e_v
        fresh, nd = self._fresh, len(self._senders)
        fresh[:nd] = self._last[self._senders]
        fresh[nd:] = self._last_leader[:6]
        return formation.held_local_errors(e_p, e_v, self._weights, fresh, self._held_messages)

    def leader_acceleration(self, a0: np.ndarray) -> np.ndarray:
        """``v0_dot`` as each follower has it: (3,) ``a0`` itself when no leader link is held, else (N, 3)."""
        rows = self._leader_rows
        if not len(rows):
            return a0
        acc = np.empty((self.n, 3))
        acc[...] = a0
        acc[rows] = self._held_acceleration
        return acc

    def neighbour_states(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, N, 3) positions and velocities of sender i as follower j has them (current where delivered)."""
        view = np.empty((self.n, self.n, 6))
        view[...] = self._last
        view[self._down] = self._held[self._down]
        return view[..., :3], view[..., 3:]


class OuterSetup:
    """Constants derived once from the validated shared parameters, plus the shared outer-loop math.

    :attr:`sparse` (N >= :data:`SPARSE_MIN_AGENTS`): ``H`` (fixed or active graph) is a
    ``scipy.sparse.csr_array`` and :meth:`avoidance_or_none` searches the pairs within the bands
    (``neighbours.avoidance_sparse``); below, the dense ``H`` and the (N, K + N) gate. Either form gives
    the same terms; only the order of the sums differs (docs/scaling.md).
    """

    def __init__(self, params: dict[str, Any]):
        self.n = n = params["n_agents"]
        self.adjacency = params["adjacency"]
        self.pinning = params["pinning"]
        self.offsets = params["offsets"]
        self.mass = params["mass"]
        self.gravity = params["gravity"]
        self.actuation = params["actuation"]
        self.d_bar = self.adjacency.sum(axis=1) + self.pinning  # spec §1.4, > 0 (every follower reachable)
        self._neg_m_over_d = -(self.mass / self.d_bar)[:, None]
        self._neg_mb_over_d = -(self.mass * self.pinning / self.d_bar)[:, None]
        self._m_col = self.mass[:, None]
        self._mg = self.mass * self.gravity
        self.obstacle_centers = params["obstacle_centers"]
        self.obstacle_inner = params["obstacle_inner_radius"]
        self.obstacle_outer = params["obstacle_outer_radius"]
        self.repulsion_inner = params["repulsion_inner_radius"]
        self.repulsion_outer = params["repulsion_outer_radius"]
        self.obstacle_weight = params["obstacle_weight"]
        self.repulsion_weight = params["repulsion_weight"]
        self.clamp = params["barrier_clamp"]
        if params["repulsion_pairs"] == "all":
            self.pair_weights = np.ones((n, n)) - np.eye(n)
        else:
            self.pair_weights = self.adjacency.copy()
        self._pair_mask = self.pair_weights != 0.0
        #: neighbour-search forms from SPARSE_MIN_AGENTS followers (docs/scaling.md): H in CSR, sparse avoidance
        self.sparse = n >= SPARSE_MIN_AGENTS
        self._sparse_mask = None if params["repulsion_pairs"] == "all" else self.pair_weights
        self.H = self._consensus(formation.consensus_matrix(self.adjacency, self.pinning))  # spec §1.4, built once
        # the active graph (docs/faults.md, "drop the neighbour"): the fixed graph while every link is up
        self._nominal = (self.H, self.d_bar, self._neg_m_over_d, self._neg_mb_over_d)
        self.active_adjacency = self.adjacency
        self.active_pinning = self.pinning
        self.isolated: np.ndarray | None = None  # (N,) bool, followers with every link down; None: nobody
        self.links_nominal = True
        self.links_changed = False  # did the last apply_links change the active graph?
        self._last_links: tuple[np.ndarray, np.ndarray] | None = None  # the inputs the active graph is of
        k = len(self.obstacle_centers)
        self._k = k
        # distance gate: squared outer radius per (follower, point), 0 where a pair never acts (not built
        # for the sparse forms: avoidance_or_none searches the pairs instead of gating all of them)
        self._points = self._gate = None
        if not self.sparse:
            self._points = np.vstack([self.obstacle_centers, np.zeros((n, 3))])
            self._gate = np.hstack(
                [
                    np.broadcast_to(self.obstacle_outer**2, (n, k)),
                    np.where(self.pair_weights > 0.0, self.repulsion_outer**2, 0.0),
                ]
            )

    def _consensus(self, H: np.ndarray) -> np.ndarray | scipy.sparse.csr_array:
        """``H`` as the law uses it: the dense (N, N) array below :data:`SPARSE_MIN_AGENTS`, CSR from there.

        The CSR matrix is converted from the dense one, so it holds the same entries bit for bit (the
        degrees are numpy's row sums, as in :attr:`d_bar`; ``neighbours.consensus_matrix_sparse`` sums
        them in another order, which can differ in the last bit for non-integer weights). ``H @ xi`` in
        ``formation.local_errors_from_matrix`` works unchanged on either (O(edges) for CSR).
        """
        if not self.sparse:
            return H
        import scipy.sparse  # imported on first use: small fleets never need scipy (start-up)

        Hc = scipy.sparse.csr_array(H)
        Hc.sort_indices()
        return Hc

    def apply_links(self, link_active: np.ndarray, leader_link_active: np.ndarray) -> bool:
        """Switch ``H``, ``d_bar`` and the force factors to the active graph; True when every link is up.

        The active graph is rebuilt only when the link inputs differ from those it was built from
        (:attr:`links_changed`), a few us otherwise. Active graph (docs/faults.md, "drop the
        neighbour"): ``a_ji(t) = a_ji link_ji(t)``,
        ``b_j(t) = b_j leader_link_j(t)``, ``H(t) = L(t) + B(t)``, ``d_bar_j(t) = sum_i a_ji(t) + b_j(t)``
        (spec §1.4 with the time-varying weights). When every entry is 1 (the usual case, ~1.5 us to
        check) the constants built once are used, so the results are those of the fixed graph bit for
        bit. A follower with ``d_bar_j(t) = 0`` hears nobody: it is marked in :attr:`isolated` and its
        force factor uses ``d_bar = 1`` (its row of ``H`` is zero, so its local errors are exactly 0);
        the component then commands hover for it (:meth:`hover_rows`).
        """
        self.links_changed = False
        if not np.count_nonzero(link_active != 1.0) and not np.count_nonzero(leader_link_active != 1.0):
            if not self.links_nominal:
                self.reset_links()
                self.links_changed = True
            return True
        last = self._last_links
        if (
            not self.links_nominal
            and last is not None
            and not np.count_nonzero(link_active != last[0])
            and not np.count_nonzero(leader_link_active != last[1])
        ):
            return False  # the same outage as at the last step: the active graph is built already
        self._last_links = (link_active.copy(), leader_link_active.copy())
        self.links_changed = True
        A = self.adjacency * link_active
        b = self.pinning * leader_link_active
        d = A.sum(axis=1) + b
        self.H = self._consensus(np.diag(d) - A)  # formation.consensus_matrix, same operations
        self.d_bar = d
        iso = d <= 0.0
        self.isolated = iso if iso.any() else None
        safe = np.where(iso, 1.0, d)
        self._neg_m_over_d = -(self.mass / safe)[:, None]
        self._neg_mb_over_d = -(self.mass * b / safe)[:, None]
        self.active_adjacency, self.active_pinning = A, b
        self.links_nominal = False
        return False

    def reset_links(self) -> None:
        """Back to the fixed graph (every link up), forgetting the last active graph built."""
        self.H, self.d_bar, self._neg_m_over_d, self._neg_mb_over_d = self._nominal
        self.active_adjacency, self.active_pinning = self.adjacency, self.pinning
        self.isolated = None
        self.links_nominal = True
        self._last_links = None

    def new_link_hold(self, mode: str) -> LinkHold | None:
        """The receiver's memory for ``on_link_failure = mode``: a :class:`LinkHold` for "hold", None for "drop"."""
        return LinkHold(self.adjacency, self.pinning) if mode == "hold" else None

    def receive(self, inputs: dict[str, np.ndarray], hold: LinkHold | None, initial: bool = False) -> bool:
        """Apply this step's link state (docs/faults.md); True when every link is up.

        ``hold`` None ("drop"): :meth:`apply_links` (the active graph). Otherwise ("hold") the graph stays
        fixed and ``hold`` receives the step's messages (``initial``: first :meth:`LinkHold.reset` it with
        the inputs at ``t0``).
        """
        la, lb = inputs["link_active"], inputs["leader_link_active"]
        if hold is None:
            return self.apply_links(la, lb)
        msg = (inputs["position"], inputs["velocity"], inputs["leader_position"], inputs["leader_velocity"],
               inputs["leader_acceleration"])  # fmt: skip
        if initial:
            hold.reset(*msg)
        return hold.update(la, lb, *msg)

    def local_errors(self, inputs: dict[str, np.ndarray], hold: LinkHold | None) -> tuple[np.ndarray, np.ndarray]:
        """(e_p, e_v) of the law: ``H xi``, ``H (v - v0)`` on :attr:`H`, with the held messages if any (spec §2.1)."""
        e_p, e_v = formation.local_errors_from_matrix(
            self.H, inputs["position"], inputs["velocity"], self.offsets, inputs["leader_position"],
            inputs["leader_velocity"],
        )  # fmt: skip
        if hold is not None and hold.stale:
            return hold.correct(e_p, e_v)
        return e_p, e_v

    def leader_acceleration(self, inputs: dict[str, np.ndarray], hold: LinkHold | None) -> np.ndarray:
        """The ``v0_dot`` of the feed-forward: the input (3,), or per follower (N, 3) while a leader link is held."""
        a0 = inputs["leader_acceleration"]
        return a0 if hold is None else hold.leader_acceleration(a0)

    def hover_rows(self, U: np.ndarray, a_av: np.ndarray | None) -> np.ndarray:
        """Overwrite the isolated followers' rows of ``U`` with ``m g e3 - m a_av`` (hover plus avoidance).

        A follower that receives nobody has no formation information; it holds its velocity (zero
        commanded acceleration, gravity compensated) and keeps the sensing-based avoidance ``a_av``
        (an acceleration, m/s^2; None = 0). No-op when :attr:`isolated` is None.
        """
        iso = self.isolated
        if iso is None:
            return U
        U[iso] = 0.0
        U[iso, 2] = self._mg[iso]
        if a_av is not None:
            U[iso] -= self._m_col[iso] * a_av[iso]
        return U

    def avoidance(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """APF vector ``A_j`` and its derivative (spec §2.3 R-a), i.e. ``a_av,j`` of spec §5, (N, 3) each."""
        A, A_dot = self.avoidance_or_none(p, v)
        if A is None:
            return np.zeros((self.n, 3)), np.zeros((self.n, 3))
        return A, A_dot

    def avoidance_or_none(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """:meth:`avoidance`, with ``(None, None)`` when no pair is inside its band (A = A_dot = 0 exactly).

        Gate: squared distances of every (follower, obstacle) and (follower, follower) pair against the
        squared outer radius (one broadcast difference, ~3 us). Only when a block (obstacles, vehicles) has
        a pair inside is the barrier evaluated, and then only on the pairs where it can be non-zero
        (``avoidance.active_pairs``, with the distances the barrier itself uses), summed in the order of
        the full evaluation: the result equals ``avoidance.obstacle_apf`` + ``avoidance.vehicle_apf`` bit
        for bit (the other pairs add exact zeros), at a fraction of the ~100 us of the two full (N, K) and
        (N, N) evaluations.

        From :data:`SPARSE_MIN_AGENTS` followers: ``neighbours.avoidance_sparse`` (an (N, K) gate for the
        obstacles, a k-d tree search for the vehicle pairs within R_c), O(N K + N) instead of the O(N (K +
        N)) gate; the same terms summed in another order (equal to 1e-12 of the largest, docs/scaling.md).
        """
        if self.sparse:
            return neighbours.avoidance_sparse(
                p, v, self.obstacle_centers, self.obstacle_inner, self.obstacle_outer, self.obstacle_weight,
                self.repulsion_inner, self.repulsion_outer, self.repulsion_weight, self.clamp, self._sparse_mask,
            )  # fmt: skip
        k = self._k
        self._points[k:] = p
        diff = p[:, None, :] - self._points[None, :, :]
        near = vecdot(diff, diff) < self._gate
        if not np.count_nonzero(near):
            return None, None
        d = np.sqrt(np.add.reduce(diff * diff, -1))  # |p_j - c_k| and |p_j - p_i|, as the barrier computes them
        A = A_dot = None
        if k and np.count_nonzero(near[:, :k]):
            jj, kk = np.nonzero(avoidance.active_pairs(d[:, :k], self.obstacle_inner, self.obstacle_outer, self.clamp))
            if len(jj):
                S, S_dot = avoidance.pair_sums(
                    jj,
                    d[jj, kk],
                    diff[jj, kk],
                    v[jj],
                    self.obstacle_inner[kk],
                    self.obstacle_outer[kk],
                    self.clamp,
                    self.n,
                )
                A = self.obstacle_weight * S
                A_dot = self.obstacle_weight * S_dot
        if np.count_nonzero(near[:, k:]):
            act = avoidance.active_pairs(d[:, k:], self.repulsion_inner, self.repulsion_outer, self.clamp)
            jj, ii = np.nonzero(act & self._pair_mask)
            if len(jj):
                S, S_dot = avoidance.pair_sums(
                    jj,
                    d[jj, k + ii],
                    diff[jj, k + ii],
                    v[jj] - v[ii],
                    self.repulsion_inner,
                    self.repulsion_outer,
                    self.clamp,
                    self.n,
                    self.pair_weights[jj, ii],
                )
                a = self.repulsion_weight * S
                a_dot = self.repulsion_weight * S_dot
                if A is None:
                    A, A_dot = a, a_dot
                else:
                    A = A + a
                    A_dot = A_dot + a_dot
        if A is None:  # a gated pair with a zero barrier (on the band's edge)
            return None, None
        return A, A_dot

    def consensus_thrust_vector(
        self, e_v_dot_des: np.ndarray, leader_acceleration: np.ndarray, a_av: np.ndarray | None
    ) -> np.ndarray:
        """``U_j = (m_j/d_bar_j)[d_bar_j g e3 - b_j v0_dot - e_v_dot_des,j] - m_j a_av,j`` (spec §5).

        With the plant ``m v_dot = m g e3 - U`` this makes ``d_bar v_dot_j = b_j v0_dot + e_v_dot_des,j
        + d_bar a_av,j``, i.e. ``e_v_dot_j = e_v_dot_des,j + d_bar a_av,j - sum_i a_ji v_dot_i``
        (neighbours' accelerations are not fed forward). Pass ``a_av = 0`` for a method whose avoidance
        lives in its own surface.
        """
        U = self._neg_m_over_d * e_v_dot_des + self._neg_mb_over_d * leader_acceleration
        U[:, 2] += self._mg
        if a_av is not None:  # None: a_av = 0 (no avoidance band active, see avoidance_or_none)
            U -= self._m_col * a_av
        return self.hover_rows(U, a_av)


class CommandOutput:
    """The outer loop's output step ``U -> outputs`` (spec §2.10), shared by every outer method.

    Actuation ``force`` (Mode D): ``thrust_vector = U``, ``thrust = |U|``, ``attitude_desired = [0,0,0,1]``,
    zero desired rates, nothing limited. Actuation ``thrust`` (Mode C): ``U`` through the
    :class:`AttitudeCommandShaper`; ``thrust_vector`` is then the *limited* ``U`` and ``attitude_desired``
    the filtered command ``Qbar`` (parameter ``command_attitude = "raw"``: the raw extraction). List the attribute
    holding this object in the component's ``STATE``: its shaper state deep-copies exactly.
    """

    def __init__(self, params: dict[str, Any]):
        self.shaper: AttitudeCommandShaper | None = None
        self.n = params["n_agents"]
        if params["actuation"] == "thrust":
            self.shaper = AttitudeCommandShaper(
                self.n,
                params["mass"],
                params["gravity"],
                thrust_min_factor=params["thrust_min_factor"],
                thrust_max_factor=params["thrust_max_factor"],
                tilt_max_deg=params["tilt_max_deg"],
                filter_omega=params["command_filter_omega"],
                filter_zeta=params["command_filter_zeta"],
                filtered_attitude=params["command_attitude"] == "filtered",
                safety={
                    "radius": params["safety_radius"],
                    "a_brake": params["safety_brake"],
                    "latency": params["safety_latency"],
                    "alpha": params["safety_alpha"],
                }
                if params["safety_filter"]
                else None,
            )

    def _write(
        self,
        out: dict[str, np.ndarray],
        U: np.ndarray,
        Q: np.ndarray,
        h: float | None,
        p: np.ndarray | None = None,
        v: np.ndarray | None = None,
    ) -> np.ndarray | None:
        if self.shaper is None:
            out["thrust_vector"][...] = U
            np.sqrt(vecdot(U, U), out=out["thrust"])
            return None
        if h is None:
            T, Qd, wd, wd_dot, limited = self.shaper.initialize(U, Q, p, v)
        else:
            T, Qd, wd, wd_dot, limited = self.shaper.step(U, Q, h, p, v)
        out["thrust_vector"][...] = self.shaper.U_limited
        out["thrust"][...] = T
        out["attitude_desired"][...] = Qd
        out["rate_desired"][...] = wd
        out["rate_desired_dot"][...] = wd_dot
        return limited

    def initialize(
        self,
        U: np.ndarray,
        Q: np.ndarray,
        outputs: dict[str, np.ndarray],
        position: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """Write the outputs at t0 (filter started at rest on ``Q_d(0)``); return the (N,) limit mask.

        The mask is None in actuation ``force`` (nothing is ever limited). ``position``, ``velocity``
        (N, 3) feed the optional Mode C safety filter (``safety_filter``); without them it is not applied.
        """
        if self.shaper is None:
            outputs["attitude_desired"][...] = [0.0, 0.0, 0.0, 1.0]
            outputs["rate_desired"][...] = 0.0
            outputs["rate_desired_dot"][...] = 0.0
        return self._write(outputs, U, Q, None, position, velocity)

    def step(
        self,
        U: np.ndarray,
        Q: np.ndarray,
        h: float,
        outputs: dict[str, np.ndarray],
        position: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """Write the outputs for ``U`` held over the step of size ``h``; return the (N,) limit mask (or None)."""
        return self._write(outputs, U, Q, h, position, velocity)


def attach_link_hold(comp: Component) -> None:
    """``comp._hold``: the receiver's memory for ``comp.params["on_link_failure"]`` (None for "drop"), made
    part of the component's ``STATE`` when it exists (so get_state/set_state snapshot it)."""
    comp._hold = comp._setup.new_link_hold(comp.params["on_link_failure"])
    if comp._hold is not None:
        comp.STATE = type(comp).STATE + ("_hold",)


class ConsensusOuterLoop(Component):
    """The frame of the baseline outer loops (spec §5): local errors on the active graph or the held
    messages, the APF avoidance ``a_av``, the consensus thrust vector and the command output.

    A subclass gives :meth:`error_acceleration` (the desired ``e_v_dot`` from the local errors) and may
    append ports in :meth:`extra_variables`; everything else is the same for CCFC and FTC.

    Speed: with the numba kernels (``components/jit.py``) and a law the kernel knows (:meth:`kernel_law`),
    the common step (actuation ``force``, ``on_link_failure = "drop"``, every link up) is one call of
    ``jit_kernels.consensus_outer_step`` that writes the outputs in place (~10x cheaper at N = 6); the
    initialisation, Mode C (the shaper), "hold", link outages and the steps back to the fixed graph take
    the numpy methods here, which remain the reference.
    """

    KIND = "outer"
    STATE = ("_command",)  # + "_hold" under on_link_failure = "hold" (attach_link_hold)

    def _validate_parameters(self) -> None:
        validate_outer_parameters(self.name, self.params)

    def _declare(self) -> list[Variable]:
        self._setup = OuterSetup(self.params)
        self._command = CommandOutput(self.params)
        attach_link_hold(self)
        return outer_variables(self.params["n_agents"]) + self.extra_variables(self.params["n_agents"])

    def extra_variables(self, n: int) -> list[Variable]:
        """Method-specific ports appended to :func:`outer_variables` (none by default)."""
        return []

    def error_acceleration(self, e_p: np.ndarray, e_v: np.ndarray) -> np.ndarray:
        """The desired error acceleration (N, 3) from the local errors (the method's law)."""
        raise NotImplementedError

    def kernel_law(self) -> tuple[str, list[float]] | None:
        """The law as ``jit_kernels.consensus_outer_step`` takes it: (name in ``CONSENSUS_LAWS``, its
        parameters), or None when the kernel does not know it (numpy path only, the default)."""
        return None

    def _thrust_vector(self, initial: bool = False) -> np.ndarray:
        s, i = self._setup, self.inputs
        p, v = i["position"], i["velocity"]
        s.receive(i, self._hold, initial)  # the active graph, or the held messages (docs/faults.md)
        e_p, e_v = s.local_errors(i, self._hold)
        a_av, _ = s.avoidance_or_none(p, v)  # None: no band active, a_av = 0
        if a_av is None:
            self.outputs["avoidance"].fill(0.0)
        else:
            self.outputs["avoidance"][...] = a_av
        des = self.error_acceleration(e_p, e_v)
        return s.consensus_thrust_vector(des, s.leader_acceleration(i, self._hold), a_av)

    def _initialize(self, t0: float) -> None:
        limited = self._command.initialize(self._thrust_vector(True), self.inputs["quaternion"], self.outputs)
        write_limited_branch(self.outputs["branch"], limited, self._setup.isolated)
        self._setup_kernels()

    def _step(self, t: float, h: float) -> None:
        if self._kernels is not None and self._setup.links_nominal and self._step_compiled():
            return
        limited = self._command.step(self._thrust_vector(), self.inputs["quaternion"], h, self.outputs)
        write_limited_branch(self.outputs["branch"], limited, self._setup.isolated)

    # --- compiled step (numba, ``jit``): the common case in one kernel call ------------------------------
    def _setup_kernels(self) -> None:
        """Select the kernel for the cases it covers: a known law, actuation force, "drop" (no receiver memory).

        Packs the scalar parameters into one array (numba's dispatch costs ~0.1 us per argument):
        ``[clamp, R_d, R_c, f1 (3), f2 (3), law id, law parameters]``, and the obstacles into (K, 5) rows.
        """
        self._kernels = None
        law = self.kernel_law()
        if law is None or self._hold is not None or self._command.shaper is not None:
            return
        kernels = jit.kernels()
        if kernels is None:
            return
        s = self._setup
        name, values = law
        self._k_prm = np.array(
            [s.clamp, s.repulsion_inner, s.repulsion_outer, *s.obstacle_weight, *s.repulsion_weight,
             kernels.CONSENSUS_LAWS[name], *values], dtype=float,
        )  # fmt: skip
        self._k_obstacles = np.ascontiguousarray(
            np.column_stack([s.obstacle_centers, s.obstacle_inner, s.obstacle_outer]), dtype=float
        )
        self._k_pair_w = np.ascontiguousarray(s.pair_weights, dtype=float)
        if s.sparse:  # candidates within R_c + skin, rebuilt when some follower has moved skin / 2
            self._k_lists = neighbours.VerletLists(s.repulsion_outer, NEIGHBOUR_SKIN)
            self._k_pairs = None
        else:  # constant: every pair with a non-zero weight, each row's columns ascending
            self._k_lists = None
            self._k_pairs = neighbours.csr_arrays(s.pair_weights != 0.0)[:2]
        self._k_no_sliding = np.zeros((0, 3))  # the kernel writes s only into an (N, 3) "sliding" output
        self._k_graph = None  # (H, its CSR arrays, the per-follower table) of the fixed graph, built on first use
        self._kernels = kernels

    def _kernel_graph(self) -> tuple:
        """(H, H_ptr, H_idx, H_val, fleet) of the fixed graph for ``consensus_outer_step``, built once.

        Used while every link is up, so :attr:`OuterSetup.H` and the force factors are the fixed graph's;
        ``H`` goes in CSR (columns ascending), ``fleet`` rows are [D_j, -m_j/d_bar_j, -m_j b_j/d_bar_j,
        m_j g, m_j] (the factors of :meth:`OuterSetup.consensus_thrust_vector`, the same doubles).
        """
        s = self._setup
        graph = self._k_graph
        if graph is None or graph[0] is not s.H:
            csr = neighbours.csr_arrays(s.H)  # dense, or CSR from OuterSetup._consensus
            fleet = np.column_stack([s.offsets, s._neg_m_over_d[:, 0], s._neg_mb_over_d[:, 0], s._mg, s._m_col[:, 0]])
            graph = self._k_graph = (s.H, *csr, np.ascontiguousarray(fleet, dtype=float))
        return graph

    def _step_compiled(self) -> bool:
        """One ``consensus_outer_step`` call; False (nothing written) when some link is down: numpy path.

        The buffers are looked up at every step (an FMU adapter may rebind them to its own after the
        initialisation). The repulsion candidates are every weighted pair below :data:`SPARSE_MIN_AGENTS`,
        ``neighbours.VerletLists`` from there (a superset of the pairs within R_c: the same non-zero terms
        in the same order as a loop over all pairs; docs/scaling.md).
        """
        if self._kernels.consensus_outer_step(*self.compiled_step_args()):
            return False
        self._setup.links_changed = False  # as OuterSetup.apply_links with every link up
        return True

    def compiled_step_args(self) -> tuple:
        """The arguments of ``jit_kernels.consensus_outer_step`` on the current buffers and graph.

        Shared with the compiled loop (``jit_kernels.run_block``), which keeps the tuple while the graph is constant
        (fewer than ``SPARSE_MIN_AGENTS`` followers, every link up).
        """
        i, o = self.inputs, self.outputs
        nb = self._k_pairs if self._k_lists is None else self._k_lists.lists(i["position"])
        _, H_ptr, H_idx, H_val, fleet = self._kernel_graph()
        return (
            i["position"], i["velocity"], i["leader_position"], i["leader_velocity"], i["leader_acceleration"],
            i["link_active"], i["leader_link_active"], H_ptr, H_idx, H_val, *nb, self._k_pair_w, fleet,
            self._k_obstacles, self._k_prm, o["thrust_vector"], o["thrust"], o["avoidance"], o["branch"],
            o.get("sliding", self._k_no_sliding),
        )  # fmt: skip

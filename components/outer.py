"""What every outer (formation) loop shares: parameters, ports, the graph's messages, avoidance, command.

The outer loops (``OuterAftntsc``, ``OuterCcfc``, ``OuterFtc``) differ only in how they compute the thrust
vector ``U_j`` of each follower (N; the force on the body is ``-U``; hover is ``U = m g e3``). Around that:

* the shared parameters (:func:`outer_parameter_specs`), their cross-checks (:func:`validate_outer_parameters`)
  and ports (:func:`outer_variables`);
* the frame's kernel data (:class:`FrameParams`, :class:`FrameState`, :class:`FrameWork`) and its laws:
  :func:`frame_inputs` (this step's messages and link weights, the local errors, the avoidance vector),
  :func:`frame_command` (U to the command ports: U itself in actuation "force"; through the optional
  safety filter and the command shaper in actuation "thrust"), :func:`hover` (the command of a follower
  that hears nobody);
* :class:`OuterLoop`, the component frame the three methods subclass.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from quadfleet.components import formation
from quadfleet.components.avoidance import (
    AvoidanceWork,
    Obstacles,
    Repulsion,
    avoidance,
    new_avoidance_work,
    obstacle_pairs,
)
from quadfleet.components.barrier import BarrierFloor
from quadfleet.components.command_shaper import (
    ShaperParams,
    ShaperState,
    force_command,
    shape_start,
    shape_step,
    write_command,
)
from quadfleet.components.formation import Graph, Messages, graph_of, new_messages, unreachable_followers
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.kernel import law, rows, select
from quadfleet.components.neighbours import DEFAULT_SKIN, PairList, new_pair_list
from quadfleet.components.safety_filter import SafetyParams, filter_thrust_vectors
from quadfleet.components.vec import put3, scale3, sub3, vec3, vec4, vector
from quadfleet.errors import ScenarioError

#: the paper's obstacles ``p_bk`` (x = the leader's x at t = 20, 40, 60 s)
DEFAULT_OBSTACLES = [
    [-0.1 * math.sin(10.0 / math.pi), 50.0, 10.0],
    [-0.1 * math.sin(20.0 / math.pi), 106.0, 23.5],
    [-0.1 * math.sin(30.0 / math.pi), 159.0, 39.5],
]
#: the printed offsets D1..D6 with D5 = [-0.2, 6, -3] (the printed D5 lies 0.70 m from D1; docs/deviations.md)
DEFAULT_OFFSETS = [
    [0.5, 6.0, 3.0],
    [0.5, 3.0, 6.0],
    [-0.75, -6.0, -2.0],
    [-0.25, -3.0, 4.0],
    [-0.2, 6.0, -3.0],
    [0.2, -2.0, -7.0],
]
AVOIDANCE_WEIGHT = [0.001, 0.0015, 0.0015]  # the paper's f1 = f2
#: what a failed link means to the receiver (parameter ``on_link_failure``, docs/faults.md): "drop" the
#: neighbour from the law (the active graph), or "hold" the last value it delivered (zero-order hold)
LINK_FAILURE_MODES = ("drop", "hold")
#: the ``branch`` output: 0 nominal, 1 singular strip (AFTNTSC), 2 command limited (actuation thrust),
#: 3 every link of the follower down (it hovers, docs/faults.md)
BRANCH_NOMINAL, BRANCH_STRIP, BRANCH_LIMITED, BRANCH_NO_LINK = 0, 1, 2, 3


def ring_adjacency(n: int) -> np.ndarray:
    """Undirected unit-weight ring 1-2-...-n-1 (the default graph for n = 6)."""
    A = np.zeros((n, n))
    if n > 1:
        idx = np.arange(n)
        A[idx, (idx + 1) % n] = 1.0
        A[(idx + 1) % n, idx] = 1.0
    return A


def outer_parameter_specs() -> tuple[ParameterSpec, ...]:
    """The parameters every outer loop accepts (docs/architecture.md), with the paper's Simulation I defaults."""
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
        ParameterSpec(
            "barrier_clamp",
            0.05,
            "1",
            "the barrier of eq. 5 leaves the printed function below r + clamp (R - r) (docs/deviations.md)",
            minimum=0.0,
        ),
        ParameterSpec(
            "barrier_extension",
            "tangent",
            "",
            "below r + clamp (R - r) the barrier continues along its tangent there (tangent, default: it "
            "keeps growing) or holds its value (constant)",
            kind="str",
            choices=("tangent", "constant"),
        ),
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
        var("avoidance", "output", (n, 3), "m/s2", "velocity-level avoidance vector A_j (the baselines' a_av,j)"),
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


class FrameParams(NamedTuple):
    """The constants every outer loop's step uses."""

    offsets: np.ndarray  # (N, 3) D_j
    mass: np.ndarray  # (N,) m_j
    gravity: float
    thrust_mode: bool  # actuation "thrust" (Mode C): U through the shaper
    graph: Graph
    obstacles: Obstacles
    repulsion: Repulsion
    obstacle_weight: np.ndarray  # (3,) f1
    repulsion_weight: np.ndarray  # (3,) f2
    floor: BarrierFloor  # the barrier near its inner radius
    shaper: ShaperParams
    safety: SafetyParams
    row_lo: int  # the followers whose command this component computes: rows row_lo .. row_hi - 1
    row_hi: int


class FrameState(NamedTuple):
    messages: Messages
    pairs: PairList
    shaper: ShaperState


class FrameWork(NamedTuple):
    e_p: np.ndarray  # (N, 3) local errors
    e_v: np.ndarray
    A: np.ndarray  # (N, 3) avoidance vector and its rate
    A_dot: np.ndarray
    avoidance: AvoidanceWork
    U: np.ndarray  # (N, 3) the method's thrust vectors
    limited: np.ndarray  # (N,) 1 where a command limit (or the safety filter) acted
    correction: np.ndarray  # (N, 3) safety filter scratch
    safety_active: np.ndarray  # (N,)


@law
def frame_inputs(fp: FrameParams, fs: FrameState, fw: FrameWork, u, initial: bool) -> None:
    """This step's messages and link weights (docs/faults.md), the local errors and the avoidance vector."""
    m = fs.messages
    if initial:
        formation.start_messages(fp.graph, m, u.position, u.velocity, u.leader_position, u.leader_velocity,
                                 u.leader_acceleration)  # fmt: skip
    formation.receive(fp.graph, m, u.link_active, u.leader_link_active, u.position, u.velocity, u.leader_position,
                      u.leader_velocity, u.leader_acceleration)  # fmt: skip
    formation.local_errors(fp.graph, m, u.position, u.velocity, fp.offsets, fw.e_p, fw.e_v)
    avoidance(fp.obstacles, fp.repulsion, fs.pairs, fp.obstacle_weight, fp.repulsion_weight, fp.floor, u.position,
              u.velocity, fw.avoidance, fw.A, fw.A_dot)  # fmt: skip


@law
def isolated(fs: FrameState, j):
    """Follower ``j`` hears nobody (every link down under ``drop``): an element condition."""
    return fs.messages.degree[j] <= 0.0


@law
def hover(fp: FrameParams, j, a_av):
    """``m_j (g e3 - a_av)``: the command of a follower without information, which holds its velocity and
    keeps the sensing-based avoidance ``a_av`` (an acceleration)."""
    return scale3(fp.mass[j], sub3(vector(0.0, 0.0, fp.gravity), a_av))


@law
def consensus_thrust(fp: FrameParams, fs: FrameState, j, e_v_dot_des, a_av):
    """The baselines' force law ``U_j = (m_j/d_bar_j)[d_bar_j g e3 - b_j v0_dot - e_v_dot_des] - m_j a_av``.

    With the plant ``m v_dot = m g e3 - U`` this makes ``d_bar v_dot_j = b_j v0_dot + e_v_dot_des +
    d_bar a_av`` (neighbours' accelerations are not fed forward); ``a_av`` is the avoidance vector A used
    as an acceleration. A follower that hears nobody hovers (:func:`hover`).
    """
    m = fs.messages
    degree = m.degree[j]
    gravity = vector(0.0, 0.0, fp.gravity)
    inner = sub3(sub3(scale3(degree, gravity), formation.leader_feedforward(m, j)), e_v_dot_des)
    U = sub3(scale3(fp.mass[j] / select(degree > 0.0, degree, 1.0), inner), scale3(fp.mass[j], a_av))
    alone = isolated(fs, j)
    return select(alone, hover(fp, j, a_av), U)


@law
def frame_command(fp: FrameParams, fs: FrameState, fw: FrameWork, u, y, h: float, initial: bool) -> None:
    """The command ports from the thrust vectors ``fw.U``; ``fw.limited`` marks the followers a limit held.

    Actuation "force": U, |U|, the level attitude and zero desired rates. Actuation "thrust": the optional
    braking-distance safety filter on U (fleet-wide: it needs every pair), then the command shaper of each
    follower (limits, thrust, desired attitude and rates).
    """
    lo, hi = fp.row_lo, fp.row_hi
    if not fp.thrust_mode:
        for j in rows(lo, hi):
            force_command(y, j, vec3(fw.U, j))
            fw.limited[j] = 0.0
        return
    if fp.safety.on:
        filter_thrust_vectors(fp.safety, fw.U, u.position, u.velocity, fp.mass, fp.gravity, fw.correction,
                              fw.safety_active)  # fmt: skip
    for j in rows(lo, hi):
        Q = vec4(u.quaternion, j)
        if initial:
            U_lim, T, Qd, limited = shape_start(fp.shaper, fs.shaper, j, vec3(fw.U, j), Q)
            zero = scale3(0.0, U_lim)
            write_command(y, j, U_lim, T, Qd, zero, zero)
        else:
            U_lim, T, Qd, w_d, w_d_dot, limited = shape_step(fp.shaper, fs.shaper, j, vec3(fw.U, j), Q, h)
            write_command(y, j, U_lim, T, Qd, w_d, w_d_dot)
        active = fw.safety_active[j] > 0.0 if fp.safety.on else False
        fw.limited[j] = select(np.logical_or(limited, active), 1.0, 0.0)


def _pair_weights(params: dict[str, Any]) -> np.ndarray:
    n = params["n_agents"]
    if params["repulsion_pairs"] == "all":
        return np.ones((n, n)) - np.eye(n)
    return params["adjacency"].copy()


def frame_data(
    params: dict[str, Any], rows_: tuple[int, int] | None = None
) -> tuple[FrameParams, FrameState, FrameWork]:
    """The frame's kernel data for validated shared parameters (``rows_``: the followers computed)."""
    p = params
    n = p["n_agents"]
    lo, hi = rows_ if rows_ is not None else (0, n)
    hold = p["on_link_failure"] == "hold"
    graph = graph_of(p["adjacency"], p["pinning"], hold)
    weights = _pair_weights(p)
    keep = np.zeros(n, dtype=bool)
    keep[lo:hi] = True
    weights[~keep] = 0.0  # only the computed followers' repulsion pairs
    obstacles = obstacle_pairs(p["obstacle_centers"], p["obstacle_inner_radius"], p["obstacle_outer_radius"], n)
    inside = keep[obstacles.rows]
    obstacles = obstacles._replace(rows=obstacles.rows[inside], cols=obstacles.cols[inside])
    mg = p["mass"] * p["gravity"]
    shaper = ShaperParams(
        thrust_min=np.ascontiguousarray(p["thrust_min_factor"] * mg),
        thrust_max=np.ascontiguousarray(p["thrust_max_factor"] * mg),
        tan_tilt=float(np.tan(np.radians(p["tilt_max_deg"]))),
        omega=float(p["command_filter_omega"]),
        zeta=float(p["command_filter_zeta"]),
        filtered=p["command_attitude"] == "filtered",
    )
    # the safety filter's pairs are the vehicles j senses (w_ji != 0, as the repulsion): every other vehicle for
    # "all", the graph neighbours for "neighbours" (the per-vehicle layout feeds j nothing else)
    pr, pc = np.nonzero(weights != 0.0)
    safety = SafetyParams(
        on=bool(p["safety_filter"]) and p["actuation"] == "thrust",
        radius=float(p["safety_radius"]),
        brake=float(p["safety_brake"]),
        latency=float(p["safety_latency"]),
        alpha=float(p["safety_alpha"]),
        rows=pr.astype(np.int64),
        cols=pc.astype(np.int64),
    )
    fp = FrameParams(
        offsets=np.ascontiguousarray(p["offsets"], dtype=float),
        mass=np.ascontiguousarray(p["mass"], dtype=float),
        gravity=float(p["gravity"]),
        thrust_mode=p["actuation"] == "thrust",
        graph=graph,
        obstacles=obstacles,
        repulsion=Repulsion(
            float(p["repulsion_inner_radius"]), float(p["repulsion_outer_radius"]), weights, DEFAULT_SKIN
        ),
        obstacle_weight=np.array(p["obstacle_weight"], dtype=float),
        repulsion_weight=np.array(p["repulsion_weight"], dtype=float),
        floor=BarrierFloor(float(p["barrier_clamp"]), 1.0 if p["barrier_extension"] == "tangent" else 0.0),
        shaper=shaper,
        safety=safety,
        row_lo=int(lo),
        row_hi=int(hi),
    )
    unit = np.zeros((n, 4))
    unit[:, 3] = 1.0
    fs = FrameState(
        new_messages(n, len(graph.rows)),
        new_pair_list(n, weights),
        ShaperState(unit.copy(), np.zeros((n, 4)), unit.copy()),
    )
    fw = FrameWork(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), new_avoidance_work(n),
                   np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3)), np.zeros(n))  # fmt: skip
    return fp, fs, fw


class BaselineInputs(NamedTuple):
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    leader_position: np.ndarray
    leader_velocity: np.ndarray
    leader_acceleration: np.ndarray
    link_active: np.ndarray
    leader_link_active: np.ndarray


class BaselineOutputs(NamedTuple):
    thrust_vector: np.ndarray
    thrust: np.ndarray
    attitude_desired: np.ndarray
    rate_desired: np.ndarray
    rate_desired_dot: np.ndarray
    avoidance: np.ndarray
    branch: np.ndarray
    sliding: np.ndarray  # FTC's s (an empty (0, 3) array for CCFC)


class BaselineState(NamedTuple):
    frame: FrameState


class BaselineWork(NamedTuple):
    frame: FrameWork


@law
def baseline_finish(fp: FrameParams, fs: FrameState, fw: FrameWork, u, y, h: float, initial: bool) -> None:
    """The command ports and ``branch`` of a baseline after its thrust vectors are in ``fw.U``."""
    frame_command(fp, fs, fw, u, y, h, initial)
    for j in rows(fp.row_lo, fp.row_hi):
        branch = select(fw.limited[j] > 0.0, BRANCH_LIMITED, BRANCH_NOMINAL)
        y.branch[j] = select(isolated(fs, j), BRANCH_NO_LINK, branch)
        put3(y.avoidance, j, vec3(fw.A, j))


class OuterLoop(Component):
    """The component frame of the outer loops: shared parameters, validation, ports and kernel data.

    A method subclass gives ``PARAMETERS`` (:func:`outer_parameter_specs` plus its gains), its internals'
    ports (:meth:`extra_variables`) and :meth:`_build` (its kernel data around :func:`frame_data`).
    """

    KIND = "outer"

    def _validate_parameters(self) -> None:
        validate_outer_parameters(self.name, self.params)

    def extra_variables(self, n: int) -> list[Variable]:
        """Method-specific ports (placed before ``avoidance`` and ``branch``)."""
        return []

    def _declare(self) -> list[Variable]:
        n = self.params["n_agents"]
        shared = outer_variables(n)
        head = [v for v in shared if v.name not in ("avoidance", "branch", "link_active", "leader_link_active")]
        tail = [v for v in shared if v.name in ("avoidance", "branch", "link_active", "leader_link_active")]
        return head + self.extra_variables(n) + tail

    def _failure(self, status: int, t: float, h: float) -> Exception:
        from quadfleet.errors import ComponentError

        if status == STEP_TOO_LONG:
            return ComponentError(self.name, t, self.step_limit_message(h))
        return ComponentError(self.name, t, f"failed with status {status}")

    def step_limit_message(self, h: float) -> str:
        return f"step h = {h} s is not allowed"


#: kernel status of a step longer than the method's filter allows
STEP_TOO_LONG = 1

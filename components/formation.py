"""The formation graph, the messages its links deliver, and the local formation errors (eq. 6-7).

Follower j receives from its graph neighbours i (``a_ji > 0``) and, if pinned (``b_j > 0``), from the
leader. With the true formation error ``xi_j = p_j - p0 - D_j`` the local errors are

    e_pj = sum_i a_ji (xi_j - xi_i) + b_j xi_j,        e_vj = sum_i a_ji (v_j - v_i) + b_j (v_j - v0)

i.e. ``e_p = (H (x) I3) xi`` with ``H = L + B``. Each graph edge ``q`` (receiver ``rows[q]``, sender
``cols[q]``) delivers a message, the sender's ``[p, v]``, and each leader link the leader's
``[p0, v0, v0_dot]``. A failed link (its ``link_active`` entry 0, docs/faults.md) delivers nothing:

* ``drop``: the receiver drops the sender from its law: ``a_ji(t) = a_ji link_ji(t)``,
  ``b_j(t) = b_j leader_link_j(t)`` (the active graph), so ``d_bar_j(t) = sum_i a_ji(t) + b_j(t)``; a
  follower with ``d_bar_j(t) = 0`` hears nobody (the outer loops command hover for it);
* ``hold``: the receiver keeps using the last message the link delivered (zero-order hold); the weights
  stay those of the fixed graph.

Written with the messages, one form holds for both: ``e_pj = sum_q w_q ((p_j - D_j) - (P_q - D_i)) +
b_j(t) ((p_j - D_j) - P0_j)`` with ``P_q`` the message of edge q (the sender's current position while the
link is up) and ``P0_j`` follower j's leader message.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np

from quadfleet.components.kernel import law, rows, scatter_add, scatter_add2, select
from quadfleet.components.vec import put3, scale3, sub3, vec3


class Graph(NamedTuple):
    """The fixed formation graph as directed edges (receiver, sender) and the pinning gains."""

    rows: np.ndarray  # int64 (E,) receiver j of edge q
    cols: np.ndarray  # int64 (E,) sender i
    weights: np.ndarray  # (E,) a_ji
    pinning: np.ndarray  # (N,) b_j
    hold: bool  # a failed link: True hold the last message, False drop the sender


class Messages(NamedTuple):
    """What each link delivered last (the current values while it is up) and the weights in use."""

    position: np.ndarray  # (E, 3) P_q
    velocity: np.ndarray  # (E, 3) V_q
    leader_position: np.ndarray  # (N, 3) P0_j
    leader_velocity: np.ndarray  # (N, 3) V0_j
    leader_acceleration: np.ndarray  # (N, 3) A0_j
    weights: np.ndarray  # (E,) w_q(t)
    pinning: np.ndarray  # (N,) b_j(t)
    degree: np.ndarray  # (N,) d_bar_j(t) = sum of w_q over j's edges + b_j(t)


def graph_of(adjacency: np.ndarray, pinning: np.ndarray, hold: bool) -> Graph:
    """The edges of an adjacency matrix (``a_ji`` at row j, column i), row-major."""
    r, c = np.nonzero(adjacency)
    return Graph(r.astype(np.int64), c.astype(np.int64), adjacency[r, c].astype(float), pinning.astype(float), hold)


def new_messages(n: int, edges: int) -> Messages:
    return Messages(
        np.zeros((edges, 3)), np.zeros((edges, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
        np.zeros(edges), np.zeros(n), np.zeros(n),
    )  # fmt: skip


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


@law
def receive(g: Graph, m: Messages, link_active, leader_link_active, p, v, p0, v0, a0) -> None:
    """This step's messages and weights from the link state (``link_active[j, i]``, ``leader_link_active[j]``).

    A link that is up delivers the sender's current values. Under ``hold`` a link that is down leaves its
    last message in place; under ``drop`` its weight is 0.
    """
    for q in rows(0, g.rows.shape[0]):
        j, i = g.rows[q], g.cols[q]
        up = link_active[j, i] != 0.0
        for c in range(3):
            m.position[q, c] = select(up, p[i, c], m.position[q, c])
            m.velocity[q, c] = select(up, v[i, c], m.velocity[q, c])
        m.weights[q] = g.weights[q] if g.hold else g.weights[q] * select(up, 1.0, 0.0)
    n = p.shape[0]
    for j in rows(0, n):
        up = leader_link_active[j] != 0.0
        for c in range(3):
            m.leader_position[j, c] = select(up, p0[c], m.leader_position[j, c])
            m.leader_velocity[j, c] = select(up, v0[c], m.leader_velocity[j, c])
            m.leader_acceleration[j, c] = select(up, a0[c], m.leader_acceleration[j, c])
        m.pinning[j] = g.pinning[j] if g.hold else g.pinning[j] * select(up, 1.0, 0.0)
        m.degree[j] = m.pinning[j]
    for q in rows(0, g.rows.shape[0]):
        scatter_add(m.degree, g.rows[q], m.weights[q])


@law
def start_messages(g: Graph, m: Messages, p, v, p0, v0, a0) -> None:
    """The messages at t0: every link has just delivered (the memory of ``hold`` starts at t0)."""
    for q in rows(0, g.rows.shape[0]):
        i = g.cols[q]
        for c in range(3):
            m.position[q, c] = p[i, c]
            m.velocity[q, c] = v[i, c]
    for j in rows(0, p.shape[0]):
        for c in range(3):
            m.leader_position[j, c] = p0[c]
            m.leader_velocity[j, c] = v0[c]
            m.leader_acceleration[j, c] = a0[c]


@law
def local_errors(g: Graph, m: Messages, p, v, offsets, e_p, e_v) -> None:
    """The local errors ``e_p``, ``e_v`` (N, 3) from the messages and weights of this step (eq. 6-7)."""
    for j in rows(0, p.shape[0]):
        own = sub3(vec3(p, j), vec3(offsets, j))
        put3(e_p, j, scale3(m.pinning[j], sub3(own, vec3(m.leader_position, j))))
        put3(e_v, j, scale3(m.pinning[j], sub3(vec3(v, j), vec3(m.leader_velocity, j))))
    for q in rows(0, g.rows.shape[0]):
        j, i = g.rows[q], g.cols[q]
        dp = sub3(sub3(vec3(p, j), vec3(offsets, j)), sub3(vec3(m.position, q), vec3(offsets, i)))
        dv = sub3(vec3(v, j), vec3(m.velocity, q))
        for c in range(3):
            scatter_add2(e_p, j, c, m.weights[q] * dp[c])
            scatter_add2(e_v, j, c, m.weights[q] * dv[c])


@law
def leader_feedforward(m: Messages, j):
    """``b_j(t) v0_dot`` as follower j has it (its leader message), the feed-forward of the force laws."""
    return scale3(m.pinning[j], vec3(m.leader_acceleration, j))

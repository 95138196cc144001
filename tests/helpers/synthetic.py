"""Write a quadfleet run log from given arrays, through the real log writer (``runlog.recorder.RunLog``).

For logs with known answers (the analysis tests: closed-form trajectories, planted minima) and for
turning trajectories computed elsewhere into logs that ``quadfleet analyze`` and ``quadfleet plot``
read. Each topic is a :class:`RecordedComponent` whose outputs are set from the arrays sample by
sample, so the file has exactly the layout, schemas and metadata of a simulated run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from quadfleet import __version__
from quadfleet.components.interface import Component, Variable, var


class RecordedComponent(Component):
    """A component that only has outputs, declared from example arrays; it is never stepped."""

    KIND = "recorded"

    def __init__(self, name: str, fields: Mapping[str, np.ndarray]):
        self._fields = {k: np.asarray(v) for k, v in fields.items()}
        super().__init__(name, {})

    def _declare(self) -> list[Variable]:
        out = []
        for k, v in self._fields.items():
            dtype = "int64" if v.dtype.kind in "iu" else "float64"
            out.append(var(k, "output", v.shape[1:], "", f"recorded '{k}'", start=0, dtype=dtype))
        return out

    def _step(self, t: float, h: float) -> None:
        raise RuntimeError("a RecordedComponent replays arrays and cannot be stepped")


@dataclass
class Topic:
    """One ``/signals/<name>`` topic: sample times (T,) in s and fields name -> (T, ...)."""

    t: np.ndarray
    fields: Mapping[str, np.ndarray]


def write_log(
    path: str | Path,
    scenario: Mapping[str, Any] | str,
    topics: Mapping[str, Topic],
    events: Sequence[tuple[float, str, str]] = (),
    status: str = "completed",
    reason: str = "reached the end of the scenario",
) -> Path:
    """Write ``/signals/<name>`` for every topic (messages interleaved in time order) and the metadata.

    ``scenario`` is the scenario dict (serialised like the runner does) or its TOML text. ``finish``
    ``status`` and ``reason`` go into the final ``run`` metadata (t_end = the last sample time). A log
    whose writer never finished is made by cutting such a file (the ``run`` record is near its end).
    """
    from quadfleet.cosim.recording import stage_message, staging_plan, write_tables
    from quadfleet.runlog.recorder import RunLog
    from quadfleet.scenarios.loader import dumps

    toml = scenario if isinstance(scenario, str) else dumps(dict(scenario))
    log = RunLog(path, toml, {"quadfleet": __version__, "writer": "helpers.synthetic"})
    comps = {}
    for name, topic in topics.items():
        t = np.asarray(topic.t, dtype=float)
        for k, v in topic.fields.items():
            if len(v) != len(t):
                raise ValueError(f"topic '{name}' field '{k}' has {len(v)} samples, t has {len(t)}")
        comps[name] = RecordedComponent(name, topic.fields)
        log.add_component(comps[name])
    recording = staging_plan(log, comps, dict.fromkeys(comps, 1), {"signals": 1, "vehicles": 1})
    order = []
    for rank, topic in enumerate(topics.values()):
        t = np.asarray(topic.t, dtype=float)
        order.append(np.rec.fromarrays([t, np.full(len(t), rank), np.arange(len(t))], names="t,rank,k"))
    merged = np.sort(np.concatenate(order), order=["t", "rank", "k"]) if order else []
    names = list(topics)
    pending = sorted(((float(t), str(k), str(m)) for t, k, m in events), key=lambda e: e[0])
    t_last = 0.0
    for row in merged:
        while pending and pending[0][0] <= row["t"]:
            log.event(*pending.pop(0))
        name = names[int(row["rank"])]
        comp, k = comps[name], int(row["k"])
        for field, values in topics[name].fields.items():
            comp.outputs[field][...] = values[k]
        if stage_message(recording, int(row["rank"]), float(row["t"])):
            recording = write_tables(log, recording)
        t_last = float(row["t"])
    for e in pending:
        log.event(*e)
    log.finish(status, reason, t_last)
    return Path(path)


# --- a demonstration run with closed-form answers --------------------------------------------------------

#: the fixed-time decay ẋ = −a x^{3/2} − b x^{1/2} used by :func:`demo_formation_log`
DEMO_A, DEMO_B = 0.5, 0.5


def fixed_time_decay(t: np.ndarray, x0: float, a: float = DEMO_A, b: float = DEMO_B) -> np.ndarray:
    """Closed-form solution of ẋ = −a x^{3/2} − b x^{1/2}, x(0) = x0 ≥ 0 (exponents p = 3/2, q = 1/2):

    √x(t) = √(b/a) tan(θ0 − ½√(ab) t) with θ0 = atan(√(a x0/b)), and x = 0 from T(x0) = 2θ0/√(ab) on.
    """
    theta = np.arctan(np.sqrt(a * x0 / b)) - 0.5 * np.sqrt(a * b) * np.asarray(t, dtype=float)
    return np.where(theta > 0.0, (b / a) * np.tan(np.maximum(theta, 0.0)) ** 2, 0.0)


def fixed_time_time_to_go(x: float, a: float = DEMO_A, b: float = DEMO_B) -> float:
    """T(x) = 2 atan(√(a x/b)) / √(ab): the time the decay of :func:`fixed_time_decay` needs from x to 0."""
    return float(2.0 * np.arctan(np.sqrt(a * x / b)) / np.sqrt(a * b))


def demo_formation_log(
    path: str | Path,
    duration: float = 20.0,
    rate: float = 200.0,
    x0: Sequence[float] = (4.0, 9.0, 1.0),
    delta: float = 0.1,
    pass_time: float = 18.0,
    pass_distance: float = 0.9,
) -> dict[str, Any]:
    """A three-follower run whose metrics are known in closed form; returns the expected values.

    - leader p0 = [0, 2.5 t, 0.5 t]; follower j's formation error is ξ_j = u_j x_j(t) with the
      fixed-time decay from x0[j] (unit directions u_j), so T_c(δ) = T(max x0) − T(δ);
    - attitude error Q̃_j = [0, 0, 0.6 e^{−5t}, η]: ‖q̃‖ ≤ 0.01 from t = ln(60)/5;
    - follower 1 (converged by then) passes obstacle 1 at ``pass_distance`` from its centre at
      ``pass_time``; obstacle 2 is far from everyone;
    - planted peaks: thrust 2812 N (follower 3, t = 0), torque ‖[3, 4, 0]‖ = 5 N·m (follower 2, t = 0).
    """
    n = len(x0)
    t = np.round(np.arange(0.0, duration + 0.5 / rate, 1.0 / rate), 9)
    V = np.array([0.0, 2.5, 0.5])
    p0 = t[:, None] * V[None, :]
    offsets = np.array([[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0], [0.0, 0.0, 4.0], [0.0, 3.0, -4.0]])[:n]
    dirs = np.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.6, 0.0, -0.8]])[:n]
    x = np.stack([fixed_time_decay(t, v) for v in x0], axis=1)
    xi = x[:, :, None] * dirs[None, :, :]
    positions = p0[:, None, :] + offsets[None, :, :] + xi
    velocities = np.gradient(positions, t, axis=0)
    # obstacle 1: a point at distance pass_distance from follower 1's converged straight line, normal to V
    w = np.cross(V, [1.0, 0.0, 0.0])
    w = w / np.linalg.norm(w) * pass_distance
    c1 = offsets[0] + V * pass_time + w
    c2 = np.array([50.0, 0.0, 0.0])
    q3 = 0.6 * np.exp(-5.0 * t)
    att = np.zeros((len(t), n, 4))
    att[:, :, 2] = q3[:, None]
    att[:, :, 3] = np.sqrt(1.0 - q3**2)[:, None]
    thrust = 9.8 + 0.5 * np.sin(t)[:, None] * np.ones(n)
    thrust[0, n - 1] = 2812.0
    torque = np.zeros((len(t), n, 3))
    torque[:, :, 0] = 0.1 * np.sin(np.pi * t)[:, None]
    torque[0, 1] = [3.0, 4.0, 0.0]
    thrust_vector = np.zeros((len(t), n, 3))
    thrust_vector[:, :, 2] = thrust
    topics = {
        "outer": Topic(
            t,
            {
                "thrust_vector": thrust_vector,
                "thrust": thrust,
                "rho": 0.5 * xi,
                "y": 0.1 * xi,
                "n_gain": 1.5 + np.abs(np.sin(t))[:, None] * np.ones(n),
            },
        ),
        "inner": Topic(
            t,
            {
                "torque": torque,
                "x": att[:, :, :3],
                "a": 0.5 * att[:, :, :3],
                "s_gain": 1.5 + 37.6 * np.abs(np.sin(np.pi * t))[:, None] * np.ones(n),
                "attitude_error": att,
            },
        ),
        "plant": Topic(
            t,
            {
                "position": positions,
                "velocity": velocities,
                "quaternion": att,
                "angular_velocity": np.zeros((len(t), n, 3)),
            },
        ),
        "leader": Topic(
            t,
            {
                "leader_position": p0,
                "leader_velocity": np.tile(V, (len(t), 1)),
                "leader_acceleration": np.zeros((len(t), 3)),
            },
        ),
    }
    scenario = {
        "name": "synthetic-demo",
        "description": "closed-form synthetic run (helpers.synthetic.demo_formation_log)",
        "method": "aftntsc",
        "actuation": "force",
        "duration": float(t[-1]),
        "timing": {"step": 1.0 / rate, "rates": {"plant": 1}},
        "formation": {"offsets": offsets.tolist()},
        "obstacles": [
            {"center": c1.tolist(), "inner_radius": 0.5, "outer_radius": 1.0, "body_radius": 0.2},
            {"center": c2.tolist(), "inner_radius": 1.5, "outer_radius": 2.5, "body_radius": 0.5},
        ],
        "avoidance": {"repulsion_inner_radius": 1.5, "repulsion_outer_radius": 3.0},
    }
    write_log(path, scenario, topics, events=[(0.0, "started", "synthetic"), (float(t[-1]), "finished", "done")])
    t_c = fixed_time_time_to_go(max(x0)) - fixed_time_time_to_go(delta)
    return {
        "t": t,
        "positions": positions,
        "convergence_time_s": t_c,
        "attitude_convergence_time_s": float(np.log(60.0) / 5.0),
        "obstacle": {"value_m": pass_distance, "follower": 1, "obstacle": 1, "time_s": pass_time},
        "peak_thrust_N": {"value": 2812.0, "follower": n, "time_s": 0.0},
        "peak_torque_Nm": {"value": 5.0, "follower": 2, "time_s": 0.0},
        "obstacle_centers": np.array([c1, c2]),
    }

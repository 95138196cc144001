"""Actuator model between the controllers and the plant: saturation, motor lag, loss of thrust (docs/faults.md).

The commanded actuation ``u`` (thrust vector ``U`` (N, 3) in force actuation, thrust ``T`` (N,) in thrust
actuation, and torque ``Gamma`` (N, 3)) passes three stages, in this order, every step:

1. **Saturation** (the healthy motors' limits; a limit of 0 means "no limit" for that entry):

   * force actuation: ``U`` is scaled along its own direction to ``|U| <= thrust_max`` (the direction
     of the commanded force is kept, only its magnitude is limited — the closest point of the ball);
   * thrust actuation: ``T`` is clipped to ``[thrust_min, thrust_max]``;
   * torque: each body axis is clipped to ``[-torque_max, torque_max]``.

2. **First-order motor lag** ``tau m_dot = c - m`` on every thrust and torque entry (``c`` the saturated
   command, held over the step), discretised exactly: with ``a = exp(-h / tau)``
   ``m(t + h) = c + (m(t) - c) a``. The value applied over ``[t, t + h)`` is the exact mean of ``m`` on
   the step, ``c + (m(t) - c) (tau / h) (1 - a)``, so the momentum the plant receives over the step is
   that of the continuous lag (the plant holds its input over the step). ``tau = 0`` switches the lag
   off. ``m(t0)`` is the saturated command at ``t0`` (motors spinning at the initial command).

3. **Partial loss of thrust**: from the first step that starts at or after ``loss_time`` the thrust
   (``U`` or ``T``) of follower ``loss_vehicle`` (1-based; 0 = none) is multiplied by
   ``1 - loss_fraction``; the torque is not affected. The loss acts on the motor output, so the
   degraded vehicle's thrust range is ``(1 - loss_fraction) [thrust_min, thrust_max]``.

Every stage keeps the applied values inside the saturation set (a ball or a box: convex, and the lag's
mean and the loss factor are convex combinations with points of the set or with 0 for the upper
bounds). With every limit 0, ``motor_time_constant = 0`` and no loss, the outputs are the inputs bit for
bit (the stages are skipped). The laws run compiled or on numpy columns (``quadfleet.components.kernel``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.kernel import inline_law, law, rows
from quadfleet.components.vec import dot3, put3, scale3, vec3
from quadfleet.errors import ScenarioError

#: the thrust "limit" of a vehicle without one in the ball saturation (finite, so that its square is)
NO_LIMIT = 1e150
#: a step starting within this of ``loss_time`` counts as starting at it (grid times are float sums)
TIME_EPS = 1e-9


# --- laws -----------------------------------------------------------------------------------------------
@inline_law
def saturate_ball(U, radius):
    """``U`` scaled along its own direction to ``|U| <= radius``: ``U radius / sqrt(max(|U|^2, radius^2))``.

    The factor is exactly 1 inside the ball (``sqrt(fl(x^2)) = x`` in IEEE arithmetic), so such a vector
    is returned unchanged, and there is no division by zero at ``U = 0``. ``radius`` finite and > 0 (use
    :data:`NO_LIMIT` for an unlimited vehicle).
    """
    return scale3(radius / np.sqrt(np.maximum(dot3(U, U), radius * radius)), U)


@inline_law
def saturate_box(x, lower, upper):
    """``x`` clipped to ``[lower, upper]`` (infinite bounds allowed)."""
    return np.minimum(np.maximum(x, lower), upper)


@law
def lag_coefficients(tau: float, h: float):
    """``(a, beta)`` of the exact first-order lag over one step: ``a = exp(-h/tau)``, ``beta = (tau/h)(1 - a)``.

    ``m(t + h) = c + (m - c) a`` and the step mean ``c + (m - c) beta`` (module docstring); ``1 - a`` as
    ``-expm1(-h/tau)``, accurate for ``h << tau``.
    """
    return np.exp(-h / tau), (tau / h) * (-np.expm1(-h / tau))


@inline_law
def motor_lag(c, m, a, beta):
    """``tau m_dot = c - m`` over one step with ``c`` held: ``(step mean, m(t + h))`` from ``m = m(t)``."""
    d = m - c
    return c + beta * d, c + a * d


class ActuatorParams(NamedTuple):
    thrust_mode: bool  # True: thrust T (N,); False: thrust vector U (N, 3)
    saturate_thrust: bool  # some thrust limit is set
    saturate_torque: bool  # some torque limit is set
    ball_radius: np.ndarray  # (N,) N, largest |U| (NO_LIMIT where none)
    thrust_lower: np.ndarray  # (N,) N, smallest T (-inf where none)
    thrust_upper: np.ndarray  # (N,) N, largest T (inf where none)
    torque_lower: np.ndarray  # (3 N,) N m, the (N, 3) bounds row by row (-inf where none)
    torque_upper: np.ndarray  # (3 N,) N m (inf where none)
    time_constant: float  # s, tau (0: no lag)
    loss: bool  # a loss of thrust is scripted
    loss_index: int  # 0-based follower
    loss_time: float  # s
    loss_factor: float  # 1 - loss_fraction


class ActuatorState(NamedTuple):
    motor_thrust_vector: np.ndarray  # (N, 3) N, m of U (force actuation; (0, 3) otherwise)
    motor_thrust: np.ndarray  # (N,) N, m of T (thrust actuation; (0,) otherwise)
    motor_torque: np.ndarray  # (N, 3) N m


class ActuatorInputs(NamedTuple):
    commanded_thrust_vector: np.ndarray  # (N, 3) or (0, 3)
    commanded_thrust: np.ndarray  # (N,) or (0,)
    commanded_torque: np.ndarray  # (N, 3)


class ActuatorOutputs(NamedTuple):
    thrust_vector: np.ndarray  # (N, 3) or (0, 3)
    thrust: np.ndarray  # (N,) or (0,)
    torque: np.ndarray  # (N, 3)


class ActuatorWork(NamedTuple):
    lag: np.ndarray  # (3,) [h, a, beta]: the lag coefficients of the last step size (h = NaN: none yet)
    thrust_vector: np.ndarray  # (N, 3) the saturated U (force actuation; (0, 3) otherwise)


class ActuatorData(NamedTuple):
    params: ActuatorParams
    state: ActuatorState
    inputs: ActuatorInputs
    outputs: ActuatorOutputs
    work: ActuatorWork


@law
def actuate_entries(applied, m, c, lower, upper, clip: bool, a: float, beta: float, lagged: bool) -> None:
    """Every entry of the flat arrays: the command ``c`` clipped to ``[lower, upper]`` (``clip``), then the
    lag from ``m`` (``lagged``; else the clipped command itself) into ``applied``, and ``m`` advanced."""
    for e in rows(0, c.shape[0]):
        x = c[e]
        if clip:
            x = saturate_box(x, lower[e], upper[e])
        out, end = x, x
        if lagged:
            out, end = motor_lag(x, m[e], a, beta)
        applied[e] = out
        m[e] = end


@law
def actuate(d: ActuatorData, t: float, a: float, beta: float, lagged: bool) -> None:
    """The actuation applied over ``[t, t + h)`` into the outputs and the motor states at ``t + h``.

    Saturation, then (``lagged``) the lag with coefficients ``a``, ``beta`` from the motor states, else
    the saturated command itself (``tau = 0``, or initialisation: the motors start at the command), then
    the loss of thrust if it is active at ``t``. Thrust ``T`` and torque work entry by entry (a box and a
    lag per entry), the thrust vector ``U`` is saturated per vehicle first (the ball).
    """
    p, s, u, y, w = d.params, d.state, d.inputs, d.outputs, d.work
    if p.thrust_mode:
        T = u.commanded_thrust
        actuate_entries(y.thrust, s.motor_thrust, T, p.thrust_lower, p.thrust_upper, p.saturate_thrust, a, beta, lagged)
    else:
        U = u.commanded_thrust_vector
        if p.saturate_thrust:
            for j in rows(0, U.shape[0]):
                put3(w.thrust_vector, j, saturate_ball(vec3(U, j), p.ball_radius[j]))
            U = w.thrust_vector
        flat = U.reshape(U.size)
        m = s.motor_thrust_vector.reshape(U.size)
        actuate_entries(y.thrust_vector.reshape(U.size), m, flat, flat, flat, False, a, beta, lagged)
    size = u.commanded_torque.size
    G = u.commanded_torque.reshape(size)
    M = s.motor_torque.reshape(size)
    actuate_entries(y.torque.reshape(size), M, G, p.torque_lower, p.torque_upper, p.saturate_torque, a, beta, lagged)
    if p.loss and t >= p.loss_time - TIME_EPS:
        v = p.loss_index
        if p.thrust_mode:
            y.thrust[v] = y.thrust[v] * p.loss_factor
        else:
            for i in range(3):
                y.thrust_vector[v, i] = y.thrust_vector[v, i] * p.loss_factor


@law
def actuators_initialize(d: ActuatorData, t0: float) -> int:
    """The saturated command at t0 (with the loss if active), and the motor states set to it."""
    actuate(d, t0, 0.0, 0.0, False)
    return 0


@law
def actuators_step(d: ActuatorData, t: float, h: float) -> int:
    """The actuation over ``[t, t + h)`` from the command at ``t``; the motor states advanced to ``t + h``."""
    p, w = d.params, d.work
    lagged = p.time_constant > 0.0
    if lagged and w.lag[0] != h:
        a, beta = lag_coefficients(p.time_constant, h)
        w.lag[0] = h
        w.lag[1] = a
        w.lag[2] = beta
    actuate(d, t, w.lag[1], w.lag[2], lagged)
    return 0


dispatch.register(ActuatorData, actuators_initialize, actuators_step)


def _per_agent(field: str, value: np.ndarray, n: int, row: tuple[int, ...]) -> np.ndarray:
    """Accept a scalar, one row (shape ``row``) for every vehicle, or the full (n, *row); else ScenarioError."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 or arr.shape == row:
        return np.broadcast_to(arr, (n, *row)).copy()
    if arr.shape == (n, *row):
        return arr.copy()
    full = "x".join(str(s) for s in (n, *row))
    raise ScenarioError(field, arr.tolist(), f"expected a number, shape {row} or {full}, got {arr.shape}")


def _limit(values: np.ndarray) -> np.ndarray:
    """0 (no limit) -> inf, so that the clipping expressions need no special case."""
    return np.where(values > 0.0, values, np.inf)


class ActuatorModel(Component):
    """Thrust/torque saturation, first-order motor lag and a scripted loss of thrust (module docstring).

    Inputs: ``commanded_thrust_vector`` U (N, 3) N (actuation ``force``) or ``commanded_thrust`` T (N,) N
    (actuation ``thrust``), and ``commanded_torque`` (N, 3) N.m: the controllers' commands. Outputs:
    the applied ``thrust_vector`` / ``thrust`` and ``torque`` under the plant's input names, so the builder
    feeds ``outer.thrust_vector -> actuators.commanded_thrust_vector``, ``inner.torque ->
    actuators.commanded_torque`` and ``actuators.X -> plant.X`` (variable names are unique per component,
    as in FMI, hence the prefix on the inputs).

    Timing: ``FEEDTHROUGH = True``, ``OUTPUTS_AT = "start"`` (a sampled element like the controllers):
    ``do_step(t, h)`` reads the command of ``t``, writes the actuation applied over ``[t, t + h)``, then
    advances the motor states to ``t + h``. In the Gauss-Seidel order it goes after the inner loop and
    before the plant (``outer, inner, actuators, plant, leader``). ``exit_initialization_mode()``
    computes the applied value at ``t0`` without advancing the states.
    """

    KIND = "actuators"
    FEEDTHROUGH = True
    OUTPUTS_AT = "start"
    PARAMETERS = (
        ParameterSpec("n_agents", 6, "1", "number of followers N", kind="int", minimum=1),
        ParameterSpec(
            "actuation",
            "force",
            "1",
            "force: thrust_vector U (N,3); thrust: collective thrust T (N,)",
            kind="str",
            choices=("force", "thrust"),
        ),
        ParameterSpec(
            "thrust_max",
            0.0,
            "N",
            "largest |U| (force) or T (thrust): a number or (N,); 0 = no limit",
            kind="array",
            minimum=0.0,
        ),
        ParameterSpec(
            "thrust_min",
            0.0,
            "N",
            "smallest T (thrust actuation only): a number or (N,); 0 = no lower limit",
            kind="array",
            minimum=0.0,
        ),
        ParameterSpec(
            "torque_max",
            0.0,
            "N.m",
            "largest |Gamma_i| per body axis: a number, (3,) or (N,3); 0 = no limit",
            kind="array",
            minimum=0.0,
        ),
        ParameterSpec(
            "motor_time_constant", 0.0, "s", "first-order lag tau of thrust and torque; 0 = none", minimum=0.0
        ),
        ParameterSpec("loss_vehicle", 0, "1", "follower (1-based) that loses thrust; 0 = none", kind="int", minimum=0),
        ParameterSpec("loss_time", 0.0, "s", "time from which the loss applies", minimum=0.0),
        ParameterSpec("loss_fraction", 0.0, "1", "fraction of thrust lost (0..1)", minimum=0.0),
    )

    # --- parameters and variables -------------------------------------------------------------------
    def _validate_parameters(self) -> None:
        p = self.params
        n = p["n_agents"]
        f = lambda field: f"{self.name}.{field}"
        p["thrust_max"] = _per_agent(f("thrust_max"), p["thrust_max"], n, ())
        p["thrust_min"] = _per_agent(f("thrust_min"), p["thrust_min"], n, ())
        p["torque_max"] = _per_agent(f("torque_max"), p["torque_max"], n, (3,))
        if p["actuation"] == "force" and np.any(p["thrust_min"] > 0.0):
            raise ScenarioError(
                f("thrust_min"),
                p["thrust_min"].tolist(),
                "applies to thrust actuation only (a force has no lower bound on |U| with a direction)",
            )
        capped = p["thrust_max"] > 0.0
        if np.any(capped & (p["thrust_min"] > p["thrust_max"])):
            j = int(np.argmax(capped & (p["thrust_min"] > p["thrust_max"])))
            raise ScenarioError(
                f("thrust_min"),
                p["thrust_min"].tolist(),
                f"vehicle {j + 1}: thrust_min {p['thrust_min'][j]} exceeds thrust_max {p['thrust_max'][j]}",
            )
        if p["loss_vehicle"] > n:
            raise ScenarioError(f("loss_vehicle"), p["loss_vehicle"], f"followers run from 1 to {n} (0 = none)")
        if p["loss_fraction"] > 1.0:
            raise ScenarioError(f("loss_fraction"), p["loss_fraction"], "must be between 0 and 1")

    @property
    def _thrust_name(self) -> str:
        return "thrust_vector" if self.params["actuation"] == "force" else "thrust"

    def _declare(self) -> list[Variable]:
        n = self.params["n_agents"]
        if self.params["actuation"] == "force":
            shape, desc = (n, 3), "thrust vector U = T R(Q)^T e3"
        else:
            shape, desc = (n,), "collective thrust T along -b3"
        return [
            var(f"commanded_{self._thrust_name}", "input", shape, "N", f"commanded {desc}", start=0.0),
            var("commanded_torque", "input", (n, 3), "N.m", "commanded body torque Gamma", start=0.0),
            var(self._thrust_name, "output", shape, "N", f"applied {desc}", start=0.0),
            var("torque", "output", (n, 3), "N.m", "applied body torque Gamma", start=0.0),
        ]

    def _build(self) -> ActuatorData:
        p = self.params
        n = p["n_agents"]
        force = p["actuation"] == "force"
        capped = p["thrust_max"] > 0.0
        torque_upper = _limit(p["torque_max"])
        params = ActuatorParams(
            thrust_mode=not force,
            saturate_thrust=bool(np.any(capped) or np.any(p["thrust_min"] > 0.0)),
            saturate_torque=bool(np.any(p["torque_max"] > 0.0)),
            ball_radius=np.where(capped, p["thrust_max"], NO_LIMIT),
            thrust_lower=np.where(p["thrust_min"] > 0.0, p["thrust_min"], -np.inf),
            thrust_upper=_limit(p["thrust_max"]),
            torque_lower=-torque_upper.ravel(),
            torque_upper=torque_upper.ravel(),
            time_constant=float(p["motor_time_constant"]),
            loss=bool(p["loss_vehicle"] > 0 and p["loss_fraction"] > 0.0),
            loss_index=max(int(p["loss_vehicle"]) - 1, 0),
            loss_time=float(p["loss_time"]),
            loss_factor=1.0 - float(p["loss_fraction"]),
        )
        state = ActuatorState(
            motor_thrust_vector=np.zeros((n if force else 0, 3)),
            motor_thrust=np.zeros(0 if force else n),
            motor_torque=np.zeros((n, 3)),
        )
        absent = {
            "commanded_thrust_vector": np.zeros((0, 3)),
            "commanded_thrust": np.zeros(0),
            "thrust_vector": np.zeros((0, 3)),
            "thrust": np.zeros(0),
        }
        return ActuatorData(
            params,
            state,
            self.ports(ActuatorInputs, "input", absent),
            self.ports(ActuatorOutputs, "output", absent),
            ActuatorWork(np.array([np.nan, 0.0, 0.0]), np.zeros((n if force else 0, 3))),
        )

    # --- inspection -----------------------------------------------------------------------------------
    def motor_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the lag states m(t) (thrust, torque) at the current time."""
        s = self.kernel_data.state
        thrust = s.motor_thrust_vector if self.params["actuation"] == "force" else s.motor_thrust
        return thrust.copy(), s.motor_torque.copy()

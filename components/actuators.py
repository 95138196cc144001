"""Actuator model between the controllers and the plant: saturation, motor lag, loss of thrust (issue 7, item 3).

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
bit (the stages are skipped).
"""

from __future__ import annotations

import math

import numpy as np

from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.errors import ScenarioError

#: the thrust "limit" of a vehicle without one in the ball saturation (finite, so that its square is)
NO_LIMIT = 1e150
#: a step starting within this of ``loss_time`` counts as starting at it (grid times are float sums)
TIME_EPS = 1e-9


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


def saturate_thrust_vector(U: np.ndarray, thrust_max: np.ndarray) -> np.ndarray:
    """``U`` (N, 3) scaled to ``|U_j| <= thrust_max_j`` along its own direction (a new array).

    ``scale = T_max / sqrt(max(|U|^2, T_max^2))``: exactly 1 inside the ball (``sqrt(fl(x^2)) = x`` in
    IEEE arithmetic), so such a vector is returned unchanged, and no division by zero at ``U = 0``.
    ``thrust_max`` (N,) finite and > 0 (use :data:`NO_LIMIT` for an unlimited vehicle).
    """
    n2 = (U * U).sum(axis=1)
    scale = thrust_max / np.sqrt(np.maximum(n2, thrust_max * thrust_max))
    return U * scale[:, None]


def saturate_box(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Entry-wise clip to ``[lower, upper]`` (infinite bounds allowed): a new array."""
    return np.minimum(np.maximum(x, lower), upper)


def lag_coefficients(tau: float, h: float) -> tuple[float, float]:
    """(a, beta) of the exact first-order lag over one step: ``a = exp(-h/tau)``, ``beta = (tau/h)(1 - a)``.

    ``m(t + h) = c + (m - c) a`` and the step mean ``c + (m - c) beta`` (module docstring).
    """
    a = math.exp(-h / tau)
    return a, (tau / h) * (-math.expm1(-h / tau))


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
    STATE = ("_m_thrust", "_m_torque")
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
        force = p["actuation"] == "force"
        if force and np.any(p["thrust_min"] > 0.0):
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
        self._force = force
        self._thrust_upper = _limit(p["thrust_max"])
        self._ball_radius = np.where(capped, p["thrust_max"], NO_LIMIT)
        self._thrust_lower = np.where(p["thrust_min"] > 0.0, p["thrust_min"], -np.inf)
        self._torque_upper = _limit(p["torque_max"])
        self._torque_lower = -self._torque_upper
        self._sat_thrust = bool(np.any(capped) or np.any(p["thrust_min"] > 0.0))
        self._sat_torque = bool(np.any(p["torque_max"] > 0.0))
        self._tau = p["motor_time_constant"]
        self._loss = p["loss_vehicle"] > 0 and p["loss_fraction"] > 0.0
        self._loss_index = p["loss_vehicle"] - 1
        self._loss_factor = 1.0 - p["loss_fraction"]
        self._thrust_name = "thrust_vector" if force else "thrust"
        self._command_name = f"commanded_{self._thrust_name}"
        self._h_cached: float | None = None
        self._coeffs = (0.0, 0.0)

    def _declare(self) -> list[Variable]:
        n = self.params["n_agents"]
        if self._force:
            shape, desc = (n, 3), "thrust vector U = T R(Q)^T e3"
        else:
            shape, desc = (n,), "collective thrust T along -b3"
        return [
            var(f"commanded_{self._thrust_name}", "input", shape, "N", f"commanded {desc}", start=0.0),
            var("commanded_torque", "input", (n, 3), "N.m", "commanded body torque Gamma", start=0.0),
            var(self._thrust_name, "output", shape, "N", f"applied {desc}", start=0.0),
            var("torque", "output", (n, 3), "N.m", "applied body torque Gamma", start=0.0),
        ]

    # --- the stages (pure given the parameters) -------------------------------------------------------
    def saturated(self, thrust: np.ndarray, torque: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stage 1: the commands limited to the healthy motors' set (the inputs themselves if no limit)."""
        if self._sat_thrust:
            if self._force:
                thrust = saturate_thrust_vector(thrust, self._ball_radius)
            else:
                thrust = saturate_box(thrust, self._thrust_lower, self._thrust_upper)
        if self._sat_torque:
            torque = saturate_box(torque, self._torque_lower, self._torque_upper)
        return thrust, torque

    def _lag(self, h: float) -> tuple[float, float]:
        if h != self._h_cached:
            self._coeffs = lag_coefficients(self._tau, h)
            self._h_cached = h
        return self._coeffs

    def _loss_active(self, t: float) -> bool:
        return self._loss and t >= self.params["loss_time"] - TIME_EPS

    # --- lifecycle ----------------------------------------------------------------------------------
    def _initialize(self, t0: float) -> None:
        thrust, torque = self.saturated(self.inputs[self._command_name], self.inputs["commanded_torque"])
        self._m_thrust = np.array(thrust, dtype=float)
        self._m_torque = np.array(torque, dtype=float)
        self._write(t0, thrust, torque)

    def _step(self, t: float, h: float) -> None:
        thrust, torque = self.saturated(self.inputs[self._command_name], self.inputs["commanded_torque"])
        if self._tau > 0.0:
            a, beta = self._lag(h)
            d_thrust = self._m_thrust - thrust
            d_torque = self._m_torque - torque
            applied_thrust = thrust + beta * d_thrust
            applied_torque = torque + beta * d_torque
            self._m_thrust = thrust + a * d_thrust
            self._m_torque = torque + a * d_torque
            thrust, torque = applied_thrust, applied_torque
        else:
            np.copyto(self._m_thrust, thrust)
            np.copyto(self._m_torque, torque)
        self._write(t, thrust, torque)

    def _write(self, t: float, thrust: np.ndarray, torque: np.ndarray) -> None:
        out = self.outputs
        out[self._thrust_name][...] = thrust
        out["torque"][...] = torque
        if self._loss_active(t):
            out[self._thrust_name][self._loss_index] *= self._loss_factor

    # --- inspection -----------------------------------------------------------------------------------
    def motor_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the lag states m(t) (thrust, torque) at the current time."""
        return self._m_thrust.copy(), self._m_torque.copy()

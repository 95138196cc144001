"""The plant component: N quadrotor rigid bodies (eq. 1-2, ``rigid_body``) integrated by classical RK4.

Inputs are held over a step (zero-order hold); ``substeps`` RK4 steps per ``do_step``; the quaternion is
renormalised after every RK4 step. A step that produces NaN/Inf, or a quaternion whose norm before
renormalisation deviates from 1 by more than ``quaternion_drift_tolerance``, stops the run with a
:class:`DivergenceError` naming the vehicle; the state then stays at the start of the step.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.kernel import any_of, law, row_copy, rows
from quadfleet.components.rigid_body import (
    ANGULAR_VELOCITY,
    POSITION,
    QUATERNION,
    STATE_SIZE,
    VELOCITY,
    quaternion_drift,
    renormalize_quaternion,
    rk4_step,
)
from quadfleet.errors import DivergenceError, ScenarioError

#: The paper's Simulation I initial positions, one row per follower.
PAPER_INITIAL_POSITIONS = (
    (-0.1, 0.1, 0.1),
    (0.45, 5.2, 2.8),
    (1.0, 8.5, 8.5),
    (0.25, 4.5, 6.5),
    (0.85, 13.5, 10.5),
    (0.75, 1.5, -1.5),
)


class PlantParams(NamedTuple):
    mass: np.ndarray  # (N,) kg
    inertia: np.ndarray  # (N, 3) kg m^2, the diagonal of I
    gravity: float  # m/s^2, along +e3 (down)
    thrust_mode: bool  # True: F = T R(Q)^T e3; False: F = U
    force_amplitude: np.ndarray  # (3,) N, a_F (zeros without disturbance)
    force_frequency: float  # rad/s, w_F
    torque_amplitude: np.ndarray  # (3,) N m, a_Gamma
    torque_frequency: float  # rad/s, w_Gamma
    substeps: int  # RK4 steps per do_step
    drift_tolerance: float  # largest | |Q| - 1 | accepted before renormalisation
    initial: np.ndarray  # (N, 13) x(0)


class PlantState(NamedTuple):
    x: np.ndarray  # (N, 13) [p, v, Q, w]


class PlantInputs(NamedTuple):
    thrust_vector: np.ndarray  # (N, 3) N, U (actuation force; (0, 3) otherwise)
    thrust: np.ndarray  # (N,) N, T (actuation thrust; (0,) otherwise)
    torque: np.ndarray  # (N, 3) N m, Gamma


class PlantOutputs(NamedTuple):
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    angular_velocity: np.ndarray


class PlantWork(NamedTuple):
    k: np.ndarray  # (4, N, 13) RK4 stage rates
    z: np.ndarray  # (N, 13) stage state
    xs: np.ndarray  # (N, 13) the sub-step state
    xn: np.ndarray  # (N, 13) the RK4 result (kept unnormalised after a failure, for the diagnosis)


class PlantData(NamedTuple):
    params: PlantParams
    state: PlantState
    inputs: PlantInputs
    outputs: PlantOutputs
    work: PlantWork


@law
def write_plant_outputs(x, y) -> None:
    """The outputs from the state rows."""
    for j in rows(0, x.shape[0]):
        for c in range(3):
            y.position[j, c] = x[j, c]
            y.velocity[j, c] = x[j, 3 + c]
            y.angular_velocity[j, c] = x[j, 10 + c]
        for c in range(4):
            y.quaternion[j, c] = x[j, 6 + c]


@law
def plant_initialize(d: PlantData, t0: float) -> int:
    """x(t0) from the parameters; the outputs."""
    n = d.state.x.shape[0]
    for j in rows(0, n):
        row_copy(d.state.x, j, d.params.initial)
    write_plant_outputs(d.state.x, d.outputs)
    return 0


@law
def plant_step(d: PlantData, t: float, h: float) -> int:
    """``substeps`` RK4 steps over [t, t + h] with the held inputs; 0, or 1 + the failing sub-step."""
    p, u, w = d.params, d.inputs, d.work
    x = d.state.x
    n = x.shape[0]
    hs = h / p.substeps
    actuation = (u.thrust_vector, u.thrust, p.thrust_mode)
    for j in rows(0, n):
        row_copy(w.xs, j, x)
    for k in range(p.substeps):
        tk = t + k * hs
        failed = False
        for j in rows(0, n):
            rk4_step(w.xs, j, tk, hs, actuation, u.torque, p, w.k, w.z, w.xn)
            failed = np.logical_or(failed, np.logical_not(quaternion_drift(w.xn, j) <= p.drift_tolerance))
        if any_of(failed):
            return 1 + k
        for j in rows(0, n):
            renormalize_quaternion(w.xn, j)
            row_copy(w.xs, j, w.xn)
    for j in rows(0, n):
        row_copy(x, j, w.xs)
    write_plant_outputs(x, d.outputs)
    return 0


dispatch.register(PlantData, plant_initialize, plant_step)


def _per_agent(name: str, value: np.ndarray, n: int, row: tuple[int, ...]) -> np.ndarray:
    """Broadcast a single row (shape ``row``) to (n, *row), or accept (n, *row); else ScenarioError."""
    arr = np.asarray(value, dtype=float)
    if arr.shape == row:
        return np.broadcast_to(arr, (n, *row)).copy()
    if arr.shape == (n, *row):
        return arr.copy()
    one = "x".join(str(s) for s in row) or "scalar"
    full = "x".join(str(s) for s in (n, *row))
    raise ScenarioError(
        name, np.asarray(value).tolist(), f"expected shape {one} or {full} (n_agents = {n}), got {arr.shape}"
    )


_BLOCKS = (
    ("position", POSITION),
    ("velocity", VELOCITY),
    ("quaternion", QUATERNION),
    ("angular_velocity", ANGULAR_VELOCITY),
)


class QuadrotorPlant(Component):
    """N quadrotor rigid bodies, RK4 with ``substeps`` sub-steps per ``do_step``.

    Inputs: ``thrust_vector`` U (N, 3) N (actuation ``force``) or ``thrust`` T (N,) N (actuation
    ``thrust``), and ``torque`` Gamma (N, 3) N m, held constant over the step. Their start values are
    hover (U = m g e3, T = m g) and zero torque. Outputs: ``position``, ``velocity`` (N, 3),
    ``quaternion`` (N, 4) [q1 q2 q3 eta], ``angular_velocity`` (N, 3) body rate, at t0 after
    initialisation and at t + h after ``do_step(t, h)``.

    Per-vehicle parameters (``mass``, ``inertia``, ``initial_*``) accept either one row for every
    vehicle (a number for ``mass``, a 3-vector, a 4-vector) or the full (N, ...) array; they are stored
    in ``params`` broadcast to the full shape. The defaults are the paper's Simulation I: six vehicles,
    1 kg, diag(0.039, 0.039, 0.12), at rest at the printed positions, Q = [0, 0, 0.6, 0.8].
    """

    KIND = "plant"
    FEEDTHROUGH = False  # outputs depend on the state (time) only, not on the current inputs
    OUTPUTS_AT = "end"  # continuous-time model: after do_step(t, h) the outputs are the values at t + h
    PARAMETERS = (
        ParameterSpec("n_agents", 6, "1", "number of vehicles N", kind="int", minimum=1),
        ParameterSpec(
            "actuation",
            "force",
            "1",
            "force: input thrust_vector U (N,3), m v_dot = m g e3 - U + d_F; "
            "thrust: input thrust T (N,), m v_dot = m g e3 - T R(Q)^T e3 + d_F",
            kind="str",
            choices=("force", "thrust"),
        ),
        ParameterSpec(
            "mass",
            1.0,
            "kg",
            "vehicle mass: a number for all or (N,)",
            kind="array",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec("gravity", 9.8, "m/s2", "gravitational acceleration g (along +e3, down)", minimum=0.0),
        ParameterSpec(
            "inertia",
            [0.039, 0.039, 0.12],
            "kg.m2",
            "diagonal of the inertia matrix: (3,) for all or (N,3)",
            kind="array",
            minimum=0.0,
            exclusive_minimum=True,
        ),
        ParameterSpec(
            "initial_position",
            [list(r) for r in PAPER_INITIAL_POSITIONS],
            "m",
            "p(0): (3,) for all or (N,3); default: the paper's six positions",
            kind="array",
        ),
        ParameterSpec("initial_velocity", [0.0, 0.0, 0.0], "m/s", "v(0): (3,) or (N,3)", kind="array"),
        ParameterSpec(
            "initial_quaternion",
            [0.0, 0.0, 0.6, 0.8],
            "1",
            "Q(0) = [q1 q2 q3 eta], unit within 1e-9: (4,) or (N,4)",
            kind="array",
        ),
        ParameterSpec(
            "initial_angular_velocity",
            [0.0, 0.0, 0.0],
            "rad/s",
            "body rate w(0): (3,) or (N,3)",
            kind="array",
        ),
        ParameterSpec("substeps", 1, "1", "RK4 sub-steps per do_step", kind="int", minimum=1),
        ParameterSpec("disturbance", True, "1", "apply the disturbances d_F and d_Gamma", kind="bool"),
        ParameterSpec(
            "force_disturbance_amplitude",
            [1.0, 1.0, 1.0],
            "N",
            "a_F in d_F = a_F sin(w_F t)",
            kind="array",
            shape=(3,),
        ),
        ParameterSpec("force_disturbance_frequency", 1.0, "rad/s", "w_F in d_F = a_F sin(w_F t)"),
        ParameterSpec(
            "torque_disturbance_amplitude",
            [1.0, 1.0, 1.0],
            "N.m",
            "a_G in d_Gamma = a_G sin(w_G t)",
            kind="array",
            shape=(3,),
        ),
        ParameterSpec("torque_disturbance_frequency", math.pi, "rad/s", "w_G in d_Gamma = a_G sin(w_G t)"),
        ParameterSpec(
            "quaternion_drift_tolerance",
            1e-6,
            "1",
            "largest | |Q| - 1 | accepted after an RK4 step before renormalisation",
            minimum=0.0,
            exclusive_minimum=True,
        ),
    )

    # --- parameters and variables ---------------------------------------------------------------
    def _validate_parameters(self) -> None:
        p = self.params
        n = p["n_agents"]
        pre = f"{self.name}."
        p["mass"] = _per_agent(pre + "mass", p["mass"], n, ())
        p["inertia"] = _per_agent(pre + "inertia", p["inertia"], n, (3,))
        for key in ("initial_position", "initial_velocity", "initial_angular_velocity"):
            p[key] = _per_agent(pre + key, p[key], n, (3,))
        Q0 = _per_agent(pre + "initial_quaternion", p["initial_quaternion"], n, (4,))
        dev = np.abs(np.sqrt(np.sum(Q0 * Q0, axis=1)) - 1.0)
        if np.any(dev > 1e-9):
            j = int(np.argmax(dev > 1e-9))
            raise ScenarioError(
                pre + "initial_quaternion",
                Q0[j].tolist(),
                f"agent {j + 1}: not a unit quaternion (| |Q| - 1 | = {dev[j]:.3e} > 1e-9)",
            )
        p["initial_quaternion"] = Q0 / np.sqrt(np.sum(Q0 * Q0, axis=1, keepdims=True))

    def _initial_state(self) -> np.ndarray:
        p = self.params
        return np.concatenate(
            [p["initial_position"], p["initial_velocity"], p["initial_quaternion"], p["initial_angular_velocity"]],
            axis=1,
        )

    def _declare(self) -> list[Variable]:
        p = self.params
        n = p["n_agents"]
        x0 = self._initial_state()
        mg = p["mass"] * p["gravity"]
        if p["actuation"] == "force":
            hover = np.zeros((n, 3))
            hover[:, 2] = mg
            actuation = var("thrust_vector", "input", (n, 3), "N", "thrust vector U = T R(Q)^T e3", start=hover)
        else:
            actuation = var("thrust", "input", (n,), "N", "collective thrust T along -b3", start=mg)
        return [
            actuation,
            var("torque", "input", (n, 3), "N.m", "body torque Gamma", start=0.0),
            var("position", "output", (n, 3), "m", "inertial (NED) position p", start=x0[:, POSITION]),
            var("velocity", "output", (n, 3), "m/s", "inertial velocity v", start=x0[:, VELOCITY]),
            var("quaternion", "output", (n, 4), "1", "attitude Q = [q1 q2 q3 eta]", start=x0[:, QUATERNION]),
            var("angular_velocity", "output", (n, 3), "rad/s", "body angular rate w", start=x0[:, ANGULAR_VELOCITY]),
        ]

    def _build(self) -> PlantData:
        p = self.params
        n = p["n_agents"]
        on = p["disturbance"]
        params = PlantParams(
            mass=np.ascontiguousarray(p["mass"], dtype=float),
            inertia=np.ascontiguousarray(p["inertia"], dtype=float),
            gravity=float(p["gravity"]),
            thrust_mode=p["actuation"] == "thrust",
            force_amplitude=np.array(p["force_disturbance_amplitude"] if on else np.zeros(3), dtype=float),
            force_frequency=float(p["force_disturbance_frequency"]),
            torque_amplitude=np.array(p["torque_disturbance_amplitude"] if on else np.zeros(3), dtype=float),
            torque_frequency=float(p["torque_disturbance_frequency"]),
            substeps=int(p["substeps"]),
            drift_tolerance=float(p["quaternion_drift_tolerance"]),
            initial=np.ascontiguousarray(self._initial_state()),
        )
        absent = {"thrust_vector": np.zeros((0, 3)), "thrust": np.zeros(0)}
        work = PlantWork(np.zeros((4, n, STATE_SIZE)), *(np.zeros((n, STATE_SIZE)) for _ in range(3)))
        return PlantData(
            params,
            PlantState(np.ascontiguousarray(self._initial_state())),
            self.ports(PlantInputs, "input", absent),
            self.ports(PlantOutputs, "output"),
            work,
        )

    def _failure(self, status: int, t: float, h: float) -> Exception:
        """The divergence of sub-step ``status - 1``, named at its end time, with the failing vehicle."""
        hs = h / self.params["substeps"]
        return DivergenceError(t + status * hs, self._diagnose(self.kernel_data.work.xn))

    def _diagnose(self, xn: np.ndarray) -> str:
        """Name the first failing vehicle (1-based) and what went wrong."""
        tol = self.params["quaternion_drift_tolerance"]
        finite = np.isfinite(xn)
        if not finite.all():
            j = int(np.argmax(~finite.all(axis=1)))
            bad = [name for name, sl in _BLOCKS if not finite[j, sl].all()]
            why = f"agent {j + 1}: non-finite {', '.join(bad)} (NaN/Inf in the state)"
            bad_in = [k for k, v in self.inputs.items() if not np.all(np.isfinite(v[j]))]
            if bad_in:
                why += f"; non-finite input {', '.join(bad_in)}"
            return f"{self.name}: {why}"
        big = np.abs(xn).max(axis=1) > 1e150
        if big.any():
            j = int(np.argmax(big))
            return f"{self.name}: agent {j + 1}: state magnitude overflow (max |x| = {np.abs(xn[j]).max():.3e})"
        norm = np.sqrt(np.sum(xn[:, QUATERNION] ** 2, axis=1))
        dev = np.abs(norm - 1.0)
        j = int(np.argmax(dev))
        return (
            f"{self.name}: agent {j + 1}: quaternion norm {norm[j]:.12g} before renormalisation, "
            f"| |Q| - 1 | = {dev[j]:.3e} > quaternion_drift_tolerance {tol:.3e} "
            f"(body rate {np.round(xn[j, ANGULAR_VELOCITY], 6).tolist()} rad/s)"
        )

    def state_vector(self) -> np.ndarray:
        """A copy of the (N, 13) state [p, v, Q, w]."""
        return self.kernel_data.state.x.copy()

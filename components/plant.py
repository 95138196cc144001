"""N quadrotor rigid bodies, eq. (1)-(2) of the paper exactly as spec §1.3, integrated with classical RK4.

Per vehicle j (NED inertial frame, e3 down; thrust along -b3; Q = [q1 q2 q3 eta], scalar last)::

    p_dot = v
    m v_dot = m g e3 - U + d_F(t)                  (actuation "force": the paper's decoupled set-up)
    m v_dot = m g e3 - T R(Q)^T e3 + d_F(t)        (actuation "thrust")
    Q_dot = 1/2 E(Q) w
    I w_dot = Gamma - w x (I w) + d_Gamma(t)       (I diagonal)

with d_F = a_F (.) sin(w_F t) and d_Gamma = a_Gamma (.) sin(w_Gamma t) on every axis, identical for all
vehicles (spec §1.3), evaluated at the RK **stage** times (spec §7). Inputs are held over a step
(zero-order hold); the quaternion is renormalised after every RK4 step.

Speed (spec §7, 75,000 steps per run). With the per-vehicle state ``x = [p, v, Q, w]`` (N, 13), every
term of the right-hand side is either constant over a step (the held inputs, gravity), a known function
of time (the disturbances), linear in ``v``, or **quadratic** in ``y = [Q, w]`` (7 entries): ``E(Q) w``
(products Q_a w_b), the gyroscopic term (products w_a w_b) and, in thrust mode, ``R(Q)^T e3`` (products
Q_a Q_b). So the derivative is ``(y (x) y) K * scale + offset(t)`` with one fixed (49, 13) coefficient
matrix ``K``: one outer product and one matrix product per RK stage instead of dozens of tiny numpy
calls. The per-vehicle factors (1/I, gyroscopic coefficients, -T/m) are the ``scale`` array, the held
inputs and gravity the ``offset``; both are computed once per step by :func:`held_terms`. (A side effect
of the matrix product: a NaN/Inf anywhere in a vehicle's [Q, w] reaches that vehicle's whole rhs row in
one stage, since 0 * NaN = NaN; the health check reports the vehicle and the non-finite inputs.)
With ``QUADFLEET_NUMBA=1`` (``components/jit.py``) a step is one numba kernel call
(``jit_kernels.plant_rk4``, the same right-hand side with explicit sums); the numpy integrator remains
the reference and the default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from quadfleet.components import jit
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.errors import DivergenceError, ScenarioError

#: Column blocks of the (N, 13) state.
POSITION = slice(0, 3)
VELOCITY = slice(3, 6)
QUATERNION = slice(6, 10)
ANGULAR_VELOCITY = slice(10, 13)
_Y = slice(6, 13)  # y = [q1, q2, q3, eta, w1, w2, w3]: the entries whose products appear in the rhs

#: Paper values (spec §4.1): Simulation I initial positions, one row per follower.
PAPER_INITIAL_POSITIONS = (
    (-0.1, 0.1, 0.1),
    (0.45, 5.2, 2.8),
    (1.0, 8.5, 8.5),
    (0.25, 4.5, 6.5),
    (0.85, 13.5, 10.5),
    (0.75, 1.5, -1.5),
)


def _f(a: int, b: int) -> int:
    """Index of the product y_a y_b in the flattened outer product y (x) y (y has 7 entries)."""
    return 7 * a + b


def coefficient_matrix(thrust_mode: bool) -> np.ndarray:
    """The fixed (49, 13) matrix K with rhs = ((y (x) y) K) * scale + offset (module docstring).

    Columns 6..9, ``1/2 E(Q) w`` (eq. 2) with E(Q) = [eta I + S(q); -q^T]:
        dq1 = 1/2 (eta w1 + q2 w3 - q3 w2), dq2 = 1/2 (eta w2 + q3 w1 - q1 w3),
        dq3 = 1/2 (eta w3 + q1 w2 - q2 w1), deta = -1/2 (q1 w1 + q2 w2 + q3 w3).
    Columns 10..12, the products [w2 w3, w3 w1, w1 w2] of the gyroscopic term (scaled per vehicle).
    Columns 3..5 (thrust mode only), b3 = R(Q)^T e3 = third row of R(Q) as printed (spec §1.2):
        [2 (q1 q3 + eta q2), 2 (q2 q3 - eta q1), eta^2 - q1^2 - q2^2 + q3^2] (scaled by -T/m).
    Columns 0..2 (p_dot = v) are filled directly from the state, not through K.
    """
    q1, q2, q3, eta, w1, w2, w3 = range(7)
    K = np.zeros((49, 13))
    for col, terms in (
        (6, ((eta, w1, 0.5), (q2, w3, 0.5), (q3, w2, -0.5))),
        (7, ((eta, w2, 0.5), (q3, w1, 0.5), (q1, w3, -0.5))),
        (8, ((eta, w3, 0.5), (q1, w2, 0.5), (q2, w1, -0.5))),
        (9, ((q1, w1, -0.5), (q2, w2, -0.5), (q3, w3, -0.5))),
        (10, ((w2, w3, 1.0),)),
        (11, ((w3, w1, 1.0),)),
        (12, ((w1, w2, 1.0),)),
    ):
        for a, b, c in terms:
            K[_f(a, b), col] += c
    if thrust_mode:
        for col, terms in (
            (3, ((q1, q3, 2.0), (eta, q2, 2.0))),
            (4, ((q2, q3, 2.0), (eta, q1, -2.0))),
            (5, ((eta, eta, 1.0), (q1, q1, -1.0), (q2, q2, -1.0), (q3, q3, 1.0))),
        ):
            for a, b, c in terms:
                K[_f(a, b), col] += c
    return K


@dataclass(frozen=True, eq=False)
class RigidBodyModel:
    """Physical constants of the N vehicles and the disturbance, plus the constant arrays derived once.

    ``mass`` (N,) kg, ``inertia`` (N, 3) kg m^2 (diagonal entries), ``gravity`` m/s^2,
    ``thrust_mode`` selects ``m g e3 - T R(Q)^T e3`` (True) or ``m g e3 - U`` (False) in eq. (1);
    ``force_amplitude`` (3,) N and ``torque_amplitude`` (3,) N m with frequencies in rad/s (spec §1.3).
    """

    mass: np.ndarray
    gravity: float
    inertia: np.ndarray
    thrust_mode: bool
    force_amplitude: np.ndarray
    force_frequency: float
    torque_amplitude: np.ndarray
    torque_frequency: float
    coefficients: np.ndarray = field(init=False, repr=False)
    inv_mass: np.ndarray = field(init=False, repr=False)
    inv_inertia: np.ndarray = field(init=False, repr=False)
    gyro: np.ndarray = field(init=False, repr=False)
    disturbance_columns: np.ndarray = field(init=False, repr=False)
    disturbed: bool = field(init=False, repr=False)
    neg_inv_mass: np.ndarray = field(init=False, repr=False)
    base_scale: np.ndarray = field(init=False, repr=False)
    base_offset: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        mass = np.asarray(self.mass, dtype=float)
        inertia = np.asarray(self.inertia, dtype=float)
        n = mass.shape[0]
        inv_m = 1.0 / mass
        inv_i = 1.0 / inertia
        i1, i2, i3 = inertia[:, 0], inertia[:, 1], inertia[:, 2]
        # I w_dot = -w x (I w) + ...: component 1 is -(I3 - I2) w2 w3, so w_dot1 = (I2 - I3)/I1 w2 w3 ...
        gyro = np.stack([(i2 - i3) / i1, (i3 - i1) / i2, (i1 - i2) / i3], axis=1)
        # Row 0: d_F / m per unit sin(w_F t) in the v_dot columns; row 1: d_Gamma / I in the w_dot columns.
        cols = np.zeros((2, n, 13))
        cols[0, :, VELOCITY] = np.asarray(self.force_amplitude, dtype=float)[None, :] * inv_m[:, None]
        cols[1, :, ANGULAR_VELOCITY] = np.asarray(self.torque_amplitude, dtype=float)[None, :] * inv_i
        object.__setattr__(self, "coefficients", coefficient_matrix(self.thrust_mode))
        object.__setattr__(self, "inv_mass", inv_m)
        object.__setattr__(self, "inv_inertia", inv_i)
        object.__setattr__(self, "gyro", gyro)
        object.__setattr__(self, "disturbance_columns", cols.reshape(2, n * 13))
        object.__setattr__(self, "disturbed", bool(np.any(cols != 0.0)))
        object.__setattr__(self, "neg_inv_mass", -inv_m[:, None])
        base_scale = np.zeros((n, 13))
        base_scale[:, QUATERNION] = 1.0
        base_scale[:, ANGULAR_VELOCITY] = gyro
        base_offset = np.zeros((n, 13))
        base_offset[:, 5] = float(self.gravity)
        object.__setattr__(self, "base_scale", base_scale)
        object.__setattr__(self, "base_offset", base_offset)

    @property
    def n_agents(self) -> int:
        return int(self.inv_mass.shape[0])


def disturbance_force(model: RigidBodyModel, t: float) -> np.ndarray:
    """d_F(t) = a_F (.) sin(w_F t), shape (3,), N (spec §1.3)."""
    return np.asarray(model.force_amplitude, dtype=float) * math.sin(model.force_frequency * t)


def disturbance_torque(model: RigidBodyModel, t: float) -> np.ndarray:
    """d_Gamma(t) = a_Gamma (.) sin(w_Gamma t), shape (3,), N m (spec §1.3)."""
    return np.asarray(model.torque_amplitude, dtype=float) * math.sin(model.torque_frequency * t)


def held_terms(
    model: RigidBodyModel,
    actuation_input: np.ndarray,
    torque: np.ndarray,
    out: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(scale, offset), each (N, 13): the parts of the rhs that are constant while the inputs are held.

    ``actuation_input`` is the thrust vector U (N, 3) in force mode or the thrust T (N,) in thrust mode.
    scale: 1 on the Q_dot columns, the gyroscopic coefficients on the w_dot columns, -T/m on the v_dot
    columns in thrust mode (0 in force mode). offset: g e3 - U/m (force) or g e3 (thrust) on the v_dot
    columns, Gamma/I on the w_dot columns, 0 elsewhere. ``out`` = (scale, offset) buffers to fill.
    """
    if out is None:
        out = (np.empty((model.n_agents, 13)), np.empty((model.n_agents, 13)))
    scale, offset = out
    scale[...] = model.base_scale
    offset[...] = model.base_offset
    if model.thrust_mode:
        scale[:, VELOCITY] = (np.asarray(actuation_input, dtype=float) * model.neg_inv_mass[:, 0])[:, None]
    else:
        offset[:, VELOCITY] += np.asarray(actuation_input, dtype=float) * model.neg_inv_mass
    np.multiply(torque, model.inv_inertia, out=offset[:, ANGULAR_VELOCITY])
    return scale, offset


class RK4Integrator:
    """Classical RK4 for the (N, 13) system with preallocated buffers (spec §7); one per plant.

    Usage: :meth:`hold` the inputs once per communication step, then :meth:`step` as many sub-steps as
    wanted. Stage times t, t + h/2, t + h/2, t + h; the disturbances are evaluated at each stage time.
    The rhs at the stage state ``z`` is ``((y (x) y) K) * scale + offset(t)`` with ``y = z[:, 6:13]``
    (module docstring), then ``p_dot = v``; the outer product is written into a fixed buffer through
    views built once, which is what makes an RK stage cost a handful of numpy calls.
    """

    def __init__(self, model: RigidBodyModel):
        n = model.n_agents
        self.model = model
        self.scale = np.empty((n, 13))
        self.offset = np.empty((n, 13))
        self._stage = np.empty((n, 13))
        self._ya = self._stage[:, _Y, None]
        self._yb = self._stage[:, None, _Y]
        self._features = np.empty((n, 7, 7))
        self._features_flat = self._features.reshape(n, 49)
        self._k = np.empty((4, n, 13))
        self._k_flat = self._k.reshape(4, n * 13)
        self._sines = np.empty((3, 2))
        self._offsets = np.empty((3, n, 13))
        self._weights = np.zeros(4)
        self._weights_h = math.nan

    def hold(self, actuation_input: np.ndarray, torque: np.ndarray) -> None:
        """Freeze the inputs (zero-order hold) until the next call: fills ``scale`` and ``offset``."""
        held_terms(self.model, actuation_input, torque, out=(self.scale, self.offset))

    def _rhs(self, offset: np.ndarray, out: np.ndarray) -> None:
        """out = f(stage state) with the given (N, 13) offset (held terms + disturbance)."""
        np.multiply(self._ya, self._yb, out=self._features)
        np.dot(self._features_flat, self.model.coefficients, out=out)
        out *= self.scale
        out += offset
        out[:, POSITION] = self._stage[:, VELOCITY]

    def _stage_offsets(self, t: float, h: float) -> np.ndarray:
        """offset + disturbance at the three distinct stage times t, t + h/2, t + h; (3, N, 13)."""
        model = self.model
        offs = self._offsets
        if not model.disturbed:
            offs[...] = self.offset
            return offs
        wf, wg = model.force_frequency, model.torque_frequency
        s = self._sines
        tm, te = t + 0.5 * h, t + h
        s[0, 0], s[0, 1] = math.sin(wf * t), math.sin(wg * t)
        s[1, 0], s[1, 1] = math.sin(wf * tm), math.sin(wg * tm)
        s[2, 0], s[2, 1] = math.sin(wf * te), math.sin(wg * te)
        np.dot(s, model.disturbance_columns, out=offs.reshape(3, -1))
        offs += self.offset
        return offs

    def derivative(self, state: np.ndarray, t: float) -> np.ndarray:
        """f(state, t) with the held inputs, a new (N, 13) array."""
        offs = self._stage_offsets(t, 0.0)
        self._stage[...] = state
        out = np.empty_like(self._stage)
        self._rhs(offs[0], out)
        return out

    def step(self, state: np.ndarray, t: float, h: float) -> np.ndarray:
        """One RK4 step of length h from (t, state); returns a new array, no renormalisation."""
        offs = self._stage_offsets(t, h)
        k = self._k
        z = self._stage
        z[...] = state
        self._rhs(offs[0], k[0])
        np.multiply(k[0], 0.5 * h, out=z)
        z += state
        self._rhs(offs[1], k[1])
        np.multiply(k[1], 0.5 * h, out=z)
        z += state
        self._rhs(offs[1], k[2])
        np.multiply(k[2], h, out=z)
        z += state
        self._rhs(offs[2], k[3])
        if h != self._weights_h:  # RK4 weights h/6 (1, 2, 2, 1), cached per step size
            h6 = h / 6.0
            self._weights = np.array([h6, 2.0 * h6, 2.0 * h6, h6])
            self._weights_h = h
        new = (self._weights @ self._k_flat).reshape(state.shape)
        new += state
        return new


def rigid_body_derivative(
    state: np.ndarray,
    t: float,
    actuation_input: np.ndarray,
    torque: np.ndarray,
    model: RigidBodyModel,
) -> np.ndarray:
    """x_dot = f(x, t) of eq. (1)-(2) for the (N, 13) state [p, v, Q, w] (pure function).

    ``actuation_input``: U (N, 3) N in force mode, T (N,) N in thrust mode; ``torque`` Gamma (N, 3) N m.
    The disturbances are evaluated at ``t``. The quaternion is used as given (no normalisation), so
    this is the exact vector field that RK4 integrates between renormalisations.
    """
    integrator = RK4Integrator(model)
    integrator.hold(actuation_input, torque)
    return integrator.derivative(np.asarray(state, dtype=float), t)


def rk4_step(
    state: np.ndarray,
    t: float,
    h: float,
    actuation_input: np.ndarray,
    torque: np.ndarray,
    model: RigidBodyModel,
) -> np.ndarray:
    """One classical RK4 step of eq. (1)-(2) with held inputs (pure function; no renormalisation)."""
    integrator = RK4Integrator(model)
    integrator.hold(actuation_input, torque)
    return integrator.step(np.asarray(state, dtype=float), t, h)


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


_QUATERNION_WEIGHTS = np.zeros(13)
_QUATERNION_WEIGHTS[QUATERNION] = 1.0

_BLOCKS = (
    ("position", POSITION),
    ("velocity", VELOCITY),
    ("quaternion", QUATERNION),
    ("angular_velocity", ANGULAR_VELOCITY),
)


class QuadrotorPlant(Component):
    """N quadrotor rigid bodies (spec §1.3), RK4 with ``substeps`` sub-steps per ``do_step`` (spec §7).

    Inputs: ``thrust_vector`` U (N, 3) N (actuation ``force``) or ``thrust`` T (N,) N (actuation
    ``thrust``), and ``torque`` Gamma (N, 3) N m, held constant over the step. Their start values are
    hover (U = m g e3, T = m g) and zero torque. Outputs: ``position``, ``velocity`` (N, 3),
    ``quaternion`` (N, 4) [q1 q2 q3 eta], ``angular_velocity`` (N, 3) body rate, at t0 after
    initialisation and at t + h after ``do_step(t, h)``.

    Per-vehicle parameters (``mass``, ``inertia``, ``initial_*``) accept either one row for every
    vehicle (a number for ``mass``, a 3-vector, a 4-vector) or the full (N, ...) array; they are stored
    in ``params`` broadcast to the full shape. The defaults are the paper's Simulation I (spec §4.1):
    six vehicles, 1 kg, diag(0.039, 0.039, 0.12), at rest at the printed positions, Q = [0, 0, 0.6, 0.8].

    Health: a step that produces NaN/Inf, or a quaternion whose norm before renormalisation deviates
    from 1 by more than ``quaternion_drift_tolerance``, raises :class:`DivergenceError` naming the
    (1-based) vehicle; the state is then left at the start of the failing sub-step.
    """

    KIND = "plant"
    FEEDTHROUGH = False  # outputs depend on the state (time) only, not on the current inputs
    OUTPUTS_AT = "end"  # continuous-time model: after do_step(t, h) the outputs are the values at t + h
    STATE = ("_x",)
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
        ParameterSpec("disturbance", True, "1", "apply d_F and d_Gamma (spec §1.3)", kind="bool"),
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
        on = p["disturbance"]
        self.model = RigidBodyModel(
            mass=p["mass"],
            gravity=p["gravity"],
            inertia=p["inertia"],
            thrust_mode=p["actuation"] == "thrust",
            force_amplitude=p["force_disturbance_amplitude"] if on else np.zeros(3),
            force_frequency=p["force_disturbance_frequency"],
            torque_amplitude=p["torque_disturbance_amplitude"] if on else np.zeros(3),
            torque_frequency=p["torque_disturbance_frequency"],
        )

    def _initial_state(self) -> np.ndarray:
        p = self.params
        return np.concatenate(
            [
                p["initial_position"],
                p["initial_velocity"],
                p["initial_quaternion"],
                p["initial_angular_velocity"],
            ],
            axis=1,
        )

    def _declare(self) -> list[Variable]:
        p = self.params
        n = p["n_agents"]
        x0 = self._initial_state()
        mg = p["mass"] * p["gravity"]
        self._actuation_name = "thrust_vector" if p["actuation"] == "force" else "thrust"
        self._integrator = RK4Integrator(self.model)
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
            var(
                "angular_velocity",
                "output",
                (n, 3),
                "rad/s",
                "body angular rate w",
                start=x0[:, ANGULAR_VELOCITY],
            ),
        ]

    # --- lifecycle --------------------------------------------------------------------------------
    def _initialize(self, t0: float) -> None:
        self._x = self._initial_state()
        self._write_outputs()
        self._kernels = jit.kernels()  # None: the numpy path
        self._k_sines = np.zeros((3, 2))
        self._k_xw = np.empty_like(self._x)  # plant_step's scratch: the sub-step state and the RK4 result
        self._k_xn = np.empty_like(self._x)
        self._k_dist = np.ascontiguousarray(self.model.disturbance_columns.reshape(2, self.params["n_agents"], 13))

    def _write_outputs(self) -> None:
        x = self._x
        out = self.outputs
        out["position"][...] = x[:, POSITION]
        out["velocity"][...] = x[:, VELOCITY]
        out["quaternion"][...] = x[:, QUATERNION]
        out["angular_velocity"][...] = x[:, ANGULAR_VELOCITY]

    def _step(self, t: float, h: float) -> None:
        if self._kernels is not None:
            self._step_compiled(t, h)
            return
        integ = self._integrator
        integ.hold(self.inputs[self._actuation_name], self.inputs["torque"])
        m = self.params["substeps"]
        hs = h / m
        tol = self.params["quaternion_drift_tolerance"]
        x = self._x
        for k in range(m):
            tk = t + k * hs
            xn = integ.step(x, tk, hs)
            # |Q|^2 per vehicle; the zero weights on the other columns turn any NaN/Inf in the row into
            # NaN (0 * inf = nan), so the single comparison below also catches non-finite states.
            norm = np.sqrt((xn * xn) @ _QUATERNION_WEIGHTS)
            if not float(np.abs(norm - 1.0).max()) <= tol:
                raise DivergenceError(tk + hs, self._diagnose(xn, tol))
            xn[:, QUATERNION] /= norm[:, None]
            x = xn
        self._x = x
        self._write_outputs()

    def _step_compiled(self, t: float, h: float) -> None:
        """:meth:`_step` in one ``jit_kernels.plant_step`` call (see ``jit``); the state is updated in place."""
        failed = self._kernels.plant_step(t, h, *self.compiled_step_args())
        if failed >= 0:
            raise self.compiled_failure(t, h, failed)

    def compiled_failure(self, t: float, h: float, substep: int) -> DivergenceError:
        """The error of a ``plant_step`` that failed in ``substep`` of [t, t + h] (its state left in the
        scratch buffer), at the end of that sub-step as :meth:`_step` names it; also the compiled loop's."""
        hs = h / self.params["substeps"]
        return DivergenceError(
            t + substep * hs + hs, self._diagnose(self._k_xn, self.params["quaternion_drift_tolerance"])
        )

    def compiled_step_args(self) -> tuple:
        """The arguments of ``jit_kernels.plant_step`` after (t, h): the live state, scratch, inputs, outputs.

        Shared with the compiled loop (``jit_kernels.run_block``), which runs the same kernel on the same buffers.
        """
        model = self.model
        u = self.inputs[self._actuation_name]
        if u.ndim == 1:  # thrust T (N,): the kernel takes a column
            u = u.reshape(-1, 1)
        out = self.outputs
        return (
            int(self.params["substeps"]), self._x, self._k_xw, self._k_xn, u, self.inputs["torque"],
            model.inv_mass, model.inv_inertia, model.gyro, float(model.gravity), model.thrust_mode, self._k_dist,
            self._k_sines, float(model.force_frequency), float(model.torque_frequency), model.disturbed,
            float(self.params["quaternion_drift_tolerance"]), out["position"], out["velocity"], out["quaternion"],
            out["angular_velocity"],
        )  # fmt: skip

    def _diagnose(self, xn: np.ndarray, tol: float) -> str:
        """Name the first failing vehicle (1-based) and what went wrong; only called on failure."""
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
        return self._x.copy()

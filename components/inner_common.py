"""What every inner (attitude) loop shares: tracking terms, the rigid-body torque map, parameters, ports.

The inner loops (``InnerAftntsc``, ``InnerPd``, ``InnerFtc``) all track the attitude command
``(Q_d, w_d, w_d_dot)`` of the outer loop (spec §2.10, §3):

- :func:`attitude_tracking_terms` — error quaternion ``Q~ = Q_d^-1 (x) Q`` (eta~ >= 0), rate error
  ``w~ = w - R(Q~) w_d`` and the desired-rate feed-forward ``ff = R(Q~) w_d_dot - w~ x R(Q~) w_d``
  (eq. 54), with the Mode D shortcut ``w_d = w_d_dot = 0``;
- :func:`rigid_body_torque` — ``Gamma = I accel + w x (I w)`` (eq. 1, diagonal inertia);
- :func:`inner_parameter_specs`, :func:`validate_inertia`, :func:`inner_variables` — the contract of
  docs/architecture.md for the baselines' parameters and ports;
- :class:`AttitudeTrackingLoop` — the whole component frame of the baseline attitude loops (CCFC's PD,
  FTC's homogeneous law): they give only their attitude acceleration.

Every quaternion map is a batched kernel of :mod:`quadfleet.components.quaternion` (one implementation
for the whole code base).
"""

from __future__ import annotations

import numpy as np

from quadfleet.components import jit, quaternion
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.errors import ScenarioError

DEFAULT_INERTIA = [[0.039, 0.039, 0.12]] * 6  # spec §1.3, kg m^2 (diagonal)


def desired_rate_terms(
    Qe: np.ndarray, w: np.ndarray, wd: np.ndarray, wd_dot: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(w~, ff)`` for the error quaternion ``Q~`` (N, 4), or None when ``w_d = w_d_dot = 0`` (Mode D).

    ``R(Q~) w_d`` and ``R(Q~) w_d_dot`` come from one batched product; ``w~ = w - R w_d``,
    ``ff = R w_d_dot - w~ x R w_d`` (spec §3, eq. 54). None means ``w~ = w`` and ``ff = 0`` exactly.
    """
    if not (np.count_nonzero(wd) or np.count_nonzero(wd_dot)):
        return None
    Rv = quaternion.rotation_rows(Qe) @ np.stack((wd, wd_dot), axis=-1)  # R(Q~) w_d, R(Q~) w_d_dot
    Rwd = Rv[:, :, 0]
    we = w - Rwd
    return we, Rv[:, :, 1] - quaternion.cross_rows(we, Rwd)


def attitude_tracking_terms(
    Qd: np.ndarray, Q: np.ndarray, w: np.ndarray, wd: np.ndarray, wd_dot: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Q~, w~, ff)``: error quaternion (as ``quaternion.error``, eta~ >= 0), rate error, feed-forward.

    ``w~ = w - R(Q~) w_d`` and ``ff = R(Q~) w_d_dot - w~ x R(Q~) w_d``. Since
    ``w~_dot = w_dot + S(w~) R(Q~) w_d - R(Q~) w_d_dot`` (spec §3, eq. 54), a body acceleration
    ``w_dot = u + ff`` gives ``w~_dot = u``: the desired-rate feed-forward of a tracking law. Both extra
    terms vanish for ``w_d = w_d_dot = 0`` (Mode D).
    """
    Qe = quaternion.error_rows(Qd, Q)
    terms = desired_rate_terms(Qe, w, wd, wd_dot)
    if terms is None:  # Mode D: exactly w~ = w, ff = 0
        return Qe, w.copy(), np.zeros_like(w)
    return Qe, terms[0], terms[1]


def rigid_body_torque(inertia: np.ndarray, w: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """``Gamma = I accel + w x (I w)`` for a diagonal inertia (N, 3): gives ``w_dot = accel`` (eq. 1)."""
    return inertia * accel + quaternion.cross_rows(w, inertia * w)


def inner_parameter_specs() -> tuple[ParameterSpec, ...]:
    """Shared inner-loop parameters (contract): ``n_agents`` and the diagonal ``inertia`` (N, 3)."""
    return (
        ParameterSpec("n_agents", 6, "1", "number of followers N", kind="int", minimum=1),
        ParameterSpec(
            "inertia",
            DEFAULT_INERTIA,
            "kg.m2",
            "diagonal inertia (N, 3)",
            kind="array",
            shape=(-1, 3),
            minimum=0.0,
            exclusive_minimum=True,
        ),
    )


def validate_inertia(name: str, params: dict) -> None:
    """The inertia table must have one row per follower; ScenarioError names ``name.inertia``."""
    n = params["n_agents"]
    if params["inertia"].shape != (n, 3):
        raise ScenarioError(
            f"{name}.inertia", params["inertia"].tolist(), f"expected shape ({n}, 3) for n_agents = {n}"
        )


def inner_variables(n: int) -> list[Variable]:
    """Shared inner-loop ports plus ``attitude_error`` and ``branch`` (baselines: always 0)."""
    return [
        var("quaternion", "input", (n, 4), "1", "follower attitudes Q_j", [0.0, 0.0, 0.0, 1.0]),
        var("angular_velocity", "input", (n, 3), "rad/s", "body rates w_j"),
        var("attitude_desired", "input", (n, 4), "1", "desired attitudes Q_d", [0.0, 0.0, 0.0, 1.0]),
        var("rate_desired", "input", (n, 3), "rad/s", "desired body rates w_d (desired frame)"),
        var("rate_desired_dot", "input", (n, 3), "rad/s2", "desired body angular accelerations"),
        var("torque", "output", (n, 3), "N.m", "control torque Gamma_j"),
        var(
            "attitude_error",
            "output",
            (n, 4),
            "1",
            "error quaternion Q~ = Q_d^-1 (x) Q",
            [0.0, 0.0, 0.0, 1.0],
        ),
        var("branch", "output", (n,), "1", "0 nominal (the baseline loops have no limiter)", 0, dtype="int64"),
    ]


class AttitudeTrackingLoop(Component):
    """The frame of the baseline attitude loops (spec §5): ``Gamma = I [accel(Q~, w~) + ff] + w x I w``.

    A subclass gives :meth:`attitude_acceleration` (the law on the error quaternion's vector part and the
    rate error) and its parameters; the tracking terms (:func:`attitude_tracking_terms`), the torque map
    and the ports are the same for every baseline. Memoryless (no state): each step is the command
    from the inputs at its start.

    Speed: with the numba kernels (``components/jit.py``) and a law the kernel knows (:meth:`kernel_law`)
    every step after the initialisation is one call of ``jit_kernels.tracking_inner_step`` (either
    actuation mode); the numpy :meth:`_control` remains the reference.
    """

    KIND = "inner"
    STATE = ()

    def _validate_parameters(self) -> None:
        validate_inertia(self.name, self.params)

    def _declare(self) -> list[Variable]:
        return inner_variables(self.params["n_agents"])

    def attitude_acceleration(self, q_err: np.ndarray, w_err: np.ndarray) -> np.ndarray:
        """The law's body angular acceleration (N, 3) from ``q~`` (the vector part of Q~) and ``w~``."""
        raise NotImplementedError

    def kernel_law(self) -> tuple[str, list[float]] | None:
        """The law as ``jit_kernels.tracking_inner_step`` takes it: (name in ``TRACKING_LAWS``, its
        parameters), or None when the kernel does not know it (numpy path only, the default)."""
        return None

    def _control(self) -> None:
        """The numpy reference step: torque and Q~ from the current inputs."""
        i = self.inputs
        w = i["angular_velocity"]
        Qe, we, ff = attitude_tracking_terms(
            i["attitude_desired"], i["quaternion"], w, i["rate_desired"], i["rate_desired_dot"]
        )
        acc = self.attitude_acceleration(Qe[:, :3], we) + ff
        self.outputs["torque"][...] = rigid_body_torque(self.params["inertia"], w, acc)
        self.outputs["attitude_error"][...] = Qe

    def _initialize(self, t0: float) -> None:
        self._control()
        self._setup_kernels()

    def _step(self, t: float, h: float) -> None:
        if self._kernels is None:
            self._control()
        else:  # the buffers looked up at every step: an FMU adapter may rebind them after the initialisation
            self._kernels.tracking_inner_step(*self.compiled_step_args())

    def compiled_step_args(self) -> tuple:
        """The arguments of ``jit_kernels.tracking_inner_step`` on the current buffers (also the compiled loop's)."""
        i, o = self.inputs, self.outputs
        return (
            i["quaternion"], i["angular_velocity"], i["attitude_desired"], i["rate_desired"], i["rate_desired_dot"],
            self._k_inertia, self._k_prm, o["torque"], o["attitude_error"],
        )  # fmt: skip

    def _setup_kernels(self) -> None:
        """Select the kernel when the law is known to it, with its constants: the inertia (contiguous) and the
        parameters ``[law id, law parameters]`` in one array (numba's dispatch costs ~0.1 us per argument)."""
        self._kernels = None
        law = self.kernel_law()
        kernels = None if law is None else jit.kernels()
        if kernels is None:
            return
        name, values = law
        self._k_prm = np.array([kernels.TRACKING_LAWS[name], *values], dtype=float)
        self._k_inertia = np.ascontiguousarray(self.params["inertia"], dtype=float)
        self._kernels = kernels

"""FTC baseline outer loop of Table 1: nonsingular terminal sliding mode per axis on the local errors.

The paper does not define its "FTC"; this is the classical NTSM of Feng, Yu & Man (2002) with a constant
switching gain and no adaptation (docs/deviations.md)::

    s_j         = e_p + (1/beta_f) sig(e_v)^gamma_f                          (1 < gamma_f < 2)
    e_v_dot_des = -(beta_f/gamma_f) sig(e_v)^(2 - gamma_f) - K_f sgn(s)
    U_j         = (m_j/d_bar_j)[d_bar_j g e3 - b_j v0_dot - e_v_dot_des] - m_j A_j

so that ``s_dot = (gamma_f/beta_f)|e_v|^(gamma_f - 1)(-K_f sgn s + r)``: nonsingular because
``gamma_f - 1 > 0``; on ``s = 0``, ``e_p_dot = -sig(beta_f e_p)^(1/gamma_f)`` reaches 0 in finite time.
"""

from __future__ import annotations

from typing import NamedTuple

from quadfleet.components import dispatch
from quadfleet.components.interface import ParameterSpec, Variable, var
from quadfleet.components.kernel import law, rows
from quadfleet.components.outer import (
    BaselineInputs,
    BaselineOutputs,
    BaselineState,
    BaselineWork,
    FrameParams,
    OuterLoop,
    baseline_finish,
    consensus_thrust,
    frame_data,
    frame_inputs,
    outer_parameter_specs,
)
from quadfleet.components.vec import add3, put3, scale3, sig3, sign3, vec3
from quadfleet.errors import ScenarioError


@law
def ntsm_surface(e_p, e_v, beta: float, gamma: float):
    """The NTSM sliding variable ``s = e_p + (1/beta) sig(e_v)^gamma``."""
    return add3(e_p, scale3(1.0 / beta, sig3(e_v, gamma)))


@law
def ntsm_error_acceleration(s, e_v, beta: float, gamma: float, k_switch: float):
    """``e_v_dot_des = -(beta/gamma) sig(e_v)^(2 - gamma) - K sgn(s)``."""
    return add3(scale3(-(beta / gamma), sig3(e_v, 2.0 - gamma)), scale3(-k_switch, sign3(s)))


class FtcParams(NamedTuple):
    frame: FrameParams
    beta: float
    gamma: float
    k_switch: float


class FtcData(NamedTuple):
    params: FtcParams
    state: BaselineState
    inputs: BaselineInputs
    outputs: BaselineOutputs
    work: BaselineWork


@law
def ftc_command(d: FtcData, h: float, initial: bool) -> int:
    p, s, u, y, w = d.params, d.state, d.inputs, d.outputs, d.work
    fp, fw = p.frame, w.frame
    frame_inputs(fp, s.frame, fw, u, initial)
    for j in rows(fp.row_lo, fp.row_hi):
        e_p, e_v = vec3(fw.e_p, j), vec3(fw.e_v, j)
        surface = ntsm_surface(e_p, e_v, p.beta, p.gamma)
        put3(y.sliding, j, surface)
        des = ntsm_error_acceleration(surface, e_v, p.beta, p.gamma, p.k_switch)
        put3(fw.U, j, consensus_thrust(fp, s.frame, j, des, vec3(fw.A, j)))
    baseline_finish(fp, s.frame, fw, u, y, h, initial)
    return 0


@law
def ftc_initialize(d: FtcData, t0: float) -> int:
    return ftc_command(d, 0.0, True)


@law
def ftc_step(d: FtcData, t: float, h: float) -> int:
    return ftc_command(d, h, False)


dispatch.register(FtcData, ftc_initialize, ftc_step)


class OuterFtc(OuterLoop):
    """NTSM finite-time formation outer loop with the shared avoidance.

    Parameters: the shared outer set and ``beta_f = 2`` (surface gain), ``gamma_f = 5/3`` (exponent, in
    (1, 2)), ``k_f = 5`` (m/s^2, switching gain). Outputs: the shared command ports plus ``sliding`` (N, 3)
    = s, ``avoidance`` and ``branch``; optional link inputs as for every outer loop (docs/faults.md).
    """

    PARAMETERS = outer_parameter_specs() + (
        ParameterSpec("beta_f", 2.0, "1", "NTSM surface gain beta_f", minimum=0.0, exclusive_minimum=True),
        ParameterSpec(
            "gamma_f", 5.0 / 3.0, "1", "NTSM exponent gamma_f, 1 < gamma_f < 2", minimum=1.0, exclusive_minimum=True
        ),
        ParameterSpec("k_f", 5.0, "m/s2", "switching gain K_f", minimum=0.0),
    )

    def _validate_parameters(self) -> None:
        super()._validate_parameters()
        if self.params["gamma_f"] >= 2.0:
            raise ScenarioError(f"{self.name}.gamma_f", self.params["gamma_f"], "must be < 2 (1 < gamma_f < 2)")

    def extra_variables(self, n: int) -> list[Variable]:
        return [var("sliding", "output", (n, 3), "m", "NTSM sliding variable s_j")]

    def _build(self) -> FtcData:
        P = self.params
        fp, fs, fw = frame_data(P, getattr(self, "rows", None))
        params = FtcParams(fp, float(P["beta_f"]), float(P["gamma_f"]), float(P["k_f"]))
        outputs = self.ports(BaselineOutputs, "output")
        return FtcData(params, BaselineState(fs), self.ports(BaselineInputs, "input"), outputs, BaselineWork(fw))

"""CCFC baseline outer loop: second-order consensus formation control with the shared avoidance.

    e_v_dot_des = -gamma0 e_p - gamma1 e_v
    U_j = (m_j/d_bar_j)[d_bar_j g e3 - b_j v0_dot - e_v_dot_des] - m_j A_j

(the paper's [38] as a 3-D formation law on the local errors), with the velocity-level avoidance vector A
used as an acceleration (``outer.consensus_thrust``). Memoryless: each step is the command from the
inputs at its start.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.interface import ParameterSpec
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
from quadfleet.components.vec import add3, put3, scale3, vec3


@law
def ccfc_error_acceleration(e_p, e_v, gamma0: float, gamma1: float):
    """The consensus law's desired velocity-error rate ``-gamma0 e_p - gamma1 e_v``."""
    return add3(scale3(-gamma0, e_p), scale3(-gamma1, e_v))


class CcfcParams(NamedTuple):
    frame: FrameParams
    gamma0: float
    gamma1: float


class CcfcData(NamedTuple):
    params: CcfcParams
    state: BaselineState
    inputs: BaselineInputs
    outputs: BaselineOutputs
    work: BaselineWork


@law
def ccfc_command(d: CcfcData, h: float, initial: bool) -> int:
    p, s, u, y, w = d.params, d.state, d.inputs, d.outputs, d.work
    fp, fw = p.frame, w.frame
    frame_inputs(fp, s.frame, fw, u, initial)
    for j in rows(fp.row_lo, fp.row_hi):
        des = ccfc_error_acceleration(vec3(fw.e_p, j), vec3(fw.e_v, j), p.gamma0, p.gamma1)
        put3(fw.U, j, consensus_thrust(fp, s.frame, j, des, vec3(fw.A, j)))
    baseline_finish(fp, s.frame, fw, u, y, h, initial)
    return 0


@law
def ccfc_initialize(d: CcfcData, t0: float) -> int:
    return ccfc_command(d, 0.0, True)


@law
def ccfc_step(d: CcfcData, t: float, h: float) -> int:
    return ccfc_command(d, h, False)


dispatch.register(CcfcData, ccfc_initialize, ccfc_step)


class OuterCcfc(OuterLoop):
    """CCFC formation outer loop: consensus PD on the local errors plus the avoidance vector.

    Parameters: the shared outer set and ``gamma0 = 15`` (1/s^2), ``gamma1 = 15`` (1/s). Outputs: the shared
    command ports plus ``avoidance`` (A, m/s^2 as an acceleration) and ``branch`` (0 nominal, 2 command
    limited, 3 every link down: hover). Optional inputs ``link_active`` / ``leader_link_active``: the law runs
    on the active graph, or with ``on_link_failure = "hold"`` on the fixed graph with the last values the
    failed links delivered (docs/faults.md).
    """

    PARAMETERS = outer_parameter_specs() + (
        ParameterSpec("gamma0", 15.0, "1/s2", "consensus position gain", minimum=0.0, exclusive_minimum=True),
        ParameterSpec("gamma1", 15.0, "1/s", "consensus velocity gain", minimum=0.0, exclusive_minimum=True),
    )

    def _build(self) -> CcfcData:
        P = self.params
        fp, fs, fw = frame_data(P, getattr(self, "rows", None))
        params = CcfcParams(fp, float(P["gamma0"]), float(P["gamma1"]))
        outputs = self.ports(BaselineOutputs, "output", {"sliding": np.zeros((0, 3))})
        return CcfcData(params, BaselineState(fs), self.ports(BaselineInputs, "input"), outputs, BaselineWork(fw))

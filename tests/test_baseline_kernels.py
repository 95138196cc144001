"""The compiled step of the baseline controllers (CCFC, FTC) against their numpy reference path.

``jit_kernels.consensus_outer_step`` (``ConsensusOuterLoop``: OuterCcfc, OuterFtc) and
``jit_kernels.tracking_inner_step`` (``AttitudeTrackingLoop``: InnerPd, InnerFtc) restate the numpy step
with scalar loops: not bit for bit (numpy's small matrix products go through BLAS, its ``power`` through
SIMD loops), so every comparison here is per array, ``max |got - want| <= RTOL max |want| + ATOL``, as in
``tests/test_golden.py``. The outer kernel covers actuation force, "drop", every link up, dense and CSR
graphs; everything else must still take the numpy path, which is checked by counting the kernel calls.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from test_golden import CASES, step_path

from quadfleet.components.ccfc import InnerPd, OuterCcfc
from quadfleet.components.ftc import InnerFtc, OuterFtc
from quadfleet.components.outer_common import DEFAULT_OBSTACLES, DEFAULT_OFFSETS, ring_adjacency
from quadfleet.cosim.builder import build_system
from quadfleet.cosim.master import Master
from quadfleet.scenarios.loader import load_scenario

pytest.importorskip("numba")

RTOL = 1e-13
ATOL = 1e-15
H = 0.001
OUTER = [OuterCcfc, OuterFtc]
INNER = [InnerPd, InnerFtc]


def assert_close(want: np.ndarray, got: np.ndarray, what: str, rtol: float = RTOL) -> None:
    """Per-array tolerance of the module docstring; integer arrays exactly."""
    want, got = np.asarray(want), np.asarray(got)
    if want.dtype.kind in "iub":
        np.testing.assert_array_equal(got, want, err_msg=what)
        return
    err = np.abs(got - want).max(initial=0.0)
    scale = np.abs(want).max(initial=0.0)
    assert err <= rtol * scale + ATOL, f"{what}: max |diff| {err:.3e} at scale {scale:.3e}"


def pair(cls, params: dict, inputs: dict[str, np.ndarray]):
    """(numpy-path, kernel-path) instances of ``cls`` initialised at t0 on the same inputs."""
    made = []
    for compiled in (False, True):
        c = cls("c", params)
        for name, value in inputs.items():
            c.set_input(name, value)
        with step_path(compiled):
            c.enter_initialization_mode(0.0)
            c.exit_initialization_mode()
        made.append(c)
    assert made[0]._kernels is None and made[1]._kernels is not None
    return made


def count_calls(comp, kernel: str) -> list[int]:
    """Wrap ``comp``'s kernel ``kernel``: the returned list collects its return values (one per call)."""
    calls: list[int] = []
    real = getattr(comp._kernels, kernel)

    def counted(*args):
        status = real(*args)
        calls.append(status)
        return status

    comp._kernels = SimpleNamespace(**{kernel: counted})
    return calls


# --- random states ---------------------------------------------------------------------------------------
def fleet_params(n: int, rng: np.random.Generator, **extra) -> dict:
    """Outer parameters for n followers: a ring with non-integer weights, two pins, unequal masses."""
    A = ring_adjacency(n) * rng.uniform(0.5, 1.5, (n, n))
    A = np.triu(A, 1)
    A = A + A.T
    pin = np.zeros(n)
    pin[[0, n // 2]] = [1.0, 0.7]
    offsets = np.array(DEFAULT_OFFSETS * (n // 6 + 1))[:n] + rng.normal(scale=0.1, size=(n, 3))
    return {"n_agents": n, "adjacency": A.tolist(), "pinning": pin.tolist(), "offsets": offsets.tolist(),
            "mass": rng.uniform(0.8, 1.2, n).tolist(), **extra}  # fmt: skip


def outer_inputs(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A fleet around obstacle 1 and bunched together: obstacle and repulsion bands active for some rows."""
    centre = np.array(DEFAULT_OBSTACLES[0])
    p = centre + rng.uniform(-2.5, 2.5, (n, 3)) * [1.0, max(1.0, n / 12), 1.0]
    q = rng.normal(scale=0.05, size=(n, 4)) + [0.0, 0.0, 0.0, 1.0]
    return {
        "position": p,
        "velocity": rng.normal(size=(n, 3)),
        "quaternion": q / np.linalg.norm(q, axis=1, keepdims=True),
        "leader_position": centre + rng.normal(size=3),
        "leader_velocity": rng.normal(size=3),
        "leader_acceleration": rng.normal(size=3),
    }


#: name: (N, weighted fleet of :func:`fleet_params`, further parameters)
OUTER_VARIANTS = {
    "default": (6, False, {}),
    "weighted": (6, True, {}),
    "neighbour_pairs_no_clamp": (6, True, {"repulsion_pairs": "neighbours", "barrier_clamp": 0.0}),
    "no_obstacles": (6, False, {"obstacle_centers": [], "obstacle_inner_radius": [], "obstacle_outer_radius": []}),
    "csr_40": (40, True, {}),  # from SPARSE_MIN_AGENTS: H in CSR, Verlet candidate lists
}


@pytest.mark.parametrize("variant", list(OUTER_VARIANTS))
@pytest.mark.parametrize("cls", OUTER)
def test_outer_kernel_agrees_with_numpy_on_random_states(cls, variant):
    """Ten steps with fresh random inputs each: every output within rounding, branch exactly 0."""
    n, weighted, extra = OUTER_VARIANTS[variant]
    rng = np.random.default_rng(11)
    params = fleet_params(n, rng, **extra) if weighted else {"n_agents": n, **extra}
    ref, fast = pair(cls, params, outer_inputs(n, rng))
    calls = count_calls(fast, "consensus_outer_step")
    active = 0
    for k in range(10):
        for name, value in outer_inputs(n, rng).items():
            ref.set_input(name, value)
            fast.set_input(name, value)
        ref.do_step(k * H, H)
        fast.do_step(k * H, H)
        for name, want in ref.outputs.items():
            # the CSR case: numpy's neighbour search sums the pairs in another order (docs/scaling.md)
            assert_close(want, fast.outputs[name], f"{variant} step {k}: {name}", 1e-12 if n >= 32 else RTOL)
        active += bool(np.any(ref.outputs["avoidance"] != 0.0))
    assert calls == [0] * 10
    assert active >= 5  # the avoidance bands were exercised


@pytest.mark.parametrize("cls", INNER)
@pytest.mark.parametrize("desired", ["zero", "random"])
def test_inner_kernel_agrees_with_numpy_on_random_states(cls, desired):
    """Large and small attitude errors, Mode D (w_d = w_d_dot = 0) and Mode C (feed-forward) inputs."""
    rng = np.random.default_rng(12)
    n = 6

    def unit(scale: float) -> np.ndarray:
        q = rng.normal(scale=scale, size=(n, 4)) + [0.0, 0.0, 0.0, 1.0]
        return q / np.linalg.norm(q, axis=1, keepdims=True)

    def inputs(scale: float) -> dict[str, np.ndarray]:
        rates = {"rate_desired": rng.normal(size=(n, 3)), "rate_desired_dot": rng.normal(scale=5.0, size=(n, 3))}
        if desired == "zero":
            rates = {k: np.zeros((n, 3)) for k in rates}
        return {"quaternion": unit(scale), "attitude_desired": unit(scale), "angular_velocity": rng.normal(size=(n, 3)),
                **rates}  # fmt: skip

    ref, fast = pair(cls, {"inertia": rng.uniform(0.02, 0.2, (n, 3)).tolist()}, inputs(1.0))
    for k, scale in enumerate([3.0, 1.0, 0.3, 1e-2, 1e-4, 1e-7]):
        for name, value in inputs(scale).items():
            ref.set_input(name, value)
            fast.set_input(name, value)
        ref.do_step(k * H, H)
        fast.do_step(k * H, H)
        for name, want in ref.outputs.items():
            assert_close(want, fast.outputs[name], f"step {k} (scale {scale}): {name}")


# --- closed-loop states ----------------------------------------------------------------------------------
#: (golden case, steps before the compared one): t = 0.3 s repulsion band active (followers 1 and 6), 0.9 s
#: none; the obstacle window (obstacle 1 and repulsion bands); Mode C (inner kernel, outer on numpy)
ONE_STEP = [("ccfc", 300), ("ccfc", 900), ("ftc", 300), ("ftc", 900), ("obstacle_ftc", 150), ("ccfc_thrust", 200)]


@pytest.mark.parametrize(("name", "warm"), ONE_STEP)
def test_kernels_agree_with_numpy_on_one_closed_loop_step(name, warm):
    """From the same closed-loop state (``set_state``), one step on each path: every output within rounding."""
    case = CASES[name]
    sc = load_scenario(case.scenario, [f"duration={case.duration}", *case.overrides])
    systems = []
    for compiled in (False, True):
        with step_path(compiled):
            system = build_system(sc)
            master = Master(system)
            master.initialize(0.0)
        systems.append((system, master))
    (ref, ref_master), (fast, fast_master) = systems
    for _ in range(warm):
        ref_master.step()
    for comp_name, comp in ref.components.items():
        fast.components[comp_name].set_state(comp.get_state())
    fast_master.k = ref_master.k
    thrust = "actuation=thrust" in case.overrides
    outer_calls = None if thrust else count_calls(fast.components["outer"], "consensus_outer_step")
    assert fast.components["inner"]._kernels is not None
    ref_master.step()
    fast_master.step()
    if thrust:
        assert fast.components["outer"]._kernels is None  # the Mode C shaper: numpy path
    else:
        assert outer_calls == [0]
    for comp_name, comp in ref.components.items():
        other = fast.components[comp_name]
        for key, want in comp.outputs.items():
            assert_close(want, other.outputs[key], f"{comp_name}.{key}")
    if name.startswith("obstacle") or warm == 300:
        assert np.any(ref.components["outer"].outputs["avoidance"] != 0.0)


# --- what stays on the numpy path ------------------------------------------------------------------------
@pytest.mark.parametrize("cls", OUTER)
def test_link_outages_take_the_numpy_path_and_return_to_the_kernel(cls):
    """Edge 1-2 down, follower 2 isolated (branch 3), a leader link down: numpy; the kernel while all are up."""
    rng = np.random.default_rng(13)
    ref, fast = pair(cls, {}, outer_inputs(6, rng))
    calls = count_calls(fast, "consensus_outer_step")
    up = np.ones((6, 6))
    cut = up.copy()
    cut[0, 1] = cut[1, 0] = 0.0
    alone = cut.copy()
    alone[1, 2] = alone[2, 1] = 0.0  # follower 2 (unpinned) hears nobody
    no_leader = np.ones(6)
    no_leader[3] = 0.0
    ones = np.ones(6)
    pattern = [(up, ones)] * 2 + [(cut, ones)] * 2 + [(alone, ones)] * 2 + [(up, ones)] * 2
    pattern += [(up, no_leader)] + [(up, ones)] * 2
    for k, (la, lb) in enumerate(pattern):
        for name, value in outer_inputs(6, rng).items():
            ref.set_input(name, value)
            fast.set_input(name, value)
        for c in (ref, fast):
            c.set_input("link_active", la)
            c.set_input("leader_link_active", lb)
            c.do_step(k * H, H)
        for name, want in ref.outputs.items():
            assert_close(want, fast.outputs[name], f"step {k}: {name}")
        assert fast._setup.links_nominal == ref._setup.links_nominal
        assert (fast.outputs["branch"][1] == 3) == (la is alone)
    # asked at every step that starts on the fixed graph; it declines (1) when a link is down, and the
    # first all-up step after an outage goes back to the fixed graph on the numpy path
    assert calls == [0, 0, 1, 0, 1, 0]


@pytest.mark.parametrize("cls", OUTER)
def test_isolated_follower_branch_through_the_fallback(cls):
    """A follower hearing nobody: the numpy path's hover row and branch 3, then the kernel again."""
    rng = np.random.default_rng(14)
    ref, fast = pair(cls, {}, outer_inputs(6, rng))
    la = np.ones((6, 6))
    la[1, [0, 2]] = la[[0, 2], 1] = 0.0  # follower 2 (unpinned) loses both neighbours
    for c in (ref, fast):
        c.set_input("link_active", la)
        c.do_step(0.0, H)
    assert ref.outputs["branch"].tolist() == fast.outputs["branch"].tolist() == [0, 3, 0, 0, 0, 0]
    for c in (ref, fast):
        c.set_input("link_active", np.ones((6, 6)))
        c.do_step(H, H)  # back to the fixed graph on the numpy path (OuterSetup.reset_links)
        c.do_step(2 * H, H)  # the kernel
    assert fast.outputs["branch"].tolist() == [0] * 6
    for name, want in ref.outputs.items():
        assert_close(want, fast.outputs[name], name)


@pytest.mark.parametrize("cls", OUTER)
@pytest.mark.parametrize("params", [{"actuation": "thrust"}, {"on_link_failure": "hold"}])
def test_shaper_and_hold_stay_on_the_numpy_path(cls, params):
    with step_path(True):
        c = cls("c", params)
        c.enter_initialization_mode(0.0)
        c.exit_initialization_mode()
    assert c._kernels is None


@pytest.mark.parametrize("cls", OUTER + INNER)
def test_numpy_flag_selects_the_reference_path(cls):
    with step_path(False):
        c = cls("c", {})
        c.enter_initialization_mode(0.0)
        c.exit_initialization_mode()
    assert c._kernels is None


def test_comparison_detects_a_changed_law():
    """The agreement check is not vacuous: a kernel fed a slightly different gain fails it."""
    rng = np.random.default_rng(15)
    ref, fast = pair(OuterCcfc, {}, outer_inputs(6, rng))
    fast._k_prm[11] *= 1.0 + 1e-9  # gamma1
    ref.do_step(0.0, H)
    fast.do_step(0.0, H)
    with pytest.raises(AssertionError):
        assert_close(ref.outputs["thrust_vector"], fast.outputs["thrust_vector"], "thrust_vector")


@pytest.mark.parametrize("base", ["paper-sim1-ccfc", "paper-sim1-ftc"])
def test_csr_and_dense_graph_forms_give_the_same_bits(monkeypatch, base):
    """grid_scenario(40), 0.4 s with the avoidance active, on the kernels: CSR H from the sparse setup and
    Verlet candidate lists (rebuilt along the way) against the dense setup's all-pairs lists, bit for bit."""
    from quadfleet.components import outer_common
    from quadfleet.scenarios.generator import grid_scenario

    monkeypatch.setattr(outer_common, "NEIGHBOUR_SKIN", 0.1)  # 4-8 rebuilds in the 400 steps, reused between

    def run(threshold: int) -> tuple[dict[str, np.ndarray], object]:
        monkeypatch.setattr(outer_common, "SPARSE_MIN_AGENTS", threshold)
        with step_path(True):
            system = build_system(grid_scenario(40, duration=0.4, placement="paths", base=base))
            master = Master(system)
            master.initialize(0.0)
        outer = system.components["outer"]
        calls = count_calls(outer, "consensus_outer_step")
        active = 0
        for _ in range(20):
            master.run(20)
            active += bool(np.any(outer.outputs["avoidance"]))
        assert active >= 15 and calls == [0] * 400
        res = {f"{n}.{k}": np.array(v) for n, comp in system.components.items() for k, v in comp.outputs.items()}
        master.terminate()
        return res, outer

    got, outer = run(outer_common.SPARSE_MIN_AGENTS)
    ref, dense = run(10**9)
    assert outer._setup.sparse and not dense._setup.sparse and 1 < outer._k_lists.rebuilds < 100
    for name in ref:
        np.testing.assert_array_equal(got[name], ref[name], err_msg=name)


@pytest.mark.parametrize("cls", OUTER + INNER)
def test_rebound_buffers_are_the_ones_written(cls):
    """An FMU adapter rebinds ``inputs[name]`` / ``outputs[name]`` to its own arrays after the initialisation
    (``fmus.adapter``): the kernel path must read and write the current ones, as the numpy path does."""
    rng = np.random.default_rng(16)
    inputs = outer_inputs(6, rng) if cls in OUTER else {"angular_velocity": rng.normal(size=(6, 3))}
    ref, fast = pair(cls, {}, inputs)
    at_t0 = {k: v.copy() for k, v in fast.outputs.items()}
    for c in (ref, fast):
        for buffers in (c.inputs, c.outputs):
            for name in buffers:
                buffers[name] = buffers[name].copy()
        c.set_input("velocity" if cls in OUTER else "angular_velocity", np.full((6, 3), 0.5))
        c.do_step(0.0, H)
    for name, want in ref.outputs.items():
        assert_close(want, fast.outputs[name], name)
    moved = "thrust_vector" if cls in OUTER else "torque"
    assert not np.array_equal(fast.outputs[moved], at_t0[moved])  # the new input reached the new output

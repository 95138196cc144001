"""The compiled time loop in the runner's place: when a run may take it, and running it.

``QUADFLEET_STEP_LOOP`` (read per run): ``auto`` (default) takes the compiled loop
(``jit_kernels.run_block``, ``run_block_consensus``) when the system is one it covers and the master
otherwise; ``master`` always the master; ``compiled`` the compiled loop or a ScenarioError naming why
not. The log's final ``run`` metadata say which loop ran (key ``step_loop``: ``compiled`` or
``master: <reason>``).

Covered: the four native components (outer, inner, plant, leader) of the AFTNTSC, CCFC or FTC
system (``run_block``, ``run_block_consensus``) on the numba kernels of the package itself,
Gauss-Seidel with every rate 1 (any order), actuation "force", every link up with no link-failure
model, no sensor or actuator faults, no hold, no Verlet lists (fewer than ``SPARSE_MIN_AGENTS``
followers), and a leader whose libm sines are numpy's. Everything else runs on
the master, unchanged. Both give the same log bit for bit (tests/test_compiled_loop.py): the loop
calls the same kernels on the same buffers with the arguments the components give, and stages the
log rows into the runner's own staging tables.

What stays in Python, between calls of ``run_block``: writing the staged tables when one is full, the
exact safety test when the movement bound cannot exclude a crash (``SafetyMonitor.check``), the 3D
scene (a call runs through up to ``SCENE_ROWS`` scene updates and keeps their states; they are written
after it, in the master's order), progress, and the SIGINT/SIGTERM check (once per call: at most
``SCENE_ROWS`` scene intervals late, 800 steps at 20 Hz, ~10 ms of wall time). Fewer calls pay twice
when the log's writer thread runs: each return from a kernel waits for the GIL.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from types import ModuleType

import numpy as np

from quadfleet.components import jit
from quadfleet.errors import ScenarioError

ENV = "QUADFLEET_STEP_LOOP"
#: scene updates one ``run_block`` call may pass (it keeps their states; Python writes them after it)
SCENE_ROWS = 16
MODES = ("auto", "master", "compiled")
ROLES = ("outer", "inner", "plant", "leader")


def loop_mode() -> str:
    """The ``QUADFLEET_STEP_LOOP`` setting (``auto`` when unset); a ScenarioError for anything else."""
    mode = os.environ.get(ENV, "").strip().lower() or "auto"
    if mode not in MODES:
        raise ScenarioError(ENV, mode, "expected auto (or unset), master or compiled")
    return mode


class CompiledLoop:
    """The ``run_block`` arguments of one prepared run, and the Python work between calls."""

    def __init__(self, system, master, log, monitor, staging, loop_module: ModuleType):
        self.master = master
        self.log = log
        self.monitor = monitor
        comps = system.components
        aftntsc = _method(comps) == "aftntsc"
        self.block = loop_module.run_block if aftntsc else loop_module.run_block_consensus
        self.flags = (loop_module.FULL, loop_module.MONITOR, loop_module.PLANT_FAILED)
        self.comps = comps
        self.plant = comps["plant"]
        self.h = float(system.step)
        h = self.h
        codes = {"outer": loop_module.OUTER, "inner": loop_module.INNER, "plant": loop_module.PLANT,
                 "leader": loop_module.LEADER}  # fmt: skip
        self.order = np.array([codes[n] for n in system.order], dtype=np.int64)
        # the master's copy plans, by role code
        dst, src, ptr = [], [], [0] * 5
        for code, name in sorted((codes[n], n) for n in ROLES):
            for d, s, _same in master.transfers[name]:
                dst.append(d.reshape(-1))
                src.append(s.reshape(-1))
            ptr[code + 1] = len(dst)
        self.copy = (tuple(dst), tuple(src), np.array(ptr, dtype=np.int64))
        # the components' kernel arguments on their own state arrays (replaced once here, then in place)
        outer, inner, leader = comps["outer"], comps["inner"], comps["leader"]
        if aftntsc:
            outer.y, outer.n_gain, outer.sigma, outer.f_bar = (
                np.array(v, dtype=float) for v in (outer.y, outer.n_gain, outer.sigma, outer.f_bar)
            )
            self.outer_args = outer.compiled_step_args(h, outer.y, outer.n_gain, outer.sigma, outer.f_bar)
            inner._a, inner._s, inner._b, inner._gbar = (
                np.array(v, dtype=float) for v in (inner._a, inner._s, inner._b, inner._gbar)
            )
            self.inner_args = inner.compiled_step_args(h, inner._a, inner._s, inner._b, inner._gbar)
        else:  # memoryless baselines: the buffers and the fixed graph
            self.outer_args = outer.compiled_step_args()
            self.inner_args = inner.compiled_step_args()
            outer._setup.links_changed = False  # what each of their kernel steps leaves (every link up)
        self.plant_args = self.plant.compiled_step_args()
        lo = leader.outputs
        consts = np.array(leader._constants, dtype=float)
        self.leader_args = (consts, lo["leader_position"], lo["leader_velocity"], lo["leader_acceleration"])
        self.inner_branch = inner.outputs["branch"]
        self.staging = staging
        self.margins = np.zeros(2)
        po = self.plant.outputs
        # the live states a scene shows, and their copies at up to SCENE_ROWS scene updates of one call
        self.scene_live = (po["quaternion"], lo["leader_position"])
        n = po["position"].shape[0]
        self.scenes = (np.zeros((SCENE_ROWS, n, 3)), np.zeros((SCENE_ROWS, n, 4)), np.zeros((SCENE_ROWS, 3)))

    def run(
        self,
        n_steps: int,
        scene_every: int,
        progress: Callable[[int, int], None] | None,
        progress_every: int,
        should_stop: Callable[[], bool],
    ) -> int:
        """Run ``n_steps`` steps as the master and the runner's ``after_step`` would; return the steps done.

        A block runs through up to :data:`SCENE_ROWS` scene updates, whose states it keeps; they are
        written after it returns, in the order of the master path: the updates before the block's last
        step, then that step's log tables and exact safety test, then its own update.
        """
        from quadfleet.cosim.safety import MONITOR_SLACK, MONITOR_TINY

        master, monitor, log = self.master, self.monitor, self.log
        full, check, plant_failed = self.flags
        h, t0 = self.h, master.t0
        p = self.plant.outputs["position"]
        k = master.k
        while k < n_steps:
            if should_stop():
                break
            stop = min(n_steps, (k // scene_every + SCENE_ROWS) * scene_every)
            if progress is not None:
                stop = min(stop, (k // progress_every + 1) * progress_every)
            self.margins[0], self.margins[1] = monitor.obstacle_margin, monitor.pair_margin
            k_new, flags, substep, scenes = self.block(
                k, stop, t0, h, self.order, *self.copy, self.outer_args, self.inner_args, self.inner_branch,
                self.plant_args, self.leader_args, p, monitor._ref, self.margins, MONITOR_SLACK, MONITOR_TINY,
                scene_every, *self.scene_live, *self.scenes, *self.staging.args,
            )  # fmt: skip
            first = (k // scene_every + 1) * scene_every  # the step of the block's first scene update
            if flags & plant_failed:
                self._stepped_until(k_new, before_plant=True)
                self._log_scenes(first, scene_every, 0, scenes)  # every update before the failing step
                raise self.plant.compiled_failure(t0 + k_new * h, h, substep)
            k = k_new
            self._stepped_until(k)
            last = scenes - 1 if k % scene_every == 0 else scenes  # the update at step k comes after its checks
            self._log_scenes(first, scene_every, 0, last)
            if flags & full:
                log.write_staged()
            if flags & check:
                monitor.check(k * h, p)
            self._log_scenes(first, scene_every, last, scenes)
            if progress is not None and (k % progress_every == 0 or k == n_steps):
                progress(k, n_steps)
        return k

    def _log_scenes(self, first: int, every: int, start: int, end: int) -> None:
        """Write the block's scene updates ``start:end`` (update ``i`` is that of step ``first + i every``)."""
        positions, quaternions, leader = self.scenes
        for i in range(start, end):
            self.log.log_scene((first + i * every) * self.h, positions[i], quaternions[i], leader[i])

    def _stepped_until(self, k: int, before_plant: bool = False) -> None:
        """The master's and the components' clocks as after steps ``< k``; ``before_plant``: and the
        components ordered before the plant in step ``k``, in which the plant failed."""
        master, h = self.master, self.h
        master.k = k
        stepped = before_plant  # in the failing step: the components ordered before the plant stepped
        for name in master.order:
            if name == "plant":
                stepped = False
            last = k if stepped else k - 1
            if last >= 0:
                t = master.t0 + last * h
                master.last_step[name] = (t, h)
                self.comps[name].time = t + h


def check_forced(system, master, monitor) -> None:
    """With ``QUADFLEET_STEP_LOOP=compiled``, the ScenarioError of a run the loop does not cover, raised
    before the runner creates the log (bad input writes nothing and leaves an earlier log alone);
    :func:`prepare` checks again once the run is set up."""
    if loop_mode() == "compiled":
        reason = _not_covered_by_structure(system, master, monitor)
        if reason is not None:
            raise ScenarioError(ENV, "compiled", f"this run cannot take the compiled loop: {reason}")


def prepare(system, master, log, monitor, staging) -> tuple[CompiledLoop | None, str]:
    """(the loop, ``"compiled"``) when this run may take it, else (None, ``"master: <reason>"``).

    Call after ``master.initialize`` and the first log rows, with the run's compiled log staging
    (``cosim.staging``; None: the Python staging, which the loop cannot use). A ScenarioError when
    ``QUADFLEET_STEP_LOOP=compiled`` and the run is not covered.
    """
    mode = loop_mode()
    reason = "QUADFLEET_STEP_LOOP=master" if mode == "master" else _not_covered(system, master, monitor)
    if reason is None and staging is None:
        reason = "the log staging is not compiled"
    module = jit.kernels() if reason is None else None
    if reason is not None:
        if mode == "compiled":
            raise ScenarioError(ENV, mode, f"this run cannot take the compiled loop: {reason}")
        return None, f"master: {reason}"
    return CompiledLoop(system, master, log, monitor, staging, module), "compiled"


def _method(comps: dict) -> str | None:
    """``aftntsc`` or ``consensus`` (CCFC, FTC) by the classes of the outer and inner loop; None: neither."""
    from quadfleet.components.ccfc import InnerPd, OuterCcfc
    from quadfleet.components.ftc import InnerFtc, OuterFtc
    from quadfleet.components.inner_aftntsc import InnerAftntsc
    from quadfleet.components.outer_aftntsc import OuterAftntsc

    pair = (type(comps.get("outer")), type(comps.get("inner")))
    if pair == (OuterAftntsc, InnerAftntsc):
        return "aftntsc"
    if pair in ((OuterCcfc, InnerPd), (OuterFtc, InnerFtc)):
        return "consensus"
    return None


def _not_covered(system, master, monitor) -> str | None:
    """Why the compiled loop does not cover this system (None: it does); after ``master.initialize``."""
    return _not_covered_by_structure(system, master, monitor) or _not_covered_once_set_up(system, master)


def _not_covered_by_structure(system, master, monitor) -> str | None:
    """The reasons known from the built system alone (before ``master.initialize``)."""
    from quadfleet.components.leader import LeaderReference
    from quadfleet.components.plant import QuadrotorPlant

    if not all(hasattr(monitor, a) for a in ("obstacle_margin", "pair_margin", "_ref")):
        return f"safety monitor {type(monitor).__name__} without SafetyMonitor's movement bound"
    kernels = jit.kernels()
    if kernels is None:
        return "numpy step path"
    if kernels.__name__ != "quadfleet.components.jit_kernels":
        return "kernels loaded from an FMU's copy"
    comps = system.components
    if sorted(comps) != sorted(ROLES):
        return f"components {sorted(set(comps) - set(ROLES))} beyond outer, inner, plant, leader"
    method = _method(comps)
    if method is None:
        return f"outer and inner loops {type(comps['outer']).__name__}, {type(comps['inner']).__name__}"
    for role, cls in (("plant", QuadrotorPlant), ("leader", LeaderReference)):
        if type(comps[role]) is not cls:
            return f"{role} is {type(comps[role]).__name__}, not the native {cls.__name__}"
    if system.scheme != "gauss-seidel":
        return f"scheme {system.scheme}"
    if any(master.rates[n] != 1 for n in ROLES):
        return "multi-rate schedule"
    return None


def _not_covered_once_set_up(system, master) -> str | None:
    """The reasons that need the components initialised (their kernels, links, inputs)."""
    from quadfleet.components.outer_common import SPARSE_MIN_AGENTS

    comps = system.components
    method = _method(comps)
    outer, inner, plant, leader = (comps[n] for n in ROLES)
    h = float(system.step)
    if outer._kernels is None or inner._kernels is None or plant._kernels is None:
        return "a component on the numpy path"
    if getattr(outer, "_k_lists", None) is not None:
        return f"{outer._setup.n} followers (neighbour lists)"
    if outer._command.shaper is not None:
        return "actuation thrust (the command shaper runs on numpy)"
    if outer._hold is not None:
        return "on_link_failure = hold"
    s = outer._setup
    if s.n >= SPARSE_MIN_AGENTS:
        return f"{s.n} followers (neighbour lists)"
    if not s.links_nominal or s.isolated is not None:
        return "a link is down"
    for port in ("link_active", "leader_link_active"):
        arr = outer.inputs[port]
        if any(np.shares_memory(d, arr) for d, _s, _same in master.transfers["outer"]) or not np.all(arr == 1.0):
            return f"outer input {port} is connected"
    if method == "aftntsc" and (not h <= outer.params["tau"] or not 0.0 < h < inner._h_max):
        return "step outside the controllers' limits (the master reports it)"
    if not leader._libm:
        return "libm sin/cos differ from numpy's on this platform"
    for name in ROLES:
        for d, src, same in master.transfers[name]:
            if not same or d.dtype != np.float64 or not (d.flags.c_contiguous and src.flags.c_contiguous):
                return f"a connection into {name} is not a contiguous float64 copy"
        for v, a in comps[name].outputs.items():
            if a.dtype.itemsize != 8 or not a.flags.c_contiguous:
                return f"output {name}.{v} is not a contiguous 8-byte array"
    return None

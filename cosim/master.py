"""The master algorithm: fixed communication step, Gauss-Seidel or Jacobi, integer multi-rate.

Semantics (docs/architecture.md, "The step loop"):

* Communication points ``t_k = t0 + k h``. A component with rate ``r`` steps at the points where
  ``k % r == 0``, over ``[t_k, t_k + r h]``, with its inputs held (zero-order hold).
* **Gauss-Seidel**: at each point, components step one after another in ``order``; each one's inputs
  are set from the outputs as they are at that moment, so a component placed after another sees its
  newest outputs. With the default order ``outer, inner, plant, leader`` the controllers sample the
  plant and the leader at ``t_k`` and the plant integrates the commands computed from ``t_k``: no
  exchange delay.
* **Jacobi**: at each point every due component's inputs are set from the outputs of the previous point
  first, then all step (parallelisable): one communication step of exchange delay on every connection.

Initialisation follows FMI: every component enters initialisation mode at ``t0``; components without
direct feedthrough (``FEEDTHROUGH = False``: plant, leader) exit first, then the others in dependency
order, each after its inputs were set from the outputs already available.

The time loop itself is :mod:`quadfleet.cosim.steploop`, the one definition of these semantics: compiled
when every component runs on kernel data, as Python otherwise. A component failure stops the run as
:class:`ComponentError` naming the component and the time; :class:`DivergenceError` (non-finite state,
quaternion drift) passes through with the time.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from quadfleet.components import kernel, kernel_ref
from quadfleet.cosim import steploop
from quadfleet.cosim.system import Endpoint, SystemDescription, check_system
from quadfleet.errors import ComponentError, ConnectionError_, QuadfleetError


def _view(arrays: dict[str, np.ndarray], ep: Endpoint) -> np.ndarray:
    """A writable/readable view of the endpoint's slice (0-d views for scalars)."""
    return arrays[ep.variable][ep.index + (Ellipsis,)]


def _flat_views(a: np.ndarray) -> list[np.ndarray]:
    """Contiguous 1-D views covering ``a``: one if it flattens without a copy into contiguous memory, else
    one per row (recursively), one per element of a strided row."""
    if a.size == 0:
        return []
    flat = a.reshape(-1)
    if np.shares_memory(flat, a) and flat.flags.c_contiguous:
        return [flat]
    if a.ndim == 1:
        return [a[i : i + 1] for i in range(a.shape[0])]
    return [v for row in a for v in _flat_views(row)]


def _shapes(value) -> tuple:
    """The layout of every array in a (nested) tuple: what a compiled entry point's types depend on
    besides the tuple classes (dtype, number of dimensions, contiguity)."""
    if isinstance(value, np.ndarray):
        flags = value.flags
        return (value.dtype.str, value.ndim, flags.c_contiguous, flags.f_contiguous, flags.writeable, flags.aligned)
    if isinstance(value, tuple):
        return tuple(_shapes(v) for v in value)
    return (type(value),)


#: the most groups one compiled time loop takes. numba compiles one unrolled call per group (a run of
#: consecutive components of one type, which the loop steps through references in a loop, see
#: ``components.kernel_ref``), and LLVM's time to optimise the loop grows much faster than their count.
#: Beyond this the loop runs in Python over the components' compiled steps.
COMPILED_LOOP_MAX = 8


def _runs_of_one_type(comps: list) -> list[tuple[int, int]]:
    """``(lo, hi)`` of each run of consecutive components whose kernel data have one numba type and may
    be held by reference (one compiled kernel steps the whole run); every other component is a run of one."""
    runs: list[tuple[int, int]] = []
    last = None
    for i, comp in enumerate(comps):
        data = comp.kernel_data
        key = kernel_ref.kernel_type(data) if data is not None and kernel_ref.shareable(data) else None
        if key is not None and key == last:
            runs[-1] = (runs[-1][0], i + 1)
        else:
            runs.append((i, i + 1))
        last = key
    return runs


def _group(entries: list[steploop.Entry]) -> tuple:
    """A run of entries as the loop steps it: one entry as it is, several with their data by reference
    (a homogeneous tuple the compiled loop indexes at run time)."""
    if len(entries) == 1:
        return tuple(entries)
    return tuple(e._replace(data=kernel_ref.make_ref(e.data)) for e in entries)


class Master:
    """Runs a checked :class:`SystemDescription`.

    The per-step work is planned once: each component's incoming connections become 1-D view pairs of
    the schedule (:class:`steploop.Schedule`), in connection order. :meth:`step` runs one communication
    point, :meth:`advance` many (with the run's log staging, collision bound and scene, see
    ``cosim.runner``); both through the loop functions of :mod:`~quadfleet.cosim.steploop`.
    """

    def __init__(self, system: SystemDescription):
        self.system = system
        pairs = check_system(system)
        self.h = float(system.step)
        self.components = system.components
        self.order = list(system.order)
        self.rates = {name: int(system.rates.get(name, 1)) for name in self.order}
        self._edges = [(src.component, dst.component) for src, dst in pairs]
        self.t0 = 0.0
        self.k = 0
        comps = [self.components[n] for n in self.order]
        runs = _runs_of_one_type(comps) if kernel.COMPILED else []
        #: the loop runs compiled: every component has kernel data (and the laws are compiled), and there
        #: are few enough runs of components of one type (see :data:`COMPILED_LOOP_MAX`)
        self.compiled = (
            kernel.COMPILED and all(c.kernel_data is not None for c in comps) and len(runs) <= COMPILED_LOOP_MAX
        )
        dst, src = [], []
        entries = []
        for index, name in enumerate(self.order):
            lo = len(dst)
            for s_ep, d_ep in pairs:
                if d_ep.component != name:
                    continue
                d = _view(self.components[name].inputs, d_ep)
                s = _view(self.components[s_ep.component].outputs, s_ep)
                if d.dtype != s.dtype or d.dtype not in (np.float64, np.int64):
                    raise ConnectionError_(
                        f"connection {s_ep.text} -> {d_ep.text}: {s.dtype} into {d.dtype} "
                        "(connections carry float64 or int64 values of the same type)"
                    )
                for dv, sv in zip(_flat_views(d), _flat_views(s), strict=True):
                    dst.append(dv.view(np.float64))
                    src.append(sv.view(np.float64))
            comp = self.components[name]
            data = comp.kernel_data if self.compiled else comp
            entries.append(steploop.Entry(data, self.rates[name], index, lo, len(dst)))
        self.entries = tuple(entries)
        self._transfers = (dst, src)  # the memory the schedule's transfer tables address
        if self.compiled:
            groups = tuple(_group(entries[lo:hi]) for lo, hi in runs)
        else:  # the Python loop: one entry per group
            groups = tuple((e,) for e in entries)
        self.schedule = steploop.Schedule(
            groups, kernel.views(dst, python=not self.compiled), kernel.views(src, python=not self.compiled),
            0.0, self.h,
            system.scheme == "jacobi", np.zeros(3, dtype=np.int64),
        )  # fmt: skip
        self.loop = steploop if self.compiled else kernel.python_twin(steploop)
        self._entries: dict[tuple, Callable] = {}  # compiled run_steps entry points (see _run_steps)

    # --- lifecycle --------------------------------------------------------------------------------
    def _init_order(self) -> list[str]:
        direct = [n for n in self.order if getattr(self.components[n], "FEEDTHROUGH", True)]
        done = [n for n in self.order if n not in direct]
        remaining = list(direct)
        while remaining:
            for n in remaining:
                deps = {s for s, d in self._edges if d == n and s in remaining and s != n}
                if not deps:
                    done.append(n)
                    remaining.remove(n)
                    break
            else:  # algebraic loop between feedthrough components: fall back to the given order
                done.extend(remaining)
                remaining = []
        return done

    def initialize(self, t0: float = 0.0) -> None:
        self.t0 = float(t0)
        self.k = 0
        self.schedule = self.schedule._replace(t0=self.t0)
        self.schedule.cursor[:] = 0
        for name in self.order:
            self.components[name].enter_initialization_mode(self.t0)
        entries = {e.index: e for e in self.entries}
        for name in self._init_order():
            comp = self.components[name]
            e = entries[self.order.index(name)]
            try:
                self.loop.copy_in(self.schedule, e.copy_lo, e.copy_hi)
                comp.exit_initialization_mode()
            except QuadfleetError:
                raise
            except Exception as exc:  # noqa: BLE001 - any failure inside a component is reported by name
                raise ComponentError(name, self.t0, f"initialisation failed: {type(exc).__name__}: {exc}") from exc

    @property
    def time(self) -> float:
        return self.t0 + self.k * self.h

    def last_step(self, name: str) -> tuple[float, float]:
        """``(t, h)`` of the last step of component ``name`` before the current point (``(t0, 0)`` if none)."""
        r = self.rates[name]
        if self.k == 0:
            return (self.t0, 0.0)
        k = (self.k - 1) // r * r
        return (self.t0 + k * self.h, r * self.h)

    def due(self, k: int) -> list[str]:
        """The components that step at point ``k``, in order."""
        return [n for n in self.order if k % self.rates[n] == 0]

    def _raise_failure(self, k: int) -> None:
        """The error of the component whose kernel failed at point ``k`` (compiled loop)."""
        index, status = int(self.schedule.cursor[1]), int(self.schedule.cursor[2])
        name = self.order[index]
        rate = self.rates[name]
        raise self.components[name].failure(status, self.t0 + k * self.h, rate * self.h)

    def step(self) -> list[str]:
        """Advance one communication step; return the names of the components that stepped."""
        k = self.k
        flags = self.loop.master_step(self.schedule, k)
        if flags:
            self._raise_failure(k)
        self.k = k + 1
        return self.due(k)

    def advance(
        self, k_stop: int, recording: steploop.Recording, watch: steploop.Watch, scene: steploop.SceneCapture
    ) -> int:
        """Run points ``k, k + 1, ...`` until ``k_stop`` or a flag (``steploop.run_steps``); the flags.

        A failed component raises its error (the run stops at the failing point, which is not logged).
        """
        try:
            k, flags = self._run_steps(recording, watch, scene, k_stop)
        except QuadfleetError:  # raised by a Python component's step: the point it failed at
            self.k = int(self.schedule.cursor[0])
            raise
        self.k = int(k)
        if flags & steploop.FAILED:
            self._raise_failure(self.k)
        return int(flags)

    def _run_steps(self, recording: steploop.Recording, watch: steploop.Watch, scene: steploop.SceneCapture,
                   k_stop: int) -> tuple[int, int]:  # fmt: skip
        """``steploop.run_steps`` from point ``k``. Compiled, through its entry point once it is known:
        numba types every array of the arguments at each call (~10 ms for the ~200 arrays of a system with
        a fault model, about 100 calls a run); the entry point is kept per argument structure."""
        args = (self.schedule, recording, watch, scene, self.k, k_stop)
        if not self.compiled:
            return self.loop.run_steps(*args)
        key = (type(recording), type(watch), type(scene), _shapes(recording), _shapes(watch), _shapes(scene))
        entry = self._entries.get(key)
        if entry is None:
            result = self.loop.run_steps(*args)
            self._entries[key] = kernel.entry_point(self.loop.run_steps, args)
            return result
        return entry(*args)

    def run(
        self,
        n_steps: int,
        after_step: Callable[[int, list[str]], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> int:
        """Run ``n_steps`` communication steps (or until ``should_stop()``); return the steps done."""
        done = 0
        for _ in range(n_steps):
            if should_stop is not None and should_stop():
                break
            due = self.step()
            done += 1
            if after_step is not None:
                after_step(self.k, due)
        return done

    def terminate(self) -> None:
        for name in self.order:
            try:
                self.components[name].terminate()
            except Exception:  # noqa: BLE001 - terminate is best effort after an error
                pass

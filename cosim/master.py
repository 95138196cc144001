"""The master algorithm: fixed communication step, Gauss-Seidel or Jacobi, integer multi-rate.

Semantics (documented in docs/cosimulation.md):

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

A component exception stops the run as :class:`ComponentError` naming the component and the time;
:class:`DivergenceError` (non-finite state, quaternion drift) passes through with the time.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from quadfleet.cosim.system import Endpoint, SystemDescription, check_system
from quadfleet.errors import ComponentError, DivergenceError, QuadfleetError


def _view(arrays: dict[str, np.ndarray], ep: Endpoint) -> np.ndarray:
    """A writable/readable view of the endpoint's slice (0-d views for scalars)."""
    return arrays[ep.variable][ep.index + (Ellipsis,)]


#: multi-rate schedules repeat every lcm(rates) points; up to this period the due lists are tabulated
SCHEDULE_TABLE_MAX = 4096

#: one transfer of a copy plan: (destination view, source view, same dtype). Same dtype: ``dst[...] = src``
#: (a plain element copy, ~0.15 us for an (N, 3) array against ~0.3-0.4 us for ``np.copyto``); otherwise
#: ``np.copyto`` with its ``same_kind`` casting check, so a connection numpy would refuse still fails
Transfer = tuple[np.ndarray, np.ndarray, bool]


class Master:
    """Runs a checked :class:`SystemDescription`.

    The per-step work is planned once here (issue 6: the master's own work was ~7 us per step at four
    components and 13 connections, ~3 us now): each component's incoming connections become a *copy
    plan* (a tuple of view pairs built from the parsed endpoints), and the schedule becomes, for each
    point of the multi-rate period, the tuple of due components with their plan and step size
    ``rate * h``. :meth:`step` then only walks tuples; the values copied and the order of the copies and
    steps are those of the plain algorithm. ``do_step`` is looked up on the component at every call, so a
    wrapper installed after construction (as ``benchmarks/bench_components.py`` does) is used.
    """

    def __init__(self, system: SystemDescription):
        self.system = system
        pairs = check_system(system)
        self.h = float(system.step)
        self.components = system.components
        self.order = list(system.order)
        self.rates = {name: int(system.rates.get(name, 1)) for name in self.order}
        # transfers[target] = copy plan of (destination view, source view, same dtype), in connection order
        plans: dict[str, list[Transfer]] = {n: [] for n in self.order}
        self._edges: list[tuple[str, str]] = []
        for src, dst in pairs:
            s = _view(self.components[src.component].outputs, src)
            d = _view(self.components[dst.component].inputs, dst)
            plans[dst.component].append((d, s, d.dtype == s.dtype))
            self._edges.append((src.component, dst.component))
        self.transfers: dict[str, tuple[Transfer, ...]] = {n: tuple(p) for n, p in plans.items()}
        self.t0 = 0.0
        self.k = 0
        self.last_step: dict[str, tuple[float, float]] = {}
        self._jacobi = system.scheme == "jacobi"
        # (name, component, copy plan, step size) per component; the step size is rate * h as before
        self._entries = {n: (n, self.components[n], self.transfers[n], self.rates[n] * self.h) for n in self.order}
        self._period = math.lcm(*self.rates.values()) if self.rates else 1
        self._table = (
            [self._due_entries(k) for k in range(self._period)] if self._period <= SCHEDULE_TABLE_MAX else None
        )

    def _due_entries(self, k: int) -> tuple[tuple[str, ...], tuple]:
        """(names, entries) of the components due at point ``k``, in ``order``."""
        names = tuple(n for n in self.order if k % self.rates[n] == 0)
        return names, tuple(self._entries[n] for n in names)

    # --- lifecycle --------------------------------------------------------------------------------
    def _set_inputs(self, name: str) -> None:
        _copy(self.transfers[name])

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
        for name in self.order:
            self.components[name].enter_initialization_mode(self.t0)
        for name in self._init_order():
            comp = self.components[name]
            try:
                self._set_inputs(name)
                comp.exit_initialization_mode()
            except QuadfleetError:
                raise
            except Exception as exc:  # noqa: BLE001 - any failure inside a component is reported by name
                raise ComponentError(name, self.t0, f"initialisation failed: {type(exc).__name__}: {exc}") from exc
            self.last_step[name] = (self.t0, 0.0)

    @property
    def time(self) -> float:
        return self.t0 + self.k * self.h

    def _step_component(self, name: str, t: float, h: float) -> None:
        try:
            self.components[name].do_step(t, h)
        except DivergenceError:
            raise
        except ComponentError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise ComponentError(name, t, f"{type(exc).__name__}: {exc}") from exc
        self.last_step[name] = (t, h)

    def step(self) -> list[str]:
        """Advance one communication step; return the names of the components that stepped."""
        k = self.k
        t = self.t0 + k * self.h
        names, entries = self._table[k % self._period] if self._table is not None else self._due_entries(k)
        last = self.last_step
        jacobi = self._jacobi
        if jacobi:  # every due component's inputs from the outputs of the previous point first
            for entry in entries:
                _copy(entry[2])
        for name, comp, plan, h in entries:
            if not jacobi:  # Gauss-Seidel: from the outputs as they are now (inlined _copy)
                for dst, src, same in plan:
                    if same:
                        dst[...] = src
                    else:
                        np.copyto(dst, src)
            try:
                comp.do_step(t, h)
            except (DivergenceError, ComponentError):
                raise
            except Exception as exc:  # noqa: BLE001 - any failure inside a component is reported by name
                raise ComponentError(name, t, f"{type(exc).__name__}: {exc}") from exc
            last[name] = (t, h)
        self.k = k + 1
        return list(names)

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


def _copy(plan: tuple[Transfer, ...]) -> None:
    """Execute a copy plan: every destination view takes its source's current values."""
    for dst, src, same in plan:
        if same:
            dst[...] = src
        else:
            np.copyto(dst, src)

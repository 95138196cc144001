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

from collections.abc import Callable

import numpy as np

from quadfleet.cosim.system import Endpoint, SystemDescription, check_system
from quadfleet.errors import ComponentError, DivergenceError, QuadfleetError


def _view(arrays: dict[str, np.ndarray], ep: Endpoint) -> np.ndarray:
    """A writable/readable view of the endpoint's slice (0-d views for scalars)."""
    return arrays[ep.variable][ep.index + (Ellipsis,)]


class Master:
    """Runs a checked :class:`SystemDescription`."""

    def __init__(self, system: SystemDescription):
        self.system = system
        pairs = check_system(system)
        self.h = float(system.step)
        self.components = system.components
        self.order = list(system.order)
        self.rates = {name: int(system.rates.get(name, 1)) for name in self.order}
        # transfers[target] = list of (destination view, source view)
        self.transfers: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {n: [] for n in self.order}
        self._edges: list[tuple[str, str]] = []
        for src, dst in pairs:
            s = _view(self.components[src.component].outputs, src)
            d = _view(self.components[dst.component].inputs, dst)
            self.transfers[dst.component].append((d, s))
            self._edges.append((src.component, dst.component))
        self.t0 = 0.0
        self.k = 0
        self.last_step: dict[str, tuple[float, float]] = {}
        self._jacobi = system.scheme == "jacobi"

    # --- lifecycle --------------------------------------------------------------------------------
    def _set_inputs(self, name: str) -> None:
        for dst, src in self.transfers[name]:
            np.copyto(dst, src)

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
        due = [n for n in self.order if k % self.rates[n] == 0]
        if self._jacobi:
            for name in due:
                self._set_inputs(name)
            for name in due:
                self._step_component(name, t, self.rates[name] * self.h)
        else:
            for name in due:
                self._set_inputs(name)
                self._step_component(name, t, self.rates[name] * self.h)
        self.k = k + 1
        return due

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

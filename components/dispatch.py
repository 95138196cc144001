"""A component's kernels by the type of its data: ``initialize(data, t0)`` and ``step(data, t, h)``.

A component that runs on laws keeps everything its step needs in one named structure, its *kernel
data* (a ``NamedTuple`` with the fields ``params``, ``state``, ``inputs``, ``outputs``, ``work``; see
``quadfleet.components.interface``). Its module registers the data class with the two kernels
(:func:`register`). Both kernels return a status: 0, or a component-specific failure code that the
component's Python side turns into an error message.

:func:`initialize` and :func:`step` pick the kernels by the type of ``data``: in Python by a dictionary
lookup, in compiled code by a numba overload resolved when the caller is compiled. That is how one
compiled time loop (``quadfleet.cosim.steploop``) drives any set of components: it calls ``step`` on each
component's data, and numba compiles the matching kernel in place. In Python, ``step`` also accepts a
component object that has no kernel data (an FMU, a Python-only component): it then calls its
``step_status``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from quadfleet.components import kernel

_KERNELS: dict[type, tuple[Callable, Callable]] = {}


def register(data_class: type, init: Callable, step_kernel: Callable) -> None:
    """Declare the kernels of the components whose kernel data are ``data_class`` instances."""
    _KERNELS[data_class] = (init, step_kernel)


def kernels_of(data: Any) -> tuple[Callable, Callable]:
    """``(initialize, step)`` of this kernel data (KeyError for an unregistered type)."""
    return _KERNELS[type(data)]


def initialize(data: Any, t0: float) -> int:
    """Run the initialisation kernel of ``data``'s component; its status."""
    return _KERNELS[type(data)][0](data, t0)


def step(data: Any, t: float, h: float) -> int:
    """Run the step kernel of ``data``'s component over ``[t, t + h]``; its status.

    ``data`` may also be a component without kernel data: its ``step_status(t, h)`` runs.
    """
    kernels = _KERNELS.get(type(data))
    if kernels is None:
        return data.step_status(t, h)
    return kernels[1](data, t, h)


if kernel.COMPILED:
    from numba.extending import overload

    # Not cached themselves: a cache index holds every type it was compiled for, and one kernel-data class
    # from a module another process cannot import would make the index unreadable there. The callers
    # (the components' steps seen from Python, the step loop) are cached with these compiled in.
    @overload(initialize, inline="always", jit_options={"nogil": True, "error_model": "numpy"})
    def _initialize_overload(data, t0):
        init = _KERNELS[data.instance_class][0]

        def impl(data, t0):
            return init(data, t0)

        return impl

    from quadfleet.components import kernel_ref

    @overload(step, inline="always", jit_options={"nogil": True, "error_model": "numpy"})
    def _step_overload(data, t, h):
        if kernel_ref.is_ref(data):  # a component held by reference: its kernel data, borrowed
            kern = _KERNELS[kernel_ref.referenced(data).instance_class][1]

            def impl_ref(data, t, h):
                return kern(data.data, t, h)

            return impl_ref
        kern = _KERNELS[data.instance_class][1]

        def impl(data, t, h):
            return kern(data, t, h)

        return impl

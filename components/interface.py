"""The co-simulation component interface, modelled on FMI 3.0 co-simulation.

Every component (plant, leader reference, outer loop, inner loop, baselines) is a subclass of
:class:`Component`. It declares a variable table (:class:`Variable`: name, causality, variability, shape,
unit, start, description) that is fixed at instantiation (its shapes may depend on structural parameters
such as the number of agents, as FMI 3.0 structural parameters do), and it follows the FMI lifecycle:

    instantiate(parameters) -> enter_initialization_mode(t0) -> [set inputs] -> exit_initialization_mode()
    -> loop { set_input(...) ; do_step(t, h) ; get_output(...) } -> terminate()

Inputs and outputs are exchanged as whole numpy arrays (FMI 3.0 array variables), never one scalar at a
time. ``get_state`` / ``set_state`` snapshot and restore the complete internal state (FMI's
getFMUState/setFMUState), which the master uses for determinism checks and users for what-if branching.

Components never reach into each other: everything a component knows arrives through its inputs and its
parameters. The FMU slave adapters in ``quadfleet.fmus`` are thin wrappers over these same classes.
"""

from __future__ import annotations

import copy
import types
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from quadfleet.components import dispatch, kernel
from quadfleet.errors import ComponentError, QuadfleetError, ScenarioError

Causality = Literal["parameter", "input", "output", "local"]
Variability = Literal["constant", "fixed", "tunable", "discrete", "continuous"]


@dataclass(frozen=True)
class Variable:
    """One entry of a component's variable table (FMI 3.0 ``<Float64>`` with ``<Dimension>``s)."""

    name: str
    causality: Causality
    variability: Variability
    shape: tuple[int, ...]
    unit: str
    start: Any
    description: str
    dtype: str = "float64"  # "float64", "int64" or "bool"; parameters may also be "string"
    #: an input that may stay unconnected: it then keeps its start value (FMI semantics of an
    #: unconnected input), e.g. the outer loops' link state when no link-failure model is present
    required: bool = True

    @property
    def size(self) -> int:
        """Number of scalars (1 for a scalar variable)."""
        return int(np.prod(self.shape)) if self.shape else 1


@dataclass
class ParameterSpec:
    """A parameter a component accepts at instantiation, with its default and validation rule."""

    name: str
    default: Any
    unit: str
    description: str
    kind: str = "float"  # "float", "int", "bool", "str", "array"
    shape: tuple[int, ...] | None = None  # for arrays; -1 marks a dimension that depends on others
    minimum: float | None = None
    exclusive_minimum: bool = False
    choices: tuple[str, ...] | None = None
    extra: dict = field(default_factory=dict)


def _check_parameter(spec: ParameterSpec, value: Any, prefix: str) -> Any:
    """Validate and normalise one parameter value; raise ScenarioError naming the field and value."""
    fname = f"{prefix}{spec.name}"
    if spec.kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise ScenarioError(fname, value, "expected a number")
        value = float(value)
        if not np.isfinite(value):
            raise ScenarioError(fname, value, "must be finite")
    elif spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ScenarioError(fname, value, "expected an integer")
        value = int(value)
    elif spec.kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise ScenarioError(fname, value, "expected true or false")
        value = bool(value)
    elif spec.kind == "str":
        if not isinstance(value, str):
            raise ScenarioError(fname, value, "expected a string")
        if spec.choices is not None and value not in spec.choices:
            raise ScenarioError(fname, value, f"must be one of {', '.join(spec.choices)}")
    elif spec.kind == "array":
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise ScenarioError(fname, value, "expected an array of numbers") from None
        if spec.shape is not None:
            if arr.ndim != len(spec.shape) or any(
                want != -1 and want != got for want, got in zip(spec.shape, arr.shape)
            ):
                want = "x".join("N" if s == -1 else str(s) for s in spec.shape)
                raise ScenarioError(fname, value, f"expected shape {want}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ScenarioError(fname, value, "must be finite")
        value = arr
    if spec.minimum is not None and spec.kind in ("float", "int"):
        bad = value <= spec.minimum if spec.exclusive_minimum else value < spec.minimum
        if bad:
            rel = ">" if spec.exclusive_minimum else ">="
            raise ScenarioError(fname, value, f"must be {rel} {spec.minimum}")
    if spec.minimum is not None and spec.kind == "array":
        bad = np.any(value <= spec.minimum) if spec.exclusive_minimum else np.any(value < spec.minimum)
        if bad:
            rel = ">" if spec.exclusive_minimum else ">="
            raise ScenarioError(fname, value.tolist(), f"every entry must be {rel} {spec.minimum}")
    return value


class Component:
    """Base class of every co-simulation component.

    Subclasses set ``PARAMETERS`` (a tuple of :class:`ParameterSpec`) and implement :meth:`_declare`
    (the variable table for the resolved parameters). A component that runs on laws then implements
    :meth:`_build`, returning its *kernel data*: a ``NamedTuple`` with the fields ``params`` (constants),
    ``state`` (the arrays its step advances), ``inputs`` and ``outputs`` (named tuples of the port
    buffers, the very arrays of ``self.inputs`` / ``self.outputs``) and ``work`` (scratch), whose class
    is registered with its kernels in :mod:`quadfleet.components.dispatch`. The kernels return a status;
    :meth:`_failure` turns a non-zero status into the error to raise. A component without kernel data
    implements :meth:`_initialize` and :meth:`_step` in Python and lists its state attributes in
    ``STATE``.

    Outputs live in ``self.outputs`` (name -> array), inputs in ``self.inputs``; both are written in
    place, never rebound.
    """

    PARAMETERS: ClassVar[tuple[ParameterSpec, ...]] = ()
    STATE: ClassVar[tuple[str, ...]] = ()
    KIND: ClassVar[str] = "component"
    #: outputs after exit_initialization_mode depend on the inputs (controllers) or not (plant, leader)
    FEEDTHROUGH: ClassVar[bool] = True
    #: "start": a sampled controller, whose outputs after do_step(t, h) are the command computed from the
    #: inputs at t and held over [t, t + h); "end": a continuous-time model, outputs are the values at t + h
    OUTPUTS_AT: ClassVar[str] = "start"

    def __init__(self, name: str, parameters: dict[str, Any] | None = None):
        """Instantiate: validate the parameters and build the variable table (FMI instantiate)."""
        self.name = name
        given = dict(parameters or {})
        known = {p.name for p in self.PARAMETERS}
        for key in given:
            if key not in known:
                raise ScenarioError(f"{name}.{key}", given[key], "unknown parameter")
        self.params: dict[str, Any] = {}
        for spec in self.PARAMETERS:
            raw = given.get(spec.name, spec.default)
            self.params[spec.name] = _check_parameter(spec, raw, f"{name}.")
        self._validate_parameters()
        self.variables: tuple[Variable, ...] = tuple(self._declare())
        self._by_name = {v.name: v for v in self.variables}
        self.inputs = _port_buffers([v for v in self.variables if v.causality == "input"])
        self.outputs = _port_buffers([v for v in self.variables if v.causality == "output"])
        self.time = 0.0
        self._phase = "instantiated"
        #: the named structure the kernels run on (None: a Python component)
        self.kernel_data = self._build()
        self._kernel_fns = None if self.kernel_data is None else dispatch.kernels_of(self.kernel_data)
        self._entry = None

    # --- hooks for subclasses -------------------------------------------------------------------
    def _validate_parameters(self) -> None:
        """Cross-parameter checks (shapes that must agree, radii ordering); raise ScenarioError."""

    def _declare(self) -> list[Variable]:
        raise NotImplementedError

    def _build(self) -> Any:
        """The kernel data of a component that runs on laws (None: :meth:`_initialize` / :meth:`_step`)."""
        return None

    def _failure(self, status: int, t: float, h: float) -> Exception:
        """The error a kernel's non-zero ``status`` stands for, in the step ``[t, t + h]``."""
        return ComponentError(self.name, t, f"failed with status {status}")

    def _initialize(self, t0: float) -> None:
        """Set internal state and initial outputs at t0 from parameters and current inputs."""

    def _step(self, t: float, h: float) -> None:
        raise NotImplementedError

    # --- FMI-style lifecycle ----------------------------------------------------------------------
    def variable(self, name: str) -> Variable:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"component '{self.name}' has no variable '{name}'") from None

    def enter_initialization_mode(self, t0: float = 0.0) -> None:
        self.time = float(t0)
        self._phase = "initialization"

    def exit_initialization_mode(self) -> None:
        if self.kernel_data is None:
            self._initialize(self.time)
        else:
            with kernel.numpy_errors():
                status = self._kernel_fns[0](self.kernel_data, self.time)
            if status:
                raise self._failure(int(status), self.time, 0.0)
        self._phase = "stepping"

    def set_input(self, name: str, value: np.ndarray) -> None:
        """Copy ``value`` into the input buffer ``name`` (shape-checked by broadcasting)."""
        self.inputs[name][...] = value

    def get_output(self, name: str) -> np.ndarray:
        """The current value of output ``name`` (a live view: copy it if you keep it)."""
        return self.outputs[name]

    def step_status(self, t: float, h: float) -> int:
        """:meth:`do_step` as the master's loop calls it: 0; a failure is raised, an unexpected exception
        as a :class:`ComponentError` naming this component and the time."""
        try:
            self.do_step(t, h)
        except QuadfleetError:
            raise
        except Exception as exc:  # noqa: BLE001 - any failure inside a component is reported by name
            raise ComponentError(self.name, t, f"{type(exc).__name__}: {exc}") from exc
        return 0

    def failure(self, status: int, t: float, h: float) -> Exception:
        """The error of a non-zero kernel ``status`` in the step ``[t, t + h]`` (see :meth:`_failure`)."""
        return self._failure(int(status), t, h)

    def do_step(self, t: float, h: float) -> None:
        """Advance from ``t`` to ``t + h`` with the current inputs held constant (FMI doStep)."""
        if self.kernel_data is None:
            self._step(t, h)
        else:
            status = self._run_step(t, h)
            if status:
                raise self._failure(int(status), t, h)
        self.time = t + h

    def _run_step(self, t: float, h: float) -> int:
        """The step kernel on the kernel data. Compiled: through the compiled entry point once it exists
        (numba's argument typing costs ~8 us per call on a structure of ~50 arrays, the call itself ~3 us)."""
        if not kernel.COMPILED:
            with kernel.numpy_errors():
                return self._kernel_fns[1](self.kernel_data, t, h)
        if self._entry is None:
            status = self._kernel_fns[1](self.kernel_data, t, h)
            self._entry = kernel.entry_point(self._kernel_fns[1], (self.kernel_data, t, h))
            return status
        return self._entry(self.kernel_data, t, h)

    def terminate(self) -> None:
        self._phase = "terminated"

    def _state_arrays(self) -> dict[str, Any]:
        if self.kernel_data is None:
            return {k: getattr(self, k) for k in self.STATE}
        return _snapshot(self.kernel_data.state)

    def get_state(self) -> dict[str, Any]:
        """A deep snapshot of the complete internal state, outputs and inputs (FMI getFMUState)."""
        return copy.deepcopy(
            {
                "time": self.time,
                "state": self._state_arrays(),
                "inputs": self.inputs,
                "outputs": self.outputs,
            }
        )

    def set_state(self, snapshot: dict[str, Any]) -> None:
        """Restore a snapshot taken by :meth:`get_state` (FMI setFMUState)."""
        snap = copy.deepcopy(snapshot)
        self.time = snap["time"]
        if self.kernel_data is None:
            for k, v in snap["state"].items():
                setattr(self, k, v)
        else:
            _restore(self.kernel_data.state, snap["state"])
        for k, v in snap["inputs"].items():
            self.inputs[k][...] = v
        for k, v in snap["outputs"].items():
            self.outputs[k][...] = v

    def __deepcopy__(self, memo: dict) -> Component:
        """Deep copy that shares module references instead of trying to copy them, so a component can be
        part of another component's snapshot; a copy builds its own compiled entry point."""
        cls = type(self)
        new = cls.__new__(cls)
        memo[id(self)] = new
        for key, value in self.__dict__.items():
            if key == "_entry":
                new.__dict__[key] = None
            else:
                new.__dict__[key] = value if isinstance(value, types.ModuleType) else copy.deepcopy(value, memo)
        return new

    # --- helpers for subclasses -------------------------------------------------------------------
    @classmethod
    def parameter_defaults(cls) -> dict[str, Any]:
        return {p.name: p.default for p in cls.PARAMETERS}

    def ports(self, tuple_class: type, causality: str, absent: dict[str, np.ndarray] | None = None) -> Any:
        """A named tuple of this component's port buffers (``causality`` "input" or "output").

        Every field of ``tuple_class`` is the buffer of the port of that name; a field without a port
        (a port this configuration does not declare) takes its entry of ``absent`` (an empty array of
        the right dimension, so the kernels' types do not depend on the configuration).
        """
        buffers = self.inputs if causality == "input" else self.outputs
        absent = absent or {}
        values = {}
        for field_name in tuple_class._fields:
            if field_name in buffers:
                values[field_name] = buffers[field_name]
            elif field_name in absent:
                values[field_name] = absent[field_name]
            else:
                raise KeyError(f"{type(self).__name__}: no {causality} '{field_name}' and no placeholder")
        return tuple_class(**values)


def _snapshot(state: Any) -> dict[str, Any]:
    """Copies of a kernel state (a named tuple of arrays, random generators and named tuples), by field."""
    out: dict[str, Any] = {}
    for key, value in state._asdict().items():
        if isinstance(value, np.random.Generator):  # a random stream: its bit generator's state
            out[key] = copy.deepcopy(value.bit_generator.state)
        elif hasattr(value, "_asdict"):
            out[key] = _snapshot(value)
        else:
            out[key] = np.array(value)
    return out


def _restore(state: Any, snapshot: dict[str, Any]) -> None:
    """Write a :func:`_snapshot` back into the kernel state's arrays (in place)."""
    for key, value in snapshot.items():
        target = getattr(state, key)
        if isinstance(target, np.random.Generator):
            target.bit_generator.state = value
        elif hasattr(target, "_asdict"):
            _restore(target, value)
        else:
            target[...] = value


def _port_buffers(variables: list[Variable]) -> dict[str, np.ndarray]:
    """Arrays for the ports, initialised to their start values. The 8-byte ones (float64, int64) are views
    of one contiguous block of words in declaration order, so a component's outputs are one run of
    memory (one copy for the log, for a snapshot)."""
    wide = [v for v in variables if np.dtype(v.dtype).itemsize == 8]
    block = np.zeros(sum(v.size for v in wide))
    out: dict[str, np.ndarray] = {}
    at = 0
    for v in variables:
        if np.dtype(v.dtype).itemsize == 8:
            buf = block[at : at + v.size].view(v.dtype).reshape(v.shape)
            at += v.size
        else:
            buf = np.zeros(v.shape, dtype=v.dtype)
        if v.start is not None:
            buf[...] = v.start
        out[v.name] = buf
    return out


def var(
    name: str,
    causality: Causality,
    shape: tuple[int, ...],
    unit: str,
    description: str,
    start: Any = 0.0,
    variability: Variability | None = None,
    dtype: str = "float64",
    required: bool = True,
) -> Variable:
    """Shorthand for :class:`Variable` with the usual variability for each causality."""
    if variability is None:
        variability = "continuous" if causality in ("input", "output", "local") else "fixed"
        if dtype != "float64":
            variability = "discrete"
    return Variable(name, causality, variability, tuple(shape), unit, start, description, dtype, required)

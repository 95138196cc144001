"""Master algorithm: Gauss-Seidel vs Jacobi on a two-component toy, multi-rate schedule, connection checks."""

from __future__ import annotations

import numpy as np
import pytest

from quadfleet.components.interface import Component, ParameterSpec, var
from quadfleet.cosim.master import Master
from quadfleet.cosim.system import Connection, SystemDescription, check_system
from quadfleet.errors import ComponentError, ConnectionError_


class Integrator(Component):
    """x' = u (exact for constant u): a continuous model whose outputs are at t + h."""

    PARAMETERS = (ParameterSpec("x0", 0.0, "m", "initial value"),)
    STATE = ("x",)
    FEEDTHROUGH = False
    OUTPUTS_AT = "end"

    def _declare(self):
        return [
            var("u", "input", (), "m/s", "rate"),
            var("x", "output", (), "m", "state"),
            var("calls", "output", (), "1", "do_step calls", dtype="int64"),
        ]

    def _initialize(self, t0):
        self.x = self.params["x0"]
        self.outputs["x"][...] = self.x

    def _step(self, t, h):
        self.x = self.x + h * float(self.inputs["u"])
        self.outputs["x"][...] = self.x
        self.outputs["calls"][...] += 1


class Gain(Component):
    """u = -k x, a sampled controller (outputs at the sample time)."""

    PARAMETERS = (ParameterSpec("k", 1.0, "1/s", "gain"),)

    def _declare(self):
        return [var("x", "input", (), "m", "measured"), var("u", "output", (), "m/s", "command")]

    def _initialize(self, t0):
        self.outputs["u"][...] = -self.params["k"] * self.inputs["x"]

    def _step(self, t, h):
        self.outputs["u"][...] = -self.params["k"] * self.inputs["x"]


class Failing(Gain):
    def _step(self, t, h):
        if t >= 0.25:
            raise RuntimeError("boom")
        super()._step(t, h)


def toy(scheme: str, order=("ctrl", "plant"), rates=None, ctrl_cls=Gain, k=1.0):
    comps = {"plant": Integrator("plant", {"x0": 1.0}), "ctrl": ctrl_cls("ctrl", {"k": k})}
    conns = [Connection("plant.x", "ctrl.x"), Connection("ctrl.u", "plant.u")]
    return SystemDescription(comps, conns, step=0.1, scheme=scheme, order=list(order), rates=rates or {})


def trajectory(system, n=5):
    m = Master(system)
    m.initialize(0.0)
    xs = [float(system.components["plant"].outputs["x"])]
    for _ in range(n):
        m.step()
        xs.append(float(system.components["plant"].outputs["x"]))
    return np.array(xs)


def test_gauss_seidel_has_no_exchange_delay():
    # x_{k+1} = x_k - h k x_k  =  0.9^k
    xs = trajectory(toy("gauss-seidel"))
    np.testing.assert_allclose(xs, 0.9 ** np.arange(6), rtol=0, atol=1e-15)


def test_jacobi_adds_one_step_delay():
    # plant uses u computed at the previous point: x_{k+1} = x_k - h x_{k-1}, with u_{-1} = u_0 = -x_0
    xs = trajectory(toy("jacobi"))
    expected = [1.0, 0.9]
    for _ in range(4):
        expected.append(expected[-1] - 0.1 * expected[-2])
    np.testing.assert_allclose(xs, expected, rtol=0, atol=1e-15)
    # and it differs from Gauss-Seidel from the second step on
    assert not np.allclose(xs[2:], 0.9 ** np.arange(2, 6))


def test_gauss_seidel_plant_first_is_also_delay_free():
    # plant first: it integrates the command the controller computed from the plant's newest output
    np.testing.assert_allclose(
        trajectory(toy("gauss-seidel", order=("plant", "ctrl"))), 0.9 ** np.arange(6), rtol=0, atol=1e-15
    )


def test_multirate_schedule():
    system = toy("gauss-seidel", rates={"ctrl": 3})
    m = Master(system)
    m.initialize(0.0)
    stepped = [m.step() for _ in range(7)]
    assert [("ctrl" in s) for s in stepped] == [True, False, False, True, False, False, True]
    assert all("plant" in s for s in stepped)
    assert m.last_step("ctrl") == pytest.approx((0.6, 0.3))
    assert int(system.components["plant"].outputs["calls"]) == 7
    # command held for three plant steps: x after 3 steps = 1 - 3*0.1*1
    m2 = Master(toy("gauss-seidel", rates={"ctrl": 3}))
    m2.initialize(0.0)
    for _ in range(3):
        m2.step()
    assert float(m2.components["plant"].outputs["x"]) == pytest.approx(0.7, abs=1e-15)


def test_plant_multirate_step_size():
    system = toy("gauss-seidel", rates={"plant": 2})
    m = Master(system)
    m.initialize(0.0)
    m.step()
    assert m.last_step("plant") == pytest.approx((0.0, 0.2))


@pytest.mark.parametrize(
    "conns, message",
    [
        ([Connection("plant.x", "ctrl.x"), Connection("ctrl.u", "plantx.u")], "unknown component 'plantx'"),
        ([Connection("plant.x", "ctrl.x"), Connection("ctrl.v", "plant.u")], "has no variable 'v'"),
        ([Connection("plant.x", "ctrl.x")], "input 'plant.u' is not connected"),
        ([Connection("plant.x", "ctrl.x"), Connection("plant.x", "plant.u")], "unit mismatch 'm' -> 'm/s'"),
        (
            [Connection("plant.x", "ctrl.x"), Connection("ctrl.u", "plant.u"), Connection("ctrl.u", "plant.u")],
            "already written",
        ),
        ([Connection("ctrl.x", "plant.x")], "is a input, not an output"),
    ],
)
def test_connection_validation(conns, message):
    comps = {"plant": Integrator("plant"), "ctrl": Gain("ctrl")}
    with pytest.raises(ConnectionError_, match=message):
        check_system(SystemDescription(comps, conns, step=0.1, order=["plant", "ctrl"]))


class Vec(Component):
    FEEDTHROUGH = False

    def _declare(self):
        return [
            var("a", "input", (2, 3), "m", "in"),
            var("b", "output", (2, 3), "m", "out"),
            var("c", "output", (3,), "m", "row"),
        ]

    def _step(self, t, h):
        self.outputs["b"][...] = self.inputs["a"] + 1


def test_slices_shapes_and_partial_coverage():
    comps = {"src": Vec("src"), "dst": Vec("dst")}
    ok = [Connection("src.b", "src.a"), Connection("src.c", "dst.a[0]"), Connection("src.b[1]", "dst.a[1, 0:3]")]
    check_system(SystemDescription(comps, ok, step=0.1, order=["src", "dst"]))
    partial = [Connection("src.b", "src.a"), Connection("src.c", "dst.a[0]")]
    with pytest.raises(ConnectionError_, match="only partly connected"):
        check_system(SystemDescription(comps, partial, step=0.1, order=["src", "dst"]))
    wrong = [Connection("src.b", "src.a"), Connection("src.b", "dst.a[0]")]
    with pytest.raises(ConnectionError_, match=r"shape mismatch \(2, 3\) -> \(3,\)"):
        check_system(SystemDescription(comps, wrong, step=0.1, order=["src", "dst"]))


def test_slice_transfer_values():
    comps = {"src": Vec("src"), "dst": Vec("dst")}
    conns = [Connection("src.b", "src.a"), Connection("src.c", "dst.a[0]"), Connection("src.b[1]", "dst.a[1]")]
    m = Master(SystemDescription(comps, conns, step=0.1, order=["src", "dst"]))
    m.initialize()
    comps["src"].outputs["c"][...] = [7, 8, 9]
    comps["src"].outputs["b"][...] = np.arange(6).reshape(2, 3)
    m.step()
    np.testing.assert_array_equal(comps["dst"].inputs["a"], [[7, 8, 9], [4, 5, 6]])
    # src stepped first (Gauss-Seidel): dst sees its newest b = a + 1


def test_component_error_names_component_and_time():
    m = Master(toy("gauss-seidel", ctrl_cls=Failing))
    m.initialize()
    with pytest.raises(ComponentError, match=r"component 'ctrl' failed at t = 0.3000"):
        for _ in range(10):
            m.step()


def test_state_snapshot_restore_reproduces():
    system = toy("gauss-seidel")
    m = Master(system)
    m.initialize()
    m.step()
    snap = {n: c.get_state() for n, c in system.components.items()}
    k = m.k
    m.step()
    m.step()
    after = float(system.components["plant"].outputs["x"])
    for n, c in system.components.items():
        c.set_state(snap[n])
    m.k = k
    m.step()
    m.step()
    assert float(system.components["plant"].outputs["x"]) == after


class WithOptional(Gain):
    """A controller with an optional input (unconnected: keeps its start value)."""

    def _declare(self):
        return super()._declare() + [var("bias", "input", (), "m/s", "optional offset", start=0.5, required=False)]

    def _step(self, t, h):
        self.outputs["u"][...] = -self.params["k"] * self.inputs["x"] + self.inputs["bias"]


def test_optional_input_may_stay_unconnected():
    system = toy("gauss-seidel", ctrl_cls=WithOptional)
    m = Master(system)
    m.initialize()
    m.step()
    assert float(system.components["plant"].outputs["x"]) == pytest.approx(1.0 + 0.1 * (-1.0 + 0.5))
    # a required input is still an error when unconnected
    comps = {"plant": Integrator("plant"), "ctrl": WithOptional("ctrl")}
    with pytest.raises(ConnectionError_, match="input 'ctrl.x' is not connected"):
        check_system(SystemDescription(comps, [Connection("ctrl.u", "plant.u")], step=0.1, order=["plant", "ctrl"]))


# --- the master against a plain reading of its semantics ---------------------------------------------


class PlainMaster:
    """The master algorithm written plainly from its definition, as an oracle: at point k the due
    components (k % rate == 0) copy their connected inputs (Gauss-Seidel: each just before it steps;
    Jacobi: all before any steps) and step over [t_k, t_k + rate h]. Initialisation: components without
    feedthrough exit first, then the others in order, each after copying its inputs."""

    def __init__(self, system: SystemDescription):
        self.system = system
        self.pairs = check_system(system)
        self.comps = system.components
        self.order = list(system.order)
        self.rates = {n: int(system.rates.get(n, 1)) for n in self.order}
        self.h = float(system.step)
        self.k = 0

    def _copy_inputs(self, name: str) -> None:
        for src, dst in self.pairs:
            if dst.component == name:
                value = self.comps[src.component].outputs[src.variable][src.index]
                self.comps[name].inputs[dst.variable][dst.index] = value

    def initialize(self, t0: float = 0.0) -> None:
        for name in self.order:
            self.comps[name].enter_initialization_mode(t0)
        first = [n for n in self.order if not getattr(self.comps[n], "FEEDTHROUGH", True)]
        for name in first + [n for n in self.order if n not in first]:
            self._copy_inputs(name)
            self.comps[name].exit_initialization_mode()

    @property
    def time(self) -> float:
        return self.k * self.h

    def step(self) -> list[str]:
        k, t = self.k, self.k * self.h
        due = [n for n in self.order if k % self.rates[n] == 0]
        if self.system.scheme == "jacobi":
            for name in due:
                self._copy_inputs(name)
        for name in due:
            if self.system.scheme != "jacobi":
                self._copy_inputs(name)
            self.comps[name].do_step(t, self.rates[name] * self.h)
        self.k = k + 1
        return due


class Counter(Component):
    """Counts its steps (an int64 output, fed to a float input) and echoes a float input as a (3,) row."""

    FEEDTHROUGH = False
    OUTPUTS_AT = "end"

    def _declare(self):
        return [
            var("level", "input", (), "m", "level"),
            var("n", "output", (), "1", "steps", dtype="int64"),
            var("row", "output", (3,), "m", "level, level^2, -level"),
        ]

    def _step(self, t, h):
        x = float(self.inputs["level"])
        self.outputs["n"][...] += 1
        self.outputs["row"][...] = (x, x * x, -x)


class Mixer(Component):
    """u = -k x + 0.01 n + row[1] (a controller fed by an int64 output and a slice)."""

    PARAMETERS = (ParameterSpec("k", 1.0, "1/s", "gain"),)

    def _declare(self):
        return [
            var("x", "input", (), "m", "measured"),
            var("n", "input", (), "1", "counter", dtype="int64"),
            var("r", "input", (2,), "m", "two entries of the counter's row"),
            var("u", "output", (), "m/s", "command"),
        ]

    def _law(self):
        return -self.params["k"] * self.inputs["x"] + 0.01 * self.inputs["n"] + self.inputs["r"][1]

    def _initialize(self, t0):
        self.outputs["u"][...] = self._law()

    def _step(self, t, h):
        self.outputs["u"][...] = self._law()


def three_component_system(scheme, rates, order=("ctrl", "plant", "counter")):
    comps = {
        "plant": Integrator("plant", {"x0": 1.0}),
        "ctrl": Mixer("ctrl", {"k": 2.0}),
        "counter": Counter("counter"),
    }
    conns = [
        Connection("plant.x", "ctrl.x"),
        Connection("counter.n", "ctrl.n"),  # an int64 connection
        Connection("counter.row[1:3]", "ctrl.r"),
        Connection("ctrl.u", "plant.u"),
        Connection("plant.x", "counter.level"),
    ]
    return SystemDescription(comps, conns, step=0.05, scheme=scheme, order=list(order), rates=rates)


def snapshot_bytes(system):
    return b"".join(
        a.tobytes() for name in sorted(system.components) for a in system.components[name].outputs.values()
    ) + b"".join(a.tobytes() for name in sorted(system.components) for a in system.components[name].inputs.values())


@pytest.mark.parametrize("scheme", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize(
    "rates, order",
    [
        ({}, ("ctrl", "plant", "counter")),
        ({"ctrl": 3, "counter": 2}, ("ctrl", "plant", "counter")),
        ({"plant": 2, "counter": 5}, ("counter", "plant", "ctrl")),
    ],
)
def test_the_master_equals_the_plain_algorithm(scheme, rates, order):
    fast_sys, plain_sys = three_component_system(scheme, rates, order), three_component_system(scheme, rates, order)
    fast, plain = Master(fast_sys), PlainMaster(plain_sys)
    fast.initialize(0.0)
    plain.initialize(0.0)
    assert snapshot_bytes(fast_sys) == snapshot_bytes(plain_sys)
    for _ in range(47):
        assert fast.step() == plain.step()
        assert snapshot_bytes(fast_sys) == snapshot_bytes(plain_sys)  # every input and output, bit for bit
        assert fast.time == plain.time
    r = int(rates.get("counter", 1))
    assert int(fast_sys.components["counter"].outputs["n"]) == (47 + r - 1) // r  # due at k = 0, r, 2 r, ...


def test_a_connection_between_value_types_is_refused_before_the_run():
    class IntIn(Gain):
        def _declare(self):
            return [var("x", "input", (), "m", "measured", dtype="int64"), var("u", "output", (), "m/s", "command")]

    comps = {"plant": Integrator("plant"), "ctrl": IntIn("ctrl")}
    conns = [Connection("plant.x", "ctrl.x"), Connection("ctrl.u", "plant.u")]
    with pytest.raises(ConnectionError_, match=r"plant.x -> ctrl.x: float64 into int64"):
        Master(SystemDescription(comps, conns, step=0.1, order=["ctrl", "plant"]))


def test_the_step_calls_the_components_current_do_step():
    # benchmarks/bench_components.py wraps do_step after building the master: the wrapper must be called
    system = toy("gauss-seidel")
    m = Master(system)
    m.initialize()
    calls = []
    plant = system.components["plant"]
    inner = plant.do_step
    plant.do_step = lambda t, h: (calls.append((t, h)), inner(t, h))
    m.step()
    m.step()
    assert calls == [(0.0, 0.1), (0.1, 0.1)]

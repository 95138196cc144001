"""Fault models wired into the system from ``[faults.*]``: placement, effect, determinism, errors."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from quadfleet.cosim.builder import build_system
from quadfleet.cosim.runner import run_scenario
from quadfleet.errors import ScenarioError
from quadfleet.runlog.reader import read_log
from quadfleet.scenarios.loader import load_scenario


def test_no_faults_builds_the_plain_system():
    system = build_system(load_scenario("paper-sim1"))
    assert set(system.components) == {"leader", "plant", "outer", "inner"}


def test_sensor_sits_between_plant_and_controllers():
    sc = load_scenario("paper-sim1", ["faults.sensing.position_noise=0.01", "faults.sensing.delay_steps=3"])
    system = build_system(sc)
    assert system.order.index("sensor") < system.order.index("outer")
    sources = {c.target: c.source for c in system.connections}
    assert sources["outer.position"] == "sensor.position"
    assert sources["inner.quaternion"] == "sensor.quaternion"
    assert sources["sensor.true_position"] == "plant.position"


def test_actuators_sit_between_controllers_and_plant():
    sc = load_scenario("paper-sim1", ["faults.actuation.thrust_max=20.0"])
    system = build_system(sc)
    assert system.order.index("inner") < system.order.index("actuators") < system.order.index("plant")
    sources = {c.target: c.source for c in system.connections}
    assert sources["plant.thrust_vector"] == "actuators.thrust_vector"
    assert sources["actuators.commanded_thrust_vector"] == "outer.thrust_vector"
    assert sources["plant.torque"] == "actuators.torque"


def _run(tmp_path, name, overrides):
    out = tmp_path / f"{name}.mcap"
    res = run_scenario(load_scenario("paper-sim1", ["duration=0.5", *overrides]), out, handle_signals=False)
    assert res.status == "completed", res.reason
    return out


def test_measurement_noise_and_saturation_in_the_log(tmp_path):
    out = _run(
        tmp_path, "f", ["faults.sensing.position_noise=0.02", "faults.actuation.thrust_max=20.0", "log.content=full"]
    )
    log = read_log(
        out,
        {
            "/signals/plant": ("position",),
            "/signals/sensor": ("position",),
            "/signals/actuators": ("thrust_vector",),
            "/signals/outer": ("thrust_vector",),
        },
    )
    true_p = log.series["/signals/plant"]
    meas = log.series["/signals/sensor"]
    # the sensor's sample at t_k is the plant state at t_k plus noise
    idx = np.searchsorted(true_p.t_ns, meas.t_ns)
    noise = meas["position"] - true_p["position"][idx]
    assert abs(noise.std() - 0.02) < 0.002 and abs(noise.mean()) < 0.002
    applied = np.linalg.norm(log.series["/signals/actuators"]["thrust_vector"], axis=-1)
    commanded = np.linalg.norm(log.series["/signals/outer"]["thrust_vector"], axis=-1)
    assert applied.max() <= 20.0 + 1e-9 and commanded.max() > 100.0  # the first-step spike is clipped


def test_faults_on_are_deterministic(tmp_path):
    ov = [
        "faults.sensing.position_noise=0.02",
        "faults.sensing.attitude_noise=0.001",
        "faults.actuation.motor_time_constant=0.02",
    ]
    a = hashlib.sha256(_run(tmp_path, "a", ov).read_bytes()).hexdigest()
    b = hashlib.sha256(_run(tmp_path, "b", ov).read_bytes()).hexdigest()
    assert a == b
    c = hashlib.sha256(_run(tmp_path, "c", [*ov, "seed=1"]).read_bytes()).hexdigest()
    assert c != a  # the noise streams follow the scenario seed


def test_fault_errors_name_the_scenario_field():
    with pytest.raises(ScenarioError) as info:
        build_system(load_scenario("paper-sim1", ["faults.sensing.position_noise=-1"]))
    assert info.value.field == "faults.sensing.position_noise"
    with pytest.raises(ScenarioError, match="unknown scenario key"):
        load_scenario("paper-sim1", ["faults.weather.wind=1"])

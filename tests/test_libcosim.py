"""An independent master: the exported FMI 2.0 system run by libcosim (OSP) from our SSP matches our master.

``quadfleet.cosim.ssp`` writes the package (SSD, SSV parameter sets, FMUs); libcosim loads it with its own
SSP parser and FMI importer (``quadfleet.cosim.libcosim_run``, in a child process). Its fixed-step
algorithm steps every FMU from the previous communication point's outputs, i.e. our
``timing.scheme = "jacobi"`` (mapping in the ``libcosim_run`` docstring), so it is compared with our master
configured that way; against our Gauss-Seidel run it must differ (the controllers then see no delay). The
horizon is short to keep the test fast; ``benchmarks/bench_fmu.py --libcosim 10`` runs 10 s.
Values are not the defaults (a gain, the leader's velocity, an initial position), so a parameter set that
libcosim did not apply would show.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import libcosim_run

from quadfleet.cosim.builder import build_system, fmu_export_name, fmu_path
from quadfleet.cosim.master import Master
from quadfleet.cosim.ssp import scenario_fmus, write_ssp
from quadfleet.scenarios.loader import load_scenario

REASON = libcosim_run.available()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"libcosim cross-check skipped: {REASON}")

STATE = ["position", "velocity", "quaternion", "angular_velocity"]
RECORD = {"plant": STATE, "outer": ["thrust_vector"], "leader": ["leader_position"]}
CHANGED = [
    "outer.k1=0.08",
    "inner.k3=2.0",
    "leader.velocity=[0.0, 2.0, 0.4]",
    "fleet.initial_position=[[-0.2, 0.1, 0.1], [0.45, 5.2, 2.8], [1.0, 8.5, 8.5], [0.25, 4.5, 6.5], "
    "[0.85, 13.5, 10.5], [0.75, 1.5, -1.2]]",
]


def ours(sc: dict, steps: int) -> dict[str, np.ndarray]:
    """Our master on the native system: the recorded outputs after each step."""
    system = build_system(sc)
    master = Master(system)
    rows: dict[str, list] = {f"{c}.{v}": [] for c, names in RECORD.items() for v in names}
    master.initialize(0.0)
    for _ in range(steps):
        master.step()
        for key in rows:
            comp, var = key.split(".")
            rows[key].append(system.components[comp].outputs[var].copy())
    master.terminate()
    return {k: np.stack(v) for k, v in rows.items()}


def _max_diff(a: dict, b: dict, keys) -> float:
    return max(float(np.max(np.abs(a[k] - b[k]))) for k in keys)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    steps = 150
    sc = load_scenario(None, [f"duration={steps * 0.001}", "timing.scheme=jacobi", *CHANGED])
    system, fmus = scenario_fmus(sc)
    ssp = write_ssp(system, fmus, tmp_path_factory.mktemp("libcosim") / "system.ssp", "cross-check")
    lc = libcosim_run.run_ssp_subprocess(ssp, steps, 0.001, RECORD)
    gs = load_scenario(None, [f"duration={steps * 0.001}", "timing.scheme=gauss-seidel", *CHANGED])
    return {"libcosim": lc, "jacobi": ours(sc, steps), "gauss-seidel": ours(gs, steps), "steps": steps}


def test_libcosim_matches_our_jacobi_master(runs):
    lc, jac = runs["libcosim"], runs["jacobi"]
    assert lc["plant.position"].shape == (runs["steps"], 6, 3)
    assert np.allclose(lc["t"], np.arange(1, runs["steps"] + 1) * 0.001)
    keys = [f"plant.{v}" for v in STATE]
    assert _max_diff(lc, jac, keys) <= 1e-9  # observed ~1e-14: the time arguments k*1e6/1e9 vs k*0.001
    assert _max_diff(lc, jac, ["outer.thrust_vector", "leader.leader_position"]) <= 1e-8
    assert lc["plant.position"][0, 0, 0] != -0.1  # libcosim ran the scenario's initial position, not the default
    moved = np.max(np.abs(lc["plant.velocity"][-1] - lc["plant.velocity"][0]))
    assert moved > 0.01


def test_libcosim_is_not_gauss_seidel(runs):
    """The scheme matters: our Gauss-Seidel run (no exchange delay) differs from libcosim by far more."""
    keys = [f"plant.{v}" for v in STATE]
    assert _max_diff(runs["libcosim"], runs["gauss-seidel"], keys) > 1e-6


def test_libcosim_applies_the_parameter_sets(tmp_path):
    """FMUs exported with the default values; the scenario's gains reach them only through the SSV files."""
    steps = 60
    sc = load_scenario(None, [f"duration={steps * 0.001}", "timing.scheme=jacobi", "outer.k1=0.3", "inner.k4=1.5"])
    system, _ = scenario_fmus(sc)
    defaults = {role: fmu_path(fmu_export_name(sc, role), 2, system.components[role].params) for role in system.order}
    ssp = write_ssp(system, defaults, tmp_path / "defaults.ssp", "parameter-sets")
    lc = libcosim_run.run_ssp_subprocess(ssp, steps, 0.001, RECORD)
    mine = ours(sc, steps)
    assert _max_diff(lc, mine, ["outer.thrust_vector"] + [f"plant.{v}" for v in STATE]) <= 1e-9
    default_run = ours(load_scenario(None, [f"duration={steps * 0.001}", "timing.scheme=jacobi"]), steps)
    assert _max_diff(lc, default_run, ["outer.thrust_vector"]) > 1e-3  # k1 = 0.3 did change the command

"""Backend per component (native | fmu2 | fmu3) chosen in the scenario; all-FMU runs give the native log.

``plant.backend``, ``leader.backend``, ``outer.backend`` / ``inner.backend`` (stored as
``controllers.<method>.<loop>.backend``) pick the implementation of each component. paper-sim1 run
entirely through FMI 3.0 FMUs, and entirely through FMI 2.0 FMUs, must write the same ``/signals`` and
``/vehicles`` messages as the native run: the FMUs run the same Python code on the same doubles and FMI
passes doubles unchanged, so the messages are identical (what differs: the log's metadata, i.e. the
scenario TOML with its backend keys and the schema titles naming ``FmuComponent``). Errors inside an FMU
reach the user as clear messages: a rejected parameter is a ScenarioError naming it (exit code 2, no
log), a failed step an error status the master reports with the component, the time and the reason.
"""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from helpers.log_compare import compare_topic, signal_messages, topics

from quadfleet.cli.main import main
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.cosim.builder import backend_of, build_system, resolved_scenario
from quadfleet.cosim.fmu_component import FmuComponent
from quadfleet.cosim.runner import run_scenario
from quadfleet.errors import ScenarioError
from quadfleet.fmus.build import build_fmu
from quadfleet.scenarios.loader import load_scenario

ROLES = ("plant", "leader", "outer", "inner")


def _all(backend: str) -> list[str]:
    return [f"{role}.backend={backend}" for role in ROLES]


def _close(system) -> None:
    for comp in system.components.values():
        comp.terminate()


# --- scenario keys --------------------------------------------------------------------------------------
def test_backend_keys_and_aliases():
    sc = load_scenario(None, ["leader.backend=fmu3", "outer.backend=fmu2", "inner.backend=fmu3"])
    assert sc["leader"]["backend"] == "fmu3"
    assert sc["controllers"]["aftntsc"]["outer"]["backend"] == "fmu2"  # the outer.X alias
    assert [backend_of(sc, r) for r in ROLES] == ["native", "fmu3", "fmu2", "fmu3"]
    default = load_scenario(None)
    assert [backend_of(default, r) for r in ROLES] == ["native"] * 4
    sc = load_scenario(None, ["method=ftc", "outer.backend=fmu3"])  # alias follows the active method
    assert sc["controllers"]["ftc"]["outer"]["backend"] == "fmu3" and backend_of(sc, "outer") == "fmu3"


@pytest.mark.parametrize(
    "override, field",
    [
        ("leader.backend=fmu4", "leader.backend"),
        ("plant.backend=FMU2", "plant.backend"),
        ("outer.backend=native2", "controllers.aftntsc.outer.backend"),
        ("inner.backend=1", "controllers.aftntsc.inner.backend"),
    ],
)
def test_bad_backend_names_the_field(override, field):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(None, [override])
    assert exc.value.field == field and "native, fmu2, fmu3" in exc.value.reason


def test_builder_instantiates_the_chosen_backends():
    sc = load_scenario(None, ["duration=0.01", "leader.backend=fmu2", "outer.backend=fmu3"])
    system = build_system(sc)
    try:
        kinds = {name: type(c).__name__ for name, c in system.components.items()}
        assert kinds == {
            "leader": "FmuComponent",
            "plant": "QuadrotorPlant",
            "outer": "FmuComponent",
            "inner": "InnerAftntsc",
        }
        assert system.components["leader"].fmi_version == 2 and system.components["outer"].fmi_version == 3
        # backend is popped before instantiation (no "unknown parameter"), and kept in the resolved scenario
        assert "backend" not in system.components["outer"].params
        resolved = resolved_scenario(sc, system)["controllers"]["aftntsc"]["outer"]
        assert resolved["backend"] == "fmu3" and resolved["k1"] == 0.05
    finally:
        _close(system)


# --- same log ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """paper-sim1 for 0.5 s: native, all FMI 2.0, all FMI 3.0 (one log each)."""
    folder = tmp_path_factory.mktemp("backends")
    out = {}
    for backend in ("native", "fmu2", "fmu3"):
        sc = load_scenario(None, ["duration=0.5", *_all(backend)])
        result = run_scenario(sc, folder / f"{backend}.mcap", handle_signals=False)
        assert result.status == "completed", result.reason
        out[backend] = result.log_path
    with pytest.MonkeyPatch.context() as mp:  # the default native step path: the numba kernels
        mp.setenv("QUADFLEET_NUMBA", "auto")
        result = run_scenario(load_scenario(None, ["duration=0.5"]), folder / "kernels.mcap", handle_signals=False)
        assert result.status == "completed", result.reason
        out["kernels"] = result.log_path
        sc = load_scenario(None, ["duration=0.5", *_all("fmu3")])
        result = run_scenario(sc, folder / "fmu3_kernels.mcap", handle_signals=False)
        assert result.status == "completed", result.reason
        out["fmu3_kernels"] = result.log_path
    return out


def test_fmus_run_the_kernels_bit_for_bit_like_native(logs):
    """The FMUs run their bundled laws as the native components do (their sources are kept in a persistent
    folder, so numba's cache outlives any extraction): the native log, exactly."""
    pytest.importorskip("numba")
    for topic in ("/signals/plant", "/signals/leader", "/signals/outer", "/signals/inner", "/detail/outer"):
        assert compare_topic(logs["kernels"], logs["fmu3_kernels"], topic).max_abs == 0.0, topic
    assert compare_topic(logs["kernels"], logs["fmu3"], "/signals/plant").max_abs == 0.0


def test_fmus_match_the_default_kernel_path_to_rounding(logs):
    """Native components on the numba kernels (the default) vs the FMUs' numpy path: equal to rounding."""
    pytest.importorskip("numba")
    for topic in ("/signals/plant", "/signals/outer", "/signals/inner"):
        diff = compare_topic(logs["kernels"], logs["fmu3"], topic)
        assert diff.messages >= 500  # the controllers' sampled outputs: one message fewer
        assert diff.max_abs <= 1e-9, topic
    assert compare_topic(logs["kernels"], logs["fmu3"], "/signals/plant").max_abs <= 1e-12


@pytest.mark.parametrize("backend", ["fmu2", "fmu3"])
def test_all_fmu_run_writes_the_native_log(logs, backend):
    native, fmu = logs["native"], logs[backend]
    assert topics(native) == topics(fmu)  # same topics, same message counts
    plant = compare_topic(native, fmu, "/signals/plant")
    assert plant.messages == 501  # t = 0, 0.001, ..., 0.5
    assert plant.max_abs <= 1e-9
    assert plant.max_abs == 0.0  # in fact bit-identical (the same code on the same doubles)
    for topic in ("/signals/leader", "/signals/outer", "/signals/inner", "/detail/outer", "/detail/inner"):
        assert compare_topic(native, fmu, topic).max_abs == 0.0, topic
    p = signal_messages(fmu, "/signals/plant")
    assert p[-1]["t"] == pytest.approx(0.5)
    moved = np.abs(np.array(p[-1]["position"]) - np.array(p[0]["position"])).max()
    assert moved > 0.01  # the fleet did move: the comparison is not of constants


# --- errors across the FMI boundary ------------------------------------------------------------------
@pytest.mark.parametrize("version", [2, 3])
def test_fmu_rejects_a_bad_gain_in_the_components_words(version):
    path = build_fmu("outer_aftntsc", fmi_version=version)
    with pytest.raises(ScenarioError) as native:
        OuterAftntsc("outer", {"k1": -1.0})
    with pytest.raises(ScenarioError) as through_fmu:
        FmuComponent("outer", path, {"k1": -1.0})
    assert through_fmu.value.field == "outer.k1"
    assert str(through_fmu.value) == str(native.value)
    with pytest.raises(ScenarioError, match=r"outer\.mu .*n_max"):  # a cross-check of the component
        FmuComponent("outer", path, {"mu": 30.0})


@pytest.mark.parametrize("backend", ["fmu2", "fmu3"])
def test_cli_bad_gain_in_an_fmu_is_bad_input(tmp_path, backend):
    out = tmp_path / "bad.mcap"
    res = CliRunner().invoke(
        main, ["run", "--set", f"outer.backend={backend}", "--set", "outer.k1=-1", "-q", "-o", str(out)]
    )
    assert res.exit_code == 2
    assert "error: outer.k1 = -1.0: must be >= 0.0" in res.output
    assert not out.exists()  # rejected before the log was opened


@pytest.mark.parametrize("backend", ["fmu2", "fmu3"])
def test_failed_fmu_step_stops_the_run_with_a_clear_message(tmp_path, backend):
    """An FMU that fails in doStep (here tau < h, which the outer loop only detects when it steps) stops
    the run with the FMU's message: Error from doStep (FMI 2.0 and 3.0). The scenario checks refuse
    tau < h before any run (``scenarios.checks``), so the run is given the scenario with the check bypassed."""
    res = CliRunner().invoke(
        main, ["run", "--set", f"outer.backend={backend}", "--set", "outer.tau=0.0005", "-q", "-o", str(tmp_path / "x")]
    )
    assert res.exit_code == 2 and "outer.tau" in res.stderr and not (tmp_path / "x").exists()
    out = tmp_path / "failed.mcap"
    sc = load_scenario(None, [f"outer.backend={backend}", "duration=0.05"])
    sc["controllers"]["aftntsc"]["outer"]["tau"] = 0.0005
    result = run_scenario(sc, out)
    assert result.exit_code == 1 and result.status == "component_error"
    expected = (
        "component 'outer' failed at t = 0.000000 s: step h = 0.001 s exceeds the filter time "
        "constant tau = 0.0005 s (FMU doStep -> error)"
    )
    assert expected in result.reason
    events = signal_messages(out, "/events")
    assert events[-1]["name"] == "component_error" and "exceeds the filter time constant" in events[-1]["message"]

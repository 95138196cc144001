"""One run: scenario -> system -> master loop -> MCAP log, with monitoring, signals and a clean finish.

Every check of user input (scenario, output path, component parameters, connections) happens before
the log file is opened, so bad input leaves no file behind. Once the log is open it is finished on every
exit path (success, divergence, component error, SIGINT/SIGTERM, unexpected exception) with the run
status in its ``run`` metadata and an ``/events`` message.
"""

from __future__ import annotations

import functools
import signal
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import quadfleet
from quadfleet.components import jit
from quadfleet.cosim import compiled_loop, staging
from quadfleet.cosim.builder import build_system, internals, resolved_scenario
from quadfleet.cosim.master import Master
from quadfleet.cosim.safety import SafetyMonitor
from quadfleet.errors import ComponentError, DivergenceError, ScenarioError
from quadfleet.runlog import foxglove
from quadfleet.runlog.recorder import COMPACT_SIGNALS, RunLog
from quadfleet.scenarios.loader import dumps

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143}


@dataclass
class RunResult:
    status: str  # completed | diverged | component_error | interrupted
    reason: str
    t_end: float
    steps: int
    wall_time: float
    log_path: Path
    exit_code: int
    #: the time the divergence or component error names: for a divergence inside a step (the plant's
    #: health check) the end of the failing (sub-)step, after ``t_end``; for the safety monitor
    #: ``t_end`` itself (the crash is in the last completed state); ``None`` if the run did not fail
    failed_at: float | None = None

    @property
    def real_time_factor(self) -> float:
        return self.t_end / self.wall_time if self.wall_time > 0 else float("inf")


#: the libraries whose versions every log records (``software`` metadata), by distribution name
LIBRARIES = ("numpy", "scipy", "numba", "mcap", "zstandard", "lz4", "orjson", "zlib-ng", "fmpy", "pythonfmu",
             "pythonfmu3", "matplotlib", "click")  # fmt: skip


@functools.lru_cache(maxsize=1)
def software_versions() -> dict[str, str]:
    """quadfleet's version, every library's (without importing them: start-up), Python's, the step path
    and, when quadfleet runs from a git work tree, its commit (``git_commit``, ``git_dirty``)."""
    import importlib.metadata

    out = {"quadfleet": quadfleet.__version__}
    for name in LIBRARIES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["python"] = sys.version.split()[0]
    out["native_step_path"] = jit.describe()
    out.update(git_revision())
    return out


def git_revision() -> dict[str, str]:
    """``git_commit`` and ``git_dirty`` of the work tree quadfleet's own files are tracked in (an editable
    install from a clone), or nothing (an installed wheel, no git, a file git does not track)."""
    import subprocess

    here = Path(quadfleet.__file__).resolve()
    try:
        run = lambda *args: subprocess.run(  # noqa: E731
            ["git", "-C", str(here.parent), *args], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        run("ls-files", "--error-unmatch", here.name)  # fails unless this very file is tracked
        commit = run("rev-parse", "HEAD")
        dirty = bool(run("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"git_commit": commit, "git_dirty": "true" if dirty else "false"}


def check_output_path(path: Path) -> Path:
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ScenarioError("--output", str(path), f"folder '{parent}' does not exist")
    if path.is_dir():
        raise ScenarioError("--output", str(path), "is a folder, expected a file name")
    return path


def step_count(duration: float, step: float) -> int:
    n = int(round(duration / step))
    if n < 1 or abs(n * step - duration) > 1e-9 * max(1.0, duration):
        raise ScenarioError("duration", duration, f"must be a whole number of communication steps ({step} s)")
    return n


class _StopFlag:
    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self, signum, frame) -> None:  # signal handler
        self.signum = signum


def run_scenario(
    sc: dict,
    output: str | Path,
    progress: Callable[[int, int], None] | None = None,
    handle_signals: bool = True,
    background_log: bool = True,
    invocation: Mapping[str, str] | None = None,
) -> RunResult:
    """Run a validated scenario and write its MCAP log to ``output``.

    ``background_log``: on the compiled loop, compress and write the log's chunks on a second thread
    (a free core makes the run ~15 % faster; a Monte Carlo worker, whose siblings use the other cores,
    passes False). ``invocation``: how the run was started (command line, scenario source, overrides),
    stored as the log's ``invocation`` metadata.
    """
    out = check_output_path(Path(output))
    compiled_loop.loop_mode()  # a bad QUADFLEET_STEP_LOOP fails before anything is written
    system = build_system(sc)
    master = Master(system)
    n_steps = step_count(float(sc["duration"]), system.step)
    scenario_toml = dumps(resolved_scenario(sc, system))
    comps = system.components
    h = system.step
    log_every = int(sc["log"]["every"])
    vehicle_every = int(sc["log"]["vehicle_every"])
    scene_every = max(1, int(round(1.0 / (float(sc["log"]["scene_rate"]) * h))))
    monitor = SafetyMonitor(sc)
    plant = comps["plant"]
    leader = comps["leader"]
    compiled_loop.check_forced(system, master, monitor)  # before the log: bad input writes nothing

    stop = _StopFlag()
    previous = {}
    if handle_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                previous[sig] = signal.signal(sig, stop)
            except ValueError:  # not in the main thread
                pass

    log = RunLog(out, scenario_toml, software_versions())
    log.set_start_time(str(sc["log"].get("start_time", foxglove.DEFAULT_START_TIME)))
    if invocation:
        log.add_metadata("invocation", dict(invocation))
    status, reason, code = "completed", "reached the end of the scenario", EXIT_OK
    extra: dict[str, str] = {}
    failed_at: float | None = None
    wall0 = time.perf_counter()
    # divergence is detected explicitly (plant health check, safety monitor): numpy's overflow and
    # invalid-value warnings on the way there would only clutter the terminal
    quiet = np.errstate(over="ignore", invalid="ignore", divide="ignore")
    quiet.__enter__()
    try:
        # in the per-vehicle layout the fleet views are logged under the role names; their per-vehicle
        # sources would only repeat the same numbers
        hidden = {src.name for c in comps.values() for src in getattr(c, "sources", ())}
        logged = [n for n in system.order if n not in hidden]
        content = str(sc["log"].get("content", "compact"))
        for name in logged:
            if content == "full":  # every output at every logged step, one follower's internals per topic
                role_internals = internals(comps[name], name) if name in ("outer", "inner") else None
                log.add_component(comps[name], role_internals or None)
            elif name in COMPACT_SIGNALS:  # the metrics' outputs at every step, every output less often
                log.add_component(comps[name], signals=COMPACT_SIGNALS[name], detail=True)
            else:
                log.add_component(comps[name])
        log.setup_scene(
            sc["obstacles"],
            len(sc["fleet"]["initial_position"]),
            int(sc["log"]["trail_length"]),
            float(sc["safety"]["vehicle_radius"]),
        )
        log.event(0.0, "started", f"scenario '{sc.get('name', '')}', method {sc['method']}, {n_steps} steps of {h} s")
        master.initialize(0.0)
        sample_at_start = {n: getattr(comps[n], "OUTPUTS_AT", "start") == "start" for n in system.order}
        for name in logged:
            if not sample_at_start[name]:
                log.log_signals(name, 0.0)
                log.log_vehicles(comps[name], 0.0)  # /detail of the plant and leader from t = 0 too
        log.end_step()
        net = comps.get("links")  # the link-failure model, if any: draw the active graph in the scene

        def active_links() -> tuple[np.ndarray, np.ndarray] | None:
            if net is None:
                return None
            o, par = net.outputs, net.params
            return par["adjacency"] * o["link_active"], par["pinning"] * o["leader_link_active"]

        log.log_scene(
            0.0,
            plant.outputs["position"],
            plant.outputs["quaternion"],
            leader.outputs["leader_position"],
            active_links(),
        )
        monitor.check(0.0, plant.outputs["position"])
        # 100 updates a run: enough for a progress bar, and the compiled loop's calls end at each of them
        progress_every = max(1, n_steps // 100)

        staged = staging.compiled_staging(log, system, master, log_every, vehicle_every)
        if staged is not None:
            staged.attach(log)

        def stage_in_python(due: list[str]) -> None:
            for name in due:
                if name in hidden:
                    continue
                ts, hs = master.last_step[name]
                label = ts if sample_at_start[name] else ts + hs
                idx = int(round(label / h))
                if idx % log_every == 0:
                    log.log_signals(name, label)
                if idx % vehicle_every == 0:
                    log.log_vehicles(comps[name], label)
            log.end_step()

        def after_step(k: int, due: list[str]) -> None:
            if staged is not None:  # every component steps at every point: one kernel call stages the step
                if staged.stage(master.t0 + (k - 1) * h, h):
                    log.write_staged()
            else:
                stage_in_python(due)
            t = k * h
            monitor.check(t, plant.outputs["position"])
            if k % scene_every == 0:
                log.log_scene(
                    t,
                    plant.outputs["position"],
                    plant.outputs["quaternion"],
                    leader.outputs["leader_position"],
                    active_links(),
                )
            if progress is not None and (k % progress_every == 0 or k == n_steps):
                progress(k, n_steps)

        try:
            loop, step_loop = compiled_loop.prepare(system, master, log, monitor, staged)
        except ScenarioError:  # QUADFLEET_STEP_LOOP=compiled on a run it does not cover: bad input, no log
            log.discard()
            master.terminate()
            raise
        extra["step_loop"] = step_loop

        if loop is not None:
            if background_log:  # the loop leaves the GIL free for the log's writer thread
                log.start_writer_thread()
            done = loop.run(n_steps, scene_every, progress, progress_every, lambda: stop.signum is not None)
        else:
            done = master.run(n_steps, after_step, should_stop=lambda: stop.signum is not None)
        if stop.signum is not None:
            status = "interrupted"
            reason = f"stopped by {signal.Signals(stop.signum).name} at t = {master.time:.6f} s"
            code = EXIT_SIGNAL.get(stop.signum, EXIT_FAILED)
        del done
    except DivergenceError as exc:
        status, reason, code, failed_at = "diverged", str(exc), EXIT_FAILED, float(exc.time)
    except ComponentError as exc:
        status, reason, code, failed_at = "component_error", str(exc), EXIT_FAILED, float(exc.time)
    except BaseException as exc:
        if log.finished:  # discarded (bad input)
            raise
        status, reason, code = "error", f"{type(exc).__name__}: {exc}", EXIT_FAILED
        extra["steps"] = str(master.k)
        try:
            log.event(master.time, status, reason)
        finally:
            log.finish(status, reason, master.time, extra)
            master.terminate()
        raise
    finally:
        quiet.__exit__(None, None, None)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    t_end = master.time
    kind = {"completed": "finished"}.get(status, status)
    extra["steps"] = str(master.k)
    if failed_at is not None:
        extra["failed_at"] = repr(failed_at)
    try:
        # the event at the time the failure names (a divergence inside a step: after t_end, the last
        # completed time); the metadata keep both, so `analyze` words it as the run summary does
        log.event(t_end if failed_at is None else max(t_end, failed_at), kind, reason)
    finally:
        log.finish(status, reason, t_end, extra)  # with the writer thread: waits until the file is complete
        master.terminate()
    wall = time.perf_counter() - wall0
    return RunResult(status, reason, t_end, master.k, wall, out, code, failed_at)

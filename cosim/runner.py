"""One run: scenario -> system -> master loop -> MCAP log, with monitoring, signals and a clean finish.

Every check of user input (scenario, output path, component parameters, connections) happens before
the log file is opened, so bad input leaves no file behind. The log is written beside its destination
and moved into place when it is finished (``runlog.recorder.RunLog``): until the first step an exception
(an interrupt included) discards it, so an earlier file stays; from the first step on it is finished on
every exit path (success, divergence, component error, an OS error while writing it, SIGINT/SIGTERM,
unexpected exception) with the run status in its ``run`` metadata and an ``/events`` message
(``cosim.output.end_log``).

Signals: while the steps run (and until the log is in place) SIGINT and SIGTERM set a flag that stops
the loop before the next block of steps (``handle_signals``); inside a call of the compiled loop, where
Python sees them only while numba compiles it (minutes, on a first run), they stop the run at once,
before its first step: nothing is written. Before the steps they act as the caller's handlers do (the
``quadfleet`` command raises :class:`~quadfleet.errors.Interrupted`, which discards the unstarted log).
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
from quadfleet.components import kernel
from quadfleet.cosim import steploop
from quadfleet.cosim.builder import build_system, internals, resolved_scenario
from quadfleet.cosim.master import Master
from quadfleet.cosim.output import OUTPUT_ERROR, end_log
from quadfleet.cosim.output import check_output_path as _check_output_path
from quadfleet.cosim.recording import movement_watch, scene_capture, staging_plan, write_tables
from quadfleet.cosim.safety import SafetyMonitor
from quadfleet.errors import (
    ComponentError,
    DivergenceError,
    Interrupted,
    OutputError,
    ScenarioError,
    raise_if_interrupted,
)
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
LIBRARIES = ("numpy", "scipy", "numba", "mcap", "zstandard", "lz4", "orjson", "zlib-ng", "fmpy", "matplotlib",
             "click")  # fmt: skip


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
    out["native_step_path"] = kernel.step_path()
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


def check_output_path(path: Path, protect=()) -> Path:
    """``path`` if a log can be written there, else OutputError (``cosim.output.check_output_path``)."""
    return _check_output_path(path, protect)


def step_count(duration: float, step: float) -> int:
    n = int(round(duration / step))
    if n < 1 or abs(n * step - duration) > 1e-9 * max(1.0, duration):
        raise ScenarioError("duration", duration, f"must be a whole number of communication steps ({step} s)")
    return n


#: the most steps one call of the compiled loop runs: its stack grows with the steps of a call (about 8 kB
#: each), and a call of 1000 steps overflowed the main thread's 8 MB stack (a segfault)
BLOCK_STEPS = 256


class _StopFlag:
    """SIGINT/SIGTERM handler of the running loop: records the signal, and the loop stops before its next
    block of steps. Inside a call of the compiled loop (``in_block``) it raises
    :class:`~quadfleet.errors.Interrupted` instead: Python runs the handler there only while numba
    compiles the loop (the first call, a minute or two), and the run then ends at once: before its first
    step, so as an interrupt before the run (nothing written, an earlier file kept)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.in_block = False
        self._previous: dict = {}

    def __call__(self, signum, frame) -> None:  # signal handler
        self.signum = signum
        if self.in_block:
            self.in_block = False
            raise Interrupted(signum)

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self)
            except ValueError:  # not in the main thread
                pass

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


def run_scenario(
    sc: dict,
    output: str | Path,
    progress: Callable[[int, int], None] | None = None,
    handle_signals: bool = True,
    background_log: bool = True,
    protect=(),
    invocation: Mapping[str, str] | None = None,
) -> RunResult:
    """Run a validated scenario and write its MCAP log to ``output``.

    ``background_log``: when the loop runs compiled (it releases the GIL), compress and write the log's
    chunks on a second thread (a free core makes the run faster; a Monte Carlo worker, whose siblings
    use the other cores, passes False). ``protect``: files ``output`` must not be (the scenario and the
    files it extends). ``invocation``: how the run was started (command line, scenario source,
    overrides), stored as the log's ``invocation`` metadata. Raises OutputError (bad destination, or the
    log cannot be created) and ScenarioError before anything is written.
    """
    out = check_output_path(Path(output), protect)
    if handle_signals:
        raise_if_interrupted()  # a signal whose exception was dropped: nothing is built or written
    system = build_system(sc)
    master = Master(system)
    n_steps = step_count(float(sc["duration"]), system.step)
    scenario_toml = dumps(resolved_scenario(sc, system))
    comps = system.components
    h = system.step
    vehicle_every = int(sc["log"]["vehicle_every"])
    every = {"signals": int(sc["log"]["every"]), "detail": vehicle_every, "vehicles": vehicle_every}
    scene_every = max(1, int(round(1.0 / (float(sc["log"]["scene_rate"]) * h))))
    monitor = SafetyMonitor(sc)
    plant = comps["plant"]
    leader = comps["leader"]
    net = comps.get("links")  # the link-failure model, if any: the scene draws the active graph

    stop = _StopFlag()
    try:
        log = RunLog(out, scenario_toml, software_versions())
    except BaseException:  # the log cannot be created (OutputError: bad input), or an interrupt
        master.terminate()
        raise
    started = False  # the first step is under way: from here on the log is finished, never discarded
    status, reason, code = "completed", "reached the end of the scenario", EXIT_OK
    extra: dict[str, str] = {"step_loop": "compiled" if master.compiled else "python"}
    failed_at: float | None = None
    wall0 = time.perf_counter()
    # divergence is detected explicitly (plant health check, safety monitor): numpy's overflow and
    # invalid-value warnings on the way there would only clutter the terminal
    quiet = np.errstate(over="ignore", invalid="ignore", divide="ignore")
    quiet.__enter__()
    try:
        log.set_start_time(str(sc["log"].get("start_time", foxglove.DEFAULT_START_TIME)))
        if invocation:
            log.add_metadata("invocation", dict(invocation))
        # in the per-vehicle layout the fleet views are logged under the role names; their per-vehicle
        # sources would only repeat the same numbers
        hidden = {src.name for c in comps.values() for src in getattr(c, "sources", ())}
        content = str(sc["log"].get("content", "compact"))
        for name in (n for n in system.order if n not in hidden):
            if content == "full":  # every output at every logged step, one follower's internals per topic
                role_internals = internals(comps[name], name) if name in ("outer", "inner") else None
                log.add_component(comps[name], role_internals or None)
            elif name in COMPACT_SIGNALS:  # the metrics' outputs at every step, every output less often
                log.add_component(comps[name], signals=COMPACT_SIGNALS[name], detail=True)
            else:
                log.add_component(comps[name])
        n = len(sc["fleet"]["initial_position"])
        log.setup_scene(sc["obstacles"], n, int(sc["log"]["trail_length"]), float(sc["safety"]["vehicle_radius"]))
        log.event(0.0, "started", f"scenario '{sc.get('name', '')}', method {sc['method']}, {n_steps} steps of {h} s")
        master.initialize(0.0)
        # the plant's and leader's rows of t0 (/signals and /detail) are staged here, after the
        # initialisation; the controllers' first rows come with their first step
        recording = staging_plan(log, comps, master.rates, every, python=not master.compiled)
        if master.loop.stage_initial(recording, 0.0):
            recording = write_tables(log, recording)
        links = (net.outputs["link_active"], net.outputs["leader_link_active"]) if net is not None else ()
        scene_sources = [plant.outputs["position"], plant.outputs["quaternion"], leader.outputs["leader_position"]]
        scene = scene_capture(scene_every, scene_sources + list(links))
        graph = (net.params["adjacency"], net.params["pinning"]) if net is not None else None

        def write_scenes(buffers=None) -> None:
            """The scene updates captured since the last write (``buffers``: the live states at t0)."""
            rows = [(0, [s.reshape(-1) for s in scene.sources])] if buffers is None else buffers
            for k, states in rows:
                p, q, p0 = (states[0].reshape(n, 3), states[1].reshape(n, 4), states[2])
                active = None
                if graph is not None:
                    active = (graph[0] * states[3].reshape(n, n), graph[1] * states[4])
                log.log_scene(k * h, p, q, p0, active)

        def captured() -> list:
            rows = [(int(scene.points[r]), [b[r] for b in scene.buffers]) for r in range(int(scene.count[0]))]
            scene.count[0] = 0
            return rows

        write_scenes()
        monitor.check(0.0, plant.outputs["position"])
        watch = movement_watch(monitor, plant.outputs["position"])
        log.flush()  # the start of the log reaches the file: a destination that cannot take it is bad input
        if handle_signals:
            raise_if_interrupted()  # a signal before the loop whose exception was dropped: nothing is kept
            stop.install()  # restored once the log is in place
        started = True
        if background_log and master.compiled:  # the compiled loop leaves the GIL free for the writer thread
            log.start_writer_thread()
        # 100 updates a run: enough for a progress bar; a block of steps ends at each of them
        progress_every = max(1, n_steps // 100)
        try:
            while master.k < n_steps and stop.signum is None:
                next_progress = min(n_steps, (master.k // progress_every + 1) * progress_every)
                k_stop = min(next_progress, master.k + BLOCK_STEPS)
                stop.in_block = master.compiled  # (a Python loop sees signals in FMU calls too: not there)
                flags = master.advance(k_stop, recording, watch, scene)
                stop.in_block = False
                if flags & steploop.FULL:
                    recording = write_tables(log, recording)
                if flags & steploop.MONITOR:
                    write_scenes(captured())
                    monitor.check(master.time, plant.outputs["position"])
                if flags & steploop.SCENES or master.k == k_stop:
                    write_scenes(captured())
                if progress is not None and master.k == next_progress:
                    progress(master.k, n_steps)
        finally:
            write_scenes(captured())  # what the loop captured before it stopped
        if stop.signum is not None:
            status = "interrupted"
            reason = f"stopped by {signal.Signals(stop.signum).name} at t = {master.time:.6f} s"
            code = EXIT_SIGNAL.get(stop.signum, EXIT_FAILED)
    except DivergenceError as exc:
        status, reason, code, failed_at = "diverged", str(exc), EXIT_FAILED, float(exc.time)
    except ComponentError as exc:
        status, reason, code, failed_at = "component_error", str(exc), EXIT_FAILED, float(exc.time)
    except OutputError as exc:  # writing the log failed (no space, the file-size limit): ended where it stops
        if not started:  # not even its start could be written: bad input, nothing stays
            quiet.__exit__(None, None, None)
            log.discard()
            master.terminate()
            raise
        status, reason, code = OUTPUT_ERROR, f"the log could not be written: {exc.reason}", EXIT_FAILED
    except BaseException as exc:
        quiet.__exit__(None, None, None)
        if log.finished:  # discarded (bad input)
            raise
        # failed or interrupted while preparing, or interrupted before a step was done (while the loop
        # compiled): no log, an earlier file stays
        if not started or (isinstance(exc, Interrupted) and master.k == 0):
            log.discard()
            master.terminate()
            raise
        if isinstance(exc, (KeyboardInterrupt, Interrupted)):  # a caller without signal handling
            status = "interrupted"
            by = signal.Signals(exc.signum).name if isinstance(exc, Interrupted) else type(exc).__name__
            reason = f"stopped by {by} at t = {master.time:.6f} s"
        else:
            status, reason = "error", f"{type(exc).__name__}: {exc}"
        extra["steps"] = str(master.k)
        try:
            end_log(log, status, reason, master.time, master.time, extra)
        finally:
            master.terminate()
            stop.restore()
        raise
    quiet.__exit__(None, None, None)
    t_end = master.time
    extra["steps"] = str(master.k)
    if failed_at is not None:
        extra["failed_at"] = repr(failed_at)
    try:
        # the event at the time the failure names (a divergence inside a step: after t_end, the last
        # completed time); the metadata keep both, so `analyze` words it as the run summary does;
        # with the writer thread, finishing waits until the file is complete
        ended = end_log(log, status, reason, t_end, t_end if failed_at is None else max(t_end, failed_at), extra)
    finally:
        master.terminate()
        stop.restore()
    if stop.signum is not None and code == 0:  # arrived while the finished log was written: it stays in place
        raise Interrupted(stop.signum)
    if (ended.status, ended.reason) != (status, reason):  # an OS error while writing or finishing the log
        status, reason, code = ended.status, ended.reason, EXIT_FAILED
    wall = time.perf_counter() - wall0
    return RunResult(status, reason, t_end, master.k, wall, ended.path, code, failed_at)

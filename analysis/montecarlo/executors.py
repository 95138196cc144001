"""Where a study's runs execute: local worker processes or a Dask cluster, a bounded number in flight.

- ``local``: a ``ProcessPoolExecutor`` with the ``spawn`` context (``--workers`` processes). A worker
  process that dies (killed, out of memory) breaks the whole pool; the runs it took down are retried
  once in a fresh pool and then one by one in pools of their own, so only the run that kills its worker
  is lost (reported as failed), never the others.
- ``dask://HOST:PORT``: the same tasks through ``distributed.Client(tcp://HOST:PORT).get_executor()``;
  dask is imported only then. :func:`open_executor` connects (and waits for a worker) before the study
  writes anything, so an unreachable scheduler leaves the study folder as it was.

Tasks are taken from the study's (lazy) task list as runs finish: at most :func:`in_flight` are
submitted at a time, so the memory of a study does not grow with its number of runs. An interrupt
(KeyboardInterrupt or :class:`~quadfleet.errors.Interrupted`) stops the study: the local workers are
stopped (SIGTERM, which they turn into a clean unwind that removes their temporary logs), the runs not
finished get ``not_run`` records, and :attr:`Execution.interrupted` says which signal it was.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import re
import signal
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from quadfleet.analysis.montecarlo.study import RunTask
from quadfleet.analysis.montecarlo.worker import NOT_RUN, execute_run, failed_record, guarded, init_worker
from quadfleet.errors import Interrupted, QuadfleetError, ScenarioError, interrupt_handled, raise_if_interrupted

LOCAL = "local"
#: runs submitted per worker before the first of them finishes (the local pool queues one more itself)
IN_FLIGHT_PER_WORKER = 2
#: seconds to wait for a Dask scheduler to answer
DASK_CONNECT_TIMEOUT = 15


class ExecutorError(QuadfleetError):
    """The executor cannot be used (a malformed ``--executor``, an unreachable Dask scheduler)."""


_DASK = re.compile(r"^dask://(?P<host>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.\-]+):(?P<port>\d{1,5})$")


def dask_address(spec: str) -> str | None:
    """``None`` for ``local``; ``tcp://HOST:PORT`` for ``dask://HOST:PORT``; :class:`ExecutorError` otherwise."""
    if spec == LOCAL:
        return None
    m = _DASK.match(spec)
    if m is None or not 0 < int(m["port"]) < 65536:
        raise ExecutorError(f"--executor {spec!r}: expected 'local' or 'dask://HOST:PORT'")
    return f"tcp://{m['host']}:{int(m['port'])}"


def default_workers() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def in_flight(workers: int) -> int:
    return max(1, IN_FLIGHT_PER_WORKER * workers)


Collect = Callable[[RunTask, dict[str, Any]], None]


def _drive(
    submit: Callable[[RunTask], cf.Future], tasks: Iterator[RunTask], limit: int, collect: Collect, broken: type | None
) -> list[RunTask]:
    """Submit tasks, at most ``limit`` in flight, and hand each record to ``collect`` as it finishes.

    Returns the tasks in flight when the executor broke (``broken``: the exception that says so; the
    iterator is then left where it stopped), else an empty list. A task that raised gets a failed record.
    """
    running: dict[cf.Future, RunTask] = {}

    def fill() -> bool:
        while len(running) < limit:
            task = next(tasks, None)
            if task is None:
                return True
            try:
                running[submit(task)] = task
            except Exception as exc:
                if broken is not None and isinstance(exc, broken):
                    lost.append(task)
                    return False
                raise
        return True

    lost: list[RunTask] = []
    try:
        ok = fill()
        while running:
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in sorted(done, key=lambda f: running[f].index):
                task = running.pop(fut)
                try:
                    rec = fut.result()
                except Exception as exc:
                    if broken is not None and isinstance(exc, broken):
                        lost.append(task)
                        ok = False
                        continue
                    rec = failed_record(task, f"the task raised {type(exc).__name__}: {exc}")
                collect(task, rec)
            if ok:
                ok = fill()
    except BaseException:
        for fut in running:
            fut.cancel()
        raise
    return sorted(lost, key=lambda t: t.index)


def _stop_pool(pool: cf.ProcessPoolExecutor) -> None:
    """Cancel what has not started and stop the worker processes this study started (an interrupt):
    SIGTERM, which a worker turns into a clean unwind (its temporary log removed), then a join."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)


def _spawn():
    return multiprocessing.get_context("spawn")


def _pool_round(tasks: Iterator[RunTask], workers: int, fn: Callable, collect: Collect) -> list[RunTask]:
    """Run tasks on one spawn pool until they run out or the pool breaks; returns the tasks lost to a
    broken pool (a worker died)."""
    from concurrent.futures.process import BrokenProcessPool

    pool = cf.ProcessPoolExecutor(max_workers=max(1, workers), mp_context=_spawn(), initializer=init_worker)
    try:
        lost = _drive(lambda task: pool.submit(guarded, fn, task), tasks, in_flight(workers), collect,
                      BrokenProcessPool)  # fmt: skip
    except BaseException:
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    return lost


def _run_local(tasks: Iterable[RunTask], workers: int, fn: Callable, collect: Collect) -> None:
    pending = iter(tasks)
    while True:
        lost = _pool_round(pending, workers, fn, collect)
        if not lost:
            return
        # a worker died: the others' runs were only collateral, retry them together once
        lost = _pool_round(iter(lost), min(workers, len(lost)), fn, collect)
        for task in lost:  # still broken: one pool per run, so a run that kills its worker takes only itself
            for t in _pool_round(iter([task]), 1, fn, collect):
                collect(t, failed_record(t, "the worker process died while running it (killed or out of memory?)"))


class _Dask:
    """A connected Dask client (:func:`open_executor`)."""

    def __init__(self, address: str):
        try:
            from distributed import Client
        except ImportError as exc:
            raise ExecutorError(f"--executor dask://...: the 'distributed' package is not installed ({exc})") from None
        try:
            self.client = Client(address, timeout=DASK_CONNECT_TIMEOUT, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ExecutorError(f"cannot connect to the Dask scheduler at {address}: {exc}") from None
        try:
            try:
                self.client.wait_for_workers(1, timeout=60)
            except TimeoutError:
                raise ExecutorError(f"the Dask scheduler at {address} has no workers") from None
            self.workers = len(self.client.scheduler_info().get("workers", {}))
        except BaseException:
            self.client.close()
            raise

    def run(self, tasks: Iterable[RunTask], fn: Callable, collect: Collect) -> None:
        executor = self.client.get_executor(pure=False)
        _drive(lambda task: executor.submit(fn, task), iter(tasks), 2 * in_flight(self.workers), collect, None)

    def close(self) -> None:
        self.client.close()


@dataclass
class Execution:
    """How a study was executed (kept out of the result tables: it differs between executions)."""

    executor: str
    workers: int
    wall_time_s: float
    interrupted: bool
    #: per run index: wall seconds of the ``simulation``, the ``analysis``, the ``total``, and ``cpu`` seconds
    run_timing: dict[int, dict[str, float] | None]
    #: the signal that interrupted the study (None: none, or a KeyboardInterrupt without a signal)
    signum: int | None = None

    def to_dict(self) -> dict[str, Any]:
        timings = [v for v in self.run_timing.values() if v]
        total = lambda key: float(sum(v[key] for v in timings if v.get(key) is not None))
        return {
            "executor": self.executor,
            "workers": self.workers,
            "wall_time_s": self.wall_time_s,
            "interrupted": self.interrupted,
            "interrupted_by": self.signal_name,
            "run_time_total_s": total("total"),
            "simulation_time_total_s": total("simulation"),
            "analysis_time_total_s": total("analysis"),
            "cpu_time_total_s": total("cpu"),
            "run_timing_s": [self.run_timing[k] for k in sorted(self.run_timing)],
        }

    @property
    def signal_name(self) -> str | None:
        return None if self.signum is None else signal.Signals(self.signum).name


class StudyExecutor:
    """An executor ready to run tasks: local processes, or a connected Dask client (:func:`open_executor`)."""

    def __init__(self, spec: str, workers: int | None):
        self.spec = spec
        self.address = dask_address(spec)
        self.workers = default_workers() if workers is None else int(workers)
        if self.workers < 1:
            raise ScenarioError("--workers", workers, "must be >= 1")
        self._dask = _Dask(self.address) if self.address is not None else None

    def __enter__(self) -> StudyExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._dask is not None:
            self._dask.close()
            self._dask = None

    def run(
        self,
        tasks: Iterable[RunTask],
        total: int,
        progress: Callable[[int, int, dict[str, Any]], None] | None = None,
        fn: Callable[[RunTask], dict[str, Any]] = execute_run,
    ) -> tuple[list[dict[str, Any]], Execution]:
        """Execute every task and return the records sorted by index, and the execution facts.

        ``progress(done, total, record)`` is called as each run finishes. An interrupt stops the study:
        the runs not finished get ``not_run`` records (``tasks`` is walked again for them).
        """
        records: dict[int, dict[str, Any]] = {}

        def collect(task: RunTask, rec: dict[str, Any]) -> None:
            records[task.index] = rec
            if progress is not None:
                progress(len(records), total, rec)

        t0 = time.perf_counter()
        interrupted, signum = False, None
        n_workers = min(self.workers, total)
        try:
            if self._dask is None:
                _run_local(tasks, max(1, min(self.workers, total)), fn, collect)
            else:
                n_workers = self._dask.workers
                self._dask.run(tasks, fn, collect)
            raise_if_interrupted()  # a signal whose exception was dropped on the way
        except KeyboardInterrupt:
            interrupted = True
        except Interrupted as exc:
            interrupted, signum = True, exc.signum
            interrupt_handled()  # the summary of the finished runs is written
        wall = time.perf_counter() - t0
        if len(records) < total:
            for task in _skeletons(tasks):
                if task.index not in records:
                    rec = failed_record(task, "the study was interrupted before this run finished", NOT_RUN)
                    if not (task.log_path and os.path.exists(task.log_path)):  # no log of it was written
                        rec["log"] = None
                    records[task.index] = rec
        ordered = [records[k] for k in sorted(records)]
        timing = {r["index"]: r.pop("timing", None) for r in ordered}
        return ordered, Execution(self.spec, n_workers, wall, interrupted, timing, signum)


def _skeletons(tasks: Iterable[RunTask]) -> Iterator[RunTask]:
    """Every task's index, method, run and log name (a lazy task list makes them without scenarios)."""
    light = getattr(tasks, "skeleton", None)
    if light is None:
        return iter(tasks)
    return (light(i) for i in range(len(tasks)))


def open_executor(spec: str = LOCAL, workers: int | None = None) -> StudyExecutor:
    """The executor of ``--executor`` / ``--workers``, connected: :class:`ExecutorError` (or ScenarioError
    for ``--workers``) before the study writes anything."""
    return StudyExecutor(spec, workers)


def run_tasks(
    tasks: Iterable[RunTask],
    executor: str = LOCAL,
    workers: int | None = None,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
    fn: Callable[[RunTask], dict[str, Any]] = execute_run,
) -> tuple[list[dict[str, Any]], Execution]:
    """Execute every task (one per run) on a new executor and return the records sorted by index and the
    execution facts (see :meth:`StudyExecutor.run`). ``fn`` must be importable by the workers."""
    tasks = tasks if hasattr(tasks, "__len__") else list(tasks)
    with open_executor(executor, workers) as ex:
        return ex.run(tasks, len(tasks), progress, fn)

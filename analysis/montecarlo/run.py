"""Running a prepared study: the executor first, then the draws, the runs and the tables.

The executor is opened (a Dask scheduler connected) before anything is written, so a study that
cannot run leaves its folder as it was. ``--no-logs`` runs on local workers write their logs to one
temporary folder of the study, removed when the study ends however it ends (a worker killed mid-run
included); the records of an interrupted study hold the runs that finished and its tables are written.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from quadfleet.analysis.montecarlo.executors import LOCAL, StudyExecutor, open_executor
from quadfleet.analysis.montecarlo.outputs import make_folder, remove_files, write_samples, write_summary
from quadfleet.analysis.montecarlo.statistics import summarize
from quadfleet.analysis.montecarlo.study import RunTask, Study, TaskList
from quadfleet.analysis.montecarlo.worker import execute_run


@contextmanager
def temporary_logs(lists: list[TaskList], executor: StudyExecutor) -> Iterator[list[TaskList]]:
    """The task lists with a temporary log folder (local ``--no-logs`` studies), removed at the end."""
    if executor.address is not None or all(t.settings.keep_logs for t in lists):
        yield lists
        return
    folder = tempfile.mkdtemp(prefix="quadfleet-mc-")
    try:
        yield [t if t.settings.keep_logs else t.with_temp_dir(folder) for t in lists]
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def prepare_files(study: Study) -> None:
    """The study folder, ``samples.json`` and ``runs/`` (before the first run), after removing the
    earlier study's files it replaces."""
    remove_files(study.replaces)
    write_samples(study)
    if study.settings.keep_logs:
        make_folder(study.outdir / "runs")


def run_study(
    study: Study,
    executor: str = LOCAL,
    workers: int | None = None,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
    fn: Callable[[RunTask], dict[str, Any]] = execute_run,
) -> dict[str, Any]:
    """Run a prepared study, write every output file and return the summary (see the package docstring).

    Raises ExecutorError (nothing written) if the executor cannot be used, OutputError if a file of the
    study cannot be written.
    """
    with open_executor(executor, workers) as ex:
        prepare_files(study)
        with temporary_logs([study.tasks], ex) as (tasks,):
            records, execution = ex.run(tasks, len(tasks), progress, fn)
    summary = summarize(study, records, execution)
    write_summary(study, summary)
    return summary

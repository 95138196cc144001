"""The Monte Carlo study of the paper's Simulation II (Table 1): runs, executors, summary tables.

A study flies R perturbed initial states (``analysis.sampling``: one seeded generator, the same draws
for every method) with each of the chosen methods, one simulation per task; run r also gets its own
scenario seed (:func:`run_seed`), so random fault models (link failures, sensor noise) draw a new
realisation per run, the same for every method. It reports per method the population statistics of
the formation convergence time T_c(δ) (mean, variance with division by n, min, max) and the failures.

- ``study``: the settings, the lazy task list, the runs' seeds, :func:`prepare_study` (every check
  before anything runs or is written);
- ``worker``: one run on a worker (:func:`execute_run`: simulate, measure from the log, a JSON-ready
  record that never raises) and the outcomes (:func:`classify`);
- ``executors``: local processes or Dask, a bounded number of runs in flight, worker deaths, interrupts;
- ``statistics``: Table 1 and the per-method summary;
- ``outputs``: ``table1.md``/``.csv``, ``summary.json``, ``runs.csv``, ``samples.json``;
- ``run``: :func:`run_study`, executor first, then the files;
- ``sweep``: robustness sweeps over one scenario key.

Each run is deterministic and the records are sorted by run index, so the tables are identical
whatever the executor and the number of workers; everything that depends on the execution (wall
times, executor, worker count) is kept apart, under ``execution`` in the JSON summary. Outputs in the
study folder: ``table1.md``, ``table1.csv`` (Table 1), ``summary.json`` (everything), ``runs.csv`` (one
line per run), ``samples.json`` (the draws, written before the first run) and, unless ``--no-logs``,
``runs/<method>-<run>.mcap`` (on a cluster of several machines that folder must be shared, or use
``--no-logs``).
"""

from quadfleet.analysis.montecarlo.executors import (
    LOCAL,
    Execution,
    ExecutorError,
    StudyExecutor,
    dask_address,
    default_workers,
    open_executor,
    run_tasks,
)
from quadfleet.analysis.montecarlo.outputs import (
    PAPER_TABLE1,
    RUN_COLUMNS,
    TABLE_COLUMNS,
    dumps_json,
    runs_csv,
    table_csv,
    table_markdown,
    write_samples,
    write_summary,
)
from quadfleet.analysis.montecarlo.run import run_study
from quadfleet.analysis.montecarlo.statistics import method_summary, summarize, table_rows
from quadfleet.analysis.montecarlo.study import (
    DEFAULT_EXTRA_THRESHOLDS,
    DEFAULT_METHODS,
    DEFAULT_RUNS,
    DISTURBANCE_HOLD,
    RUN_SEED_STREAM,
    RunTask,
    Study,
    StudySettings,
    TaskList,
    log_name,
    prepare_study,
    run_scenario_dict,
    run_seed,
)
from quadfleet.analysis.montecarlo.sweep import (
    SWEEP_COLUMNS,
    Sweep,
    level_folder,
    parse_sweep,
    prepare_sweep,
    run_sweep,
    sweep_csv,
    sweep_markdown,
    sweep_rows,
    sweep_summary,
)
from quadfleet.analysis.montecarlo.worker import (
    FAILED,
    NOT_RUN,
    NOT_SETTLED,
    SETTLED,
    classify,
    execute_run,
    failed_record,
    failure_reason,
)
from quadfleet.errors import ScenarioError

__all__ = [
    "DEFAULT_EXTRA_THRESHOLDS",
    "DEFAULT_METHODS",
    "DEFAULT_RUNS",
    "DISTURBANCE_HOLD",
    "FAILED",
    "LOCAL",
    "NOT_RUN",
    "NOT_SETTLED",
    "PAPER_TABLE1",
    "RUN_COLUMNS",
    "RUN_SEED_STREAM",
    "SETTLED",
    "SWEEP_COLUMNS",
    "TABLE_COLUMNS",
    "Execution",
    "ExecutorError",
    "RunTask",
    "ScenarioError",
    "Study",
    "StudyExecutor",
    "StudySettings",
    "Sweep",
    "TaskList",
    "classify",
    "dask_address",
    "default_workers",
    "dumps_json",
    "execute_run",
    "failed_record",
    "failure_reason",
    "level_folder",
    "log_name",
    "method_summary",
    "open_executor",
    "parse_sweep",
    "prepare_study",
    "prepare_sweep",
    "run_scenario_dict",
    "run_seed",
    "run_study",
    "run_sweep",
    "run_tasks",
    "runs_csv",
    "summarize",
    "sweep_csv",
    "sweep_markdown",
    "sweep_rows",
    "sweep_summary",
    "table_csv",
    "table_markdown",
    "table_rows",
    "write_samples",
    "write_summary",
]

"""What a study runs: its settings, the per-run tasks (made when needed), the seeds of the runs.

:func:`prepare_study` checks everything before anything runs or is written (every method's scenario,
its components' parameters, the options) and returns a :class:`Study` whose ``tasks`` are made one at a
time when the executor asks for them (:class:`TaskList`): a study holds its per-method base scenarios
and the seed of its draws (``analysis.sampling.LazyDraws``), not one scenario per run, so a 100,000-run
study starts its first run at once and its memory does not grow with the number of runs.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from quadfleet.analysis.report import DEFAULT_ATTITUDE_THRESHOLD, DEFAULT_THRESHOLD, DEFAULT_WINDOW, disturbance_hold
from quadfleet.analysis.sampling import LazyDraws
from quadfleet.errors import ScenarioError
from quadfleet.seeds import seed_stream

DEFAULT_METHODS = ("aftntsc", "ftc", "ccfc")
DEFAULT_RUNS = 20
#: T_c is also reported at these thresholds (0.05 and 0.2 m besides the main one)
DEFAULT_EXTRA_THRESHOLDS = (0.05, 0.2)
#: where a study's default hold time comes from (``report.disturbance_hold``), as its tables say it
DISTURBANCE_HOLD = "one period of the slowest disturbance sine"
#: the entropy word that separates the runs' scenario seeds from other streams of the study seed
RUN_SEED_STREAM = 101


@dataclass(frozen=True)
class StudySettings:
    """What a study runs. ``duration`` ``None``: each run lasts the convergence window (a later
    ``--set duration=...`` in ``overrides`` wins); ``seed`` ``None``: the scenario's ``seed``."""

    scenario: str | None = None
    methods: tuple[str, ...] = DEFAULT_METHODS
    runs: int = DEFAULT_RUNS
    seed: int | None = None
    overrides: tuple[str, ...] = ()
    duration: float | None = None
    threshold: float = DEFAULT_THRESHOLD
    window: float = DEFAULT_WINDOW
    attitude_threshold: float = DEFAULT_ATTITUDE_THRESHOLD
    extra_thresholds: tuple[float, ...] = DEFAULT_EXTRA_THRESHOLDS
    keep_logs: bool = True
    #: seconds the errors must stay within their thresholds before the window ends (``None``: one period
    #: of the slowest disturbance sine of each method's scenario, ``report.disturbance_hold``)
    hold: float | None = None
    #: the largest number of communication steps a run may have (``scenarios.checks.MAX_STEPS``; None: none)
    max_steps: int | None = 10_000_000


@dataclass(frozen=True)
class RunTask:
    """One simulation of the study: the complete scenario (initial state applied) and how to measure it.

    ``index`` orders the records (method-major: method k, run r -> k·R + r − 1); ``run`` is 1-based.
    ``log_path`` ``None``: write the log to a temporary file and delete it after the analysis, in
    ``temp_dir`` if given (a folder the study removes at its end, whatever happens to the worker).
    """

    index: int
    method: str
    run: int
    scenario: dict[str, Any]
    log_path: str | None
    log_name: str | None
    threshold: float
    window: float
    attitude_threshold: float
    thresholds: tuple[float, ...]
    hold: float = 0.0
    temp_dir: str | None = None


def run_seed(study_seed: int, scenario_seed: int, r: int) -> int:
    """The scenario seed of run ``r`` (0-based): each run's random fault models (link failures, sensor
    noise) get their own realisation, and every method flies run ``r`` with the same one (common random
    numbers, like the initial states). The scenario's own seed is part of it, so ``--set seed=...`` (or a
    sweep over ``seed``) still changes the realisations when ``--seed`` fixes the initial states."""
    return seed_stream(study_seed, RUN_SEED_STREAM, scenario_seed, r)


def run_scenario_dict(base: dict[str, Any], draws: Any, r: int, method: str) -> dict[str, Any]:
    """The scenario of run ``r`` (0-based): ``base`` with the drawn initial positions and quaternions and
    the run's seed (:func:`run_seed`); ``draws``: ``LazyDraws`` or ``InitialStateDraws``."""
    offset, quaternion = draws.run(r)
    sc = copy.deepcopy(base)
    sc["fleet"]["initial_position"] = (draws.nominal_position + offset).tolist()
    sc["fleet"]["initial_quaternion"] = quaternion.tolist()
    sc["seed"] = run_seed(draws.seed, int(base.get("seed", 0)), r)
    sc["name"] = f"{base.get('name') or 'scenario'}-mc-{method}-{r + 1:03d}"
    return sc


def log_name(method: str, run: int) -> str:
    """The run log's path relative to the study folder."""
    return f"runs/{method}-{run:03d}.mcap"


class TaskList(Sequence[RunTask]):
    """The tasks of a study in index order, each made (and its scenario validated) when asked for."""

    def __init__(
        self,
        settings: StudySettings,
        bases: dict[str, dict[str, Any]],
        draws: LazyDraws,
        outdir: Path,
        holds: dict[str, float],
        temp_dir: str | None = None,
        offset: int = 0,
    ):
        self.settings = settings
        self.bases = bases
        self.draws = draws
        self.outdir = outdir
        self.holds = holds
        self.temp_dir = temp_dir
        #: added to every task's index (a sweep runs its levels' tasks in one executor)
        self.offset = offset
        self.thresholds = tuple(sorted({float(settings.threshold), *map(float, settings.extra_thresholds)}))

    def __len__(self) -> int:
        return len(self.settings.methods) * self.settings.runs

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self._make(i)

    def __iter__(self) -> Iterator[RunTask]:
        return (self._make(i) for i in range(len(self)))

    def _make(self, i: int, skeleton: bool = False) -> RunTask:
        from quadfleet.scenarios.schema import validate

        s = self.settings
        k, r = divmod(i, s.runs)
        m = s.methods[k]
        if skeleton:
            sc: dict[str, Any] = {}
        else:
            sc = run_scenario_dict(self.bases[m], self.draws, r, m)
            validate(sc)
        name = log_name(m, r + 1) if s.keep_logs else None
        return RunTask(
            index=self.offset + i,
            method=m,
            run=r + 1,
            scenario=sc,
            log_path=str((self.outdir / name).resolve()) if name else None,
            log_name=name,
            threshold=float(s.threshold),
            window=float(s.window),
            attitude_threshold=float(s.attitude_threshold),
            thresholds=self.thresholds,
            hold=self.holds[m],
            temp_dir=self.temp_dir,
        )

    def skeleton(self, i: int) -> RunTask:
        """Task ``i`` without its scenario (index, method, run, log name: for the records of runs not run)."""
        return self._make(i, skeleton=True)

    def with_temp_dir(self, temp_dir: str | None) -> TaskList:
        return TaskList(self.settings, self.bases, self.draws, self.outdir, self.holds, temp_dir, self.offset)

    def with_offset(self, offset: int) -> TaskList:
        return TaskList(self.settings, self.bases, self.draws, self.outdir, self.holds, self.temp_dir, offset)

    def seeds(self) -> Iterator[int]:
        """The runs' scenario seeds (the same for every method), run by run."""
        first = self.bases[self.settings.methods[0]]
        return (run_seed(self.draws.seed, int(first.get("seed", 0)), r) for r in range(self.settings.runs))


class TaskChain(Sequence[RunTask]):
    """Several task lists run as one (a sweep's levels), each with its own index offset."""

    def __init__(self, parts: Sequence[TaskList]):
        self.parts = list(parts)

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def _locate(self, i: int) -> tuple[TaskList, int]:
        for part in self.parts:
            if i < len(part):
                return part, i
            i -= len(part)
        raise IndexError(i)

    def __getitem__(self, i):  # type: ignore[override]
        part, k = self._locate(i)
        return part[k]

    def __iter__(self) -> Iterator[RunTask]:
        for part in self.parts:
            yield from part

    def skeleton(self, i: int) -> RunTask:
        part, k = self._locate(i)
        return part.skeleton(k)


@dataclass
class Study:
    """A prepared study: validated per-method scenarios, the draws and one task per run (made lazily)."""

    settings: StudySettings
    outdir: Path
    name: str
    seed: int
    duration: float
    draws: LazyDraws
    tasks: TaskList
    notes: list[str] = field(default_factory=list)
    #: an earlier study's files in ``outdir`` that this one replaces (removed before its first file)
    replaces: tuple[Path, ...] = ()


#: what a study (or a sweep) writes into its folder; a folder holding any of them holds an earlier study
STUDY_FILES = ("samples.json", "summary.json", "runs.csv", "table1.md", "table1.csv", "sweep.json", "sweep.md",
               "sweep.csv")  # fmt: skip
#: the run logs of a study, in its ``runs/`` folder
RUN_LOGS = "runs/*.mcap"


def earlier_study(outdir: Path) -> tuple[Path, ...]:
    """The files of an earlier study in ``outdir``: its tables, summaries and run logs."""
    if not outdir.is_dir():
        return ()
    return tuple(p for p in (outdir / n for n in STUDY_FILES) if p.is_file()) + tuple(sorted(outdir.glob(RUN_LOGS)))


def refuse_earlier(outdir: Path, found: tuple[Path, ...], overwrite: bool) -> None:
    """ScenarioError naming ``--output`` if ``found`` (:func:`earlier_study`, maybe with folders) holds a
    file of an earlier study and ``overwrite`` was not given."""
    if not overwrite and any(p.is_file() for p in found):
        raise ScenarioError(
            "--output", str(outdir), "holds an earlier study; pass --overwrite (overwrite=True) to replace it"
        )


def with_folders(files: tuple[Path, ...], outdir: Path) -> tuple[Path, ...]:
    """``files`` and then the folders that hold them below ``outdir`` (``runs/``), deepest first: what
    replacing them removes (a folder only if it is empty then)."""
    folders = {p.parent for p in files if p.parent != outdir and outdir in p.parents}
    return files + tuple(sorted(folders, key=lambda d: len(d.parts), reverse=True))


def check_settings(s: StudySettings) -> None:
    """The options of a study, before anything else (ScenarioError naming the option and the value)."""
    from quadfleet.components import kernel
    from quadfleet.scenarios.schema import METHODS

    kernel.setting()  # a bad QUADFLEET_NUMBA fails the study before it starts

    if not s.methods:
        raise ScenarioError("--methods", "", "give at least one method")
    for m in s.methods:
        if m not in METHODS:
            raise ScenarioError("--methods", m, f"unknown method (methods: {', '.join(METHODS)})")
    if len(set(s.methods)) != len(s.methods):
        raise ScenarioError("--methods", ",".join(s.methods), "a method is listed twice")
    if isinstance(s.runs, bool) or not isinstance(s.runs, int) or s.runs < 1:
        raise ScenarioError("--runs", s.runs, "must be an integer >= 1")
    if s.seed is not None and (isinstance(s.seed, bool) or not isinstance(s.seed, int) or s.seed < 0):
        raise ScenarioError("--seed", s.seed, "must be an integer >= 0")
    for name, v in (
        ("--threshold", s.threshold),
        ("--window", s.window),
        ("--attitude-threshold", s.attitude_threshold),
    ):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ScenarioError(name, v, "must be a finite number > 0")
    for v in s.extra_thresholds:
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ScenarioError("--extra-thresholds", v, "every threshold must be a finite number > 0")
    if s.hold is not None and not (isinstance(s.hold, (int, float)) and math.isfinite(s.hold) and s.hold >= 0):
        raise ScenarioError("--hold", s.hold, "must be a finite number >= 0")
    if s.duration is not None and not (math.isfinite(s.duration) and s.duration > 0):
        raise ScenarioError("--duration", s.duration, "must be a finite number > 0")
    for o in s.overrides:
        if o.split("=", 1)[0].strip() == "method":
            raise ScenarioError("--set", o, "the methods of a study are chosen with --methods")


def prepare_study(settings: StudySettings, outdir: str | Path, overwrite: bool = False) -> Study:
    """Validate everything (scenario per method, gains, overrides, options); nothing runs or is written.

    Raises :class:`~quadfleet.errors.ScenarioError` (or ``ConnectionError_``). The tasks are made when
    the executor takes them; the first run's scenario is validated here, as every one is when made.
    A folder that holds an earlier study (:func:`earlier_study`) is an error unless ``overwrite``: then
    the earlier study's files are removed when the study starts, so none of its run logs stays beside the
    new ones (other files in the folder are left alone).
    """
    from quadfleet.cosim.builder import build_system
    from quadfleet.scenarios.loader import load_scenario

    check_settings(settings)
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise ScenarioError("--output", str(outdir), "exists and is not a folder")
    earlier = earlier_study(outdir)
    refuse_earlier(outdir, earlier, overwrite)
    duration = settings.window if settings.duration is None else float(settings.duration)
    bases: dict[str, dict[str, Any]] = {}
    for m in settings.methods:
        overrides = [f"method={m}", f"duration={duration!r}", *settings.overrides]
        sc = load_scenario(settings.scenario, overrides, max_steps=settings.max_steps)
        build_system(sc)  # the method's gain tables are checked by the components' parameter specs
        bases[m] = sc
    first = bases[settings.methods[0]]
    nominal = np.array(first["fleet"]["initial_position"], dtype=float)
    for m, sc in bases.items():
        if not np.array_equal(np.array(sc["fleet"]["initial_position"], dtype=float), nominal):
            raise ScenarioError("fleet.initial_position", m, "the methods' scenarios start from different positions")
    seed = int(first.get("seed", 0)) if settings.seed is None else int(settings.seed)
    draws = LazyDraws(nominal, settings.runs, seed)
    holds = {m: disturbance_hold(sc) if settings.hold is None else float(settings.hold) for m, sc in bases.items()}
    tasks = TaskList(settings, bases, draws, outdir, holds)
    _ = tasks[0]  # the first run's scenario, validated as every run's will be
    run_duration = float(first["duration"])
    notes = []
    if run_duration < settings.window:
        notes.append(
            f"the runs last {run_duration:g} s, less than the {settings.window:g} s window: the convergence "
            f"times are over [0, {run_duration:g}] s"
        )
    name = str(first.get("name") or "scenario")
    return Study(
        settings, outdir, name, seed, run_duration, draws, tasks, notes, replaces=with_folders(earlier, outdir)
    )


def with_overrides(settings: StudySettings, extra: Sequence[str]) -> StudySettings:
    """``settings`` with more ``--set`` overrides after its own (they win)."""
    return replace(settings, overrides=(*settings.overrides, *extra))

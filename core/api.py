"""The Python API: run a scenario, load a log, run a Monte Carlo study; results as numpy arrays.

::

    import quadfleet

    res = quadfleet.run("paper-sim1", {"duration": 15}, output="sim1.mcap", overwrite=True)
    print(res.summary())                         # the key metrics of `quadfleet analyze`
    res.metrics["convergence_time_s"]            # every metric, as `quadfleet analyze --json`
    res.t, res.positions                         # (T,), (T, N, 3): every logged step
    res.plant.velocity, res.outer.n_gain         # every output at the detail rate (res.plant.t)
    res = quadfleet.load("sim1.mcap")            # the same object from any log
    study = quadfleet.montecarlo(runs=5, output="mc")
    study.table                                  # Table 1 rows (dicts)

Everything comes from the log (the analysis never re-simulates): :func:`run` writes it, then reads it
back as :func:`load` does. Followers are the second axis of every fleet array (index ``j - 1`` for
follower ``j``). ``to_pandas()`` needs pandas (``pip install "quadfleet[pandas]"``); nothing else does.
The ``quadfleet`` command is built on these functions.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from quadfleet.errors import ScenarioError
from quadfleet.scenarios.checks import MAX_STEPS

if TYPE_CHECKING:
    import pandas

    from quadfleet.analysis.runseries import RunSeries

#: the components whose every output a log holds (``/detail/<role>``, or ``/signals/<role>`` in a full log)
ROLES = ("plant", "leader", "outer", "inner")
#: the analysis options of :func:`load` and :func:`run` (those of ``quadfleet analyze``)
ANALYSIS_OPTIONS = ("threshold", "window", "attitude_threshold", "residual_span", "hold")


class OutputExistsError(ScenarioError):
    """The log file exists and ``overwrite`` was not given (the CLI: exit 2, nothing written)."""

    def __init__(self, path: Path):
        super().__init__("--output", str(path), "exists; pass --overwrite (overwrite=True) to replace it")


def _pandas():
    try:
        import pandas
    except ImportError:  # an optional extra
        raise ImportError('to_pandas() needs pandas: pip install "quadfleet[pandas]" (or pip install pandas)') from None
    return pandas


def _columns(name: str, values: np.ndarray) -> dict[str, np.ndarray]:
    """Flat table columns of one (T, ...) field: ``name`` for scalars, ``name[1]`` per follower,
    ``name[1].x`` per follower and axis (``[1].0`` beyond x, y, z)."""
    if values.ndim == 1:
        return {name: values}
    flat = values.reshape(len(values), values.shape[1], -1)
    axes = "xyz" if flat.shape[2] == 3 else "xyzw" if flat.shape[2] == 4 else None
    out = {}
    for j in range(flat.shape[1]):
        if flat.shape[2] == 1 and values.ndim == 2:
            out[f"{name}[{j + 1}]"] = flat[:, j, 0]
            continue
        for c in range(flat.shape[2]):
            out[f"{name}[{j + 1}].{axes[c] if axes else c}"] = flat[:, j, c]
    return out


@dataclass
class TimeSeries:
    """Fields on one time grid: ``t`` (T,) in s and ``fields[name]`` (T, ...) numpy arrays, also as
    attributes (``ts.velocity``); fleet arrays have the follower on axis 1."""

    t: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __getattr__(self, name: str) -> np.ndarray:
        fields = self.__dict__.get("fields", {})
        if name in fields:
            return fields[name]
        raise AttributeError(f"no field '{name}' (fields: {', '.join(fields) or 'none'})")

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]

    def __contains__(self, name: str) -> bool:
        return name in self.fields

    def __len__(self) -> int:
        return len(self.t)

    @property
    def names(self) -> list[str]:
        return list(self.fields)

    def to_pandas(self) -> pandas.DataFrame:
        """One row per sample, index ``t`` (s); a column per follower and axis (``velocity[2].z``)."""
        pd = _pandas()
        cols: dict[str, np.ndarray] = {}
        for name, values in self.fields.items():
            cols.update(_columns(name, values))
        return pd.DataFrame(cols, index=pd.Index(self.t, name="t"))


@dataclass
class Result:
    """One run, from its log: metrics, the time series, how it ended. Made by :func:`run` and :func:`load`.

    Every logged step (the plant's grid ``t``): ``positions`` (T, N, 3) m, ``leader_positions`` (T, 3),
    ``formation_errors`` (T, N, 3) p_j − p0 − D_j. The controllers' samples: ``controls`` (``thrust``
    (T, N) N, ``torque`` (T, N, 3) N·m, ``attitude_error`` (T, N, 4) [q1 q2 q3 η]). Every output of each
    component at the detail rate (every step in a full log): ``plant`` (``position``, ``velocity``,
    ``quaternion``, ``angular_velocity``), ``leader``, ``outer`` (commands and internals: ``thrust_vector``,
    ``attitude_desired``, ``n_gain``, ``rho``, ``y``, ...), ``inner`` (``torque``, ``s_gain``, ``x``, ``a``, ...).
    """

    log_path: Path
    metrics: dict[str, Any]
    t: np.ndarray
    positions: np.ndarray
    leader_positions: np.ndarray
    formation_errors: np.ndarray
    controls: TimeSeries
    plant: TimeSeries
    leader: TimeSeries
    outer: TimeSeries
    inner: TimeSeries
    scenario: dict[str, Any]
    #: wall-clock seconds of the simulation (``None`` for a loaded log)
    wall_time: float | None = None
    #: the command's exit code for this run: 0 completed, 1 diverged or failed, 130/143 interrupted
    exit_code: int = 0
    #: communication steps completed (the log's ``run`` metadata; ``None`` for an unfinished log)
    steps: int | None = None
    run_series: RunSeries | None = field(default=None, repr=False)

    @property
    def status(self) -> str:
        """``completed``, ``diverged``, ``component_error``, ``interrupted``, ``error`` or ``unfinished``."""
        return str(self.metrics["status"])

    @property
    def reason(self) -> str:
        return str(self.metrics.get("reason") or "")

    @property
    def n(self) -> int:
        """The number of followers."""
        return int(self.positions.shape[1])

    @property
    def method(self) -> str:
        return str(self.metrics.get("method"))

    def __repr__(self) -> str:
        return (
            f"Result({self.metrics.get('scenario')!r} [{self.method}], {self.status}, {self.n} followers, "
            f"{len(self.t)} samples, log={str(self.log_path)!r})"
        )

    def summary(self) -> str:
        """The key metrics in a few lines (what ``quadfleet run`` prints at the end)."""
        from quadfleet.analysis.report import format_summary

        return format_summary(self.metrics, self.wall_time, self.steps)

    def to_pandas(self) -> pandas.DataFrame:
        """Every logged step as one table: index ``t`` (s), columns ``position[j].x``, ``leader_position.x``,
        ``formation_error[j].x``; the detail topics: ``plant.to_pandas()``, ``outer.to_pandas()``, ..."""
        pd = _pandas()
        cols = _columns("position", self.positions)
        cols.update({f"leader_position.{a}": self.leader_positions[:, k] for k, a in enumerate("xyz")})
        cols.update(_columns("formation_error", self.formation_errors))
        return pd.DataFrame(cols, index=pd.Index(self.t, name="t"))

    def plot(self, outdir: str | Path = "figures", fmt: str = "png", dpi: int | None = None) -> list[Path]:
        """Write this run's figures (those of ``quadfleet plot``) into ``outdir``; returns the paths."""
        from quadfleet.analysis.plots import plot_runs

        return plot_runs([self._series()], [self.log_path], outdir, fmt=fmt, dpi=dpi)

    def _series(self) -> RunSeries:
        if self.run_series is None:
            from quadfleet.analysis.plots import PLOT_FIELDS
            from quadfleet.analysis.runseries import load_run

            self.run_series = load_run(self.log_path, PLOT_FIELDS)
        return self.run_series


def _topic_fields(path: Path) -> dict[str, list[str]]:
    """Every CDR field of the ``/signals`` and ``/detail`` topics of a log, from its schemas (the summary at
    the end of the file, or the channel records of a file cut before it)."""
    from quadfleet.runlog import cdr
    from quadfleet.runlog.scanner import McapScanner

    channels = []

    def select(ch):
        channels.append(ch)
        return None

    try:
        from mcap.reader import make_reader

        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        if summary is None:
            raise ValueError("no summary")
        found = [(c.topic, summary.schemas[c.schema_id]) for c in summary.channels.values() if c.schema_id]
        schemas = [(topic, s.encoding, s.data) for topic, s in found]
    except Exception:  # noqa: BLE001 - cut or damaged: the scanner reads the channel records it can
        McapScanner(path, select, 0).scan()
        schemas = [(c.topic, c.schema_encoding, c.schema_data) for c in channels]
    out: dict[str, list[str]] = {}
    for topic, encoding, data in schemas:
        if encoding == "ros2msg" and topic.startswith(("/signals/", "/detail/")):
            try:
                lay = cdr.parse_ros2msg(data.decode("utf-8", "replace"))
                out[topic] = [f.name for f in lay.fields if f.name != "t"]
            except cdr.CdrSchemaError:
                continue
    return out


def _component(run: RunSeries, role: str, order: Mapping[str, list[str]]) -> TimeSeries:
    """Every output of ``role``: ``/detail/<role>`` (a compact log), else ``/signals/<role>`` (a full log);
    the fields in the message's order."""
    for topic in (f"/detail/{role}", f"/signals/{role}"):
        s = run.log.series.get(topic)
        if s is not None and len(s):
            return TimeSeries(s.t, {name: s[name] for name in order.get(topic, s.fields) if name in s})
    return TimeSeries(np.zeros(0))


def load(path: str | Path, **analysis: Any) -> Result:
    """Read a run log into a :class:`Result` (metrics as ``quadfleet analyze``, every logged series).

    ``analysis``: the options of ``quadfleet analyze`` (``threshold``, ``window``, ``attitude_threshold``,
    ``residual_span``, ``hold``). Raises :class:`quadfleet.runlog.reader.LogFormatError` for a file that is
    not a quadfleet log; a truncated log is read as far as it goes (``metrics["warnings"]``).
    """
    from quadfleet.analysis.report import analyze_run
    from quadfleet.analysis.runseries import load_run
    from quadfleet.runlog.reader import SIGNALS_INNER, SIGNALS_OUTER, LogFormatError

    unknown = set(analysis) - set(ANALYSIS_OPTIONS)
    if unknown:
        names = ", ".join(sorted(unknown))
        raise TypeError(f"unknown analysis option(s) {names} (options: {', '.join(ANALYSIS_OPTIONS)})")
    path = Path(path)
    if not path.is_file():
        raise LogFormatError(f"{path}: no such file")
    extra = {topic: names for topic, names in _topic_fields(path).items() if topic.split("/")[2] in ROLES}
    run = load_run(path, extra)
    metrics = analyze_run(run, **analysis)
    controls: dict[str, np.ndarray] = {}
    t_controls = np.zeros(0)
    for topic, name in ((SIGNALS_OUTER, "thrust"), (SIGNALS_INNER, "torque"), (SIGNALS_INNER, "attitude_error")):
        s = run.log.series.get(topic)
        if s is not None and name in s:
            t_controls = s.t if not len(t_controls) else t_controls
            if len(s.t) == len(t_controls):
                controls[name] = s[name]
    return Result(
        log_path=path,
        metrics=metrics,
        t=run.t,
        positions=run.positions,
        leader_positions=run.leader,
        formation_errors=run.xi,
        controls=TimeSeries(t_controls, controls),
        plant=_component(run, "plant", extra),
        leader=_component(run, "leader", extra),
        outer=_component(run, "outer", extra),
        inner=_component(run, "inner", extra),
        scenario=run.scenario,
        exit_code=_exit_code(metrics["status"], run.log.run),
        steps=_int((run.log.run or {}).get("steps")),
        run_series=run,
    )


def _int(text: str | None) -> int | None:
    try:
        return None if text is None else int(text)
    except ValueError:
        return None


def _exit_code(status: str, meta: Mapping[str, str] | None) -> int:
    if status == "completed":
        return 0
    if status == "interrupted":
        reason = (meta or {}).get("reason", "")
        return 143 if "SIGTERM" in reason else 130
    return 1


def override_strings(overrides: Mapping[str, Any] | Iterable[str] | None) -> list[str]:
    """``--set`` strings from ``{"outer.k1": 0.1, "method": "ftc"}`` (Python values, written as TOML) or
    from ``["outer.k1=0.1", ...]`` as given."""
    from quadfleet.scenarios.loader import dumps

    if overrides is None:
        return []
    if isinstance(overrides, Mapping):
        out = []
        for key, value in overrides.items():
            if isinstance(value, np.ndarray):
                value = value.tolist()
            text = dumps({"v": value}).split("=", 1)[1].strip()
            out.append(f"{key}={text}")
        return out
    if isinstance(overrides, str):
        return [overrides]
    return [str(o) for o in overrides]


def load_scenario_spec(
    scenario: str | Path | Mapping[str, Any] | None,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
    max_steps: int | None = MAX_STEPS,
) -> dict[str, Any]:
    """The validated scenario: a built-in name, a TOML file, or a dict (a whole scenario, or one that says
    ``extends = "paper-sim1"`` and gives what differs), with the overrides applied and checked as far as
    anything can be before t = 0 (``max_steps``: the most communication steps a run may have, None: no
    limit; ``scenarios.checks.check_before_running``). Raises ScenarioError."""
    from quadfleet.scenarios.checks import check_before_running
    from quadfleet.scenarios.loader import apply_override, check_integer_range, deep_merge, load_scenario
    from quadfleet.scenarios.schema import validate

    sets = override_strings(overrides)
    if not isinstance(scenario, Mapping):
        return load_scenario(None if scenario is None else str(scenario), sets, max_steps=max_steps)
    sc = copy.deepcopy(dict(scenario))
    parent = sc.pop("extends", None)
    if parent is not None:
        if not isinstance(parent, str):
            raise ScenarioError("extends", parent, "expected the name of a built-in scenario or a file path")
        sc = deep_merge(load_scenario(parent), sc)
    for assignment in sets:
        apply_override(sc, assignment)
    check_integer_range(sc)
    validate(sc)
    check_before_running(sc, max_steps)
    return sc


def default_output(scenario: str | Path | Mapping[str, Any] | None, sc: Mapping[str, Any]) -> Path:
    """The log a run writes without ``output``: ``<scenario>.mcap`` in the working folder, the scenario
    being the built-in name or the file's stem (a dict: its ``name``), with ``-<method>`` when the method
    is not the scenario's own (``quadfleet run --set method=ftc`` writes ``paper-sim1-ftc.mcap``)."""
    from quadfleet.scenarios.loader import DEFAULT_SCENARIO, load_scenario

    if isinstance(scenario, Mapping):
        stem = str(sc.get("name") or "scenario")
        own = scenario.get("method", sc.get("method"))
        if own is None and isinstance(scenario.get("extends"), str):
            own = load_scenario(scenario["extends"]).get("method")
    else:
        spec = str(scenario or DEFAULT_SCENARIO)
        stem = Path(spec).stem if spec.endswith(".toml") or Path(spec).is_file() else spec
        own = load_scenario(spec).get("method")
    method = str(sc.get("method"))
    return Path(f"{stem}.mcap" if own == method or stem.endswith(f"-{method}") else f"{stem}-{method}.mcap")


def prepare(
    scenario: str | Path | Mapping[str, Any] | None,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
    output: str | Path | None = None,
    overwrite: bool = False,
    max_steps: int | None = MAX_STEPS,
) -> tuple[dict[str, Any], Path]:
    """The validated scenario and the log path :func:`run` would use; ScenarioError (or
    :class:`OutputExistsError`) for bad input and OutputError for a destination that cannot hold a log
    (a folder, a device, the scenario file or a file it extends), before anything is written."""
    from quadfleet.cosim.output import check_output_path

    sc = load_scenario_spec(scenario, overrides, max_steps)
    out = Path(output) if output is not None else default_output(scenario, sc)
    check_output_path(out, _protected(scenario))
    if out.exists() and not overwrite:
        raise OutputExistsError(out)
    return sc, out


def _protected(scenario: str | Path | Mapping[str, Any] | None) -> list:
    """The files a run of ``scenario`` must never write its log over: the scenario file and every file of
    its ``extends`` chain (a dict: the chain of the scenario it extends)."""
    from quadfleet.scenarios.loader import protected_files

    if isinstance(scenario, Mapping):
        parent = scenario.get("extends")
        return protected_files(parent) if isinstance(parent, str) else []
    return protected_files(None if scenario is None else str(scenario))


def run(
    scenario: str | Path | Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
    *,
    output: str | Path | None = None,
    overwrite: bool = False,
    progress: Any = None,
    invocation: Mapping[str, str] | None = None,
    max_steps: int | None = MAX_STEPS,
    **analysis: Any,
) -> Result:
    """Simulate a scenario, write its log and return the :class:`Result` read back from the log.

    ``scenario``: a built-in name (default ``paper-sim1``), a TOML file, or a dict (``{"extends":
    "paper-sim1", "duration": 15}``). ``overrides``: ``{"outer.k1": 0.1, "method": "ftc"}`` or ``--set``
    strings. ``output``: the log (default :func:`default_output`); an existing file is replaced only with
    ``overwrite=True`` (else :class:`OutputExistsError`, nothing written). ``progress``: ``callable(k,
    n_steps)``. ``max_steps``: refuse a run of more communication steps (None: no limit). ``analysis``:
    options of the metrics (:func:`load`). A diverged or failed run still returns its result (``status``,
    ``reason``, ``exit_code``); bad input raises ScenarioError (a destination that cannot hold the log:
    OutputError), before anything is written.
    """
    from quadfleet.cosim.runner import run_scenario
    from quadfleet.runlog.reader import LogFormatError

    sc, out = prepare(scenario, overrides, output, overwrite, max_steps)
    if invocation is None:  # what defines the run, not where its log goes: the same run, the same bytes
        invocation = {
            "interface": "python",
            "scenario": "<dict>" if isinstance(scenario, Mapping) else str(scenario or "paper-sim1"),
            "overrides": " ".join(override_strings(overrides)),
        }
    res = run_scenario(sc, out, progress=progress, invocation=invocation, protect=_protected(scenario))
    try:
        result = load(res.log_path, **analysis)
    except LogFormatError as exc:
        if res.status == "completed":
            raise
        result = _unmeasured(res, sc, exc)  # e.g. an OS error cut the log before every topic had a sample
    result.wall_time = res.wall_time
    result.exit_code = res.exit_code
    return result


def _unmeasured(res: Any, sc: Mapping[str, Any], error: Exception) -> Result:
    """The :class:`Result` of a failed run whose log holds too little to measure: how the run ended
    (``metrics["analysed"]`` False, the reason the log cannot be read in ``warnings``), no series."""
    n = len(sc["fleet"]["initial_position"])
    metrics = {
        "log": str(res.log_path),
        "scenario": sc.get("name"),
        "method": sc.get("method"),
        "followers": n,
        "status": res.status,
        "reason": res.reason,
        "t_end_s": res.t_end,
        "failed_at_s": res.failed_at,
        "duration_s": float(sc["duration"]),
        "analysed": False,
        "warnings": [f"the log cannot be measured: {error}"],
    }
    empty = TimeSeries(np.zeros(0))
    return Result(
        log_path=Path(res.log_path),
        metrics=metrics,
        t=np.zeros(0),
        positions=np.zeros((0, n, 3)),
        leader_positions=np.zeros((0, 3)),
        formation_errors=np.zeros((0, n, 3)),
        controls=empty,
        plant=empty,
        leader=empty,
        outer=empty,
        inner=empty,
        scenario=dict(sc),
        steps=res.steps,
    )


@dataclass
class Study:
    """A Monte Carlo study's results (its folder's ``summary.json``): ``table`` (Table 1: one row per
    method: runs, n, mean_s, variance_s2, min_s, max_s, failures), ``runs`` (one record per run), the
    folder and the whole ``summary``."""

    folder: Path
    summary: dict[str, Any]

    @property
    def table(self) -> list[dict[str, Any]]:
        return self.summary["table"]

    @property
    def runs(self) -> list[dict[str, Any]]:
        return self.summary["runs"]

    def table_markdown(self) -> str:
        """Table 1 as ``table1.md`` has it."""
        from quadfleet.analysis.montecarlo import table_markdown

        return table_markdown(self.summary)

    def to_pandas(self) -> pandas.DataFrame:
        """Table 1 as a DataFrame (one row per method); ``runs_to_pandas()`` for the runs."""
        return _pandas().DataFrame(self.table).set_index("method")

    def runs_to_pandas(self) -> pandas.DataFrame:
        """One row per run: method, run, outcome, convergence times, separations, residual (as ``runs.csv``)."""
        import io

        from quadfleet.analysis.montecarlo import runs_csv

        return _pandas().read_csv(io.StringIO(runs_csv(self.summary)))

    def plot(self, outdir: str | Path | None = None, fmt: str = "png", dpi: int | None = None) -> list[Path]:
        """The Monte Carlo figures (those of ``quadfleet plot --montecarlo``); returns the paths."""
        from quadfleet.analysis.mc_plots import plot_montecarlo

        return plot_montecarlo(self.folder, outdir, fmt=fmt, dpi=dpi)


def montecarlo(
    scenario: str | None = None,
    *,
    runs: int = 20,
    methods: Iterable[str] = ("aftntsc", "ftc", "ccfc"),
    output: str | Path = "mc",
    seed: int | None = None,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
    workers: int | None = None,
    keep_logs: bool = True,
    overwrite: bool = False,
    progress: Any = None,
    **settings: Any,
) -> Study:
    """Run the Monte Carlo study (Table 1 of the paper, ``quadfleet montecarlo``) into the folder ``output``.

    Each run starts from initial positions drawn around the scenario's (the same draws for every method),
    is simulated, logged and measured from its log. ``settings``: further fields of
    :class:`quadfleet.analysis.montecarlo.StudySettings` (``duration``, ``threshold``, ``window``, ``hold``,
    ...). ``progress``: ``callable(done, total, record)``. A folder that holds an earlier study raises
    ScenarioError unless ``overwrite`` (then its files are replaced). Returns the :class:`Study` (also in
    ``output/summary.json``, ``table1.md``, ``runs.csv``).
    """
    from quadfleet.analysis.montecarlo import StudySettings, prepare_study, run_study

    study = prepare_study(
        StudySettings(
            scenario=scenario,
            methods=tuple(methods),
            runs=int(runs),
            seed=seed,
            overrides=tuple(override_strings(overrides)),
            keep_logs=keep_logs,
            **settings,
        ),
        output,
        overwrite,
    )
    summary = run_study(study, workers=workers, progress=progress)
    return Study(Path(output), summary)


def load_study(folder: str | Path) -> Study:
    """A finished study from its folder (``summary.json``)."""
    import json

    folder = Path(folder)
    return Study(folder, json.loads((folder / "summary.json").read_text(encoding="utf-8")))

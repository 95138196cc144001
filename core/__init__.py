"""quadfleet: co-simulation of a quadrotor formation under the AFTNTSC controller.

The Python API (:mod:`quadfleet.api`; imported on first use, so ``import quadfleet`` stays fast)::

    import quadfleet

    res = quadfleet.run("paper-sim1", {"duration": 15}, output="sim1.mcap", overwrite=True)
    print(res.summary())            # convergence times, separations, residual, peaks
    res.t, res.positions            # numpy arrays: (T,), (T, N, 3)
    res = quadfleet.load("sim1.mcap")
    study = quadfleet.montecarlo(runs=5, output="mc")

- :func:`run` — simulate a scenario (built-in name, TOML file or dict, with overrides), write its MCAP
  log and return a :class:`Result` (metrics as ``quadfleet analyze``, the time series, the log path);
- :func:`load` — the same :class:`Result` from any log;
- :func:`montecarlo` / :func:`load_study` — a Monte Carlo study (Table 1) and its :class:`Study`;
- :func:`scenario` — the validated scenario dict (what a run would use).

The package is assembled from the repository's top-level folders (see pyproject.toml):
``quadfleet.components`` (the math), ``quadfleet.cosim`` (master algorithm, system builder, FMU adapters,
runner), ``quadfleet.runlog`` (the MCAP log format), ``quadfleet.scenarios`` (TOML scenarios),
``quadfleet.fmus`` (FMU exporters), ``quadfleet.analysis`` (metrics and plots from logs) and
``quadfleet.cli`` (the ``quadfleet`` command, built on this API).
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

#: the names this package exports from :mod:`quadfleet.api`
_API = {
    "run": "run",
    "load": "load",
    "montecarlo": "montecarlo",
    "load_study": "load_study",
    "scenario": "load_scenario_spec",
    "Result": "Result",
    "Study": "Study",
    "TimeSeries": "TimeSeries",
    "OutputExistsError": "OutputExistsError",
}
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        from quadfleet import api

        return getattr(api, _API[name])
    raise AttributeError(f"module 'quadfleet' has no attribute '{name}'")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))

"""Analysis of run logs (MCAP): metrics, the ``analyze`` report, the ``plot`` figures, Monte Carlo studies.

- ``runseries``: one run's aligned series (positions, leader, formation errors, controllers);
- ``metrics``: the pure metric functions, shared with the Monte Carlo study;
- ``report``: the ``quadfleet analyze`` report (dict / JSON / table);
- ``plots``, ``mc_plots``: the ``quadfleet plot`` figures;
- ``montecarlo``: the Monte Carlo study (Table 1) and sweeps.

Logs are read through :mod:`quadfleet.runlog` (the log format's one home). Nothing here imports the
simulation master: the analysis reads the log only.
"""

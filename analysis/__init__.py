"""Analysis of run logs (MCAP): metrics, the ``analyze`` report and the ``plot`` figures.

- ``mcapscan``: fast sequential MCAP scanner (chunks decompressed in a worker thread, stops cleanly at
  the first unreadable record of a truncated or damaged file);
- ``logreader``: decodes chosen fields of chosen topics into numpy time series;
- ``runseries``: one run's aligned series (positions, leader, formation errors, controllers);
- ``metrics``: the pure metric functions (spec §6), shared with the Monte Carlo study;
- ``report``: the ``quadfleet analyze`` report (dict / JSON / table);
- ``plots``: the ``quadfleet plot`` figures;
- ``synthetic``: logs written from arrays through the real writer (tests, closed-form examples).

Nothing here imports the simulation master: the analysis reads the log only.
"""

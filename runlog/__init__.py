"""The run log's format, in one place for the co-simulation (writing) and the analysis (reading).

- ``writer``: the MCAP writer (chunks, indexes, statistics, CRCs);
- ``cdr``: fixed-layout CDR messages and their ``ros2msg`` schemas;
- ``foxglove``: Foxglove schemas and the 3D scene's byte templates;
- ``recorder``: one run's log (:class:`~quadfleet.runlog.recorder.RunLog`): topics, staging, metadata;
- ``scanner``: the fast sequential MCAP reader, safe on truncated and damaged files;
- ``reader``: chosen fields of chosen topics as numpy time series.
"""

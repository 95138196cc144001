"""quadfleet: co-simulation of a quadrotor formation under the AFTNTSC controller.

The package is assembled from the repository's top-level folders (see pyproject.toml):
``quadfleet.components`` (the math, one module per component), ``quadfleet.cosim`` (master algorithm,
system builder, FMU adapters, MCAP log), ``quadfleet.scenarios`` (TOML scenarios and their validation),
``quadfleet.fmus`` (FMU exporters), ``quadfleet.analysis`` (metrics and plots from logs) and
``quadfleet.cli`` (the ``quadfleet`` command).
"""

__version__ = "0.1.0"

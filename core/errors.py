"""Error types shared by every layer, so the CLI can map them to exit codes in one place."""


class QuadfleetError(Exception):
    """Base class of every error quadfleet raises on purpose."""


class ScenarioError(QuadfleetError):
    """Bad user input: a scenario field, a --set override or a CLI option (exit code 2).

    The message names the field and the offending value.
    """

    def __init__(self, field: str, value: object, reason: str):
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{field} = {value!r}: {reason}")


class ConnectionError_(QuadfleetError):
    """A system description whose connections do not fit the components' variable tables (exit code 2)."""


class ComponentError(QuadfleetError):
    """A component failed while stepping; carries the component name and the simulation time."""

    def __init__(self, component: str, time: float, reason: str):
        self.component = component
        self.time = time
        self.reason = reason
        super().__init__(f"component '{component}' failed at t = {time:.6f} s: {reason}")


class DivergenceError(QuadfleetError):
    """The simulated state left the physically meaningful set (NaN/Inf, quaternion drift, collision)."""

    def __init__(self, time: float, reason: str):
        self.time = time
        self.reason = reason
        super().__init__(f"run diverged at t = {time:.6f} s: {reason}")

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
        # a key may hold any character (TOML quoted keys): escaped, so that the message stays one line
        shown = field if field.isprintable() else repr(field)[1:-1]
        super().__init__(f"{shown} = {value!r}: {reason}")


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


class OutputError(QuadfleetError):
    """A file could not be written: an OS error (permission, read-only file system, no space, file-size
    limit, name too long, ...) or a destination that cannot hold the output (a FIFO, a device, a folder).

    ``path`` is the destination the user named; the message is one line: the path and the reason, and
    the option that named the path if given (``--output = 'x.mcap': ...``). Before a run starts this is
    bad input (exit 2); during a run it stops the run (exit 1, the log is finished as far as it could
    be written).
    """

    def __init__(self, path: object, reason: str, field: str | None = None):
        self.path = str(path)
        self.reason = reason
        self.field = field
        head = f"{field} = {self.path!r}" if field else f"cannot write {self.path!r}"
        super().__init__(f"{head}: {reason}")


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived while a command was preparing (nothing written yet) or could stop at once.

    A ``BaseException`` like ``KeyboardInterrupt``, so ``except Exception`` blocks let it through and the
    ``finally`` blocks on its way out remove temporary files; the command exits with ``128 + signum``.
    """

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


#: the signal the command's handler took (None: none), and whether nothing has handled it yet. Python drops
#: an exception that a signal handler raises inside a weakref callback, a ``__del__`` or an import lock's
#: clean-up, so a command may go on without seeing its :class:`Interrupted`; whatever commits output
#: checks the record first, and code that catches the exception on purpose marks it handled.
_interrupt_taken: int | None = None
_interrupt_pending = False


def record_interrupt(signum: int) -> None:
    """Note that the command's signal handler took ``signum`` (it raises :class:`Interrupted` next)."""
    global _interrupt_taken, _interrupt_pending
    _interrupt_taken, _interrupt_pending = int(signum), True


def interrupt_taken() -> int | None:
    """The signal the command's handler took, or None."""
    return _interrupt_taken


def interrupt_handled() -> None:
    """The :class:`Interrupted` was caught on purpose (a study that writes the summary of its finished
    runs): output may be committed again."""
    global _interrupt_pending
    _interrupt_pending = False


def interrupt_pending() -> int | None:
    """The signal taken and not handled yet, or None."""
    return _interrupt_taken if _interrupt_pending else None


def raise_if_interrupted() -> None:
    """Raise :class:`Interrupted` again if the command's handler took a signal that nothing has handled
    (its exception may have been dropped on the way)."""
    if _interrupt_pending:
        raise Interrupted(_interrupt_taken)

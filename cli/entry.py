"""The ``quadfleet`` console script (and ``python -m quadfleet.cli``): signals handled from the first instant.

This module imports nothing heavy: :func:`entry` installs the SIGINT/SIGTERM handlers before click and
the command modules are imported, so a signal at any moment ends the command with exit 130 / 143 and
one line on stderr, never a traceback or click's "Aborted!" (exit 1). The handler records the signal and
raises :class:`~quadfleet.errors.Interrupted`; on its way out every ``finally`` removes the temporary files of
the command (an unstarted run log, a half-written table), and the parts that must finish cleanly install
their own handlers meanwhile (a run's step loop stops at its next step and finishes its log; a Monte Carlo
study stops its workers and writes the summary of the finished runs). A second signal while the first
one is being handled is ignored, so that the clean-up itself is not cut short. Python drops the
exception when the signal lands in a weakref callback or an import lock's clean-up; the record catches
that case: no output is committed after it (``core.files.AtomicOutput.commit``, the run's start) and the
command still exits 130 / 143.

Only the interpreter's own start-up (before this module runs, a few tens of ms) keeps Python's default
behaviour: SIGINT raises KeyboardInterrupt, SIGTERM ends the process (the shell reports 130 / 143 either
way).
"""

from __future__ import annotations

import os
import signal
import sys
import warnings

from quadfleet.errors import Interrupted, interrupt_pending, interrupt_taken, raise_if_interrupted, record_interrupt


def _on_signal(signum: int, frame: object) -> None:
    if interrupt_taken() is not None:  # already stopping: let the clean-up finish
        return
    record_interrupt(signum)
    raise Interrupted(signum)


def _quiet_dropped_interrupt(info) -> None:
    """Python prints an exception it had to drop; a dropped :class:`Interrupted` is recorded and raised
    again later (:func:`~quadfleet.errors.raise_if_interrupted`), so it needs no traceback."""
    if not isinstance(info.exc_value, Interrupted):
        sys.__unraisablehook__(info)


def install_signal_handlers() -> None:
    """SIGINT and SIGTERM raise :class:`Interrupted` (in the main thread, where signals are handled).

    A signal the command was started with ignored stays ignored, as Python itself does for SIGINT (a
    shell starts background jobs with SIGINT ignored, so that Ctrl-C reaches only the foreground job).
    """
    sys.unraisablehook = _quiet_dropped_interrupt
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, _on_signal)


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """Warnings as one line without the source file and line (library warnings reach users too)."""
    return f"warning: {message}\n"


def _interrupted(signum: int) -> int:
    """Say that the command was interrupted; its exit code (128 + signum)."""
    _say(f"interrupted by {signal.Signals(signum).name}")
    return Interrupted(signum).exit_code


def _say(line: str) -> None:
    try:
        sys.stderr.write(line + "\n")
    except (OSError, ValueError):
        pass


def entry() -> None:
    """Run the ``quadfleet`` command and exit with its code.

    (quadfleet's FMU library leaves nothing to run at process exit, so a process that loaded FMUs exits
    normally: docs/fmus.md.)"""
    install_signal_handlers()
    # one BLAS thread: quadfleet's matrices are tiny, and OpenBLAS's thread pool costs address space (and
    # hangs at start-up when a memory limit leaves no room for it)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    warnings.formatwarning = _one_line_warning
    try:
        try:
            from quadfleet.cli.main import main

            main()
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        raise_if_interrupted()  # a signal whose exception was dropped on the way
    except Interrupted as exc:
        code = _interrupted(exc.signum)
    except OSError as exc:  # one the command did not expect (its own are reported where they happen)
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        _say(f"error: {exc.strerror or exc}{where}")
        code = 1
    except MemoryError:
        _say("error: not enough memory")
        code = 1
    except ImportError as exc:  # a shared library that cannot be mapped (a memory limit) or is missing
        _say(f"error: cannot load a library ({exc})")
        code = 1
    # from here on a signal ends the process the default way (the shell reports 130 / 143): raised now, an
    # Interrupted would be dropped by the interpreter's shut-down and the command would exit 0
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is _on_signal:
            signal.signal(sig, signal.SIG_DFL)
    late = interrupt_pending()
    if code == 0 and late is not None:  # taken after the last check above
        code = _interrupted(late)
    sys.exit(code)

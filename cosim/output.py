"""A run's output file: the destination checked before the run, the log ended on every exit path.

The runner (``cosim.runner``) calls :func:`check_output_path` before it builds anything, so a destination
that cannot hold a log (a folder, a FIFO, a device, a missing folder, a name too long, the scenario or a
file it extends) is bad input with nothing written; and :func:`end_log` at the end of every run, so that
an OS error while writing (no space, the file-size limit) becomes the run's outcome (status
``output_error``, exit 1, the log finished as far as it was written) instead of an exception.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from quadfleet.errors import OutputError
from quadfleet.files import check_destination
from quadfleet.runlog.recorder import RunLog

#: the status of a run whose log could not be written to the end
OUTPUT_ERROR = "output_error"


def check_output_path(path: str | Path, protect: Iterable[str | Path] = ()) -> Path:
    """``path`` if a log can be written there (``protect``: files never to overwrite), else
    :class:`~quadfleet.errors.OutputError` naming ``--output``, the path and the reason."""
    check_destination(path, "--output", protect)
    return Path(path)


@dataclass(frozen=True)
class EndedLog:
    """How the log of a run ended: the status and reason it holds, and where the file is."""

    status: str
    reason: str
    path: Path
    #: False when not even the end of a failed log could be written: the file at ``path`` is the partial
    #: file, cut at its last complete record, without its ``run`` metadata
    finished: bool = True


def end_log(log: RunLog, status: str, reason: str, t_end: float, event_time: float, extra: dict[str, str]) -> EndedLog:
    """Write the final ``/events`` message and finish ``log`` (moving it into place); never raises OutputError.

    ``event_time``: when the final event happens (a divergence inside a step: the failing step's end).
    An OS error on the way turns the run into ``output_error`` (the log says so); if even that end
    cannot be written, or the finished file cannot be moved to its destination, the result names the
    partial file and says why.
    """
    kind = {"completed": "finished"}.get(status, status)
    try:
        log.event(event_time, kind, reason)
    except OutputError:
        pass  # the file failed: finish() ends it as far as it was written
    try:
        status, reason = log.finish(status, reason, t_end, extra)
    except OutputError as exc:
        where = log.partial_path
        finished = log.ended is not None  # finished, but the rename failed (the message says where it is)
        if not finished and where.exists():
            return EndedLog(OUTPUT_ERROR, f"{exc}; the partial log (unfinished) is '{where}'", where, False)
        return EndedLog(OUTPUT_ERROR, str(exc), where if where.exists() else log.path, finished)
    return EndedLog(status, reason, log.path)

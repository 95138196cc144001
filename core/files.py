"""Output files that are never lost or half-written: a new file beside the destination, moved into place.

Every file quadfleet writes (run logs, study tables, figures, generated scenarios) goes through here:

- :func:`check_destination` refuses, before anything is written, what cannot hold the output: a folder,
  a FIFO, a device or a socket (also behind a symlink), a file that may not be replaced (read-only,
  immutable), a missing or non-folder parent, a name longer than the file system allows, and files the
  caller protects (the scenario and the files it extends);
- :class:`AtomicOutput` writes to ``<name>.<pid>.partial`` in the destination's folder and renames it
  over the destination only when the caller commits: an earlier file stays intact through every
  failure before that, and a reader sees either the old file or the whole new one. Every OS error
  (permission, read-only file system, no space, file-size limit, name too long) becomes one
  :class:`~quadfleet.errors.OutputError` naming the destination and the reason;
- :func:`write_text` / :func:`write_bytes`: a small file written that way in one call.

A symlink destination is written through: the new file replaces the link's target, the link stays.
The new file gets the usual mode (0666 less the umask), not the earlier file's.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Iterable
from pathlib import Path

from quadfleet.errors import Interrupted, OutputError, interrupt_pending

#: name length limit when the file system does not say (``pathconf`` unavailable)
DEFAULT_NAME_MAX = 255
#: bytes gathered before one ``os.write`` (larger writes go straight to the file)
BUFFER_BYTES = 1 << 16


def describe(exc: OSError) -> str:
    """One line for an OS error: its ``strerror`` (``[Errno 28] No space left on device`` -> the text)."""
    text = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno == errno.EFBIG:
        text += " (the file-size limit, ulimit -f?)"
    return text


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return DEFAULT_NAME_MAX


def check_destination(
    path: str | Path, field: str = "--output", protect: Iterable[tuple[str | Path, str]] = ()
) -> Path:
    """The file to write for ``path`` (a symlink's target), or :class:`OutputError` saying why not.

    ``protect``: (file, what it is) of files that must never be replaced (a scenario and every file of
    its ``extends`` chain); a destination that is one of them, under any name (a hard or symbolic
    link), is refused.
    """
    shown = str(path)
    p = Path(path)

    def refuse(reason: str) -> OutputError:
        return OutputError(shown, reason, field)

    if not str(path) or str(path).endswith(os.sep):
        raise refuse("needs a file name, not a folder")
    if "\x00" in shown:
        raise refuse("a file name cannot hold a NUL character")
    try:
        target = Path(os.path.realpath(p)) if p.is_symlink() else p
        parent = target.parent if str(target.parent) else Path(".")
        if not parent.exists():
            raise refuse(f"folder '{parent}' does not exist")
        if not parent.is_dir():
            raise refuse(f"'{parent}' is not a folder")
        st = os.stat(target) if os.path.lexists(target) else None
    except OSError as exc:  # a path component too long, a loop of links, no permission to look
        raise refuse(describe(exc)) from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise refuse("is a folder, expected a file name")
        if not stat.S_ISREG(st.st_mode):
            kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode) else "a device"
            raise refuse(f"is {kind}, not a regular file: the output must be a file")
        if not os.access(target, os.W_OK):  # read-only, immutable (chattr +i) or append-only
            raise refuse("is read-only (or immutable): it cannot be replaced")
        for f, what in protect:
            try:
                same = os.path.samefile(target, f)
            except OSError:
                same = False
            if same:
                raise refuse(f"is {what}, which is never overwritten")
    limit = _name_max(parent)
    if len(os.fsencode(target.name)) > limit:
        raise refuse(f"file name too long ({len(os.fsencode(target.name))} bytes; at most {limit})")
    return target


def partial_path(target: Path) -> Path:
    """``<name>.<pid>.partial`` beside ``target`` (the name shortened to fit the file system's limit)."""
    suffix = f".{os.getpid()}.partial"
    name = os.fsencode(target.name)
    room = _name_max(target.parent if str(target.parent) else Path(".")) - len(suffix)
    if len(name) > room:
        name = name[: max(room, 1)]
    return target.with_name(os.fsdecode(name) + suffix)


class AtomicOutput:
    """A new file beside ``target``, moved over it by :meth:`commit` (or removed by :meth:`discard`).

    An OS error while creating the file raises :class:`OutputError` with ``field`` (the option that
    named the destination: bad input, nothing written). Writes are buffered (:data:`BUFFER_BYTES`).
    The first OS error while writing makes the file ``failed``: it raises :class:`OutputError`
    (naming ``shown``, the destination as the user wrote it) and every later
    :meth:`write` raises it again. :meth:`truncate` and :meth:`write_at` let a writer cut a failed
    file back to a known-good length and end it there. ``written`` counts the bytes on disk.
    Also a context manager: commit on success, discard on any exception.
    """

    def __init__(self, target: str | Path, shown: str | None = None, field: str | None = None):
        self.target = Path(target)
        self.shown = shown if shown is not None else str(target)
        self.temp = partial_path(self.target)
        self.error: OutputError | None = None
        self.closed = False
        self.written = 0
        self._buf = bytearray()
        try:
            self._fd = os.open(self.temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError as exc:
            raise OutputError(self.shown, describe(exc), field) from None

    # --- writing --------------------------------------------------------------------------------------
    def _fail(self, exc: OSError) -> OutputError:
        self.error = OutputError(self.shown, describe(exc))
        self._buf.clear()
        return self.error

    def _write_all(self, data) -> None:
        view = memoryview(data).cast("B")
        while view.nbytes:
            try:
                k = os.write(self._fd, view)
            except OSError as exc:
                raise self._fail(exc) from None
            self.written += k
            view = view[k:]

    def write(self, data) -> int:
        """Append ``data`` (bytes-like); raises :class:`OutputError` on an OS error (now or earlier)."""
        if self.error is not None:
            raise self.error
        n = memoryview(data).nbytes
        if len(self._buf) + n <= BUFFER_BYTES:
            self._buf += data
            return n
        self.flush()
        if n >= BUFFER_BYTES:
            self._write_all(data)
        else:
            self._buf += data
        return n

    def flush(self) -> None:
        if self.error is not None:
            raise self.error
        if self._buf:
            data, self._buf = self._buf, bytearray()
            self._write_all(data)

    @property
    def failed(self) -> bool:
        return self.error is not None

    def truncate(self, size: int) -> None:
        """Cut the file to ``size`` bytes (pending buffered bytes are dropped); OSError passes through."""
        self._buf.clear()
        os.ftruncate(self._fd, size)
        self.written = size

    def write_at(self, size: int, data: bytes) -> None:
        """Cut the file to ``size`` bytes and write ``data`` there; OSError passes through (the caller may
        cut further back and try again)."""
        self.truncate(size)
        view = memoryview(data)
        pos = size
        while view.nbytes:
            k = os.pwrite(self._fd, view, pos)
            pos += k
            view = view[k:]
        self.written = pos

    # --- ending ---------------------------------------------------------------------------------------
    def _close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                os.close(self._fd)
            except OSError as exc:  # a delayed write error (network file systems report them here)
                if self.error is None:
                    self.error = OutputError(self.shown, describe(exc))

    def commit(self, keep_on_failure: bool = True) -> Path:
        """Write what is buffered, close, and move the file over the destination; returns it.

        :class:`OutputError` if the data or the rename fail; the new file then stays at :attr:`temp`
        (``keep_on_failure``, for a log worth keeping) or is removed. :class:`Interrupted` (the new file
        removed) if the command's signal handler took a signal that nothing has handled.
        """
        signum = interrupt_pending()
        if signum is not None:  # the command was interrupted: its output never lands
            self.discard()
            raise Interrupted(signum)
        try:
            self.flush()
        except OutputError:
            pass
        self._close()
        if self.error is not None:
            if not keep_on_failure:
                self.discard()
            raise self.error
        try:
            os.replace(self.temp, self.target)
        except OSError as exc:
            if not keep_on_failure:
                self.discard()
                raise OutputError(self.shown, describe(exc)) from None
            raise OutputError(self.shown, f"{describe(exc)}; the finished file stays at '{self.temp}'") from None
        return self.target

    def keep_partial(self) -> Path:
        """Close without moving the file into place (it could not be finished); returns where it is."""
        self._close()
        return self.temp

    def discard(self) -> None:
        """Close and remove the new file; the destination is untouched."""
        self._buf.clear()
        self._close()
        try:
            os.unlink(self.temp)
        except OSError:
            pass

    def __enter__(self) -> AtomicOutput:
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is None:
            self.commit(keep_on_failure=False)
        else:
            self.discard()


def write_bytes(path: str | Path, data: bytes, field: str = "--output", shown: str | None = None) -> Path:
    """``data`` into ``path`` through :class:`AtomicOutput` (checked with :func:`check_destination`)."""
    target = check_destination(path, field)
    with AtomicOutput(target, shown if shown is not None else str(path), field) as out:
        out.write(data)
    return target


def write_text(path: str | Path, text: str, field: str = "--output", shown: str | None = None) -> Path:
    """``text`` (UTF-8) into ``path`` through :class:`AtomicOutput`."""
    return write_bytes(path, text.encode("utf-8"), field, shown)

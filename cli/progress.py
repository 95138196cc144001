"""A dependency-free progress bar on stderr: redrawn in place on a terminal, a line per 10 % otherwise."""

from __future__ import annotations

import sys
import threading
import time


class ProgressBar:
    """Shows done/total with elapsed wall time and, for simulations, the real-time factor.

    ``slow_start_hint``: a line written once if no update has come ``hint_after`` seconds after the bar
    was made (the first run after an install or a change compiles the laws for minutes before the first
    step, and a bar that never moves looks like a hang).
    """

    def __init__(
        self,
        label: str,
        sim_duration: float | None = None,
        stream=None,
        width: int = 30,
        slow_start_hint: str | None = None,
        hint_after: float = 3.0,
    ):
        self.label = label
        self.sim_duration = sim_duration
        self.stream = stream or sys.stderr
        self.width = width
        self.start = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_decile = -1
        self._drawn = False
        self._lock = threading.Lock()
        self._updated = False
        self._timer: threading.Timer | None = None
        if slow_start_hint:
            self._timer = threading.Timer(hint_after, self._hint, args=(slow_start_hint,))
            self._timer.daemon = True
            self._timer.start()

    def _hint(self, text: str) -> None:
        with self._lock:
            if not self._updated:
                self.stream.write(text + "\n")
                self.stream.flush()

    def _stop_hint(self) -> None:
        """No hint from now on (an update came, or the bar is closed)."""
        with self._lock:
            self._updated = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def update(self, done: int, total: int, note: str = "") -> None:
        if not self._updated:
            self._stop_hint()
        frac = done / total if total else 1.0
        elapsed = time.perf_counter() - self.start
        filled = int(round(frac * self.width))
        bar = "#" * filled + "-" * (self.width - filled)
        extra = ""
        if self.sim_duration is not None and elapsed > 0:
            extra = f" t={frac * self.sim_duration:7.2f} s  x{frac * self.sim_duration / elapsed:5.1f} real time"
        elif done and frac < 1:
            extra = f" eta {elapsed / done * (total - done):5.0f} s"
        line = f"{self.label} [{bar}] {100 * frac:5.1f}%{extra} {elapsed:6.1f} s{(' ' + note) if note else ''}"
        if self.tty:
            self.stream.write("\r" + line)
            self._drawn = True
        else:
            decile = int(frac * 10)
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        self._stop_hint()
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()

"""The progress bar: a line per 10 % off a terminal, and a hint when a run shows no progress for a while."""

from __future__ import annotations

import io
import time

from quadfleet.cli.progress import ProgressBar


def _wait_for(predicate, timeout: float = 5.0) -> bool:
    end = time.perf_counter() + timeout
    while time.perf_counter() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_a_run_without_progress_gets_the_hint_once():
    out = io.StringIO()
    bar = ProgressBar("run", 10.0, stream=out, slow_start_hint="still compiling", hint_after=0.05)
    assert _wait_for(lambda: "still compiling" in out.getvalue())
    bar.update(5, 10)
    bar.close()
    text = out.getvalue()
    assert text.count("still compiling") == 1 and "50.0%" in text


def test_no_hint_when_progress_comes_first():
    out = io.StringIO()
    bar = ProgressBar("run", 10.0, stream=out, slow_start_hint="still compiling", hint_after=0.2)
    bar.update(1, 10)
    time.sleep(0.4)
    bar.close()
    assert "still compiling" not in out.getvalue()


def test_off_a_terminal_one_line_per_tenth():
    """The first update, then one line as each tenth is reached (0 %, 10 %, ..., 100 %)."""
    out = io.StringIO()
    bar = ProgressBar("study", stream=out)
    for k in range(1, 101):
        bar.update(k, 100)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 11 and lines[-1].startswith("study [") and "100.0%" in lines[-1]
    assert [line.split("]")[1].split("%")[0].strip() for line in lines[1:]] == [f"{10 * k}.0" for k in range(1, 11)]

"""Output is never lost or half-written: the log is written beside its destination and moved into place.

Destinations that cannot hold a log (a FIFO, a device, a folder, a name too long, a file of the
scenario's ``extends`` chain) are refused before anything is written (exit 2, one line); an OS error
while the run writes (the file-size limit here, as ``ulimit -f`` sets it) ends the run with exit 1, one
line and a finished, readable log that says it is partial; an earlier file at the destination survives
every failure before the new log is finished; an OS error at opening (permission, read-only file
system) is one line with exit 2.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from quadfleet.cli.main import main
from quadfleet.errors import OutputError
from quadfleet.files import AtomicOutput, check_destination, write_text
from quadfleet.runlog.recorder import RunLog

EARLIER = b"an earlier file that must survive\n"


def cli(*args: str, cwd: Path | None = None):
    if cwd is not None:
        old = os.getcwd()
        os.chdir(cwd)
    try:
        return CliRunner().invoke(main, list(map(str, args)), catch_exceptions=False)
    finally:
        if cwd is not None:
            os.chdir(old)


def one_line_error(res_or_err: str) -> bool:
    lines = [ln for ln in res_or_err.strip().splitlines() if ln.strip()]
    return len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res_or_err


def subprocess_cli(args, cwd: Path, limit_file_size: int | None = None, timeout: float = 300):
    def pre() -> None:
        if limit_file_size is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_file_size, limit_file_size))

    return subprocess.run(
        [sys.executable, "-m", "quadfleet.cli", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=pre,
    )


def metadata(path: Path) -> dict:
    with open(path, "rb") as fh:
        return {m.name: m.metadata for m in make_reader(fh).iter_metadata()}


# --- destinations refused before anything is written -------------------------------------------------------


def test_a_fifo_destination_is_refused_at_once(tmp_path):
    fifo = tmp_path / "out.mcap"
    os.mkfifo(fifo)
    # a subprocess with a generous timeout: opening a FIFO for writing would wait for a reader forever
    p = subprocess_cli(["run", "-q", "--set", "duration=0.05", "-o", fifo], tmp_path, timeout=240)
    assert p.returncode == 2 and one_line_error(p.stderr), p.stderr
    assert "FIFO" in p.stderr and "--output" in p.stderr


def test_grid_to_a_fifo_is_refused_at_once(tmp_path):
    fifo = tmp_path / "g.toml"
    os.mkfifo(fifo)
    p = subprocess_cli(["scenario", "grid", "-n", "8", "-o", fifo], tmp_path, timeout=240)
    assert p.returncode == 2 and one_line_error(p.stderr), p.stderr


@pytest.mark.parametrize("kind", ["device", "folder", "symlink to a FIFO", "name too long", "parent is a file"])
def test_destinations_that_cannot_hold_a_log(tmp_path, kind):
    if kind == "device":
        out = Path("/dev/null")
    elif kind == "folder":
        out = tmp_path / "dir.mcap"
        out.mkdir()
    elif kind == "symlink to a FIFO":
        os.mkfifo(tmp_path / "fifo")
        out = tmp_path / "link.mcap"
        out.symlink_to(tmp_path / "fifo")
    elif kind == "name too long":
        out = tmp_path / ("n" * 300 + ".mcap")
    else:
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "x.mcap"
    with pytest.raises(OutputError) as err:
        check_destination(out)
    assert "--output" in str(err.value) and "\n" not in str(err.value)
    if kind != "symlink to a FIFO":  # (the CLI would hang on the FIFO behind the link in the old code)
        res = cli("run", "-q", "--set", "duration=0.05", "-o", out)
        assert res.exit_code == 2 and one_line_error(res.stderr), res.stderr
    assert not list(tmp_path.glob("*.partial"))


def test_an_extends_parent_is_never_the_output(tmp_path):
    (tmp_path / "grand.toml").write_text('extends = "paper-sim1"\nduration = 0.05\n')
    (tmp_path / "parent.toml").write_text('extends = "grand.toml"\n')
    (tmp_path / "child.toml").write_text('extends = "parent.toml"\n')
    (tmp_path / "alias.mcap").symlink_to(tmp_path / "grand.toml")
    before = {p: (tmp_path / p).read_text() for p in ("grand.toml", "parent.toml", "child.toml")}
    for out in ("parent.toml", "grand.toml", "alias.mcap", "child.toml"):
        res = cli("run", "child.toml", "-q", "-o", out, cwd=tmp_path)
        assert res.exit_code == 2 and one_line_error(res.stderr), res.stderr
        assert "--output" in res.stderr and "never overwritten" in res.stderr
    res = cli("export-ssp", "child.toml", "-o", "parent.toml", cwd=tmp_path)
    assert res.exit_code == 2 and one_line_error(res.stderr), res.stderr
    assert {p: (tmp_path / p).read_text() for p in before} == before
    assert not list(tmp_path.glob("*.partial"))


# --- OS errors ---------------------------------------------------------------------------------------------


def test_a_file_size_limit_mid_run_finishes_the_log_it_could_write(tmp_path):
    out = tmp_path / "x.mcap"
    out.write_bytes(EARLIER)
    args = ["run", "-q", "--overwrite", "--set", "duration=3", "-o", out]
    p = subprocess_cli(args, tmp_path, limit_file_size=1_000_000)  # a 3 s compact log: ~1.5 MB
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    stopped = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(stopped) == 1 and stopped[0].startswith("stopped: ") and "File too large" in stopped[0], p.stderr
    assert sorted(q.name for q in tmp_path.iterdir()) == ["x.mcap"]  # moved into place, nothing left over
    meta = metadata(out)  # a valid, finished MCAP file: the reference reader finds its run record
    assert meta["run"]["status"] == "output_error" and "File too large" in meta["run"]["reason"]
    res = cli("analyze", "--json", out)
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["status"] == "output_error" and r["partial"] and r["stopped_early"] and r["log_complete"]
    assert 0.5 < r["last_sample_s"] < 3.0 and r["initial_error_m"] > 1.0


def test_a_log_cut_before_every_topic_had_a_message_says_so(tmp_path):
    """A file-size limit hit before the first message of some topic reached the file: the log is finished
    (its run record says why) and analyze says in one line that the run stopped before that topic."""
    out = tmp_path / "x.mcap"
    p = subprocess_cli(["run", "-q", "--set", "duration=3", "-o", out], tmp_path, limit_file_size=200_000)
    assert p.returncode == 1 and "Traceback" not in p.stderr and "File too large" in p.stderr, p.stderr
    assert metadata(out)["run"]["status"] == "output_error"
    res = cli("analyze", out)
    assert res.exit_code == 2 and one_line_error(res.stderr), res.stderr
    assert "the run stopped before any" in res.stderr and "File too large" in res.stderr


def test_a_file_size_limit_on_the_master_path(tmp_path):
    out = tmp_path / "x.mcap"
    env_run = ["run", "-q", "--set", "duration=3", "--set", "timing.scheme=jacobi", "-o", out]
    p = subprocess_cli(env_run, tmp_path, limit_file_size=1_000_000)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    assert metadata(out)["run"]["status"] == "output_error"


def test_opening_errors_are_one_line_and_leave_the_earlier_file(tmp_path, monkeypatch):
    out = tmp_path / "x.mcap"
    out.write_bytes(EARLIER)
    real_open = os.open

    for code in (errno.EACCES, errno.EROFS, errno.ENOSPC):

        def refuse(path, flags, mode=0o777, *, dir_fd=None, _code=code):
            if str(path).endswith(".partial"):
                raise OSError(_code, os.strerror(_code), str(path))
            return real_open(path, flags, mode, dir_fd=dir_fd)

        monkeypatch.setattr(os, "open", refuse)
        res = cli("run", "-q", "--overwrite", "--set", "duration=0.05", "-o", out)
        monkeypatch.setattr(os, "open", real_open)
        assert res.exit_code == 2 and one_line_error(res.stderr), res.stderr
        assert os.strerror(code) in res.stderr
        assert out.read_bytes() == EARLIER and sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]


def test_the_earlier_log_survives_a_run_that_fails_before_it_starts(tmp_path):
    out = tmp_path / "x.mcap"
    out.write_bytes(EARLIER)
    res = cli("run", "-q", "--overwrite", "--set", "duration=0.2", "--set", "outer.tau=0.0001", "-o", out)
    assert "outer.tau" in res.stderr
    assert res.exit_code == 2 and one_line_error(res.stderr), res.stderr
    assert out.read_bytes() == EARLIER


def test_a_failed_log_is_cut_back_until_its_end_fits(tmp_path, monkeypatch):
    """No space left even for the end of the log: it is cut one unit (chunk) further back and ended there."""
    from quadfleet.components.leader import LeaderReference
    from quadfleet.cosim.recording import stage_message, staging_plan, write_tables
    from quadfleet.runlog import recorder

    monkeypatch.setattr(recorder, "CHUNK_BYTES", 16_384)  # many small chunks
    path = tmp_path / "x.mcap"
    log = RunLog(path, 'name = "t"\n', {"quadfleet": "test"})
    leader = LeaderReference("leader", {})
    log.add_component(leader)
    recording = staging_plan(log, {"leader": leader}, {"leader": 1}, {"signals": 1})
    calls = {"pwrite": 0}
    real_pwrite = os.pwrite

    def full(fd, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def pwrite_once_full(fd, data, offset):  # the end does not fit at the first place tried
        calls["pwrite"] += 1
        if calls["pwrite"] == 1:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_pwrite(fd, data, offset)

    with pytest.raises(OutputError):  # from the first block after the disk filled up
        for k in range(60_000):
            if stage_message(recording, 0, k * 1e-3):
                recording = write_tables(log, recording)
            if k == 4000:
                monkeypatch.setattr(os, "write", full)
                monkeypatch.setattr(os, "pwrite", pwrite_once_full)
    status, reason = log.finish("completed", "", 60.0)
    monkeypatch.undo()
    assert status == "output_error" and "No space left" in reason and calls["pwrite"] == 2
    meta = metadata(path)
    assert meta["run"]["status"] == "output_error"
    with open(path, "rb") as fh:
        n = sum(1 for _ in make_reader(fh).iter_messages())
    assert 1024 <= n <= 4096


def test_atomic_output_keeps_the_earlier_file_until_commit(tmp_path):
    target = tmp_path / "t.txt"
    target.write_text("old")
    out = AtomicOutput(target)
    out.write(b"new")
    assert target.read_text() == "old" and out.temp.parent == tmp_path
    out.discard()
    assert target.read_text() == "old" and not out.temp.exists()
    write_text(target, "new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["t.txt"]

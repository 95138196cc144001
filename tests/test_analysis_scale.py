"""Analysis that scales with the fleet, and a scanner bounded on damaged tails.

- the one-pass measurement (``analysis.runstream.scan_run``) gives the numbers of the whole-series
  computation (``runstream.summarize_run`` of ``runseries.load_run``) on simulated and synthetic logs;
- the pair search (``analysis.pairsearch``) equals the all-pairs minimum, ties and non-finite values
  included;
- ``quadfleet analyze`` of large fleets under an address-space limit (``resource.setrlimit`` in a
  subprocess): N = 384 over 0.5 s within 2 GB, N = 2000 over 0.2 s within 4 GB (the all-pairs arrays
  needed 2.7 GB and about 10 GB);
- a log cut and padded with zeros, garbage or floods of small records: the scanner stops at the first
  invalid record and says where, with memory bounded by what it read before.
"""

from __future__ import annotations

import json
import math
import resource
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from helpers.synthetic import Topic, demo_formation_log, write_log

from quadfleet.analysis import metrics, pairsearch
from quadfleet.analysis.report import analyze_run
from quadfleet.analysis.runseries import load_run
from quadfleet.analysis.runstream import scan_run, summarize_run
from quadfleet.cli.main import main
from quadfleet.runlog.scanner import McapScanner
from quadfleet.scenarios.generator import grid_scenario

# --- the pair search against all pairs ---------------------------------------------------------------------


def all_pairs(t: np.ndarray, positions: np.ndarray):
    """The all-pairs minimum (the computation ``metrics.min_pair_separation`` made before the pair search)."""
    n = positions.shape[1]
    ii, jj = np.triu_indices(n, 1)
    with np.errstate(over="ignore", invalid="ignore"):
        d2 = metrics._squared_distances(positions[:, ii, :], positions[:, jj, :])
    flat = metrics._argmin_finite(d2)
    if flat < 0:
        return None
    k, p = divmod(flat, d2.shape[1])
    return math.sqrt(float(d2[k, p])), (int(ii[p]) + 1, int(jj[p]) + 1), float(t[k]), k


@pytest.mark.parametrize("seed", range(12))
def test_pair_search_equals_all_pairs(seed, monkeypatch):
    rng = np.random.default_rng(seed)
    if seed % 3 == 0:  # tiny work limit: blocks are halved down to single samples
        monkeypatch.setattr(pairsearch, "MAX_CANDIDATE_WORK", 16)
    for _ in range(25):
        n, T = int(rng.integers(2, 60)), int(rng.integers(1, 200))
        t = np.arange(T) * 0.01
        base = rng.normal(scale=rng.choice([0.3, 3.0, 30.0]), size=(n, 3))
        vel = rng.normal(scale=rng.choice([0.0, 0.2, 8.0]), size=(n, 3)) + rng.normal(size=3) * 5
        p = base[None] + vel[None] * t[:, None, None] + rng.normal(scale=rng.choice([0, 0.01, 1.0]), size=(T, n, 3))
        if rng.random() < 0.3:
            p = np.round(p, 0)  # many equal distances: the tie rule matters
        if rng.random() < 0.2:
            p[rng.integers(T), rng.integers(n)] = np.nan
        if rng.random() < 0.1:
            p[rng.integers(T) :, rng.integers(n)] = np.inf
        if rng.random() < 0.1:
            p[rng.integers(T) :, rng.integers(n)] = 1e200  # squares overflow
        want = all_pairs(t, p)
        got = metrics.min_pair_separation(t, p)
        assert (None if got is None else (got.value_m, got.pair, got.time_s, got.index)) == want


def test_pair_search_of_a_large_formation_stays_small():
    rng = np.random.default_rng(1)
    n, T = 2000, 64
    lattice = np.stack(np.meshgrid(*(np.arange(13.0),) * 3, indexing="ij"), -1).reshape(-1, 3)[:n] * 4.0
    p = lattice[None] + np.array([0.0, 2.5, 0.5]) * np.arange(T)[:, None, None] * 1e-3
    p = p + rng.normal(scale=0.3, size=p.shape)
    tracemalloc.start()
    got = pairsearch.block_minimum(p)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert got is not None and peak < 64 * 2**20  # all pairs: 2 million per sample
    d2, k, i, j = got
    assert d2 == pytest.approx(float(np.sum((p[k, i] - p[k, j]) ** 2)))


# --- the one-pass measurement against the whole series -----------------------------------------------------


def grid_log(path: Path, n: int, duration: float, rate: float = 1000.0) -> Path:
    """A synthetic log of the generated n-follower scenario: the followers converge onto their slots
    (with a sway that brings neighbours close), the leader flies the scenario's line."""
    sc = grid_scenario(n, duration=duration)
    t = np.arange(int(round(duration * rate)) + 1) / rate
    p0 = np.array(sc["leader"]["origin"]) + np.array(sc["leader"]["velocity"]) * t[:, None]
    offsets = np.array(sc["formation"]["offsets"])
    start = np.array(sc["fleet"]["initial_position"]) - p0[0] - offsets
    sway = np.sin(7.0 * t)[:, None, None] * np.cos(np.arange(n))[None, :, None] * 0.4
    positions = p0[:, None, :] + offsets[None] + start[None] * np.exp(-3.0 * t)[:, None, None] + sway
    topics = {
        "plant": Topic(t, {"position": positions}),
        "leader": Topic(t, {"leader_position": p0}),
        "outer": Topic(t, {"thrust": 9.8 + np.cos(t)[:, None] * np.arange(n)[None] * 1e-3}),
    }
    return write_log(path, sc, topics)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("scale")
    out = {}
    for name, args in {
        "sim1": ["--set", "duration=4"],
        "jacobi-every-3": ["--set", "duration=1", "--set", "timing.scheme=jacobi", "--set", "log.every=3"],
        "diverged": ["--set", "duration=2", "--set", "timing.step=0.02"],
        "per-vehicle": ["--set", "duration=0.5", "--set", "layout=per-vehicle"],
    }.items():
        path = d / f"{name}.mcap"
        res = CliRunner().invoke(main, ["run", "-q", *args, "-o", str(path)])
        assert res.exit_code in (0, 1), res.output
        out[name] = path
    data = out["sim1"].read_bytes()
    (d / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])
    out["cut"] = d / "cut.mcap"
    demo_formation_log(d / "demo.mcap")
    out["demo"] = d / "demo.mcap"
    out["grid96"] = grid_log(d / "grid96.mcap", 96, 0.3)
    return out


@pytest.mark.parametrize("name", ["sim1", "jacobi-every-3", "diverged", "per-vehicle", "cut", "demo", "grid96"])
def test_one_pass_equals_the_whole_series(logs, name):
    whole = analyze_run(summarize_run(load_run(logs[name])))
    one_pass = analyze_run(scan_run(logs[name]))
    assert one_pass == whole


# --- memory-capped analysis of large fleets -----------------------------------------------------------------


def analyze_under(path: Path, limit_bytes: int, timeout: float = 900) -> subprocess.CompletedProcess:
    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))

    return subprocess.run(
        [sys.executable, "-m", "quadfleet.cli", "analyze", "--json", str(path)],
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=cap,
    )


@pytest.mark.parametrize("n, duration, limit_gb", [(384, 0.5, 2), (2000, 0.2, 4)])
def test_a_large_fleet_is_analysed_within_a_memory_limit(tmp_path, n, duration, limit_gb):
    path = grid_log(tmp_path / f"grid{n}.mcap", n, duration)
    p = analyze_under(path, limit_gb * 2**30)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-2000:]
    r = json.loads(p.stdout)
    assert r["followers"] == n and r["sampling"]["plant_samples"] == int(round(duration * 1000)) + 1
    assert r["min_separation"]["value_m"] > 0 and r["min_obstacle_distance"] is not None


@pytest.mark.parametrize("limit_mb", [200, 256, 320])
def test_a_tight_memory_limit_ends_in_a_result_or_one_line(logs, limit_mb):
    """Under an address-space limit barely above what Python and the libraries need, analyze either
    works or says in one line that memory ran out: never a traceback, never a hang (BLAS's thread pool
    used to hang at start-up when the limit left no room for it)."""
    p = analyze_under(logs["sim1"], limit_mb * 2**20, timeout=120)
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) <= 1, p.stderr[-2000:]
    assert p.returncode == 0 or (p.returncode == 1 and p.stderr.startswith("error: ")), p.stderr


# --- damaged tails ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("tail") / "demo.mcap"
    demo_formation_log(path, duration=10.0, rate=1000.0)
    return path.read_bytes()


def top_records(data: bytes):
    """(offset, opcode, end) of each top-level record of an MCAP file (opcode u8, length u64, after the
    8-byte magic), up to the end of the bytes."""
    pos = 8
    while pos + 9 <= len(data):
        end = pos + 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
        yield pos, data[pos], end
        pos = end


def record_boundary(data: bytes, at: float) -> int:
    """The offset of the last top-level record boundary before ``at`` of the file."""
    return next(pos for pos, _, end in top_records(data) if end > at * len(data))


def scan_tail(tmp_path: Path, head: bytes, write_tail) -> tuple[list[str], int]:
    path = tmp_path / "damaged.mcap"
    with open(path, "wb") as fh:
        fh.write(head)
        write_tail(fh)
    tracemalloc.start()
    res = McapScanner(path, lambda ch: None).scan()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return res.warnings, peak


@pytest.mark.parametrize(
    "kind",
    ["zeros", "garbage", "reserved records", "message index flood"],
)
def test_a_damaged_tail_stops_the_scanner_where_it_starts(tmp_path, demo_bytes, kind):
    cut = record_boundary(demo_bytes, 0.8)  # the tail starts where a record would
    head = demo_bytes[:cut]

    def tail(fh):
        if kind == "zeros":
            fh.truncate(cut + 200_000_000)  # 200 MB of zeros (a sparse file)
        elif kind == "garbage":
            fh.write(np.random.default_rng(3).bytes(20_000_000))
        elif kind == "reserved records":
            fh.write((b"\x10" + bytes(8)) * 2_000_000)  # opcode 0x10, length 0: not a data-section record
        else:
            fh.write((b"\x07" + (6).to_bytes(8, "little") + bytes(6)) * 100_000)  # empty message indexes

    warnings, peak = scan_tail(tmp_path, head, tail)
    # valid but empty message indexes are read to the end of the file (at most one list per chunk kept);
    # every other tail is refused at its first record
    where = "without its footer" if kind == "message index flood" else f"byte {cut}"
    assert warnings and any(where in w for w in warnings), warnings
    assert peak < 64 * 2**20, peak  # every 9 zero bytes as a record took 1.6 GB for 100 MB of zeros


def test_analyze_of_a_zero_padded_log_within_a_memory_limit(tmp_path, demo_bytes):
    path = tmp_path / "padded.mcap"
    cut = int(len(demo_bytes) * 0.8)
    with open(path, "wb") as fh:
        fh.write(demo_bytes[:cut])
        fh.truncate(cut + 100_000_000)
    p = analyze_under(path, 2**30)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "warning:" in p.stderr and "byte" in p.stderr
    assert json.loads(p.stdout)["partial"]


def zstd_bomb(data: bytes, nth: int, size: int) -> bytes:
    """``data`` (an MCAP log) with its ``nth`` chunk's records replaced by a zstd frame of ``size`` zero
    bytes whose frame header says so, while the chunk header keeps its own (small) uncompressed size."""
    import struct

    import zstandard

    c = [pos for pos, op, _ in top_records(data) if op == 0x06][nth]
    head = data[c + 9 : c + 9 + 28]  # start, end, uncompressed size, crc
    (clen,) = struct.unpack_from("<I", data, c + 9 + 28)
    compression = data[c + 9 + 32 : c + 9 + 32 + clen]
    bomb = zstandard.ZstdCompressor(level=1).compress(bytes(size))
    body = head + struct.pack("<I", clen) + compression + struct.pack("<Q", len(bomb)) + bomb
    old = 9 + int.from_bytes(data[c + 1 : c + 9], "little")
    return data[:c] + bytes([0x06]) + struct.pack("<Q", len(body)) + body + data[c + old :]


def test_a_decompression_bomb_is_refused_before_it_is_decompressed(tmp_path, demo_bytes):
    """A chunk whose zstd frame claims 1 GiB while its header says about 1 MB: refused from the frame
    header, so analyze's memory stays that of an ordinary log (the child's max RSS, measured by a parent
    process of its own)."""
    path = tmp_path / "bomb.mcap"
    path.write_bytes(zstd_bomb(demo_bytes, 3, 2**30))
    probe = (
        "import resource, subprocess, sys; "
        f"p = subprocess.run([sys.executable, '-m', 'quadfleet.cli', 'analyze', {str(path)!r}], capture_output=True, "
        "text=True); print(p.returncode); print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); "
        "print(p.stderr)"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300).stdout
    rc, maxrss_kb, err = out.split("\n", 2)
    assert rc == "0" and "claims 1073741824 bytes" in err, err
    assert int(maxrss_kb) < 400 * 1024, maxrss_kb

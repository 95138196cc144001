"""The project's speed and memory targets, measured side by side in one invocation and printed as a table.

Run: python benchmarks/bench_targets.py [--rounds 1] [--skip fmi3,table1] [-o DIR]

Each workload runs as its own ``quadfleet`` process (what a user types), timed from outside; peak memory
is the child's maximum resident set size (``getrusage``). Rows:

* ``paper-sim1`` 75 s, 1 ms, 6 followers, AFTNTSC, full logging, native components;
* the same with every component an FMI 3.0 FMU (built and unpacked beforehand, as a user's second run);
* the Table 1 study: ``quadfleet montecarlo --runs 20 --methods aftntsc,ftc,ccfc`` (15 s horizon, logs
  written, 2 local workers);
* ``quadfleet --help``;
* time from ``quadfleet run`` to the first step: the wall time of a one-step run (start-up, scenario,
  system, log, one step, finished log) — an upper bound;
* peak memory of the ``paper-sim1`` run.

A warm-up run first loads the compiled laws' cache (and builds and unpacks the FMUs). With
``--rounds N`` each row is the fastest of N runs.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EXE = [sys.executable, "-m", "quadfleet.cli"]
FMU3 = [f"--set={role}.backend=fmu3" for role in ("plant", "leader", "outer", "inner")]


def timed(args: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS in MB) of one ``quadfleet`` process; raises if it fails."""
    code = (
        "import resource, subprocess, sys, time; t = time.perf_counter(); "
        "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL); w = time.perf_counter() - t; "
        "print(w, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0); sys.exit(r.returncode)"
    )
    res = subprocess.run([sys.executable, "-c", code, *EXE, *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"quadfleet {' '.join(args)} failed ({res.returncode}): {res.stderr[-2000:]}")
    wall, rss = res.stdout.split()
    return float(wall), float(rss)


def bytecode_state() -> str:
    """Whether quadfleet's modules have bytecode (an editable install has none until Python writes it,
    which it never does where PYTHONDONTWRITEBYTECODE is set: then every process compiles the sources)."""
    import importlib.util

    import quadfleet.cosim.runner as runner

    cached = Path(importlib.util.cache_from_source(runner.__file__)).is_file()
    env = " (PYTHONDONTWRITEBYTECODE is set)" if sys.flags.dont_write_bytecode else ""
    return ("present" if cached else "absent: compiled from source in every process") + env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--skip", default="", help="comma-separated rows to skip: sim1, fmi3, table1, help, first, memory")
    ap.add_argument("-o", "--output", default=None, help="folder for the logs (default: a temporary one)")
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    tmp = Path(args.output or tempfile.mkdtemp(prefix="qf-targets-"))
    tmp.mkdir(parents=True, exist_ok=True)
    log = str(tmp / "run.mcap")
    load = Path("/proc/loadavg")
    print(f"load average before: {' '.join(load.read_text().split()[:3]) if load.exists() else '?'}")
    print(f"quadfleet's bytecode: {bytecode_state()}")
    timed(["run", "-q", "--set", "duration=1", "-o", log])  # numba caches
    if "fmi3" not in skip:
        timed(["run", "-q", "--set", "duration=0.01", *FMU3, "-o", log])  # FMUs built, unpacked, kernels cached
    rows: list[tuple[str, str, str]] = []

    def best(argv: list[str]) -> tuple[float, float]:
        runs = [timed(argv) for _ in range(args.rounds)]
        return min(r[0] for r in runs), max(r[1] for r in runs)

    sim1 = None
    if "sim1" not in skip or "memory" not in skip:
        sim1 = best(["run", "-q", "-o", log])
        rows.append(("paper-sim1, 75 s, native, full logging", "<= 3 s", f"{sim1[0]:.2f} s (RTF {75 / sim1[0]:.1f})"))
    if "fmi3" not in skip:
        wall, _ = best(["run", "-q", *FMU3, "-o", log])
        ratio = f", {wall / sim1[0]:.2f}x native" if sim1 else ""
        rows.append(("the same through FMI 3 FMUs", "<= 12 s", f"{wall:.2f} s{ratio}"))
    if "table1" not in skip:
        study = tmp / "table1"
        shutil.rmtree(study, ignore_errors=True)
        wall, _ = best(
            [
                "montecarlo",
                "--runs",
                "20",
                "--methods",
                "aftntsc,ftc,ccfc",
                "--workers",
                "2",
                "-q",
                "--overwrite",
                "-o",
                str(study),
            ]
        )
        rows.append(("Table 1 study: 20 runs x 3 methods x 15 s", "<= 15 s", f"{wall:.1f} s"))
    if "help" not in skip:
        wall, _ = best(["--help"])
        rows.append(("quadfleet --help", "<= 0.5 s", f"{wall:.2f} s"))
    if "first" not in skip:
        wall, _ = best(["run", "-q", "--set", "duration=0.001", "-o", log])
        rows.append(("quadfleet run to the first step (a 1-step run)", "<= 2 s", f"{wall:.2f} s"))
    if "memory" not in skip and sim1:
        rows.append(("peak memory of paper-sim1", "<= 500 MB", f"{sim1[1]:.0f} MB"))
    print(f"\n| workload | target | measured ({time.strftime('%Y-%m-%d %H:%M')}, best of {args.rounds}) |")
    print("| --- | --- | --- |")
    for name, target, got in rows:
        print(f"| {name} | {target} | {got} |")
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"\nCPU of all children: {usage.ru_utime + usage.ru_stime:.1f} s")


if __name__ == "__main__":
    main()

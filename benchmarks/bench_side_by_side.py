"""Two quadfleet installations side by side: the same workloads, interleaved, each run its own process.

Run: python benchmarks/bench_side_by_side.py --other /path/to/other/venv/bin/python [--rounds 3]
     [--workloads sim1,physical,hold,noise,vehicle,table1,fmi3,fmi3-numpy] [-o DIR]

``--other`` is the Python of a second installation (for instance a clone of an earlier commit with its
own virtual environment); this script's interpreter is the first. Every round runs each workload once per
installation, alternating which goes first, so that a slow period of a shared machine affects both. The
table gives, per workload and installation, the median wall time of the ``quadfleet`` process and the
ratio (this / other). A warm-up run per installation and workload fills the numba caches and the FMU
build caches first.

Workloads (75 s of simulated time at 1 ms unless said):

* ``sim1``: paper-sim1, AFTNTSC, full logging;
* ``physical``: thrust actuation with the safety filter;
* ``hold``: paper-sim1 with Markov link failures (0.5 /s, repair 2 /s) and ``on_failure = "hold"``;
* ``noise``: paper-sim1 with position, velocity, attitude and rate noise;
* ``vehicle``: paper-sim1 in the per-vehicle layout;
* ``table1``: the Table 1 study (20 runs x AFTNTSC, FTC, CCFC, 15 s, logs, 2 workers);
* ``fmi3``: paper-sim1 with every component an FMI 3.0 FMU;
* ``fmi3-numpy``: the same with ``QUADFLEET_NUMBA=0`` (an FMU in a host without numba), 10 s.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FMU3 = [f"--set={role}.backend=fmu3" for role in ("plant", "leader", "outer", "inner")]
WORKLOADS: dict[str, tuple[list[str], dict[str, str]]] = {
    "sim1": (["run", "-q"], {}),
    "physical": (["run", "physical", "-q"], {}),
    "hold": (
        ["run", "-q", "--set", "faults.links.failure_rate=0.5", "--set", "faults.links.repair_rate=2",
         "--set", "faults.links.on_failure=hold"],
        {},
    ),
    "noise": (
        ["run", "-q", "--set", "faults.sensing.position_noise=0.01", "--set", "faults.sensing.velocity_noise=0.01",
         "--set", "faults.sensing.attitude_noise=0.001", "--set", "faults.sensing.rate_noise=0.001"],
        {},
    ),
    "vehicle": (["run", "-q", "--set", "layout=per-vehicle"], {}),
    "table1": (["montecarlo", "--runs", "20", "--methods", "aftntsc,ftc,ccfc"], {}),
    "fmi3": (["run", "-q", *FMU3], {}),
    "fmi3-numpy": (["run", "-q", "--set", "duration=10", *FMU3], {"QUADFLEET_NUMBA": "0"}),
}  # fmt: skip


def run_once(python: str, argv: list[str], env: dict[str, str], out: Path) -> tuple[float, float]:
    """Wall seconds of one ``quadfleet`` process and of its run as the run reports it (the steps, from
    the first to the last; the process wall time for a study). Raises if the process fails."""
    target = out / ("study" if argv[0] == "montecarlo" else "run.mcap")
    shutil.rmtree(target, ignore_errors=True) if target.is_dir() else target.unlink(missing_ok=True)
    cmd = [python, "-m", "quadfleet.cli", *argv, "-o", str(target)]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **env})
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({res.returncode}): {res.stderr[-1500:]}")
    found = re.search(r"steps in ([0-9.]+) s wall", res.stdout + res.stderr)
    return wall, float(found.group(1)) if found else wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--other", required=True, help="the Python executable of the other installation")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--workloads", default=",".join(WORKLOADS))
    ap.add_argument("-o", "--output", default=None, help="folder for the logs (default: a temporary one)")
    args = ap.parse_args()
    names = [w for w in args.workloads.split(",") if w]
    unknown = [w for w in names if w not in WORKLOADS]
    if unknown:
        sys.exit(f"error: unknown workload(s) {', '.join(unknown)}; known: {', '.join(WORKLOADS)}")
    pythons = {"this": sys.executable, "other": args.other}
    root = Path(args.output or tempfile.mkdtemp(prefix="qf-side-"))
    outs = {k: root / k for k in pythons}
    for folder in outs.values():
        folder.mkdir(parents=True, exist_ok=True)
    times: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for name in names:
        argv, env = WORKLOADS[name]
        warm = [*argv, "--set", "duration=0.5"] if argv[0] == "run" else [*argv[:1], "--runs", "1", *argv[3:]]
        for key, python in pythons.items():
            run_once(python, warm, env, outs[key])
        for r in range(args.rounds):
            keys = list(pythons) if r % 2 == 0 else list(pythons)[::-1]
            for key in keys:
                times.setdefault((name, key), []).append(run_once(pythons[key], argv, env, outs[key]))
                wall, in_run = times[(name, key)][-1]
                print(f"  {name:11s} {key:5s} round {r + 1}: process {wall:7.2f} s, run {in_run:7.2f} s", flush=True)
    print(f"\nmedians of {args.rounds} rounds (s); ratio = this / other")
    print(
        f"{'workload':12s} {'process this':>13s} {'other':>7s} {'ratio':>6s}"
        f"   {'run this':>9s} {'other':>7s} {'ratio':>6s}"
    )
    for name in names:
        a = [statistics.median(x[i] for x in times[(name, "this")]) for i in (0, 1)]
        b = [statistics.median(x[i] for x in times[(name, "other")]) for i in (0, 1)]
        print(f"{name:12s} {a[0]:13.2f} {b[0]:7.2f} {a[0] / b[0]:6.2f}   {a[1]:9.2f} {b[1]:7.2f} {a[1] / b[1]:6.2f}")


if __name__ == "__main__":
    main()

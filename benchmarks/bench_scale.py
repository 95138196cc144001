"""Cost against fleet size N: whole runs of generated lattice scenarios.

Run: python benchmarks/bench_scale.py [--sizes 6 24 96 384] [--seconds 2] [--repeat 3]

For each N, ``grid_scenario(N)`` (AFTNTSC, force actuation, 1 ms; scenarios/generator.py) runs for
``--seconds`` simulated seconds in a process of its own (``QUADFLEET_NUMBA`` as set in the environment:
unset compiled, ``0`` numpy), once to warm the caches, then ``--repeat`` times. Printed: the fastest
in-run wall time (full logging and safety monitor, from the run's own summary), ms per simulated second
and µs per follower-step (wall / (steps x N)). A Markdown table, for docs/scaling.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import json, sys
from pathlib import Path
from quadfleet.cosim.runner import run_scenario
from quadfleet.scenarios.generator import grid_scenario
n, seconds, out = int(sys.argv[1]), float(sys.argv[2]), Path(sys.argv[3])
result = run_scenario(grid_scenario(n, duration=seconds), out, handle_signals=False)
print(json.dumps({"status": result.status, "wall": result.wall_time, "steps": result.steps}))
"""


def one_run(n: int, seconds: float, folder: Path) -> dict:
    out = folder / f"grid-{n}.mcap"
    out.unlink(missing_ok=True)
    done = subprocess.run([sys.executable, "-c", CHILD, str(n), repr(seconds), str(out)], capture_output=True,
                          text=True, env=dict(os.environ))  # fmt: skip
    if done.returncode != 0:
        raise RuntimeError(f"N = {n} failed: {done.stderr[-1500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 24, 96, 384])
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    mode = "numpy" if os.environ.get("QUADFLEET_NUMBA", "").strip() in ("0", "off", "false", "no") else "compiled"
    print("| N | mode | wall (s) | ms per simulated s | µs per follower-step |\n| --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            one_run(n, min(args.seconds, 0.05), Path(tmp))  # warm-up: compiled caches, first-use costs
            runs = [one_run(n, args.seconds, Path(tmp)) for _ in range(args.repeat)]
            best = min(runs, key=lambda r: r["wall"])
            per_s = 1e3 * best["wall"] / args.seconds
            per_follower_step = 1e6 * best["wall"] / (best["steps"] * n)
            print(f"| {n} | {mode} | {best['wall']:.3f} | {per_s:.1f} | {per_follower_step:.2f} |", flush=True)


if __name__ == "__main__":
    main()

"""Wall time and real-time factor of a full run (default: paper-sim1, 75 s at 1 ms, full logging).

Run: python benchmarks/bench_sim1.py [SCENARIO] [--set key=value ...] [--profile]
Prints one table row per scenario; --profile adds the top functions by cumulative and own time.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time
from pathlib import Path

from quadfleet.cosim.runner import run_scenario
from quadfleet.scenarios.loader import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenarios", nargs="*", default=["paper-sim1"])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    print(
        f"{'scenario':22s} {'method':8s} {'sim s':>7s} {'steps':>7s} {'wall s':>8s} {'RTF':>7s} "
        f"{'us/step':>8s} {'log MB':>7s} status"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenarios:
            sc = load_scenario(name, args.overrides)
            out = Path(tmp) / f"{name}.mcap"
            prof = cProfile.Profile() if args.profile else None
            t0 = time.perf_counter()
            if prof:
                prof.enable()
            res = run_scenario(sc, out, handle_signals=False)
            if prof:
                prof.disable()
            wall = time.perf_counter() - t0
            mb = out.stat().st_size / 1e6
            print(
                f"{name:22s} {sc['method']:8s} {res.t_end:7.2f} {res.steps:7d} {wall:8.2f} "
                f"{res.t_end / wall:7.1f} {wall / max(res.steps, 1) * 1e6:8.1f} {mb:7.1f} {res.status}"
            )
            if prof:
                st = pstats.Stats(prof)
                st.sort_stats("tottime").print_stats(18)


if __name__ == "__main__":
    main()

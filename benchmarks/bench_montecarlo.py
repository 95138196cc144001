"""Wall time of the Table 1 Monte Carlo study (default: 20 runs x AFTNTSC, FTC, CCFC, 15 s each, 2 workers).

Run: python benchmarks/bench_montecarlo.py [--runs 20] [--methods aftntsc,ftc,ccfc] [--workers 2]
     [--executor local|dask://HOST:PORT] [--dask-local N] [--no-logs] [--set key=value ...] [-o DIR]

Prints the study's wall time and where it goes: per method the mean simulation and analysis wall seconds
and CPU seconds of one run (measured inside the workers), the summed run time, the executor's overhead
(wall time x workers - run time: process start-up, imports, idle workers at the end), and the lower
bound CPU / workers that other load on a shared machine cannot inflate. ``--dask-local N`` starts a
Dask LocalCluster of N single-threaded worker processes on loopback and runs the study through it.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from quadfleet.analysis.montecarlo import StudySettings, prepare_study, run_study


def report(summary: dict, wall: float) -> None:
    ex = summary["execution"]
    print(f"executor {ex['executor']}, {ex['workers']} worker(s): {len(summary['runs'])} runs in {wall:.1f} s wall")
    print(f"{'method':8s} {'runs':>4s} {'sim s/run':>10s} {'analysis s/run':>15s} {'cpu s/run':>10s} {'total s':>8s}")
    timing = ex["run_timing_s"]
    for m in summary["study"]["methods"]:
        ts = [t for r, t in zip(summary["runs"], timing) if r["method"] == m and t]
        if not ts:
            continue
        sim = sum(t["simulation"] for t in ts) / len(ts)
        ana = sum(t["analysis"] for t in ts) / len(ts)
        cpu = sum(t["cpu"] for t in ts) / len(ts)
        print(f"{m:8s} {len(ts):4d} {sim:10.2f} {ana:15.2f} {cpu:10.2f} {sum(t['total'] for t in ts):8.1f}")
    busy = ex["run_time_total_s"]
    overhead = wall * ex["workers"] - busy
    print(
        f"run time {busy:.1f} s (simulation {ex['simulation_time_total_s']:.1f} s, analysis "
        f"{ex['analysis_time_total_s']:.1f} s); executor overhead and idle {overhead:.1f} worker-s "
        f"({100 * overhead / max(wall * ex['workers'], 1e-9):.0f} %)"
    )
    print(
        f"CPU time of the runs {ex['cpu_time_total_s']:.1f} s: on {ex['workers']} otherwise idle cores the study "
        f"needs at least {ex['cpu_time_total_s'] / ex['workers']:.1f} s wall (wall > CPU / workers: other load)"
    )
    for row in summary["table"]:
        mean = "—" if row["mean_s"] is None else f"{row['mean_s']:.3f}"
        var = "—" if row["variance_s2"] is None else f"{row['variance_s2']:.4g}"
        print(f"  {row['method']:8s} n={row['n']:2d} mean {mean} s variance {var} s² failures {row['failures']}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=None)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--methods", default="aftntsc,ftc,ccfc")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--executor", default="local")
    ap.add_argument("--dask-local", type=int, default=0, metavar="N")
    ap.add_argument("--no-logs", action="store_true")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("-o", "--output", default=None)
    args = ap.parse_args()
    settings = StudySettings(
        scenario=args.scenario,
        methods=tuple(args.methods.split(",")),
        runs=args.runs,
        overrides=tuple(args.overrides),
        keep_logs=not args.no_logs,
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.output or tmp)
        study = prepare_study(settings, out, overwrite=True)
        if args.dask_local:
            from distributed import LocalCluster

            local = {"threads_per_worker": 1, "processes": True, "host": "127.0.0.1", "dashboard_address": None}
            with LocalCluster(n_workers=args.dask_local, **local) as cluster:
                t0 = time.perf_counter()
                summary = run_study(study, cluster.scheduler_address.replace("tcp://", "dask://"))
                wall = time.perf_counter() - t0
        else:
            t0 = time.perf_counter()
            summary = run_study(study, args.executor, args.workers)
            wall = time.perf_counter() - t0
        report(summary, wall)


if __name__ == "__main__":
    main()

"""The barrier of eq. (5) near its inner radius: separations, convergence and peaks per treatment.

For every treatment (``avoidance.barrier_clamp`` and ``avoidance.barrier_extension``) this runs
Simulation I, the ``physical`` scenario and the Table 1 study (AFTNTSC, 20 perturbed starts) for several
study seeds, and prints one table: the closest pair and obstacle approach over every run, T_c and its
variance per seed, the peak thrust and torque, how many runs that start outside the pair inner radius
R_d come inside it (a failed run counts), and the starts that begin inside R_d with their peak thrust.
docs/deviations.md quotes its output.

    python benchmarks/barrier_study.py                       # every treatment below, seeds 0 1 2 3
    python benchmarks/barrier_study.py --treatments tangent:0.02,constant:0.1 --seeds 1 --runs 5
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

import quadfleet

TREATMENTS = "constant:0.1,constant:0,constant:0.05,tangent:0.05,tangent:0.02,tangent:0.01"


def overrides(treatment: str) -> dict[str, object]:
    mode, fraction = treatment.split(":")
    return {"avoidance.barrier_extension": mode, "avoidance.barrier_clamp": float(fraction)}


def single_run(scenario: str, treatment: str, folder: Path) -> dict[str, object]:
    res = quadfleet.run(scenario, overrides(treatment), output=folder / f"{scenario}.mcap", overwrite=True)
    m = res.metrics
    return {
        "status": m["status"],
        "T_c": m["convergence_time_s"],
        "sep": m["min_separation"]["value_m"],
        "obstacle": m["min_obstacle_distance"]["value_m"],
        "thrust": m["peak_thrust_N"]["value"],
        "torque": m["peak_torque_Nm"]["value"],
    }


def study(treatment: str, seed: int, runs: int, folder: Path) -> dict[str, object]:
    s = quadfleet.montecarlo(runs=runs, methods=("aftntsc",), output=folder / f"mc-{seed}", seed=seed,
                             overrides=overrides(treatment), keep_logs=False, overwrite=True)  # fmt: skip
    row = s.table[0]
    recs = s.runs
    inner = quadfleet.scenario("paper-sim1", overrides(treatment))["avoidance"]["repulsion_inner_radius"]
    draws = json.loads((s.folder / "samples.json").read_text(encoding="utf-8"))["draws"]
    start = {d["run"]: _closest_pair(np.array(d["initial_position"])) for d in draws}
    inside = [r for r in recs if start[r["run"]] < inner]
    entered = [
        r for r in recs if start[r["run"]] >= inner and (r.get("min_separation") or {}).get("value_m", 0) < inner
    ]
    return {
        "entered": len(entered),
        "inside": ", ".join(f"{start[r['run']]:.3f} m: {_f(r.get('peak_thrust_N'), '.0f')} N" for r in inside)
        or "none",
        "mean": row["mean_s"],
        "var": row["variance_s2"],
        "failures": row["failures"] + row["not_settled"],
        "sep": min(r["min_separation"]["value_m"] for r in recs if r.get("min_separation")),
        "obstacle": min(r["min_obstacle_distance"]["value_m"] for r in recs if r.get("min_obstacle_distance")),
        "thrust": max(r["peak_thrust_N"] for r in recs if r.get("peak_thrust_N") is not None),
        "torque": max(r["peak_torque_Nm"] for r in recs if r.get("peak_torque_Nm") is not None),
    }


def _closest_pair(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    return float(d[np.triu_indices(len(p), 1)].min())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--treatments", default=TREATMENTS, help="comma-separated extension:clamp")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--runs", type=int, default=20)
    args = ap.parse_args()
    print("| treatment | case | status / failures | T_c mean (s) | T_c var (s²) | min pair (m) | min obstacle (m) "
          "| peak thrust (N) | peak torque (N·m) | runs entering R_d from outside "
          "| starts inside R_d: peak thrust |")  # fmt: skip
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for tr in args.treatments.split(","):
            for scenario in ("paper-sim1", "physical"):
                r = single_run(scenario, tr, folder)
                print(f"| {tr} | {scenario} | {r['status']} | {_f(r['T_c'])} | | {r['sep']:.3f} | "
                      f"{r['obstacle']:.3f} | {r['thrust']:.0f} | {r['torque']:.1f} | | |", flush=True)  # fmt: skip
            for seed in args.seeds:
                r = study(tr, seed, args.runs, folder)
                print(f"| {tr} | Table 1, seed {seed} | {r['failures']} | {_f(r['mean'])} | {_f(r['var'], '.3g')} | "
                      f"{r['sep']:.3f} | {r['obstacle']:.3f} | {r['thrust']:.0f} | {r['torque']:.1f} | "
                      f"{r['entered']} | {r['inside']} |", flush=True)  # fmt: skip
    return 0


def _f(x: float | None, fmt: str = ".3f") -> str:
    return "—" if x is None else f"{x:{fmt}}"


if __name__ == "__main__":
    sys.exit(main())

"""Simulation I reproduced: run the 75 s scenarios and print the checks of docs/reproduction.md.

Run: python benchmarks/reproduce_sim1.py [SCENARIO ...] [--logs DIR]   (default: paper-sim1, -ccfc, -ftc)
Each check is computed from the run's MCAP log by the analysis library (the same numbers
`quadfleet analyze` prints), plus: the formation's re-forming after each obstacle encounter, the
quaternion norms, and the ranges of the outer/inner adaptive gains over 8-15 s (which follow the
disturbance: docs/reproduction.md).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from quadfleet.analysis.metrics import convergence_time, global_error
from quadfleet.analysis.report import analyze_run
from quadfleet.analysis.runseries import load_run
from quadfleet.cosim.runner import run_scenario
from quadfleet.scenarios.loader import load_scenario


def encounters(t: np.ndarray, positions: np.ndarray, centers: np.ndarray, outer: np.ndarray) -> list[tuple]:
    """(obstacle, first time any follower is inside its outer radius, last time) for each obstacle touched."""
    out = []
    for k, c in enumerate(centers):
        d = np.sqrt(((positions - c) ** 2).sum(-1)).min(axis=1)
        inside = np.flatnonzero(d < outer[k])
        if len(inside):
            out.append((k + 1, float(t[inside[0]]), float(t[inside[-1]])))
    return out


def reform_time(t: np.ndarray, err: np.ndarray, start: float, end: float, delta: float = 0.1) -> float | None:
    """Seconds after ``start`` until the global formation error enters and stays below delta up to ``end``."""
    sel = (t >= start) & (t <= end)
    tc = convergence_time(t[sel] - start, err[sel], delta)
    return tc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenarios", nargs="*", default=["paper-sim1", "paper-sim1-ccfc", "paper-sim1-ftc"])
    ap.add_argument("--logs", default=None, help="keep the logs in this folder")
    ap.add_argument("--reuse", action="store_true", help="analyse existing logs in --logs instead of running")
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory()
    folder = Path(args.logs or tmp.name)
    folder.mkdir(parents=True, exist_ok=True)
    for name in args.scenarios:
        sc = load_scenario(name)
        log = folder / f"{name}.mcap"
        if args.reuse and log.exists():
            status = "reused log"
        else:
            res = run_scenario(sc, log, handle_signals=False)
            status = f"{res.status}, {res.t_end:.1f} s simulated in {res.wall_time:.1f} s wall"
        run = load_run(
            log, extra={"/signals/plant": ("quaternion",), "/signals/outer": ("n_gain",), "/signals/inner": ("s_gain",)}
        )
        rep = analyze_run(run)
        err = global_error(run.formation_error_norm)
        print(f"== {name} ({sc['method']}, {sc['actuation']}): {status}")
        print(
            f"  T_c(0.1 m) {rep['convergence_time_s']}  T_q(0.01) {rep['attitude_convergence_time_s']}  "
            f"steady residual {rep['steady_residual_m']}"
        )
        ms, mo = rep["min_separation"], rep["min_obstacle_distance"]
        print(
            f"  min separation {ms['value_m']:.3f} m pair {ms['pair']} at {ms['time_s']:.3f} s; "
            f"min obstacle distance {mo['value_m']:.3f} m follower {mo['follower']} obstacle {mo['obstacle']} "
            f"at {mo['time_s']:.3f} s"
        )
        outer_r = np.array([o["outer_radius"] for o in run.obstacles])
        evs = encounters(run.t, run.positions, run.obstacle_centers, outer_r)
        next_start = [e[1] for e in evs[1:]] + [float(run.t[-1])]
        for (k, t_in, t_out), nxt in zip(evs, next_start):
            sel = (run.t >= t_in) & (run.t <= t_out)
            peak = float(err[sel].max()) if sel.any() else float("nan")
            rt = reform_time(run.t, err, t_out, nxt)
            rt_s = f"{rt:.2f} s" if rt is not None else "does not re-form"
            after = (run.t > t_out + (rt or 0) + 0.5) & (run.t <= nxt)
            resid = f"{err[after].max():.2e} m" if after.any() else "-"
            print(
                f"  obstacle {k}: band entered {t_in:.2f} s, left {t_out:.2f} s, peak formation error "
                f"{peak:.3f} m; re-forms {rt_s} after leaving; residual until next event {resid}"
            )
        q = run.log.series["/signals/plant"]["quaternion"]
        norms = np.sqrt((q * q).sum(-1))
        print(f"  quaternion norm: max |‖Q‖ - 1| = {np.abs(norms - 1).max():.2e}; any NaN: {bool(np.isnan(q).any())}")
        print(
            f"  peaks: thrust {rep['peak_thrust_N']}, after T_c {rep['peak_thrust_N_after_convergence']}; "
            f"torque {rep['peak_torque_Nm']}, after T_c {rep['peak_torque_Nm_after_convergence']}"
        )
        gains = []
        for topic, field in (("/signals/outer", "n_gain"), ("/signals/inner", "s_gain")):
            ser = run.log.series.get(topic)
            if ser is not None and field in ser:
                sel = (ser.t > 8) & (ser.t < 15)
                gains.append(f"{field} over 8-15 s: {ser[field][sel].min():.2f}..{ser[field][sel].max():.2f}")
        if gains:
            print("  adaptive gains: " + "; ".join(gains))


if __name__ == "__main__":
    main()

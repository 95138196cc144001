"""Simulation I reproduced: run the 75 s scenarios and check every value of docs/reproduction.md.

Run: python benchmarks/reproduce_sim1.py [SCENARIO ...] [--logs DIR] [--reuse]
(default: paper-sim1, paper-sim1-ccfc, paper-sim1-ftc). Each check is computed from the run's MCAP log by
the analysis library (the numbers `quadfleet analyze` prints), plus the peak formation error and the
re-forming after each obstacle encounter, the quaternion norms and the adaptive gains over 8-15 s. Every
check prints the measured value beside the documented one and PASS or FAIL (within half a unit of the
last documented digit, or the stated bound); the exit code is 1 if any check fails. The runs log every
output at every step (``log.content = "full"``), so the gains are checked at every step too.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import quadfleet
from quadfleet.analysis.metrics import convergence_time, global_error


@dataclass
class Check:
    """One documented value: ``expected`` (``None``: "no value", e.g. never settles) within ``tol``, or a
    bound (``at_least`` / ``at_most``)."""

    name: str
    measured: float | None
    expected: float | None = None
    tol: float = 0.0
    at_least: float | None = None
    at_most: float | None = None
    unit: str = ""

    @property
    def passed(self) -> bool:
        x = self.measured
        if self.at_least is not None or self.at_most is not None:
            return (
                x is not None
                and math.isfinite(x)
                and (self.at_least is None or x >= self.at_least)
                and (self.at_most is None or x <= self.at_most)
            )
        if self.expected is None:
            return x is None
        return x is not None and abs(x - self.expected) <= self.tol + 1e-12 * abs(self.expected)

    def line(self) -> str:
        shown = "none" if self.measured is None else f"{self.measured:.6g}"
        if self.at_least is not None or self.at_most is not None:
            want = " and ".join(
                f"{op} {v:g}" for op, v in ((">=", self.at_least), ("<=", self.at_most)) if v is not None
            )
        elif self.expected is None:
            want = "none"
        else:
            want = f"{self.expected:g} ± {self.tol:g}"
        return f"  {'PASS' if self.passed else 'FAIL'}  {self.name:44s} {shown:>12s} {self.unit:4s} (documented {want})"


def half(decimals: int) -> float:
    """Half a unit of the last of ``decimals`` printed decimals."""
    return 0.5 * 10.0**-decimals


#: docs/reproduction.md, Simulation I: (check, expected, tolerance or bound) per scenario
DOCUMENTED: dict[str, dict[str, tuple]] = {
    "paper-sim1": {
        "T_c(0.1 m) [s]": (5.230, half(3)),
        "steady formation residual [m]": (7.5e-5, 0.05e-5),
        "T_q(0.01) [s]": (0.493, half(3)),
        "min separation [m]": (1.636, half(3)),
        "min separation time [s]": (0.319, half(3)),
        "min separation above R_d = 1.5 m": ("at_least", 1.5),
        "min obstacle distance [m]": (1.604, half(3)),
        "min obstacle distance above R_b = 1.5 m": ("at_least", 1.5),
        "obstacle 1 peak formation error [m]": (0.706, half(3)),
        "obstacle 1 re-forms after leaving the band [s]": (0.35, half(2)),
        "obstacle 2 peak formation error [m]": (1.286, half(3)),
        "quaternion norm, max |‖Q‖ - 1|": ("at_most", 1e-15),
        "outer gain n over 8-15 s, min": (1.53, half(2)),
        "outer gain n over 8-15 s, max": (7.71, half(2)),
        "inner gain s over 8-15 s, min": (1.57, half(2)),
        "inner gain s over 8-15 s, max": (41.2, half(1)),
        "peak thrust [N]": (2835, half(0)),
        "peak thrust after T_c [N]": (41.0, half(1)),
        "peak torque [N·m]": (77.1, half(1)),
        "peak torque after T_c [N·m]": (6.2, half(1)),
    },
    "paper-sim1-ccfc": {
        "T_c(0.1 m) [s]": (None, 0.0),
        "min separation [m]": (1.459, half(3)),
        "min separation time [s]": (0.437, half(3)),
        "min obstacle distance [m]": (1.515, half(3)),
        "min obstacle distance above R_b = 1.5 m": ("at_least", 1.5),
        "obstacle 1 peak formation error [m]": (1.477, half(3)),
        "obstacle 2 peak formation error [m]": (1.161, half(3)),
        "quaternion norm, max |‖Q‖ - 1|": ("at_most", 1e-15),
        "peak thrust [N]": (226, half(0)),
        "peak torque [N·m]": (9.2, half(1)),
    },
    "paper-sim1-ftc": {
        "T_c(0.1 m) [s]": (6.520, half(3)),
        "steady formation residual [m]": (1.2e-4, 0.05e-4),
        "T_q(0.01) [s]": (None, 0.0),
        "min separation [m]": (1.561, half(3)),
        "min separation time [s]": (1.664, half(3)),
        "min separation above R_d = 1.5 m": ("at_least", 1.5),
        "min obstacle distance [m]": (1.520, half(3)),
        "min obstacle distance above R_b = 1.5 m": ("at_least", 1.5),
        "obstacle 1 peak formation error [m]": (1.980, half(3)),
        "obstacle 1 re-forms after leaving the band [s]": (1.81, half(2)),
        "obstacle 2 peak formation error [m]": (5.279, half(3)),
        "obstacle 2 re-forms after leaving the band [s]": (2.38, half(2)),
        "quaternion norm, max |‖Q‖ - 1|": ("at_most", 1e-15),
        "peak thrust [N]": (111.4, half(1)),
        "peak torque [N·m]": (12.3, half(1)),
    },
}


def encounters(t: np.ndarray, positions: np.ndarray, centers: np.ndarray, outer: np.ndarray) -> list[tuple]:
    """(obstacle, first time any follower is inside its outer radius, last time) for each obstacle touched."""
    out = []
    for k, c in enumerate(centers):
        d = np.sqrt(((positions - c) ** 2).sum(-1)).min(axis=1)
        inside = np.flatnonzero(d < outer[k])
        if len(inside):
            out.append((k + 1, float(t[inside[0]]), float(t[inside[-1]])))
    return out


def measure(res: quadfleet.Result) -> dict[str, float | None]:
    """Every quantity of :data:`DOCUMENTED` from one run's result."""
    m = res.metrics
    get = lambda d, k: None if d is None else d.get(k)  # noqa: E731
    out: dict[str, float | None] = {
        "T_c(0.1 m) [s]": m["convergence_time_s"],
        "steady formation residual [m]": m["steady_residual_m"],
        "T_q(0.01) [s]": m["attitude_convergence_time_s"],
        "min separation [m]": get(m["min_separation"], "value_m"),
        "min separation time [s]": get(m["min_separation"], "time_s"),
        "min obstacle distance [m]": get(m["min_obstacle_distance"], "value_m"),
        "peak thrust [N]": get(m["peak_thrust_N"], "value"),
        "peak thrust after T_c [N]": get(m["peak_thrust_N_after_convergence"], "value"),
        "peak torque [N·m]": get(m["peak_torque_Nm"], "value"),
        "peak torque after T_c [N·m]": get(m["peak_torque_Nm_after_convergence"], "value"),
    }
    out["min separation above R_d = 1.5 m"] = out["min separation [m]"]
    out["min obstacle distance above R_b = 1.5 m"] = out["min obstacle distance [m]"]
    err = global_error(np.sqrt((res.formation_errors**2).sum(-1)))
    centers = np.array([o["center"] for o in res.scenario["obstacles"]], dtype=float)
    outer_r = np.array([o["outer_radius"] for o in res.scenario["obstacles"]], dtype=float)
    evs = encounters(res.t, res.positions, centers, outer_r)
    next_start = [e[1] for e in evs[1:]] + [float(res.t[-1])]
    for (k, t_in, t_out), nxt in zip(evs, next_start):
        sel = (res.t >= t_in) & (res.t <= t_out)
        out[f"obstacle {k} peak formation error [m]"] = float(err[sel].max()) if sel.any() else None
        after = (res.t >= t_out) & (res.t <= nxt)
        out[f"obstacle {k} re-forms after leaving the band [s]"] = convergence_time(
            res.t[after] - t_out, err[after], 0.1
        )
    q = res.plant.quaternion
    out["quaternion norm, max |‖Q‖ - 1|"] = float(np.abs(np.sqrt((q * q).sum(-1)) - 1.0).max())
    if np.isnan(q).any():
        out["quaternion norm, max |‖Q‖ - 1|"] = math.nan
    for series, field, label in ((res.outer, "n_gain", "outer gain n"), (res.inner, "s_gain", "inner gain s")):
        if field in series:
            sel = (series.t > 8) & (series.t < 15)
            out[f"{label} over 8-15 s, min"] = float(series[field][sel].min())
            out[f"{label} over 8-15 s, max"] = float(series[field][sel].max())
    return out


def checks(name: str, values: dict[str, float | None]) -> list[Check]:
    out = []
    for label, (a, b) in DOCUMENTED.get(name, {}).items():
        x = values.get(label)
        if a == "at_least":
            out.append(Check(label, x, at_least=b))
        elif a == "at_most":
            out.append(Check(label, x, at_most=b))
        else:
            out.append(Check(label, x, a, b))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=list(DOCUMENTED))
    ap.add_argument("--logs", default=None, help="keep the logs in this folder")
    ap.add_argument("--reuse", action="store_true", help="analyse existing logs in --logs instead of running")
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory()
    folder = Path(args.logs or tmp.name)
    folder.mkdir(parents=True, exist_ok=True)
    failed = 0
    for name in args.scenarios:
        log = folder / f"{name}.mcap"
        if args.reuse and log.exists():
            res, how = quadfleet.load(log), "reused log"
        else:
            res = quadfleet.run(name, {"log.content": "full"}, output=log, overwrite=True)
            how = f"{res.t[-1]:.1f} s simulated in {res.wall_time:.1f} s wall"
        print(f"== {name} ({res.method}): {res.status}, {how}")
        found = checks(name, measure(res))
        for c in found:
            print(c.line())
        bad = sum(not c.passed for c in found)
        failed += bad
        print(f"  {len(found) - bad} of {len(found)} checks pass")
    print("all checks pass" if not failed else f"{failed} check(s) FAIL")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

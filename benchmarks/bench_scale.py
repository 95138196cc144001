"""Cost against fleet size N: generated lattice scenarios, whole runs and the pairwise kernels.

Run: python benchmarks/bench_scale.py [--sizes 6 24 96 384] [--seconds 2] [--repeat 3] [--json FILE]
     python benchmarks/bench_scale.py --plot before=A.json after=B.json --png docs/scaling.png

Prints Markdown tables (docs/scaling.md):

1. per call, at the generated scenario's initial positions (perturbed lattice, a few pairs inside the
   repulsion band) and in the exact formation (no pair inside): the dense all-pairs repulsion
   ``avoidance.vehicle_apf``, the outer loops' ``OuterSetup.avoidance_or_none`` as built for that N (the
   (N, K + N) gate below ``outer_common.SPARSE_MIN_AGENTS`` followers, the neighbour search from there), the
   sparse ``neighbours.avoidance_sparse`` / ``vehicle_apf_sparse``, the consensus product ``H @ xi`` dense
   and CSR, and the runner's contact check (``SafetyMonitor.check``) against ``neighbours.closest_pair``;
2. us per ``do_step`` of each component of ``grid_scenario(N)`` (after 20 warm-up steps, no logging);
3. whole runs of ``grid_scenario(N)`` (AFTNTSC, force actuation, 1 ms) for ``--seconds`` simulated seconds:
   "log on" is ``cosim.runner.run_scenario`` (full MCAP logging, safety monitor), "log off" is
   ``Master.run`` alone (components and exchange only); ms per simulated second and us per follower-step
   (wall time of the step loop / (steps N)), the fastest of ``--repeat`` runs.

Tables 2 and 3 are measured for each of ``--backends``: ``numba`` (the compiled kernels of ``jit``, after a
logged warm-up run that loads them) and ``numpy`` (``QUADFLEET_NUMBA=0``). ``--json`` saves the rows of
table 3; ``--plot LABEL=FILE ...`` draws saved rows (e.g. before and after a change) into ``--png``
(matplotlib Agg) without running anything.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

from quadfleet.components import avoidance, formation, neighbours
from quadfleet.cosim.builder import build_system
from quadfleet.cosim.master import Master
from quadfleet.cosim.runner import run_scenario
from quadfleet.cosim.safety import SafetyMonitor
from quadfleet.scenarios.generator import grid_scenario
from quadfleet.scenarios.schema import adjacency_matrix, pinning_vector


def use_backend(backend: str) -> None:
    """Select the step path for the components built from now on: ``numpy`` or ``numba`` (``jit``).

    A short logged warm-up run follows, so that loading (or compiling) the cached numba kernels and the
    first-use costs of the log writer are not timed.
    """
    from quadfleet.components import jit

    os.environ["QUADFLEET_NUMBA"] = {"numpy": "0", "numba": "1"}[backend]
    jit.reset()
    with tempfile.TemporaryDirectory() as tmp:
        run_scenario(grid_scenario(6, duration=0.05), Path(tmp) / "warm-up.mcap", handle_signals=False)


def best_us(fn, budget_s: float = 0.2) -> float:
    """Best-of-5 wall time of one call in microseconds, with a call count filling about ``budget_s``."""
    t = timeit.timeit(fn, number=1)
    number = max(1, min(20000, int(budget_s / 5 / max(t, 1e-7))))
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def kernel_rows(sizes: list[int]) -> list[dict]:
    """Per-call costs (us) of the pairwise kernels at the generated scenarios' states (module docstring)."""
    return [kernel_row(n) for n in sizes]


def kernel_row(n: int) -> dict:
    """One row of :func:`kernel_rows`."""
    sc = grid_scenario(n)
    system = build_system(sc)
    setup = system.components["outer"]._setup
    D = np.array(sc["formation"]["offsets"])
    p_init = np.array(sc["fleet"]["initial_position"])
    p_form = D + np.array(sc["leader"]["origin"])
    v = np.random.default_rng(0).normal(scale=0.5, size=(n, 3))
    W = setup.pair_weights
    A = adjacency_matrix(n, sc["graph"]["edges"])
    H = formation.consensus_matrix(A, pinning_vector(n, sc["graph"]["pinned"]))
    Hs = neighbours.consensus_matrix_sparse(A, pinning_vector(n, sc["graph"]["pinned"]))
    xi = p_init - D
    monitor = SafetyMonitor(sc)
    obst = (setup.obstacle_centers, setup.obstacle_inner, setup.obstacle_outer, setup.obstacle_weight)
    rep = (setup.repulsion_inner, setup.repulsion_outer, setup.repulsion_weight, setup.clamp)
    row = {"N": n, "pairs < R_c init": len(neighbours.close_pairs(p_init, rep[1])[0])}
    for label, p in (("init", p_init), ("form", p_form)):
        row[f"dense vehicle_apf {label}"] = best_us(lambda p=p: avoidance.vehicle_apf(p, v, W, *rep))
        row[f"OuterSetup.avoidance_or_none {label}"] = best_us(lambda p=p: setup.avoidance_or_none(p, v))
        row[f"sparse avoidance_sparse {label}"] = best_us(
            lambda p=p: neighbours.avoidance_sparse(p, v, *obst, *rep, None)
        )
    row["sparse vehicle_apf_sparse init"] = best_us(lambda: neighbours.vehicle_apf_sparse(p_init, v, *rep))
    row["H @ xi dense"] = best_us(lambda: H @ xi)
    row["H @ xi CSR"] = best_us(lambda: Hs @ xi)
    row["contact check SafetyMonitor.check"] = best_us(lambda: monitor.check(0.0, p_form))
    row["contact check neighbours.closest_pair"] = best_us(lambda: neighbours.closest_pair(p_form, monitor.pair_limit))
    return row


def component_rows(sizes: list[int], backend: str) -> list[dict]:
    """us per ``do_step`` of each component of ``grid_scenario(N)`` after 20 warm-up steps (no logging)."""
    rows = []
    for n in sizes:
        system = build_system(grid_scenario(n, duration=1.0))
        master = Master(system)
        master.initialize(0.0)
        master.run(20)
        h = system.step
        row = {"N": n, "backend": backend}
        for name in ("outer", "inner", "plant", "leader"):
            comp = system.components[name]
            row[name] = best_us(lambda comp=comp, h=h: comp.do_step(0.02, h), budget_s=0.1)
        master.terminate()
        rows.append(row)
    return rows


def run_once(sc: dict, logging: bool, tmp: Path) -> tuple[float, int, str]:
    """(wall time of the step loop in s, steps, status) of one run of ``sc``."""
    if logging:
        res = run_scenario(sc, tmp / f"{sc['name']}.mcap", handle_signals=False)
        return res.wall_time, res.steps, res.status
    system = build_system(sc)
    master = Master(system)
    n_steps = int(round(sc["duration"] / system.step))
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        master.initialize(0.0)
        t0 = time.perf_counter()
        done = master.run(n_steps)
        wall = time.perf_counter() - t0
    master.terminate()
    return wall, done, "completed"


def run_rows(
    sizes: list[int], seconds: float, seconds_large: float, large: int, backend: str, repeat: int = 1
) -> list[dict]:
    """One row per (N, logging): the fastest of ``repeat`` runs."""
    rows = []
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for n in sizes:
            sc = grid_scenario(n, duration=seconds_large if n >= large else seconds)
            for logging in (True, False):
                wall, steps, status = min(
                    (run_once(sc, logging, tmp) for _ in range(max(1, repeat))), key=lambda r: r[0]
                )
                sim_done = steps * sc["timing"]["step"]
                row = {
                    "N": n,
                    "backend": backend,
                    "log": "on" if logging else "off",
                    "sim s": sim_done,
                    "steps": steps,
                    "wall s": wall,
                    "ms per sim s": wall / sim_done * 1e3,
                    "us per follower-step": wall / (steps * n) * 1e6,
                    "status": status,
                }
                rows.append(row)
                print(
                    f"  N={n:4d} {backend:5s} log {row['log']:3s} {steps:5d} steps {wall:7.2f} s "
                    f"{row['ms per sim s']:9.1f} ms/sim-s {row['us per follower-step']:7.2f} us/follower-step {status}",
                    flush=True,
                )
    return rows


def markdown(rows: list[dict], keys: list[str], fmt: dict[str, str] | None = None) -> str:
    fmt = fmt or {}
    out = ["| " + " | ".join(keys) + " |", "|" + "|".join(" --- " for _ in keys) + "|"]
    for r in rows:
        cells = []
        for k in keys:
            v = r[k]
            cells.append(format(v, fmt.get(k, ".1f")) if isinstance(v, float) else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def plot(series: dict[str, list[dict]], path: Path) -> None:
    """ms per simulated second (log-log) and us per follower-step against N, one line per label/backend/log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    colour = 0
    sizes: set[int] = set()
    for label, rows in series.items():
        for backend in ("numba", "numpy"):
            for log in ("on", "off"):
                sel = sorted((r for r in rows if (r["backend"], r["log"]) == (backend, log)), key=lambda r: r["N"])
                if not sel:
                    continue
                n = [r["N"] for r in sel]
                sizes.update(n)
                kw = {
                    "color": f"C{colour % 10}",
                    "marker": "o" if log == "on" else "s",
                    "label": f"{label}: {backend}, log {log}",
                }
                style = "-" if log == "on" else ":"
                axes[0].loglog(n, [r["ms per sim s"] for r in sel], style, **kw)
                axes[1].semilogx(n, [r["us per follower-step"] for r in sel], style, **kw)
            colour += 1
    axes[0].set_ylabel("wall ms per simulated second")
    axes[1].set_ylabel("wall µs per follower-step")
    axes[1].set_ylim(bottom=0)
    for ax in axes:
        ax.set_xlabel("followers N")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xticks(sorted(sizes))
        ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.get_xaxis().set_minor_formatter(matplotlib.ticker.NullFormatter())
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle("grid_scenario(N), AFTNTSC, 1 ms step: cost against fleet size (benchmarks/bench_scale.py)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


RUN_KEYS = ["N", "backend", "log", "sim s", "steps", "wall s", "ms per sim s", "us per follower-step", "status"]
RUN_FMT = {"sim s": ".3g", "wall s": ".2f", "us per follower-step": ".2f"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 24, 96, 384])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per run")
    ap.add_argument("--seconds-large", type=float, default=None, help="simulated seconds for N >= --large")
    ap.add_argument("--large", type=int, default=384)
    ap.add_argument("--backends", nargs="+", default=["numba", "numpy"], choices=["numba", "numpy"])
    ap.add_argument("--repeat", type=int, default=1, help="runs per configuration (the fastest is reported)")
    ap.add_argument("--no-runs", action="store_true", help="kernel table only")
    ap.add_argument("--no-kernels", action="store_true", help="run tables only")
    ap.add_argument("--json", type=Path, default=None, help="save the whole-run rows")
    ap.add_argument("--plot", nargs="+", metavar="LABEL=FILE", default=None, help="plot saved rows, run nothing")
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args()
    if args.plot:
        series = {}
        for item in args.plot:
            label, _, file = item.partition("=")
            series[label] = json.loads(Path(file).read_text())
            print(f"## {label} ({file})")
            print(markdown(series[label], RUN_KEYS, RUN_FMT))
        if args.png:
            plot(series, args.png)
            print(f"wrote {args.png}")
        return
    if not args.no_kernels:
        print("## Per call (us)", flush=True)
        krows = kernel_rows(args.sizes)
        table = [{"kernel": k, **{f"N = {r['N']}": r[k] for r in krows}} for k in krows[0] if k != "N"]
        print(markdown(table, list(table[0])))
    if args.no_runs:
        return
    crows, rows = [], []
    large_s = args.seconds_large or args.seconds
    for backend in args.backends:
        use_backend(backend)
        print(f"## Per do_step (us), {backend}", flush=True)
        crows += component_rows(args.sizes, backend)
        print(markdown(crows[-len(args.sizes) :], list(crows[0])), flush=True)
        print(f"## Whole runs, {backend}", flush=True)
        rows += run_rows(args.sizes, args.seconds, large_s, args.large, backend, args.repeat)
    print("## Per do_step (us)")
    print(markdown(crows, list(crows[0])))
    print("## Whole runs")
    print(markdown(rows, RUN_KEYS, RUN_FMT))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
        print(f"wrote {args.json}")
    if args.png:
        plot({"": rows}, args.png)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()

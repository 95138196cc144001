"""paper-sim1 natively, through FMI 3.0 FMUs and through FMI 2.0 FMUs, side by side: wall time and where it goes.

For each backend (every component: plant, leader, outer and inner loop) the benchmark

1. runs the scenario as ``quadfleet run`` does (``cosim.runner.run_scenario``: master, MCAP log,
   safety monitor) and reports the wall time, its ratio to native (targets: FMI 3 within 4x,
   FMI 2 within 10x) and the largest difference of the logged plant states from the native log;
2. profiles one stretch of the loop without the log (``--profile-seconds``): time inside each
   component's ``do_step``; for an FMU the native component's own time is subtracted, the rest is the
   FMI round trip (ctypes -> the FMU's C library -> Python slave -> value buffers -> the component);
3. with ``--libcosim S`` (default 10), runs the FMI 2.0 system for S seconds in libcosim from an SSP
   package and compares its plant states with our master under ``timing.scheme = "jacobi"`` (libcosim's
   algorithm; ``quadfleet.cosim.libcosim_run``), required within 1e-6.

Run: python benchmarks/bench_fmu.py [--duration 75] [--profile-seconds 5] [--libcosim 10] [--set KEY=VALUE]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test helpers (log comparison)
from helpers.log_compare import compare_topic  # noqa: E402

from quadfleet.cosim.builder import build_system
from quadfleet.cosim.master import Master
from quadfleet.cosim.runner import run_scenario
from quadfleet.scenarios.loader import load_scenario

ROLES = ("outer", "inner", "plant", "leader")
BACKENDS = ("native", "fmu3", "fmu2")
WARM_UP = 200  # steps run before the profile starts (first-call costs, caches)


def scenario(backend: str, duration: float, overrides: list[str]) -> dict:
    return load_scenario(None, [f"duration={duration}", *overrides, *(f"{r}.backend={backend}" for r in ROLES)])


def profile(backend: str, seconds: float, overrides: list[str]) -> dict[str, float]:
    """µs per communication step inside each component's do_step, and the master's own share ("master")."""
    sc = scenario(backend, seconds + WARM_UP * 0.001, overrides)
    system = build_system(sc)
    master = Master(system)
    steps = int(round(seconds / system.step))
    spent = dict.fromkeys(system.order, 0.0)
    for name in system.order:
        comp = system.components[name]
        inner = comp.do_step

        def timed(t, h, _f=inner, _n=name):
            t0 = time.perf_counter()
            _f(t, h)
            spent[_n] += time.perf_counter() - t0

        comp.do_step = timed
    try:
        master.initialize(0.0)
        for _ in range(WARM_UP):
            master.step()
        for name in spent:
            spent[name] = 0.0
        t0 = time.perf_counter()
        for _ in range(steps):
            master.step()
        total = time.perf_counter() - t0
    finally:
        master.terminate()
    out = {n: v / steps * 1e6 for n, v in spent.items()}
    out["master"] = total / steps * 1e6 - sum(out.values())
    out["total"] = total / steps * 1e6
    return out


def step_costs(blocks: int, steps: int, overrides: list[str]) -> dict[str, dict[str, float]]:
    """µs per communication step in each component's do_step and in the whole master step, per backend.

    The three systems (native, every component an FMI 3.0 FMU, every component an FMI 2.0 FMU) are built
    once and stepped side by side on the master path: ``blocks`` rounds of ``steps`` steps each, the
    backends interleaved within every round, so a busy machine slows them alike; each figure is the
    smallest block mean (the least disturbed), the statistic of a noisy shared machine; "components" is
    the sum of the four components' figures.
    """
    systems, masters, spent = {}, {}, {}
    for backend in BACKENDS:
        sc = scenario(backend, (blocks * steps + WARM_UP) * 0.001 + 1.0, overrides)
        system = build_system(sc)
        spent[backend] = dict.fromkeys(system.order, 0.0)
        for name in system.order:
            comp = system.components[name]
            inner = comp.do_step

            def timed(t, h, _f=inner, _n=name, _s=spent[backend]):
                t0 = time.perf_counter()
                _f(t, h)
                _s[_n] += time.perf_counter() - t0

            comp.do_step = timed
        systems[backend], masters[backend] = system, Master(system)
        masters[backend].initialize(0.0)
        for _ in range(WARM_UP):
            masters[backend].step()
    best = {b: {n: float("inf") for n in [*ROLES, "components", "total"]} for b in BACKENDS}
    try:
        for _ in range(blocks):
            for backend in BACKENDS:
                master, used = masters[backend], spent[backend]
                for name in used:
                    used[name] = 0.0
                t0 = time.perf_counter()
                for _ in range(steps):
                    master.step()
                total = (time.perf_counter() - t0) / steps * 1e6
                per = {n: used[n] / steps * 1e6 for n in ROLES}
                row = best[backend]
                for n in ROLES:
                    row[n] = min(row[n], per[n])
                row["total"] = min(row["total"], total)
    finally:
        for master in masters.values():
            master.terminate()
    for row in best.values():
        row["components"] = sum(row[n] for n in ROLES)
    return best


def cprofile(backend: str, seconds: float, overrides: list[str], top: int = 14) -> None:
    """The Python functions that take the time in a ``backend`` run (cProfile, sorted by own time)."""
    import cProfile
    import pstats

    sc = scenario(backend, seconds, overrides)
    system = build_system(sc)
    master = Master(system)
    master.initialize(0.0)
    steps = int(round(seconds / system.step))
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        master.step()
    prof.disable()
    master.terminate()
    print(f"\ncProfile of {seconds:g} s through {backend} (own time per function, top {top}; the FMUs' Python runs")
    print("in this interpreter, called back from their C++ wrappers):")
    stats = pstats.Stats(prof)
    stats.sort_stats("tottime")
    width = 0
    rows = []
    for func, (_cc, nc, tt, ct, _callers) in sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]:
        name = f"{Path(func[0]).name}:{func[1]}({func[2]})" if func[0] != "~" else func[2]
        rows.append((name, nc, tt, ct))
        width = max(width, len(name))
    for name, nc, tt, ct in rows:
        print(f"  {name:{width}s} {nc:8d} calls {tt / steps * 1e6:8.1f} µs/step own {ct / steps * 1e6:8.1f} cumulative")


def libcosim_check(seconds: float, overrides: list[str]) -> None:
    from helpers import libcosim_run

    from quadfleet.cosim.ssp import scenario_fmus, write_ssp

    reason = libcosim_run.available()
    if reason:
        print(f"\nlibcosim cross-check skipped: {reason}")
        return
    sc = load_scenario(None, [f"duration={seconds}", "timing.scheme=jacobi", *overrides])
    steps = int(round(seconds / float(sc["timing"]["step"])))
    state = ["position", "velocity", "quaternion", "angular_velocity"]
    with tempfile.TemporaryDirectory() as tmp:
        system, fmus = scenario_fmus(sc)
        ssp = write_ssp(system, fmus, Path(tmp) / "system.ssp", "bench")
        t0 = time.perf_counter()
        lc = libcosim_run.run_ssp_subprocess(ssp, steps, float(sc["timing"]["step"]), {"plant": state}, timeout=3600)
        wall_lc = time.perf_counter() - t0
    system = build_system(sc)
    master = Master(system)
    plant = system.components["plant"]
    worst = np.zeros(steps)
    master.initialize(0.0)
    t0 = time.perf_counter()
    for k in range(steps):
        master.step()
        worst[k] = max(float(np.max(np.abs(plant.outputs[v] - lc[f"plant.{v}"][k]))) for v in state)
    wall_ours = time.perf_counter() - t0
    master.terminate()
    verdict = "ok" if worst.max() <= 1e-6 else "FAILED (> 1e-6)"
    print(f"\nlibcosim (OSP, fixed-step = jacobi) vs quadfleet jacobi, FMI 2.0 system from an SSP, {seconds:g} s:")
    print(f"  max |plant state difference| {worst.max():.3e} ({verdict})")
    print(f"  wall: libcosim {wall_lc:.1f} s (child process, incl. start-up), quadfleet native {wall_ours:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=75.0, help="simulated seconds of the full runs (default 75)")
    ap.add_argument("--profile-seconds", type=float, default=5.0, help="simulated seconds profiled per backend")
    ap.add_argument("--libcosim", type=float, default=10.0, help="seconds of the libcosim cross-check (0: skip)")
    ap.add_argument("--rounds", type=int, default=3, help="profile rounds per backend (the best is shown)")
    ap.add_argument("--blocks", type=int, default=40, help="interleaved blocks of the stepping-cost comparison")
    ap.add_argument("--block-steps", type=int, default=250, help="steps per block of the stepping-cost comparison")
    ap.add_argument("--only-costs", action="store_true", help="only the stepping-cost comparison")
    ap.add_argument("--cprofile", default="fmu2", choices=[*BACKENDS, "none"], help="function-level profile of")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    if args.only_costs:
        costs = step_costs(args.blocks, args.block_steps, args.overrides)
        for b in BACKENDS:
            print(f"{b:8s} " + " ".join(f"{n} {costs[b][n]:.1f}" for n in [*ROLES, "components", "total"]))
        for b in BACKENDS[1:]:
            ratio = costs[b]["components"] / costs["native"]["components"]
            print(
                f"{b}: components {ratio:.2f}x native, master step {costs[b]['total'] / costs['native']['total']:.2f}x"
            )
        return

    walls, logs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for backend in BACKENDS:
            sc = scenario(backend, args.duration, args.overrides)
            t0 = time.perf_counter()
            result = run_scenario(sc, Path(tmp) / f"{backend}.mcap", handle_signals=False)
            walls[backend] = time.perf_counter() - t0  # build (FMU extraction, instantiation) + run + log
            logs[backend] = result.log_path
            print(
                f"{backend:6s} {result.status}: {result.t_end:g} s simulated, run {result.wall_time:.1f} s", flush=True
            )
        diffs = {b: compare_topic(logs["native"], logs[b], "/signals/plant").max_abs for b in BACKENDS}
    print(f"\npaper-sim1, {args.duration:g} s at h = 1 ms, every component through the backend, with the MCAP log")
    print(
        f"{'backend':8s} {'wall s':>8s} {'x native':>9s} {'target':>8s} {'ms/step':>8s} {'max |plant - native|':>21s}"
    )
    steps = args.duration / 0.001
    targets = {"native": "", "fmu3": "<= 4x", "fmu2": "<= 10x"}
    for b in BACKENDS:
        ratio = walls[b] / walls["native"]
        print(f"{b:8s} {walls[b]:8.1f} {ratio:9.2f} {targets[b]:>8s} {walls[b] / steps * 1e3:8.3f} {diffs[b]:21.3e}")

    print(
        f"\nwhere the time goes (µs per communication step, {args.profile_seconds:g} s without the log; "
        f"best of {args.rounds} interleaved rounds):"
    )
    rounds = [{b: profile(b, args.profile_seconds, args.overrides) for b in BACKENDS} for _ in range(args.rounds)]
    profiles = {b: {k: min(r[b][k] for r in rounds) for k in rounds[0][b]} for b in BACKENDS}
    names = [*ROLES, "master", "total"]
    print(f"{'':8s} " + " ".join(f"{n:>9s}" for n in names))
    for b in BACKENDS:
        print(f"{b:8s} " + " ".join(f"{profiles[b][n]:9.1f}" for n in names))
    for b in BACKENDS[1:]:
        overhead = {r: profiles[b][r] - profiles["native"][r] for r in ROLES}
        print(
            f"{b} FMI overhead per step (FMU do_step - native do_step): "
            + ", ".join(f"{r} {overhead[r]:.1f}" for r in ROLES)
            + f"; total {sum(overhead.values()):.1f} µs"
        )
    print(
        f"\nstepping cost on the master path (µs per step; {args.blocks} interleaved blocks of {args.block_steps} "
        "steps, the least disturbed block):"
    )
    costs = step_costs(args.blocks, args.block_steps, args.overrides)
    names = [*ROLES, "components", "total"]
    print(f"{'':8s} " + " ".join(f"{n:>10s}" for n in names))
    for b in BACKENDS:
        print(f"{b:8s} " + " ".join(f"{costs[b][n]:10.1f}" for n in names))
    for b in BACKENDS[1:]:
        ratio = costs[b]["components"] / costs["native"]["components"]
        total = costs[b]["total"] / costs["native"]["total"]
        print(f"{b}: the four components {ratio:.2f}x native (target <= 1.5x); the whole master step {total:.2f}x")
    if args.cprofile != "none":
        cprofile(args.cprofile, min(args.profile_seconds, 1.0), args.overrides)
    if args.libcosim > 0:
        libcosim_check(args.libcosim, args.overrides)


if __name__ == "__main__":
    main()

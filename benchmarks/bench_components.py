"""Per-component cost of one communication step (µs), no logging: where the simulation time goes.

Run: python benchmarks/bench_components.py [SCENARIO] [--steps N]
"""

import argparse
import time

from quadfleet.cosim.builder import build_system
from quadfleet.cosim.master import Master
from quadfleet.scenarios.loader import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenarios", nargs="*", default=["paper-sim1", "paper-sim1-ccfc", "paper-sim1-ftc"])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    print(
        f"{'scenario':18s} {'leader':>8s} {'outer':>8s} {'inner':>8s} {'plant':>8s} {'master':>8s} "
        f"{'total':>8s}  us/step"
    )
    for name in args.scenarios:
        sc = load_scenario(name, [f"duration={args.steps * 0.001}", *args.overrides])
        system = build_system(sc)
        m = Master(system)
        m.initialize(0.0)
        acc = dict.fromkeys(system.order, 0.0)
        for n in system.order:
            comp = system.components[n]
            inner = comp.do_step

            def timed(t, h, _f=inner, _n=n, _acc=acc):
                t0 = time.perf_counter()
                _f(t, h)
                _acc[_n] += time.perf_counter() - t0

            comp.do_step = timed
        t0 = time.perf_counter()
        for _ in range(args.steps):
            m.step()
        total = (time.perf_counter() - t0) / args.steps * 1e6
        per = {n: v / args.steps * 1e6 for n, v in acc.items()}
        master = total - sum(per.values())
        print(
            f"{name:18s} {per['leader']:8.1f} {per['outer']:8.1f} {per['inner']:8.1f} {per['plant']:8.1f} "
            f"{master:8.1f} {total:8.1f}"
        )


if __name__ == "__main__":
    main()

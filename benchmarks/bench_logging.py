"""Serialising one fleet-wide log message: orjson vs the standard json module, side by side.

Run: python benchmarks/bench_logging.py
"""

from __future__ import annotations

import json
import timeit

import numpy as np
import orjson


def main() -> None:
    rng = np.random.default_rng(0)
    msg = {
        "t": 1.234,
        "position": rng.normal(size=(6, 3)),
        "velocity": rng.normal(size=(6, 3)),
        "quaternion": rng.normal(size=(6, 4)),
        "angular_velocity": rng.normal(size=(6, 3)),
    }
    n = 20000
    t_or = timeit.timeit(lambda: orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY), number=n) / n
    t_js = (
        timeit.timeit(
            lambda: json.dumps({k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in msg.items()}), number=n
        )
        / n
    )
    print(f"{'encoder':10s} {'us/message':>12s}")
    print(f"{'orjson':10s} {t_or * 1e6:12.2f}")
    print(f"{'json':10s} {t_js * 1e6:12.2f}")
    print(f"ratio json/orjson: {t_js / t_or:.1f}x")


if __name__ == "__main__":
    main()

"""Serialising one fleet-wide log message: CDR (the log's per-step format) vs orjson vs json, side by side.

The compiled loop stages rows straight into tables (cosim/steploop.py); this measures the formats alone.

Run: python benchmarks/bench_logging.py
"""

from __future__ import annotations

import json
import timeit

import numpy as np
import orjson

from quadfleet.runlog import cdr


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
    lay = cdr.layout([("t", "float64", ())] + [(k, "float64", v.shape) for k, v in msg.items() if k != "t"])
    encoder = cdr.CdrEncoder(lay)
    t_enc = timeit.timeit(lambda: encoder.encode(msg), number=n) / n
    print(f"{'encoder':14s} {'us/message':>12s}")
    print(f"{'CDR, encode':14s} {t_enc * 1e6:12.2f}")
    print(f"{'orjson':14s} {t_or * 1e6:12.2f}")
    print(f"{'json':14s} {t_js * 1e6:12.2f}")
    print(f"ratio json/orjson: {t_js / t_or:.1f}x, orjson/CDR: {t_or / t_enc:.1f}x")


if __name__ == "__main__":
    main()

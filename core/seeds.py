"""Independent seeds from one seed: ``SeedSequence`` streams, for the stochastic parts of a run or study.

One place for the derivation, so that a fault model's seed inside a run and a run's seed inside a Monte
Carlo study come from the same well-mixed construction (numpy's ``SeedSequence`` hashes its entropy
words, so neighbouring inputs give unrelated outputs).
"""

from __future__ import annotations

import numpy as np


def seed_stream(*entropy: int) -> int:
    """A 63-bit seed (>= 0) determined by the integers ``entropy``: ``SeedSequence(entropy)``'s first
    two 32-bit words, combined."""
    state = np.random.SeedSequence([int(e) for e in entropy]).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)

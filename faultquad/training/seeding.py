"""Seeding of a run: its root JAX key and host-side numpy generators.

`seed_everything(seed)` returns the key all jitted randomness is split from; `host_rng(seed,
*stream)` gives host-side generators; `check_seed` validates a seed.
"""

from __future__ import annotations

import random
from typing import Any

import jax
import numpy as np

__all__ = ["host_rng", "seed_everything"]


def check_seed(seed: Any) -> int:
    """``seed`` as an int; ValueError unless it is an int in [0, 2**32)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed < 2**32:
        raise ValueError(f"seed must be an int in [0, 2**32), got {seed!r}")
    return int(seed)


def seed_everything(seed: int) -> jax.Array:
    """Return the run's root JAX key (`jax.random.key(seed)`, a typed key).

    Only this key determines the run: all randomness in jitted code must be split from it (and
    checkpointed with the state). Python's `random` and numpy's legacy global RNG are seeded
    too, only as a safety net for third-party code; our own host-side randomness uses
    `host_rng(seed)`. Seeds must be in [0, 2**32) (larger ones would alias in 32-bit JAX).
    """
    seed = check_seed(seed)
    random.seed(seed)
    np.random.seed(seed)
    return jax.random.key(seed)


def host_rng(seed: int, *stream: int) -> np.random.Generator:
    """numpy Generator derived from `seed` (and optional stream ids) for host-side randomness."""
    return np.random.default_rng(np.random.SeedSequence([check_seed(seed), *map(int, stream)]))

"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import time

import jax


def _best_of(fn, *args, repeat: int = 3) -> float:
    """The shortest of `repeat` calls ``fn(*args)`` (seconds, to ``block_until_ready``), after
    one untimed call (compilation, warm-up)."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best

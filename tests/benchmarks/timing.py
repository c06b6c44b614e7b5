"""Timing helpers of the speed benchmarks, which report ratios against a GEMM measured in the same run."""

import math
import time
from collections.abc import Callable


def best_time(function: Callable[[], object], repeats: int, rounds: int = 5) -> float:
    """The fastest mean time per call over ``rounds`` rounds of ``repeats`` calls (least disturbed by load)."""
    function()
    best = math.inf
    for _ in range(rounds):
        started = time.perf_counter()
        for _ in range(repeats):
            function()
        best = min(best, (time.perf_counter() - started) / repeats)
    return best

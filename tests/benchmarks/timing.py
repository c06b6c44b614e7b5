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


def interleaved_against_gemm(
    step: Callable[[], object], step_repeats: int, gemm_size: int = 1024, alternations: int = 6
) -> tuple[float, float]:
    """``(gemm FLOP/s, best seconds per step)``: a float32 ``gemm_size``^3 GEMM and ``step`` timed in
    alternation, so that both see the same load from other processes (the benchmarks' same-run ratio)."""
    import torch

    left, right = torch.randn(gemm_size, gemm_size), torch.randn(gemm_size, gemm_size)
    product = torch.empty(gemm_size, gemm_size)
    gemm_times, step_times = [], []
    for _ in range(alternations):
        gemm_times.append(best_time(lambda: torch.matmul(left, right, out=product), 10, rounds=2))
        step_times.append(best_time(step, step_repeats, rounds=2))
    return 2 * gemm_size**3 / min(gemm_times), min(step_times)

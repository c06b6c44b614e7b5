"""Speed of the dynamics ensemble (pytest-benchmark; not run by default).

Run: ``python -m pytest tests/benchmarks/test_dynamics_speed.py -q --benchmark-only -s``. Threads:
``P3BENCH_BENCH_THREADS`` (default 2). Every figure is also printed and stored in the benchmark's ``extra_info``.

(a) a rollout step of 300 trajectories through the 5 elites of a paper-size ensemble (4 x 200, Hopper
    dimensions), as the ratio of its analytically counted FLOP/s (elites x live rows x 2 x sum of layer
    in x out) to a plain float32 ``torch.matmul`` GEMM (1024^3) measured in the same run, interleaved with it
    so that both see the same machine load. Target: >= 0.8.
(b) terminated trajectories cost nothing: a step of B/4 live rows against one of B.
(c) training: one Adam step at batch 256 x 7 members, extrapolated to one epoch over 1M transitions
    (target <= 150 s).
(d) training throughput: one training step (forward, Gaussian NLL, backward, Adam) of the paper preset's 7 x 256
    minibatch, as the ratio of its counted FLOP/s (:func:`training_step_flops`) to the same-run GEMM, interleaved
    as in (a). Target: >= 0.6.
(e) mixed precision: the same step with ``training_precision="bfloat16"``, timed in alternation with the float32
    step (its speed-up) and against a bfloat16 GEMM of the same run (its throughput ratio). Skipped on a CPU
    without bfloat16 matrix units, where bfloat16 products are not faster.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from p3bench.common.checks import has_fast_bfloat16
from p3bench.dynamics.config import PRESETS
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.dynamics.training import make_optimizer, training_step
from tests.benchmarks.timing import best_time, interleaved_against_gemm

OBSERVATION_DIM, ACTION_DIM = 11, 3  # Hopper
ROWS = 300
GEMM_SIZE = 1024


def training_step_flops(model: ProbabilisticEnsemble, batch: int) -> int:
    """FLOPs of one training step's layer products on ``batch`` rows per member (element-wise work not counted).

    Per layer of ``in x out`` and member: the forward product (``2 batch in out``), the weight gradient
    ``z^T dh`` (the same) and, except for the first layer (the data need no gradient), the input gradient
    ``dh W^T`` (the same again).
    """
    total = 0
    for layer, weight in enumerate(model.weights):
        products = 2 if layer == 0 else 3
        total += products * 2 * batch * weight.shape[1] * weight.shape[2]
    return model.members * total


def paper_model() -> ProbabilisticEnsemble:
    model = ProbabilisticEnsemble(
        OBSERVATION_DIM, ACTION_DIM, PRESETS["paper"], generator=torch.Generator().manual_seed(0)
    )
    return model.eval()


def step_arguments(model: ProbabilisticEnsemble, rows: int) -> tuple[torch.Tensor, ...]:
    generator = torch.Generator().manual_seed(1)
    return (
        torch.randn(rows, OBSERVATION_DIM, generator=generator),
        torch.rand(rows, ACTION_DIM, generator=generator) * 2 - 1,
        torch.randint(0, model.elites, (rows,), generator=generator),
        torch.randn(rows, OBSERVATION_DIM + 1, generator=generator),
    )


def test_rollout_step_reaches_gemm_throughput(benchmark, threads):
    model = paper_model()
    arguments = step_arguments(model, ROWS)
    gemm_rate, step_time = interleaved_against_gemm(lambda: model.step(*arguments), 50, GEMM_SIZE)
    step_rate = model.step_flops(ROWS) / step_time
    ratio = step_rate / gemm_rate
    benchmark.extra_info.update(
        threads=threads,
        gemm_gflops=gemm_rate / 1e9,
        step_gflops=step_rate / 1e9,
        step_ms=step_time * 1e3,
        ratio_to_gemm=ratio,
        target=0.8,
    )
    print(
        f"\n(a) step B={ROWS}, 5 elites, 4x200, {threads} threads: {step_time * 1e3:.2f} ms, "
        f"{step_rate / 1e9:.1f} GFLOP/s vs GEMM {gemm_rate / 1e9:.1f} GFLOP/s: ratio {ratio:.3f} (target 0.8)"
    )
    benchmark.pedantic(model.step, args=arguments, rounds=30, iterations=5, warmup_rounds=3)


def test_terminated_trajectories_cost_nothing(benchmark, threads):
    model = paper_model()
    full = step_arguments(model, ROWS)
    quarter = tuple(tensor[: ROWS // 4] for tensor in full)
    full_times, quarter_times = [], []
    for _ in range(4):
        full_times.append(best_time(lambda: model.step(*full), 30, rounds=2))
        quarter_times.append(best_time(lambda: model.step(*quarter), 30, rounds=2))
    fraction = min(quarter_times) / min(full_times)
    benchmark.extra_info.update(
        threads=threads,
        full_ms=min(full_times) * 1e3,
        quarter_ms=min(quarter_times) * 1e3,
        time_fraction=fraction,
    )
    print(
        f"\n(b) B={ROWS} live: {min(full_times) * 1e3:.2f} ms; B/4 live: {min(quarter_times) * 1e3:.2f} ms "
        f"({fraction:.2f} of the time; 0.25 is proportional)"
    )
    assert fraction < 0.5
    benchmark.pedantic(model.step, args=quarter, rounds=30, iterations=5, warmup_rounds=3)


def training_problem(seed: int, precision: str = "float32") -> tuple:
    """The paper ensemble, its optimizer and one random minibatch per member (``seed`` draws the batch)."""
    config = replace(PRESETS["paper"], training_precision=precision)
    model = ProbabilisticEnsemble(
        OBSERVATION_DIM, ACTION_DIM, config, generator=torch.Generator().manual_seed(0)
    )
    optimizer = make_optimizer(model, config)
    generator = torch.Generator().manual_seed(seed)
    inputs = torch.randn(config.members, config.batch_size, OBSERVATION_DIM + ACTION_DIM, generator=generator)
    targets = torch.randn(config.members, config.batch_size, OBSERVATION_DIM + 1, generator=generator)
    return config, model, optimizer, inputs, targets


def test_training_epoch_on_a_million_transitions(benchmark, threads):
    config, model, optimizer, inputs, targets = training_problem(2)
    seconds = best_time(lambda: training_step(model, optimizer, inputs, targets), 10, rounds=4)
    steps = math.ceil(1_000_000 / config.batch_size)
    benchmark.extra_info.update(
        threads=threads, step_ms=seconds * 1e3, epoch_1m_seconds=seconds * steps, target_seconds=150
    )
    print(
        f"\n(c) training step 7 x 256: {seconds * 1e3:.1f} ms; one epoch over 1M transitions "
        f"({steps} steps): {seconds * steps:.0f} s (target 150 s)"
    )
    benchmark.pedantic(
        training_step, args=(model, optimizer, inputs, targets), rounds=10, iterations=1, warmup_rounds=1
    )


def test_training_step_reaches_gemm_throughput(benchmark, threads):
    config, model, optimizer, inputs, targets = training_problem(3)
    gemm_rate, step_time = interleaved_against_gemm(
        lambda: training_step(model, optimizer, inputs, targets), 10, GEMM_SIZE
    )
    step_rate = training_step_flops(model, config.batch_size) / step_time
    ratio = step_rate / gemm_rate
    benchmark.extra_info.update(
        threads=threads,
        gemm_gflops=gemm_rate / 1e9,
        step_gflops=step_rate / 1e9,
        step_ms=step_time * 1e3,
        ratio_to_gemm=ratio,
        target=0.6,
    )
    print(
        f"\n(d) training step {config.members} x {config.batch_size}, 4x200, {threads} threads: "
        f"{step_time * 1e3:.2f} ms, {step_rate / 1e9:.1f} GFLOP/s vs GEMM {gemm_rate / 1e9:.1f} GFLOP/s: "
        f"ratio {ratio:.3f} (target 0.6)"
    )
    benchmark.pedantic(
        training_step, args=(model, optimizer, inputs, targets), rounds=10, iterations=1, warmup_rounds=1
    )


@pytest.mark.skipif(not has_fast_bfloat16("cpu"), reason="no AMX / AVX-512 BF16 on this CPU")
def test_bfloat16_training_step_speedup(benchmark, threads):
    config, exact, exact_optimizer, inputs, targets = training_problem(3)
    _, low, low_optimizer, _, _ = training_problem(3, "bfloat16")
    exact_times, low_times = [], []
    for _ in range(6):  # alternated, so that both see the same load
        exact_times.append(
            best_time(lambda: training_step(exact, exact_optimizer, inputs, targets), 10, rounds=2)
        )
        low_times.append(best_time(lambda: training_step(low, low_optimizer, inputs, targets), 10, rounds=2))
    speedup = min(exact_times) / min(low_times)
    size = GEMM_SIZE
    left = torch.randn(size, size, dtype=torch.bfloat16)
    right = torch.randn(size, size, dtype=torch.bfloat16)
    gemm_rate = 2 * size**3 / best_time(lambda: torch.matmul(left, right), 10, rounds=4)
    step_rate = training_step_flops(low, config.batch_size) / min(low_times)
    benchmark.extra_info.update(
        threads=threads,
        float32_step_ms=min(exact_times) * 1e3,
        bfloat16_step_ms=min(low_times) * 1e3,
        speedup=speedup,
        bfloat16_gemm_gflops=gemm_rate / 1e9,
        ratio_to_bfloat16_gemm=step_rate / gemm_rate,
    )
    print(
        f"\n(e) training step {config.members} x {config.batch_size}, {threads} threads: float32 "
        f"{min(exact_times) * 1e3:.2f} ms, bfloat16 {min(low_times) * 1e3:.2f} ms: {speedup:.2f}x; "
        f"{step_rate / 1e9:.0f} GFLOP/s, {step_rate / gemm_rate:.3f} of a bfloat16 GEMM ({gemm_rate / 1e9:.0f} GFLOP/s)"
    )
    assert speedup > 1.0
    benchmark.pedantic(
        training_step, args=(low, low_optimizer, inputs, targets), rounds=10, iterations=1, warmup_rounds=1
    )

"""Speed of the evaluator (pytest-benchmark; not run by default).

Run: ``python -m pytest tests/benchmarks/test_evaluation_speed.py -q --benchmark-only -s``. Threads:
``P3BENCH_BENCH_THREADS`` (default 2); device of (a): ``P3BENCH_BENCH_DEVICE`` (default cpu; ``cuda`` for the
``paper`` FQE preset's intended home). Every figure is printed and stored in the benchmark's ``extra_info``.

(a) one FQE step (Algorithm 3 lines 5-7) of 250 critics, MLP(256, 256) and MLP(64, 64), Hopper dimensions,
    batch 256 per critic, P3's MLP(32, 32) policies for ``pi(s')``, as the ratio of its analytically counted
    FLOP/s to a plain float32 GEMM (1024^3) measured in the same run, interleaved with it.
(b) real-environment evaluation: 20 policies x 2 episodes on Walker2d-v5, in this process and with 2 worker
    processes, and Gymnasium's ``AsyncVectorEnv`` (one process per environment) for comparison; env steps/s,
    extrapolated to a 250-policy x 10-episode evaluation with every episode at the 1000-step limit
    (2.5M real steps; target under 15 minutes on 2 cores).
(c) LSTD-Q on 8 policies against a same-run GEMM, extrapolated to a 250-policy pool.
(d) the model-based estimator as ``model-heldout`` runs it (issue 14's best-ranking estimator): a whole 250-policy
    pool of P3's MLP(32, 32) policies, 20 rollouts of 500 steps each (5,000 lanes, 2.5M lane-steps) in the two
    non-elite members of a paper-size ensemble with HalfCheetah's dimensions (no termination: every lane runs
    the full horizon, the worst case), timed whole (no extrapolation) against a GEMM of the same run.
    Target: <= 30 minutes on 2 cores.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
import torch

from p3bench.data.dataset import OfflineDataset
from p3bench.evaluation.fqe import FittedQEvaluation, critic_step_flops, fqe_config
from p3bench.evaluation.real_env import evaluate_in_real_env
from p3bench.p3.policy import BatchedPolicy, PolicyShape
from p3bench.pools import PoolActor
from tests.benchmarks.timing import best_time

OBSERVATION_DIM, ACTION_DIM = 11, 3  # Hopper
CRITICS = 250
GEMM_SIZE = 1024
FULL_EVALUATION_STEPS = 250 * 10 * 1000


DEVICE = torch.device(os.environ.get("P3BENCH_BENCH_DEVICE", "cpu"))


def synchronized(function: Callable[[], object]) -> Callable[[], None]:
    """``function`` followed by a device synchronization, so that a GPU's queued work is timed too."""

    def call() -> None:
        function()
        if DEVICE.type == "cuda":
            torch.cuda.synchronize()

    return call


def pool_actor(
    observation_dim: int, action_dim: int, count: int, scale: float = 1.0, device: torch.device = DEVICE
) -> PoolActor:
    shape = PolicyShape(observation_dim, action_dim, (32, 32))  # Table 4's policy
    generator = torch.Generator().manual_seed(0)
    parameters = torch.stack([shape.initial_parameters(generator) * scale for _ in range(count)])
    return PoolActor(
        BatchedPolicy(shape, torch.zeros(observation_dim), torch.ones(observation_dim)), parameters, device
    )


def synthetic_dataset(size: int = 100_000) -> OfflineDataset:
    rng = np.random.default_rng(0)
    observations = rng.standard_normal((size, OBSERVATION_DIM)).astype(np.float32)
    return OfflineDataset(
        observations=observations,
        actions=rng.uniform(-1, 1, (size, ACTION_DIM)).astype(np.float32),
        rewards=rng.standard_normal(size).astype(np.float32),
        next_observations=np.roll(observations, -1, axis=0),
        terminals=rng.random(size) < 0.01,
        timeouts=np.zeros(size, bool),
    )


def fqe_step_flops(hidden: tuple[int, ...], critics: int, batch: int, policy: PolicyShape) -> int:
    """FLOPs of one step's products: the critics' (:func:`critic_step_flops`) and the policy's forward on ``s'``."""
    policy_forward = sum(2 * fan_in * fan_out for fan_in, fan_out in policy.layer_sizes)
    return (
        critic_step_flops(OBSERVATION_DIM + ACTION_DIM, hidden, critics, batch)
        + critics * batch * policy_forward
    )


@pytest.mark.parametrize("hidden", [(256, 256), (64, 64)], ids=["256x256", "64x64"])
def test_fqe_step_against_gemm(benchmark, threads, hidden):
    actor = pool_actor(OBSERVATION_DIM, ACTION_DIM, CRITICS)
    config = fqe_config("paper", hidden_sizes=hidden)
    evaluation = FittedQEvaluation(synthetic_dataset(), actor, config, device=DEVICE)
    counter = iter(range(10**9))
    left, right = (torch.randn(GEMM_SIZE, GEMM_SIZE, device=DEVICE) for _ in range(2))
    product = torch.empty(GEMM_SIZE, GEMM_SIZE, device=DEVICE)
    gemm = synchronized(lambda: torch.matmul(left, right, out=product))
    step = synchronized(lambda: evaluation.step(next(counter)))
    repeats = 2 if hidden[0] >= 256 else 10
    gemm_times, step_times = [], []
    for _ in range(3):  # interleaved: both see the same load from other processes
        gemm_times.append(best_time(gemm, 10, rounds=2))
        step_times.append(best_time(step, repeats, rounds=2))
    gemm_rate = 2 * GEMM_SIZE**3 / min(gemm_times)
    flops = fqe_step_flops(hidden, CRITICS, config.batch_size, actor.policy.shape)
    step_rate = flops / min(step_times)
    ratio = step_rate / gemm_rate
    seconds = min(step_times)
    benchmark.extra_info.update(
        threads=threads,
        device=str(DEVICE),
        critics=CRITICS,
        hidden=list(hidden),
        step_seconds=seconds,
        per_critic_ms=seconds / CRITICS * 1e3,
        step_gflops=step_rate / 1e9,
        gemm_gflops=gemm_rate / 1e9,
        ratio_to_gemm=ratio,
        paper_preset_seconds=seconds * config.steps,
    )
    print(
        f"\n(a) FQE step on {DEVICE}, {CRITICS} critics {hidden}, batch {config.batch_size}, {threads} threads: "
        f"{seconds * 1e3:.0f} ms ({seconds / CRITICS * 1e3:.2f} ms per critic), {step_rate / 1e9:.1f} GFLOP/s "
        f"vs GEMM {gemm_rate / 1e9:.1f} GFLOP/s: ratio {ratio:.2f}; {config.steps} steps: "
        f"{seconds * config.steps / 60:.0f} min"
    )
    benchmark.pedantic(step, rounds=2, iterations=1, warmup_rounds=0)


@pytest.mark.parametrize("policies", [20, 100])
@pytest.mark.parametrize("workers", [1, 2])
def test_real_env_throughput(benchmark, workers, policies):
    actor = pool_actor(
        17, 6, policies, scale=0.3, device=torch.device("cpu")
    )  # small weights: gentle actions, longer episodes
    evaluation = evaluate_in_real_env("walker2d", actor, episodes=2, seed=0, workers=workers, progress=False)
    seconds, steps = evaluation.wall_seconds, evaluation.real_steps
    steady = steps / (seconds - evaluation.startup_seconds)
    rate = steps / seconds
    benchmark.extra_info.update(
        workers=workers,
        real_steps=steps,
        wall_seconds=seconds,
        startup_seconds=evaluation.startup_seconds,
        steps_per_second=rate,
        steady_steps_per_second=steady,
        full_evaluation_minutes=FULL_EVALUATION_STEPS / steady / 60,
        target_minutes=15,
    )
    print(
        f"\n(b) Walker2d, {policies} policies x 2 episodes, {workers} process(es): {steps:,} real steps in "
        f"{seconds:.1f} s (start-up {evaluation.startup_seconds:.1f} s) = {rate:,.0f} steps/s, {steady:,.0f} "
        f"after start-up; 250 x 10 x 1000 steps: {FULL_EVALUATION_STEPS / steady / 60:.1f} min (target 15)"
    )
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)


def test_async_vector_env_throughput(benchmark):
    """Gymnasium's AsyncVectorEnv, one process per environment, stepping all of them with one forward."""
    environments, steps = 8, 300
    actor = pool_actor(17, 6, environments, scale=0.3, device=torch.device("cpu"))
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make("Walker2d-v5") for _ in range(environments)])
    started = time.perf_counter()
    observations, _ = envs.reset(seed=list(range(environments)))
    index = torch.arange(environments)
    for _ in range(steps):
        with torch.no_grad():
            actions = actor.act(index, torch.as_tensor(observations, dtype=torch.float32)).numpy()
        observations, *_ = envs.step(actions)
    seconds = time.perf_counter() - started
    envs.close()
    rate = environments * steps / seconds
    benchmark.extra_info.update(
        environments=environments,
        steps_per_second=rate,
        full_evaluation_minutes=FULL_EVALUATION_STEPS / rate / 60,
    )
    print(
        f"\n(b') AsyncVectorEnv, {environments} processes x {steps} steps: {rate:,.0f} steps/s; "
        f"250 x 10 x 1000 steps: {FULL_EVALUATION_STEPS / rate / 60:.1f} min"
    )
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)


def test_lstdq_against_gemm_and_a_250_policy_pool(benchmark, threads):
    """(c) LSTD-Q (the default preset: 1,024 features, 200k transitions) on 8 of P3's MLP(32, 32) policies,
    as the ratio of its counted FLOP/s (:func:`~p3bench.evaluation.lstdq.lstdq_flops`) to a GEMM of the same
    run, and the wall time it implies for a 250-policy pool (issue 14's target: <= 30 minutes on 2 cores)."""
    from p3bench.evaluation.lstdq import LSTDQ_PRESETS, lstdq_flops, lstdq_values

    rows, policies = 200_000, 8
    generator = np.random.default_rng(0)
    observations = generator.standard_normal((rows, OBSERVATION_DIM)).astype(np.float32)
    terminals = np.zeros(rows, bool)
    terminals[999::1000] = True
    dataset = OfflineDataset(
        observations=observations,
        actions=generator.uniform(-1, 1, (rows, ACTION_DIM)).astype(np.float32),
        rewards=generator.standard_normal(rows).astype(np.float32),
        next_observations=np.roll(observations, -1, axis=0),
        terminals=terminals,
        timeouts=np.zeros(rows, bool),
        metadata={},
    )
    actor = pool_actor(OBSERVATION_DIM, ACTION_DIM, policies, device=torch.device("cpu"))
    config = LSTDQ_PRESETS["default"]
    left, right = torch.randn(GEMM_SIZE, GEMM_SIZE), torch.randn(GEMM_SIZE, GEMM_SIZE)
    product = torch.empty(GEMM_SIZE, GEMM_SIZE)
    gemm = best_time(lambda: torch.matmul(left, right, out=product), 10, rounds=3)
    run = benchmark.pedantic(
        lambda: lstdq_values(dataset, actor, config, progress=False), rounds=2, iterations=1
    )
    seconds = benchmark.stats.stats.min
    gemm_rate = 2 * GEMM_SIZE**3 / gemm
    rate = run.flops / seconds
    input_dim = OBSERVATION_DIM + ACTION_DIM
    pool_flops = lstdq_flops(rows, input_dim, config.features, 250)
    pool_minutes = pool_flops / rate / 60
    benchmark.extra_info.update(
        gemm_gflops=gemm_rate / 1e9,
        lstdq_gflops=rate / 1e9,
        ratio_to_gemm=rate / gemm_rate,
        pool_250_minutes=pool_minutes,
        threads=threads,
    )
    print(
        f"\nLSTD-Q {policies} policies: {seconds:.1f} s, {rate / 1e9:.1f} GFLOP/s vs GEMM {gemm_rate / 1e9:.1f}: "
        f"ratio {rate / gemm_rate:.2f}; a 250-policy pool: {pool_minutes:.1f} min at {threads} thread(s)"
    )
    assert np.isfinite(run.values).all()


def test_model_heldout_scores_a_250_policy_pool(benchmark, threads):
    """(d) ``model-heldout`` on a whole 250-policy pool (issue 14: <= 30 minutes on 2 cores), its counted FLOP/s
    (the ensemble's products, :meth:`~p3bench.dynamics.ensemble.ProbabilisticEnsemble.step_flops`, plus the
    policies' forward passes) against a GEMM of the same run."""
    from p3bench.dynamics.config import PRESETS
    from p3bench.dynamics.ensemble import ProbabilisticEnsemble
    from p3bench.envs.rollouts import policy_returns
    from p3bench.evaluation.model_based import MODEL_BASED_PRESETS

    observation_dim, action_dim, policies = 17, 6, 250  # HalfCheetah
    config = MODEL_BASED_PRESETS["heldout"]
    model = ProbabilisticEnsemble(
        observation_dim, action_dim, PRESETS["paper"], generator=torch.Generator().manual_seed(0)
    )
    with torch.no_grad():
        model.weights[-1].mul_(
            1e-3
        )  # small predicted changes: 500 steps stay finite, as a trained model's do
    heldout = model.with_elites(range(model.elites, model.members)).eval()
    actor = pool_actor(observation_dim, action_dim, policies, device=torch.device("cpu"))
    starts = np.random.default_rng(0).standard_normal((1000, observation_dim)).astype(np.float32) * 0.1
    left, right = torch.randn(GEMM_SIZE, GEMM_SIZE), torch.randn(GEMM_SIZE, GEMM_SIZE)
    product = torch.empty(GEMM_SIZE, GEMM_SIZE)
    gemm_before = best_time(lambda: torch.matmul(left, right, out=product), 10, rounds=3)
    outcome = benchmark.pedantic(
        lambda: policy_returns(
            heldout,
            "halfcheetah",
            actor,
            starts,
            config.rollouts,
            config.horizon,
            discount=config.gamma,
            lanes_per_batch=config.lanes_per_batch,
        ),
        rounds=1,
        iterations=1,
    )
    gemm_after = best_time(lambda: torch.matmul(left, right, out=product), 10, rounds=3)
    seconds = benchmark.stats.stats.min
    gemm_rate = 2 * GEMM_SIZE**3 / min(gemm_before, gemm_after)
    policy_forward = sum(2 * fan_in * fan_out for fan_in, fan_out in actor.policy.shape.layer_sizes)
    flops = heldout.step_flops(outcome.model_steps) + outcome.model_steps * policy_forward
    rate = flops / seconds
    benchmark.extra_info.update(
        threads=threads,
        lane_steps=outcome.model_steps,
        seconds=seconds,
        gemm_gflops=gemm_rate / 1e9,
        estimator_gflops=rate / 1e9,
        ratio_to_gemm=rate / gemm_rate,
    )
    print(
        f"\nmodel-heldout, {policies} policies x {config.rollouts} rollouts x {config.horizon} steps "
        f"({outcome.model_steps / 1e6:.1f}M lane-steps): {seconds / 60:.1f} min, {rate / 1e9:.1f} GFLOP/s vs GEMM "
        f"{gemm_rate / 1e9:.1f}: ratio {rate / gemm_rate:.2f}, at {threads} thread(s)"
    )
    assert outcome.model_steps == policies * config.rollouts * config.horizon  # every lane ran the horizon
    assert np.isfinite(outcome.returns).all()
    assert seconds < 30 * 60

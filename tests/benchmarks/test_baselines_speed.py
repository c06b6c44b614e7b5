"""Speed of the MOPO-style baseline (pytest-benchmark; not run by default).

Run: ``python -m pytest tests/benchmarks/test_baselines_speed.py -q --benchmark-only -s``. Threads:
``P3BENCH_BENCH_THREADS`` (default 2). Every figure is printed and stored in the benchmark's ``extra_info``.

SAC gradient steps per second of MOPO's training loop on Hopper dimensions, through a paper-size ensemble
(7 x 4 x 200, 5 elites, random weights) with the batching SB3 allows: ``rollout_envs`` model trajectories per
environment step (one tensor batch) and ``gradient_steps`` updates per step (the paper preset's 50 h = 250
model transitions per update for h = 5, here 1000 envs and 4 gradient steps), MLP(256, 256), batch 256, 5%
real rows. Two references measured in the same run, interleaved so that both see the same load:

- plain SB3 SAC on a ``DummyVecEnv`` of ``Hopper-v5`` (the same networks and batch, one env, one gradient
  step per env step): the ratio says what the model-based loop costs per update against SB3's own loop;
- the SAC update alone (``agent.train``, no data collection): the ceiling, the share of time spent learning.
"""

from __future__ import annotations

import time

import gymnasium
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv

from p3bench.baselines.common import TransitionTensors
from p3bench.baselines.config import MOPOConfig
from p3bench.baselines.mopo import model_vec_env, sac_settings
from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.config import PRESETS
from p3bench.dynamics.ensemble import ProbabilisticEnsemble

OBSERVATION_DIM, ACTION_DIM = 11, 3
CONFIG = MOPOConfig(rollout_envs=1000, gradient_steps=4, model_buffer_size=200_000)
MEASURED_UPDATES = 120


def _dataset(length: int = 20_000) -> OfflineDataset:
    rng = np.random.default_rng(0)
    observations = rng.normal(0.0, 0.1, (length, OBSERVATION_DIM)).astype(np.float32)
    observations[:, 0] += 1.25  # a healthy hopper height, so rollouts do not end at once
    return OfflineDataset(
        observations=observations,
        actions=rng.uniform(-1, 1, (length, ACTION_DIM)).astype(np.float32),
        rewards=rng.standard_normal(length).astype(np.float32),
        next_observations=observations.copy(),
        terminals=np.zeros(length, bool),
        timeouts=np.zeros(length, bool),
    )


def _mopo_agent() -> SAC:
    model = ProbabilisticEnsemble(
        OBSERVATION_DIM, ACTION_DIM, PRESETS["paper"], generator=torch.Generator().manual_seed(0)
    ).eval()
    dataset = _dataset()
    agent = SAC(
        "MlpPolicy",
        model_vec_env(model, "hopper", dataset, CONFIG, 1.0, "cpu"),
        **sac_settings(CONFIG, 0, "cpu"),
    )
    agent.replay_buffer.attach_real(TransitionTensors.from_dataset(dataset))
    return agent


def _plain_agent() -> SAC:
    env = DummyVecEnv([lambda: gymnasium.make("Hopper-v5")])
    return SAC(
        "MlpPolicy",
        env,
        learning_starts=256,
        batch_size=CONFIG.batch_size,
        policy_kwargs={"net_arch": list(CONFIG.hidden_sizes)},
        seed=0,
        device="cpu",
    )


def _updates_per_second(agent: SAC, steps_per_update: float) -> float:
    """Gradient steps per second of ``agent.learn`` over :data:`MEASURED_UPDATES` updates (after warm-up)."""
    before, started = agent._n_updates, time.perf_counter()
    agent.learn(int(MEASURED_UPDATES * steps_per_update), reset_num_timesteps=False)
    return (agent._n_updates - before) / (time.perf_counter() - started)


def _train_only_per_second(agent: SAC) -> float:
    started = time.perf_counter()
    agent.train(gradient_steps=MEASURED_UPDATES // 2, batch_size=CONFIG.batch_size)
    return (MEASURED_UPDATES // 2) / (time.perf_counter() - started)


def test_mopo_sac_gradient_steps_per_second(benchmark, threads):
    mopo, plain = _mopo_agent(), _plain_agent()
    mopo.learn(3 * CONFIG.rollout_envs)  # warm-up: fills the model buffer past learning_starts
    plain.learn(400)
    mopo_rates, plain_rates, train_rates = [], [], []
    for _ in range(3):  # interleaved: all three see the same load from other processes
        mopo_rates.append(_updates_per_second(mopo, CONFIG.rollout_envs / CONFIG.gradient_steps))
        plain_rates.append(_updates_per_second(plain, 1.0))
        train_rates.append(_train_only_per_second(mopo))
    mopo_rate, plain_rate, train_rate = max(mopo_rates), max(plain_rates), max(train_rates)
    ratio = mopo_rate / plain_rate
    benchmark.extra_info.update(
        threads=threads,
        rollout_envs=CONFIG.rollout_envs,
        gradient_steps=CONFIG.gradient_steps,
        mopo_updates_per_s=mopo_rate,
        plain_sb3_hopper_updates_per_s=plain_rate,
        sac_update_only_per_s=train_rate,
        ratio_to_plain_sb3=ratio,
        share_of_update_only=mopo_rate / train_rate,
        model_transitions_per_s=mopo_rate * CONFIG.rollout_envs / CONFIG.gradient_steps,
    )
    print(
        f"\nMOPO SAC, {CONFIG.rollout_envs} model envs x {CONFIG.gradient_steps} gradient steps per env step, "
        f"{threads} threads: {mopo_rate:.1f} updates/s ({mopo_rate * CONFIG.rollout_envs / CONFIG.gradient_steps:,.0f} "
        f"model transitions/s); plain SB3 SAC on Hopper-v5: {plain_rate:.1f} updates/s: ratio {ratio:.2f}; "
        f"SAC update alone {train_rate:.1f}/s (MOPO loop at {mopo_rate / train_rate:.0%} of it)"
    )
    assert ratio > 0.25  # the model-based loop must not be dominated by data collection
    benchmark.pedantic(
        mopo.train, kwargs={"gradient_steps": 4, "batch_size": CONFIG.batch_size}, rounds=5, iterations=1
    )

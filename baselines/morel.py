"""MOReL-style baseline (Kidambi et al. 2020): an SB3 agent in the pessimistic MDP, from a behaviour-cloned start.

- Disagreement ``d(s, a) = max_{i<j} ||mu_i(s, a) - mu_j(s, a)||`` over the elites (``StepResult.disagreement``
  of :meth:`~p3bench.dynamics.ensemble.ProbabilisticEnsemble.step`, the statistic the model env halts on).
- Threshold ``= max_{(s, a) in D} d(s, a) / pessimism``, the maximum computed over the whole dataset in
  batches of ``disagreement_batch`` rows (:func:`dataset_max_disagreement`); rows whose prediction is invalid
  are left out of the maximum.
- The pessimistic MDP: :class:`~envs.model_env.ModelVectorEnv` from the dataset's initial states with
  ``HaltingRule(threshold, halt_penalty)``: a step whose disagreement exceeds the threshold ends the episode
  (terminated: no bootstrap) with reward ``-halt_penalty``; other steps get ``r_hat``.
- The learner: SB3 PPO (on-policy, closest in SB3 to MOReL's NPG), whose actor mean is first fitted to the
  dataset's actions (behaviour cloning, MSE); PPO then continues from it.
- A sweep over pessimism {1, 3, 5} makes one pool.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from p3bench.baselines.common import SB3Member, TransitionTensors, train_sb3_sweep
from p3bench.baselines.config import MOReLConfig
from p3bench.data.dataset import OfflineDataset
from p3bench.data.policies import BehaviorPolicy
from p3bench.envs.model_env import HaltingRule, ModelVectorEnv
from p3bench.envs.sb3 import SB3VecEnvAdapter
from p3bench.envs.wrappers import WeightedSumReward
from p3bench.errors import P3BenchError


@torch.no_grad()
def dataset_max_disagreement(
    model: Any,
    observations: torch.Tensor,
    actions: torch.Tensor,
    batch_size: int = 8192,
) -> float:
    """``max d(s, a)`` over the dataset's ``(s, a)``, through the model's elites, ``batch_size`` rows at a time.

    The disagreement does not depend on the sampled elite or noise (it compares the elites' means), so each
    batch is one :meth:`step` with elite 0 and zero noise.

    :raises P3BenchError: when no row has a valid prediction.
    """
    device = observations.device
    largest = -math.inf
    for start in range(0, observations.shape[0], int(batch_size)):
        rows = slice(start, start + int(batch_size))
        batch_observations, batch_actions = observations[rows], actions[rows]
        count = batch_observations.shape[0]
        outcome = model.step(
            batch_observations,
            batch_actions,
            torch.zeros(count, dtype=torch.long, device=device),
            torch.zeros(count, int(model.observation_dim) + 1, device=device),
        )
        valid = outcome.disagreement[~outcome.invalid]
        if valid.numel():
            largest = max(largest, float(valid.max()))
    if not math.isfinite(largest):
        raise P3BenchError(
            "The model's predictions are invalid on every dataset transition: no MOReL threshold exists.",
            "retrain the dynamics model (p3bench model train) and check its holdout error.",
        )
    return largest


def halting_threshold(max_disagreement: float, pessimism: float) -> float:
    """MOReL's threshold: the dataset's maximum disagreement divided by the pessimism coefficient."""
    if not (math.isfinite(pessimism) and pessimism > 0):
        raise P3BenchError(
            f"The pessimism coefficient must be > 0, got {pessimism}.", "pass --pessimism > 0."
        )
    return float(max_disagreement) / float(pessimism)


def pessimistic_vec_env(
    model: Any,
    env: str,
    start_observations: np.ndarray,
    config: MOReLConfig,
    threshold: float,
    device: str | torch.device,
) -> SB3VecEnvAdapter:
    """The pessimistic MDP as an SB3 ``VecEnv``: ``envs`` lanes, halting above ``threshold`` with the penalty."""
    vector = ModelVectorEnv(
        model,
        env,
        start_observations,
        num_envs=config.envs,
        horizon=config.horizon,
        kappa=config.kappa,
        halting=HaltingRule(threshold, config.halt_penalty),
        device=device,
    )
    return SB3VecEnvAdapter(WeightedSumReward(vector, weights=(1.0, 0.0), uncertainty_penalty=0.0))


def behavior_clone_ppo_actor(
    agent: Any, real: TransitionTensors, steps: int, batch_size: int, seed: int, learning_rate: float = 1e-3
) -> float:
    """Fit the PPO actor's mean to the dataset's actions (MSE, Adam); return the last minibatch loss.

    Only the actor's layers (``mlp_extractor.policy_net`` and ``action_net``) move; the deterministic action is
    the mean clipped into [-1, 1], and the dataset's actions lie there.
    """
    policy = agent.policy
    parameters = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    optimizer = torch.optim.Adam(parameters, lr=learning_rate)
    generator = torch.Generator().manual_seed(int(seed))
    loss_value = float("nan")
    policy.set_training_mode(True)
    for _ in range(int(steps)):
        index = torch.randint(len(real), (batch_size,), generator=generator).to(real.observations.device)
        features = policy.extract_features(real.observations[index], policy.pi_features_extractor)
        mean = policy.action_net(policy.mlp_extractor.forward_actor(features))
        loss = torch.mean((mean - real.actions[index]) ** 2)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        loss_value = float(loss.detach())
    policy.set_training_mode(False)
    return loss_value


def train_morel(
    dataset: OfflineDataset,
    env: str,
    model: Any,
    config: MOReLConfig,
    seed: int,
    device: str | torch.device,
    checkpoint_path: Path,
    resume: bool = False,
) -> tuple[list[BehaviorPolicy], list[dict[str, Any]], float, dict[str, Any]]:
    """Train one BC-initialized PPO agent per pessimism coefficient of ``config.sweep_values``.

    :param checkpoint_path: the sweep's checkpoint (``checkpoint.pt``); agent files go beside it.
    :return: the actors, per-member accounting (``pessimism``, ``threshold``, updates, model steps, wall
        seconds, ``stopped_by``, ``behavior_cloning_loss``), the run's wall seconds and the dataset's maximum
        disagreement.
    """
    from stable_baselines3 import PPO

    real = TransitionTensors.from_dataset(dataset, device)
    max_disagreement = dataset_max_disagreement(
        model, real.observations, real.actions, config.disagreement_batch
    )
    starts = dataset.initial_observations
    cloning_losses: dict[float, float] = {}

    def make_env(pessimism: float) -> SB3VecEnvAdapter:
        return pessimistic_vec_env(
            model, env, starts, config, halting_threshold(max_disagreement, pessimism), device
        )

    def build(pessimism: float) -> PPO:
        agent = PPO(
            "MlpPolicy",
            make_env(pessimism),
            learning_rate=config.learning_rate,
            n_steps=config.steps_per_env,
            batch_size=config.batch_size,
            n_epochs=config.epochs,
            gamma=config.gamma,
            policy_kwargs={
                "net_arch": {"pi": list(config.hidden_sizes), "vf": list(config.hidden_sizes)},
                "log_std_init": config.initial_log_std,
            },
            seed=seed,
            device=device,
            verbose=0,
        )
        cloning_losses[pessimism] = behavior_clone_ppo_actor(
            agent, real, config.behavior_cloning_steps, config.behavior_cloning_batch_size, seed
        )
        return agent

    def restore(pessimism: float, agent_file: Path, replay_file: Path | None) -> PPO:
        agent = PPO.load(agent_file, env=make_env(pessimism), device=device)
        agent._last_obs = None  # the model env starts afresh: SB3 resets it on the next learn
        return agent

    def iterations(agent: PPO) -> int:
        return int(agent._n_updates // agent.n_epochs)

    def steps_for(agent: PPO, updates: int) -> int:
        return (max(updates - iterations(agent), 0) + 1) * config.envs * config.steps_per_env

    member = SB3Member(
        build=build, restore=restore, updates_done=iterations, steps_for=steps_for, saves_replay=False
    )
    policies, members, clock = train_sb3_sweep(
        "MOReL",
        "pessimism",
        config.sweep_values,
        member,
        config.updates,
        config.checkpoint_every,
        config.budget_minutes,
        checkpoint_path,
        resume,
    )
    for item in members:
        item["threshold"] = halting_threshold(max_disagreement, item["pessimism"])
        if item["pessimism"] in cloning_losses:
            item["behavior_cloning_loss"] = cloning_losses[item["pessimism"]]
    return policies, members, clock.elapsed, {"max_disagreement": max_disagreement}

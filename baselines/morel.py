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
  dataset's actions (behaviour cloning, MSE); then (``value_warmup_steps > 0``, default) its value function is
  fitted to the cloned policy's discounted returns in the pessimistic MDP (:func:`warm_up_value_function`), so
  that PPO's first advantages come from a critic of the cloned start rather than a cold one, whose errors
  would wash the cloned start out; PPO then continues from both.
- A sweep over pessimism {1, 3, 5} makes one pool.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from p3bench.baselines.common import (
    SB3Member,
    SweepBudget,
    TrainedMembers,
    TransitionTensors,
    train_sb3_sweep,
)
from p3bench.baselines.config import MOReLConfig
from p3bench.data.dataset import OfflineDataset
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
        clip_observations=config.clip_observations,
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

    def mean_action(observations: torch.Tensor) -> torch.Tensor:
        features = policy.extract_features(observations, policy.pi_features_extractor)
        return policy.action_net(policy.mlp_extractor.forward_actor(features))

    parameters = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    return _fit_mse(
        policy,
        parameters,
        mean_action,
        real.observations,
        real.actions,
        steps,
        batch_size,
        seed,
        learning_rate,
    )


def _fit_mse(
    policy: Any,
    parameters: list[torch.nn.Parameter],
    predict: Any,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    steps: int,
    batch_size: int,
    seed: int,
    learning_rate: float,
) -> float:
    """``steps`` Adam steps of MSE between ``predict(inputs)`` and ``targets`` on seeded minibatches, moving only
    ``parameters``; return the last minibatch loss (NaN for no steps)."""
    optimizer = torch.optim.Adam(parameters, lr=learning_rate)
    generator = torch.Generator().manual_seed(int(seed))
    loss_value = float("nan")
    policy.set_training_mode(True)
    for _ in range(int(steps)):
        index = torch.randint(len(inputs), (batch_size,), generator=generator).to(inputs.device)
        loss = torch.mean((predict(inputs[index]) - targets[index]) ** 2)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        loss_value = float(loss.detach())
    policy.set_training_mode(False)
    return loss_value


def discounted_returns(rewards: np.ndarray, dones: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Returns-to-go ``G_t = r_t + gamma (1 - done_t) G_{t+1}`` of ``(steps, lanes)`` rollouts, and which are
    complete: those of an episode that ended (terminated, halted or truncated) inside the window.

    An episode's return ends at its end, a truncation included (the return of MOReL's finite-horizon MDP).
    """
    returns = np.zeros(rewards.shape, np.float64)
    complete = np.zeros(rewards.shape, bool)
    following = np.zeros(rewards.shape[1], np.float64)
    ended = np.zeros(rewards.shape[1], bool)
    for step in range(rewards.shape[0] - 1, -1, -1):
        following = rewards[step] + gamma * np.where(dones[step], 0.0, following)
        ended |= dones[step]
        returns[step], complete[step] = following, ended
    return returns, complete


def warm_up_value_function(
    agent: Any,
    env: SB3VecEnvAdapter,
    rollout_steps: int,
    steps: int,
    batch_size: int,
    seed: int,
    learning_rate: float = 1e-3,
) -> tuple[float, int]:
    """Fit the PPO critic to the discounted returns of the agent's current (behaviour-cloned) policy in ``env``.

    The policy acts as PPO will sample it (stochastic, ``log_std_init``) for ``rollout_steps`` steps of every
    lane; each visited state of a complete episode (:func:`discounted_returns`, the agent's gamma) is a
    regression target; ``steps`` Adam steps of MSE on minibatches move only the critic's layers
    (``mlp_extractor.value_net`` and ``value_net``).

    :return: the last minibatch loss and the model steps spent.
    """
    policy = agent.policy
    env.seed(int(seed))
    observations = env.reset()
    visited, rewards, dones = [], [], []
    with torch.no_grad():
        for _ in range(int(rollout_steps)):
            actions, _ = agent.predict(observations, deterministic=False)
            visited.append(observations)
            observations, reward, done, _ = env.step(actions)
            rewards.append(reward)
            dones.append(done)
    returns, complete = discounted_returns(np.asarray(rewards), np.asarray(dones), float(agent.gamma))
    if not complete.any():
        raise P3BenchError(
            f"No episode of the cloned policy ended within {rollout_steps} model steps: no value targets.",
            "use a rollout window of at least the pessimistic MDP's horizon.",
        )
    device = policy.device
    states = torch.as_tensor(np.asarray(visited)[complete], dtype=torch.float32, device=device)
    targets = torch.as_tensor(returns[complete], dtype=torch.float32, device=device)
    parameters = [*policy.mlp_extractor.value_net.parameters(), *policy.value_net.parameters()]
    loss_value = _fit_mse(
        policy,
        parameters,
        lambda observations: policy.predict_values(observations)[:, 0],
        states,
        targets,
        steps,
        batch_size,
        seed,
        learning_rate,
    )
    return loss_value, int(rollout_steps) * env.num_envs


def train_morel(
    dataset: OfflineDataset,
    env: str,
    model: Any,
    config: MOReLConfig,
    seed: int,
    device: str | torch.device,
    checkpoint_path: Path,
    resume: bool = False,
) -> TrainedMembers:
    """Train one BC-initialized PPO agent per pessimism coefficient of ``config.sweep_values``.

    :param checkpoint_path: the sweep's checkpoint (``checkpoint.pt``); agent files go beside it.
    :return: the actors, per-member accounting (``pessimism``, ``threshold``, updates, model steps (the value
        warm-up's included), wall seconds, ``stopped_by``, ``behavior_cloning_loss``, ``value_warmup_loss``,
        ``value_warmup_model_steps``), the run's wall seconds, the members' learning-curve snapshots and (in
        ``extra``) the dataset's maximum disagreement.
    """
    from stable_baselines3 import PPO

    real = TransitionTensors.from_dataset(dataset, device)
    max_disagreement = dataset_max_disagreement(
        model, real.observations, real.actions, config.disagreement_batch
    )
    starts = dataset.initial_observations
    cloning_losses: dict[float, float] = {}
    warmups: dict[float, tuple[float, int]] = {}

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
        if config.value_warmup_steps:
            warmups[pessimism] = warm_up_value_function(
                agent,
                make_env(pessimism),
                config.horizon,
                config.value_warmup_steps,
                config.batch_size,
                seed,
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

    def start_details(pessimism: float) -> dict[str, Any]:
        details: dict[str, Any] = {"behavior_cloning_loss": cloning_losses[pessimism]}
        if pessimism in warmups:
            details["value_warmup_loss"], details["value_warmup_model_steps"] = warmups[pessimism]
        return details

    member = SB3Member(
        build=build,
        restore=restore,
        updates_done=iterations,
        steps_for=steps_for,
        saves_replay=False,
        start_details=start_details,
    )
    trained = train_sb3_sweep(
        "MOReL",
        "pessimism",
        config.sweep_values,
        member,
        SweepBudget.of(config),
        config.checkpoint_every,
        checkpoint_path,
        resume,
    )
    for item in trained.members:  # the start's details come from the checkpoint, so a resumed member has them
        item["threshold"] = halting_threshold(max_disagreement, item["pessimism"])
        if "value_warmup_model_steps" in item:  # the warm-up's model steps count in the member's budget
            item["model_steps"] += item["value_warmup_model_steps"]
    trained.extra["max_disagreement"] = max_disagreement
    return trained

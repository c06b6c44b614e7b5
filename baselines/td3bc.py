"""TD3+BC (Fujimoto & Gu 2021, "A Minimalist Approach to Offline Reinforcement Learning"), CleanRL-style.

One file, one loop, model-free on the dataset. Per update ``t`` (a minibatch of ``batch_size`` transitions):

1. critic: ``y = r + gamma (1 - terminal) min_k Q'_k(s', clip(pi'(s') + clip(N(0, 0.2), -0.5, 0.5), -1, 1))``,
   loss ``sum_k mean (Q_k(s, a) - y)^2``; both critics are one batched module (:class:`TwinCritic`);
2. every ``policy_delay`` (2) updates, the actor maximizes ``lambda Q_1(s, pi(s)) - (pi(s) - a)^2`` with
   ``lambda = alpha / mean |Q_1(s, pi(s))|`` (alpha 2.5, lambda not differentiated), then the targets move
   by Polyak averaging (tau 0.005).

States are standardized with the dataset's mean and std (+1e-3), for actor and critics alike; the actor is a
:class:`~p3bench.data.policies.BehaviorPolicy` (``tanh_gaussian``, MLP(256, 256)) whose deterministic action
``tanh(mu(s))`` is the TD3 actor, so the pool stores it as it is. Adam 3e-4 for both; 1M updates published.

Randomness (minibatch indices, smoothing noise) comes from one CPU generator saved in the checkpoint, so a
resumed run ends exactly where an uninterrupted one does. A sweep over alpha (:func:`train_td3bc_sweep`, issue 16:
{1, 2.5, 5}) trains one policy per value.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tqdm import tqdm

from p3bench.baselines.common import (
    STOPPED_BY_UPDATES,
    STOPPED_BY_WALL_CLOCK,
    BudgetClock,
    TrainedMembers,
    TransitionTensors,
    TwinCritic,
    deterministic_policy,
    keep_snapshots,
    load_checkpoint,
    save_checkpoint,
    soft_update,
    state_statistics,
)
from p3bench.baselines.config import TD3BCConfig
from p3bench.data.policies import BehaviorPolicy
from p3bench.snapshots import budget_progress


def train_td3bc(
    data: TransitionTensors,
    config: TD3BCConfig,
    seed: int,
    device: str | torch.device = "cpu",
    checkpoint_path: Path | None = None,
    resume: bool = False,
    on_update: Callable[[int], None] | None = None,
) -> tuple[BehaviorPolicy, dict[str, Any]]:
    """Run (or continue) TD3+BC on ``data``; return the actor and its accounting.

    :param on_update: called with the update count after every update (and after any checkpoint of it).
    :return: ``(policy, {"updates", "wall_seconds", "stopped_by", "snapshots", "critic_loss", "actor_loss"})``,
        ``snapshots`` the learning-curve snapshots (:func:`~baselines.common.keep_snapshots`).
    """
    device = torch.device(device)
    observation_dim, action_dim = data.observations.shape[1], data.actions.shape[1]
    mean, std = state_statistics(data.observations, config.state_normalization)
    init_generator = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(
        devices=[]
    ):  # nn.Linear's initialization, seeded without touching global state
        torch.manual_seed(seed)
        actor = deterministic_policy(observation_dim, action_dim, config.hidden_sizes, mean, std).to(device)
    critic = TwinCritic(observation_dim, action_dim, config.hidden_sizes, generator=init_generator).to(device)
    actor_target, critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=config.learning_rate)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=config.learning_rate)
    generator = torch.Generator().manual_seed(seed + 1)
    update, losses = 0, {"critic_loss": float("nan"), "actor_loss": float("nan")}
    state = load_checkpoint(checkpoint_path) if resume and checkpoint_path is not None else None
    spent, spent_cpu = 0.0, 0.0
    if state is not None:
        for module, key in (
            (actor, "actor"),
            (critic, "critic"),
            (actor_target, "actor_target"),
            (critic_target, "critic_target"),
            (actor_optimizer, "actor_optimizer"),
            (critic_optimizer, "critic_optimizer"),
        ):
            module.load_state_dict(state[key])
        generator.set_state(state["generator"])
        update, losses, spent = state["update"], state["losses"], state["wall_seconds"]
        spent_cpu = state.get("cpu_seconds")  # None: a checkpoint from before CPU seconds were kept
    snapshots: list[dict[str, Any]] = list(state.get("snapshots", [])) if state is not None else []
    clock = BudgetClock(config.budget_minutes, spent, spent_cpu_seconds=spent_cpu)

    def checkpoint() -> None:
        if checkpoint_path is None:
            return
        save_checkpoint(
            checkpoint_path,
            {
                "actor": actor.state_dict(),
                "critic": critic.state_dict(),
                "actor_target": actor_target.state_dict(),
                "critic_target": critic_target.state_dict(),
                "actor_optimizer": actor_optimizer.state_dict(),
                "critic_optimizer": critic_optimizer.state_dict(),
                "generator": generator.get_state(),
                "update": update,
                "losses": losses,
                "wall_seconds": clock.elapsed,
                "cpu_seconds": clock.cpu_elapsed,
                "snapshots": snapshots,
            },
        )

    def normalized(observations: torch.Tensor) -> torch.Tensor:
        return (observations - mean) / std

    stopped_by = STOPPED_BY_UPDATES
    with tqdm(total=config.updates, initial=update, desc="TD3+BC", unit="update", mininterval=1.0) as bar:
        while update < config.updates:
            if clock.exhausted():
                stopped_by = STOPPED_BY_WALL_CLOCK
                break
            index = torch.randint(len(data), (config.batch_size,), generator=generator).to(device)
            observations, actions, rewards, next_observations, not_done = data.minibatch(index)
            noise = torch.randn(config.batch_size, action_dim, generator=generator).to(device)
            with torch.no_grad():
                smoothing = (noise * config.target_noise).clamp(-config.noise_clip, config.noise_clip)
                next_actions = (actor_target.deterministic_action(next_observations) + smoothing).clamp(-1, 1)
                target_q = critic_target(normalized(next_observations), next_actions).min(0).values
                target = rewards + not_done * config.gamma * target_q
            q_values = critic(normalized(observations), actions)
            critic_loss = (q_values - target).pow(2).mean(1).sum()
            critic_optimizer.zero_grad()
            critic_loss.backward()
            critic_optimizer.step()
            losses["critic_loss"] = float(critic_loss.detach())
            if (update + 1) % config.policy_delay == 0:
                policy_actions = actor.deterministic_action(observations)
                q_policy = critic(normalized(observations), policy_actions)[0]
                weight = config.alpha / q_policy.abs().mean().detach()
                actor_loss = -weight * q_policy.mean() + F.mse_loss(policy_actions, actions)
                actor_optimizer.zero_grad()
                actor_loss.backward()
                actor_optimizer.step()
                soft_update(critic_target, critic, config.tau)
                soft_update(actor_target, actor, config.tau)
                losses["actor_loss"] = float(actor_loss.detach())
            update += 1
            progress = budget_progress(update, config.updates, clock.elapsed, clock.budget_seconds)
            keep_snapshots(
                snapshots, config.snapshot_fractions, progress, update, clock.elapsed, lambda: actor
            )
            if update % config.checkpoint_every == 0 or update == config.updates:
                checkpoint()
            bar.update(1)
            if update % 200 == 0:
                bar.set_postfix(critic=f"{losses['critic_loss']:.3g}", actor=f"{losses['actor_loss']:.3g}")
            if on_update is not None:
                on_update(update)
    keep_snapshots(snapshots, config.snapshot_fractions, math.inf, update, clock.elapsed, lambda: actor)
    checkpoint()
    actor.eval()
    return actor, {
        "updates": update,
        "wall_seconds": clock.elapsed,
        "cpu_seconds": clock.cpu_elapsed,
        "stopped_by": stopped_by,
        "snapshots": snapshots,
        **losses,
    }


def train_td3bc_sweep(
    data: TransitionTensors,
    config: TD3BCConfig,
    seed: int,
    device: str | torch.device,
    checkpoint_path: Path,
    resume: bool = False,
) -> TrainedMembers:
    """One TD3+BC policy per alpha of ``config.sweep_values``, one after another, each with the same seed and its
    own budget (a sweep's wall-clock budget is per candidate, :class:`~baselines.config.TD3BCConfig`).

    Unswept, the run's checkpoint is ``checkpoint_path`` itself (as before sweeps existed, so such runs still
    resume). Swept, member ``i`` keeps ``member{i}-checkpoint.pt`` beside it and ``checkpoint_path`` lists those
    files, so that a run with a checkpoint is resumed; a finished member's checkpoint holds its final state, and
    resuming it costs one load.
    """
    values = config.sweep_values
    paths = [checkpoint_path]
    if config.sweep is not None:
        paths = [checkpoint_path.with_name(f"member{index}-checkpoint.pt") for index in range(len(values))]
        save_checkpoint(checkpoint_path, {"members": [path.name for path in paths]})
    policies, members, snapshots = [], [], []
    for value, path in zip(values, paths, strict=True):
        member_config = dataclasses.replace(config, alpha=value, sweep=None)
        policy, accounting = train_td3bc(data, member_config, seed, device, path, resume)
        snapshots.append(accounting.pop("snapshots"))
        policies.append(policy)
        members.append(
            {"alpha": value, **accounting, "budget_minutes": config.budget_minutes, "model_steps": 0}
        )
    return TrainedMembers(
        policies, members, float(sum(member["wall_seconds"] for member in members)), snapshots
    )

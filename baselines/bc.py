"""Behaviour cloning, CleanRL-style: MSE between the policy's deterministic action and the dataset's action.

The policy is a :class:`~p3bench.data.policies.BehaviorPolicy` (``tanh_gaussian``, MLP(256, 256), ReLU) with
the dataset's state mean and std (+1e-3) as its normalizer; its deterministic action ``tanh(mu(s))`` (clipped
into [-1, 1]) is trained directly: ``loss = mean ||pi(s) - a||^2`` over minibatches of 256, Adam 3e-4, 1M
updates published (CORL's BC, TD3+BC's actor). Randomness comes from one CPU generator saved in the checkpoint,
so a resumed run ends exactly where an uninterrupted one does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from p3bench.baselines.common import (
    STOPPED_BY_UPDATES,
    STOPPED_BY_WALL_CLOCK,
    BudgetClock,
    TransitionTensors,
    deterministic_policy,
    keep_snapshots,
    load_checkpoint,
    save_checkpoint,
    state_statistics,
)
from p3bench.baselines.config import BCConfig
from p3bench.data.policies import BehaviorPolicy
from p3bench.snapshots import budget_progress


def train_bc(
    data: TransitionTensors,
    config: BCConfig,
    seed: int,
    device: str | torch.device = "cpu",
    checkpoint_path: Path | None = None,
    resume: bool = False,
    on_update: Callable[[int], None] | None = None,
) -> tuple[BehaviorPolicy, dict[str, Any]]:
    """Run (or continue) behaviour cloning on ``data``; return the policy and its accounting.

    :param on_update: called with the update count after every update (and after any checkpoint of it).
    :return: ``(policy, {"updates", "wall_seconds", "stopped_by", "snapshots", "loss"})``, ``snapshots`` the
        learning-curve snapshots (:func:`~baselines.common.keep_snapshots`).
    """
    device = torch.device(device)
    observation_dim, action_dim = data.observations.shape[1], data.actions.shape[1]
    mean, std = state_statistics(data.observations, config.state_normalization)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = deterministic_policy(observation_dim, action_dim, config.hidden_sizes, mean, std).to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.learning_rate)
    generator = torch.Generator().manual_seed(seed + 1)
    update, loss_value, spent = 0, float("nan"), 0.0
    spent_cpu: float | None = 0.0
    state = load_checkpoint(checkpoint_path) if resume and checkpoint_path is not None else None
    if state is not None:
        policy.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        update, loss_value, spent = state["update"], state["loss"], state["wall_seconds"]
        spent_cpu = state.get("cpu_seconds")  # None: a checkpoint from before CPU seconds were kept
    snapshots: list[dict[str, Any]] = list(state.get("snapshots", [])) if state is not None else []
    clock = BudgetClock(config.budget_minutes, spent, spent_cpu_seconds=spent_cpu)

    def checkpoint() -> None:
        if checkpoint_path is not None:
            save_checkpoint(
                checkpoint_path,
                {
                    "policy": policy.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "generator": generator.get_state(),
                    "update": update,
                    "loss": loss_value,
                    "wall_seconds": clock.elapsed,
                    "cpu_seconds": clock.cpu_elapsed,
                    "snapshots": snapshots,
                },
            )

    stopped_by = STOPPED_BY_UPDATES
    with tqdm(total=config.updates, initial=update, desc="BC", unit="update", mininterval=1.0) as bar:
        while update < config.updates:
            if clock.exhausted():
                stopped_by = STOPPED_BY_WALL_CLOCK
                break
            index = torch.randint(len(data), (config.batch_size,), generator=generator).to(device)
            loss = (policy.deterministic_action(data.observations[index]) - data.actions[index]).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            loss_value = float(loss.detach())
            update += 1
            progress = budget_progress(update, config.updates, clock.elapsed, clock.budget_seconds)
            keep_snapshots(
                snapshots, config.snapshot_fractions, progress, update, clock.elapsed, lambda: policy
            )
            if update % config.checkpoint_every == 0 or update == config.updates:
                checkpoint()
            bar.update(1)
            if update % 200 == 0:
                bar.set_postfix(loss=f"{loss_value:.4g}")
            if on_update is not None:
                on_update(update)
    keep_snapshots(snapshots, config.snapshot_fractions, math.inf, update, clock.elapsed, lambda: policy)
    checkpoint()
    policy.eval()
    return policy, {
        "updates": update,
        "wall_seconds": clock.elapsed,
        "cpu_seconds": clock.cpu_elapsed,
        "stopped_by": stopped_by,
        "snapshots": snapshots,
        "loss": loss_value,
    }

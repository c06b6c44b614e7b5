"""Baselines of the benchmark: MOPO- and MOReL-style (SB3 agents in the learned model), TD3+BC and BC
(model-free, on the dataset). P3's scalarization ablation is P3's own code (``--algo scalarized``).

Each learner returns a pool of :class:`~p3bench.data.policies.BehaviorPolicy` networks (one per sweep value)
that :func:`p3bench.pools.save_module_pool` stores and :func:`p3bench.pools.load_pool_actor` reads back, so the
evaluator scores it like P3's. Every entry carries its sweep value and, where a model exists, its model
objectives ``[J^r, J^u]`` (Eq. 4), so baselines sit on P3's axes. :func:`train_baseline` is the one entry point
(``p3bench run --algo mopo|morel|td3bc|bc`` goes through :func:`p3bench.experiment.run_learner`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from p3bench.baselines.common import BaselineResult, TransitionTensors, model_objectives
from p3bench.baselines.config import (
    BaselineConfig,
    BCConfig,
    MOPOConfig,
    MOReLConfig,
    TD3BCConfig,
    baseline_config,
)
from p3bench.data.dataset import OfflineDataset

#: The learners of this package (``scalarized`` is P3's, run by :mod:`p3bench.p3`).
BASELINES = ("mopo", "morel", "td3bc", "bc")
#: Baselines that need the dynamics model to learn (the others use it, when cached, only for objectives).
MODEL_BASED = ("mopo", "morel")

__all__ = ["BASELINES", "MODEL_BASED", "BaselineResult", "baseline_config", "train_baseline"]


def train_baseline(
    algorithm: str,
    dataset: OfflineDataset,
    env: str,
    model: Any,
    config: BaselineConfig,
    seed: int,
    device: str | torch.device,
    checkpoint_path: Path,
    resume: bool = False,
) -> BaselineResult:
    """Train a baseline (or continue it from ``checkpoint_path``) and return its pool with metadata.

    :param model: the dynamics ensemble; required for ``mopo`` and ``morel``; for ``td3bc`` and ``bc`` it may be
        ``None`` (the entries then carry no model objectives).
    """
    if algorithm in MODEL_BASED and model is None:
        raise ValueError(f"{algorithm} needs a dynamics model")
    extra: dict[str, Any] = {}
    if algorithm == "mopo":
        from p3bench.baselines.mopo import train_mopo

        assert isinstance(config, MOPOConfig)
        policies, members, wall = train_mopo(
            dataset, env, model, config, seed, device, checkpoint_path, resume
        )
    elif algorithm == "morel":
        from p3bench.baselines.morel import train_morel

        assert isinstance(config, MOReLConfig)
        policies, members, wall, extra = train_morel(
            dataset, env, model, config, seed, device, checkpoint_path, resume
        )
    elif algorithm in ("td3bc", "bc"):
        data = TransitionTensors.from_dataset(dataset, device)
        if algorithm == "td3bc":
            from p3bench.baselines.td3bc import train_td3bc

            assert isinstance(config, TD3BCConfig)
            policy, accounting = train_td3bc(data, config, seed, device, checkpoint_path, resume)
            sweep_value: dict[str, Any] = {"alpha": config.alpha}
        else:
            from p3bench.baselines.bc import train_bc

            assert isinstance(config, BCConfig)
            policy, accounting = train_bc(data, config, seed, device, checkpoint_path, resume)
            sweep_value = {}
        policies = [policy]
        members = [{**sweep_value, **accounting, "model_steps": 0}]
        wall = accounting["wall_seconds"]
    else:
        raise ValueError(f"unknown baseline {algorithm!r}")
    entries: list[dict[str, Any]] = []
    for index, member in enumerate(members):
        entry = {"policy": index, "algorithm": algorithm, "update": member["updates"], **member}
        entries.append(entry)
    if model is not None:
        objectives = model_objectives(
            model,
            env,
            policies,
            dataset.initial_observations,
            config.objective_episodes,
            config.objective_horizon,
            config.kappa,
            seed,
            device,
        )
        for entry, values in zip(entries, objectives, strict=True):
            entry["objectives"] = values
    return BaselineResult(policies, entries, members, wall, extra)

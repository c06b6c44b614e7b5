"""Baselines of the benchmark: MOPO- and MOReL-style (SB3 agents in the learned model), TD3+BC and BC
(model-free, on the dataset). P3's scalarization ablation is P3's own code (``--algo scalarized``).

Each learner returns a pool of :class:`~p3bench.data.policies.BehaviorPolicy` networks (one per sweep value)
that :func:`p3bench.pools.save_module_pool` stores and :func:`p3bench.pools.load_pool_actor` reads back, so the
evaluator scores it like P3's. Every entry carries its sweep value (under its short key, ``lambda``, and as
``config``: the config field and its value) and, where a model exists, its model objectives ``[J^r, J^u]``
(Eq. 4), so baselines sit on P3's axes. The result also holds every candidate's learning-curve snapshots
(:mod:`p3bench.snapshots`). :func:`train_baseline` is the one entry point
(``p3bench run --algo mopo|morel|td3bc|bc`` goes through :func:`p3bench.experiment.run_learner`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from p3bench.baselines.common import (
    BaselineResult,
    TrainedMembers,
    TransitionTensors,
    model_objectives,
    policy_from_state,
)
from p3bench.baselines.config import (
    GRID_FIELDS,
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

__all__ = ["BASELINES", "MODEL_BASED", "BaselineResult", "baseline_config", "needs_model", "train_baseline"]


def needs_model(algorithm: str) -> bool:
    """Whether the learner learns in the dynamics model (P3, scalarized, MOPO, MOReL), so trains it when it is
    missing, and its results stand on that model (the model-free TD3+BC and BC do not)."""
    return algorithm not in BASELINES or algorithm in MODEL_BASED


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
    if algorithm == "mopo":
        from p3bench.baselines.mopo import train_mopo

        assert isinstance(config, MOPOConfig)
        trained = train_mopo(dataset, env, model, config, seed, device, checkpoint_path, resume)
    elif algorithm == "morel":
        from p3bench.baselines.morel import train_morel

        assert isinstance(config, MOReLConfig)
        trained = train_morel(dataset, env, model, config, seed, device, checkpoint_path, resume)
    elif algorithm == "td3bc":
        from p3bench.baselines.td3bc import train_td3bc_sweep

        assert isinstance(config, TD3BCConfig)
        data = TransitionTensors.from_dataset(dataset, device)
        trained = train_td3bc_sweep(data, config, seed, device, checkpoint_path, resume)
    elif algorithm == "bc":
        from p3bench.baselines.bc import train_bc

        assert isinstance(config, BCConfig)
        data = TransitionTensors.from_dataset(dataset, device)
        policy, accounting = train_bc(data, config, seed, device, checkpoint_path, resume)
        snapshots = accounting.pop("snapshots")
        member = {**accounting, "budget_minutes": config.budget_minutes, "model_steps": 0}
        trained = TrainedMembers([policy], [member], accounting["wall_seconds"], [snapshots])
    else:
        raise ValueError(f"unknown baseline {algorithm!r}")
    field, _ = GRID_FIELDS.get(algorithm, (None, None))
    entries: list[dict[str, Any]] = []
    for index, member in enumerate(trained.members):
        entry = {"policy": index, "algorithm": algorithm, "update": member["updates"], **member}
        # the candidate's config value under its config field's own name, beside the short key (lambda, ...)
        entry["config"] = {field: float(member[GRID_FIELDS[algorithm][1]])} if field else {}
        entries.append(entry)
    if model is not None:
        objectives = model_objectives(
            model,
            env,
            trained.policies,
            dataset.initial_observations,
            config.objective_episodes,
            config.objective_horizon,
            config.kappa,
            seed,
            device,
            clip_observations=getattr(config, "clip_observations", True),
        )
        for entry, values in zip(entries, objectives, strict=True):
            entry["objectives"] = values
    snapshot_policies, snapshot_entries = [], []
    for candidate, (entry, snapshots) in enumerate(zip(entries, trained.snapshots, strict=True)):
        for snapshot in snapshots:
            snapshot_policies.append(policy_from_state(snapshot["policy"]))
            snapshot_entries.append(
                {
                    "policy": len(snapshot_entries),
                    "candidate": candidate,
                    "config": entry["config"],
                    **({GRID_FIELDS[algorithm][1]: entry[GRID_FIELDS[algorithm][1]]} if field else {}),
                    **{key: snapshot[key] for key in ("fraction", "updates", "wall_seconds")},
                }
            )
    return BaselineResult(
        trained.policies,
        entries,
        trained.members,
        trained.wall_seconds,
        trained.extra,
        snapshot_policies,
        snapshot_entries,
    )

"""``p3bench run``: dataset -> dynamics model -> learner -> pool, with a run record. The CLI only wires this.

Presets fix the whole chain: ``paper`` uses the default dataset (D4RL's size), Table 3's ensemble and
Table 4's P3; ``quick`` uses a reduced locally built dataset, the quick ensemble and the quick P3 config, so
that the pipeline runs end to end in minutes on 2 cores (a smoke run, not a result).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from p3bench.data.registry import load_dataset
from p3bench.dynamics.config import get_preset
from p3bench.dynamics.training import load_or_train
from p3bench.errors import P3BenchError
from p3bench.p3.algorithm import ParetoPolicyPool, PoolResult
from p3bench.p3.config import p3_config
from p3bench.p3.diagnostics import guided_outcome, stage_shares
from p3bench.p3.pool import save_pool
from p3bench.runs import finish_record, run_directory, run_id, start_record
from p3bench.tasks import unknown_name_error

#: Transitions of the locally built dataset that each preset uses (None: the dataset's default size).
PRESET_DATASET_SIZE: dict[str, int | None] = {"paper": None, "quick": 50_000}
ALGORITHMS = ("p3", "scalarized")


@dataclass(frozen=True)
class RunOutcome:
    directory: Path
    result: PoolResult
    record: dict[str, Any]


def run_learner(
    algorithm: str,
    dataset_name: str,
    preset: str = "quick",
    seed: int = 0,
    device: str = "cpu",
    resume: bool = False,
    overrides: dict[str, Any] | None = None,
    model_overrides: dict[str, Any] | None = None,
    dataset_size: int | None = None,
) -> RunOutcome:
    """Run P3 (or its scalarization ablation) on a dataset; return the run directory and the pool.

    :param overrides: P3 config fields to change (recorded in the run record).
    :param model_overrides: ensemble config fields to change, e.g. ``{"max_minutes": 30}`` to cap training.
    :param dataset_size: size of the locally built dataset (default: the preset's).
    """
    if algorithm not in ALGORITHMS:
        raise unknown_name_error("algorithm", algorithm, list(ALGORITHMS))
    if preset not in PRESET_DATASET_SIZE:
        raise unknown_name_error("preset", preset, list(PRESET_DATASET_SIZE))
    identifier = run_id(algorithm, dataset_name, preset, seed, dataset_size)
    directory = run_directory(identifier)
    checkpoint = directory / "checkpoint.pt"
    if checkpoint.exists() and not resume:
        raise P3BenchError(
            f"Run {identifier} already has a checkpoint in {directory}.",
            "pass --resume to continue it, or delete that directory to start afresh.",
        )
    if dataset_size is None and "@" not in dataset_name:
        dataset_size = PRESET_DATASET_SIZE[preset]
    dataset = load_dataset(dataset_name, size=dataset_size, build_if_missing=True)
    env = dataset.metadata.get("env") or dataset_name.split("-")[0]
    start = time.perf_counter()
    trained = load_or_train(dataset, get_preset(preset, **(model_overrides or {})), seed=seed, device=device)
    model, model_record = trained.model, {"directory": str(trained.directory), **trained.metadata}
    model_seconds = time.perf_counter() - start
    config = p3_config(
        env, preset, **(overrides or {}), **({"scalarization": True} if algorithm == "scalarized" else {})
    )
    record = start_record(
        directory,
        {
            "run_id": identifier,
            "algorithm": algorithm,
            "preset": preset,
            "seed": seed,
            "device": device,
            "dataset": {
                "name": dataset_name,
                "content_hash": dataset.content_hash(),
                "size": len(dataset),
                "source": dataset.metadata.get("source"),
                "behavior_normalized_score": dataset.metadata.get("behavior_normalized_score"),
                "generator_version": dataset.metadata.get("generator_version"),
            },
            "model": model_record,
            "config": config.as_dict(),
            "torch_threads": torch.get_num_threads(),
        },
    )
    learner = ParetoPolicyPool(dataset, env, model, config, seed, device=device, checkpoint_path=checkpoint)
    result = learner.run(resume=resume)
    save_pool(directory, result)
    record = finish_record(
        directory,
        record,
        budget={
            "updates_per_policy": config.updates_per_policy,
            "total_updates": config.total_updates,
            "model_steps": result.model_steps,
            "real_steps": 0,
            "learner_wall_seconds": result.wall_seconds,
            "model_wall_seconds": model_seconds,
        },
        pool_size=len(result.entries),
        stage_shares=stage_shares(result.history),
        guided_outcome=guided_outcome(result.history, config.psi) if not config.scalarization else {},
        behavior_cloning_loss=result.behavior_cloning_loss,
    )
    return RunOutcome(directory, result, record)

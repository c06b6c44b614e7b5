"""``p3bench run``: dataset -> dynamics model -> learner -> pool, with a run record. The CLI only wires this.

Presets fix the whole chain: ``paper`` uses the default dataset (D4RL's size), Table 3's ensemble and
Table 4's P3 (or the baseline's published settings, :mod:`baselines.config`); ``quick`` uses a reduced locally
built dataset, the quick ensemble and the quick P3 (or baseline) config, so that the pipeline runs end to end
in minutes on 2 cores (a smoke run, not a result).

P3 and its scalarization ablation (``p3``, ``scalarized``) and the baselines (``mopo``, ``morel``, ``td3bc``,
``bc``) share the dataset, the cached dynamics model (one model serves them all), the run id, the checkpoint
rule and the run record; only the learner differs. The model-free baselines (``td3bc``, ``bc``) do not train a
model: they use the cached one, when it exists, only to give their pool model objectives.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from p3bench.baselines import BASELINES, MODEL_BASED, BaselineResult, baseline_config, train_baseline
from p3bench.common.checks import check_device, check_seed
from p3bench.data.registry import load_dataset
from p3bench.dynamics.config import get_preset
from p3bench.dynamics.training import METADATA_FILE, load_model, load_or_train, model_directory
from p3bench.errors import P3BenchError
from p3bench.p3.algorithm import ParetoPolicyPool, PoolResult
from p3bench.p3.config import p3_config
from p3bench.p3.config import variant_suffix as p3_variant_suffix
from p3bench.p3.diagnostics import guided_outcome, stage_shares
from p3bench.p3.pool import save_pool
from p3bench.pools import save_module_pool
from p3bench.runs import (
    RUN_RECORD,
    failures_recorded,
    finish_record,
    read_record,
    run_directory,
    run_id,
    start_record,
)
from p3bench.tasks import unknown_name_error

#: Transitions of the locally built dataset that each preset uses (None: the dataset's default size).
PRESET_DATASET_SIZE: dict[str, int | None] = {"paper": None, "quick": 50_000}
ALGORITHMS = ("p3", "scalarized", *BASELINES)


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: its directory, the learner's result (P3's :class:`PoolResult` or a baseline's
    :class:`~baselines.common.BaselineResult`) and the run record."""

    directory: Path
    result: PoolResult | BaselineResult
    record: dict[str, Any]


def _dataset_record(dataset_name: str, dataset: Any) -> dict[str, Any]:
    return {
        "name": dataset_name,
        "content_hash": dataset.content_hash(),
        "size": len(dataset),
        "source": dataset.metadata.get("source"),
        "behavior_normalized_score": dataset.metadata.get("behavior_normalized_score"),
        "generator_version": dataset.metadata.get("generator_version"),
    }


def _variant_suffix(overrides: dict[str, Any]) -> str:
    """The part of a baseline's run id that names a non-default sweep choice: ``-sweep``, ``-lambda0.3``."""
    if overrides.get("sweep") is not None:
        return "-sweep"
    for key, label in (("uncertainty_penalty", "lambda"), ("pessimism", "pessimism")):
        if key in overrides:
            return f"-{label}{overrides[key]:g}"
    return ""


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
    """Run a learner (P3, its scalarization ablation, or a baseline) on a dataset; return its directory and pool.

    :param overrides: the learner's config fields to change (recorded in the run record): P3's
        (:class:`~p3bench.p3.config.P3Config`) or the baseline's (:mod:`baselines.config`, e.g.
        ``{"uncertainty_penalty": 0.3}``, ``{"sweep": (0.1, 0.3, 0.5)}``, ``{"updates": 5000}``,
        ``{"budget_minutes": 10}``). A baseline's sweep choice is part of its run id.
    :param model_overrides: ensemble config fields to change, e.g. ``{"max_minutes": 30}`` to cap training.
    :param dataset_size: size of the locally built dataset (default: the preset's).
    """
    if algorithm not in ALGORITHMS:
        raise unknown_name_error("algorithm", algorithm, list(ALGORITHMS))
    if preset not in PRESET_DATASET_SIZE:
        raise unknown_name_error("preset", preset, list(PRESET_DATASET_SIZE))
    check_seed(seed)
    check_device(str(device))
    overrides = dict(overrides or {})
    baseline = algorithm in BASELINES
    # a baseline's settings are checked before any data is built or model trained
    config: Any = baseline_config(algorithm, dataset_name, preset, **overrides) if baseline else None
    identifier = run_id(algorithm, dataset_name, preset, seed, dataset_size)
    if baseline:
        identifier += _variant_suffix(overrides)
    else:
        identifier += p3_variant_suffix(overrides)
    directory = run_directory(identifier)
    checkpoint = directory / "checkpoint.pt"
    status = read_record(directory).get("status") if (directory / RUN_RECORD).exists() else None
    if status == "complete" and not resume:
        raise P3BenchError(
            f"Run {identifier} is already complete in {directory}.",
            f"score it with 'p3bench eval {identifier}', continue it with --resume (e.g. with more --updates), "
            "or delete that directory to start afresh.",
        )
    if checkpoint.exists() and not resume:
        raise P3BenchError(
            f"Run {identifier} already has a checkpoint in {directory}"
            + (f" (status: {status})" if status else "")
            + ".",
            "pass --resume to continue it, or delete that directory to start afresh.",
        )
    if dataset_size is None and "@" not in dataset_name:
        dataset_size = PRESET_DATASET_SIZE[preset]
    dataset = load_dataset(dataset_name, size=dataset_size, build_if_missing=True)
    env = dataset.metadata.get("env") or dataset_name.split("-")[0]
    start = time.perf_counter()
    model_config = get_preset(preset, **(model_overrides or {}))
    if baseline and algorithm not in MODEL_BASED:
        # model-free: use the shared model only if it is already cached (for the pool's model objectives)
        cached = model_directory(dataset, model_config, seed)
        trained = load_model(cached, device, dataset) if (cached / METADATA_FILE).exists() else None
    else:
        trained = load_or_train(dataset, model_config, seed=seed, device=device)
    model = trained.model if trained is not None else None
    model_record = {"directory": str(trained.directory), **trained.metadata} if trained is not None else None
    model_seconds = time.perf_counter() - start
    if baseline:
        return _run_baseline(
            algorithm,
            config,
            dataset_name,
            dataset,
            env,
            model,
            model_record,
            model_seconds,
            preset,
            seed,
            device,
            resume,
            directory,
            identifier,
        )
    config = p3_config(
        env, preset, **overrides, **({"scalarization": True} if algorithm == "scalarized" else {})
    )
    record = start_record(
        directory,
        _record_start(
            identifier, algorithm, preset, seed, device, dataset_name, dataset, model_record, config
        ),
    )
    learner = ParetoPolicyPool(dataset, env, model, config, seed, device=device, checkpoint_path=checkpoint)
    with failures_recorded(directory, record):
        result = learner.run(resume=resume)
        save_pool(directory, result)
    record = finish_record(
        directory,
        record,
        budget={
            "updates_per_policy": config.updates_per_policy,
            "total_updates": config.total_updates,
            "model_steps": result.model_steps,
            "model_tflop": model.step_flops(result.model_steps) / 1e12,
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


def _record_start(
    identifier: str,
    algorithm: str,
    preset: str,
    seed: int,
    device: str,
    dataset_name: str,
    dataset: Any,
    model_record: dict[str, Any] | None,
    config: Any,
) -> dict[str, Any]:
    """What every run records when it starts, whatever the learner."""
    return {
        "run_id": identifier,
        "algorithm": algorithm,
        "preset": preset,
        "seed": seed,
        "device": device,
        "dataset": _dataset_record(dataset_name, dataset),
        "model": model_record,
        "config": config.as_dict(),
        "torch_threads": torch.get_num_threads(),
    }


def _run_baseline(
    algorithm: str,
    config: Any,
    dataset_name: str,
    dataset: Any,
    env: str,
    model: Any,
    model_record: dict[str, Any] | None,
    model_seconds: float,
    preset: str,
    seed: int,
    device: str,
    resume: bool,
    directory: Path,
    identifier: str,
) -> RunOutcome:
    """The baseline half of :func:`run_learner`: the same record, a ``modules`` pool, the budget spent."""
    directory.mkdir(parents=True, exist_ok=True)
    record = start_record(
        directory,
        _record_start(
            identifier, algorithm, preset, seed, device, dataset_name, dataset, model_record, config
        ),
    )
    with failures_recorded(directory, record):
        result = train_baseline(
            algorithm, dataset, env, model, config, seed, device, directory / "checkpoint.pt", resume
        )
        save_module_pool(
            directory,
            result.policies,
            result.entries,
            algorithm=algorithm,
            model_steps=result.model_steps,
            **result.extra,
        )
    stopped_by = sorted({member["stopped_by"] for member in result.members})
    record = finish_record(
        directory,
        record,
        budget={
            "unit": {
                "mopo": "SAC gradient steps",
                "morel": "PPO iterations",
                "td3bc": "gradient steps",
                "bc": "gradient steps",
            }[algorithm],
            "updates_per_policy": config.updates,
            "budget_minutes": config.budget_minutes,
            "total_updates": result.updates,
            "updates_by_policy": [member["updates"] for member in result.members],
            "model_steps": result.model_steps,
            "real_steps": 0,
            "learner_wall_seconds": result.wall_seconds,
            "model_wall_seconds": model_seconds,
            "stopped_by": stopped_by[0] if len(stopped_by) == 1 else stopped_by,
            "stopped_by_policy": [member["stopped_by"] for member in result.members],
        },
        pool_size=len(result.entries),
        **result.extra,
    )
    return RunOutcome(directory, result, record)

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

from typing import Any

from p3bench.baselines import BASELINES, baseline_config
from p3bench.common.checks import check_device, check_seed
from p3bench.errors import P3BenchError
from p3bench.pipeline import (
    PRESET_DATASET_SIZE,
    DataInput,
    LearnerInput,
    ModelInput,
    RunOutcome,
    check_resume,
    data_stage,
    learner_config,
    learner_id,
    learner_stage,
    model_stage,
    needs_model,
)
from p3bench.runs import RUN_RECORD, read_record, run_directory
from p3bench.tasks import unknown_name_error

ALGORITHMS = ("p3", "scalarized", *BASELINES)

__all__ = ["ALGORITHMS", "PRESET_DATASET_SIZE", "RunOutcome", "check_learner", "run_learner"]


def check_learner(
    algorithm: str,
    dataset_name: str,
    preset: str,
    seed: int,
    device: str,
    overrides: dict[str, Any],
) -> None:
    """Everything about a learner's settings that can be checked before any data is built or model trained:
    the algorithm, preset, seed, device and a baseline's config."""
    if algorithm not in ALGORITHMS:
        raise unknown_name_error("algorithm", algorithm, list(ALGORITHMS))
    if preset not in PRESET_DATASET_SIZE:
        raise unknown_name_error("preset", preset, list(PRESET_DATASET_SIZE))
    check_seed(seed)
    check_device(str(device))
    if algorithm in BASELINES:
        baseline_config(algorithm, dataset_name, preset, **overrides)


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
    budget_reference: dict[str, Any] | None = None,
) -> RunOutcome:
    """Run a learner (P3, its scalarization ablation, or a baseline) on a dataset; return its directory and pool.

    The data, model and learner stages of :mod:`p3bench.pipeline`, in order (the sweep calls the same).

    :param overrides: the learner's config fields to change (recorded in the run record): P3's
        (:class:`~p3bench.p3.config.P3Config`) or the baseline's (:mod:`baselines.config`, e.g.
        ``{"uncertainty_penalty": 0.3}``, ``{"sweep": (0.1, 0.3, 0.5)}``, ``{"updates": 5000}``,
        ``{"budget_minutes": 10}``). A baseline's sweep choice is part of its run id.
    :param model_overrides: ensemble config fields to change, e.g. ``{"max_minutes": 30}`` to cap training.
    :param dataset_size: size of the locally built dataset (default: the preset's).
    :param budget_reference: what a baseline's budget was derived from (P3's run and wall clock, and the
        multiple: :func:`p3bench.pipeline.p3_learner_reference`), recorded in its run record.
    """
    overrides = dict(overrides or {})
    check_learner(algorithm, dataset_name, preset, seed, device, overrides)
    identifier = learner_id(algorithm, dataset_name, preset, seed, dataset_size, overrides, model_overrides)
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
    data = data_stage(DataInput(dataset_name, preset, dataset_size))
    model_input = ModelInput(
        data, preset, seed, device, train=needs_model(algorithm), overrides=dict(model_overrides or {})
    )
    if resume:  # before the model stage, which may train for hours
        config = learner_config(algorithm, dataset_name, data.env, preset, overrides)
        model_directory = model_input.directory if needs_model(algorithm) else None
        check_resume(directory, config, model_directory, data.dataset.content_hash(), data.env)
    model = model_stage(model_input)
    return learner_stage(
        LearnerInput(
            algorithm,
            data,
            model,
            preset,
            seed,
            device,
            resume,
            dataset_size,
            overrides,
            budget_reference,
            dict(model_overrides or {}),
        )
    )

"""The chain of one (dataset, seed) cell as five named stages: data, model, learner, evaluation, selection.

Each stage is a function with one typed input and one typed output (frozen dataclasses) and its own resume
rule, ``done(input)``: the stage's output files exist and are intact, so a rerun skips it. ``p3bench run``
(:func:`p3bench.experiment.run_learner`) and ``p3bench sweep`` (:mod:`p3bench.sweep`, every executor) call the
same functions; only the order and the skipping are theirs.

- **data**: the dataset file in the cache (built when missing); done when the file is there and verifies.
- **model**: the dynamics ensemble of (dataset, config, seed), trained or loaded; done when its
  ``metadata.json`` and weights exist. Model-free learners ask for the cached model only (``train=False``).
- **learner**: one learner's run directory (``run.json``, ``pool.json``, the pool's weights); done when the
  record says ``complete`` and the pool files are there.
- **evaluation**: ``evaluation.json`` beside the pool; done when it parses and matches the pool and settings.
- **selection**: the offline choice (FQE) of every learner of a cell, with held-out and online beside it, in
  one JSON file; done when it lists exactly the current evaluations (by their content hash).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from p3bench.baselines import BASELINES, BaselineResult, baseline_config, needs_model, train_baseline
from p3bench.baselines.common import load_checkpoint
from p3bench.baselines.config import candidate_grid, default_candidate, published_updates
from p3bench.common.clock import known_total
from p3bench.common.files import as_json_values, read_json, write_json
from p3bench.data.build import build_dataset, is_built, plan_build
from p3bench.data.dataset import OfflineDataset
from p3bench.data.names import parse_dataset_name
from p3bench.data.registry import dataset_path, load_dataset
from p3bench.dynamics.config import get_preset
from p3bench.dynamics.termination import inert_fields
from p3bench.dynamics.training import (
    METADATA_FILE,
    MODEL_FILE,
    TrainedModel,
    load_model,
    load_or_train,
    model_directory,
)
from p3bench.errors import P3BenchError
from p3bench.evaluation.curves import CURVES_FILE, DEFAULT_CURVE_EPISODES, has_snapshots
from p3bench.evaluation.estimators import parse_estimator
from p3bench.evaluation.fqe import fqe_config
from p3bench.evaluation.model_based import ModelBasedConfig, ensemble_overrides
from p3bench.evaluation.run import EVALUATION_FILE, estimates_current, evaluate_run, learner_model_seed
from p3bench.p3.algorithm import ParetoPolicyPool, PoolResult
from p3bench.p3.config import p3_config
from p3bench.p3.config import variant_suffix as p3_variant_suffix
from p3bench.p3.diagnostics import guided_outcome, reach_by_vector, stage_shares
from p3bench.p3.pool import save_pool, save_snapshots
from p3bench.pools import MODULE_WEIGHTS, POOL_FILE, save_module_pool
from p3bench.runs import (
    RUN_RECORD,
    config_differences,
    failures_recorded,
    finish_record,
    read_record,
    run_directory,
    run_id,
    start_record,
)
from p3bench.snapshots import SNAPSHOT_DIRECTORY

#: Transitions of the locally built dataset that each preset uses (None: the dataset's default size).
PRESET_DATASET_SIZE: dict[str, int | None] = {"paper": None, "quick": 50_000}
#: The pool weights of each pool kind (``pool.json``'s ``kind``).
POOL_WEIGHTS = {"flat_mlp": "pool.pt", "modules": MODULE_WEIGHTS}
SELECTION_RULES = ("fqe", "held_out", "online")
#: Learner config fields a resume may change: the budget (continue with more or fewer updates or minutes, and
#: where the minutes came from: P3's wall-clock multiple) and how often it saves. Any other difference would mix
#: two configs in one run.
RESUMABLE_FIELDS = ("updates", "budget_minutes", "budget_p3_multiple", "checkpoint_every")
#: The selection stage's file beside a single run (a sweep writes one per cell under its results).
SELECTION_FILE = "selection.json"
#: The budget unit each baseline records.
BASELINE_UNITS = {
    "mopo": "SAC gradient steps",
    "morel": "PPO iterations",
    "td3bc": "gradient steps",
    "bc": "gradient steps",
}


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: its directory, the learner's result (P3's :class:`PoolResult` or a baseline's
    :class:`~baselines.common.BaselineResult`) and the run record."""

    directory: Path
    result: PoolResult | BaselineResult
    record: dict[str, Any]


@dataclass(frozen=True)
class Stage:
    """A named stage: ``run(input) -> output`` and its resume rule ``done(input)``."""

    name: str
    run: Callable[[Any], Any]
    done: Callable[[Any], bool]


# --- data ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DataInput:
    """The dataset of a chain.

    :param name: ``hopper-random``, ``hopper-medium@d4rl``.
    :param preset: the run preset, whose dataset size applies when ``size`` is ``None``.
    :param size: transitions of the locally built dataset chosen by hand (part of the run id), or ``None``.
    :param workers: collection processes of a build (default: the builder's; 1 inside a sweep's chain).
    """

    name: str
    preset: str
    size: int | None = None
    workers: int | None = None

    @property
    def build_size(self) -> int | None:
        """The size the cache is asked for: the chosen one, else the preset's (imports: their own)."""
        if self.size is None and "@" not in self.name:
            return PRESET_DATASET_SIZE[self.preset]
        return self.size


@dataclass(frozen=True)
class DataOutput:
    """The loaded dataset (verified against its content hash)."""

    name: str
    dataset: OfflineDataset

    @property
    def env(self) -> str:
        return self.dataset.metadata.get("env") or self.name.split("-")[0]


def data_done(spec: DataInput) -> bool:
    """The dataset file is in the cache and intact (a built file is verified, an import must exist)."""
    name = parse_dataset_name(spec.name)
    if name.source is not None:
        return dataset_path(name).exists()
    return is_built(plan_build(name, spec.build_size))


def data_stage(spec: DataInput) -> DataOutput:
    """Build the dataset when it is missing (with ``spec.workers``), then load it."""
    if parse_dataset_name(spec.name).source is None and not data_done(spec):
        build_dataset(spec.name, spec.build_size, workers=spec.workers)
    return DataOutput(spec.name, load_dataset(spec.name, size=spec.build_size, build_if_missing=True))


# --- model -----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelInput:
    """The dynamics ensemble of a chain.

    :param train: train it when it is not cached; ``False`` (model-free learners): use it only if cached.
    :param overrides: ensemble config fields to change (e.g. ``{"max_epochs": 16}``).
    """

    data: DataOutput
    preset: str
    seed: int
    device: str = "cpu"
    train: bool = True
    overrides: Mapping[str, Any] = field(default_factory=dict)
    progress: bool = True

    @property
    def directory(self) -> Path:
        config = get_preset(self.preset, **dict(self.overrides))
        return model_directory(self.data.dataset, config, self.seed)


@dataclass(frozen=True)
class ModelOutput:
    """The model (``None`` when a model-free learner found none cached) and the seconds the stage took."""

    trained: TrainedModel | None
    seconds: float

    @property
    def model(self) -> Any:
        return self.trained.model if self.trained is not None else None

    @property
    def record(self) -> dict[str, Any] | None:
        """What a run record says about its model."""
        if self.trained is None:
            return None
        return {"directory": str(self.trained.directory), **self.trained.metadata}


def model_done(spec: ModelInput) -> bool:
    """The model's weights and its ``metadata.json`` (written last) exist."""
    return (spec.directory / METADATA_FILE).exists() and (spec.directory / MODEL_FILE).exists()


def estimator_ensembles(
    estimators: tuple[str, ...] | list[str], seed: int
) -> list[tuple[str, dict[str, Any], int]]:
    """The ensembles that the model-based estimators among ``estimators`` roll out in, as ``(preset, overrides,
    seed)`` of a :class:`ModelInput`, each once: the estimator's ``model_preset`` with its caps
    (:func:`~p3bench.evaluation.model_based.ensemble_config`) at seed ``seed + model_seed_offset``, where
    ``seed`` is the learner's ensemble seed (:func:`~p3bench.evaluation.run.learner_model_seed`). An evaluation
    trains a missing one first, to early stopping (hours), so the chain makes it a stage of its own and the
    sweep's plan prices it."""
    found: list[tuple[str, dict[str, Any], int]] = []
    for spec in estimators:
        config = parse_estimator(spec).config
        if not isinstance(config, ModelBasedConfig):
            continue
        ensemble = (config.model_preset, ensemble_overrides(config), seed + config.model_seed_offset)
        if not any(same_ensemble(ensemble, other) for other in found):
            found.append(ensemble)
    return found


def same_ensemble(
    first: tuple[str, Mapping[str, Any], int], second: tuple[str, Mapping[str, Any], int]
) -> bool:
    """Whether two ``(preset, overrides, seed)`` name one training (one cache directory for a dataset)."""
    return first[2] == second[2] and get_preset(first[0], **dict(first[1])) == get_preset(
        second[0], **dict(second[1])
    )


def model_stage(spec: ModelInput) -> ModelOutput:
    """Load the cached model, or train it (resuming an interrupted training) when ``spec.train``."""
    start = time.perf_counter()
    config = get_preset(spec.preset, **dict(spec.overrides))
    if spec.train:
        trained = load_or_train(
            spec.data.dataset, config, seed=spec.seed, device=spec.device, progress=spec.progress
        )
    else:
        trained = load_model(spec.directory, spec.device, spec.data.dataset) if model_done(spec) else None
    return ModelOutput(trained, time.perf_counter() - start)


# --- learner ---------------------------------------------------------------------------------------------


def variant_suffix(overrides: Mapping[str, Any], algorithm: str = "", dataset_name: str = "") -> str:
    """The part of a baseline's run id that names a non-default choice: ``-grid`` (the fair protocol's candidate
    grid, :func:`~p3bench.baselines.config.candidate_grid`), ``-sweep`` (another sweep), ``-lambda0.3``; then
    ``-p3x4`` for a budget of 4 times P3's learner wall clock (compute-matched, x1, adds nothing); ``-no-clip``
    for model rollouts without the environment's observation clip."""
    suffix = ""
    sweep = overrides.get("sweep")
    if sweep is not None:
        grid = candidate_grid(algorithm, dataset_name) if algorithm in BASELINES else ()
        suffix = "-grid" if tuple(sweep) == grid else "-sweep"
    else:
        for key, label in (("uncertainty_penalty", "lambda"), ("pessimism", "pessimism"), ("alpha", "alpha")):
            if key in overrides:
                suffix = f"-{label}{overrides[key]:g}"
                break
    multiple = overrides.get("budget_p3_multiple")
    if multiple is not None and multiple != 1:
        suffix += f"-p3x{multiple:g}"
    if overrides.get("clip_observations") is False:
        suffix += "-no-clip"
    return suffix


def learner_id(
    algorithm: str,
    dataset_name: str,
    preset: str,
    seed: int,
    dataset_size: int | None,
    overrides: Mapping[str, Any],
    model_overrides: Mapping[str, Any] | None = None,
) -> str:
    """The run id of a learner in a chain (a baseline's sweep choice, P3's ablation or step rule is part of it,
    and for a model-based learner a model that is not the preset's: :func:`model_suffix`)."""
    identifier = run_id(algorithm, dataset_name, preset, seed, dataset_size)
    identifier += (
        variant_suffix(overrides, algorithm, dataset_name)
        if algorithm in BASELINES
        else p3_variant_suffix(overrides, preset)
    )
    return identifier + (model_suffix(model_overrides or {}) if needs_model(algorithm) else "")


def model_suffix(model_overrides: Mapping[str, Any]) -> str:
    """``-model-e70`` for an ensemble capped at 70 epochs (``-model-m30``: 30 minutes; other fields by name), so
    that a run on a capped model never resumes, or stands in the table for, the run on the preset's model."""
    labels = {"max_epochs": "e", "max_minutes": "m"}
    parts = [
        f"{labels.get(key, key.replace('_', '-'))}{value:g}"
        if isinstance(value, int | float) and not isinstance(value, bool)
        else f"{key.replace('_', '-')}-{value}"
        for key, value in sorted(model_overrides.items())
        if value is not None
    ]
    return "-model-" + "-".join(parts) if parts else ""


@dataclass(frozen=True)
class LearnerInput:
    """One learner of a chain.

    :param dataset_size: the hand-chosen size (part of the run id), as in :class:`DataInput`.
    :param resume: continue from the run's checkpoint (a complete run is only re-saved).
    :param overrides: the learner's config fields to change (P3's or the baseline's).
    :param budget_reference: where a baseline's budget came from, recorded as ``budget.matched_to``
        (:func:`p3_learner_reference` and the multiple).
    """

    algorithm: str
    data: DataOutput
    model: ModelOutput
    preset: str
    seed: int
    device: str = "cpu"
    resume: bool = False
    dataset_size: int | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    budget_reference: Mapping[str, Any] | None = None
    model_overrides: Mapping[str, Any] = field(default_factory=dict)

    @property
    def identifier(self) -> str:
        return learner_id(
            self.algorithm,
            self.data.name,
            self.preset,
            self.seed,
            self.dataset_size,
            self.overrides,
            self.model_overrides,
        )

    @property
    def directory(self) -> Path:
        return run_directory(self.identifier)


def pool_files(directory: Path) -> list[str]:
    """The file names of a run's pool (``pool.json`` and its weights), or ``[]`` when ``pool.json`` is not
    readable."""
    try:
        kind = read_json(directory / POOL_FILE).get("kind", "flat_mlp")
    except (OSError, json.JSONDecodeError):
        return []
    return [POOL_FILE, POOL_WEIGHTS.get(kind, "pool.pt")]


def settings_differences(
    stored: Mapping[str, Any], config: Any, env: str | None = None
) -> dict[str, tuple[Any, Any]]:
    """Where a run's recorded learner config differs from ``config`` in what it computes
    (:func:`~p3bench.runs.config_differences`): not in :data:`RESUMABLE_FIELDS`, nor in a field that changes
    nothing on ``env`` (:func:`~p3bench.dynamics.termination.inert_fields`) or under ``config`` (its
    ``inert_fields``)."""
    ignore = (*RESUMABLE_FIELDS, *inert_fields(env), *getattr(config, "inert_fields", ()))
    return config_differences(dict(stored), config, ignore=ignore)


#: The fix for a run made before the observation clip that sits under a clipped run's id.
UNCLIPPED_RUN_FIX = (
    "it ran without the observation clip: rename that directory to the run id --no-clip-observations gives "
    "(with -no-clip, before any -model- part)"
)


def difference_notes(differences: Mapping[str, tuple[Any, Any]]) -> list[str]:
    """``field THEN then, NOW now`` for each of :func:`settings_differences`."""
    return [f"{key} {then!r} then, {now!r} now" for key, (then, now) in differences.items()]


def ran_unclipped(differences: Mapping[str, tuple[Any, Any]]) -> bool:
    """The stored run predates (or turned off) the observation clip that this config applies."""
    return differences.get("clip_observations") == (False, True)


def learner_done(directory: Path, config: Any = None, env: str | None = None) -> bool:
    """The run's record says ``complete``, its pool files (``pool.json``, weights) are there and, with
    ``config``, it ran under that config (:func:`settings_differences`): a run made before a field existed
    whose old behaviour differs (the observation clip) is not the run its id names today."""
    try:
        record = read_json(directory / RUN_RECORD)
    except (OSError, json.JSONDecodeError):
        return False
    files = pool_files(directory)
    if (
        record.get("status") != "complete"
        or not files
        or not all((directory / name).exists() for name in files)
    ):
        return False
    return config is None or not settings_differences(record.get("config") or {}, config, env)


def learner_spent_seconds(directory: Path) -> float:
    """Wall seconds that the learner checkpointed in ``directory`` has already spent (0 without a checkpoint):
    the checkpoint's own ``wall_seconds`` (P3, MOPO- and MOReL-style grids, BC), or, for a grid that lists its
    members' checkpoints (TD3+BC), theirs summed. The sweep's plan subtracts it, so a resumed learner's ETA
    counts what is left, not the whole budget again.

    :raises P3BenchError: when a checkpoint cannot be read (the resume would fail on it too).
    """
    state = load_checkpoint(directory / "checkpoint.pt")
    if state is None:
        return 0.0
    if "members" in state:
        members = [load_checkpoint(directory / name) or {} for name in state["members"]]
        return float(sum(float(member.get("wall_seconds", 0.0)) for member in members))
    return float(state.get("wall_seconds", 0.0))


def p3_learner_reference(p3_directory: Path) -> dict[str, Any]:
    """What a compute-matched budget is derived from (issue 16, item 2): the P3 run in ``p3_directory`` (the same
    data and seed) and its learner wall clock, ``{"run", "learner_wall_seconds"}``.

    :raises P3BenchError: when that P3 run is missing or not complete.
    """
    try:
        record = read_json(p3_directory / RUN_RECORD)
    except (OSError, json.JSONDecodeError):
        record = {}
    seconds = (record.get("budget") or {}).get("learner_wall_seconds")
    if record.get("status") != "complete" or seconds is None:
        raise P3BenchError(
            f"No complete P3 run {p3_directory.name} to match the budget to (looked in {p3_directory}).",
            "run P3 first on the same dataset, preset, size, seed and clip setting (p3bench run --algo p3 ...), or "
            "pass "
            "--budget-minutes-per-candidate M.",
        )
    return {"run": p3_directory.name, "learner_wall_seconds": float(seconds)}


def matched_minutes(reference: Mapping[str, Any], multiple: float = 1.0) -> float:
    """A baseline candidate's wall-clock budget in minutes: ``multiple`` times P3's learner wall clock of
    ``reference`` (:func:`p3_learner_reference`); 1 is compute-matched."""
    return float(multiple) * float(reference["learner_wall_seconds"]) / 60.0


def learner_config(
    algorithm: str, dataset_name: str, env: str, preset: str, overrides: Mapping[str, Any]
) -> Any:
    """The learner's config: a baseline's (:func:`~p3bench.baselines.config.baseline_config`) or P3's."""
    if algorithm in BASELINES:
        return baseline_config(algorithm, dataset_name, preset, **dict(overrides))
    extra = {"scalarization": True} if algorithm == "scalarized" else {}
    return p3_config(env, preset, **dict(overrides), **extra)


def _dataset_record(data: DataOutput) -> dict[str, Any]:
    dataset = data.dataset
    return {
        "name": data.name,
        "content_hash": dataset.content_hash(),
        "size": len(dataset),
        "source": dataset.metadata.get("source"),
        "behavior_normalized_score": dataset.metadata.get("behavior_normalized_score"),
        "generator_version": dataset.metadata.get("generator_version"),
    }


def check_resume(
    directory: Path,
    config: Any,
    model_directory: Path | None,
    dataset_hash: str | None = None,
    env: str | None = None,
) -> None:
    """Refuse to resume a checkpoint, or to overwrite a complete run, made under another learner config, model or
    dataset than this run's.

    The record written when the run started says what it ran with; a field it predates counts as its behaviour
    then, and :data:`RESUMABLE_FIELDS` may change, and so may a field that changes nothing
    (:func:`settings_differences`). Nothing to check when the run has no record, or neither a checkpoint nor a
    complete record (a run that never saved anything starts afresh).

    :param model_directory: the ensemble this run would use (``None``: a model-free learner, not compared).
    :raises P3BenchError: naming each difference, before any work.
    """
    if not (directory / RUN_RECORD).exists():
        return
    record = read_record(directory)
    if not (directory / "checkpoint.pt").exists() and record.get("status") != "complete":
        return
    differences = settings_differences(record.get("config") or {}, config, env)
    problems = difference_notes(differences)
    recorded_model = (record.get("model") or {}).get("directory")
    if model_directory is not None and recorded_model and Path(recorded_model).name != model_directory.name:
        problems.append(f"model {Path(recorded_model).name} then, {model_directory.name} now")
    recorded_data = (record.get("dataset") or {}).get("content_hash")
    if dataset_hash is not None and recorded_data and recorded_data != dataset_hash:
        problems.append(f"dataset {recorded_data[:12]} then, {dataset_hash[:12]} now")
    if problems:
        # a run that predates the clip ran unclipped, which is the -no-clip run id now
        made = "checkpoint was" if (directory / "checkpoint.pt").exists() else "complete results were"
        raise P3BenchError(
            f"Run {directory.name}'s {made} made under other settings: {'; '.join(problems)}.",
            f"{UNCLIPPED_RUN_FIX} and resume with that flag, or move it aside to start afresh."
            if ran_unclipped(differences)
            else "resume it with the settings it started with, or move that directory aside to start afresh.",
        )


def learner_stage(spec: LearnerInput) -> RunOutcome:
    """Train the learner (or continue it), save its pool and write its run record."""
    directory, identifier = spec.directory, spec.identifier
    config = learner_config(spec.algorithm, spec.data.name, spec.data.env, spec.preset, spec.overrides)
    dataset_record = _dataset_record(spec.data)
    trained = spec.model.trained
    model_directory = trained.directory if trained is not None and needs_model(spec.algorithm) else None
    # a resume must continue this config, and complete results of another config are never overwritten
    check_resume(directory, config, model_directory, dataset_record["content_hash"], spec.data.env)
    directory.mkdir(parents=True, exist_ok=True)
    record = start_record(
        directory,
        {
            "run_id": identifier,
            "algorithm": spec.algorithm,
            "preset": spec.preset,
            "seed": spec.seed,
            "device": spec.device,
            "dataset": dataset_record,
            "model": spec.model.record,
            "config": config.as_dict(),
            "torch_threads": torch.get_num_threads(),
        },
    )
    if spec.algorithm in BASELINES:
        return _train_baseline(spec, config, directory, record)
    model = spec.model.model
    learner = ParetoPolicyPool(
        spec.data.dataset,
        spec.data.env,
        model,
        config,
        spec.seed,
        device=spec.device,
        checkpoint_path=directory / "checkpoint.pt",
    )
    with failures_recorded(directory, record):
        result = learner.run(resume=spec.resume)
        save_pool(directory, result)
        _replace_snapshots(directory, lambda target: save_snapshots(target, result))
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
            "learner_cpu_seconds": result.cpu_seconds,
            "model_wall_seconds": spec.model.seconds,
            "snapshot_policies": sum(int(snapshot["parameters"].shape[0]) for snapshot in result.snapshots),
        },
        pool_size=len(result.entries),
        stage_shares=stage_shares(result.history),
        guided_outcome=guided_outcome(result.history, config.psi) if not config.scalarization else {},
        reach_by_vector=reach_by_vector(result.history, config.psi) if not config.scalarization else {},
        behavior_cloning_loss=result.behavior_cloning_loss,
    )
    return RunOutcome(directory, result, record)


def _replace_snapshots(directory: Path, write: Callable[[Path], bool]) -> None:
    """Replace the run's snapshot pool (``snapshots/``) with what ``write`` writes there (nothing when it
    returns ``False``), so that a rerun never leaves another run's snapshots beside its pool."""
    target = directory / SNAPSHOT_DIRECTORY
    shutil.rmtree(target, ignore_errors=True)
    if not write(target):
        shutil.rmtree(target, ignore_errors=True)


def _train_baseline(spec: LearnerInput, config: Any, directory: Path, record: dict[str, Any]) -> RunOutcome:
    """The baseline half of :func:`learner_stage`: a ``modules`` pool and the budget spent."""
    with failures_recorded(directory, record):
        result = train_baseline(
            spec.algorithm,
            spec.data.dataset,
            spec.data.env,
            spec.model.model,
            config,
            spec.seed,
            spec.device,
            directory / "checkpoint.pt",
            spec.resume,
        )
        save_module_pool(
            directory,
            result.policies,
            result.entries,
            algorithm=spec.algorithm,
            model_steps=result.model_steps,
            **result.extra,
        )

        def write_snapshots(target: Path) -> bool:
            if not result.snapshot_policies:
                return False
            save_module_pool(
                target, result.snapshot_policies, result.snapshot_entries, algorithm=spec.algorithm
            )
            return True

        _replace_snapshots(directory, write_snapshots)
    stopped_by = sorted({member["stopped_by"] for member in result.members})
    record = finish_record(
        directory,
        record,
        budget={
            "unit": BASELINE_UNITS[spec.algorithm],
            "updates_per_policy": config.updates,
            "budget_minutes": config.budget_minutes,
            "total_updates": result.updates,
            "updates_by_policy": [member["updates"] for member in result.members],
            "model_steps": result.model_steps,
            "real_steps": 0,
            "learner_wall_seconds": result.wall_seconds,
            "learner_cpu_seconds": known_total([member.get("cpu_seconds") for member in result.members]),
            "model_wall_seconds": spec.model.seconds,
            "stopped_by": stopped_by[0] if len(stopped_by) == 1 else stopped_by,
            "stopped_by_policy": [member["stopped_by"] for member in result.members],
            # issue 16, item 2: the budget each candidate had and used, and what it was matched to
            "budget_scope": config.budget_scope,
            "budget_p3_multiple": config.budget_p3_multiple,
            "budget_minutes_by_policy": [member.get("budget_minutes") for member in result.members],
            "wall_seconds_by_policy": [member["wall_seconds"] for member in result.members],
            # the CPU seconds beside them: a candidate that shared its core shows a share of it below 1
            "cpu_seconds_by_policy": [member.get("cpu_seconds") for member in result.members],
            "published_updates": published_updates(spec.algorithm),
            "matched_to": dict(spec.budget_reference) if spec.budget_reference else None,
            "snapshot_policies": len(result.snapshot_entries),
        },
        pool_size=len(result.entries),
        **result.extra,
    )
    return RunOutcome(directory, result, record)


# --- evaluation ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvaluationInput:
    """The evaluation of one run's pool (:func:`~p3bench.evaluation.run.evaluate_run`'s settings).

    :param dataset: the run's dataset when already loaded (default: found from ``run.json``).
    :param estimators: further off-policy estimator specs (``lstdq``), each with its own offline pick.
    :param curve_episodes: real episodes per learning-curve snapshot (``curves.json``; 0: not scored).
    """

    directory: Path
    episodes: int = 10
    selection_episodes: int = 3
    fqe_preset: str = "paper"
    device: str = "cpu"
    seed: int = 0
    workers: int | None = None
    dataset: OfflineDataset | None = None
    progress: bool = True
    estimators: tuple[str, ...] = ()
    curve_episodes: int = DEFAULT_CURVE_EPISODES


@dataclass(frozen=True)
class EvaluationOutput:
    """``evaluation.json``'s path and content."""

    path: Path
    payload: dict[str, Any]


def evaluation_done(spec: EvaluationInput) -> bool:
    """``evaluation.json`` parses and belongs to this pool (its size) and these settings (E, K, seed, FQE, the
    further estimators among its own at today's configs), and the run's snapshots, when it has any, are scored in ``curves.json`` at these
    settings."""
    try:
        payload = read_json(spec.directory / EVALUATION_FILE)
        entries = read_json(spec.directory / POOL_FILE).get("entries", [])
        record = read_json(spec.directory / RUN_RECORD) if (spec.directory / RUN_RECORD).exists() else {}
    except (OSError, json.JSONDecodeError):
        return False
    wanted = as_json_values(fqe_config(spec.fqe_preset).as_dict())
    curves = spec.curve_episodes if spec.curve_episodes and has_snapshots(spec.directory) else None
    return (
        payload.get("run") == spec.directory.name
        and payload.get("pool_size") == len(entries)
        and payload.get("episodes") == spec.episodes
        and payload.get("selection_episodes") == spec.selection_episodes
        and payload.get("seed") == spec.seed
        and (payload.get("fqe") or {}).get("config") == wanted
        # these estimators at least, each as it computes today (one added by hand later with ``eval --estimators``
        # is kept, not a reason to redo; one stored under another config, e.g. before the clip, is redone)
        and estimates_current(
            payload.get("offline") or {},
            spec.estimators,
            payload.get("env"),
            spec.dataset,
            learner_model_seed(record, spec.seed),
        )
        and (payload.get("curves") or {}).get("episodes") == curves
        and (curves is None or (spec.directory / CURVES_FILE).exists())
    )


def evaluation_stage(spec: EvaluationInput) -> EvaluationOutput:
    """Score the pool in the real environment, run FQE and the selections; write ``evaluation.json``."""
    payload = evaluate_run(
        spec.directory,
        spec.episodes,
        spec.selection_episodes,
        spec.fqe_preset,
        spec.device,
        spec.seed,
        spec.workers,
        dataset=spec.dataset,
        progress=spec.progress,
        estimators=spec.estimators,
        curve_episodes=spec.curve_episodes,
    )
    return EvaluationOutput(spec.directory / EVALUATION_FILE, payload)


# --- selection -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SelectionInput:
    """The runs of a cell whose evaluations the selection summarizes, and the file it writes.

    :param runs: run directories, each holding ``evaluation.json``.
    """

    runs: tuple[Path, ...]
    path: Path


@dataclass(frozen=True)
class SelectionOutput:
    """The selection file and its rows (one per run: the policy each rule picks and its reported score)."""

    path: Path
    rows: tuple[dict[str, Any], ...]


def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def selection_done(spec: SelectionInput) -> bool:
    """The selection file parses and lists exactly these runs' current ``evaluation.json`` (by hash)."""
    try:
        written = read_json(spec.path)
        wanted = {run.name: _file_hash(run / EVALUATION_FILE) for run in spec.runs}
    except (OSError, json.JSONDecodeError):
        return False
    return {row["run"]: row["evaluation_sha256"] for row in written.get("rows", [])} == wanted


def published_default_pick(
    run: Path, record: dict[str, Any], evaluation: dict[str, Any]
) -> dict[str, Any] | None:
    """A baseline run's published-default candidate (:func:`~p3bench.baselines.config.default_candidate`) and its
    real score over all E episodes, chosen at no real-step cost; ``None`` for P3 or a pool without it."""
    algorithm = record.get("algorithm")
    if algorithm not in BASELINES:
        return None
    index = default_candidate(
        algorithm, (record.get("dataset") or {}).get("name") or "", read_json(run / POOL_FILE)["entries"]
    )
    if index is None:
        return None
    policy = evaluation["policies"][index]
    return {
        "policy": index,
        "score_mean": policy["score_mean"],
        "score_std": policy["score_std"],
        "selection_real_steps": 0,
    }


def selection_stage(spec: SelectionInput) -> SelectionOutput:
    """For every run: the policy that offline selection (FQE) picks, with held-out and online beside it, a
    baseline's published-default candidate, the pool's oracle best, and the real steps each rule spent
    choosing; written to ``spec.path``."""
    rows = []
    for run in spec.runs:
        evaluation = read_json(run / EVALUATION_FILE)
        record = read_json(run / RUN_RECORD)
        selections = evaluation["selections"]
        rows.append(
            {
                "run": run.name,
                "algorithm": record.get("algorithm"),
                "seed": record.get("seed"),
                "dataset": (record.get("dataset") or {}).get("name"),
                "pool_size": evaluation["pool_size"],
                "oracle_score": evaluation["pool"]["score_best"],
                **{
                    rule: {
                        key: selections[rule].get(key)
                        for key in ("policy", "score_mean", "score_std", "selection_real_steps")
                    }
                    for rule in SELECTION_RULES
                },
                "published_default": published_default_pick(run, record, evaluation),
                "evaluation_sha256": _file_hash(run / EVALUATION_FILE),
            }
        )
    write_json(spec.path, {"rules": list(SELECTION_RULES), "rows": rows})
    return SelectionOutput(spec.path, tuple(rows))


#: The chain, in order.
STAGES = (
    Stage("data", data_stage, data_done),
    Stage("model", model_stage, model_done),
    Stage(
        "learner",
        learner_stage,
        lambda spec: learner_done(
            spec.directory,
            learner_config(spec.algorithm, spec.data.name, spec.data.env, spec.preset, spec.overrides),
            spec.data.env,
        ),
    ),
    Stage("evaluation", evaluation_stage, evaluation_done),
    Stage("selection", selection_stage, selection_done),
)

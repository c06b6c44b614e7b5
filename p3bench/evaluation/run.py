"""``evaluate_run``: score a finished run's pool and write ``evaluation.json`` beside it.

Steps: every policy x E deterministic episodes in the real environment (:mod:`~p3bench.evaluation.real_env`);
online and held-out selection with their real-step cost (:mod:`~p3bench.evaluation.selection`); FQE on the
run's own dataset (Algorithm 3, :mod:`~p3bench.evaluation.fqe`) and its selection, which costs no real
steps; how well FQE ranks the pool against the real returns (Spearman rho, Kendall tau, regret@1); and the
hypervolume of the pool's model-estimated objective vectors (:mod:`~p3bench.evaluation.metrics`); and, when the
run kept learning-curve snapshots, their real scores in ``curves.json`` (:mod:`~p3bench.evaluation.curves`).

The "true value" of a policy, for the rank metrics and regret, is its mean undiscounted real return over all
E episodes (as in the paper's Fig. 5 and 6), while V_hat is FQE's discounted estimate: rank metrics compare
orders only, so the two scales need not agree.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
import time
from collections.abc import Callable
from functools import partial, wraps
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from p3bench.common.files import as_json_values, exclusive_lock, read_json, write_json
from p3bench.data.build import plan_build
from p3bench.data.dataset import OfflineDataset
from p3bench.data.names import parse_dataset_name
from p3bench.data.registry import dataset_path, load_dataset
from p3bench.dynamics.termination import inert_fields
from p3bench.dynamics.training import METADATA_FILE, committed_training
from p3bench.errors import P3BenchError
from p3bench.evaluation.curves import (
    CURVES_FILE,
    DEFAULT_CURVE_EPISODES,
    P3_UPDATE_UNIT,
    evaluate_curves,
    has_snapshots,
)
from p3bench.evaluation.estimators import (
    Estimator,
    canonical_spec,
    check_estimators,
    estimate_values,
    parse_estimator,
)
from p3bench.evaluation.fqe import FQEConfig, FQEResult, fitted_q_evaluation
from p3bench.evaluation.fqe import fqe_config as preset_config
from p3bench.evaluation.metrics import (
    agreement,
    finite_or_none,
    hypervolume_2d,
    range_flag,
    rank_correlations,
    regret_at_k,
)
from p3bench.evaluation.model_based import ensemble_directory, ensemble_overrides
from p3bench.evaluation.real_env import RealEvaluation, episode_seeds, evaluate_in_real_env
from p3bench.evaluation.selection import held_out_selection, offline_selection, online_selection
from p3bench.pools import FLAT_MLP_WEIGHTS, MODULE_WEIGHTS, POOL_FILE, load_pool_actor
from p3bench.runs import RUN_RECORD, config_differences, read_record
from p3bench.snapshots import SNAPSHOT_DIRECTORY
from p3bench.tasks import get_task

EVALUATION_FILE = "evaluation.json"
#: The real episodes of an evaluation that has not finished (killed during FQE or an estimator): a rerun with
#: the same pool and settings reuses them instead of spending the real steps again. Removed once
#: :data:`EVALUATION_FILE` is written.
REAL_EPISODES_FILE = "evaluation.real.json"


def run_dataset(directory: Path, record: dict[str, Any]) -> OfflineDataset:
    """The dataset the run learned from, found by name and size, and checked by its content hash."""
    info = record.get("dataset") or {}
    name, expected = info.get("name"), info.get("content_hash")
    if not name:
        raise P3BenchError(
            f"{directory / RUN_RECORD} names no dataset.", "evaluate a run made by 'p3bench run'."
        )
    sizes = [None] if "@" in name else [info.get("size"), None]
    for size in dict.fromkeys(sizes):  # the recorded size first, then the default build
        if dataset_path(name, size).exists():
            dataset = load_dataset(name, size=size)
            if not expected or dataset.content_hash() == expected:
                return dataset
    size = info.get("size")
    raise P3BenchError(
        f"The run's dataset '{name}' ({size} transitions, hash {str(expected)[:12]}) is not in the cache.",
        f"rebuild it with 'p3bench data build {name} --size {size}' (or re-import it), then evaluate again."
        if "@" not in name
        else f"re-import it with 'p3bench data import ... --name {parse_dataset_name(name).base}'.",
    )


def _check_pool(directory: Path) -> None:
    missing = [name for name in ("pool.json",) if not (directory / name).exists()]
    if missing:
        raise P3BenchError(
            f"Run {directory} has no pool ({' and '.join(missing)} missing): the run has not finished.",
            "finish it with 'p3bench run ... --resume' (same --algo, --dataset, --preset and --seed), "
            "then evaluate it again.",
        )


def _hypervolumes(entries: list[dict[str, Any]]) -> dict[str, Any]:
    """Hypervolume of the pool's normalized objectives above (0, 0), and of its raw objectives above the nadir.

    The normalized objectives are P3's own (each fixed per ES step by that step's population), so their
    hypervolume is a summary in P3's terms; the raw ``(J^r, J^u)`` with the pool's nadir as reference
    compares pools of one run only.
    """
    result: dict[str, Any] = {}
    for key, label in (("normalized_objectives", "normalized_objectives"), ("objectives", "objectives")):
        if not all(key in entry for entry in entries):
            result[label] = None
            continue
        points = np.array([entry[key] for entry in entries], dtype=np.float64)
        reference = np.zeros(2) if key == "normalized_objectives" else points.min(0)
        result[label] = {"reference": reference.tolist(), "value": hypervolume_2d(points, reference)}
    return result


#: The pool's files, and its learning-curve snapshots' (whatever kind of weights a learner stores).
POOL_FILES = (POOL_FILE, FLAT_MLP_WEIGHTS, MODULE_WEIGHTS)

#: Bumped when a change to the evaluation's code changes what it computes, so that no stored part is reused.
EVALUATION_VERSION = 1


def _pool_paths(directory: Path) -> list[Path]:
    folders = (directory, directory / SNAPSHOT_DIRECTORY)
    return [folder / name for folder in folders for name in POOL_FILES if (folder / name).exists()]


def pool_fingerprint(directory: Path) -> str:
    """SHA-256 of the pool's files and its snapshots' (``pool.json`` and the weights): an evaluation is reused
    only for this pool."""
    digest = hashlib.sha256()
    for path in _pool_paths(directory):
        digest.update(str(path.relative_to(directory)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


_IDENTITY = ("policy", "phase", "update", "reference")


@dataclasses.dataclass(frozen=True)
class _Previous:
    """What a stored ``evaluation.json`` of the same pool and settings lets a new evaluation skip."""

    real: RealEvaluation
    fqe: dict[str, Any] | None
    offline: dict[str, dict[str, Any]]
    curves: dict[str, Any] | None


def learner_model_seed(record: dict[str, Any], seed: int) -> int:
    """The seed a model-based estimator's ``model_seed_offset`` counts from when it scores this run's pool: the
    seed of the learner's own ensemble (its record's ``model.seed``, else the run's seed), so that offset 1 is
    never the learner's own ensemble whatever ``--seed`` the evaluation uses; ``seed`` for a record without one."""
    model = record.get("model") or {}
    for value in (model.get("seed"), record.get("seed")):
        if value is not None:
            return int(value)
    return seed


def _check_own_ensemble(
    estimators: list[Estimator], record: dict[str, Any], dataset: OfflineDataset, model_seed: int
) -> None:
    """A model-based estimator with seed offset 0 means "the learner's own ensemble" (``model-heldout``): it
    must find the model the run's record names, or it would train another one (core-hours) and call it that."""
    learned = (record.get("model") or {}).get("directory")
    if not learned:
        return
    for estimator in estimators:
        config = estimator.config
        if estimator.family != "model" or getattr(config, "model_seed_offset", 1) != 0:
            continue
        wanted = ensemble_directory(dataset, config, model_seed)
        if wanted.name != Path(learned).name:
            source = (
                read_json(Path(learned) / "metadata.json")
                if (Path(learned) / "metadata.json").exists()
                else {}
            )
            fields = source.get("config") or {}
            settings = [f"model_max_epochs={fields['max_epochs']}"] if fields.get("max_epochs") else []
            if fields.get("training_precision", "float32") != "float32":
                settings.append(f"model_precision={fields['training_precision']}")
            hint = (
                f"add {','.join(settings)} to the spec"
                if settings
                else "match the run's model preset and caps"
            )
            raise P3BenchError(
                f"Estimator '{estimator.spec}' would roll out in {wanted.name}, not the run's own ensemble "
                f"{Path(learned).name}.",
                f"{hint}, or use model_seed_offset=1 for an ensemble of another seed.",
            )


def _stored_estimate(stored: dict[str, Any], estimator: Estimator, env: str | None) -> dict[str, Any] | None:
    """The stored estimate of the same computation as ``estimator``: under its own spec, else under any spec
    with the same canonical name (:func:`~p3bench.evaluation.estimators.canonical_spec`: ``model-heldout`` of
    a pre-clip evaluation is ``model-heldout:clip_observations=false`` asked for now)."""
    if estimator.spec in stored:
        return stored[estimator.spec]
    wanted = canonical_spec(estimator.spec, None, env)
    return next(
        (entry for spec, entry in stored.items() if canonical_spec(spec, entry.get("config"), env) == wanted),
        None,
    )


def _same_estimate(
    kept: dict[str, Any],
    estimator: Estimator,
    dataset: OfflineDataset | None,
    model_seed: int,
    env: str | None = None,
) -> bool:
    """A stored estimate is what this estimator would compute now: the same config
    (:func:`~p3bench.runs.config_differences`; on ``env``, fields that change nothing there are not compared:
    :func:`~p3bench.dynamics.termination.inert_fields`), finite values, and for a model-based one the same
    ensemble (a preset's meaning can change, e.g. its holdout; not compared without ``dataset``)."""
    differences = config_differences(kept.get("config") or {}, estimator.config, ignore=inert_fields(env))
    if differences or None in kept.get("values", [None]):
        return False
    if estimator.family == "model" and dataset is not None:
        # the directory's name (<dataset>-<key>: content, config, seed) is the ensemble; its root is the machine's
        stored = Path(str(kept.get("model_directory") or "")).name
        return stored == ensemble_directory(dataset, estimator.config, model_seed).name
    return True


def estimates_current(
    stored: dict[str, Any],
    specs: tuple[str, ...],
    env: str | None,
    dataset: OfflineDataset | None = None,
    model_seed: int = 0,
) -> bool:
    """Every spec has a stored estimate (``evaluation.json``'s ``offline``) of the computation it names now:
    what :func:`evaluate_run` would reuse rather than recompute. A name alone is not enough: ``model-heldout``
    stored before the observation clip is another computation than ``model-heldout`` today."""
    for spec in specs:
        try:
            estimator = parse_estimator(spec)
        except P3BenchError:
            return False
        kept = _stored_estimate(stored, estimator, env)
        if kept is None or not _same_estimate(kept, estimator, dataset, model_seed, env):
            return False
    return True


def _carried_estimates(
    stored: dict[str, dict[str, Any]],
    asked: list[Estimator],
    dataset: OfflineDataset,
    model_seed: int,
    env: str,
    gamma: float,
    progress: bool,
) -> list[Estimator]:
    """The stored estimates (of an evaluation whose real episodes are reused) that ``--estimators`` does not
    name, as estimators to keep: adding one estimator keeps the others.

    A stored spec whose meaning has changed since (``model-heldout`` before the observation clip) is kept under
    the canonical spec of what it computed (:func:`~p3bench.evaluation.estimators.canonical_spec`:
    ``model-heldout:clip_observations=false``), so that evidence is never lost by adding an estimator. One that
    no longer holds under either name (another ensemble, a non-finite value, a spec no longer understood) is
    dropped, and said so."""
    asked_names = {canonical_spec(estimator.spec, None, env) for estimator in asked}
    kept, dropped = [], []
    for spec, entry in stored.items():
        computed = canonical_spec(spec, entry.get("config"), env)
        if computed in asked_names:
            continue
        estimator = None
        for name in dict.fromkeys((spec, computed)):
            try:
                (candidate,) = check_estimators([name], gamma=gamma, undiscounted=True)
            except P3BenchError:
                continue
            if _same_estimate(entry, candidate, dataset, model_seed, env):
                estimator = candidate
                break
        if estimator is None:
            dropped.append(spec)
        elif all(other.spec != estimator.spec for other in kept):
            kept.append(estimator)
    if progress and (kept or dropped):
        print(
            f"p3bench: kept {len(kept)} stored estimate(s) not named by --estimators"
            + (f"; dropped {len(dropped)} that no longer hold: {', '.join(dropped)}" if dropped else ""),
            file=sys.stderr,
        )
    return kept


def _nan_for_none(values: list[Any]) -> np.ndarray:
    return np.array([np.nan if value is None else value for value in values], dtype=np.float64)


def _previous_evaluation(
    directory: Path,
    entries: list[dict[str, Any]],
    env: str,
    dataset_hash: str,
    episodes: int,
    selection_episodes: int,
    seed: int,
    config: FQEConfig,
    fingerprint: str,
    name: str = EVALUATION_FILE,
) -> _Previous | None:
    """The parts of the stored evaluation that a new one with these settings would recompute identically.

    The real episodes are reused when the pool (its files' hash; for a file written before the hash was
    stored: the same policies, and an evaluation newer than the weights), E, K, the seed, the dataset and the
    discount are the same; FQE's values also need the same FQE config; an offline estimator's values the same
    spec and config; the curves the same episodes per snapshot (and ``curves.json`` still there). ``name``
    :data:`REAL_EPISODES_FILE` reads the real episodes of an unfinished evaluation, which hold nothing else.
    """
    path = directory / name
    if not path.exists():
        return None
    try:
        before = read_json(path)
    except (OSError, ValueError):  # unreadable: computed afresh and overwritten
        return None
    if not isinstance(before, dict) or before.get("evaluation_version", 1) != EVALUATION_VERSION:
        return None
    if before.get("episode_seeds") is not None and list(before["episode_seeds"]) != list(
        episode_seeds(seed, episodes)
    ):
        return None
    settings = (
        before.get("episodes"),
        before.get("selection_episodes"),
        before.get("seed"),
        (before.get("dataset") or {}).get("content_hash"),
        before.get("pool_size"),
        before.get("discount"),
        before.get("env"),
    )
    if settings != (episodes, selection_episodes, seed, dataset_hash, len(entries), config.gamma, env):
        return None
    policies = before.get("policies") or []
    if before.get("pool_sha256") is not None:
        if before["pool_sha256"] != fingerprint:
            return None
    else:
        weights = _pool_paths(directory)
        same_policies = len(policies) == len(entries) and all(
            {key: old.get(key) for key in _IDENTITY} == {key: new.get(key) for key in _IDENTITY}
            for old, new in zip(policies, entries, strict=True)
        )
        newer_pool = any(file.stat().st_mtime > path.stat().st_mtime for file in weights)
        if not same_policies or newer_pool:
            return None
    if any(policy.get("discounted_returns") is None for policy in policies):
        return None
    lengths = np.array([policy["lengths"] for policy in policies], dtype=np.int64)
    stored_terminated = [policy.get("terminated") for policy in policies]
    real = RealEvaluation(
        env=env,
        returns=np.array([policy["returns"] for policy in policies], dtype=np.float64),
        lengths=lengths,
        # older files did not store it (nothing reads it but the file): an episode shorter than the task's time
        # limit ended by termination; one that terminated exactly at the limit is counted as truncated
        terminated=np.array(stored_terminated, dtype=bool)
        if all(value is not None for value in stored_terminated)
        else lengths < gym.spec(get_task(env).gym_id).max_episode_steps,
        seeds=episode_seeds(seed, episodes),
        wall_seconds=float(before["real_environment"]["wall_seconds"]),
        startup_seconds=0.0,
        workers=int(before["real_environment"]["workers"]),
        discounted_returns=np.array([policy["discounted_returns"] for policy in policies], dtype=np.float64),
        discount=config.gamma,
    )
    fqe = before.get("fqe")
    # a value stored as null (non-finite) would come back as NaN and could move the pick: recomputed instead
    if not fqe or fqe.get("config") != as_json_values(config.as_dict()) or None in fqe.get("values", [None]):
        fqe = None
    else:
        fqe = {**fqe, "final_loss": [policy.get("fqe_final_loss") for policy in policies]}
    curves = before.get("curves")
    return _Previous(real, fqe, dict(before.get("offline") or {}), curves)


def check_episodes(episodes: int, selection_episodes: int) -> None:
    """Held-out selection chooses on K episodes and reports E - K fresh ones: ``E >= 2`` and ``1 <= K < E``
    (checked by ``p3bench run`` before training, so a bad value never costs a run)."""
    if episodes < 2 or not 1 <= selection_episodes < episodes:
        raise P3BenchError(
            f"Evaluation needs E >= 2 episodes and 1 <= K < E selection episodes; got --episodes {episodes}, "
            f"--selection-episodes {selection_episodes}.",
            "pass e.g. --episodes 10 --selection-episodes 3.",
        )


def _one_evaluation_at_a_time(function: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
    """Run ``function(directory, ...)`` holding the run's evaluation lock (:func:`~p3bench.common.files.
    exclusive_lock`): two evaluations of one run at once would each write back what it had read, and the later
    would drop the estimates the other added (two queues scoring one pool, seen in session 33's plan)."""

    @wraps(function)
    def locked(directory: str | Path, *arguments: Any, **settings: Any) -> dict[str, Any]:
        with exclusive_lock(directory, "evaluation"):
            return function(directory, *arguments, **settings)

    return locked


def _say_if_it_trains(
    estimator: Estimator, dataset: OfflineDataset, model_seed: int, name: str | None
) -> None:
    """Say on stderr that a model-based estimator trains its ensemble before it estimates anything: a missing
    ensemble is trained to the preset's stopping rule (hours for ``paper``) inside this evaluation."""
    if estimator.family != "model":
        return
    directory = ensemble_directory(dataset, estimator.config, model_seed)
    committed = committed_training(directory)
    if (directory / METADATA_FILE).exists() or (
        committed is not None and (committed / METADATA_FILE).exists()
    ):
        return
    config = estimator.config
    seed = model_seed + config.model_seed_offset
    options = f"--preset {config.model_preset} --seed {seed}"
    try:  # a dataset of another size than the name's default is another dataset, and another ensemble
        if name is not None and plan_build(name).size != len(dataset):
            options += f" --size {len(dataset)}"
    except P3BenchError:  # a joined or imported dataset: no default size to differ from
        pass
    caps = ensemble_overrides(config)
    if "max_epochs" in caps:
        options += f" --model-max-epochs {caps['max_epochs']}"
    if "training_precision" in caps:
        options += f" --model-precision {caps['training_precision']}"
    print(
        f"p3bench: '{estimator.spec}' first trains its ensemble ({config.model_preset} preset, seed {seed}), "
        f"which is not trained here{' (continuing ' + str(committed) + ')' if committed else ''}: to early "
        f"stopping that takes hours on one core; `p3bench model train --dataset {name or 'DATASET'} "
        f"{options}` trains it on its own",
        file=sys.stderr,
    )


@_one_evaluation_at_a_time
def evaluate_run(
    directory: str | Path,
    episodes: int = 10,
    selection_episodes: int = 3,
    fqe_config: FQEConfig | str = "paper",
    device: str | torch.device = "cpu",
    seed: int = 0,
    workers: int | None = None,
    dataset: OfflineDataset | None = None,
    progress: bool = True,
    estimators: tuple[str, ...] = (),
    curve_episodes: int = DEFAULT_CURVE_EPISODES,
    fresh: bool = False,
) -> dict[str, Any]:
    """Score a run's pool (real env, selections, FQE, metrics) and write ``evaluation.json`` atomically.

    :param directory: the run directory (holding ``run.json``, ``pool.pt`` and ``pool.json``).
    :param episodes: E, real episodes per policy.
    :param selection_episodes: K, the episodes held-out selection chooses on (``1 <= K < E``).
    :param fqe_config: an :class:`~p3bench.evaluation.fqe.FQEConfig` or a preset name (``paper``, ``quick``).
    :param device: where the policy forwards and FQE run (MuJoCo always runs on the CPU).
    :param seed: seeds the episodes' reset seeds, FQE's and the estimators' random numbers. A model-based
        estimator's ensemble seed counts from the learner's ensemble seed instead (:func:`learner_model_seed`).
    :param workers: MuJoCo worker processes (default: both cores).
    :param dataset: the dataset for FQE (default: the run's, from ``run.json``).
    :param estimators: further off-policy estimators (:mod:`~p3bench.evaluation.estimators` specs, e.g.
        ``lstdq``), each with its own offline pick (0 real steps) and agreement, stored under ``offline``.
    :param curve_episodes: real episodes per learning-curve snapshot, written to ``curves.json`` first (0: the
        snapshots are not scored); ``evaluation.json`` says how many under ``curves``.
    :param fresh: recompute everything; by default the parts of a stored ``evaluation.json`` of the same pool
        and settings are reused (its real episodes, FQE, each estimator already run, the curves), so adding an
        estimator to a scored pool costs that estimator alone; ``reused`` in the file says which parts were.
    :return: what was written to ``evaluation.json``.
    """
    directory = Path(directory)
    _check_pool(directory)
    config = preset_config(fqe_config) if isinstance(fqe_config, str) else fqe_config
    check_episodes(episodes, selection_episodes)
    if curve_episodes < 0:
        raise P3BenchError(
            f"--curve-episodes must be >= 0, got {curve_episodes}.", "pass e.g. 5, or 0 to skip the curves."
        )
    # FQE's gamma for all, or gamma 1 (the undiscounted return: the truth a pool is ranked by)
    extra = check_estimators(list(estimators), gamma=config.gamma, undiscounted=True)
    record = read_record(directory) if (directory / RUN_RECORD).exists() else {}
    if dataset is None:
        dataset = run_dataset(directory, record)
    dataset_name = (record.get("dataset") or {}).get("name")
    env = dataset.metadata.get("env") or (parse_dataset_name(dataset_name).env if dataset_name else None)
    if env is None:
        raise P3BenchError(f"Cannot tell the environment of run {directory}.", "pass a dataset with an env.")
    task = get_task(env)
    model_seed = learner_model_seed(record, seed)
    _check_own_ensemble(extra, record, dataset, model_seed)
    actor, entries = load_pool_actor(directory, device)
    if actor.policy_count == 0:
        raise P3BenchError(f"Run {directory} has an empty pool.", "rerun it: the learner stored no policies.")
    try:
        probe = actor.act(
            torch.zeros(1, dtype=torch.long), torch.zeros(1, task.observation_dim, device=actor.device)
        )
    except RuntimeError:  # a matrix-shape mismatch: the policies take another observation size
        probe = None
    if probe is None or probe.shape[-1] != task.action_dim:
        raise P3BenchError(
            f"The pool's policies do not map {task.gym_id}'s {task.observation_dim} observations to its "
            f"{task.action_dim} actions.",
            "evaluate the pool on the environment it was trained for.",
        )
    started = time.perf_counter()
    fingerprint = pool_fingerprint(directory)
    dataset_hash = dataset.content_hash()  # hashes every array: once per evaluation
    previous = None
    if not fresh:
        stored_evaluation = partial(
            _previous_evaluation,
            directory,
            entries,
            task.name,
            dataset_hash,
            episodes,
            selection_episodes,
            seed,
            config,
            fingerprint,
        )
        # a finished evaluation, else the real episodes of one that was killed
        previous = stored_evaluation(EVALUATION_FILE) or stored_evaluation(REAL_EPISODES_FILE)
    reused: dict[str, Any] = {
        "real_environment": previous is not None,
        "fqe": False,
        "offline": [],
        "curves": False,
    }
    if previous is not None:
        real = previous.real
        extra += _carried_estimates(
            previous.offline, extra, dataset, model_seed, task.name, config.gamma, progress
        )
        if progress:
            print(
                f"p3bench: reusing the stored real episodes (and what else matches) in {directory}; "
                "--fresh recomputes them",
                file=sys.stderr,
            )
    else:
        real = evaluate_in_real_env(
            env, actor, episodes, seed=seed, workers=workers, progress=progress, discount=config.gamma
        )
    real_part = _real_episodes_payload(real, task.name, dataset_hash, fingerprint, selection_episodes, seed)
    if previous is None:
        # the real steps are the dear part: kept at once, so a run killed during FQE or an estimator keeps them
        write_json(directory / REAL_EPISODES_FILE, real_part)
    if previous is not None and previous.fqe is not None:
        stored = previous.fqe
        fqe_values, fqe_final_loss = _nan_for_none(stored["values"]), _nan_for_none(stored["final_loss"])
        fqe_history, fqe_states, fqe_wall = (
            stored["loss_history"],
            stored["initial_states"],
            stored["wall_seconds"],
        )
        reused["fqe"] = True
    else:
        estimate: FQEResult = fitted_q_evaluation(
            dataset, actor, config, device=device, seed=seed, progress=progress
        )
        fqe_values, fqe_final_loss = estimate.values, estimate.final_loss
        fqe_history, fqe_states, fqe_wall = (
            estimate.loss_history,
            estimate.initial_states,
            estimate.wall_seconds,
        )

    truths = real.returns.mean(1)
    assert real.discounted_returns is not None
    discounted_truths = real.discounted_returns.mean(1)
    summary = real.summary()
    selections = {
        "online": online_selection(real).as_dict(),
        "held_out": held_out_selection(real, selection_episodes).as_dict(),
        "fqe": offline_selection(real, fqe_values, "fqe").as_dict(),
    }
    correlations = rank_correlations(fqe_values, truths)
    metrics = {
        "true_value": "mean undiscounted real return over all episodes",
        "spearman_rho": finite_or_none(correlations["spearman_rho"]),
        "kendall_tau": finite_or_none(correlations["kendall_tau"]),
        "regret_at_1": finite_or_none(regret_at_k(fqe_values, truths, 1, "best")),
        "regret_at_1_range": finite_or_none(regret_at_k(fqe_values, truths, 1, "range")),
        # against what FQE estimates: the discounted return at its gamma (issue 14: both are reported)
        "discounted": agreement(fqe_values, discounted_truths, truths),
    }
    offline: dict[str, Any] = {}
    for estimator in extra:
        kept = _stored_estimate(previous.offline, estimator, task.name) if previous is not None else None
        if kept is not None and _same_estimate(kept, estimator, dataset, model_seed, task.name):
            entry, values = dict(kept), _nan_for_none(kept["values"])
            reused["offline"].append(estimator.spec)
        else:
            if progress:
                _say_if_it_trains(estimator, dataset, model_seed, dataset_name)
            other = estimate_values(
                estimator, dataset, actor, seed=seed, progress=progress, env=task.name, model_seed=model_seed
            )
            entry, values = other.as_dict(), other.values
        selections[f"offline:{estimator.spec}"] = offline_selection(real, values, estimator.spec).as_dict()
        # an undiscounted estimator's own truth is the undiscounted return
        own_truths = truths if estimator.gamma == 1.0 else discounted_truths
        if estimator.family == "fqe" and "outside_range" not in entry:  # kept from before the flag existed
            entry = {**entry, **range_flag(values, dataset.rewards, estimator.gamma)}
        offline[estimator.spec] = {**entry, "agreement": agreement(values, own_truths, truths)}
    policies = [
        {
            "index": index,
            **{key: entry[key] for key in ("policy", "phase", "update", "reference") if key in entry},
            **real_part["policies"][index],
            "scores": real.scores[index].tolist(),
            "return_mean": float(summary["return_mean"][index]),
            "score_mean": float(summary["score_mean"][index]),
            "score_std": float(summary["score_std"][index]),
            "fqe_value": finite_or_none(float(fqe_values[index])),
            "fqe_final_loss": finite_or_none(float(fqe_final_loss[index])),
        }
        for index, entry in enumerate(entries)
    ]
    curves = None
    kept_curves = previous.curves if previous is not None else None
    if (
        curve_episodes
        and kept_curves
        and kept_curves.get("episodes") == curve_episodes
        and has_snapshots(directory)
        and (directory / CURVES_FILE).exists()
    ):
        curves, reused["curves"] = kept_curves, True
    elif curve_episodes and has_snapshots(directory):
        unit = (record.get("budget") or {}).get("unit") or P3_UPDATE_UNIT
        written = evaluate_curves(directory, env, unit, curve_episodes, seed, device, workers, progress)
        if written is not None:
            curves = {
                "file": CURVES_FILE,
                "episodes": curve_episodes,
                "snapshots": len(written["snapshots"]),
                "wall_seconds": written["wall_seconds"],
            }
    payload = {
        **real_part,
        "run": directory.name,
        "gym_id": task.gym_id,
        "dataset": {"name": dataset_name, "content_hash": dataset_hash, "size": len(dataset)},
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "policies": policies,
        "pool": {
            "score_mean": float(summary["score_mean"].mean()),
            "score_best": float(summary["score_mean"].max()),
            "score_worst": float(summary["score_mean"].min()),
        },
        "real_environment": {
            "real_steps": real.real_steps,
            "wall_seconds": real.wall_seconds,
            "workers": real.workers,
            "deterministic_actions": True,
        },
        "selections": selections,
        "fqe": {
            "config": config.as_dict(),
            "values": [finite_or_none(float(value)) for value in fqe_values],
            "initial_states": fqe_states,
            "loss_history": fqe_history,
            "wall_seconds": fqe_wall,
            **range_flag(fqe_values, dataset.rewards, config.gamma),
        },
        "metrics": metrics,
        "offline": offline,
        "hypervolume": _hypervolumes(entries),
        "curves": curves,
        # parts taken from the evaluation.json this one replaces (same pool and settings); their wall seconds
        # below are those of the evaluation that computed them
        "reused": reused,
        "wall_seconds": {
            "real_environment": real.wall_seconds,
            "fqe": fqe_wall,
            **{f"offline:{spec}": entry["wall_seconds"] for spec, entry in offline.items()},
            **({"curves": curves["wall_seconds"]} if curves else {}),
            "total": time.perf_counter() - started,
        },
    }
    write_json(directory / EVALUATION_FILE, payload)
    (directory / REAL_EPISODES_FILE).unlink(missing_ok=True)
    return payload


def _real_episodes_payload(
    real: RealEvaluation, env: str, dataset_hash: str, fingerprint: str, selection_episodes: int, seed: int
) -> dict[str, Any]:
    """The settings and real episodes of an evaluation, in ``evaluation.json``'s layout: alone, they are
    :data:`REAL_EPISODES_FILE` (so :func:`_previous_evaluation` reads either); ``evaluation.json`` adds the rest."""
    assert real.discounted_returns is not None
    return {
        "env": env,
        "dataset": {"content_hash": dataset_hash},
        "pool_size": int(real.returns.shape[0]),
        "pool_sha256": fingerprint,
        "evaluation_version": EVALUATION_VERSION,
        "episodes": int(real.returns.shape[1]),
        "selection_episodes": selection_episodes,
        "seed": seed,
        "episode_seeds": real.seeds.tolist(),
        "discount": real.discount,
        "policies": [
            {
                "returns": real.returns[index].tolist(),
                "discounted_returns": real.discounted_returns[index].tolist(),
                "lengths": real.lengths[index].tolist(),
                "terminated": real.terminated[index].tolist(),
            }
            for index in range(real.returns.shape[0])
        ],
        "real_environment": {"wall_seconds": real.wall_seconds, "workers": real.workers},
    }

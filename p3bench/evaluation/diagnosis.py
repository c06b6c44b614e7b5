"""``p3bench diagnose``: does a P3 pool exploit its model? (issue 15, item 2)

For a stored P3 run (``run.json``, ``pool.json``, ``pool.pt``; ``evaluation.json`` when scored) and the dynamics
model its record names, for the behaviour-cloned start (A.6 (1)) and every chosen pool policy:

- **in the model**: ``J^r`` and ``J^u`` of Eq. (4), the mean over ``model_rollouts`` rollouts of the policy's own
  parameters (no ES perturbation) from the dataset's initial states, horizon ``H`` and ``kappa`` as the run used,
  by P3's own rollout code (:func:`p3bench.p3.objectives.rollout_objectives`). Every policy faces the same
  rollouts' random numbers (start states, elite choices, noise: common random numbers), so that differences
  between policies are the policies';
- **in MuJoCo**: ``episodes`` real episodes per policy, recorded (:func:`~p3bench.evaluation.real_env
  .evaluate_in_real_env` with ``record=True``), with the run's evaluation seed when it has one, so that the
  recorded episodes are the first evaluated ones (checked). The real return and D4RL normalized score are
  ``evaluation.json``'s mean over its E episodes where the run was scored (pool policies), else the recorded
  episodes' mean (the start, unscored runs);
- **the model along the policy's own real trajectories** (:mod:`p3bench.dynamics.card`, the model card's
  functions on the recorded episodes): the one-step error of the elites' mean prediction (next state as the
  MSE over the training data's ``Var(s_j)``, the unit of the card's ``E(h)``; the reward error; the MSE in
  the model's standardized target units, the unit of the card's holdout MSE), the h-step open-loop error
  ``E(h)`` and summed-reward error from real states with the real actions, the model's uncertainty ``u`` and
  Spearman(u, error) per transition;
- **the gap** ``J^r - real return``, the real return over the run's horizon H (the whole episode when H is
  the time limit, as in the paper preset; else the recorded episodes' first H steps): a pool whose gaps grow
  where the model's errors along its own trajectories grow, while the start's stay small, is exploiting the
  model.

The same error measures along the behaviour data itself (``reference``) give the scale of the model's error
where it was trained. The start: ``pool.pt``'s ``start_parameters`` (stored by runs since this tool), else the
pool's guided-candidate start entry, else fitted again from the run's seed and config
(:meth:`~p3bench.p3.algorithm.ParetoPolicyPool.behavior_cloned_start`); ``start.source`` says which.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from p3bench.common.files import read_json
from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.card import (
    HORIZONS,
    OPEN_LOOP_STARTS,
    holdout_mse_per_dimension,
    open_loop_error,
    open_loop_starts,
    prediction_errors,
    state_variance,
)
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.dynamics.termination import ClipFunction, clip_function, termination_function
from p3bench.dynamics.training import (
    METADATA_FILE,
    MODEL_FILE,
    load_model,
    transition_arrays,
    uncertainty_error_spearman,
)
from p3bench.errors import P3BenchError
from p3bench.evaluation.metrics import finite_or_none, rank_correlations
from p3bench.evaluation.real_env import RealEvaluation, evaluate_in_real_env
from p3bench.evaluation.run import EVALUATION_FILE, run_dataset
from p3bench.p3.algorithm import ParetoPolicyPool
from p3bench.p3.config import P3Config, variant_suffix
from p3bench.p3.objectives import ModelRandomness, rollout_objectives
from p3bench.p3.policy import BatchedPolicy
from p3bench.p3.pool import load_pool, load_start_parameters
from p3bench.pools import PoolActor, check_pool_weights, pool_kind
from p3bench.runs import read_record, resolve_run, run_model_candidates
from p3bench.tasks import Task, get_task, normalized_score

#: Version of the JSON layout written by :func:`diagnose_runs`.
FORMAT_VERSION = 1
#: At most this many transitions (a seeded sample) for the one-step error of a policy or of the data.
ONE_STEP_ROWS = 4096
#: Policies per batch of model rollouts (bounds the batch at ``POLICIES_PER_BATCH x model_rollouts`` lanes).
POLICIES_PER_BATCH = 32
#: Where the start sits among a run's diagnosed policies.
START = "start"
POOL = "pool"


@dataclass(frozen=True)
class DiagnosisConfig:
    """What :func:`diagnose_runs` measures and how much it spends (checked on construction).

    :param episodes: real episodes recorded per policy (the trajectories the model is checked along).
    :param horizons: the open-loop horizons h (issue 15: 1, 5, 25, 100).
    :param model_rollouts: model rollouts per policy for ``J^r`` and ``J^u``.
    :param open_loop_starts: at most this many start states per policy and horizon (a seeded sample).
    :param policies: pool indices to diagnose (default: every ``every``-th, from 0).
    :param every: diagnose pool indices 0, K, 2K, ...; 1 (default) is the whole pool.
    :param seed: the real episodes' seed (default: the run's evaluation seed, else 0); also seeds the model
        rollouts and the samples of starts and transitions.
    :param workers: MuJoCo worker processes (default: both cores).
    :param device: where the model and the policies run.
    """

    episodes: int = 3
    horizons: tuple[int, ...] = HORIZONS
    model_rollouts: int = 10
    open_loop_starts: int = OPEN_LOOP_STARTS
    policies: tuple[int, ...] | None = None
    every: int = 1
    seed: int | None = None
    workers: int | None = None
    device: str = "cpu"

    def __post_init__(self) -> None:
        counts = {
            "--episodes": self.episodes,
            "--model-rollouts": self.model_rollouts,
            "--open-loop-starts": self.open_loop_starts,
            "--every": self.every,
        }
        for flag, value in counts.items():
            if not isinstance(value, int) or value < 1:
                raise P3BenchError(
                    f"{flag} must be a whole number >= 1, got {value!r}.", f"pass e.g. {flag} 3."
                )
        if not self.horizons or any(not isinstance(h, int) or h < 1 for h in self.horizons):
            raise P3BenchError(
                f"--horizons must be whole numbers >= 1, got {list(self.horizons)}.", "pass e.g. 1,5,25,100."
            )
        if len(set(self.horizons)) != len(self.horizons):
            raise P3BenchError(f"--horizons names a horizon twice: {list(self.horizons)}.", "list each once.")
        if self.policies is not None:
            if self.every != 1:
                raise P3BenchError("--policies and --every cannot be combined.", "pass one of them.")
            if not self.policies or any(not isinstance(i, int) or i < 0 for i in self.policies):
                raise P3BenchError(
                    f"--policies must be pool indices >= 0, got {list(self.policies)}.", "pass e.g. 0,10,20."
                )
        if self.seed is not None and (not isinstance(self.seed, int) or self.seed < 0):
            raise P3BenchError(
                f"--seed must be a whole number >= 0, got {self.seed!r}.", "pass e.g. --seed 0."
            )

    def as_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class PreparedRun:
    """A run with everything it needs loaded and checked, before any measurement starts.

    :param indices: the pool indices to diagnose, in order.
    :param time_limit: the environment's episode length limit (Gymnasium's ``max_episode_steps``).
    :param evaluation: ``evaluation.json`` when it belongs to this pool, else ``None`` (``evaluation_note`` says
        why).
    """

    directory: Path
    record: dict[str, Any]
    config: P3Config
    task: Task
    dataset: OfflineDataset
    model: ProbabilisticEnsemble
    model_directory: Path
    model_metadata: dict[str, Any]
    parameters: torch.Tensor
    policy: BatchedPolicy
    entries: list[dict[str, Any]]
    indices: tuple[int, ...]
    evaluation: dict[str, Any] | None
    evaluation_note: str
    seed: int
    time_limit: int


def _run_config(directory: Path, record: dict[str, Any]) -> P3Config:
    try:
        return P3Config.from_dict(record["config"])
    except (KeyError, TypeError, P3BenchError) as error:
        raise P3BenchError(
            f"Run {directory.name}'s record holds no P3 config that this version reads ({error}).",
            "diagnose a run made by 'p3bench run --algo p3' or '--algo scalarized'.",
        ) from None


def _run_model(
    directory: Path, record: dict[str, Any], task: Task, dataset: OfflineDataset, device: str
) -> tuple[ProbabilisticEnsemble, Path, dict[str, Any]]:
    """The run's dynamics model, checked against the record's key, or a one-line error with the command that
    trains it."""
    candidates = run_model_candidates(record)
    info = record.get("model") or {}
    for candidate in candidates:
        if (candidate / METADATA_FILE).exists() and (candidate / MODEL_FILE).exists():
            trained = load_model(candidate, device, dataset)
            recorded_key, key = info.get("key"), trained.metadata.get("key")
            if recorded_key and key and recorded_key != key:
                raise P3BenchError(
                    f"The model at {candidate} (key {key[:16]}) is not run {directory.name}'s (key "
                    f"{recorded_key[:16]}).",
                    "retrain the run's model (same dataset, preset, seed and caps) or rerun the learner.",
                )
            return trained.model, candidate, trained.metadata
    dataset_info = record.get("dataset") or {}
    raise P3BenchError(
        f"Run {directory.name}'s dynamics model is not on this machine (looked in "
        f"{', '.join(map(str, candidates)) or 'nothing: the record names no model'}).",
        f"train it with 'p3bench model train --dataset {dataset_info.get('name')} --size "
        f"{dataset_info.get('size')} --preset {record.get('preset')} --seed {info.get('seed', 0)}' (with the "
        "run's --model-max-epochs, if it had one).",
    )


def _chosen_indices(directory: Path, pool_size: int, config: DiagnosisConfig) -> tuple[int, ...]:
    if config.policies is None:
        return tuple(range(0, pool_size, config.every))
    outside = [index for index in config.policies if index >= pool_size]
    if outside:
        raise P3BenchError(
            f"--policies {','.join(map(str, outside))} is outside run {directory.name}'s pool of {pool_size}.",
            f"pass indices between 0 and {pool_size - 1}.",
        )
    return tuple(config.policies)


def _evaluation(directory: Path, pool_size: int) -> tuple[dict[str, Any] | None, str]:
    path = directory / EVALUATION_FILE
    if not path.exists():
        return None, "the run has no evaluation.json: real returns are the recorded episodes'"
    evaluation = read_json(path)
    if evaluation.get("run") != directory.name or evaluation.get("pool_size") != pool_size:
        return None, "evaluation.json belongs to another pool (its run or size differ): not used"
    return evaluation, f"evaluation.json: {evaluation['episodes']} episodes per pool policy"


def prepare_run(
    reference: str | Path,
    config: DiagnosisConfig,
    datasets: dict[str, OfflineDataset] | None = None,
) -> PreparedRun:
    """Resolve and check one run (pool, weights, record, dataset, model, indices) before any measurement.

    :param datasets: loaded datasets by content hash, shared between the runs of one command.
    :raises P3BenchError: one line naming what is missing or wrong and the fix.
    """
    directory = resolve_run(str(reference))
    check_pool_weights(directory)
    record = read_record(directory)
    kind = pool_kind(directory)
    if kind != "flat_mlp":
        raise P3BenchError(
            f"Run {directory.name} is a {record.get('algorithm', kind)} run (a '{kind}' pool): the diagnosis "
            "measures P3 pools against their behaviour-cloned start.",
            "pass a run of 'p3bench run --algo p3' or '--algo scalarized'.",
        )
    run_config = _run_config(directory, record)
    dataset_name = (record.get("dataset") or {}).get("name") or ""
    task = get_task(dataset_name.split("-")[0])
    limit = gym.spec(task.gym_id).max_episode_steps
    if max(config.horizons) > limit:
        raise P3BenchError(
            f"--horizons {max(config.horizons)} is longer than {task.gym_id}'s episodes ({limit} steps).",
            f"pass horizons up to {limit}.",
        )
    content_hash = (record.get("dataset") or {}).get("content_hash")
    datasets = {} if datasets is None else datasets
    dataset = datasets.get(content_hash) if content_hash else None
    if dataset is None:
        dataset = run_dataset(directory, record)
        datasets[dataset.content_hash()] = dataset
    model, model_directory, model_metadata = _run_model(directory, record, task, dataset, config.device)
    parameters, shape, mean, std, entries = load_pool(directory)
    if (shape.observation_dim, shape.action_dim) != (task.observation_dim, task.action_dim):
        raise P3BenchError(
            f"Run {directory.name}'s policies map {shape.observation_dim} observations to {shape.action_dim} "
            f"actions, not {task.gym_id}'s {task.observation_dim} to {task.action_dim}.",
            "diagnose the pool on the environment it was trained for.",
        )
    evaluation, note = _evaluation(directory, len(entries))
    if config.seed is not None:
        seed = config.seed
    else:
        seed = int(evaluation["seed"]) if evaluation is not None else 0
    return PreparedRun(
        directory=directory,
        record=record,
        config=run_config,
        task=task,
        dataset=dataset,
        model=model,
        model_directory=model_directory,
        model_metadata=model_metadata,
        parameters=parameters,
        # the model rollouts act on the model's device
        policy=BatchedPolicy(shape, mean.to(model.device), std.to(model.device)),
        entries=entries,
        indices=_chosen_indices(directory, len(entries), config),
        evaluation=evaluation,
        evaluation_note=note,
        seed=seed,
        time_limit=int(limit),
    )


# -- the measures -------------------------------------------------------------------------------------------------
def _sample(rows: np.ndarray, cap: int, seed: Sequence[int]) -> np.ndarray:
    """``rows`` itself, or a seeded sample of ``cap`` of them without replacement, sorted."""
    if rows.size <= cap:
        return rows
    return np.sort(np.random.default_rng(list(seed)).choice(rows, cap, replace=False))


def _median(values: Sequence[float | None]) -> float | None:
    finite = [value for value in values if value is not None and np.isfinite(value)]
    return float(np.median(finite)) if finite else None


def _clip_of(prepared: Any) -> ClipFunction | None:
    """The observation clip the diagnosed run's rollouts used (none for a run before ``clip_observations``)."""
    return clip_function(prepared.task.name) if prepared.config.clip_observations else None


def model_error_along(
    model: ProbabilisticEnsemble,
    trajectories: OfflineDataset,
    variance: np.ndarray,
    horizons: Sequence[int],
    kappa: float,
    max_starts: int,
    seed: int,
    clip: ClipFunction | None = None,
) -> dict[str, Any]:
    """How wrong ``model`` is along ``trajectories`` (episodes in the dataset layout), in the units of the model
    card (:mod:`p3bench.dynamics.card`).

    - ``one_step``: over at most :data:`ONE_STEP_ROWS` transitions, ``state_mse`` is
      ``mean_t mean_j (mu_hat - (s_{t+1} - s_t))_j^2 / Var(s_j)`` (``E(1)`` of the card, every transition),
      ``reward_error`` / ``reward_absolute_error`` the mean signed / absolute ``r_hat - r``, ``target_mse`` the
      MSE in the model's standardized target units (the card's holdout MSE, averaged over dimensions);
    - ``open_loop``: ``E(h)`` and the summed reward's signed and absolute error for each h, from every start
      with h further steps in its episode (at most ``max_starts``, a seeded sample), so a short episode still
      counts at the horizons it spans;
    - ``uncertainty``: ``u(s_t, a_t)`` along the trajectories, its mean, median and max, and the mean of
      ``exp(-u / kappa)`` (the per-step term of ``J^u``); ``uncertainty_error_spearman``: Spearman's rho of ``u``
      against ``||error||`` per transition (the card's Spearman(u, error)).

    :param variance: ``Var(s_j)`` of the model's training data: one scale for every policy.
    :param clip: the observation clip of the open-loop rollouts (the run's own ``clip_observations``).
    """
    everything = np.arange(len(trajectories))
    rows = _sample(everything, ONE_STEP_ROWS, (seed, 5))
    inputs, targets = transition_arrays(trajectories)
    inputs_t = torch.as_tensor(inputs[rows], device=model.device)
    targets_t = torch.as_tensor(targets[rows], device=model.device)
    uncertainty, error = prediction_errors(model, inputs_t, targets_t)
    observation_dim = model.observation_dim
    state_error = (error[:, :observation_dim] ** 2 / variance).mean(1)
    reward_error = error[:, observation_dim]
    open_loop: dict[str, list[Any]] = {
        key: [] for key in ("normalized_mse", "reward_error", "reward_absolute_error", "starts", "diverged")
    }
    for horizon in horizons:
        starts = _sample(open_loop_starts(trajectories, everything, horizon), max_starts, (seed, 6, horizon))
        result = open_loop_error(model, trajectories, starts, (horizon,), variance, clip)
        for key in ("normalized_mse", "reward_error", "reward_absolute_error"):
            open_loop[key].append(finite_or_none(result[key][0]))
        open_loop["starts"].append(result["starts"])
        open_loop["diverged"].append(result["diverged"])
    return {
        "transitions": len(trajectories),
        "one_step": {
            "transitions": int(rows.size),
            "state_mse": finite_or_none(float(state_error.mean())),
            "reward_error": finite_or_none(float(reward_error.mean())),
            "reward_absolute_error": finite_or_none(float(np.abs(reward_error).mean())),
            "target_mse": finite_or_none(
                float(np.mean(holdout_mse_per_dimension(model, inputs_t, targets_t)))
            ),
        },
        "open_loop": {"horizons": list(horizons), **open_loop},
        "uncertainty": {
            "mean": finite_or_none(float(uncertainty.mean())),
            "median": finite_or_none(float(np.median(uncertainty))),
            "max": finite_or_none(float(uncertainty.max())),
            "exp_minus_u_over_kappa": finite_or_none(float(np.exp(-uncertainty / kappa).mean())),
        },
        "uncertainty_error_spearman": finite_or_none(
            uncertainty_error_spearman(uncertainty, np.linalg.norm(error, axis=1))
        ),
    }


def model_objectives_of(
    prepared: PreparedRun, parameters: torch.Tensor, rollouts: int, seed: int
) -> list[dict[str, Any]]:
    """``J^r`` and ``J^u`` (Eq. 4) of each parameter row, with P3's rollout code, its horizon and kappa: the mean
    and standard error over ``rollouts`` rollouts from the dataset's initial states, every policy with the same
    streams of random numbers."""
    model, config = prepared.model, prepared.config
    device = model.device
    terminated = termination_function(prepared.task.name)
    clip = _clip_of(prepared)
    start_pool = torch.as_tensor(prepared.dataset.initial_observations, device=device)
    results = []
    chunks = range(0, parameters.shape[0], POLICIES_PER_BATCH)
    for first in tqdm(chunks, desc="model returns", unit="batch", mininterval=1.0):
        chunk = parameters[first : first + POLICIES_PER_BATCH].to(device)
        count = chunk.shape[0]
        totals = rollout_objectives(
            model,
            terminated,
            prepared.policy,
            chunk.repeat_interleave(rollouts, dim=0),
            start_pool,
            torch.arange(rollouts, device=device).repeat(count),  # policy m's rollout r uses stream r
            ModelRandomness(rollouts, model.elites, model.target_dim, seed, device),
            config.horizon,
            config.kappa,
            clip,
        )
        objectives = totals.objectives().reshape(count, rollouts, 2).double().cpu().numpy()
        lengths = totals.lengths.reshape(count, rollouts).double().cpu().numpy()
        spread = (
            objectives.std(1, ddof=1) / np.sqrt(rollouts) if rollouts > 1 else np.full((count, 2), np.nan)
        )
        for row in range(count):
            results.append(
                {
                    "return_mean": float(objectives[row, :, 0].mean()),
                    "return_standard_error": finite_or_none(float(spread[row, 0])),
                    "uncertainty_return_mean": float(objectives[row, :, 1].mean()),
                    "uncertainty_return_standard_error": finite_or_none(float(spread[row, 1])),
                    "length_mean": float(lengths[row].mean()),
                    "rollouts": rollouts,
                }
            )
    return results


def _start(prepared: PreparedRun) -> tuple[torch.Tensor, dict[str, Any]]:
    """The behaviour-cloned start and where it came from (module docstring)."""
    config = prepared.config
    about = {
        "run_started_from_it": config.behavior_cloning,
        "behavior_cloning_steps": config.behavior_cloning_steps,
    }
    stored = load_start_parameters(prepared.directory)
    if stored is not None:
        return stored, {**about, "source": "stored", "note": "pool.pt's start_parameters"}
    for index, entry in enumerate(prepared.entries):
        if entry.get("phase") == "start":
            return prepared.parameters[index], {
                **about,
                "source": "pool entry",
                "note": f"the pool's guided-candidate start (index {index})",
            }
    learner = ParetoPolicyPool(
        prepared.dataset,
        prepared.task.name,
        prepared.model,
        dataclasses.replace(config, behavior_cloning=True),
        int(prepared.record.get("seed", 0)),
        device=prepared.model.device,
    )
    parameters, loss = learner.behavior_cloned_start()
    threads = prepared.record.get("torch_threads")
    same = threads is None or threads == torch.get_num_threads()
    note = (
        f"fitted again from the run's seed and config (final loss {loss:.4g}; run recorded "
        f"{prepared.record.get('behavior_cloning_loss', 'no loss')}); "
        + (
            "same thread count as the run"
            if same
            else f"the run used {threads} torch threads, this {torch.get_num_threads()}: rounding may differ"
        )
    )
    if not config.behavior_cloning:
        note += "; the run itself started from random initializations (no-bc)"
    recorded = prepared.record.get("behavior_cloning_loss")
    return parameters.detach().cpu(), {
        **about,
        "source": "refit",
        "note": note,
        # the last minibatch's loss is a fingerprint of the whole fit: equal losses, the same start
        "refit_loss": loss,
        "refit_matches_recorded_loss": None
        if recorded is None or not config.behavior_cloning
        else bool(np.isclose(loss, recorded, rtol=1e-6, atol=0.0)),
    }


def _real_summary(task: Task, returns: np.ndarray) -> dict[str, Any]:
    return {
        "returns": returns.tolist(),
        "return_mean": float(returns.mean()),
        "score_mean": float(np.mean(normalized_score(task, returns))),
    }


def _summary(
    policies: list[dict[str, Any]], reference: dict[str, Any], horizons: Sequence[int]
) -> dict[str, Any]:
    """The run's row of the comparison table: the start against the pool and the data."""
    start = next(policy for policy in policies if policy["label"] == START)
    pool = [policy for policy in policies if policy["label"] == POOL]
    real = np.array([policy["real_return"] for policy in pool])
    compared = np.array([policy["compared_return"] for policy in pool])
    model = np.array([policy["model"]["return_mean"] for policy in pool])
    gaps = [policy["gap"] for policy in pool]

    def trio(read: Any) -> dict[str, Any]:
        return {
            "start": read(start["errors"]),
            "pool_median": _median([read(p["errors"]) for p in pool]) if pool else None,
            "data": read(reference),
        }

    open_loop = {
        "start": start["errors"]["open_loop"]["normalized_mse"],
        "pool_median": [
            _median([p["errors"]["open_loop"]["normalized_mse"][k] for p in pool])
            for k in range(len(horizons))
        ]
        if pool
        else None,
        "data": reference["open_loop"]["normalized_mse"],
    }
    return {
        "pool_policies": len(pool),
        "start_real_score": start["real_score"],
        "start_model_return": start["model"]["return_mean"],
        "start_gap": start["gap"],
        "pool_real_score_best": max((p["real_score"] for p in pool), default=None),
        "pool_real_score_mean": float(np.mean([p["real_score"] for p in pool])) if pool else None,
        "pool_model_return_mean": float(model.mean()) if pool else None,
        "pool_gap_mean": float(np.mean(gaps)) if pool else None,
        "pool_gap_median": _median(gaps),
        "pool_share_below_start": float(np.mean(real < start["real_return"])) if pool else None,
        "model_real_spearman": finite_or_none(rank_correlations(model, compared)["spearman_rho"])
        if pool
        else None,
        "one_step_state_mse": trio(lambda errors: errors["one_step"]["state_mse"]),
        "open_loop_normalized_mse": open_loop,
        "uncertainty_mean": trio(lambda errors: errors["uncertainty"]["mean"]),
        "uncertainty_error_spearman": trio(lambda errors: errors["uncertainty_error_spearman"]),
    }


class _Stopwatch:
    """Wall seconds and this process's CPU seconds per phase: on a shared machine their ratio tells a slow phase
    from a busy core (MuJoCo worker processes, with ``workers > 1``, are not in the CPU seconds)."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._origin = (time.perf_counter(), time.process_time())

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        wall, cpu = time.perf_counter(), time.process_time()
        yield
        self.wall[name] = time.perf_counter() - wall
        self.cpu[name] = time.process_time() - cpu

    def totals(self) -> tuple[dict[str, float], dict[str, float]]:
        self.wall["total"] = time.perf_counter() - self._origin[0]
        self.cpu["total"] = time.process_time() - self._origin[1]
        return self.wall, self.cpu


def _policy_results(
    prepared: PreparedRun,
    config: DiagnosisConfig,
    labels: list[tuple[str, int | None]],
    in_model: list[dict[str, Any]],
    real: RealEvaluation,
) -> tuple[list[dict[str, Any]], dict[str, int | None]]:
    """One result per diagnosed policy (its model objectives, real returns, gap and errors along its recorded
    episodes), and how the recorded episodes compare with ``evaluation.json``'s (``checked`` episodes per pool
    policy, ``mismatches`` policies whose returns differ)."""
    trajectories_of = real.trajectories
    assert trajectories_of is not None
    variance, clip = state_variance(prepared.dataset), _clip_of(prepared)
    episodes, evaluation = config.episodes, prepared.evaluation
    evaluated_seeds = list((evaluation or {}).get("episode_seeds") or [])
    shared = min(episodes, len(evaluated_seeds)) if evaluated_seeds[:1] == real.seeds[:1].tolist() else 0
    mismatches = 0
    horizon, limit = prepared.config.horizon, prepared.time_limit
    policies = []
    for row, (label, index) in enumerate(
        tqdm(labels, desc="model error along real trajectories", unit="policy")
    ):
        rows = list(range(row * episodes, (row + 1) * episodes))
        errors = model_error_along(
            prepared.model,
            trajectories_of.as_dataset(rows),
            variance,
            config.horizons,
            prepared.config.kappa,
            config.open_loop_starts,
            prepared.seed,
            clip,
        )
        recorded = {**_real_summary(prepared.task, real.returns[row]), "lengths": real.lengths[row].tolist()}
        entry = prepared.entries[index] if index is not None else {}
        scored = evaluation["policies"][index] if evaluation is not None and index is not None else None
        if scored is not None and shared:
            expected = np.asarray(scored["returns"][:shared])
            mismatches += int(not np.allclose(real.returns[row, :shared], expected, rtol=1e-6, atol=1e-6))
        real_return = float(scored["return_mean"]) if scored is not None else recorded["return_mean"]
        # J^r sums H steps: the gap compares it with the real return over the same first H steps (the whole
        # episode, as scored, when H reaches the time limit)
        over_horizon = float(trajectories_of.rewards[rows, :horizon].sum(1).mean())
        compared = real_return if horizon >= limit else over_horizon
        policies.append(
            {
                "label": label,
                "index": index,
                **{key: entry[key] for key in ("policy", "phase", "update", "reference") if key in entry},
                "stored_objectives": entry.get("objectives"),
                "model": in_model[row],
                "recorded": recorded,
                "evaluated": None
                if scored is None
                else {
                    "return_mean": float(scored["return_mean"]),
                    "score_mean": float(scored["score_mean"]),
                    "episodes": len(scored["returns"]),
                },
                "real_return": real_return,
                "real_score": float(normalized_score(prepared.task, real_return)),
                "real_source": "evaluation" if scored is not None else "recorded",
                "real_return_over_horizon": over_horizon,
                "compared_return": compared,
                "gap": in_model[row]["return_mean"] - compared,
                "errors": errors,
            }
        )
    return policies, {"checked": shared, "mismatches": mismatches if shared else None}


def diagnose_run(prepared: PreparedRun, config: DiagnosisConfig) -> dict[str, Any]:
    """The diagnosis of one prepared run (module docstring) as a JSON-ready dict."""
    stopwatch = _Stopwatch()
    with stopwatch.phase("start"):
        start_parameters, start_info = _start(prepared)
    labels = [(START, None)] + [(POOL, index) for index in prepared.indices]
    parameters = torch.cat(
        [start_parameters[None].float(), prepared.parameters[list(prepared.indices)].float()]
    )

    with stopwatch.phase("model_returns"):
        in_model = model_objectives_of(prepared, parameters, config.model_rollouts, prepared.seed)
    with stopwatch.phase("real_environment"):
        actor = PoolActor(prepared.policy, parameters, config.device)
        real = evaluate_in_real_env(
            prepared.task.name,
            actor,
            config.episodes,
            seed=prepared.seed,
            workers=config.workers,
            record=True,
        )
    with stopwatch.phase("model_errors"):
        policies, checked = _policy_results(prepared, config, labels, in_model, real)
        reference = model_error_along(
            prepared.model,
            prepared.dataset,
            state_variance(prepared.dataset),
            config.horizons,
            prepared.config.kappa,
            config.open_loop_starts,
            prepared.seed,
            _clip_of(prepared),
        )
    wall, cpu = stopwatch.totals()
    record = prepared.record
    return {
        "run_id": prepared.directory.name,
        "directory": str(prepared.directory),
        "algorithm": record.get("algorithm"),
        "variant": (record.get("algorithm") or "p3")
        + variant_suffix(prepared.config.as_dict(), record.get("preset") or "paper"),
        "run_seed": record.get("seed"),
        "config": prepared.config.as_dict(),
        "dataset": {
            key: (record.get("dataset") or {}).get(key)
            for key in ("name", "size", "content_hash", "generator_version")
        },
        "model": {
            "key": prepared.model_metadata.get("key"),
            "directory": str(prepared.model_directory),
            **{
                key: prepared.model_metadata.get(key)
                for key in ("epochs", "stopped_by", "uncertainty_error_spearman")
            },
            "card": prepared.model_metadata.get("card"),
        },
        "seed": prepared.seed,
        "episode_seeds": real.seeds.tolist(),
        "evaluation": {
            "used": prepared.evaluation is not None,
            "note": prepared.evaluation_note,
            "episodes": None if prepared.evaluation is None else prepared.evaluation.get("episodes"),
            "recorded_episodes_checked": checked["checked"],
            "recorded_mismatches": checked["mismatches"],
        },
        "start": start_info,
        "gap_against": "the real return (the run's horizon reaches the time limit)"
        if prepared.config.horizon >= prepared.time_limit
        else f"the recorded episodes' real return over their first {prepared.config.horizon} steps (the "
        "run's horizon H)",
        "reference": reference,
        "policies": policies,
        "summary": _summary(policies, reference, config.horizons),
        "real_steps": real.real_steps,
        "wall_seconds": wall,
        "cpu_seconds": cpu,
    }


def prepare_runs(references: Sequence[str | Path], config: DiagnosisConfig) -> list[PreparedRun]:
    """:func:`prepare_run` for every run (one dataset in memory per content hash): every error of every run
    before any measurement."""
    if not references:
        raise P3BenchError("No run to diagnose.", "pass one or more run ids or run directories.")
    datasets: dict[str, OfflineDataset] = {}
    prepared = [prepare_run(reference, config, datasets) for reference in references]
    names = [run.directory.name for run in prepared]
    if len(set(names)) != len(names):
        raise P3BenchError(f"A run is named twice: {', '.join(names)}.", "pass each run once.")
    return prepared


def diagnose_prepared(prepared: Sequence[PreparedRun], config: DiagnosisConfig) -> dict[str, Any]:
    """The JSON payload that :func:`p3bench.report.diagnosis.write_diagnosis` writes: the settings and one
    :func:`diagnose_run` block per run, in the order given."""
    return {
        "format_version": FORMAT_VERSION,
        "settings": {**config.as_dict(), "torch_threads": torch.get_num_threads()},
        "runs": [diagnose_run(run, config) for run in prepared],
    }


def diagnose_runs(references: Sequence[str | Path], config: DiagnosisConfig) -> dict[str, Any]:
    """:func:`prepare_runs`, then :func:`diagnose_prepared`."""
    return diagnose_prepared(prepare_runs(references, config), config)

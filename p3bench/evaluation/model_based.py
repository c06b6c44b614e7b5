"""Model-based off-policy evaluation: ``V_hat(pi) = E[sum_t gamma^t r_hat_t]`` over rollouts of ``pi`` in a
learned dynamics ensemble, from the dataset's initial states (DOPE's "MB" estimator, Fu et al. 2021; issue 14).

The ensemble is the suite's own (Appendix A.5, one random elite's Gaussian per step, the task's termination
function), trained on the estimator's dataset with ``model_preset`` and seed ``model_seed + model_seed_offset``,
where ``model_seed`` is the seed of the learner's own ensemble when a run's pool is scored (``p3bench eval``
reads it from the run's record, whatever the evaluation's own ``--seed``), else the evaluation's seed.
The offset matters when the estimator scores a model-based learner's pool: a learner that maximized the return
of *its* model (seed ``model_seed``) is scored by an ensemble it never saw (a different bootstrap, initialization and
holdout split), so errors it exploited in its own model are less likely to be rewarded again. With offset 0
the estimator reuses the learner's model, which is only an honest baseline for a model-free learner.

Cost: ``policies x rollouts x horizon`` lane-steps of the elites (every lane steps until the batch ends, as
:func:`p3bench.envs.rollouts.policy_returns` batches them), plus the ensemble's training if it is not cached.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.config import PRESETS, TRAINING_PRECISIONS, EnsembleConfig, get_preset
from p3bench.dynamics.training import load_or_train, model_directory
from p3bench.envs.model_env import check_member_per, check_prediction
from p3bench.envs.rollouts import policy_returns
from p3bench.errors import P3BenchError
from p3bench.pools import BatchedActor

#: which members of the ensemble step the rollouts (see :class:`ModelBasedConfig`)
MEMBER_CHOICES = ("elites", "non-elites", "all")
#: how a policy's rollouts are combined into V_hat (see :class:`ModelBasedConfig`)
AGGREGATES = ("mean", "min")


@dataclass(frozen=True)
class ModelBasedConfig:
    """Settings of model-based evaluation.

    :param gamma: the discount of the estimated return (the paper's FQE: 0.99).
    :param rollouts: model rollouts per policy.
    :param horizon: steps per rollout; at gamma 0.99, 0.99^500 < 0.007, so 500 steps hold > 99% of the weight.
    :param model_preset: the ensemble's preset (:data:`p3bench.dynamics.config.PRESETS`).
    :param model_seed_offset: the ensemble's seed is the learner's ensemble seed (or, with no learner, the
        evaluation's seed) plus this (see the module docstring).
    :param model_max_epochs: an epoch cap for the ensemble (``None``: the preset's, i.e. early stopping for
        ``paper``).
    :param model_precision: the ensemble's ``training_precision`` (``float32``, or ``bfloat16`` for a model
        trained in mixed precision).
    :param lanes_per_batch: lanes stepped together at most (memory; the result does not depend on it).
    :param members: which members step the rollouts: ``elites`` (as the model environments do) or
        ``non-elites`` (the members past the elites, 2 of Table 3's 7, which a learner's rollouts in the same
        ensemble never sampled: with ``model_seed_offset=0`` an estimate from the learner's own ensemble that
        costs no second training; preset ``model-heldout``), or ``all`` (every member).
    :param prediction: how each model step is made: ``sample`` (a sample of the chosen member's Gaussian,
        appendix A.5, as the learners' rollouts), ``mean`` (its mean) or ``ensemble-mean`` (the mean of the
        members' means). MuJoCo is deterministic, and the learned variance is the model's error, which sampled
        500-step rollouts add up as a random walk (issue 14's walker2d bench).
    :param member_per: when a rollout draws the member that steps it: every ``step`` (appendix A.5, as the
        learners' rollouts: a policy optimized on this ensemble is tuned to that mixture) or once per
        ``episode`` (PETS's TS-infinity: each rollout is one member's trajectory, the member drawn at random
        per rollout; V_hat is the mean over the rollouts, so a member's weight is its share of the draws, and
        only ``aggregate=min`` gives every member an equal share).
    :param aggregate: how a policy's rollouts make ``V_hat``: their ``mean``, or ``min``, the lowest of the
        members' own means (needs ``member_per=episode``; each member then steps an equal share of a policy's
        rollouts, ``rollouts >= members``): a pessimistic pick, which rewards a policy only as far as every member
        agrees on its return, as MOPO's penalty and P3's J^u distrust what the members disagree on.
    :param clip_observations: the rollouts apply the environment's own velocity clip to each predicted
        observation (default; :func:`p3bench.dynamics.termination.clip_function`); ``false``: the model's
        predictions as they are (every row before session 28).
    :param common_random_numbers: rollout ``j`` of every policy starts from the same state and draws the same
        members and noise (:func:`~p3bench.envs.rollouts.policy_returns`), so that a pool's policies are ranked on
        common random numbers (variance reduction for comparisons); ``false`` (default, every row before session
        33): each rollout of each policy draws its own.
    """

    gamma: float = 0.99
    rollouts: int = 20
    horizon: int = 500
    model_preset: str = "paper"
    model_seed_offset: int = 1
    model_max_epochs: int | None = None
    lanes_per_batch: int = 8192
    members: str = "elites"
    model_precision: str = "float32"
    prediction: str = "sample"
    member_per: str = "step"
    aggregate: str = "mean"
    clip_observations: bool = True
    common_random_numbers: bool = False

    def __post_init__(self) -> None:
        if not 0.0 < self.gamma <= 1.0:
            raise P3BenchError(f"gamma={self.gamma} must lie in (0, 1].", "use e.g. model:gamma=0.99.")
        if self.rollouts < 1 or self.horizon < 1 or self.lanes_per_batch < 1:
            raise P3BenchError(
                "model: rollouts, horizon and lanes_per_batch must be >= 1.",
                "e.g. model:rollouts=20,horizon=500.",
            )
        if self.model_preset not in PRESETS:
            raise P3BenchError(
                f"model_preset={self.model_preset!r} is not an ensemble preset.",
                f"use one of: {', '.join(sorted(PRESETS))}.",
            )
        check_prediction(self.prediction, "model:prediction")
        check_member_per(self.member_per, "model:member_per")
        if self.members not in MEMBER_CHOICES:
            raise P3BenchError(
                f"model: members={self.members!r} is not one of {', '.join(MEMBER_CHOICES)}.",
                "e.g. model:members=non-elites.",
            )
        if self.model_precision not in TRAINING_PRECISIONS:
            raise P3BenchError(
                f"model: model_precision={self.model_precision!r} is not one of {', '.join(TRAINING_PRECISIONS)}.",
                "e.g. model:model_precision=bfloat16.",
            )
        if self.aggregate not in AGGREGATES:
            raise P3BenchError(
                f"model: aggregate={self.aggregate!r} is not one of {', '.join(AGGREGATES)}.",
                "e.g. model:aggregate=min,member_per=episode.",
            )
        if self.aggregate == "min" and self.prediction == "ensemble-mean":
            raise P3BenchError(
                "model: aggregate=min takes the lowest member's return, but prediction=ensemble-mean steps every "
                "rollout with the members' mean, so there is no member to take the lowest of.",
                "use prediction=sample or prediction=mean with aggregate=min.",
            )
        if self.aggregate == "min" and self.member_per != "episode":
            raise P3BenchError(
                "model: aggregate=min takes the lowest member's return, which needs member_per=episode.",
                "add member_per=episode to the spec.",
            )
        if self.aggregate == "min":
            ensemble = ensemble_config(self)
            rolled = {
                "elites": ensemble.elites,
                "non-elites": ensemble.members - ensemble.elites,
                "all": ensemble.members,
            }[self.members]
            if self.rollouts < rolled:
                raise P3BenchError(
                    f"model: aggregate=min gives each of the {rolled} members ({self.members}) an equal share of "
                    f"the rollouts, so it needs rollouts >= {rolled} (got {self.rollouts}).",
                    f"use e.g. rollouts={4 * rolled}.",
                )
        if self.model_seed_offset < 0:
            raise P3BenchError(
                f"model_seed_offset={self.model_seed_offset} must be >= 0.", "e.g. model:model_seed_offset=1."
            )


#: Named settings: ``model`` is the default above; ``model-quick`` trains the quick ensemble preset (for smoke
#: runs and tests, not results) and uses fewer rollouts; ``model-heldout`` rolls out in the non-elite members
#: of the learner's own ensemble (seed offset 0).
MODEL_BASED_PRESETS: dict[str, ModelBasedConfig] = {
    "default": ModelBasedConfig(),
    "quick": ModelBasedConfig(rollouts=5, horizon=200, model_preset="quick"),
    "heldout": ModelBasedConfig(model_seed_offset=0, members="non-elites"),
}


@dataclass(frozen=True)
class ModelBasedResult:
    """``V_hat`` of every policy, the mean model episode length, and the cost: ``wall_seconds`` for the
    rollouts, ``model_wall_seconds`` for loading (or, when not cached, training) the ensemble."""

    values: np.ndarray
    lengths: np.ndarray
    model_steps: int
    wall_seconds: float
    flops: int
    model_directory: str
    model_wall_seconds: float


def ensemble_overrides(config: ModelBasedConfig) -> dict[str, object]:
    """The fields of the ``model_preset`` that the estimator changes: its epoch cap and training precision."""
    overrides: dict[str, object] = {}
    if config.model_max_epochs is not None:
        overrides["max_epochs"] = config.model_max_epochs
    if config.model_precision != "float32":
        overrides["training_precision"] = config.model_precision
    return overrides


def ensemble_config(config: ModelBasedConfig) -> EnsembleConfig:
    """The ensemble preset with the estimator's cap and precision."""
    return get_preset(config.model_preset, **ensemble_overrides(config))


def ensemble_directory(dataset: OfflineDataset, config: ModelBasedConfig, model_seed: int) -> Path:
    """Where the ensemble this estimator rolls out in is (or will be) cached, counting its seed offset from
    ``model_seed`` (see the module docstring); nothing is trained."""
    return model_directory(dataset, ensemble_config(config), model_seed + config.model_seed_offset)


def model_based_values(
    dataset: OfflineDataset,
    env: str,
    actor: BatchedActor,
    config: ModelBasedConfig,
    seed: int = 0,
    progress: bool = True,
    model_seed: int | None = None,
) -> ModelBasedResult:
    """Model-based ``V_hat`` of every policy of ``actor`` (a :class:`~p3bench.pools.BatchedActor`) on ``dataset``.

    Trains (or loads the cached) ensemble of ``(dataset, model_preset, model_seed + model_seed_offset)`` first.

    :param seed: seeds the rollouts (start states, member draws, samples).
    :param model_seed: the seed the ensemble's offset counts from: the learner's own ensemble seed when scoring
        a run's pool (default: ``seed``).
    """
    base = seed if model_seed is None else model_seed
    started = time.perf_counter()
    trained = load_or_train(
        dataset,
        ensemble_config(config),
        seed=base + config.model_seed_offset,
        device=actor.device,
        progress=progress,
    )
    model_wall = time.perf_counter() - started
    model = trained.model
    if config.members == "non-elites":
        if model.members <= model.elites:
            raise P3BenchError(
                f"model: members=non-elites needs an ensemble with more members than elites; "
                f"{trained.directory} has {model.members} members and {model.elites} elites.",
                "use members=elites, or an ensemble preset with members > elites (Table 3: 7 / 5).",
            )
        model = model.with_elites(range(model.elites, model.members))
    elif config.members == "all":
        model = model.with_elites(range(model.members))
    started = time.perf_counter()
    outcome = policy_returns(
        model,
        env,
        actor,
        dataset.initial_observations,
        config.rollouts,
        config.horizon,
        discount=config.gamma,
        seed=seed,
        lanes_per_batch=config.lanes_per_batch,
        prediction=config.prediction,
        member_per=config.member_per,
        stratify_members=config.aggregate == "min",
        clip_observations=config.clip_observations,
        common_random_numbers=config.common_random_numbers,
        progress=progress,
    )
    wall = time.perf_counter() - started
    if config.aggregate == "min":
        values = outcome.member_returns[:, :, 0].min(1)
    else:
        values = outcome.returns[:, 0].copy()
    return ModelBasedResult(
        values=values,
        lengths=outcome.lengths,
        model_steps=outcome.model_steps,
        wall_seconds=wall,
        flops=int(model.step_flops(1)) * outcome.model_steps,
        model_directory=str(trained.directory),
        model_wall_seconds=model_wall,
    )

"""Hyperparameters of the baselines, as frozen dataclasses with a ``paper`` and a ``quick`` preset.

Every default is the published value where one exists (cited on the field), so ``--preset paper`` runs the
published budget; ``quick`` is a smoke run of a few minutes on 2 cores, not a result. Choices that no
publication fixes are stated where they are made.

Budgets: ``updates`` is the learner's own count of updates per policy (SAC gradient steps for MOPO, PPO
iterations for MOReL, gradient steps for TD3+BC and BC); ``budget_minutes`` is an optional wall-clock limit,
of the whole run (``budget_scope="run"``: all candidates together, shared out as the run goes; the protocol of
the first comparison runs) or of each candidate (``"candidate"``: the fair protocol of issue 16, where each
candidate gets at least P3's learner wall clock on the same data and seed). Whichever limit is reached first
stops a policy, and the run record says which.

Candidates (issue 16, item 1): every method is a set of candidates that the same selection rules choose from.
:func:`candidate_grid` is each baseline's grid, :func:`published_default` the config a user would run without
a sweep, and :func:`default_candidate` finds it in a stored pool.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from p3bench.errors import P3BenchError
from p3bench.p3.config import p3_config
from p3bench.snapshots import DEFAULT_FRACTIONS, check_fractions
from p3bench.tasks import unknown_name_error

PRESETS = ("paper", "quick")

#: OfflineRL-Kit's MOPO (h, lambda) per task (REFERENCE.md, "Model-based offline RL recipes").
MOPO_SETTINGS: dict[str, tuple[int, float]] = {
    "halfcheetah-medium": (5, 0.5),
    "halfcheetah-medium-replay": (5, 0.5),
    "halfcheetah-medium-expert": (5, 2.5),
    "hopper-medium": (5, 5.0),
    "hopper-medium-replay": (5, 2.5),
    "hopper-medium-expert": (5, 5.0),
    "walker2d-medium": (5, 0.5),
    "walker2d-medium-replay": (1, 2.5),
    "walker2d-medium-expert": (1, 2.5),
}
#: Our choice for the datasets OfflineRL-Kit does not list (``*-random``, ``*-expert``): h = 5, lambda = 1.0.
MOPO_DEFAULT_SETTING: tuple[int, float] = (5, 1.0)
#: Fig. 1's sweep of the MOPO penalty.
MOPO_SWEEP: tuple[float, ...] = (0.1, 0.3, 0.5)
#: The MOReL sweep of the pessimism coefficient.
MOREL_SWEEP: tuple[float, ...] = (1.0, 3.0, 5.0)
#: TD3+BC's alpha grid: the published 2.5 (Fujimoto & Gu 2021) with half and double beside it (issue 16).
TD3BC_SWEEP: tuple[float, ...] = (1.0, 2.5, 5.0)
#: Per swept baseline: the config field its candidates differ in, and the key their pool entries record it by.
GRID_FIELDS: dict[str, tuple[str, str]] = {
    "mopo": ("uncertainty_penalty", "lambda"),
    "morel": ("pessimism", "pessimism"),
    "td3bc": ("alpha", "alpha"),
}
#: How a wall-clock budget applies: to the whole run, shared out across its candidates, or to each candidate.
BUDGET_SCOPES = ("run", "candidate")


def _check_positive(name: str, value: float, allow_zero: bool = False) -> None:
    valid = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not valid:
        bound = ">= 0" if allow_zero else "> 0"
        raise P3BenchError(f"{name} must be a finite number {bound}, got {value}.", f"pass {name} {bound}.")


@dataclass(frozen=True)
class BudgetFields:
    """The budget and snapshot fields every baseline shares (issue 16, items 2 and 3).

    :param budget_minutes: the wall-clock limit, or ``None``.
    :param budget_scope: ``run`` (the limit of the whole run, an equal share of what is left for each
        candidate as the run goes) or ``candidate`` (each candidate's own limit).
    :param budget_p3_multiple: when the budget was derived from P3's learner wall clock on the same data and
        seed, the multiple of it (1: compute-matched); recorded, and part of the run id when not 1.
    :param snapshot_fractions: fractions of each candidate's budget at which its policy is kept for the
        learning curves (:mod:`p3bench.snapshots`); ``()``: none.
    """

    budget_minutes: float | None = None
    budget_scope: str = "run"
    budget_p3_multiple: float | None = None
    snapshot_fractions: tuple[float, ...] = DEFAULT_FRACTIONS

    def _check_budget_fields(self, updates: int) -> None:
        if int(updates) < 1:
            raise P3BenchError(f"updates must be >= 1, got {updates}.", "pass --updates N with N >= 1.")
        if self.budget_minutes is not None:
            _check_positive("--budget-minutes", self.budget_minutes)
        if self.budget_scope not in BUDGET_SCOPES:
            raise unknown_name_error("budget scope", self.budget_scope, list(BUDGET_SCOPES))
        if self.budget_p3_multiple is not None:
            _check_positive("--match-p3", self.budget_p3_multiple)
        check_fractions(self.snapshot_fractions)


@dataclass(frozen=True)
class MOPOConfig(BudgetFields):
    """MOPO (Yu et al. 2020) as OfflineRL-Kit runs it, with Stable-Baselines3's SAC.

    :param rollout_length: h, the length of the model rollouts branched from dataset states.
    :param uncertainty_penalty: lambda of the penalized reward ``r_hat - lambda * u``.
    :param sweep: lambdas of a sweep (one pool, one policy per value); ``None``: one policy with
        ``uncertainty_penalty``.
    :param real_ratio: the share of real transitions in every SAC minibatch (MOPO: 0.05).
    :param updates: SAC gradient steps per policy (OfflineRL-Kit: 3000 epochs x 1000 steps).
    :param rollout_envs: model trajectories stepped together per environment step.
    :param gradient_steps: SAC gradient steps per environment step; ``rollout_envs / gradient_steps`` model
        transitions enter the buffer per gradient step (OfflineRL-Kit: 50,000 rollouts of h steps every
        1,000 steps, i.e. ``50 h``; the paper preset keeps that ratio).
    :param model_buffer_size: model transitions kept (OfflineRL-Kit: 5 rollout epochs, ``250,000 h``).
    :param batch_size: SAC minibatch (256).
    :param hidden_sizes: actor and critic MLPs (256, 256).
    :param learning_rate: Adam step size of SB3's SAC for actor, critics and temperature (3e-4; OfflineRL-Kit
        uses 1e-4 for the actor and the temperature, which SB3's single learning rate cannot express).
    :param gamma: discount (0.99).
    :param tau: target smoothing (0.005).
    :param objective_episodes: model rollouts per policy for the pool's ``[J^r, J^u]`` (Eq. 4).
    :param objective_horizon: H of those rollouts (1000; quick: the P3 quick config's horizon).
    :param kappa: temperature of ``exp(-u / kappa)`` (Table 4: 1.5).
    :param checkpoint_every: gradient steps between checkpoints.
    :param clip_observations: the model rollouts apply the environment's own velocity clip to each predicted
        observation (default, as P3's; :func:`p3bench.dynamics.termination.clip_function`).

    The budget and snapshot fields are those of :class:`BudgetFields`.
    """

    rollout_length: int = 5
    uncertainty_penalty: float = 1.0
    sweep: tuple[float, ...] | None = None
    real_ratio: float = 0.05
    updates: int = 3_000_000
    rollout_envs: int = 1000
    gradient_steps: int = 4
    model_buffer_size: int = 1_250_000
    batch_size: int = 256
    hidden_sizes: tuple[int, ...] = (256, 256)
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    objective_episodes: int = 60
    objective_horizon: int = 1000
    kappa: float = 1.5
    checkpoint_every: int = 20_000
    clip_observations: bool = True

    def __post_init__(self) -> None:
        for value in self.sweep_values:
            _check_positive("lambda (--lambda)", value, allow_zero=True)
        if self.rollout_length < 1:
            raise P3BenchError(f"rollout_length must be >= 1, got {self.rollout_length}.", "use e.g. 5.")
        if not 0.0 <= self.real_ratio <= 1.0:
            raise P3BenchError(f"real_ratio must lie in [0, 1], got {self.real_ratio}.", "use e.g. 0.05.")
        if self.rollout_envs < 1 or self.gradient_steps < 1 or self.batch_size < 1:
            raise P3BenchError(
                "rollout_envs, gradient_steps and batch_size must be >= 1.", "use positive integers."
            )
        self._check_budget_fields(self.updates)

    @property
    def sweep_values(self) -> tuple[float, ...]:
        """The lambdas of the pool's policies, in order."""
        return tuple(self.sweep) if self.sweep is not None else (self.uncertainty_penalty,)

    def as_dict(self) -> dict[str, Any]:
        return _as_dict(self)


@dataclass(frozen=True)
class MOReLConfig(BudgetFields):
    """MOReL (Kidambi et al. 2020) with Stable-Baselines3's PPO in the pessimistic MDP.

    MOReL learns with NPG from a behaviour-cloned start; PPO is SB3's on-policy trust-region-style
    learner closest to NPG, and its actor starts from behaviour cloning on the dataset.

    :param pessimism: the coefficient: threshold = max disagreement over the dataset / pessimism.
    :param sweep: pessimism coefficients of a sweep (one pool); ``None``: one policy with ``pessimism``.
    :param halt_penalty: the reward of a halting step is ``-halt_penalty`` (MOReL's -kappa; the paper leaves
        its value per task; our choice: 100).
    :param horizon: episode length in the pessimistic MDP, from the dataset's initial states (1000, the
        tasks' episode length; quick: the P3 quick config's horizon).
    :param updates: PPO iterations per policy (each ``envs x steps_per_env`` model steps and ``epochs`` passes);
        1000 as MOReL's NPG iterations (our reading of the paper's appendix; see the report).
    :param envs: model trajectories stepped together.
    :param steps_per_env: PPO's ``n_steps``.
    :param epochs: PPO's ``n_epochs`` (SB3 default 10).
    :param batch_size: PPO minibatch.
    :param hidden_sizes: actor and critic MLPs (MOReL's policy: (32, 32); we use SB3's (64, 64)).
    :param initial_log_std: PPO's ``log_std_init``: a narrower start than SB3's 0 so that exploration noise
        does not drown the behaviour-cloned mean (our choice).
    :param learning_rate: PPO's Adam step size (SB3 default 3e-4).
    :param gamma: discount (0.99).
    :param behavior_cloning_steps: Adam steps of BC on the dataset before PPO (MSE of the mean action).
    :param behavior_cloning_batch_size: BC minibatch.
    :param value_warmup_steps: Adam steps (minibatches of ``batch_size``) fitting PPO's value function to the
        cloned policy's discounted returns over one ``horizon`` of ``envs`` lanes in the pessimistic MDP,
        before the PPO updates (our choice, so that a cold critic does not wash out the cloned start); 0: off.
    :param disagreement_batch: rows per batch when computing the dataset's maximum disagreement.
    :param clip_observations: the pessimistic MDP applies the environment's own velocity clip to each predicted
        observation (default, as P3's; :func:`p3bench.dynamics.termination.clip_function`).
    """

    pessimism: float = 3.0
    sweep: tuple[float, ...] | None = None
    halt_penalty: float = 100.0
    horizon: int = 1000
    updates: int = 1000
    envs: int = 64
    steps_per_env: int = 256
    epochs: int = 10
    batch_size: int = 256
    hidden_sizes: tuple[int, ...] = (64, 64)
    initial_log_std: float = -1.0
    learning_rate: float = 3e-4
    gamma: float = 0.99
    behavior_cloning_steps: int = 5000
    behavior_cloning_batch_size: int = 256
    value_warmup_steps: int = 2000
    disagreement_batch: int = 8192
    objective_episodes: int = 60
    objective_horizon: int = 1000
    kappa: float = 1.5
    checkpoint_every: int = 10
    clip_observations: bool = True

    def __post_init__(self) -> None:
        for value in self.sweep_values:
            _check_positive("pessimism (--pessimism)", value)
        _check_positive("halt_penalty", self.halt_penalty, allow_zero=True)
        _check_positive("value_warmup_steps", self.value_warmup_steps, allow_zero=True)
        if self.horizon < 1 or self.envs < 1 or self.steps_per_env < 1:
            raise P3BenchError("horizon, envs and steps_per_env must be >= 1.", "use positive integers.")
        self._check_budget_fields(self.updates)

    @property
    def sweep_values(self) -> tuple[float, ...]:
        return tuple(self.sweep) if self.sweep is not None else (self.pessimism,)

    def as_dict(self) -> dict[str, Any]:
        return _as_dict(self)


@dataclass(frozen=True)
class TD3BCConfig(BudgetFields):
    """TD3+BC (Fujimoto & Gu 2021), its published settings.

    :param alpha: the BC weight: the actor maximizes ``lambda Q(s, pi(s)) - (pi(s) - a)^2`` with
        ``lambda = alpha / mean |Q|`` (2.5).
    :param sweep: alphas of a sweep (one pool, one policy per value, e.g. :data:`TD3BC_SWEEP`); ``None``: one
        policy with ``alpha``. A sweep with a wall-clock budget takes it per candidate (``budget_scope``
        ``candidate``): the whole-run share is the old protocol of the MOPO and MOReL sweeps only.
    :param updates: gradient steps (1M).
    :param policy_delay: critic steps per actor step (2).
    :param target_noise: std of the target policy smoothing noise (0.2), clipped at ``noise_clip`` (0.5).
    :param state_normalization: states standardized by the dataset's mean and std.
    """

    alpha: float = 2.5
    sweep: tuple[float, ...] | None = None
    updates: int = 1_000_000
    batch_size: int = 256
    hidden_sizes: tuple[int, ...] = (256, 256)
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    policy_delay: int = 2
    target_noise: float = 0.2
    noise_clip: float = 0.5
    state_normalization: bool = True
    objective_episodes: int = 60
    objective_horizon: int = 1000
    kappa: float = 1.5
    checkpoint_every: int = 50_000

    def __post_init__(self) -> None:
        for value in self.sweep_values:
            _check_positive("alpha", value, allow_zero=True)
        self._check_budget_fields(self.updates)
        if self.sweep is not None and self.budget_minutes is not None and self.budget_scope == "run":
            raise P3BenchError(
                "TD3+BC's alpha sweep takes its wall-clock budget per candidate, not for the whole run.",
                "pass --budget-minutes-per-candidate M (or --match-p3) instead of --budget-minutes.",
            )

    @property
    def sweep_values(self) -> tuple[float, ...]:
        """The alphas of the pool's policies, in order."""
        return tuple(self.sweep) if self.sweep is not None else (self.alpha,)

    def as_dict(self) -> dict[str, Any]:
        return _as_dict(self)


@dataclass(frozen=True)
class BCConfig(BudgetFields):
    """Behaviour cloning: MSE between the tanh-squashed deterministic action and the dataset's action.

    Settings of CORL's BC, which uses TD3+BC's actor: MLP(256, 256), Adam 3e-4, batch 256, 1M steps,
    standardized states.
    """

    updates: int = 1_000_000
    batch_size: int = 256
    hidden_sizes: tuple[int, ...] = (256, 256)
    learning_rate: float = 3e-4
    state_normalization: bool = True
    objective_episodes: int = 60
    objective_horizon: int = 1000
    kappa: float = 1.5
    checkpoint_every: int = 50_000

    def __post_init__(self) -> None:
        self._check_budget_fields(self.updates)

    def as_dict(self) -> dict[str, Any]:
        return _as_dict(self)


BaselineConfig = MOPOConfig | MOReLConfig | TD3BCConfig | BCConfig
CONFIG_CLASSES: dict[str, type] = {
    "mopo": MOPOConfig,
    "morel": MOReLConfig,
    "td3bc": TD3BCConfig,
    "bc": BCConfig,
}

#: The quick presets: each learner's whole run in well under a few minutes on 2 cores.
QUICK: dict[str, dict[str, Any]] = {
    "mopo": {
        "updates": 1500,
        "rollout_envs": 100,
        "gradient_steps": 2,
        "model_buffer_size": 100_000,
        "objective_episodes": 20,
        "checkpoint_every": 500,
    },
    "morel": {
        "updates": 8,
        "envs": 32,
        "steps_per_env": 128,
        "epochs": 5,
        "behavior_cloning_steps": 500,
        "value_warmup_steps": 300,
        "objective_episodes": 20,
        "checkpoint_every": 2,
    },
    "td3bc": {"updates": 4000, "objective_episodes": 20, "checkpoint_every": 1000},
    "bc": {"updates": 2000, "objective_episodes": 20, "checkpoint_every": 1000},
}


def _as_dict(config: Any) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def baseline_config(
    algorithm: str, dataset_name: str, preset: str = "paper", **overrides: Any
) -> BaselineConfig:
    """The config of a baseline on a dataset for a preset, with ``overrides`` (config fields) applied.

    MOPO's (h, lambda) come from :data:`MOPO_SETTINGS` (our choice :data:`MOPO_DEFAULT_SETTING` for datasets it
    does not list); the paper preset scales MOPO's rollout throughput with h as OfflineRL-Kit does. The model
    objectives' horizon is 1000 (paper) or the P3 quick config's horizon (quick).

    :raises P3BenchError: for an unknown algorithm, preset or field, or a bad value.
    """
    if algorithm not in CONFIG_CLASSES:
        raise unknown_name_error("baseline", algorithm, list(CONFIG_CLASSES))
    if preset not in PRESETS:
        raise unknown_name_error("baseline preset", preset, list(PRESETS))
    base_name = dataset_name.partition("@")[0]
    env = base_name.partition("-")[0]
    values: dict[str, Any] = {}
    if algorithm == "mopo":
        horizon, penalty = MOPO_SETTINGS.get(base_name, MOPO_DEFAULT_SETTING)
        values.update(rollout_length=horizon, uncertainty_penalty=penalty)
        if preset == "paper":
            values.update(
                rollout_envs=50 * horizon * 4, gradient_steps=4, model_buffer_size=250_000 * horizon
            )
    if preset == "quick":
        quick_horizon = p3_config(env, "quick").horizon
        values.update(QUICK[algorithm], objective_horizon=quick_horizon)
        if algorithm == "morel":
            values["horizon"] = quick_horizon
    known = {field.name for field in dataclasses.fields(CONFIG_CLASSES[algorithm])}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise P3BenchError(
            f"{algorithm} has no setting {', '.join(unknown)}.", f"use one of: {', '.join(sorted(known))}."
        )
    values.update(overrides)
    return config_from_dict(algorithm, values)


#: Config fields stored as lists in JSON and held as tuples.
TUPLE_FIELDS = ("sweep", "hidden_sizes", "snapshot_fractions")


def config_from_dict(algorithm: str, payload: dict[str, Any]) -> BaselineConfig:
    """Inverse of ``as_dict`` (from a run record; a record written before a field existed gets its default)."""
    values = dict(payload)
    for key in TUPLE_FIELDS:
        if isinstance(values.get(key), list):
            values[key] = tuple(values[key])
    return CONFIG_CLASSES[algorithm](**values)


def _base_name(dataset_name: str) -> str:
    return dataset_name.partition("@")[0]


def published_default(algorithm: str, dataset_name: str) -> float | None:
    """The value of the swept field that a user runs without a sweep: MOPO's OfflineRL-Kit lambda of the task
    (:data:`MOPO_SETTINGS`, else our :data:`MOPO_DEFAULT_SETTING`), MOReL's pessimism 3 (p3bench's default: MOReL
    publishes no single value), TD3+BC's alpha 2.5 (Fujimoto & Gu 2021); ``None`` for BC, which has one
    policy."""
    if algorithm == "mopo":
        return MOPO_SETTINGS.get(_base_name(dataset_name), MOPO_DEFAULT_SETTING)[1]
    if algorithm in GRID_FIELDS:
        return float(getattr(CONFIG_CLASSES[algorithm](), GRID_FIELDS[algorithm][0]))
    return None


def published_updates(algorithm: str) -> int:
    """The published update count of a baseline (its config's default ``updates``: MOPO 3M SAC steps, MOReL
    1000 iterations, TD3+BC and BC 1M gradient steps), against which a run's updates are stated."""
    return int(CONFIG_CLASSES[algorithm]().updates)


def candidate_grid(algorithm: str, dataset_name: str) -> tuple[float, ...]:
    """The fair protocol's candidates of a baseline on a dataset (issue 16, item 1), sorted: MOPO Fig. 1's
    lambdas {0.1, 0.3, 0.5} and the task's :func:`published_default`; MOReL {1, 3, 5}; TD3+BC {1, 2.5, 5};
    ``()`` for BC (one policy, no grid).

    :raises P3BenchError: for an algorithm that is not a baseline.
    """
    if algorithm not in CONFIG_CLASSES:
        raise unknown_name_error("baseline", algorithm, list(CONFIG_CLASSES))
    grids = {"mopo": MOPO_SWEEP, "morel": MOREL_SWEEP, "td3bc": TD3BC_SWEEP}
    if algorithm not in grids:
        return ()
    default = published_default(algorithm, dataset_name)
    return tuple(sorted({*grids[algorithm], *(() if default is None else (default,))}))


def default_candidate(algorithm: str, dataset_name: str, entries: list[dict[str, Any]]) -> int | None:
    """The index of the pool entry that holds the :func:`published_default` config, or ``None`` when the pool
    has none (a single config of another value); BC's one policy is its default."""
    if algorithm == "bc":
        return 0 if len(entries) == 1 else None
    default = published_default(algorithm, dataset_name)
    if default is None:
        return None
    key = GRID_FIELDS[algorithm][1]
    for index, entry in enumerate(entries):
        if entry.get(key) is not None and math.isclose(float(entry[key]), default):
            return index
    return None

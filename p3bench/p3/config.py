"""P3's hyperparameters: Table 4 of the paper per environment, and a quick preset for smoke runs."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from p3bench.errors import P3BenchError
from p3bench.runs import PREDATED_BEHAVIOUR
from p3bench.snapshots import DEFAULT_FRACTIONS, check_fractions
from p3bench.tasks import get_task, unknown_name_error

#: Algorithm 1 updates pi_i in place, so read literally the v_i^- phase starts where the v_i^+ phase ended;
#: section 4.2.2 says both phases fine-tune from pi_i. The default follows section 4.2.2.
EXTENSION_STARTS = ("from-pareto-policy", "sequential")

#: The ES step (:func:`p3bench.p3.evolution_strategy.antithetic_gradients`): ``paper`` is Eq. (21) as it reads,
#: ``1 / (2 k nu)`` times the (rank-shaped) value differences; ``ars`` is ARS's update (Mania et al. 2018),
#: ``1 / (k sigma_R)`` with sigma_R the std of the 2k values used, and no ``1 / nu``. ``paper`` stays the
#: default until the runs on hopper-random and halfcheetah-random decide (issue 15, item 3).
STEP_RULES = ("paper", "ars")

#: What the scalarization ablation's pool holds: ``final`` (default, A.9: "we train 5 policies ... and report the
#: best score among them"): the n policies as they enter their last update, one per weight vector;
#: ``trajectory``: the last 2 T_l policies of each, P3's pool size (every scalarized run before session 29).
SCALARIZATION_POOLS = ("final", "trajectory")

#: The box of the "0-1 normalized objective space" (:mod:`p3bench.p3.normalization`): ``population``
#: (default): the min and max over all n x 2k rollouts of the ES step; ``policy-means`` (issue 15's candidate
#: fix for the unreached extreme vectors): the min and max of the n policies' mean objectives, the points that
#: Algorithm 2 tests.
OBJECTIVE_BOXES = ("population", "policy-means")

#: The ablations of Table 2 that ``p3bench run --ablation`` names, each as the P3 config fields it changes.
ABLATIONS: dict[str, dict[str, Any]] = {
    "no-extension": {"pareto_extension": False},
    "no-rank-shaping": {"rank_shaping": False},
    "no-state-normalization": {"state_normalization": False},
    "no-bc": {"behavior_cloning": False},
}


@dataclass(frozen=True)
class P3Config:
    """Everything that shapes a P3 run. Defaults are Table 4's Hopper column.

    :param step_size: eta of Algorithm 2 (lines 5, 8, 12).
    :param perturbations: k, antithetic pairs per ES estimate (Eq. 21).
    :param perturbation_std: nu, the std of the ES perturbations.
    :param horizon: H, model-rollout length.
    :param reference_count: n, the number of reference vectors (Eq. 5).
    :param guided_updates: T_g, updates per policy towards v_i.
    :param extension_updates: T_l, updates per policy and extension vector (v_i^+ and v_i^-).
    :param tau_a, tau_b: the range of Eq. (5).
    :param kappa: temperature of the uncertainty objective (Eq. 4).
    :param psi: the constraint threshold of Eq. (6).
    :param epsilon: the local perturbation of Eq. (8).
    :param hidden_sizes: the policy MLP (Table 4: (32, 32), tanh).
    :param extension_start: ``from-pareto-policy`` (section 4.2.2, default) or ``sequential`` (Alg. 1 literally).
    :param rank_shaping: A.6 (3); off: ES uses the normalized objective values themselves.
    :param state_normalization: A.6 (2): the policy sees ``(s - mu_s) / sigma_s`` from the dataset.
    :param pareto_extension: Alg. 1 lines 9-13; off: the T_g phase runs T_g + 2 T_l updates, and the pool holds
        the policies of its last 2 T_l updates (the same budget and pool size).
    :param behavior_cloning: A.6 (1); off: the policies start from a random initialization.
    :param scalarization: the ablation of Table 2: each policy ascends a weighted sum of the normalized
        objectives with random weights instead of Algorithm 2 (no constraint, no extension stage).
    :param behavior_cloning_steps: Adam steps of behaviour cloning (MSE on the dataset's actions).
    :param step_rule: the ES step, one of :data:`STEP_RULES`: ``paper`` (default for now: Eq. 21 as it reads)
        or ``ars`` (ARS's ``1 / (k sigma_R)``); which one stays the default is decided by runs still to come.
    :param guided_candidate_every: 0 (default, Algorithm 1): the pool holds only what line 12 stores. m > 0
        (departs from Alg. 1): the pool also holds, as candidates for selection, every guided-phase policy at
        updates 0, m, 2m, ... < T_g; update 0 is the start, which with behaviour cloning is one policy shared by
        the n (stored once, as ``policy`` -1, ``phase`` ``"start"``). Each is stored with the objective
        estimate of the ES step taken from it.
    :param scalarization_pool: with ``scalarization``, one of :data:`SCALARIZATION_POOLS`: ``final`` (A.9's n
        policies, default) or ``trajectory`` (the last 2 T_l of each; a denser pool than the paper's ablation).
    :param snapshot_fractions: fractions of :attr:`total_updates` at which the population is kept for the
        learning curves (issue 16, item 3; :mod:`p3bench.snapshots`); ``()``: none. Bookkeeping: it does not
        change the pool.
    :param objective_box: one of :data:`OBJECTIVE_BOXES`: ``population`` (default; every run before session 32)
        or ``policy-means`` (the box spans the policies' mean objectives; J^r and J^u enter the ES gradients
        unfloored, so that rollouts below the box keep their order; run id ``-box-means``).
    :param clip_observations: model rollouts apply the environment's own velocity clip to each predicted next
        observation (default; :func:`p3bench.dynamics.termination.clip_function`; the paper says nothing of
        it); off: the model's predictions as they are (every P3 run before session 28).
    """

    step_size: float = 2e-2
    perturbations: int = 30
    perturbation_std: float = 3e-2
    horizon: int = 1000
    reference_count: int = 5
    guided_updates: int = 150
    extension_updates: int = 25
    tau_a: float = 0.1
    tau_b: float = 0.9
    kappa: float = 1.5
    psi: float = -1e-3
    epsilon: float = 5e-2
    hidden_sizes: tuple[int, ...] = (32, 32)
    extension_start: str = "from-pareto-policy"
    rank_shaping: bool = True
    state_normalization: bool = True
    pareto_extension: bool = True
    behavior_cloning: bool = True
    scalarization: bool = False
    behavior_cloning_steps: int = 5000
    behavior_cloning_batch_size: int = 256
    behavior_cloning_learning_rate: float = 1e-3
    checkpoint_every: int = 5
    step_rule: str = "paper"
    guided_candidate_every: int = 0
    scalarization_pool: str = "final"
    snapshot_fractions: tuple[float, ...] = DEFAULT_FRACTIONS
    clip_observations: bool = True
    objective_box: str = "population"

    def __post_init__(self) -> None:
        check_fractions(self.snapshot_fractions)
        if self.objective_box not in OBJECTIVE_BOXES:
            raise unknown_name_error("objective box", self.objective_box, list(OBJECTIVE_BOXES))
        if self.objective_box == "policy-means" and self.reference_count < 2:
            raise P3BenchError(
                f"objective_box 'policy-means' needs at least 2 policies, got reference_count {self.reference_count}.",
                "use reference_count >= 2 or objective_box 'population'.",
            )
        if self.extension_start not in EXTENSION_STARTS:
            raise unknown_name_error("extension start", self.extension_start, list(EXTENSION_STARTS))
        if self.step_rule not in STEP_RULES:
            raise unknown_name_error("ES step rule", self.step_rule, list(STEP_RULES))
        if self.scalarization_pool not in SCALARIZATION_POOLS:
            raise unknown_name_error("scalarization pool", self.scalarization_pool, list(SCALARIZATION_POOLS))
        if self.guided_candidate_every < 0:
            raise P3BenchError(
                f"guided_candidate_every must be >= 0, got {self.guided_candidate_every}.",
                "use 0 (Algorithm 1's pool) or a positive update interval.",
            )
        if not 0 < self.epsilon < self.tau_a:
            raise P3BenchError(
                f"Eq. (8) needs 0 < epsilon < tau_a, got {self.epsilon}, {self.tau_a}.", "fix epsilon."
            )

    @property
    def total_updates(self) -> int:
        """T = n (T_g + 2 T_l) (Algorithm 1, line 2)."""
        return self.reference_count * (self.guided_updates + 2 * self.extension_updates)

    @property
    def updates_per_policy(self) -> int:
        return self.guided_updates + 2 * self.extension_updates

    @property
    def parallel_extension(self) -> bool:
        """Whether the v_i^+ and v_i^- phases run side by side (both start from pi_i, section 4.2.2)."""
        return (
            self.pareto_extension and not self.scalarization and self.extension_start == "from-pareto-policy"
        )

    @property
    def iterations(self) -> int:
        """Batched ES steps of the run: ``T_g + T_l`` when the two extension phases run side by side (each step
        then updates both branches of every policy), else ``T_g + 2 T_l``."""
        return self.guided_updates + (1 if self.parallel_extension else 2) * self.extension_updates

    @property
    def candidate_count(self) -> int:
        """Pool entries beyond Algorithm 1's (``m = guided_candidate_every``; none when m = 0): the guided-phase
        policies at updates 0, m, 2m, ... < T_g of each of the n policies, the shared BC start counted once."""
        every = self.guided_candidate_every
        if every == 0 or self.guided_updates == 0:
            return 0
        per_policy = (self.guided_updates - 1) // every + 1
        shared_start = self.reference_count - 1 if self.behavior_cloning else 0
        return self.reference_count * per_policy - shared_start

    @property
    def inert_fields(self) -> tuple[str, ...]:
        """Fields that change nothing under this config, so a comparison with a stored run's config skips them:
        ``scalarization_pool`` without ``scalarization`` (runs made before the field existed read as
        ``trajectory``, which P3 itself never used)."""
        return () if self.scalarization else ("scalarization_pool",)

    @property
    def final_pool_only(self) -> bool:
        """The pool is the n policies entering their last update (the scalarization ablation, A.9)."""
        return self.scalarization and self.scalarization_pool == "final"

    @property
    def pool_size(self) -> int:
        """Policies stored by Algorithm 1 line 12 (2 T_l per reference vector; n for :attr:`final_pool_only`),
        plus :attr:`candidate_count`."""
        stored = 1 if self.final_pool_only else 2 * self.extension_updates
        return self.reference_count * stored + self.candidate_count

    def as_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, payload: dict[str, Any]) -> P3Config:
        values = dict(payload)
        # a record written before a field existed ran with its behaviour then (e.g. no observation clip)
        names = {field.name for field in dataclasses.fields(cls)}
        for key, value in PREDATED_BEHAVIOUR.items():
            if key in names:
                values.setdefault(key, value)
        for key in ("hidden_sizes", "snapshot_fractions"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


def variant_suffix(overrides: Mapping[str, Any], preset: str = "paper") -> str:
    """The part of a P3 run id that names a non-default ablation, step rule, candidate, box or clip setting, so
    that such a run never resumes the default run's checkpoint: ``-no-rank-shaping``, ``-step-ars``,
    ``-tg300`` (the paper preset with a T_g other than Table 4's 150; a quick run is a smoke run whatever its
    T_g), ``-candidates10``, ``-box-means``, ``-no-clip``."""
    parts = [
        name
        for name, fields in ABLATIONS.items()
        if all(overrides.get(field, not value) == value for field, value in fields.items())
    ]
    defaults = P3Config()
    if overrides.get("step_rule", defaults.step_rule) != defaults.step_rule:
        parts.append(f"step-{overrides['step_rule']}")
    if (
        preset == "paper"
        and overrides.get("guided_updates", defaults.guided_updates) != defaults.guided_updates
    ):
        parts.append(f"tg{overrides['guided_updates']}")
    if overrides.get("guided_candidate_every", 0):
        parts.append(f"candidates{overrides['guided_candidate_every']}")
    if overrides.get("objective_box", defaults.objective_box) != defaults.objective_box:
        parts.append("box-means")
    if overrides.get("clip_observations") is False:
        parts.append("no-clip")
    return "".join(f"-{part}" for part in parts)


#: Table 4's per-environment values: (eta, k, nu).
TABLE_4 = {
    "halfcheetah": {"step_size": 2e-2, "perturbations": 30, "perturbation_std": 3e-2},
    "hopper": {"step_size": 2e-2, "perturbations": 30, "perturbation_std": 3e-2},
    "walker2d": {"step_size": 1.5e-2, "perturbations": 40, "perturbation_std": 2.5e-2},
}

#: A smoke preset: the whole pipeline in minutes on 2 cores, not for results.
QUICK = {
    "horizon": 100,
    "perturbations": 8,
    "reference_count": 3,
    "guided_updates": 12,
    "extension_updates": 3,
    "behavior_cloning_steps": 500,
    "checkpoint_every": 5,
}

PRESETS = ("paper", "quick")


def p3_config(env: str, preset: str = "paper", **overrides: Any) -> P3Config:
    """The P3 config of ``env`` for a preset (``paper``: Table 4; ``quick``: a smoke run), with overrides."""
    get_task(env)
    if preset not in PRESETS:
        raise unknown_name_error("P3 preset", preset, list(PRESETS))
    values: dict[str, Any] = dict(TABLE_4[env])
    if preset == "quick":
        values.update(QUICK)
    values.update(overrides)
    return P3Config(**values)

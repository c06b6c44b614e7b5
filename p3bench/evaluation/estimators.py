"""Off-policy estimators of a pool's values, by name, with one interface: ``V_hat`` for every policy at 0 real
steps, with its wall time, FLOPs and settings (what an offline pick and ``p3bench ope-check`` need).

Names: ``fqe-paper`` / ``fqe-quick`` / ``fqe-converged`` (Algorithm 3, :mod:`~p3bench.evaluation.fqe`),
``lstdq`` / ``lstdq-quick`` (:mod:`~p3bench.evaluation.lstdq`) and ``model`` / ``model-quick`` (model-based rollouts in an
ensemble of another seed, :mod:`~p3bench.evaluation.model_based`) / ``model-heldout`` (rollouts in the non-elite
members of the learner's own ensemble). A spec may override fields:
``lstdq:features=2048,ridge=0.01``, ``fqe-paper:steps=50000,learning_rate=0.001`` or ``model:rollouts=50``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.termination import inert_fields
from p3bench.errors import P3BenchError
from p3bench.evaluation.fqe import FQE_PRESETS, FQEConfig, critic_step_flops, fitted_q_evaluation
from p3bench.evaluation.lstdq import LSTDQ_PRESETS, LSTDQConfig, lstdq_values
from p3bench.evaluation.metrics import range_flag
from p3bench.evaluation.model_based import MODEL_BASED_PRESETS, ModelBasedConfig, model_based_values
from p3bench.pools import BatchedActor
from p3bench.runs import config_differences
from p3bench.tasks import unknown_name_error

#: name -> (family, preset config)
EstimatorConfig = FQEConfig | LSTDQConfig | ModelBasedConfig
ESTIMATORS: dict[str, tuple[str, EstimatorConfig]] = {
    "fqe-paper": ("fqe", FQE_PRESETS["paper"]),
    "fqe-quick": ("fqe", FQE_PRESETS["quick"]),
    "fqe-converged": ("fqe", FQE_PRESETS["converged"]),
    "lstdq": ("lstdq", LSTDQ_PRESETS["default"]),
    "lstdq-quick": ("lstdq", LSTDQ_PRESETS["quick"]),
    "model": ("model", MODEL_BASED_PRESETS["default"]),
    "model-quick": ("model", MODEL_BASED_PRESETS["quick"]),
    "model-heldout": ("model", MODEL_BASED_PRESETS["heldout"]),
}


@dataclass(frozen=True)
class Estimator:
    """A parsed estimator spec: its name as given, its family and its full config."""

    spec: str
    family: str
    config: EstimatorConfig

    @property
    def gamma(self) -> float:
        return self.config.gamma


@dataclass(frozen=True)
class Estimate:
    """``V_hat`` of every policy and what it cost."""

    estimator: Estimator
    values: np.ndarray
    wall_seconds: float
    flops: int
    details: dict[str, Any] = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            **self.details,
            "estimator": self.estimator.spec,
            "family": self.estimator.family,
            "config": dataclasses.asdict(self.estimator.config),
            "values": self.values.tolist(),
            "wall_seconds": self.wall_seconds,
            "flops": self.flops,
            "gflop_per_second": self.flops / max(self.wall_seconds, 1e-9) / 1e9,
        }


#: how a spec writes a yes/no field (anything else is refused: ``clip_observations=flase`` must not read false)
BOOLEAN_TEXT = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}


def _converted(field: dataclasses.Field, text: str) -> Any:
    kind = str(field.type)
    if kind == "str":
        return text
    if "tuple" in kind:
        return tuple(int(part) for part in text.split("x"))
    if "bool" in kind:
        if text.lower() not in BOOLEAN_TEXT:
            raise ValueError(f"{text!r} is not true or false")
        return BOOLEAN_TEXT[text.lower()]
    if "int" in kind and "float" not in kind:
        return None if text.lower() == "none" else int(text)
    return float(text)


def parse_estimator(spec: str) -> Estimator:
    """``name[:field=value,...]`` to an :class:`Estimator` (one-line errors for unknown names and fields)."""
    name, _, settings = spec.partition(":")
    if name not in ESTIMATORS:
        raise unknown_name_error("estimator", name, sorted(ESTIMATORS))
    family, config = ESTIMATORS[name]
    fields = {field.name: field for field in dataclasses.fields(config)}
    overrides: dict[str, Any] = {}
    for item in filter(None, settings.split(",")):
        key, _, value = item.partition("=")
        if key not in fields or not value:
            raise P3BenchError(
                f"Estimator setting {item!r} of {spec!r} is not FIELD=VALUE with a field of {name}.",
                f"use fields of {type(config).__name__}: {', '.join(fields)}.",
            )
        try:
            overrides[key] = _converted(fields[key], value)
        except ValueError:
            kind = str(fields[key].type)
            raise P3BenchError(
                f"{key}={value!r} in {spec!r} is not "
                + ("true or false." if "bool" in kind else "a number."),
                f"e.g. {key}={_spec_text(not getattr(config, key)) if 'bool' in kind else _spec_text(getattr(config, key))}.",
            ) from None
    return Estimator(spec, family, dataclasses.replace(config, **overrides))


def _spec_text(value: Any) -> str:
    """A config value as a spec writes it (``gamma=1``, ``clip_observations=false``, ``hidden_sizes=64x64``)."""
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "none"
    if isinstance(value, list | tuple):
        return "x".join(str(part) for part in value)
    if isinstance(value, float):  # exact: two values never share a name (repr round-trips), 1.0 reads 1
        return str(int(value)) if value.is_integer() else repr(value)
    return str(value)


def canonical_spec(spec: str, stored_config: Mapping[str, Any] | None = None, env: str | None = None) -> str:
    """One name for one computation: the estimator's name and each field where its config differs from that
    name's preset, in the config's field order (``model-heldout:gamma=1,horizon=1000``).

    With ``stored_config`` (an estimate's stored ``config``), the label says what was computed: a field the
    estimate predates reads as it ran then (:func:`~p3bench.runs.config_differences`), so a model estimate
    stored before the observation clip is ``...,clip_observations=false``, never the clipped spec's name. On
    ``env``, a field that changes nothing there is left out (:func:`~p3bench.dynamics.termination.inert_fields`:
    the clip on halfcheetah). An unknown name is returned as it is.
    """
    name = spec.partition(":")[0]
    if name not in ESTIMATORS:
        return spec
    preset = ESTIMATORS[name][1]
    config = (
        dict(stored_config) if stored_config is not None else dataclasses.asdict(parse_estimator(spec).config)
    )
    differences = config_differences(config, preset, ignore=inert_fields(env))
    fields = [f"{key}={_spec_text(value)}" for key, (value, _) in differences.items()]
    return name + (":" + ",".join(fields) if fields else "")


def estimate_values(
    estimator: Estimator,
    dataset: OfflineDataset,
    actor: BatchedActor,
    seed: int = 0,
    progress: bool = True,
    env: str | None = None,
    model_seed: int | None = None,
) -> Estimate:
    """``V_hat`` of every policy of ``actor`` on ``dataset`` (on ``actor.device``), at 0 real steps.

    :param env: the task, for model-based estimators (default: the dataset's ``env`` attribute).
    :param model_seed: for model-based estimators, the seed their ``model_seed_offset`` counts from (the
        learner's ensemble seed when scoring its pool; default: ``seed``).
    """
    if estimator.family == "fqe":
        assert isinstance(estimator.config, FQEConfig)
        result = fitted_q_evaluation(
            dataset, actor, estimator.config, actor.device, seed=seed, progress=progress
        )
        input_dim = dataset.observations.shape[1] + dataset.actions.shape[1]
        flops = estimator.config.steps * critic_step_flops(
            input_dim, tuple(estimator.config.hidden_sizes), actor.policy_count, estimator.config.batch_size
        )
        details = range_flag(result.values, dataset.rewards, estimator.config.gamma)
        return Estimate(estimator, result.values, result.wall_seconds, flops, details)
    if estimator.family == "model":
        assert isinstance(estimator.config, ModelBasedConfig)
        env = env or dataset.metadata.get("env")
        if env is None:
            raise P3BenchError(
                f"Estimator {estimator.spec} needs the dataset's environment.", "pass env= (e.g. 'hopper')."
            )
        outcome = model_based_values(
            dataset, str(env), actor, estimator.config, seed=seed, progress=progress, model_seed=model_seed
        )
        details = {
            "model_directory": outcome.model_directory,
            "model_wall_seconds": outcome.model_wall_seconds,
            "model_steps": outcome.model_steps,
            "mean_model_episode_length": outcome.lengths.tolist(),
        }
        return Estimate(estimator, outcome.values, outcome.wall_seconds, outcome.flops, details)
    assert isinstance(estimator.config, LSTDQConfig)
    result = lstdq_values(dataset, actor, estimator.config, seed=seed, progress=progress)
    return Estimate(estimator, result.values, result.wall_seconds, result.flops)


def check_estimators(
    specs: list[str], gamma: float | None = None, undiscounted: bool = False
) -> list[Estimator]:
    """Every spec parsed, and all with one gamma (they are compared with one discounted truth): ``gamma`` when
    given (that of an estimator already chosen, such as the evaluation's FQE).

    :param undiscounted: also allow estimators at gamma 1 beside that gamma (a pool's evaluation: their truth
        is the undiscounted real return, which it stores anyway, and which is what a pool is ranked by).
    """
    estimators = [parse_estimator(spec) for spec in specs]
    own = {estimator.gamma for estimator in estimators}
    if undiscounted:  # an estimator at gamma 1 stands beside any gamma; the given one is never dropped
        own.discard(1.0)
    gammas = own | ({gamma} if gamma is not None else set())
    if len(gammas) > 1:
        raise P3BenchError(
            f"The estimators use different discounts ({', '.join(map(str, sorted(gammas)))}).",
            "give them one gamma (e.g. lstdq:gamma=0.99), so one discounted truth serves all"
            + ("; gamma=1 may stand beside it." if undiscounted else "."),
        )
    return estimators

"""Entry points behind ``gymnasium.make("p3bench/Model-v0", dataset=...)`` and ``gymnasium.make_vec``.

The model is loaded from the cache (or trained, then cached) for ``(dataset, ensemble preset, seed)``:
the same ensemble serves P3 and every baseline.

The first call for a dataset can take a long time, and says so on stderr before it starts: a dataset missing
from the cache is built (``hopper-random``: 1,000,000 transitions collected in MuJoCo, as
``p3bench data build`` does; pass ``dataset_size`` for a smaller one), and a model missing from the cache is
trained (the ``preset`` ensemble, default ``"quick"``: 7 members, at most 40 epochs or 1 minute; ``"paper"``
trains Table 3's ensemble to convergence, which takes much longer). Later calls load both from the cache.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from p3bench.envs.model_env import ModelEnv, ModelVectorEnv
from p3bench.envs.wrappers import SingleWeightedSumReward, WeightedSumReward


def _announce(message: str) -> None:
    """Tell the user, before it starts, about long work a ``gymnasium.make`` call is about to do."""
    print(f"p3bench: {message}", file=sys.stderr, flush=True)


def _model_and_starts(
    dataset: str,
    preset: str = "quick",
    seed: int = 0,
    dataset_size: int | None = None,
    dataset_seed: int = 0,
    start: str = "initial",
    device: str = "cpu",
) -> tuple[Any, str, np.ndarray]:
    from p3bench.data.build import describe_behavior, plan_build
    from p3bench.data.names import parse_dataset_name
    from p3bench.data.registry import load_dataset
    from p3bench.dynamics.config import get_preset
    from p3bench.dynamics.training import METADATA_FILE, load_or_train, model_directory
    from p3bench.tasks import unknown_name_error

    if start not in ("initial", "any"):
        raise unknown_name_error("start distribution", start, ["initial", "any"])
    config = get_preset(preset)
    if parse_dataset_name(dataset).source is None:  # a built (not imported) dataset
        plan = plan_build(dataset, dataset_size, dataset_seed)
        if not plan.path.exists():
            _announce(
                f"dataset '{dataset}' is not in the cache: building it now ({plan.size:,} transitions of "
                f"{describe_behavior(plan)} in MuJoCo; a 1M dataset takes minutes) into {plan.path}"
            )
    data = load_dataset(dataset, size=dataset_size, seed=dataset_seed, build_if_missing=True)
    starts = data.initial_observations if start == "initial" else data.observations
    directory = model_directory(data, config, seed)
    if not (directory / METADATA_FILE).exists():
        _announce(
            f"no cached '{preset}' dynamics model for '{dataset}' (seed {seed}): training {config.members} "
            f"Gaussian MLPs {config.hidden_sizes} on {len(data.observations):,} transitions now into {directory}"
        )
    trained = load_or_train(data, config, seed=seed, device=device)
    return trained.model, data.metadata.get("env") or dataset.split("-")[0], starts


def make_model_env(
    dataset: str,
    preset: str = "quick",
    seed: int = 0,
    dataset_size: int | None = None,
    start: str = "initial",
    device: str = "cpu",
    render_mode: str | None = None,
    **options: Any,
) -> ModelEnv:
    """A single model environment of ``dataset`` (e.g. ``hopper-random``), vector reward of Eq. (4).

    Builds the dataset and trains the model first when they are not cached (see the module docstring: the
    default ``hopper-random`` is a 1M-transition MuJoCo collection; pass ``dataset_size`` for a small one).

    :param preset: the ensemble preset (``quick``, ``paper``, ``lineage``).
    :param render_mode: ``None`` or ``"rgb_array"`` (MuJoCo draws the model's state).
    :param options: :class:`ModelEnv` options: ``horizon``, ``kappa``, ``halting``, ``width``, ``height``.
    """
    model, env, starts = _model_and_starts(dataset, preset, seed, dataset_size, 0, start, device)
    return ModelEnv(model, env, starts, render_mode=render_mode, device=device, **options)


def make_model_vector_env(
    dataset: str,
    num_envs: int = 1,
    preset: str = "quick",
    seed: int = 0,
    dataset_size: int | None = None,
    start: str = "initial",
    device: str = "cpu",
    **options: Any,
) -> ModelVectorEnv:
    """``num_envs`` model trajectories of ``dataset`` as one batched :class:`ModelVectorEnv`.

    :param options: :class:`ModelVectorEnv` options: ``horizon``, ``kappa``, ``halting``, ``autoreset_mode``.
    """
    model, env, starts = _model_and_starts(dataset, preset, seed, dataset_size, 0, start, device)
    return ModelVectorEnv(model, env, starts, num_envs, device=device, **options)


def make_scalar_model_env(
    dataset: str,
    weights: tuple[float, float] = (1.0, 0.0),
    uncertainty_penalty: float = 0.0,
    **options: Any,
) -> SingleWeightedSumReward:
    """``p3bench/ModelScalar-v0``: :func:`make_model_env` with the scalar reward of
    :class:`SingleWeightedSumReward` (``uncertainty_penalty=lam`` is MOPO's ``r_hat - lam * u``), so SB3's
    ``make_vec_env("p3bench/ModelScalar-v0", n_envs=8, env_kwargs=...)`` works as for any scalar env."""
    return SingleWeightedSumReward(make_model_env(dataset, **options), weights, uncertainty_penalty)


def make_scalar_model_vector_env(
    dataset: str,
    num_envs: int = 1,
    weights: tuple[float, float] = (1.0, 0.0),
    uncertainty_penalty: float = 0.0,
    **options: Any,
) -> WeightedSumReward:
    """The batched ``p3bench/ModelScalar-v0``: :func:`make_model_vector_env` under :class:`WeightedSumReward`."""
    return WeightedSumReward(
        make_model_vector_env(dataset, num_envs, **options), weights, uncertainty_penalty
    )


# gymnasium.make reads an entry point's metadata to check (and adapt) the requested render_mode
make_model_env.metadata = ModelEnv.metadata  # type: ignore[attr-defined]
make_scalar_model_env.metadata = ModelEnv.metadata  # type: ignore[attr-defined]

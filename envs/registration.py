"""Entry points behind ``gymnasium.make("p3bench/Model-v0", dataset=...)`` and ``gymnasium.make_vec``.

The model is loaded from the cache (or trained, then cached) for ``(dataset, ensemble preset, seed)``:
the same ensemble serves P3 and every baseline.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from p3bench.envs.model_env import ModelEnv, ModelVectorEnv


def _model_and_starts(
    dataset: str,
    preset: str = "quick",
    seed: int = 0,
    dataset_size: int | None = None,
    dataset_seed: int = 0,
    start: str = "initial",
    device: str = "cpu",
) -> tuple[Any, str, np.ndarray]:
    from p3bench.data.registry import load_dataset
    from p3bench.dynamics.config import get_preset
    from p3bench.dynamics.training import load_or_train
    from p3bench.tasks import unknown_name_error

    data = load_dataset(dataset, size=dataset_size, seed=dataset_seed, build_if_missing=True)
    if start not in ("initial", "any"):
        raise unknown_name_error("start distribution", start, ["initial", "any"])
    starts = data.initial_observations if start == "initial" else data.observations
    trained = load_or_train(data, get_preset(preset), seed=seed, device=device)
    return trained.model, data.metadata.get("env") or dataset.split("-")[0], starts


def make_model_env(
    dataset: str,
    preset: str = "quick",
    seed: int = 0,
    dataset_size: int | None = None,
    start: str = "initial",
    device: str = "cpu",
    **options: Any,
) -> ModelEnv:
    """A single model environment of ``dataset`` (e.g. ``hopper-random``).

    :param options: :class:`ModelVectorEnv` options: ``horizon``, ``kappa``, ``halting``.
    """
    model, env, starts = _model_and_starts(dataset, preset, seed, dataset_size, 0, start, device)
    return ModelEnv(model, env, starts, device=device, **options)


def make_model_vector_env(dataset: str, num_envs: int = 1, **options: Any) -> ModelVectorEnv:
    """``num_envs`` model trajectories of ``dataset`` as one batched :class:`ModelVectorEnv` (options as
    :func:`make_model_env`)."""
    single = make_model_env(dataset, **options)
    vector = single.vector
    return ModelVectorEnv(
        vector.model,
        single.env_name,
        vector.start_observations,
        num_envs,
        horizon=vector.horizon,
        kappa=vector.kappa,
        halting=vector.halting,
        device=vector.device,
    )

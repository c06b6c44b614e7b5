"""Entry points behind ``gymnasium.make("p3bench/Model-v0", dataset=...)`` and ``gymnasium.make_vec``.

The model is loaded from the cache (or trained, then cached) for ``(dataset, ensemble preset, seed)``:
the same ensemble serves P3 and every baseline.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.model_env import HaltingRule, ModelEnv, ModelVectorEnv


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
    horizon: int = 1000,
    kappa: float = 1.5,
    halting: HaltingRule | None = None,
    device: str = "cpu",
) -> ModelEnv:
    """A single model environment of ``dataset`` (e.g. ``hopper-random``)."""
    model, env, starts = _model_and_starts(dataset, preset, seed, dataset_size, 0, start, device)
    return ModelEnv(model, env, starts, horizon=horizon, kappa=kappa, halting=halting, device=device)


def make_model_vector_env(
    dataset: str,
    num_envs: int = 1,
    preset: str = "quick",
    seed: int = 0,
    dataset_size: int | None = None,
    start: str = "initial",
    horizon: int = 1000,
    kappa: float = 1.5,
    halting: HaltingRule | None = None,
    device: str = "cpu",
    **_: Any,
) -> ModelVectorEnv:
    """``num_envs`` model trajectories of ``dataset`` as one batched :class:`ModelVectorEnv`."""
    model, env, starts = _model_and_starts(dataset, preset, seed, dataset_size, 0, start, device)
    return ModelVectorEnv(
        model, env, starts, num_envs, horizon=horizon, kappa=kappa, halting=halting, device=device
    )

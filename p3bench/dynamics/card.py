"""A trained ensemble's model card: how wrong it is, per output dimension and along the data's own trajectories.

Recorded in every model's ``metadata.json`` (key ``card``), and therefore in every run record, and shown by
``p3bench model info``:

- ``holdout_mse_per_dimension``: each output dimension's MSE on the holdout split, in the standardized target
  units of training (so 1.0 is the error of predicting the training mean), averaged over the elites; the
  dimensions are ``[s'_0 - s_0, ..., s'_{n-1} - s_{n-1}, r]``. Their mean over dimensions is the elites' mean of
  the ``holdout_mse`` the elites are chosen by;
- ``open_loop``: the h-step open-loop error along the behaviour data's own trajectories. From a start state
  ``s_t`` of the data, the elites' mean prediction is rolled forward with the data's own actions,
  ``s^_{k+1} = s^_k + mean_i mu_i(s^_k, a_{t+k})`` (raw units, ``s^_0 = s_t``), and compared with the real
  ``s_{t+h}``:

      E(h) = mean over starts and dimensions j of (s^_h - s_{t+h})_j^2 / Var(s_j),

  with ``Var(s_j)`` the variance of observation dimension ``j`` over the dataset (a model that predicts the data's
  mean state everywhere scores about 1; one that predicts a random state of the data, about 2). The starts are
  holdout transitions with at least ``max(h)`` further steps in their episode, so every horizon uses the same
  starts. The training holds out single transitions, not whole
  episodes: only the first step of each window is held out for sure, and about 90% of the later ones were
  trained on; ``E(h)`` measures how errors compound along the data, not generalization to unseen episodes. A
  rollout whose prediction leaves :data:`~p3bench.dynamics.ensemble.PREDICTION_BOUND` or is not finite counts as
  ``diverged`` and is left out of ``E``. Beside ``E(h)``, the error of the summed reward: the elites' mean
  predicted rewards along the same open-loop rollout, summed over the h steps, minus the data's summed rewards
  (``reward_error``, signed: positive when the model promises more; ``reward_absolute_error``).

The same functions check a model along any trajectories in the dataset layout, e.g. a policy's own real
episodes (:mod:`p3bench.evaluation.diagnosis`): :func:`open_loop_error` then takes the variance of the
*training* data (``variance``), so that errors along different policies share one scale, and
:func:`prediction_errors` gives the one-step error and ``u(s, a)`` of every transition.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.dynamics.termination import ClipFunction, clip_function
from p3bench.tasks import TASKS

#: Horizons of the open-loop error (issue 15: 1, 5, 25 and 100 steps).
HORIZONS: tuple[int, ...] = (1, 5, 25, 100)
#: At most this many start states (drawn without replacement, seeded) for the open-loop error.
OPEN_LOOP_STARTS = 512
#: Rows per chunk of the per-dimension holdout error.
CHUNK = 8192


@torch.no_grad()
def holdout_mse_per_dimension(
    model: ProbabilisticEnsemble, inputs: torch.Tensor, targets: torch.Tensor
) -> list[float]:
    """The elites' mean, per output dimension, of the MSE of their means on ``(inputs, targets)``, in standardized
    target units: ``1 / (K N) sum_i sum_n (mu_i(x_n) - (y_n - m) / s)^2`` for each dimension (``K`` elites)."""
    total = torch.zeros(model.target_dim, dtype=torch.float64, device=model.device)
    elites = slice(0, model.elites)
    for start in range(0, inputs.shape[0], CHUNK):
        mean, _ = model(inputs[start : start + CHUNK])
        error = mean[elites] - model.standardize_targets(targets[start : start + CHUNK])
        total += error.square().sum(dim=(0, 1)).double()
    return (total / (inputs.shape[0] * model.elites)).tolist()


def open_loop_starts(dataset: OfflineDataset, candidates: np.ndarray, horizon: int) -> np.ndarray:
    """The rows of ``candidates`` from which the episode runs at least ``horizon`` more transitions (rows
    ``t, ..., t + horizon - 1`` all in the same episode), sorted."""
    ends = dataset.episode_ends
    episode_end = ends[np.searchsorted(ends, candidates)]
    return np.sort(candidates[candidates + horizon - 1 <= episode_end])


def state_variance(dataset: OfflineDataset) -> np.ndarray:
    """``Var(s_j)`` of every observation dimension over ``dataset`` (float64), a constant dimension counting as
    1: the unit of ``E(h)``."""
    variance = dataset.observations.astype(np.float64).var(axis=0)
    return np.where(variance > 1e-12, variance, 1.0)


@torch.no_grad()
def open_loop_error(
    model: ProbabilisticEnsemble,
    dataset: OfflineDataset,
    starts: np.ndarray,
    horizons: Sequence[int] = HORIZONS,
    variance: np.ndarray | None = None,
    clip: ClipFunction | None = None,
) -> dict[str, Any]:
    """``E(h)`` of the module docstring, and the summed reward's error, from each row of ``starts`` (which must
    have ``max(horizons)`` further steps in their episode; see :func:`open_loop_starts`).

    :param variance: ``Var(s_j)`` that ``E(h)`` divides by (default: :func:`state_variance` of ``dataset``).
    :param clip: the task's observation clip, applied to each predicted state as the model envs apply it
        (:func:`p3bench.dynamics.termination.clip_function`); ``None``: the predictions as they are.
    :return: ``{"horizons", "normalized_mse", "reward_error", "reward_absolute_error" (one per horizon; None
        without a finite rollout), "starts", "diverged"}``.
    """
    longest = max(horizons)
    if starts.size == 0:
        return {
            "horizons": list(horizons),
            "normalized_mse": [None] * len(horizons),
            "reward_error": [None] * len(horizons),
            "reward_absolute_error": [None] * len(horizons),
            "starts": 0,
            "diverged": 0,
        }
    device = model.device
    scale = torch.as_tensor(state_variance(dataset) if variance is None else variance, device=device)
    state = torch.as_tensor(dataset.observations[starts], dtype=torch.float32, device=device)
    elites = list(range(model.elites))
    alive = torch.ones(starts.size, dtype=torch.bool, device=device)
    predicted_sum = torch.zeros(starts.size, dtype=torch.float64, device=device)
    real_sum = torch.zeros(starts.size, dtype=torch.float64, device=device)
    errors: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # per horizon, of the rollouts within bounds
    for step in range(longest):
        actions = torch.as_tensor(dataset.actions[starts + step], dtype=torch.float32, device=device)
        mean = model.predict(state, actions, elites)[0].mean(0)
        predicted_sum += mean[:, model.observation_dim].double()
        real_sum += torch.as_tensor(dataset.rewards[starts + step], device=device).double()
        state = state + mean[:, : model.observation_dim]
        if clip is not None:
            state = clip(state)
        alive &= (state.abs() <= model.prediction_bound).all(1) & predicted_sum.isfinite()
        state = torch.where(alive[:, None], state, torch.zeros_like(state))
        if step + 1 in horizons:
            truth = torch.as_tensor(dataset.next_observations[starts + step], device=device).double()
            errors[step + 1] = (
                ((state.double() - truth).square() / scale).mean(1)[alive],
                (predicted_sum - real_sum)[alive],
            )

    def mean_or_none(values: torch.Tensor) -> float | None:
        return float(values.mean()) if values.numel() else None

    return {
        "horizons": list(horizons),
        "normalized_mse": [mean_or_none(errors[h][0]) for h in horizons],
        "reward_error": [mean_or_none(errors[h][1]) for h in horizons],
        "reward_absolute_error": [mean_or_none(errors[h][1].abs()) for h in horizons],
        "starts": int(starts.size),
        "diverged": int((~alive).sum()),
    }


@torch.no_grad()
def prediction_errors(
    model: ProbabilisticEnsemble, inputs: torch.Tensor, targets: torch.Tensor
) -> tuple[np.ndarray, np.ndarray]:
    """Per transition: the uncertainty ``u(s, a) = max_i ||sigma_i(s, a)||_2`` over the elites (Section 4.1) and
    the error ``mean_i mu_i(s, a) - [s' - s, r]`` of the elites' mean prediction, both in raw units.

    :param inputs: raw ``[s, a]``, ``[N, obs_dim + action_dim]`` (:func:`~p3bench.dynamics.training.transition_arrays`).
    :param targets: raw ``[s' - s, r]``, ``[N, obs_dim + 1]``.
    :return: ``(u [N], error [N, obs_dim + 1])`` as float64 arrays.
    """
    uncertainties, errors = [], []
    elites = list(range(model.elites))
    for start in range(0, inputs.shape[0], CHUNK):
        chunk = inputs[start : start + CHUNK]
        mean, std = model.predict(
            chunk[:, : model.observation_dim], chunk[:, model.observation_dim :], elites
        )
        uncertainties.append(torch.linalg.vector_norm(std, dim=-1).amax(0).double().cpu())
        errors.append((mean.mean(0) - targets[start : start + CHUNK]).double().cpu())
    if not uncertainties:
        return np.zeros(0), np.zeros((0, model.target_dim))
    return torch.cat(uncertainties).numpy(), torch.cat(errors).numpy()


def model_card(
    model: ProbabilisticEnsemble,
    dataset: OfflineDataset,
    holdout_rows: np.ndarray,
    holdout_inputs: torch.Tensor,
    holdout_targets: torch.Tensor,
    seed: int,
) -> dict[str, Any]:
    """The card of the module docstring for a trained model (elites first) and its holdout split; the open-loop
    rollout applies the task's observation clip as the model envs do (``open_loop["clipped"]``; cards made
    before session 28 have no such key and did not clip). Where fewer than :data:`OPEN_LOOP_STARTS` holdout
    rows start a whole window, the starts are topped up with other rows of the data
    (``open_loop["starts_from_training_rows"]``; cards before session 30 have no such key and were not)."""
    env = dataset.metadata.get("env")
    clip = clip_function(env) if env in TASKS else None
    candidates = open_loop_starts(dataset, np.asarray(holdout_rows, dtype=np.int64), max(HORIZONS))
    if candidates.size > OPEN_LOOP_STARTS:
        generator = np.random.default_rng([seed, 4])
        candidates = np.sort(generator.choice(candidates, OPEN_LOOP_STARTS, replace=False))
    topped_up = 0
    if candidates.size < OPEN_LOOP_STARTS:
        # few holdout rows begin a 100-step window where episodes are short (random data: 7 of 5,000 on
        # hopper-random); the windows are mostly trained-on rows anyway (see the module docstring), so the
        # starts are topped up from the other rows rather than leaving E(100) to a handful of windows
        others = np.setdiff1d(np.arange(len(dataset), dtype=np.int64), candidates)
        others = open_loop_starts(dataset, others, max(HORIZONS))
        if others.size:
            generator = np.random.default_rng([seed, 5])
            extra = generator.choice(
                others, min(others.size, OPEN_LOOP_STARTS - candidates.size), replace=False
            )
            topped_up = int(extra.size)
            candidates = np.sort(np.concatenate([candidates, extra]))
    open_loop = open_loop_error(model, dataset, candidates, clip=clip)
    return {
        "holdout_mse_per_dimension": holdout_mse_per_dimension(model, holdout_inputs, holdout_targets),
        "open_loop": {**open_loop, "clipped": clip is not None, "starts_from_training_rows": topped_up},
    }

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
  mean state everywhere scores about 2). The starts are holdout transitions with at least ``max(h)`` further steps
  in their episode, so every horizon uses the same starts. The training holds out single transitions, not whole
  episodes: only the first step of each window is held out for sure, and about 90% of the later ones were
  trained on; ``E(h)`` measures how errors compound along the data, not generalization to unseen episodes. A
  rollout whose prediction leaves :data:`~p3bench.dynamics.ensemble.PREDICTION_BOUND` or is not finite counts as
  ``diverged`` and is left out of ``E``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.ensemble import ProbabilisticEnsemble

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


@torch.no_grad()
def open_loop_error(
    model: ProbabilisticEnsemble,
    dataset: OfflineDataset,
    starts: np.ndarray,
    horizons: Sequence[int] = HORIZONS,
) -> dict[str, Any]:
    """``E(h)`` of the module docstring from each row of ``starts`` (which must have ``max(horizons)`` further
    steps in their episode; see :func:`open_loop_starts`).

    :return: ``{"horizons", "normalized_mse" (one per horizon; None without a finite rollout), "starts",
        "diverged"}``.
    """
    longest = max(horizons)
    if starts.size == 0:
        return {
            "horizons": list(horizons),
            "normalized_mse": [None] * len(horizons),
            "starts": 0,
            "diverged": 0,
        }
    device = model.device
    variance = dataset.observations.astype(np.float64).var(axis=0)
    variance = torch.as_tensor(np.where(variance > 1e-12, variance, 1.0), device=device)
    state = torch.as_tensor(dataset.observations[starts], dtype=torch.float32, device=device)
    elites = list(range(model.elites))
    alive = torch.ones(starts.size, dtype=torch.bool, device=device)
    errors: dict[int, torch.Tensor] = {}  # per horizon: the error of the rollouts still within bounds
    for step in range(longest):
        actions = torch.as_tensor(dataset.actions[starts + step], dtype=torch.float32, device=device)
        mean, _ = model.predict(state, actions, elites)
        state = state + mean.mean(0)[:, : model.observation_dim]
        alive &= (state.abs() <= model.prediction_bound).all(1)
        state = torch.where(alive[:, None], state, torch.zeros_like(state))
        if step + 1 in horizons:
            truth = torch.as_tensor(dataset.next_observations[starts + step], device=device).double()
            errors[step + 1] = ((state.double() - truth).square() / variance).mean(1)[alive]
    normalized = [float(errors[h].mean()) if errors[h].numel() else None for h in horizons]
    return {
        "horizons": list(horizons),
        "normalized_mse": normalized,
        "starts": int(starts.size),
        "diverged": int((~alive).sum()),
    }


def model_card(
    model: ProbabilisticEnsemble,
    dataset: OfflineDataset,
    holdout_rows: np.ndarray,
    holdout_inputs: torch.Tensor,
    holdout_targets: torch.Tensor,
    seed: int,
) -> dict[str, Any]:
    """The card of the module docstring for a trained model (elites first) and its holdout split."""
    candidates = open_loop_starts(dataset, np.asarray(holdout_rows, dtype=np.int64), max(HORIZONS))
    if candidates.size > OPEN_LOOP_STARTS:
        generator = np.random.default_rng([seed, 4])
        candidates = np.sort(generator.choice(candidates, OPEN_LOOP_STARTS, replace=False))
    return {
        "holdout_mse_per_dimension": holdout_mse_per_dimension(model, holdout_inputs, holdout_targets),
        "open_loop": open_loop_error(model, dataset, candidates),
    }

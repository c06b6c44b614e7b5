"""Checks that a dataset is D4RL-shaped, finite, and fits its task; each failure says what and how to fix."""

from __future__ import annotations

import numpy as np

from p3bench.data.dataset import ARRAY_KEYS, BOOL_KEYS, OfflineDataset
from p3bench.errors import DatasetError
from p3bench.tasks import Task


def validate_dataset(dataset: OfflineDataset, task: Task, origin: str) -> None:
    """Raise :class:`DatasetError` unless ``dataset`` is a well-formed dataset of ``task``.

    :param origin: where the data came from (a path), named in every message.
    """
    arrays = dataset.arrays()
    length = len(dataset)
    if length == 0:
        raise DatasetError(
            f"{origin} holds no transitions.", "rebuild or re-import it from a non-empty source."
        )
    for key, array in arrays.items():
        expected_ndim = 2 if key in ("observations", "actions", "next_observations") else 1
        if array.ndim != expected_ndim:
            raise DatasetError(
                f"{origin}: '{key}' has shape {array.shape}, expected {expected_ndim} dimension(s).",
                "store it in D4RL's layout (observations (N, obs_dim), rewards (N,)).",
            )
        if array.shape[0] != length:
            lengths = ", ".join(f"{k}={v.shape[0]}" for k, v in arrays.items())
            raise DatasetError(
                f"{origin}: arrays have mismatched lengths ({lengths}).",
                "every key must hold one row per transition; re-export the file.",
            )
    for key, size, what in (
        ("observations", task.observation_dim, "observation"),
        ("next_observations", task.observation_dim, "observation"),
        ("actions", task.action_dim, "action"),
    ):
        if arrays[key].shape[1] != size:
            raise DatasetError(
                f"{origin}: '{key}' has {what} size {arrays[key].shape[1]}, but {task.gym_id} has {size}.",
                f"import it under a dataset name of the environment it was collected on (not '{task.name}').",
            )
    for key in ARRAY_KEYS:
        if key in BOOL_KEYS:
            continue
        finite = np.isfinite(arrays[key])
        if not finite.all():
            bad_rows = np.flatnonzero(~finite.reshape(length, -1).all(axis=1))
            raise DatasetError(
                f"{origin}: '{key}' holds {bad_rows.size} row(s) with NaN or inf (first at row {bad_rows[0]}).",
                "drop or repair those transitions before importing.",
            )

"""Read and write D4RL's HDF5 layout: one loader for our own files and real D4RL files alike.

Keys: ``observations``, ``actions``, ``rewards``, ``next_observations`` (float32), ``terminals``,
``timeouts`` (bool); D4RL's optional groups (``infos/``, ``metadata/``) are ignored on reading.
Our files add HDF5 attributes on the root (env id, dataset type, behaviour policy, seed, hash, ...).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from p3bench.common.files import atomic_path
from p3bench.data.dataset import ARRAY_KEYS, BOOL_KEYS, OfflineDataset
from p3bench.errors import DatasetError


def write_hdf5(dataset: OfflineDataset, destination: str | os.PathLike[str]) -> Path:
    """Write ``dataset`` atomically in D4RL's layout, with its metadata as root attributes.

    Metadata values that HDF5 cannot hold natively (dicts, lists) are stored as JSON strings.
    """
    destination = Path(destination)
    with atomic_path(destination) as temporary, h5py.File(temporary, "w") as handle:
        for key, array in dataset.arrays().items():
            dtype = np.bool_ if key in BOOL_KEYS else np.float32
            handle.create_dataset(key, data=np.asarray(array, dtype=dtype))
        for name, value in dataset.metadata.items():
            handle.attrs[name] = json.dumps(value) if isinstance(value, dict | list | tuple) else value
    return destination


def _attribute(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, str) and value[:1] in "[{":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value


#: numpy dtype kinds a D4RL array may have: bool, signed / unsigned integers, floats.
NUMERIC_KINDS = "biuf"
_KIND_NAMES = {
    "S": "byte strings",
    "U": "strings",
    "O": "Python objects (e.g. strings)",
    "c": "complex numbers",
}


def read_hdf5(path: str | os.PathLike[str]) -> OfflineDataset:
    """Read a D4RL-layout HDF5 file (ours or D4RL's) into memory.

    Rewards, terminals and timeouts stored as ``(N, 1)`` are flattened. Shapes and values are checked
    later by :func:`p3bench.data.validation.validate_dataset`, which needs the task.

    :raises DatasetError: when the file is missing, not HDF5, truncated, or lacks a D4RL key.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"No dataset file at {path}.", "check the path, or build/import the dataset first."
        )
    try:
        with h5py.File(path, "r") as handle:
            missing = [key for key in ARRAY_KEYS if key not in handle]
            if missing:
                raise DatasetError(
                    f"{path} lacks the D4RL key(s) {', '.join(missing)} (has: {', '.join(sorted(handle.keys()))}).",
                    "export all of observations, actions, rewards, next_observations, terminals, timeouts.",
                )
            arrays = {}
            for key in ARRAY_KEYS:
                kind = handle[key].dtype.kind
                if (
                    kind not in NUMERIC_KINDS
                ):  # numeric strings would convert silently, others fail as "corrupt"
                    raise DatasetError(
                        f"{path}: '{key}' holds {_KIND_NAMES.get(kind, 'non-numeric values')} "
                        f"(dtype {handle[key].dtype}), not numbers.",
                        f"store '{key}' as {'bool' if key in BOOL_KEYS else 'float32'} numbers (D4RL's layout) "
                        "and import the file again.",
                    )
                array = handle[key][()]
                if key in ("rewards", *BOOL_KEYS) and array.ndim == 2 and array.shape[1] == 1:
                    array = array[:, 0]
                arrays[key] = array.astype(np.bool_ if key in BOOL_KEYS else np.float32, copy=False)
            metadata = {name: _attribute(value) for name, value in handle.attrs.items()}
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as error:
        raise DatasetError(
            f"{path} is not a readable HDF5 file ({type(error).__name__}: {str(error).splitlines()[0]}).",
            "the file is truncated or corrupt: delete it and rebuild, re-import or re-download it.",
        ) from error
    return OfflineDataset(**arrays, metadata=metadata)

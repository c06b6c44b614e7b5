"""``p3bench data import``: real D4RL HDF5 files and local Minari datasets into the cache.

Imports are validated against the task of the name they are imported as and written like built
datasets (D4RL layout, our attributes, atomic). They are referenced as ``NAME@d4rl`` / ``NAME@minari``.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from p3bench import __version__
from p3bench.common.provenance import package_versions
from p3bench.data.dataset import OfflineDataset
from p3bench.data.hdf5 import read_hdf5, write_hdf5
from p3bench.data.names import DATASET_TYPES, DatasetName, parse_dataset_name
from p3bench.data.policies import file_sha256
from p3bench.data.registry import imported_path
from p3bench.data.rollouts import MAX_EPISODE_STEPS
from p3bench.data.validation import validate_dataset
from p3bench.errors import DatasetError, P3BenchError
from p3bench.tasks import TASKS, normalized_score


def clip_actions(dataset: OfflineDataset, origin: str) -> dict[str, Any]:
    """Clip actions outside the action space [-1, 1] into it, with a warning; return what was done (for the
    metadata). Clipped, not refused: MuJoCo clamps every control into its ``ctrlrange`` ([-1, 1] for all three
    tasks) before it acts, so the clipped value is the action the environment executed; the count is recorded
    so that a reader can judge the source."""
    outside = np.abs(dataset.actions) > 1.0
    count = int(outside.sum())
    if count:
        excess = float(np.abs(dataset.actions).max() - 1.0)
        rows = int(outside.any(axis=1).sum())
        print(
            f"p3bench: warning: {origin}: {count:,} action value(s) in {rows:,} transition(s) lie outside the "
            f"action space [-1, 1] (by up to {excess:.3g}); clipped into it (recorded as 'actions_clipped').",
            file=sys.stderr,
        )
        dataset.actions = np.clip(dataset.actions, -1.0, 1.0)
        return {"actions_clipped": count, "actions_clipped_rows": rows, "actions_max_excess": excess}
    return {"actions_clipped": 0}


def _finish(dataset: OfflineDataset, name: DatasetName, provenance: dict[str, Any]) -> Path:
    validate_dataset(dataset, name.task, provenance["imported_from"])
    provenance = {**provenance, **clip_actions(dataset, provenance["imported_from"])}
    dataset.metadata = {"max_episode_steps": MAX_EPISODE_STEPS}
    complete = dataset.complete_episode_mask()
    returns = dataset.episode_returns()[complete]
    dataset.metadata = {
        **provenance,
        "name": str(name),
        "env": name.env,
        "env_id": name.task.gym_id,
        "dataset_type": name.dataset_type,
        "size": len(dataset),
        "seed": -1,
        "generator_version": 0,
        "behavior_policy": f"unknown ({provenance['source']} data)",
        "behavior_normalized_score": float(normalized_score(name.task, returns.mean()))
        if returns.size
        else float("nan"),
        "num_episodes": dataset.num_episodes,
        "num_complete_episodes": int(complete.sum()),
        "max_episode_steps": MAX_EPISODE_STEPS,
        "content_hash": dataset.content_hash(),
        "p3bench_version": __version__,
        "package_versions": package_versions(),
    }
    return write_hdf5(dataset, imported_path(name))


def import_d4rl(path: str | Path, name: str) -> Path:
    """Import a D4RL HDF5 file (e.g. ``hopper-medium-v2.hdf5``) as ``name`` (``hopper-medium``)."""
    parsed = parse_dataset_name(name)
    if parsed.source is not None:
        raise P3BenchError(f"--name '{name}' must not carry a source.", f"pass --name {parsed.base}.")
    parsed = DatasetName(parsed.env, parsed.dataset_type, "d4rl")
    dataset = read_hdf5(path)
    provenance = {
        "source": "d4rl",
        "imported_from": str(Path(path).resolve()),
        "original_sha256": file_sha256(path),
    }
    return _finish(dataset, parsed, provenance)


def infer_minari_name(dataset_id: str, env_id: str) -> str | None:
    """Guess the p3bench name of a Minari dataset (``mujoco/hopper/medium-v0`` -> ``hopper-medium``)."""
    env = next(
        (task.name for task in TASKS.values() if env_id.split("-")[0] == task.gym_id.split("-")[0]), None
    )
    kind = re.sub(r"-v\d+$", "", dataset_id.rsplit("/", 1)[-1])
    return f"{env}-{kind}" if env and kind in DATASET_TYPES else None


def minari_to_dataset(episodes: list[Any]) -> OfflineDataset:
    """Flatten Minari episodes (observations of length N + 1) into D4RL's layout.

    An episode whose last step is neither terminated nor truncated (recording stopped) gets a time-out
    at its end, so that episodes stay separate.
    """
    parts = []
    for episode in episodes:
        observations = np.asarray(episode.observations, dtype=np.float32)
        if observations.ndim != 2:
            raise DatasetError(
                f"Minari episode {episode.id} has observations of shape {observations.shape}.",
                "only flat Box observations (MuJoCo locomotion) can be imported.",
            )
        terminals = np.asarray(episode.terminations, dtype=bool)
        timeouts = np.asarray(episode.truncations, dtype=bool) & ~terminals
        if terminals.size and not (terminals[-1] or timeouts[-1]):
            timeouts[-1] = True
        parts.append(
            OfflineDataset(
                observations=observations[:-1],
                actions=np.asarray(episode.actions, dtype=np.float32),
                rewards=np.asarray(episode.rewards, dtype=np.float32).reshape(-1),
                next_observations=observations[1:],
                terminals=terminals,
                timeouts=timeouts,
            )
        )
    if not parts:
        raise DatasetError("The Minari dataset has no episodes.", "import a dataset that holds episodes.")
    lengths = {(len(p.observations), len(p.actions), len(p.rewards), len(p.terminals)) for p in parts}
    if any(len(set(entry)) != 1 for entry in lengths):
        raise DatasetError(
            "A Minari episode's observations (minus the final one), actions and rewards differ in length.",
            "the dataset is corrupt: recreate it with Minari.",
        )
    return OfflineDataset.concatenate(parts)


def import_minari(dataset_id: str, name: str | None = None) -> Path:
    """Import a local Minari dataset (under ``$MINARI_DATASETS_PATH``); needs the ``minari`` extra."""
    try:
        import minari
    except ImportError:
        raise P3BenchError(
            "Importing Minari datasets needs the minari package.", "pip install 'p3bench[minari]'."
        ) from None
    try:
        source = minari.load_dataset(dataset_id, download=False)
    except Exception as error:  # Minari raises several types for a missing or broken local dataset
        raise P3BenchError(
            f"Cannot open local Minari dataset '{dataset_id}' ({type(error).__name__}: {error}).",
            "check 'minari list local' and $MINARI_DATASETS_PATH; remote downloads are not possible here.",
        ) from error
    env_id = source.spec.env_spec.id if source.spec.env_spec is not None else ""
    # a p3bench export names itself; otherwise the id and env tell
    name = name or source.storage.metadata.get("p3bench_name") or infer_minari_name(dataset_id, env_id)
    if name is None:
        raise P3BenchError(
            f"Cannot tell which p3bench dataset '{dataset_id}' (env {env_id or 'unknown'}) is.",
            "pass --name ENV-TYPE, e.g. --name hopper-medium.",
        )
    parsed = parse_dataset_name(name)
    dataset = minari_to_dataset(list(source.iterate_episodes()))
    provenance = {"source": "minari", "imported_from": f"minari:{dataset_id}", "minari_env_id": env_id}
    return _finish(dataset, DatasetName(parsed.env, parsed.dataset_type, "minari"), provenance)

"""``p3bench data export --minari``: a built dataset as a Minari dataset, written with Minari's own API.

Id scheme: ``p3bench/<env>/<type>-v<generator version>``, e.g. ``p3bench/hopper/medium-replay-v2``: the
``p3bench`` namespace keeps our data apart from Farama's ``mujoco/<env>/...-v0`` (a different recipe), the
``<env>`` level follows Minari's own MuJoCo layout, and the Minari version is the generator version, so a
rebuild that changes content gets a new id. A non-default size or seed adds ``-n<size>-s<seed>`` to the
dataset part (``p3bench/hopper/random-n5000-s0-v2``). Minari ids must end in ``-v<N>``: a suffix after the
version (``medium-replay-v0-p3bench``) does not parse.

Each D4RL-layout episode becomes one :class:`minari.data_collector.EpisodeBuffer`: observations ``s_0 ..
s_T`` (the final ``s'`` appended), ``terminations`` = ``terminals``, ``truncations`` = ``timeouts`` (the time
limit, or the end of a collection lane). ``p3bench data import --minari ID`` reads it back to the same arrays
(the same content hash). The dataset is written under a staging directory beside the target and renamed into
place, so an interrupted export leaves nothing under the id.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from p3bench.data.build import GENERATOR_VERSION, plan_build
from p3bench.data.dataset import OfflineDataset
from p3bench.data.names import ALL_NAMES, DatasetName, parse_dataset_name
from p3bench.data.registry import load_dataset
from p3bench.errors import P3BenchError

NAMESPACE = "p3bench"


@dataclass(frozen=True)
class MinariExport:
    """One dataset to export.

    :param name: the p3bench dataset name (a local build).
    :param dataset_id: the Minari id it is written as.
    :param size: transitions (``None``: the default size).
    :param seed: the build seed.
    """

    name: DatasetName
    dataset_id: str
    size: int | None = None
    seed: int = 0


def minari_root() -> Path:
    """``$MINARI_DATASETS_PATH``, else Minari's default ``~/.minari/datasets``."""
    configured = os.environ.get("MINARI_DATASETS_PATH")
    return Path(configured) if configured else Path.home() / ".minari" / "datasets"


def default_minari_id(name: DatasetName, size: int | None = None, seed: int = 0) -> str:
    """The id of the scheme above: ``p3bench/hopper/medium-replay-v2``."""
    default_size = plan_build(name).size
    variant = "" if (size in (None, default_size) and seed == 0) else f"-n{size or default_size}-s{seed}"
    return f"{NAMESPACE}/{name.env}/{name.dataset_type}{variant}-v{GENERATOR_VERSION}"


def plan_exports(
    reference: str, dataset_id: str | None = None, size: int | None = None, seed: int = 0, force: bool = False
) -> list[MinariExport]:
    """Check everything before any work: the names, that each is built, the ids, and existing ids.

    :param reference: a name, or ``all`` for the 15.
    :raises P3BenchError: an imported or unknown name, a dataset not built, ``--id`` with ``all``, a
        malformed id, or an id that exists without ``force``.
    """
    try:
        import minari  # noqa: F401
        from minari.dataset.minari_dataset import parse_dataset_id
    except ImportError:
        raise P3BenchError(
            "Exporting to Minari needs the minari package.", "pip install 'p3bench[minari]'."
        ) from None
    if reference == "all" and dataset_id is not None:
        raise P3BenchError("--id names one dataset; 'all' exports 15.", "drop --id, or export one name.")
    names = [parse_dataset_name(name) for name in (ALL_NAMES if reference == "all" else [reference])]
    exports = []
    for name in names:
        if name.source is not None:
            raise P3BenchError(
                f"'{name}' is imported data; only locally built datasets are exported.",
                f"export '{name.base}'.",
            )
        path = plan_build(name, size, seed).path
        if not path.exists():
            flags = (f" --size {size}" if size else "") + (f" --seed {seed}" if seed else "")
            raise P3BenchError(
                f"'{name}' is not built ({path}).", f"run 'p3bench data build {name}{flags}' first."
            )
        chosen = dataset_id or default_minari_id(name, size, seed)
        try:
            parse_dataset_id(chosen)
        except (ValueError, TypeError):
            raise P3BenchError(
                f"'{chosen}' is not a Minari dataset id.",
                "use NAMESPACE/NAME-vVERSION, e.g. p3bench/hopper/random-v2.",
            ) from None
        if (minari_root() / chosen).exists() and not force:
            raise P3BenchError(
                f"Minari dataset '{chosen}' already exists in {minari_root()}.",
                "pass --force to replace it, or --id to write another id.",
            )
        exports.append(MinariExport(name, chosen, size, seed))
    return exports


def episode_buffers(dataset: OfflineDataset) -> Iterator[Any]:
    """The dataset's episodes as Minari ``EpisodeBuffer`` objects, in order."""
    from minari.data_collector import EpisodeBuffer

    for index, (start, end) in enumerate(zip(dataset.episode_starts, dataset.episode_ends, strict=True)):
        stop = end + 1
        yield EpisodeBuffer(
            id=index,
            observations=np.concatenate(
                [dataset.observations[start:stop], dataset.next_observations[end : end + 1]]
            ),
            actions=dataset.actions[start:stop],
            rewards=dataset.rewards[start:stop],
            terminations=dataset.terminals[start:stop],
            truncations=dataset.timeouts[start:stop],
        )


@contextlib.contextmanager
def _minari_path(root: Path) -> Iterator[None]:
    """Point Minari at ``root`` for the block (it reads ``$MINARI_DATASETS_PATH`` on every call)."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if previous is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _description(dataset: OfflineDataset) -> str:
    meta = dataset.metadata
    return (
        f"p3bench {meta['name']} (generator version {meta['generator_version']}, seed {meta['seed']}, "
        f"{len(dataset):,} transitions in {dataset.num_episodes:,} episodes): D4RL's '{meta['dataset_type']}' "
        f"recipe on Gymnasium {meta['env_id']}. Behaviour policy: {meta['behavior_policy']}; its normalized "
        f"score over the data's own complete episodes: {meta['behavior_normalized_score']:.1f}. "
        f"Content hash (SHA-256 of the D4RL arrays): {meta['content_hash']}. Reference scores are D4RL's."
    )


def export_minari(export: MinariExport, chunk_episodes: int = 500) -> Path:
    """Write one dataset with ``minari.create_dataset_from_buffers``; return its directory.

    An existing id is replaced only after the new dataset is complete (the caller has checked ``force``).
    """
    import gymnasium as gym
    import minari
    from minari.namespace import create_namespace, list_local_namespaces

    dataset = load_dataset(str(export.name), export.size, export.seed)
    meta = dataset.metadata
    task = export.name.task
    versions = meta.get("package_versions") or {}
    requirements = [
        f"{package}>={versions[package]}" for package in ("gymnasium", "mujoco") if package in versions
    ]
    root = minari_root()
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".p3bench-export-", dir=root))
    try:
        buffers = episode_buffers(dataset)
        with (
            _minari_path(staging),
            warnings.catch_warnings(),
            tqdm(total=dataset.num_episodes, desc=f"export {export.dataset_id}", unit="episode") as bar,
        ):
            warnings.simplefilter("ignore", UserWarning)  # Minari's notes on the unset code_permalink / email
            first = [buffer for _, buffer in zip(range(chunk_episodes), buffers, strict=False)]
            written = minari.create_dataset_from_buffers(
                dataset_id=export.dataset_id,
                buffer=first,
                env=gym.spec(task.gym_id),
                eval_env=gym.spec(task.gym_id),
                algorithm_name=f"p3bench generator {meta['generator_version']}: {meta['behavior_policy']}",
                author="p3bench",
                ref_min_score=task.ref_min_score,
                ref_max_score=task.ref_max_score,
                description=_description(dataset),
                requirements=requirements,
            )
            bar.update(len(first))
            while chunk := [buffer for _, buffer in zip(range(chunk_episodes), buffers, strict=False)]:
                written.update_dataset_from_buffer(chunk)
                bar.update(len(chunk))
            written.storage.update_metadata(
                {
                    "p3bench_name": meta["name"],
                    "p3bench_generator_version": int(meta["generator_version"]),
                    "p3bench_content_hash": meta["content_hash"],
                    "p3bench_seed": int(meta["seed"]),
                    "p3bench_size": len(dataset),
                    "p3bench_version": meta.get("p3bench_version", ""),
                    "behavior_policy": meta["behavior_policy"],
                    "behavior_normalized_score": float(meta["behavior_normalized_score"]),
                    "behavior_checkpoint_scores": list(meta.get("behavior_checkpoint_scores") or []),
                }
            )
        namespace = export.dataset_id.rsplit("/", 1)[0] if "/" in export.dataset_id else None
        with _minari_path(root):
            if namespace is not None and namespace not in list_local_namespaces():
                create_namespace(namespace, description="p3bench: D4RL-style datasets on Gymnasium MuJoCo v5")
        target = root / export.dataset_id
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():  # --force: the old one goes only now that the new one is complete
            target.replace(staging / ".replaced")
        (staging / export.dataset_id).replace(target)
        return target
    finally:
        shutil.rmtree(staging, ignore_errors=True)

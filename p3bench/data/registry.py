"""Finding, loading and listing datasets in the cache: the one entry point later layers use."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from p3bench import paths
from p3bench.data.behavior import behavior_status
from p3bench.data.build import build_dataset, plan_build
from p3bench.data.dataset import OfflineDataset
from p3bench.data.hdf5 import read_hdf5
from p3bench.data.names import ALL_NAMES, DatasetName, parse_dataset_name
from p3bench.data.validation import validate_dataset
from p3bench.errors import DatasetError, P3BenchError


def imported_path(name: DatasetName) -> Path:
    """Where an imported dataset lives: ``datasets/<name>/<name>@<source>.hdf5``."""
    return paths.datasets_dir() / name.base / f"{name}.hdf5"


def dataset_path(reference: str | DatasetName, size: int | None = None, seed: int = 0) -> Path:
    """The cache path of a dataset reference (built: by its build plan; imported: by its source)."""
    name = reference if isinstance(reference, DatasetName) else parse_dataset_name(reference)
    if name.source is not None:
        return imported_path(name)
    return plan_build(name, size, seed).path


def read_dataset(path: Path, name: DatasetName) -> OfflineDataset:
    """Read and validate a cached file; a stored content hash that no longer matches is corruption."""
    dataset = read_hdf5(path)
    validate_dataset(dataset, name.task, str(path))
    stored = dataset.metadata.get("content_hash")
    if stored and stored != dataset.content_hash():
        raise DatasetError(
            f"{path} does not match its recorded content hash (the file was modified or is corrupt).",
            "delete it and rebuild or re-import it.",
        )
    return dataset


def load_dataset(
    reference: str, size: int | None = None, seed: int = 0, build_if_missing: bool = False
) -> OfflineDataset:
    """Load a dataset by reference (``hopper-medium``, ``hopper-medium@d4rl``), validated.

    :param build_if_missing: build a missing local dataset instead of raising.
    """
    name = parse_dataset_name(reference)
    path = dataset_path(name, size, seed)
    if not path.exists():
        if name.source is None and build_if_missing:
            path = build_dataset(name, size, seed)
        else:
            how = (
                f"p3bench data import --{name.source} ... --name {name.base}"
                if name.source
                else f"p3bench data build {name}"
                + (f" --size {size}" if size else "")
                + (f" --seed {seed}" if seed else "")
            )
            raise P3BenchError(f"Dataset '{name}' is not in the cache ({path}).", f"run '{how}'.")
    try:
        return read_dataset(path, name)
    except DatasetError as error:
        if name.source is not None:
            raise
        rebuild = (
            f"p3bench data build {name}"
            + (f" --size {size}" if size else "")
            + (f" --seed {seed}" if seed else "")
        )
        # a build replaces a cached file that is not intact, so this command works as it stands
        raise DatasetError(error.problem, f"run '{rebuild}' (it replaces the broken file).") from error


@dataclass(frozen=True)
class DatasetState:
    """One row of ``p3bench data list``: the file's facts where it exists (``None`` otherwise)."""

    name: str
    state: str
    path: Path | None
    detail: str
    transitions: int | None = None
    episodes: int | None = None
    behavior_score: float | None = None
    content_hash: str | None = None
    generator_version: int | None = None


def _built(name: str, state: str, path: Path, detail: str = "") -> DatasetState:
    """A row for a file in the cache, read from its attributes (not its arrays)."""
    import h5py

    try:
        with h5py.File(path, "r") as handle:
            attributes: dict[str, Any] = dict(handle.attrs)
            length = int(handle["rewards"].shape[0])
    except (OSError, KeyError):
        return DatasetState(name, state, path, f"unreadable: delete {path} and rebuild")
    score = attributes.get("behavior_normalized_score")
    episodes = attributes.get("num_episodes")
    version = attributes.get("generator_version")
    return DatasetState(
        name,
        state,
        path,
        detail,
        transitions=length,
        episodes=int(episodes) if episodes is not None else None,
        behavior_score=float(score) if score is not None else None,
        content_hash=str(attributes.get("content_hash", "")) or None,
        generator_version=int(version) if version is not None else None,
    )


def list_datasets() -> list[DatasetState]:
    """The 15 names with their state (built / can be built / needs a behaviour policy), then imported
    datasets and non-default builds found in the cache."""
    rows: list[DatasetState] = []
    default_paths: set[Path] = set()
    for base in ALL_NAMES:
        try:
            path = plan_build(base).path
        except P3BenchError:
            rows.append(
                DatasetState(
                    base, "needs a behaviour policy", None, f"p3bench behavior train {base.split('-')[0]}"
                )
            )
            continue
        default_paths.add(path)
        policies = "" if base.endswith("-random") else behavior_status(base.split("-")[0])
        source = f" [behaviour: {policies}]" if policies else ""
        if path.exists():
            rows.append(_built(base, "built", path, source.strip()))
        else:
            rows.append(DatasetState(base, "can be built", None, f"p3bench data build {base}{source}"))
    root = paths.datasets_dir()
    for path in sorted(root.glob("*/*.hdf5")) if root.exists() else []:
        if path in default_paths:
            continue
        state = "imported" if "@" in path.stem else "built (non-default size/seed/version)"
        rows.append(_built(path.stem, state, path))
    return rows

"""Dataset names: ``<env>-<type>``, e.g. ``walker2d-medium-replay``, and imported variants ``NAME@SOURCE``."""

from __future__ import annotations

from dataclasses import dataclass

from p3bench.tasks import TASKS, Task, get_task, unknown_name_error

#: Dataset types in D4RL's order of quality.
DATASET_TYPES: tuple[str, ...] = ("random", "medium", "medium-replay", "expert", "medium-expert")

#: Where an imported dataset came from; a built one has no source suffix.
IMPORT_SOURCES: tuple[str, ...] = ("d4rl", "minari")

ALL_NAMES: tuple[str, ...] = tuple(f"{env}-{kind}" for env in TASKS for kind in DATASET_TYPES)


@dataclass(frozen=True)
class DatasetName:
    """A parsed dataset reference.

    :param env: task name (``hopper``).
    :param dataset_type: one of :data:`DATASET_TYPES`.
    :param source: ``None`` for a locally built dataset, else one of :data:`IMPORT_SOURCES`.
    """

    env: str
    dataset_type: str
    source: str | None = None

    @property
    def base(self) -> str:
        """The name without an import source: ``hopper-medium``."""
        return f"{self.env}-{self.dataset_type}"

    @property
    def task(self) -> Task:
        """The task this dataset belongs to."""
        return get_task(self.env)

    def __str__(self) -> str:
        return self.base if self.source is None else f"{self.base}@{self.source}"


def parse_dataset_name(reference: str) -> DatasetName:
    """Parse ``hopper-medium`` or ``hopper-medium@d4rl``; an unknown name raises an error naming the closest.

    :raises P3BenchError: for an unknown name or source.
    """
    base, _, source = reference.partition("@")
    if base not in ALL_NAMES:
        raise unknown_name_error("dataset", base, list(ALL_NAMES))
    if source and source not in IMPORT_SOURCES:
        raise unknown_name_error("import source", source, list(IMPORT_SOURCES))
    env, _, dataset_type = base.partition("-")
    return DatasetName(env=env, dataset_type=dataset_type, source=source or None)

"""Every cache and output of p3bench lives under one home directory.

``$P3BENCH_HOME`` when set, otherwise the user's cache directory (``$XDG_CACHE_HOME/p3bench`` or
``~/.cache/p3bench``). Layout: ``datasets/``, ``behavior/``, ``models/``, ``runs/``.
"""

from __future__ import annotations

import os
from pathlib import Path

from p3bench.errors import P3BenchError


def home() -> Path:
    """Return the p3bench home directory (not created here)."""
    explicit = os.environ.get("P3BENCH_HOME")
    if explicit:
        return Path(explicit).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path("~/.cache").expanduser())
    return Path(cache) / "p3bench"


def datasets_dir() -> Path:
    """Directory holding built and imported datasets, one sub-directory per dataset name."""
    return home() / "datasets"


def behavior_dir() -> Path:
    """Directory holding behaviour-policy training runs, one sub-directory per environment."""
    return home() / "behavior"


def models_dir() -> Path:
    """Directory holding trained dynamics ensembles."""
    return home() / "models"


def model_sources() -> list[Path]:
    """Directories of trainings made on other machines (``$P3BENCH_MODEL_SOURCES``, separated by ``os.pathsep``;
    e.g. the repository's ``reports/models``): a training that the cache lacks continues from the directory of
    the same name in one of them (:func:`p3bench.dynamics.training.load_or_train`).

    :raises P3BenchError: a listed directory does not exist (a typo would silently train from scratch).
    """
    sources = [
        Path(part).expanduser() for part in os.environ.get("P3BENCH_MODEL_SOURCES", "").split(os.pathsep)
    ]
    sources = [source for source in sources if str(source) not in ("", ".")]
    for source in sources:
        if not source.is_dir():
            raise P3BenchError(
                f"P3BENCH_MODEL_SOURCES names {source}, which is not a directory.",
                "point it at a folder of model directories, e.g. the repository's reports/models, or unset it.",
            )
    return sources


def runs_dir() -> Path:
    """Directory holding learner runs and their evaluations."""
    return home() / "runs"

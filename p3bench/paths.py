"""Every cache and output of p3bench lives under one home directory.

``$P3BENCH_HOME`` when set, otherwise the user's cache directory (``$XDG_CACHE_HOME/p3bench`` or
``~/.cache/p3bench``). Layout: ``datasets/``, ``behavior/``, ``models/``, ``runs/``.
"""

from __future__ import annotations

import os
from pathlib import Path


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


def runs_dir() -> Path:
    """Directory holding learner runs and their evaluations."""
    return home() / "runs"

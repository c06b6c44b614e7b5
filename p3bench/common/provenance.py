"""What every result records about where it came from: package versions and the machine."""

from __future__ import annotations

import platform
from importlib import metadata

#: Distributions whose versions change results.
TRACKED_PACKAGES = (
    "p3bench",
    "numpy",
    "torch",
    "gymnasium",
    "mujoco",
    "stable-baselines3",
    "h5py",
    "pandas",
    "scipy",
    "rerun-sdk",
)


def package_versions() -> dict[str, str]:
    """Return ``{distribution: version}`` for the tracked packages (``"absent"`` when not installed)."""
    versions: dict[str, str] = {}
    for name in TRACKED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "absent"
    versions["python"] = platform.python_version()
    return versions

"""Small module-level tasks for worker-process tests: a spawned worker imports this module alone (not a test
module with its heavy imports), so it reaches its task within a second or two."""

from __future__ import annotations

import time

from p3bench.common.files import atomic_path


def write_slowly(path: str, seconds: float = 120.0) -> None:
    """Hold an atomic write of ``path`` open for ``seconds`` (its ``.partial`` file exists meanwhile)."""
    with atomic_path(path) as temporary:
        temporary.write_text("half")
        time.sleep(seconds)

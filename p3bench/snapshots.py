"""Learning-curve snapshots (issue 16, item 3; the paper's Fig. 3): every learner keeps its policies at fixed
fractions of its budget, so that the evaluator can score them in the real environment afterwards.

A learner's *progress* is the larger of the share of its update limit it has done and, when it has a wall-clock
limit, the share of that limit it has spent: whichever limit stops it, the snapshot at fraction ``f`` is taken
when ``f`` of that limit is used up. A snapshot is taken at the first check at or after its fraction, so it
records the updates and wall seconds it was actually taken at; the fractions still due when a learner stops
are taken from its final policies (the run record says which limit stopped it).

What a snapshot holds: P3, the population it is updating (its n policies, 2n in the extension phase), because
Algorithm 1's pool stays empty through the guided phase (the first ``T_g / (T_g + T_l)`` of its ES steps, 86%
on Table 4's schedule), so "the pool so far" would have no policy at most fractions; a baseline, the policy of
each of its candidates. Snapshots are written as a pool of their own, ``snapshots/`` beside the run's pool
(:data:`SNAPSHOT_DIRECTORY`), so that :func:`p3bench.pools.load_pool_actor` reads them and the evaluator scores
them as it scores any pool. Every entry carries ``fraction``, ``candidate``, ``updates`` and ``wall_seconds``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from p3bench.errors import P3BenchError

#: The fractions of the budget at which every learner keeps a snapshot (a config field of each learner).
DEFAULT_FRACTIONS: tuple[float, ...] = (0.1, 0.25, 0.5, 0.75, 1.0)
#: The snapshot pool's directory inside a run directory.
SNAPSHOT_DIRECTORY = "snapshots"


def check_fractions(fractions: Sequence[float]) -> None:
    """Snapshot fractions are strictly increasing numbers in (0, 1] (none: no snapshots).

    :raises P3BenchError: naming the offending value.
    """
    previous = 0.0
    for value in fractions:
        if not (math.isfinite(value) and previous < value <= 1.0):
            raise P3BenchError(
                f"snapshot_fractions must be strictly increasing numbers in (0, 1], got {tuple(fractions)}.",
                "use e.g. (0.1, 0.25, 0.5, 0.75, 1.0), or () for no snapshots.",
            )
        previous = value


def budget_progress(
    updates: int, update_limit: int, elapsed_seconds: float = 0.0, budget_seconds: float | None = None
) -> float:
    """The share of its budget a learner has used: the larger of ``updates / update_limit`` and, with a
    wall-clock limit, ``elapsed_seconds / budget_seconds``."""
    progress = updates / max(update_limit, 1)
    if budget_seconds is not None and budget_seconds > 0:
        progress = max(progress, elapsed_seconds / budget_seconds)
    return progress


def due_fractions(fractions: Sequence[float], taken: int, progress: float) -> list[float]:
    """The fractions to snapshot now: those after the first ``taken`` that ``progress`` has reached."""
    return [fraction for fraction in fractions[taken:] if progress >= fraction]

"""A learner's clock: wall seconds and this process's CPU seconds, both carried over a resume.

Issue 16 matches every baseline candidate's *wall* clock to P3's learner. A wall second buys a learner a core only
when nothing else runs beside it: a candidate that shared its core (another busy process, a paused job) spent its
seconds waiting. The CPU seconds beside the wall seconds make that visible in the run record and the tables
(:func:`core_share`), so that "the baseline was starved" is answered from the record.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

#: Below this share of one core over its wall clock a one-thread CPU learner is called contended in the tables.
CONTENDED_SHARE = 0.9


class RunClock:
    """Wall and CPU seconds since a run started, including earlier sessions' (from a checkpoint).

    :param spent_seconds: wall seconds spent before this session.
    :param spent_cpu_seconds: CPU seconds spent before this session, or ``None`` when they are unknown (a
        checkpoint written before CPU time was kept): then :attr:`cpu_elapsed` is ``None`` for the rest of the run.
    """

    def __init__(self, spent_seconds: float = 0.0, spent_cpu_seconds: float | None = 0.0) -> None:
        self._origin = time.perf_counter() - float(spent_seconds)
        self._cpu_origin = (
            None if spent_cpu_seconds is None else time.process_time() - float(spent_cpu_seconds)
        )

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self._origin

    @property
    def cpu_elapsed(self) -> float | None:
        """This process's CPU seconds (all its threads) since the run started, or ``None`` when unknown."""
        return None if self._cpu_origin is None else time.process_time() - self._cpu_origin


def core_share(cpu_seconds: float | None, wall_seconds: float | None) -> float | None:
    """CPU seconds per wall second: about 1 for a one-thread learner that had its core, less when it waited."""
    if cpu_seconds is None or not wall_seconds:
        return None
    return float(cpu_seconds) / float(wall_seconds)


def known_total(seconds: Sequence[float | None]) -> float | None:
    """The sum of a run's candidates' CPU seconds, or ``None`` when any is unknown (an older checkpoint)."""
    if any(value is None for value in seconds):
        return None
    return float(sum(seconds))  # type: ignore[arg-type]

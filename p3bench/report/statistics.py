"""Mean, spread and bootstrap confidence intervals of reported scores, deterministically.

A table cell summarizes one method on one dataset setting. With several seeds its values are the per-seed
scores (each the mean over the selected policy's report episodes); with one seed they are that policy's
per-episode scores. Either way the cell reports the mean, the population standard deviation (``ddof = 0``,
as the evaluator's per-policy ``score_std``) and a percentile bootstrap interval of the mean:
:data:`BOOTSTRAP_RESAMPLES` resamples with replacement drawn by ``numpy.random.default_rng(BOOTSTRAP_SEED)``,
so that regenerating a report gives the same bytes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Spread:
    """The summary of one cell.

    :param mean: the mean of ``values``.
    :param std: their population standard deviation (0 for one value).
    :param ci_low, ci_high: the percentile bootstrap interval of the mean at :data:`CONFIDENCE`.
    :param count: how many values.
    :param over: what the values are: ``seeds`` or ``episodes``.
    """

    mean: float
    std: float
    ci_low: float
    ci_high: float
    count: int
    over: str


def bootstrap_interval(
    values: Sequence[float],
    resamples: int = BOOTSTRAP_RESAMPLES,
    confidence: float = CONFIDENCE,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """The percentile bootstrap interval of the mean of ``values``.

    Every call draws from a fresh ``default_rng(seed)``, so the interval depends on the values alone.
    One value gives the degenerate interval ``[value, value]``.
    """
    data = np.asarray(values, dtype=np.float64)
    if data.size == 0:
        raise ValueError("no values to bootstrap")
    if data.size == 1:
        return float(data[0]), float(data[0])
    rng = np.random.default_rng(seed)
    means = data[rng.integers(0, data.size, size=(resamples, data.size))].mean(axis=1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return float(low), float(high)


def summarize(values: Sequence[float], over: str) -> Spread:
    """Mean, population std and bootstrap interval of ``values`` (per-seed or per-episode scores)."""
    data = np.asarray(values, dtype=np.float64)
    low, high = bootstrap_interval(data)
    return Spread(float(data.mean()), float(data.std()), low, high, int(data.size), over)

"""How well an estimate ranks a pool, and how much of the objective space a pool covers.

- Spearman's rho and Kendall's tau between estimated and true values over the policies (paper A.7, Fig. 6;
  DOPE's convention), from :mod:`scipy.stats`.
- regret@k: ``(max true - max true among the top k by estimate) / max true`` (REFERENCE.md), and DOPE's
  shift-invariant form that divides by ``max true - min true`` instead.
- The hypervolume of a set of 2-D objective vectors under maximization: the area they dominate above a
  reference point, by an exact sweep.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import stats

from p3bench.errors import P3BenchError


def rank_correlations(estimates: np.ndarray, truths: np.ndarray) -> dict[str, float]:
    """Spearman's rho and Kendall's tau (tau-b, which handles ties) of ``estimates`` against ``truths``.

    :return: ``{"spearman_rho", "kendall_tau"}``; NaN where either side is constant or has fewer than two
        policies (no ranking to compare).
    """
    estimates, truths = np.asarray(estimates, np.float64), np.asarray(truths, np.float64)
    if estimates.size < 2 or np.ptp(estimates) == 0 or np.ptp(truths) == 0:
        return {"spearman_rho": math.nan, "kendall_tau": math.nan}
    return {
        "spearman_rho": float(stats.spearmanr(estimates, truths).statistic),
        "kendall_tau": float(stats.kendalltau(estimates, truths).statistic),
    }


def regret_at_k(estimates: np.ndarray, truths: np.ndarray, k: int = 1, normalization: str = "best") -> float:
    """How much true value is lost by deploying the best of the top ``k`` policies by estimate.

    :param normalization: ``"best"``: divide by the best true value (REFERENCE.md's definition; NaN when the
        best true value is not positive, where the ratio has no meaning); ``"range"``: divide by
        ``best - worst`` true value (DOPE's normalization, unchanged by shifting the values).
    :return: 0 when the top-``k`` contain the truly best policy.
    """
    estimates, truths = np.asarray(estimates, np.float64), np.asarray(truths, np.float64)
    top = np.argsort(-estimates, kind="stable")[:k]  # ties go to the lower index
    best, chosen = truths.max(), truths[top].max()
    if normalization == "best":
        scale = best if best > 0 else math.nan
    elif normalization == "range":
        scale = best - truths.min()
        if scale == 0:
            return 0.0
    else:
        raise ValueError(f"normalization must be 'best' or 'range', not {normalization!r}")
    return float((best - chosen) / scale)


def hypervolume_2d(points: np.ndarray, reference: np.ndarray) -> float:
    """The area dominated by ``points`` ``[K, 2]`` and bounded below by ``reference``, both objectives maximized.

    Exact sweep: sort by the first objective, descending; each point adds the strip between its second
    objective and the best second objective of the points before it, ``(x - ref_x) * max(0, y - y_best)``.
    The running best is a cumulative maximum, so no loop runs over the points. Points that do not strictly
    exceed the reference in both objectives add nothing.
    """
    points = np.asarray(points, np.float64).reshape(-1, 2)
    reference = np.asarray(reference, np.float64)
    points = points[np.all(points > reference, axis=1)]
    if points.size == 0:
        return 0.0
    order = np.lexsort((-points[:, 1], -points[:, 0]))  # x descending, ties: y descending
    x, y = points[order, 0], points[order, 1]
    best_y = np.maximum.accumulate(y)
    previous = np.concatenate([[reference[1]], best_y[:-1]])
    return float(np.sum((x - reference[0]) * (best_y - previous)))


def finite_or_none(value: float | None) -> float | None:
    """A metric for JSON, which has no NaN: undefined (non-finite) values become ``None``."""
    return None if value is None or not math.isfinite(value) else float(value)


def agreement(values: np.ndarray, discounted: np.ndarray, undiscounted: np.ndarray) -> dict[str, Any]:
    """Ranks of ``values`` against the discounted truth (what an estimator estimates) and the undiscounted one
    (what a pool is ranked by), regret@1 in DOPE's range-normalized form, and the error of ``values`` against the
    discounted truth."""
    result: dict[str, Any] = {}
    for label, truth in (("discounted", discounted), ("undiscounted", undiscounted)):
        ranks = rank_correlations(values, truth)
        result[label] = {
            "spearman_rho": finite_or_none(ranks["spearman_rho"]),
            "kendall_tau": finite_or_none(ranks["kendall_tau"]),
            "regret_at_1": finite_or_none(regret_at_k(values, truth, 1, normalization="range")),
        }
    error = values - discounted
    result["absolute_error"] = float(np.abs(error).mean())
    result["relative_error"] = float(np.mean(np.abs(error) / np.maximum(np.abs(discounted), 1e-9)))
    result["bias"] = float(error.mean())
    return result


def plausible_range(rewards: Any, gamma: float) -> tuple[float, float]:
    """``[min r, max r] / (1 - gamma)`` over the data's rewards (a NumPy array or a tensor): the discounted values
    a policy can have if every reward it collects lies within the data's. FQE's (Algorithm 3) and LSTD-Q's targets
    are built from those rewards alone, so a V_hat outside this range is the estimator's extrapolation (a critic
    that diverged or has not converged: on the session-40 hopper bench one reached 7,993 against a range of -232
    to 545), not a value the data support. FQE's is a flag for a reader (``outside_range``), not a correction: a
    policy better than the data may truly lie above it; LSTD-Q clips into it (``clip_to_reward_bounds``)."""
    if not 0.0 <= gamma < 1.0:
        raise P3BenchError(f"A plausible value range needs gamma in [0, 1), not {gamma}.", "use gamma < 1.")
    return float(rewards.min()) / (1.0 - gamma), float(rewards.max()) / (1.0 - gamma)


def outside_range(values: np.ndarray, bounds: tuple[float, float]) -> list[int]:
    """The indices of ``values`` outside ``bounds`` (:func:`plausible_range`)."""
    low, high = bounds
    return [int(index) for index in np.flatnonzero((values < low) | (values > high))]


def range_flag(values: np.ndarray, rewards: Any, gamma: float) -> dict[str, Any]:
    """What an FQE estimate stores beside its values: ``plausible_range`` (:func:`plausible_range` of the data's
    rewards) and ``outside_range``, the policies whose V_hat leaves it (a diverged critic shows as one)."""
    bounds = plausible_range(rewards, gamma)
    return {"plausible_range": list(bounds), "outside_range": outside_range(values, bounds)}

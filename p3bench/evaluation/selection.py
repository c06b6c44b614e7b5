"""Choosing the one policy of a pool to deploy, and what the choice costs in the real environment.

- *online* (paper A.4, as used for Table 1): the best mean real return over all E episodes. The reported
  score is measured on the very episodes that chose the policy, so it is biased upwards (the maximum of
  noisy means); its cost is every real step of the M x E episodes.
- *held-out*: choose on the first ``K`` episodes of every policy, report the chosen policy's score on its
  remaining ``E - K`` episodes, which played no part in the choice (an unbiased estimate of the deployed
  score). Its cost is the real steps of the M x K selection episodes; the report episodes are evaluation.
- *offline* (paper A.4 with FQE, Algorithm 3 line 9): the argmax of an offline estimate; it costs no real
  steps, and is reported on all E episodes.

Ties go to the lowest pool index. A non-finite estimate (a diverged critic, a lost value) is never the offline
pick: ``np.argmax`` would return the first NaN.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from p3bench.errors import P3BenchError
from p3bench.evaluation.real_env import RealEvaluation


@dataclass(frozen=True)
class Selection:
    """One selected policy and its real-environment bookkeeping.

    :param method: ``online``, ``held-out`` or the offline estimator's name (``fqe``).
    :param policy: the selected policy's index in the pool.
    :param selection_episodes: the episode indices the choice looked at (empty for an offline choice).
    :param report_episodes: the episode indices its score is reported on.
    :param selection_real_steps: real steps spent to make the choice.
    :param report_real_steps: real steps of the report episodes of the chosen policy (evaluation, not selection).
    :param score_mean: mean D4RL normalized score (x100) over the report episodes.
    :param score_std: their standard deviation.
    :param return_mean: mean undiscounted return over the report episodes.
    """

    method: str
    policy: int
    selection_episodes: list[int]
    report_episodes: list[int]
    selection_real_steps: int
    report_real_steps: int
    score_mean: float
    score_std: float
    return_mean: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _report(
    evaluation: RealEvaluation,
    method: str,
    policy: int,
    selection_episodes: list[int],
    report_episodes: list[int],
    selection_real_steps: int,
) -> Selection:
    scores = evaluation.scores[policy, report_episodes]
    return Selection(
        method=method,
        policy=policy,
        selection_episodes=selection_episodes,
        report_episodes=report_episodes,
        selection_real_steps=selection_real_steps,
        report_real_steps=int(evaluation.lengths[policy, report_episodes].sum()),
        score_mean=float(scores.mean()),
        score_std=float(scores.std()),
        return_mean=float(evaluation.returns[policy, report_episodes].mean()),
    )


def _only_candidate(evaluation: RealEvaluation, method: str) -> Selection | None:
    """A set of one candidate has nothing to choose: its only policy, reported on all E episodes, at 0 real
    steps to select (so that BC is not charged for a choice it does not make); ``None`` for two or more."""
    if evaluation.returns.shape[0] != 1:
        return None
    return _report(evaluation, method, 0, [], list(range(evaluation.returns.shape[1])), 0)


def online_selection(evaluation: RealEvaluation) -> Selection:
    """The policy with the best mean real return over all E episodes, reported on those same episodes (one
    candidate: :func:`_only_candidate`)."""
    if (only := _only_candidate(evaluation, "online")) is not None:
        return only
    policy = int(np.argmax(evaluation.returns.mean(1)))
    episodes = list(range(evaluation.returns.shape[1]))
    return _report(evaluation, "online", policy, episodes, episodes, evaluation.real_steps)


def held_out_selection(evaluation: RealEvaluation, selection_episodes: int) -> Selection:
    """Choose on episodes ``0..K-1`` of every policy; report on the chosen policy's episodes ``K..E-1`` (one
    candidate: :func:`_only_candidate`).

    :param selection_episodes: K, with ``1 <= K < E`` so that at least one fresh episode remains.
    """
    episodes = evaluation.returns.shape[1]
    if not 1 <= selection_episodes < episodes:
        raise P3BenchError(
            f"Held-out selection needs 1 <= selection episodes < episodes; got {selection_episodes} of "
            f"{episodes}.",
            "pass --selection-episodes K with K below --episodes E (e.g. E = 10, K = 3).",
        )
    if (only := _only_candidate(evaluation, "held-out")) is not None:
        return only
    chosen = list(range(selection_episodes))
    policy = int(np.argmax(evaluation.returns[:, chosen].mean(1)))
    return _report(
        evaluation,
        "held-out",
        policy,
        chosen,
        list(range(selection_episodes, episodes)),
        int(evaluation.lengths[:, chosen].sum()),
    )


def offline_selection(evaluation: RealEvaluation, estimates: np.ndarray, method: str = "fqe") -> Selection:
    """The argmax of an offline value estimate (no real steps) over its finite values, reported on all E
    episodes."""
    values = np.asarray(estimates, dtype=np.float64)
    finite = np.isfinite(values)
    if not finite.any():
        raise P3BenchError(
            f"The {method} estimate has no finite value for any of the {values.size} policies, so it picks none.",
            "rerun the estimator (e.g. with more steps or a smaller learning rate), or leave it out.",
        )
    policy = int(np.argmax(np.where(finite, values, -np.inf)))
    return _report(evaluation, method, policy, [], list(range(evaluation.returns.shape[1])), 0)

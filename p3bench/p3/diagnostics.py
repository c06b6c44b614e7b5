"""What a P3 run achieved against its targets: are the n Pareto policies ordered as their reference
vectors, and does each final KL lie within |psi| (section 4.2.1)? Read from the run's history."""

from __future__ import annotations

from typing import Any

import numpy as np

from p3bench.p3.two_stage import STAGE_NAMES


def stage_shares(history: list[dict[str, Any]]) -> dict[str, float]:
    """The share of policy-updates spent in each stage of Algorithm 2."""
    counts = dict.fromkeys(STAGE_NAMES, 0)
    for record in history:
        for stage in record["stages"]:
            counts[stage] += 1
    total = max(sum(counts.values()), 1)
    return {stage: count / total for stage, count in counts.items()}


def guided_outcome(history: list[dict[str, Any]], psi: float) -> dict[str, Any]:
    """The n policies at the end of the guided phase (T_g updates towards v_1..v_n).

    ``ordered`` is true when normalized J^r decreases and J^u increases from pi_1 to pi_n, as v_1..v_n do
    (Eq. 5); ``kl`` is each policy's KL to its reference vector, and ``within_threshold`` whether it is at
    most |psi|. The values are those of the last guided update (its J(theta_t) estimate).
    """
    guided = [record for record in history if record["phase"] in ("guided", "stored")]
    if not guided:
        return {}
    last = guided[-1]
    objectives = np.asarray(last["normalized_objectives"])
    kl = -np.asarray(last["constraint"])
    ordered = bool(np.all(np.diff(objectives[:, 0]) <= 0) and np.all(np.diff(objectives[:, 1]) >= 0))
    return {
        "update": last["update"],
        "references": last["references"],
        "normalized_objectives": objectives.tolist(),
        "raw_objectives": last["objectives"],
        "kl": kl.tolist(),
        "within_threshold": (kl <= abs(psi)).tolist(),
        "ordered": ordered,
    }

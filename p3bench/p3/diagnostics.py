"""What a P3 run achieved against its targets: are the n Pareto policies ordered as their reference
vectors, does each final KL lie within |psi| (section 4.2.1), and how often did each policy reach its target
region at all during the guided phase? Read from the run's history."""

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


def reach_by_vector(history: list[dict[str, Any]], psi: float) -> dict[str, Any]:
    """Per reference vector v_i, over the guided phase (Algorithm 2 run for T_g updates): the share of updates
    in each stage, the share whose J(theta_t) lies within |psi| of v_i (Eq. 6's constraint met: the updates that
    ascend by MGDA, Alg. 2 lines 10-11), and beside them
    the spread of the n policies' normalized objectives and the correlation of J^r with J^u across the n
    policies at each update.

    The stage shares say what each v_i's policy actually optimized: a v_i never reached is a policy that spends
    the whole phase in a single-objective correction (Alg. 2 lines 4-9), which Eq. 6 does not intend. The
    spread and correlation say why: the policies' means (the points Alg. 2 tests) can fill far less of the box
    that normalizes them (the min and max over all n x 2k trajectories, unless ``objective_box="policy-means"``)
    than the extreme vectors need, and where
    J^u tracks J^r (both count a hopper's alive steps) no policy can reach a vector off the diagonal.
    """
    guided = [record for record in history if record["phase"] in ("guided", "stored")]
    if not guided:
        return {}
    count = len(guided[0]["stages"])
    stages = np.array([record["stages"] for record in guided])
    kl = -np.array([record["constraint"] for record in guided])
    objectives = np.array([record["normalized_objectives"] for record in guided])  # [updates, n, 2]
    spread = objectives.max(1) - objectives.min(1)
    correlations = [
        float(np.corrcoef(update[:, 0], update[:, 1])[0, 1])
        for update in objectives
        if np.ptp(update[:, 0]) > 0 and np.ptp(update[:, 1]) > 0
    ]
    floored = [record["floored_share"] for record in guided if "floored_share" in record]
    return {
        "updates": len(guided),
        "references": guided[0]["references"],
        "stage_shares": [
            {stage: float(np.mean(stages[:, policy] == stage)) for stage in STAGE_NAMES}
            for policy in range(count)
        ],
        "within_threshold_share": (kl <= abs(psi)).mean(0).tolist(),
        "median_spread": np.median(spread, 0).tolist(),
        "median_correlation": float(np.median(correlations)) if correlations else None,
        # runs since session 32 record it: the share of rollouts at the floor in both objectives (Psi ties)
        "median_floored_share": float(np.median(floored)) if floored else None,
    }

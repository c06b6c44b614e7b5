"""The seed-1 row's pick over redrawn rollouts, and the pick of their mean (80 rollouts per policy).

Reads the ``p = None`` values of ``halting.py``'s outputs (seed 0 and ``--seed`` 10000 / 20000 / 30000, lane seeds
that do not overlap) and each pool's real scores: ``python reports/diagnosis/halting/redraws.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
POOLS = {
    "halfcheetah-medium-replay": "reports/sweep/p3-halfcheetah-medium-replay-paper-s0",
    "hopper-medium-replay-no-clip": "reports/sweep-no-clip/p3-hopper-medium-replay-paper-s0-no-clip",
}

for name, run in POOLS.items():
    real = np.array(
        [policy["score_mean"] for policy in json.loads(Path(run, "evaluation.json").read_text())["policies"]]
    )
    files = [HERE / f"{name}.json", *(HERE / f"{name}-seed{seed}.json" for seed in (10000, 20000, 30000))]
    draws = [np.array(json.loads(path.read_text())["rows"][0]["values"]) for path in files]
    picks = ", ".join(f"{real[np.argmax(values)]:.1f}" for values in draws)
    mean_pick = real[np.argmax(np.mean(draws, 0))]
    print(
        f"{name}: online best {real.max():.1f}; picks of 4 draws of 20 rollouts: {picks}; of their mean: {mean_pick:.1f}"
    )

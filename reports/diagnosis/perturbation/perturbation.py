"""How far one ES perturbation moves a start's actions on halfcheetah-random (issue 15's diagnosis).

For each stored pool (P3 with state normalization, and its no-state-normalization ablation) and for each of two
starts (the run's behaviour-cloned start, and a random initialization of the same shape), the mean absolute
action, its spread over states, and the mean absolute action change that a parameter perturbation of Table 4's
nu = 0.03 (Eq. 21's Gaussian direction) causes, over 4,096 dataset states and 30 perturbations::

    P3BENCH_HOME=... OMP_NUM_THREADS=1 python reports/diagnosis/perturbation/perturbation.py > perturbation.txt

Needs ``p3bench data build halfcheetah-random``; seconds on one thread.
"""

from __future__ import annotations

import torch

from p3bench.data.registry import load_dataset
from p3bench.p3.policy import BatchedPolicy, PolicyShape

NU = 0.03
RUNS = {
    "P3 (BC, normalized states)": "reports/sweep/p3-halfcheetah-random-paper-s0/pool.pt",
    "no-state-normalization (BC, raw states)": (
        "reports/issue15/runs/p3-halfcheetah-random-paper-s0-no-state-normalization/pool.pt"
    ),
}


def main() -> None:
    torch.manual_seed(0)
    observations = torch.as_tensor(load_dataset("halfcheetah-random").observations)
    states = observations[torch.randint(len(observations), (4096,))]
    for label, path in RUNS.items():
        pool = torch.load(path, weights_only=False)
        shape = PolicyShape(**pool["shape"])
        policy = BatchedPolicy(shape, pool["observation_mean"], pool["observation_std"])
        starts = {
            "its BC start": pool["start_parameters"],
            "a random init": shape.initial_parameters(torch.Generator().manual_seed(0)),
        }
        for name, theta in starts.items():
            base = policy(theta[None].expand(len(states), -1), states)
            changes = []
            for k in range(30):
                direction = torch.randn(theta.shape, generator=torch.Generator().manual_seed(k))
                moved = policy((theta + NU * direction)[None].expand(len(states), -1), states)
                changes.append((moved - base).abs().mean())
            print(
                f"{label:42s} {name:14s} |a| {base.abs().mean():.3f}  spread {base.std(0).mean():.3f}  "
                f"|da| per perturbation {torch.stack(changes).mean():.3f}"
            )


if __name__ == "__main__":
    main()

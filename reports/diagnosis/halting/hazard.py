"""A fall hazard learned from the data's own terminations, as a survival weight on the seed-1 row's model return.

The halting and MOPO-penalty families (``PREREGISTRATION.md``) failed because the ensemble is confident where it
is wrong: its rollouts of the clipped hopper-medium-replay pool's fast policies do not fall. This family asks the
data instead of the ensemble: a classifier ``q_k(s) = P(the episode terminates within k steps | s)``, fitted on the
dataset's own episodes (a step ``k`` or more before a termination or any step of an episode that did not
terminate within ``k`` is a 0; a step fewer than ``k`` before a termination a 1; steps within ``k`` of a
time-limit or collection end are left out, their label unknown), is read as a per-step hazard
``h = 1 - (1 - q_k)^(1/k)``, and a rollout's return is ``sum_t S_t r_hat_t`` with survival
``S_t = prod_{u <= t} (1 - h(s_u))`` (``s_u``: the model's observation before step ``u``), beside the task's
termination as the model env applies it. A dataset without terminations (halfcheetah) gives ``h = 0``: the row.

    python reports/diagnosis/halting/hazard.py reports/sweep/p3-hopper-medium-replay-paper-s0 -o out.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from torch import nn

from p3bench.data.dataset import OfflineDataset

# the sibling script, loaded from its file: reports/diagnosis is not a package
_spec = importlib.util.spec_from_file_location("halting", Path(__file__).with_name("halting.py"))
halting = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(halting)

WINDOWS = (10, 30, 100)


def fall_labels(dataset: OfflineDataset, window: int) -> tuple[np.ndarray, np.ndarray]:
    """``(labels, known)`` per transition: 1 when the episode terminates within ``window`` steps from it."""
    labels = np.zeros(len(dataset), dtype=np.float32)
    known = np.ones(len(dataset), dtype=bool)
    for start, end in zip(dataset.episode_starts, dataset.episode_ends, strict=True):
        to_end = end - np.arange(start, end + 1)  # 0 at the episode's last step
        if dataset.terminals[end]:
            labels[start : end + 1] = to_end < window
        else:
            known[start : end + 1] = to_end >= window
    return labels, known


class FallClassifier(nn.Module):
    """``q_k(s)`` for every window ``k`` at once: an MLP on the standardized observation, one logit per window."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, windows: int, hidden: int = 64) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        self.net = nn.Sequential(
            nn.Linear(mean.size, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, windows),
        )

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.net((observations - self.mean) / self.std)


def fit_classifier(
    dataset: OfflineDataset, steps: int = 4000, batch: int = 1024, seed: int = 0
) -> tuple[FallClassifier, dict]:
    """Fit :class:`FallClassifier` by masked BCE on 90% of the episodes; report the other 10%'s Brier score and
    positive rate per window (calibration, not only ranking, matters: ``q`` becomes a hazard)."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    labelled = [fall_labels(dataset, window) for window in WINDOWS]
    labels = np.stack([item[0] for item in labelled], 1)
    known = np.stack([item[1] for item in labelled], 1)
    episode = np.repeat(np.arange(dataset.num_episodes), dataset.episode_lengths())
    held = rng.random(dataset.num_episodes) < 0.1
    train = ~held[episode]
    observations = dataset.observations.astype(np.float32)
    model = FallClassifier(observations.mean(0), observations.std(0) + 1e-6, len(WINDOWS))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    rows = np.flatnonzero(train)
    x, y, m = (
        torch.as_tensor(observations),
        torch.as_tensor(labels),
        torch.as_tensor(known, dtype=torch.float32),
    )
    for _ in range(steps):
        pick = torch.as_tensor(rng.choice(rows, batch))
        loss = nn.functional.binary_cross_entropy_with_logits(model(x[pick]), y[pick], weight=m[pick])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    report = {}
    with torch.no_grad():
        test = torch.as_tensor(np.flatnonzero(~train))
        q = torch.sigmoid(model(x[test])).numpy()
    for column, window in enumerate(WINDOWS):
        mask = known[~train, column]
        truth = labels[~train, column][mask]
        report[str(window)] = {
            "heldout_positive_rate": float(truth.mean()) if truth.size else None,
            "heldout_mean_q": float(q[mask, column].mean()) if truth.size else None,
            "heldout_brier": float(((q[mask, column] - truth) ** 2).mean()) if truth.size else None,
            "heldout_brier_constant": float(truth.var()) if truth.size else None,
        }
    return model, report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--offset", type=int, default=1, help="model_seed_offset (1: the seed-1 row)")
    parser.add_argument("--rollouts", type=int, default=20)
    parser.add_argument("--horizon", type=int, default=1000)
    parser.add_argument("-o", "--output", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    pool = halting.load_scored_pool(args.run, args.offset, args.horizon, args.rollouts)
    dataset, env, seed, model, actor, real = (
        pool.dataset,
        pool.env,
        pool.model_seed,
        pool.model,
        pool.actor,
        pool.real,
    )
    started = time.perf_counter()
    terminates = bool(dataset.terminals.any())
    if terminates:
        classifier, calibration = fit_classifier(dataset)
        classifier.eval()

        def observe(observations: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return torch.sigmoid(classifier(torch.as_tensor(observations, dtype=torch.float32))).numpy()

        rewards, _, _, _, fall = halting.record_rollouts(
            model,
            env,
            actor,
            dataset.initial_observations,
            args.rollouts,
            args.horizon,
            seed=0,
            observe=observe,
        )
    else:  # no termination in the data: no hazard, the row as it stands
        calibration = {}
        rewards, _, _, _ = halting.record_rollouts(
            model, env, actor, dataset.initial_observations, args.rollouts, args.horizon, seed=0
        )
        fall = np.zeros((*rewards.shape, len(WINDOWS)), dtype=np.float32)
    wall = time.perf_counter() - started
    rows = []
    for column, window in enumerate((None, *WINDOWS)):
        if window is None:
            survival = np.ones_like(rewards)
        else:
            hazard = 1.0 - (1.0 - np.clip(fall[:, :, column - 1], 0.0, 1.0 - 1e-6)) ** (1.0 / window)
            survival = np.cumprod(1.0 - hazard, axis=1)
        values = (survival * rewards).sum(1).reshape(-1, args.rollouts).mean(1)
        pick = int(np.argmax(values))
        rows.append(
            {
                "window": window,
                "spearman": float(spearmanr(values, real).statistic),
                "pick": pick,
                "pick_score": float(real[pick]),
                "gap": float(real.max() - real[pick]),
                "values": values.tolist(),
            }
        )
        print(
            f"k={window!s:>4}  rho={rows[-1]['spearman']:+.2f}  pick {real[pick]:5.1f} (best {real.max():5.1f}, "
            f"gap {rows[-1]['gap']:5.1f})"
        )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(
        json.dumps(
            {
                "run": str(args.run),
                "model_seed": seed,
                "rollouts": args.rollouts,
                "horizon": args.horizon,
                "dataset_terminates": terminates,
                "calibration": calibration,
                "wall_seconds": wall,
                "rows": rows,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()

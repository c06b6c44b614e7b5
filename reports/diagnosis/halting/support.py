"""Halting the seed-1 row's model rollouts where they leave the data's (state, action) support.

The halting, MOPO-penalty and hazard families (``PREREGISTRATION.md``) asked the ensemble (its disagreement, its
uncertainty) or the behaviour data's falls where the clipped hopper-medium-replay pool's fast policies go; the
ensemble is confident where it is wrong there. This family asks the data's support directly, as kernel and
nearest-neighbour model-validity checks do: the model is trusted at an input ``(s, a)`` only as far as the
training data has inputs near it. A reference set ``R`` of 20,000 of the dataset's transitions (seeded) and a
calibration set ``C`` of 5,000 others give, in the dataset's standardized ``(s, a)`` space, the largest
nearest-neighbour distance of a data input to ``R``, ``d_C = max_{x in C} min_{y in R} ||x - y||``. Every policy's
rollouts (the seed-1 row's: ``model:gamma=1,horizon=1000,member_per=episode``, 20 per policy, each drawing its
elite) are halted at the first step whose model input has ``min_{y in R} ||x - y|| > c d_C`` (the halting step
earns 0, as :func:`halting.halted_estimates`), for ``c`` in ``SCALES``; ``c = None`` is the row itself.

    python reports/diagnosis/halting/support.py reports/sweep/p3-hopper-medium-replay-paper-s0 -o out.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import spearmanr

from p3bench.envs.model_env import ModelVectorEnv

# the sibling script, loaded from its file: reports/diagnosis is not a package
_spec = importlib.util.spec_from_file_location("halting", Path(__file__).with_name("halting.py"))
halting = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(halting)

SCALES = (0.75, 1.0, 1.5, 2.0, 3.0)
REFERENCE, CALIBRATION = 20_000, 5_000


class Support:
    """Nearest-neighbour distance of standardized ``(s, a)`` inputs to a fixed reference set of the data's."""

    def __init__(self, observations: np.ndarray, actions: np.ndarray, seed: int = 0) -> None:
        inputs = np.concatenate([observations, actions], axis=1).astype(np.float64)
        self.mean = inputs.mean(0)
        self.std = inputs.std(0) + 1e-6
        order = np.random.default_rng(seed).permutation(len(inputs))
        self.reference = torch.as_tensor(self._standardize(inputs[order[:REFERENCE]]), dtype=torch.float32)
        self.squared = (self.reference**2).sum(1)
        held = inputs[order[REFERENCE : REFERENCE + CALIBRATION]]
        self.calibration = float(
            self.distance(held[:, : observations.shape[1]], held[:, observations.shape[1] :]).max()
        )

    def _standardize(self, inputs: np.ndarray) -> np.ndarray:
        return (inputs - self.mean) / self.std

    @torch.no_grad()
    def distance(self, observations: np.ndarray, actions: np.ndarray, chunk: int = 1024) -> np.ndarray:
        """``min_{y in R} ||x - y||`` per row, by one GEMM per chunk (``|x|^2 - 2 x.y + |y|^2``)."""
        query = torch.as_tensor(
            self._standardize(np.concatenate([observations, actions], axis=1)), dtype=torch.float32
        )
        out = np.empty(len(query), dtype=np.float32)
        for first in range(0, len(query), chunk):
            block = query[first : first + chunk]
            squared = (block**2).sum(1, keepdim=True) - 2.0 * block @ self.reference.T + self.squared
            out[first : first + chunk] = squared.min(1).values.clamp_min(0.0).sqrt().numpy()
        return out


@torch.no_grad()
def record_distances(
    model: Any,
    env: str,
    actor: Any,
    starts: np.ndarray,
    support: Support,
    rollouts: int,
    horizon: int,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rewards, support distances of each step's model input and terminations, ``(policies * rollouts,
    horizon)``: the lanes, seeds and elite draws of :func:`halting.record_rollouts` (so ``c = None`` is the row)."""
    count = actor.policy_count
    lanes = count * rollouts
    vector = ModelVectorEnv(
        model, env, starts, num_envs=lanes, horizon=horizon, device=actor.device, member_per="episode"
    )
    observations, _ = vector.reset(seed=[seed + lane for lane in range(lanes)])
    policy_index = torch.arange(count).repeat_interleave(rollouts)
    rewards = np.zeros((lanes, horizon), dtype=np.float32)
    distances = np.zeros((lanes, horizon), dtype=np.float32)
    ended = np.zeros((lanes, horizon), dtype=bool)
    running = np.ones(lanes, dtype=bool)
    for step in range(horizon):
        actions = actor.act(policy_index, torch.as_tensor(observations))
        live = np.flatnonzero(running)
        distances[live, step] = support.distance(observations[live], actions.numpy()[live])
        observations, reward, terminated, truncated, _ = vector.step(actions)
        rewards[:, step] = np.where(running, reward[:, 0], 0.0)
        ended[:, step] = running & terminated
        running &= ~(terminated | truncated)
        if step % 100 == 0:
            print(f"step {step}: {running.sum()} of {lanes} lanes running", flush=True)
        if not running.any():
            break
    return rewards, distances, ended


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--offset", type=int, default=1, help="model_seed_offset (1: the seed-1 row)")
    parser.add_argument("--rollouts", type=int, default=20)
    parser.add_argument("--horizon", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0, help="the rollouts' seed (the evaluation's: 0)")
    parser.add_argument("-o", "--output", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    pool = halting.load_scored_pool(args.run, args.offset, args.horizon, args.rollouts)
    real = pool.real
    real_length = np.array([np.mean(policy["lengths"]) for policy in pool.evaluation["policies"]])
    started = time.perf_counter()
    support = Support(pool.dataset.observations, pool.dataset.actions)
    rewards, distances, ended = record_distances(
        pool.model,
        pool.env,
        pool.actor,
        pool.dataset.initial_observations,
        support,
        args.rollouts,
        args.horizon,
        args.seed,
    )
    wall = time.perf_counter() - started
    lanes_mean = np.where(distances > 0, distances, np.nan)  # the steps a lane ran
    policy_distance = np.nanmean(lanes_mean.reshape(real.size, -1), axis=1)
    rows = []
    for scale in (None, *SCALES):
        threshold = np.inf if scale is None else scale * support.calibration
        values, lengths = halting.halted_estimates(rewards, distances, ended, threshold, args.rollouts)
        top = np.argsort(-values)[:20]
        pick = int(np.argmax(values))
        rows.append(
            {
                "scale": scale,
                "threshold": None if scale is None else float(threshold),
                "spearman": float(spearmanr(values, real).statistic),
                "pick": pick,
                "pick_score": float(real[pick]),
                "gap": float(real.max() - real[pick]),
                "top20_model_length": float(lengths[top].mean()),
                "top20_real_length": float(real_length[top].mean()),
                "values": values.tolist(),
            }
        )
        print(
            f"c={scale!s:>4}  rho={rows[-1]['spearman']:+.2f}  pick {real[pick]:5.1f} (best {real.max():5.1f}, "
            f"gap {rows[-1]['gap']:5.1f})  top-20 length model {rows[-1]['top20_model_length']:6.1f} real "
            f"{rows[-1]['top20_real_length']:6.1f}"
        )
    best = np.argsort(-real)[:20]
    first = np.argsort(-np.array(rows[0]["values"]))[:20]
    print(
        f"d_C {support.calibration:.3f}; mean support distance along the rollouts: real-best 20 "
        f"{np.nanmean(policy_distance[best]):.3f}, the row's top-20 {np.nanmean(policy_distance[first]):.3f}; "
        f"{wall:.0f} s"
    )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(
        json.dumps(
            {
                "run": str(args.run),
                "model_seed": pool.model_seed,
                "calibration_distance": support.calibration,
                "reference": REFERENCE,
                "calibration": CALIBRATION,
                "rollouts": args.rollouts,
                "horizon": args.horizon,
                "seed": args.seed,
                "wall_seconds": wall,
                "policy_support_distance": policy_distance.tolist(),
                "rows": rows,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()

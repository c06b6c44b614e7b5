"""Does halting a model rollout where the ensemble disagrees make model-based selection termination-aware?

Issue 14's diagnosis on the clipped hopper-medium-replay pool: the seed-1 ensemble's rollouts of the pool's top
policies last 892-1,000 steps where MuJoCo's last 323-517 (the model does not predict the falls), so the model
return ranks "runs then falls" policies as if they ran 1,000 steps. This script rolls every policy of a stored
pool out in the estimator's ensemble once (the seed-1 row: ``model:gamma=1,horizon=1000,member_per=episode``,
20 rollouts), records every step's reward, disagreement ``d`` (MOReL's, ``StepResult.disagreement``) and the
task's termination, and scores, from that one recording, the estimates that halt each rollout at the first step
with ``d > max_D d / p`` (MOReL's threshold; the halting step earns 0, no penalty), for several ``p``.

Against the pool's real evaluation (``evaluation.json``, 10 MuJoCo episodes per policy) it prints, per ``p``:
Spearman with the real score, the pick's real score, its gap to the online best, and the mean model episode
length of the 20 highest estimates against their real length.

    python reports/diagnosis/halting/halting.py reports/sweep/p3-hopper-medium-replay-paper-s0 -o out.json
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from scipy.stats import spearmanr

from p3bench.baselines.config import published_default
from p3bench.baselines.morel import dataset_max_disagreement
from p3bench.dynamics.training import load_or_train
from p3bench.envs.model_env import ModelVectorEnv
from p3bench.evaluation.model_based import ModelBasedConfig, ensemble_config
from p3bench.evaluation.run import learner_model_seed, run_dataset
from p3bench.pools import load_pool_actor
from p3bench.runs import read_record

PESSIMISM = (0.5, 1.0, 1.5, 2.0, 3.0, 5.0)
LAMBDAS = (0.1, 0.3, 0.5, 1.0, 2.5, 5.0)


@torch.no_grad()
def record_rollouts(
    model: Any,
    env: str,
    actor: Any,
    starts: np.ndarray,
    rollouts: int,
    horizon: int,
    seed: int,
    stratify: bool = False,
    observe: Callable[[np.ndarray], np.ndarray] | None = None,
    clip_observations: bool = True,
) -> tuple[np.ndarray, ...]:
    """Rewards, disagreements, uncertainties and terminations ``(policies * rollouts, horizon)`` of one pass (the
    lanes of :func:`p3bench.envs.rollouts.policy_returns` with ``member_per=episode``, and ``stratify_members`` if
    ``stratify``); with ``observe``, also ``observe(s_t)`` of every lane's observation before each step, stacked
    ``(lanes, horizon, ...)`` as a fifth array (0 after a lane's episode ended)."""
    count = actor.policy_count
    lanes = count * rollouts
    vector = ModelVectorEnv(
        model,
        env,
        starts,
        num_envs=lanes,
        horizon=horizon,
        device=actor.device,
        member_per="episode",
        clip_observations=clip_observations,
    )
    observations, _ = vector.reset(seed=[seed + lane for lane in range(lanes)])
    if (
        stratify
    ):  # rollout j of a policy is elite j mod elites; else each lane draws its elite, as the row does
        vector.set_episode_members(torch.arange(lanes) % rollouts % int(model.elites))
    policy_index = torch.arange(count).repeat_interleave(rollouts)
    rewards = np.zeros((lanes, horizon), dtype=np.float32)
    disagreement = np.zeros((lanes, horizon), dtype=np.float32)
    uncertainty = np.zeros((lanes, horizon), dtype=np.float32)
    ended = np.zeros((lanes, horizon), dtype=bool)
    running = np.ones(lanes, dtype=bool)
    observed = None
    for step in range(horizon):
        if observe is not None:
            seen = observe(observations)
            if observed is None:
                observed = np.zeros((lanes, horizon, *seen.shape[1:]), dtype=np.float32)
            observed[running, step] = seen[running]
        actions = actor.act(policy_index, torch.as_tensor(observations))
        observations, reward, terminated, truncated, info = vector.step(actions)
        rewards[:, step] = np.where(running, reward[:, 0], 0.0)
        disagreement[:, step] = np.where(running, info["disagreement"], 0.0)
        uncertainty[:, step] = np.where(running, info["uncertainty"], 0.0)
        ended[:, step] = running & terminated
        running &= ~(terminated | truncated)
        if not running.any():
            break
    if observe is not None:
        return rewards, disagreement, uncertainty, ended, observed
    return rewards, disagreement, uncertainty, ended


def halted_estimates(
    rewards: np.ndarray, disagreement: np.ndarray, ended: np.ndarray, threshold: float, rollouts: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per policy: mean over rollouts of the return up to the first step with ``d > threshold`` (that step earns
    0, as a halt with penalty 0), and the mean length of those episodes."""
    lanes, horizon = rewards.shape
    halt = disagreement > threshold
    first_halt = np.where(halt.any(1), halt.argmax(1), horizon)
    first_end = np.where(ended.any(1), ended.argmax(1) + 1, horizon)
    # a natural termination at step t counts step t's reward; a halt at step t does not
    keep = np.arange(horizon)[None, :] < np.minimum(first_halt, first_end)[:, None]
    values = (rewards * keep).sum(1)
    lengths = np.minimum(first_halt + 1, first_end)
    return values.reshape(-1, rollouts).mean(1), lengths.reshape(-1, rollouts).mean(1)


class ScoredPool(NamedTuple):
    """A stored, scored pool with the seed-``offset`` ensemble it is rolled out in (the seed-1 row's)."""

    record: dict
    dataset: Any
    env: str
    model_seed: int
    model: Any
    actor: Any
    evaluation: dict
    real: np.ndarray


def load_scored_pool(run: Path, offset: int, horizon: int, rollouts: int) -> ScoredPool:
    """Load a run's dataset, pool, real scores (``evaluation.json``) and the ensemble of seed
    ``learner seed + offset`` (cached; trained if absent)."""
    record = read_record(run)
    dataset = run_dataset(run, record)
    config = ModelBasedConfig(gamma=1.0, horizon=horizon, member_per="episode", rollouts=rollouts)
    seed = learner_model_seed(record, 0) + offset
    model = load_or_train(dataset, ensemble_config(config), seed=seed, device="cpu", progress=False).model
    actor, _ = load_pool_actor(run, "cpu")
    evaluation = json.loads((run / "evaluation.json").read_text())
    real = np.array([policy["score_mean"] for policy in evaluation["policies"]])
    return ScoredPool(record, dataset, dataset.metadata["env"], seed, model, actor, evaluation, real)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--offset", type=int, default=1, help="model_seed_offset (1: the seed-1 row)")
    parser.add_argument("--rollouts", type=int, default=20)
    parser.add_argument("--horizon", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0, help="the rollouts' seed (the evaluation's: 0)")
    parser.add_argument(
        "--stratify", action="store_true", help="each policy's rollouts split evenly over the elites"
    )
    parser.add_argument(
        "--no-clip", action="store_true", help="model rollouts without the environment's velocity clip"
    )
    parser.add_argument("-o", "--output", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    pool = load_scored_pool(args.run, args.offset, args.horizon, args.rollouts)
    record, dataset, env, seed, model, actor = (
        pool.record,
        pool.dataset,
        pool.env,
        pool.model_seed,
        pool.model,
        pool.actor,
    )
    evaluation, real = pool.evaluation, pool.real
    real_length = np.array([np.mean(policy["lengths"]) for policy in evaluation["policies"]])
    started = time.perf_counter()
    largest = dataset_max_disagreement(
        model, torch.as_tensor(dataset.observations), torch.as_tensor(dataset.actions)
    )
    rewards, disagreement, uncertainty, ended = record_rollouts(
        model,
        env,
        actor,
        dataset.initial_observations,
        args.rollouts,
        args.horizon,
        seed=args.seed,
        stratify=args.stratify,
        clip_observations=not args.no_clip,
    )
    wall = time.perf_counter() - started
    rows = []
    for pessimism in (None, *PESSIMISM):
        threshold = np.inf if pessimism is None else largest / pessimism
        values, lengths = halted_estimates(rewards, disagreement, ended, threshold, args.rollouts)
        top = np.argsort(-values)[:20]
        pick = int(np.argmax(values))
        rows.append(
            {
                "pessimism": pessimism,
                "threshold": None if pessimism is None else float(threshold),
                "spearman": float(spearmanr(values, real).statistic),
                "pick": pick,
                "pick_score": float(real[pick]),
                "gap": float(real.max() - real[pick]),
                "top20_model_length": float(lengths[top].mean()),
                "top20_real_length": float(real_length[top].mean()),
                "length_spearman": float(spearmanr(lengths, real_length).statistic),
                "values": values.tolist(),
            }
        )
        print(
            f"p={pessimism!s:>4}  rho={rows[-1]['spearman']:+.2f}  pick {real[pick]:5.1f} "
            f"(best {real.max():5.1f}, gap {rows[-1]['gap']:5.1f})  top-20 length model "
            f"{rows[-1]['top20_model_length']:6.1f} real {rows[-1]['top20_real_length']:6.1f}  "
            f"length rho {rows[-1]['length_spearman']:+.2f}"
        )
    # the second family (PREREGISTRATION.md): MOPO's penalized return sum_t (r_t - lambda u_t) over the same
    # lanes, lambda from OfflineRL-Kit's per-dataset table (primary) and a grid (secondary)
    dataset_lambda = published_default("mopo", record["dataset"]["name"])
    penalized = []
    for penalty in (dataset_lambda, *LAMBDAS):
        values = (rewards - penalty * uncertainty).sum(1).reshape(-1, args.rollouts).mean(1)
        pick = int(np.argmax(values))
        penalized.append(
            {
                "lambda": penalty,
                "dataset_default": penalty == dataset_lambda,
                "spearman": float(spearmanr(values, real).statistic),
                "pick": pick,
                "pick_score": float(real[pick]),
                "gap": float(real.max() - real[pick]),
                "values": values.tolist(),
            }
        )
        print(
            f"lambda={penalty:<4} {'(dataset default)' if penalty == dataset_lambda else '':17} "
            f"rho={penalized[-1]['spearman']:+.2f}  pick {real[pick]:5.1f} (best {real.max():5.1f}, gap "
            f"{penalized[-1]['gap']:5.1f})"
        )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(
        json.dumps(
            {
                "run": str(args.run),
                "model_seed": seed,
                "max_disagreement": largest,
                "rollouts": args.rollouts,
                "horizon": args.horizon,
                "stratify": args.stratify,
                "seed": args.seed,
                "clip_observations": not args.no_clip,
                "wall_seconds": wall,
                "rows": rows,
                "penalized": penalized,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()

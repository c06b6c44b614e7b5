"""Learning curves (issue 16, item 3; the paper's Fig. 3): a run's snapshots scored in the real environment.

The snapshot pool (``snapshots/`` beside the run's pool, :mod:`p3bench.snapshots`) is scored by the evaluator
that scores every pool (:func:`~p3bench.evaluation.real_env.evaluate_in_real_env`: deterministic actions, the
same start states for every policy), ``episodes`` each (default 5), and ``curves.json`` is written beside
``evaluation.json``: one row per snapshot policy with its candidate, fraction of the budget, updates, wall seconds
and real normalized score (mean and std over the episodes, and each episode's). Which policy of a snapshot a
curve draws (P3: the best of the population, an oracle, or its mean; a baseline: its best candidate, an oracle,
or its published default) is the report's choice, and its figures say which.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from p3bench.common.files import write_json
from p3bench.evaluation.real_env import evaluate_in_real_env
from p3bench.pools import POOL_FILE, load_pool_actor
from p3bench.snapshots import SNAPSHOT_DIRECTORY

CURVES_FILE = "curves.json"
#: Real episodes per snapshot policy (issue 16: "5 episodes each is fine").
DEFAULT_CURVE_EPISODES = 5
#: The unit of P3's ``updates`` (Algorithm 1's T counts one update per policy and ES step).
P3_UPDATE_UNIT = "policy updates (ES steps x policies)"


def has_snapshots(directory: Path) -> bool:
    """Whether the run directory holds a snapshot pool."""
    return (directory / SNAPSHOT_DIRECTORY / POOL_FILE).exists()


def evaluate_curves(
    directory: Path,
    env: str,
    unit: str,
    episodes: int = DEFAULT_CURVE_EPISODES,
    seed: int = 0,
    device: str | torch.device = "cpu",
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, Any] | None:
    """Score the run's snapshots and write ``curves.json``; ``None`` (and nothing written) when the run has no
    snapshots.

    :param unit: what the snapshots' ``updates`` count (the run record's budget unit).
    :param seed: the episodes' seed (the evaluation's, so snapshots face the pool's first start states).
    """
    if not has_snapshots(directory):
        return None
    actor, entries = load_pool_actor(directory / SNAPSHOT_DIRECTORY, device)
    real = evaluate_in_real_env(env, actor, episodes, seed=seed, workers=workers, progress=progress)
    summary = real.summary()
    rows = [
        {
            **entry,
            "returns": real.returns[index].tolist(),
            "scores": real.scores[index].tolist(),
            "return_mean": float(summary["return_mean"][index]),
            "score_mean": float(summary["score_mean"][index]),
            "score_std": float(summary["score_std"][index]),
        }
        for index, entry in enumerate(entries)
    ]
    payload = {
        "run": directory.name,
        "env": real.env,
        "episodes": episodes,
        "seed": seed,
        "episode_seeds": real.seeds.tolist(),
        "unit": unit,
        "fractions": sorted({float(entry["fraction"]) for entry in entries}),
        "snapshots": rows,
        "real_steps": real.real_steps,
        "wall_seconds": real.wall_seconds,
    }
    write_json(directory / CURVES_FILE, payload)
    return payload

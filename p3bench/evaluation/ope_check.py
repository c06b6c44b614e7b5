"""``p3bench ope-check ENV``: off-policy estimators validated on policies of known value (the DOPE protocol,
Fu et al. 2021, "Benchmarks for Deep Off-Policy Evaluation", on this suite).

The policies are the env's shipped behaviour checkpoints, chosen evenly over their range of deterministic
scores (the stored evaluation of each checkpoint); their deterministic actions are what the estimators and
the ground truth evaluate, as for a pool. Ground truth is Monte Carlo in the real environment from its reset
distribution, which is the distribution of the dataset's episode starts that the estimators average over: for
each policy the mean discounted return at the estimators' gamma (what they estimate) and the mean undiscounted
return (the score a pool is ranked by), over ``episodes`` episodes with common seeds. Every estimator is fitted
on one dataset (default ``ENV-medium-replay``, which covers the checkpoints up to *medium*; the expert lies
outside its support, the hard case DOPE also includes; ``ENV-medium-replay+ENV-expert`` joins the expert's data
to cover it) and compared with both truths: Spearman, Kendall,
regret@1 in DOPE's normalized form ``(best - chosen) / (best - worst)``, and the absolute and relative error of
``V_hat`` against the discounted truth.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from p3bench import paths
from p3bench.common.files import read_json, write_json
from p3bench.common.provenance import package_versions
from p3bench.data.behavior import load_manifest
from p3bench.data.dataset import OfflineDataset
from p3bench.data.names import parse_dataset_name
from p3bench.data.policies import load_policy
from p3bench.data.registry import load_dataset
from p3bench.errors import P3BenchError
from p3bench.evaluation.estimators import Estimate, check_estimators, estimate_values
from p3bench.evaluation.metrics import agreement
from p3bench.evaluation.real_env import evaluate_in_real_env
from p3bench.pools import ModulePoolActor
from p3bench.tasks import get_task, normalized_score


@dataclass(frozen=True)
class BenchPolicy:
    """One checkpoint of the bench: its training step, file, and the stored score that placed it."""

    step: int
    path: Path
    stored_score: float
    sha256: str


def bench_policies(env: str, count: int) -> list[BenchPolicy]:
    """``count`` shipped checkpoints of ``env`` spread evenly over their deterministic scores (ends included)."""
    directory, manifest = load_manifest(env)
    shipped = [entry for entry in manifest["checkpoints"] if (directory / entry["file"]).exists()]
    if len(shipped) < 2:
        raise P3BenchError(
            f"{env} has {len(shipped)} shipped checkpoint(s).", "the bench needs at least two."
        )
    ordered = sorted(shipped, key=lambda entry: entry["deterministic_score"])
    positions = np.unique(np.round(np.linspace(0, len(ordered) - 1, min(count, len(ordered)))).astype(int))
    return [
        BenchPolicy(
            int(ordered[p]["step"]),
            directory / ordered[p]["file"],
            float(ordered[p]["deterministic_score"]),
            str(ordered[p].get("sha256", "")),
        )
        for p in positions
    ]


def _truth_path(env: str, policies: list[BenchPolicy], episodes: int, seed: int, gamma: float) -> Path:
    key = hashlib.sha256(
        json.dumps([env, [p.sha256 or str(p.path) for p in policies], episodes, seed, gamma]).encode()
    ).hexdigest()[:16]
    return paths.home() / "ope-check" / f"truth-{env}-{key}.json"


def ground_truth(
    env: str,
    actor: ModulePoolActor,
    policies: list[BenchPolicy],
    episodes: int,
    seed: int,
    gamma: float,
    workers: int | None,
) -> dict[str, Any]:
    """Monte Carlo values of the bench policies in the real environment (cached under ``$P3BENCH_HOME``)."""
    path = _truth_path(env, policies, episodes, seed, gamma)
    if path.exists():
        return read_json(path)
    real = evaluate_in_real_env(env, actor, episodes, seed=seed, workers=workers, discount=gamma)
    assert real.discounted_returns is not None
    truth = {
        "episodes": episodes,
        "seed": seed,
        "gamma": gamma,
        "discounted_mean": real.discounted_returns.mean(1).tolist(),
        "discounted_sem": (real.discounted_returns.std(1) / np.sqrt(episodes)).tolist(),
        "return_mean": real.returns.mean(1).tolist(),
        "score_mean": real.scores.mean(1).tolist(),
        "length_mean": real.lengths.mean(1).tolist(),
        "real_steps": real.real_steps,
        "wall_seconds": real.wall_seconds,
    }
    write_json(path, truth)
    return truth


def ope_check(
    env: str,
    dataset_name: str | None = None,
    dataset_size: int | None = None,
    estimator_specs: tuple[str, ...] = ("lstdq", "fqe-quick"),
    policy_count: int = 12,
    episodes: int = 20,
    seed: int = 0,
    device: str = "cpu",
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """The bench of the module docstring; returns what it stores (``$P3BENCH_HOME/ope-check/ENV-DATASET.json``)."""
    task = get_task(env)
    dataset_name = dataset_name or f"{task.name}-medium-replay"
    parts = dataset_name.split("+")
    for part in parts:
        if parse_dataset_name(part).env != task.name:
            raise P3BenchError(
                f"Dataset {part} is not a {task.name} dataset.", f"use {task.name}-* datasets."
            )
    estimators = check_estimators(list(estimator_specs))  # every check before any work
    policies = bench_policies(task.name, policy_count)
    actor = ModulePoolActor([load_policy(policy.path)[0] for policy in policies], device)
    gamma = estimators[0].gamma
    truth = ground_truth(task.name, actor, policies, episodes, seed, gamma, workers)
    # 'a+b' joins datasets end to end (e.g. medium-replay + expert, so that the expert's states are covered)
    loaded = [load_dataset(part, size=dataset_size, build_if_missing=True) for part in parts]
    generator = loaded[0].metadata.get("generator_version")
    dataset = (
        loaded[0]
        if len(loaded) == 1
        else OfflineDataset.concatenate(loaded, {"generator_version": generator})
    )
    discounted, undiscounted = np.array(truth["discounted_mean"]), np.array(truth["return_mean"])
    rows: list[dict[str, Any]] = []
    for estimator in estimators:
        torch.manual_seed(seed)
        estimate: Estimate = estimate_values(
            estimator, dataset, actor, seed=seed, progress=progress, env=task.name
        )
        rows.append({**estimate.as_dict(), **agreement(estimate.values, discounted, undiscounted)})
    payload = {
        "env": task.name,
        "dataset": {
            "name": dataset_name,
            "content_hash": dataset.content_hash(),
            "size": len(dataset),
            "generator_version": dataset.metadata.get("generator_version"),
        },
        "policies": [
            {"step": p.step, "file": p.path.name, "stored_score": p.stored_score, "sha256": p.sha256}
            for p in policies
        ],
        "truth": truth,
        "truth_scores": normalized_score(task.name, undiscounted).tolist(),
        "estimators": rows,
        "seed": seed,
        "device": device,
        "torch_threads": torch.get_num_threads(),
        "package_versions": package_versions(),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    path = bench_path(task.name, dataset_name, gamma)
    if path.exists():  # keep the rows of estimators run before on the same data, policies and truth
        before = read_json(path)
        if (before.get("dataset", {}).get("content_hash"), before.get("policies"), before.get("truth")) == (
            payload["dataset"]["content_hash"],
            payload["policies"],
            payload["truth"],
        ):
            specs = {row["estimator"] for row in rows}
            payload["estimators"] = [r for r in before["estimators"] if r["estimator"] not in specs] + rows
    write_json(path, payload)
    return payload


def bench_path(env: str, dataset_name: str, gamma: float) -> Path:
    """Where the bench of ``env`` on ``dataset_name`` at discount ``gamma`` is stored (every estimator run on
    it, one row each)."""
    return paths.home() / "ope-check" / f"{env}-{dataset_name}-gamma{gamma:g}.json"

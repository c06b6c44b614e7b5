"""What FQE's compute buys: rank agreement with the real returns against critic size and training steps.

The paper gives no critic size, learning rate or step count for FQE (Algorithm 3), and on a CPU they decide
whether FQE of a 250-policy pool takes minutes or hours. This measures the trade-off on a scored pool: for
each critic size, one FQE run of every critic to the largest step count, with ``V_hat`` computed at each
milestone on the way. FQE's minibatches are counter-based (seed, critic, iteration), so the first ``k``
iterations of a long run are exactly a ``k``-step run: the value at a milestone is the ``k``-step FQE's
value, and its cumulative wall time is the ``k``-step FQE's cost.

The true value of each policy is its mean real return from the run's ``evaluation.json`` (as in
:mod:`~p3bench.evaluation.run`), so the measurement spends no real steps. Results go to ``fqe_tradeoff.json``
beside the run (atomically).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from p3bench.common.files import read_json, write_json
from p3bench.data.dataset import OfflineDataset
from p3bench.errors import P3BenchError
from p3bench.evaluation.fqe import FittedQEvaluation, critic_step_flops, fqe_config
from p3bench.evaluation.metrics import finite_or_none, rank_correlations, regret_at_k
from p3bench.pools import load_pool_actor

TRADEOFF_FILE = "fqe_tradeoff.json"
DEFAULT_SIZES: tuple[tuple[int, ...], ...] = ((64, 64), (256, 256))
DEFAULT_MILESTONES: tuple[int, ...] = (250, 500, 1000, 2000)


def parse_sizes(text: str) -> tuple[tuple[int, ...], ...]:
    """``"64x64,256x256"`` -> ``((64, 64), (256, 256))``."""
    try:
        sizes = tuple(tuple(int(width) for width in item.split("x")) for item in text.split(",") if item)
    except ValueError:
        sizes = ()
    if not sizes or any(not size or min(size) < 1 for size in sizes):
        raise P3BenchError(
            f"Cannot read critic sizes {text!r}.",
            "write hidden widths joined by 'x', sizes by ',': 64x64,256x256.",
        )
    return sizes


def parse_milestones(text: str) -> tuple[int, ...]:
    """``"250,500,1000"`` -> ``(250, 500, 1000)``, sorted, each at least 1."""
    try:
        milestones = tuple(sorted({int(item) for item in text.split(",") if item}))
    except ValueError:
        milestones = ()
    if not milestones or milestones[0] < 1:
        raise P3BenchError(
            f"Cannot read step counts {text!r}.", "write positive integers joined by ',': 250,500,1000."
        )
    return milestones


def measure_fqe_tradeoff(
    directory: str | Path,
    dataset: OfflineDataset,
    sizes: tuple[tuple[int, ...], ...] = DEFAULT_SIZES,
    milestones: tuple[int, ...] = DEFAULT_MILESTONES,
    device: str | torch.device = "cpu",
    seed: int = 0,
    progress: bool = True,
    **overrides: Any,
) -> dict[str, Any]:
    """FQE of a scored run's pool at every (critic size, step count); write ``fqe_tradeoff.json``.

    :param directory: a run directory with a pool and ``evaluation.json`` (run ``p3bench eval`` first).
    :param dataset: the run's dataset (FQE's data D).
    :param sizes: critic hidden sizes to compare.
    :param milestones: step counts at which ``V_hat`` is read off (one run per size to the largest).
    :param overrides: other :class:`~p3bench.evaluation.fqe.FQEConfig` fields (learning rate, batch size).
    :return: what was written.
    """
    directory = Path(directory)
    evaluation_path = directory / "evaluation.json"
    if not evaluation_path.exists():
        raise P3BenchError(
            f"Run {directory} has no evaluation.json, so the pool's true values are unknown.",
            f"score it first: 'p3bench eval {directory}'.",
        )
    evaluation = read_json(evaluation_path)
    truths = np.array([policy["return_mean"] for policy in evaluation["policies"]], dtype=np.float64)
    actor, entries = load_pool_actor(directory, device)
    if len(entries) != truths.size:
        raise P3BenchError(
            f"evaluation.json scores {truths.size} policies but the pool holds {len(entries)}.",
            f"re-score the pool: 'p3bench eval {directory}'.",
        )
    rows: list[dict[str, Any]] = []
    for hidden in sizes:
        config = replace(fqe_config("paper", **overrides), hidden_sizes=tuple(hidden), steps=milestones[-1])
        fqe = FittedQEvaluation(dataset, actor, config, device=device, seed=seed)
        step_flops = critic_step_flops(
            fqe.inputs.shape[1], tuple(hidden), actor.policy_count, config.batch_size
        )
        elapsed = 0.0
        label = "x".join(map(str, hidden))
        with tqdm(range(milestones[-1]), desc=f"FQE {label}", unit="step", disable=not progress) as bar:
            for iteration in bar:
                started = time.perf_counter()
                losses = fqe.step(iteration)
                if iteration + 1 in milestones:
                    values = fqe.values().cpu().numpy().astype(np.float64)
                    elapsed += time.perf_counter() - started
                    correlations = rank_correlations(values, truths)
                    rows.append(
                        {
                            "hidden_sizes": list(hidden),
                            "steps": iteration + 1,
                            "wall_seconds": elapsed,
                            "critic_tflop": step_flops * (iteration + 1) / 1e12,
                            "spearman_rho": finite_or_none(correlations["spearman_rho"]),
                            "kendall_tau": finite_or_none(correlations["kendall_tau"]),
                            "regret_at_1": finite_or_none(regret_at_k(values, truths, 1, "best")),
                            "regret_at_1_range": finite_or_none(regret_at_k(values, truths, 1, "range")),
                            "mean_td_loss": float(losses.mean()),
                            "values": [finite_or_none(value) for value in values],
                        }
                    )
                    bar.set_postfix(rho=f"{correlations['spearman_rho']:.2f}", refresh=False)
                else:
                    elapsed += time.perf_counter() - started
    payload = {
        "run": directory.name,
        "policies": int(truths.size),
        "true_value": "mean undiscounted real return over the evaluation's episodes",
        "seed": seed,
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "config": {
            key: value
            for key, value in fqe_config("paper", **overrides).as_dict().items()
            if key not in ("hidden_sizes", "steps")
        },
        "rows": rows,
    }
    write_json(directory / TRADEOFF_FILE, payload)
    return payload

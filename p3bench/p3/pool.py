"""Saving and loading a Pareto policy pool: ``pool.pt`` holds the weights, ``pool.json`` the metadata.

``pool.pt`` also keeps the behaviour-cloned start of the run (``start_parameters``, when the run had one), so
that the pool can be compared with where it began (:mod:`p3bench.evaluation.diagnosis`); pools written before
it have none.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from p3bench.common.files import atomic_path, read_json, write_json
from p3bench.p3.algorithm import PoolResult
from p3bench.p3.policy import PolicyShape


def save_flat_pool(
    directory: Path,
    parameters: torch.Tensor,
    result: PoolResult,
    entries: list[dict[str, Any]],
    **metadata: Any,
) -> None:
    """Write flat parameter rows of ``result``'s policy shape and normalizer as a ``flat_mlp`` pool, atomically
    (weights first: the JSON marks a complete pool).

    :param metadata: further top-level fields of ``pool.json``.
    """
    with atomic_path(directory / "pool.pt") as temporary:
        torch.save(
            {
                "parameters": parameters,
                "shape": dataclasses.asdict(result.shape),
                "observation_mean": result.observation_mean,
                "observation_std": result.observation_std,
                **({} if result.start_parameters is None else {"start_parameters": result.start_parameters}),
            },
            temporary,
        )
    write_json(directory / "pool.json", {"kind": "flat_mlp", **metadata, "entries": entries})


def save_pool(directory: Path, result: PoolResult) -> None:
    """Write the pool's weights and metadata (:func:`save_flat_pool`)."""
    save_flat_pool(
        directory,
        result.parameters,
        result,
        result.entries,
        history=result.history,
        model_steps=result.model_steps,
    )


def save_snapshots(directory: Path, result: PoolResult) -> bool:
    """Write the run's learning-curve snapshots (the population at each snapshot fraction) as a pool in
    ``directory``, one entry per branch and snapshot: ``policy`` (its row), ``pi`` (pi_i), ``phase``,
    ``candidate`` (the branch),
    ``fraction``, ``update`` (ES steps done), ``updates`` (policy updates done, the unit of ``T``) and
    ``wall_seconds``. Returns whether there was any snapshot to write."""
    if not result.snapshots:
        return False
    entries: list[dict[str, Any]] = []
    for snapshot in result.snapshots:
        for branch in range(snapshot["parameters"].shape[0]):
            entries.append(
                {
                    "policy": len(entries),
                    "pi": snapshot["policy_of_branch"][branch],
                    "phase": snapshot["phase_of_branch"][branch],
                    "candidate": branch,
                    **{key: snapshot[key] for key in ("fraction", "update", "updates", "wall_seconds")},
                }
            )
    parameters = torch.cat([snapshot["parameters"] for snapshot in result.snapshots])
    save_flat_pool(directory, parameters, result, entries)
    return True


def load_pool(
    directory: Path,
) -> tuple[torch.Tensor, PolicyShape, torch.Tensor, torch.Tensor, list[dict[str, Any]]]:
    """The pool's flat parameters, policy shape, normalizer and entries."""
    payload = torch.load(directory / "pool.pt", weights_only=True)
    shape = payload["shape"]
    shape = PolicyShape(shape["observation_dim"], shape["action_dim"], tuple(shape["hidden_sizes"]))
    entries = read_json(directory / "pool.json")["entries"]
    return payload["parameters"], shape, payload["observation_mean"], payload["observation_std"], entries


def load_start_parameters(directory: Path) -> torch.Tensor | None:
    """The run's behaviour-cloned start ``[P]`` as :func:`save_pool` stored it, or ``None`` (no BC start, or a
    pool written before the start was kept)."""
    return torch.load(directory / "pool.pt", weights_only=True).get("start_parameters")

"""Saving and loading a Pareto policy pool: ``pool.pt`` holds the weights, ``pool.json`` the metadata."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from p3bench.common.files import atomic_path, read_json, write_json
from p3bench.p3.algorithm import PoolResult
from p3bench.p3.policy import PolicyShape


def save_pool(directory: Path, result: PoolResult) -> None:
    """Write the pool's weights and metadata atomically (weights first: the JSON marks a complete pool)."""
    with atomic_path(directory / "pool.pt") as temporary:
        torch.save(
            {
                "parameters": result.parameters,
                "shape": dataclasses.asdict(result.shape),
                "observation_mean": result.observation_mean,
                "observation_std": result.observation_std,
            },
            temporary,
        )
    write_json(
        directory / "pool.json",
        {
            "kind": "flat_mlp",
            "entries": result.entries,
            "history": result.history,
            "model_steps": result.model_steps,
        },
    )


def load_pool(
    directory: Path,
) -> tuple[torch.Tensor, PolicyShape, torch.Tensor, torch.Tensor, list[dict[str, Any]]]:
    """The pool's flat parameters, policy shape, normalizer and entries."""
    payload = torch.load(directory / "pool.pt", weights_only=True)
    shape = payload["shape"]
    shape = PolicyShape(shape["observation_dim"], shape["action_dim"], tuple(shape["hidden_sizes"]))
    entries = read_json(directory / "pool.json")["entries"]
    return payload["parameters"], shape, payload["observation_mean"], payload["observation_std"], entries

"""Shared fixtures: every test gets its own empty ``$P3BENCH_HOME``."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest


@pytest.fixture(autouse=True)
def p3bench_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    home = tmp_path / "p3bench_home"
    monkeypatch.setenv("P3BENCH_HOME", str(home))
    return home


@pytest.fixture
def no_shipped_policies(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Hide the behaviour policies shipped in the package (the state before any were shipped)."""
    from p3bench.data import behavior

    empty = tmp_path / "no_shipped_policies"
    empty.mkdir()
    monkeypatch.setattr(behavior, "SHIPPED_DIRECTORY", empty)
    return empty


def write_d4rl_file(
    path: Path, observation_dim: int = 11, action_dim: int = 3, length: int = 300, seed: int = 0
) -> dict:
    """Write a file in D4RL's published layout (as ``hopper-medium-v2.hdf5`` is laid out).

    Root datasets ``observations``, ``actions``, ``next_observations`` (float32, (N, d)), ``rewards`` (float32,
    (N,)), ``terminals``, ``timeouts`` (bool, (N,)), plus the ``infos/`` and ``metadata/`` groups D4RL adds.
    """
    rng = np.random.default_rng(seed)
    episode_length = 50
    observations = rng.standard_normal((length, observation_dim)).astype(np.float32)
    next_observations = np.roll(observations, -1, axis=0)
    terminals = np.zeros(length, bool)
    timeouts = np.zeros(length, bool)
    terminals[episode_length - 1 :: 2 * episode_length] = True
    timeouts[2 * episode_length - 1 :: 2 * episode_length] = True
    arrays = {
        "observations": observations,
        "actions": rng.uniform(-1, 1, (length, action_dim)).astype(np.float32),
        "next_observations": next_observations,
        "rewards": rng.standard_normal(length).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
    }
    with h5py.File(path, "w") as handle:
        for key, value in arrays.items():
            handle.create_dataset(key, data=value, compression="gzip")
        handle.create_dataset("infos/qpos", data=rng.standard_normal((length, observation_dim // 2 + 1)))
        handle.create_dataset("infos/qvel", data=rng.standard_normal((length, observation_dim // 2 + 1)))
        handle.create_dataset("metadata/algorithm", data=np.bytes_("SAC"))
        handle.create_dataset("metadata/policy/fc0/weight", data=rng.standard_normal((4, observation_dim)))
    return arrays

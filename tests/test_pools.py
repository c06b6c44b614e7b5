"""Pools of both kinds load into the same actor protocol, and a module pool acts like its networks."""

from __future__ import annotations

import json

import pytest
import torch

from p3bench.data.policies import BehaviorPolicy
from p3bench.errors import P3BenchError
from p3bench.pools import ModulePoolActor, load_pool_actor, pool_kind, save_module_pool


def _policy(seed: int, hidden: tuple[int, ...] = (8,)) -> BehaviorPolicy:
    torch.manual_seed(seed)
    return BehaviorPolicy(
        {
            "observation_dim": 3,
            "action_dim": 2,
            "hidden_sizes": list(hidden),
            "activation": "relu",
            "distribution": "tanh_gaussian",
            "observation_clip": None,
        }
    )


def test_module_pool_round_trip_acts_like_each_network(tmp_path):
    policies = [_policy(0), _policy(1, (4, 4))]
    save_module_pool(tmp_path, policies, [{"lambda": 0.1}, {"lambda": 0.3}], model_steps=7)
    assert pool_kind(tmp_path) == "modules"
    actor, entries = load_pool_actor(tmp_path)
    assert isinstance(actor, ModulePoolActor) and actor.policy_count == 2
    assert [entry["lambda"] for entry in entries] == [0.1, 0.3]
    observations = torch.randn(5, 3)
    index = torch.tensor([0, 1, 1, 0, 1])
    actions = actor.act(index, observations)
    for row in range(5):
        expected = policies[int(index[row])].deterministic_action(observations[row : row + 1])
        torch.testing.assert_close(actions[row : row + 1], expected.detach())
    grouped = actor.act_grouped(torch.randn(2, 4, 3))
    assert grouped.shape == (2, 4, 2) and grouped.abs().max() <= 1.0


def test_unknown_pool_kind_and_entry_mismatch_are_refused(tmp_path):
    with pytest.raises(ValueError, match="2 policies but 1 entries"):
        save_module_pool(tmp_path, [_policy(0), _policy(1)], [{}])
    (tmp_path / "pool.json").write_text(json.dumps({"kind": "mystery", "entries": []}))
    with pytest.raises(P3BenchError, match="unknown pool kind 'mystery'"):
        load_pool_actor(tmp_path)

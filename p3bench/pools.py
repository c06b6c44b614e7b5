"""Pools: what every learner returns and the evaluator takes, whatever the algorithm.

A pool is a run directory's ``pool.json`` (one metadata entry per policy, and the pool's ``kind``) beside
its weights. Two kinds exist:

- ``flat_mlp``: P3's pool, ``pool.pt`` with one flat parameter row per policy of one shared MLP shape
  (:func:`p3bench.p3.pool.save_pool`), acted by :class:`PoolActor` (one batched product per layer).
- ``modules``: a list of :class:`~p3bench.data.policies.BehaviorPolicy` networks, ``policies.pt``, for the
  baselines (SB3 actors exported without SB3, TD3+BC and BC networks); one policy is a pool of one and a
  sweep is a pool of its members. Acted by :class:`ModulePoolActor` (one forward per policy: pools of this
  kind hold a handful of policies).

Every consumer (real-environment scoring, FQE, recordings) goes through :func:`load_pool_actor` and the
:class:`BatchedActor` protocol, so it never needs to know which learner made the pool.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import torch

from p3bench.common.files import atomic_path, read_json, write_json
from p3bench.data.policies import BehaviorPolicy
from p3bench.errors import P3BenchError
from p3bench.p3.policy import BatchedPolicy
from p3bench.p3.pool import load_pool

POOL_FILE = "pool.json"
MODULE_WEIGHTS = "policies.pt"
FLAT_MLP_WEIGHTS = "pool.pt"
POOL_KINDS = ("flat_mlp", "modules")


class BatchedActor(Protocol):
    """Deterministic actions of many policies, each row with its own policy, in one call.

    ``policy_count`` policies live on ``device``. :meth:`act` serves the real-environment loop (rows of
    mixed policies); :meth:`act_grouped` serves FQE (every policy on its own batch of states).
    """

    @property
    def policy_count(self) -> int: ...

    @property
    def device(self) -> torch.device: ...

    def act(self, policy_index: torch.Tensor, observations: torch.Tensor) -> torch.Tensor:
        """``actions[N, a]`` in [-1, 1] for ``observations[N, d]``, row ``b`` acting as ``policy_index[b]``."""
        ...

    def act_grouped(self, observations: torch.Tensor) -> torch.Tensor:
        """``actions[M, B, a]`` for ``observations[M, B, d]``: policy ``m`` on its own ``B`` states."""
        ...


class PoolActor:
    """A P3 pool (flat parameter rows) as a :class:`BatchedActor`, via :class:`~p3bench.p3.policy.BatchedPolicy`.

    :param policy: the pool's policy shape and state normalizer.
    :param parameters: ``[M, P]`` flat parameters, one row per policy.
    """

    def __init__(
        self, policy: BatchedPolicy, parameters: torch.Tensor, device: str | torch.device = "cpu"
    ) -> None:
        self._device = torch.device(device)
        self.policy = BatchedPolicy(
            policy.shape, policy.observation_mean.to(self._device), policy.observation_std.to(self._device)
        )
        self.parameters = parameters.to(self._device, torch.float32)
        self.layers = self.policy.unpack(self.parameters)  # views: [M, in, out] weights, [M, 1, out] biases

    @classmethod
    def from_pool(cls, directory: Path, device: str | torch.device = "cpu") -> PoolActor:
        """The pool saved in a run directory by :func:`p3bench.p3.pool.save_pool`."""
        parameters, shape, mean, std, _ = load_pool(directory)
        return cls(BatchedPolicy(shape, mean, std), parameters, device)

    @property
    def policy_count(self) -> int:
        return int(self.parameters.shape[0])

    @property
    def device(self) -> torch.device:
        return self._device

    def subset(self, indices: list[int]) -> PoolActor:
        """The actor of some of the pool's policies, in the order given."""
        return PoolActor(self.policy, self.parameters[indices], self._device)

    def act(self, policy_index: torch.Tensor, observations: torch.Tensor) -> torch.Tensor:
        # gathering the rows' weights costs N x P floats, small beside the forward for P3's MLP(32, 32)
        layers = [(weight[policy_index], bias[policy_index]) for weight, bias in self.layers]
        return self.policy.act(layers, observations)

    def act_grouped(self, observations: torch.Tensor) -> torch.Tensor:
        hidden = (observations - self.policy.observation_mean) / self.policy.observation_std
        for weight, bias in self.layers:
            hidden = torch.tanh(torch.baddbmm(bias, hidden, weight))  # bias [M, 1, out] broadcasts over B
        return hidden


class ModulePoolActor:
    """A pool of :class:`~p3bench.data.policies.BehaviorPolicy` networks as a :class:`BatchedActor`.

    Actions are each network's deterministic (mean) action squashed into [-1, 1]. The networks may differ
    in architecture; each is run once per call on the rows that belong to it.
    """

    def __init__(self, policies: Sequence[BehaviorPolicy], device: str | torch.device = "cpu") -> None:
        if not policies:
            raise P3BenchError(
                "A pool needs at least one policy.", "train the learner before saving its pool."
            )
        self._device = torch.device(device)
        self.policies = [policy.to(self._device).eval() for policy in policies]
        self.action_dim = int(self.policies[0].architecture["action_dim"])

    @property
    def policy_count(self) -> int:
        return len(self.policies)

    @property
    def device(self) -> torch.device:
        return self._device

    def subset(self, indices: list[int]) -> ModulePoolActor:
        return ModulePoolActor([self.policies[index] for index in indices], self._device)

    @torch.no_grad()
    def act(self, policy_index: torch.Tensor, observations: torch.Tensor) -> torch.Tensor:
        actions = torch.empty(observations.shape[0], self.action_dim, device=self._device)
        for index in torch.unique(policy_index).tolist():
            rows = policy_index == index
            actions[rows] = self.policies[index].deterministic_action(observations[rows])
        return actions

    @torch.no_grad()
    def act_grouped(self, observations: torch.Tensor) -> torch.Tensor:
        return torch.stack(
            [policy.deterministic_action(observations[m]) for m, policy in enumerate(self.policies)]
        )


def save_module_pool(
    directory: Path, policies: Sequence[BehaviorPolicy], entries: list[dict[str, Any]], **metadata: Any
) -> None:
    """Write a ``modules`` pool atomically: weights first, then ``pool.json`` (which marks it complete).

    :param entries: one metadata dict per policy (e.g. its sweep value, update count, model objectives).
    :param metadata: extra top-level fields of ``pool.json`` (e.g. ``history``, ``model_steps``).
    """
    if len(entries) != len(policies):
        raise ValueError(f"{len(policies)} policies but {len(entries)} entries")
    with atomic_path(directory / MODULE_WEIGHTS) as temporary:
        torch.save(
            [
                {
                    "architecture": policy.architecture,
                    "state_dict": {
                        key: value.detach().cpu().clone() for key, value in policy.state_dict().items()
                    },
                }
                for policy in policies
            ],
            temporary,
        )
    write_json(directory / POOL_FILE, {"kind": "modules", **metadata, "entries": entries})


def pool_kind(directory: Path) -> str:
    """``flat_mlp`` or ``modules`` (pools written before kinds existed are P3's ``flat_mlp``)."""
    return read_json(directory / POOL_FILE).get("kind", "flat_mlp")


def check_pool_weights(directory: Path) -> None:
    """A run's pool and its weights are there, or a one-line error that says how to get a run that has them
    (``reports/runs/`` keeps result files only)."""
    from p3bench.runs import read_record

    if not (directory / POOL_FILE).exists():
        raise P3BenchError(
            f"Run {directory.name} has no {POOL_FILE}: it has not finished.",
            "finish it with 'p3bench run ... --resume', then use it.",
        )
    weights = FLAT_MLP_WEIGHTS if pool_kind(directory) == "flat_mlp" else MODULE_WEIGHTS
    if not (directory / weights).exists():
        record = read_record(directory)
        dataset = (record.get("dataset") or {}).get("name", "DATASET")
        raise P3BenchError(
            f"Run {directory.name} has no policy weights ({directory / weights} is missing): only its result "
            "files were kept (reports/runs/ holds no weights).",
            f"use a run that has its weights: rerun it with 'p3bench run --algo {record.get('algorithm', 'p3')} "
            f"--dataset {dataset} --preset {record.get('preset', 'paper')} --seed {record.get('seed', 0)}' "
            "and pass its id or its directory under $P3BENCH_HOME/runs.",
        )


def pool_entries(directory: Path) -> list[dict[str, Any]]:
    return read_json(directory / POOL_FILE)["entries"]


def load_pool_actor(
    directory: Path, device: str | torch.device = "cpu"
) -> tuple[PoolActor | ModulePoolActor, list[dict[str, Any]]]:
    """The pool of a run directory as a :class:`BatchedActor`, with its entries."""
    directory = Path(directory)
    kind = pool_kind(directory)
    if kind == "flat_mlp":
        return PoolActor.from_pool(directory, device), pool_entries(directory)
    if kind == "modules":
        try:
            payload = torch.load(directory / MODULE_WEIGHTS, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError) as error:
            raise P3BenchError(
                f"Cannot read the pool weights {directory / MODULE_WEIGHTS} ({type(error).__name__}).",
                "the run did not finish or the file is corrupt: rerun it with --resume.",
            ) from error
        policies = []
        for item in payload:
            policy = BehaviorPolicy(item["architecture"])
            policy.load_state_dict(item["state_dict"])
            policies.append(policy)
        return ModulePoolActor(policies, device), pool_entries(directory)
    raise P3BenchError(
        f"{directory / POOL_FILE} has an unknown pool kind {kind!r}.",
        f"expected one of {', '.join(POOL_KINDS)}.",
    )

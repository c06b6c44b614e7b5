"""The objectives of Eq. (4), estimated by batched rollouts in the learned model.

``J^r = E[sum_h r_hat(s_h, a_h)]`` and ``J^u = E[sum_h exp(-u(s_h, a_h) / kappa)]`` over ``H`` steps from
``s_0 ~ rho_0 hat`` (the dataset's initial states). Every trajectory has its own policy parameters (a row of
the batched policy), and :class:`ModelRandomness` hands trajectories that share a *stream* the same start
state, elite choices and Gaussian noise: the two members of an antithetic ES pair share one stream, so their
difference measures the perturbation, not the model's dice.

A trajectory ends at ``H`` or when the task's termination function (or an invalid prediction) ends it; its
sums stop there, and it leaves the batch, so terminated trajectories cost no further compute.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from p3bench.dynamics.ensemble import ProbabilisticEnsemble, live_rows
from p3bench.dynamics.termination import ClipFunction
from p3bench.p3.policy import BatchedPolicy


@dataclass(frozen=True)
class RolloutTotals:
    """Per-trajectory totals of one batched rollout.

    :param model_return: ``sum_h r_hat``, shape ``(N,)``.
    :param uncertainty_return: ``sum_h exp(-u / kappa)``, shape ``(N,)``.
    :param lengths: steps before the trajectory ended, shape ``(N,)``.
    :param invalid: trajectories ended by an invalid (non-finite or exploding) prediction.
    :param model_steps: trajectory-steps computed in the model (the compute actually spent).
    """

    model_return: torch.Tensor
    uncertainty_return: torch.Tensor
    lengths: torch.Tensor
    invalid: int
    model_steps: int

    def objectives(self) -> torch.Tensor:
        """``(N, 2)``: ``(J^r, J^u)`` of every trajectory."""
        return torch.stack([self.model_return, self.uncertainty_return], dim=1)


class ModelRandomness:
    """Random numbers of ``streams`` independent trajectories, drawn step by step.

    They come from a CPU generator (so a seed gives the same numbers on any device) and are moved to
    ``device``.
    """

    def __init__(self, streams: int, elites: int, target_dim: int, seed: int, device: torch.device) -> None:
        self.streams, self.elites, self.target_dim = streams, elites, target_dim
        self.generator, self.device = torch.Generator().manual_seed(seed), device

    def start_indices(self, pool_size: int) -> torch.Tensor:
        return torch.randint(pool_size, (self.streams,), generator=self.generator).to(self.device)

    def step(self) -> tuple[torch.Tensor, torch.Tensor]:
        elite_choice = torch.randint(self.elites, (self.streams,), generator=self.generator)
        noise = torch.randn(self.streams, self.target_dim, generator=self.generator)
        return elite_choice.to(self.device), noise.to(self.device)


@torch.no_grad()
def rollout_objectives(
    model: ProbabilisticEnsemble,
    terminated: Callable[[torch.Tensor], torch.Tensor],
    policy: BatchedPolicy,
    parameters: torch.Tensor,
    start_pool: torch.Tensor,
    stream_of: torch.Tensor,
    randomness: ModelRandomness,
    horizon: int,
    kappa: float,
    clip: ClipFunction | None = None,
) -> RolloutTotals:
    """Roll ``N`` policies (rows of ``parameters``) through the model for ``horizon`` steps (Eq. 4).

    :param terminated: the task's termination function on next observations.
    :param clip: the task's observation clip, applied to next observations before ``terminated`` (``None``: none).
    :param start_pool: rho_0 hat: the dataset's initial observations.
    :param stream_of: ``(N,)`` LongTensor, the random stream of each trajectory (shared within an ES pair).
    """
    device = model.device
    count = parameters.shape[0]
    layers_all = policy.unpack(parameters)
    observations = start_pool[randomness.start_indices(start_pool.shape[0])][stream_of]
    model_return = torch.zeros(count, device=device)
    uncertainty_return = torch.zeros(count, device=device)
    lengths = torch.zeros(count, dtype=torch.long, device=device)
    live = torch.arange(count, device=device)
    layers, streams, invalid_total, model_steps = layers_all, stream_of, 0, 0
    for _ in range(horizon):
        elite_choice, noise = randomness.step()  # drawn for every stream, so streams stay aligned in time
        actions = policy.act(layers, observations)
        outcome = model.step(observations, actions, elite_choice[streams], noise[streams])
        model_steps += live.numel()
        model_return.index_add_(0, live, outcome.rewards)
        uncertainty_return.index_add_(0, live, torch.exp(-outcome.uncertainty / kappa))
        lengths.index_add_(0, live, torch.ones_like(live))
        observations = outcome.next_observations if clip is None else clip(outcome.next_observations)
        ended = terminated(observations) | outcome.invalid
        invalid_total += int(outcome.invalid.sum())
        if ended.any():
            keep = ~ended
            if not keep.any():
                break
            _, observations, live, streams = live_rows(keep, observations, live, streams)
            layers = [(weight[keep], bias[keep]) for weight, bias in layers]
    return RolloutTotals(model_return, uncertainty_return, lengths, invalid_total, model_steps)

"""P3's policies as flat parameter vectors, evaluated for many parameter vectors in one batched pass.

The policy of Table 4 is an MLP(32, 32) with tanh, whose tanh output squashes deterministic actions into
the action bounds [-1, 1]. ES perturbs the flat vector theta, so a batch of ``N`` trajectories, each with
its own perturbed parameters, is one ``torch.baddbmm`` per layer. The input is ``(s - mu_s) / sigma_s``
with the dataset's state statistics (A.6 (2)) unless state normalization is switched off.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class PolicyShape:
    """Layer sizes of the MLP and how its flat parameter vector is laid out (weights then bias per layer)."""

    observation_dim: int
    action_dim: int
    hidden_sizes: tuple[int, ...]

    @property
    def layer_sizes(self) -> list[tuple[int, int]]:
        sizes = [self.observation_dim, *self.hidden_sizes, self.action_dim]
        return list(zip(sizes[:-1], sizes[1:], strict=True))

    @property
    def parameter_count(self) -> int:
        return sum(fan_in * fan_out + fan_out for fan_in, fan_out in self.layer_sizes)

    def initial_parameters(self, generator: torch.Generator) -> torch.Tensor:
        """PyTorch's default ``nn.Linear`` initialization, as a flat vector."""
        pieces = []
        for fan_in, fan_out in self.layer_sizes:
            bound = 1.0 / fan_in**0.5
            pieces.append((torch.rand(fan_in * fan_out, generator=generator) * 2 - 1) * bound)
            pieces.append((torch.rand(fan_out, generator=generator) * 2 - 1) * bound)
        return torch.cat(pieces)


class BatchedPolicy:
    """Deterministic tanh-MLP policies, one parameter row per trajectory.

    :param observation_mean, observation_std: the dataset's state statistics (identity when not normalizing).
    """

    def __init__(
        self, shape: PolicyShape, observation_mean: torch.Tensor, observation_std: torch.Tensor
    ) -> None:
        self.shape = shape
        self.observation_mean = observation_mean
        self.observation_std = observation_std

    def unpack(self, parameters: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Split ``(N, P)`` flat parameters into per-layer ``(N, in, out)`` weights and ``(N, 1, out)`` biases."""
        layers, offset = [], 0
        count = parameters.shape[0]
        for fan_in, fan_out in self.shape.layer_sizes:
            weight = parameters[:, offset : offset + fan_in * fan_out].reshape(count, fan_in, fan_out)
            offset += fan_in * fan_out
            bias = parameters[:, offset : offset + fan_out].reshape(count, 1, fan_out)
            offset += fan_out
            layers.append((weight, bias))
        return layers

    def act(
        self, layers: list[tuple[torch.Tensor, torch.Tensor]], observations: torch.Tensor
    ) -> torch.Tensor:
        """Actions in [-1, 1] for ``observations`` ``(N, obs_dim)``, row ``b`` acting with ``layers``' row ``b``."""
        hidden = ((observations - self.observation_mean) / self.observation_std).unsqueeze(1)
        for weight, bias in layers:
            hidden = torch.tanh(
                torch.baddbmm(bias, hidden, weight)
            )  # tanh after every layer, the last squashes
        return hidden.squeeze(1)

    def __call__(self, parameters: torch.Tensor, observations: torch.Tensor) -> torch.Tensor:
        return self.act(self.unpack(parameters), observations)

    def to_module(self, parameters: torch.Tensor) -> nn.Module:
        """A plain ``nn.Sequential`` with the normalizer folded in, for evaluation and export."""
        modules: list[nn.Module] = []
        for weight, bias in self.unpack(parameters[None]):
            linear = nn.Linear(weight.shape[1], weight.shape[2])
            with torch.no_grad():
                linear.weight.copy_(weight[0].T)
                linear.bias.copy_(bias[0, 0])
            modules += [linear, nn.Tanh()]
        return _NormalizedPolicy(nn.Sequential(*modules), self.observation_mean, self.observation_std)


class _NormalizedPolicy(nn.Module):
    def __init__(self, body: nn.Module, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.body = body
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clone())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.body((observations - self.mean) / self.std)

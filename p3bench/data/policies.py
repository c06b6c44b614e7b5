"""Behaviour policies: a small, SB3-free torch module exported from Stable-Baselines3 agents.

A policy file holds only the actor (a few hundred KB at most), its observation normalizer, and its
provenance, saved with ``torch.save`` and loaded with ``weights_only=True``. Two action distributions:

- ``tanh_gaussian`` (SAC): ``a = tanh(mu(s) + sigma(s) * eps)``, ``log sigma`` clamped to [-20, 2] as in SB3.
- ``gaussian`` (PPO): ``a = clip(mu(s) + sigma * eps, -1, 1)`` with a state-independent ``sigma``.

The stochastic action is what collects data, as D4RL did; the mean action is the deterministic policy.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from p3bench.common.files import atomic_path
from p3bench.errors import P3BenchError

POLICY_FORMAT = "p3bench-behavior-policy-v1"
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh}


class BehaviorPolicy(nn.Module):
    """An MLP Gaussian policy in [-1, 1]^action_dim, with an optional fixed observation normalizer.

    :param architecture: ``observation_dim``, ``action_dim``, ``hidden_sizes``, ``activation``,
        ``distribution`` (``tanh_gaussian`` or ``gaussian``), ``observation_clip`` (``None`` for none).
    """

    def __init__(self, architecture: dict[str, Any]) -> None:
        super().__init__()
        self.architecture = dict(architecture)
        sizes = [architecture["observation_dim"], *architecture["hidden_sizes"]]
        layers: list[nn.Module] = []
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(fan_in, fan_out), ACTIVATIONS[architecture["activation"]]()]
        self.trunk = nn.Sequential(*layers)
        action_dim = architecture["action_dim"]
        self.mean_head = nn.Linear(sizes[-1], action_dim)
        if architecture["distribution"] == "tanh_gaussian":
            self.log_std_head: nn.Module | None = nn.Linear(sizes[-1], action_dim)
            self.log_std = None
        elif architecture["distribution"] == "gaussian":
            self.log_std_head = None
            self.log_std = nn.Parameter(torch.zeros(action_dim))
        else:
            raise ValueError(f"unknown distribution {architecture['distribution']!r}")
        self.register_buffer("observation_mean", torch.zeros(architecture["observation_dim"]))
        self.register_buffer("observation_std", torch.ones(architecture["observation_dim"]))

    def _normalize(self, observations: torch.Tensor) -> torch.Tensor:
        normalized = (observations - self.observation_mean) / self.observation_std
        clip = self.architecture.get("observation_clip")
        return normalized.clamp(-clip, clip) if clip else normalized

    def distribution_parameters(self, observations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return the pre-squash mean and log standard deviation for a batch of observations."""
        features = self.trunk(self._normalize(observations))
        mean = self.mean_head(features)
        if self.log_std_head is not None:
            log_std = self.log_std_head(features).clamp(LOG_STD_MIN, LOG_STD_MAX)
        else:
            log_std = self.log_std.expand_as(mean)
        return mean, log_std

    @torch.no_grad()
    def act(self, observations: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Actions for a batch of observations, clipped into [-1, 1]; ``noise=None`` gives the mean action.

        :param noise: standard normal draws of shape ``(batch, action_dim)``, supplied by the caller so
            that every lane of a rollout has its own reproducible random stream.
        """
        mean, log_std = self.distribution_parameters(torch.as_tensor(observations, dtype=torch.float32))
        pre_squash = (
            mean if noise is None else mean + log_std.exp() * torch.as_tensor(noise, dtype=torch.float32)
        )
        return self.squash(pre_squash).numpy()

    def squash(self, pre_squash: torch.Tensor) -> torch.Tensor:
        """Map a pre-squash action into [-1, 1] (tanh for ``tanh_gaussian``, then clipping)."""
        if self.architecture["distribution"] == "tanh_gaussian":
            pre_squash = torch.tanh(pre_squash)
        return pre_squash.clamp(-1.0, 1.0)

    def deterministic_action(self, observations: torch.Tensor) -> torch.Tensor:
        """The mean action in [-1, 1] for a tensor batch (differentiable; used by evaluation and BC)."""
        return self.squash(self.distribution_parameters(observations)[0])


def save_policy(
    policy: BehaviorPolicy, destination: str | os.PathLike[str], provenance: dict[str, Any]
) -> str:
    """Save ``policy`` atomically with its ``provenance`` (env, algorithm, step, returns); return its SHA-256."""
    payload = {
        "format": POLICY_FORMAT,
        "architecture": policy.architecture,
        "provenance": provenance,
        "state_dict": {key: value.detach().clone() for key, value in policy.state_dict().items()},
    }
    with atomic_path(destination) as temporary:
        torch.save(payload, temporary)
    return file_sha256(destination)


def load_policy(path: str | os.PathLike[str]) -> tuple[BehaviorPolicy, dict[str, Any]]:
    """Load a policy file written by :func:`save_policy`; return the policy and its provenance."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError) as error:
        raise P3BenchError(
            f"Cannot read behaviour policy {path} ({type(error).__name__}).",
            "the file is missing or corrupt: retrain it with 'p3bench behavior train' or reinstall p3bench.",
        ) from error
    if not isinstance(payload, dict) or payload.get("format") != POLICY_FORMAT:
        raise P3BenchError(f"{path} is not a p3bench behaviour policy.", f"expected format {POLICY_FORMAT}.")
    policy = BehaviorPolicy(payload["architecture"])
    policy.load_state_dict(payload["state_dict"])
    policy.eval()
    return policy, dict(payload["provenance"])


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _linear_layers(module: nn.Module) -> list[nn.Linear]:
    return [layer for layer in module.modules() if isinstance(layer, nn.Linear)]


def _activation_name(module: nn.Module) -> str:
    for layer in module.modules():
        if isinstance(layer, nn.ReLU):
            return "relu"
        if isinstance(layer, nn.Tanh):
            return "tanh"
    raise ValueError("the actor's activation is neither ReLU nor Tanh")


def export_sb3_policy(model: Any, observation_normalizer: Any = None) -> BehaviorPolicy:
    """Copy the actor of an SB3 ``SAC`` or ``PPO`` model into a :class:`BehaviorPolicy`.

    :param observation_normalizer: the ``VecNormalize`` wrapper used in training, if any; its running
        mean and variance (frozen at export) become the policy's normalizer.
    """
    from stable_baselines3 import PPO, SAC

    observation_dim = int(np.prod(model.observation_space.shape))
    action_dim = int(np.prod(model.action_space.shape))
    if not (np.all(model.action_space.low == -1.0) and np.all(model.action_space.high == 1.0)):
        raise ValueError("behaviour policies assume the action space [-1, 1]")
    if isinstance(model, SAC):
        trunk_source, mean_source = model.actor.latent_pi, model.actor.mu
        distribution = "tanh_gaussian"
    elif isinstance(model, PPO):
        trunk_source, mean_source = model.policy.mlp_extractor.policy_net, model.policy.action_net
        distribution = "gaussian"
    else:
        raise ValueError(f"cannot export a {type(model).__name__}; use SAC or PPO")
    architecture = {
        "observation_dim": observation_dim,
        "action_dim": action_dim,
        "hidden_sizes": [layer.out_features for layer in _linear_layers(trunk_source)],
        "activation": _activation_name(trunk_source),
        "distribution": distribution,
        "observation_clip": float(observation_normalizer.clip_obs)
        if observation_normalizer is not None
        else None,
    }
    policy = BehaviorPolicy(architecture)
    with torch.no_grad():
        for target, source in zip(_linear_layers(policy.trunk), _linear_layers(trunk_source), strict=True):
            target.load_state_dict(source.state_dict())
        policy.mean_head.load_state_dict(mean_source.state_dict())
        if distribution == "tanh_gaussian":
            policy.log_std_head.load_state_dict(model.actor.log_std.state_dict())
        else:
            policy.log_std.copy_(model.policy.log_std)
        if observation_normalizer is not None:
            statistics = observation_normalizer.obs_rms
            policy.observation_mean.copy_(torch.as_tensor(statistics.mean, dtype=torch.float32))
            policy.observation_std.copy_(
                torch.as_tensor(np.sqrt(statistics.var + observation_normalizer.epsilon), dtype=torch.float32)
            )
    policy.eval()
    return policy

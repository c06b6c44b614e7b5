"""Wrappers that turn the multi-reward model environment into the scalar MDPs of the baselines."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv, VectorWrapper


class WeightedSumReward(VectorWrapper):
    """Scalar reward ``w . [r_hat, exp(-u / kappa)] - uncertainty_penalty * u``.

    MOPO's penalized reward ``r_hat - lambda * u`` is ``weights=(1, 0), uncertainty_penalty=lambda``; the raw
    vector reward stays in ``info["vector_reward"]`` and the raw ``u`` in ``info["uncertainty"]``.

    :param weights: weights of the two components of the vector reward.
    :param uncertainty_penalty: lambda, the weight of the raw uncertainty ``u`` (MOPO).
    """

    def __init__(
        self, env: VectorEnv, weights: tuple[float, float] = (1.0, 0.0), uncertainty_penalty: float = 0.0
    ) -> None:
        super().__init__(env)
        self.weights = np.asarray(weights, dtype=np.float32)
        self.uncertainty_penalty = float(uncertainty_penalty)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        observations, vector_reward, terminated, truncated, info = self.env.step(actions)
        scalar = vector_reward @ self.weights - self.uncertainty_penalty * np.asarray(
            info["uncertainty"], np.float32
        )
        info["vector_reward"] = vector_reward
        return observations, scalar.astype(np.float32), terminated, truncated, info


class SingleWeightedSumReward(gym.Wrapper):
    """:class:`WeightedSumReward` for a single :class:`envs.model_env.ModelEnv`."""

    def __init__(
        self, env: gym.Env, weights: tuple[float, float] = (1.0, 0.0), uncertainty_penalty: float = 0.0
    ) -> None:
        super().__init__(env)
        self.weights = np.asarray(weights, dtype=np.float32)
        self.uncertainty_penalty = float(uncertainty_penalty)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        observation, vector_reward, terminated, truncated, info = self.env.step(action)
        scalar = float(vector_reward @ self.weights - self.uncertainty_penalty * info["uncertainty"])
        info["vector_reward"] = vector_reward
        return observation, scalar, terminated, truncated, info

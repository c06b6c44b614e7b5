"""Wrappers that turn the multi-reward model environment into the scalar MDPs of the baselines.

For Stable-Baselines3's ``make_vec_env``, use the registered id ``p3bench/ModelScalar-v0`` (these wrappers
applied by the entry point): as a ``wrapper_class`` they would sit outside SB3's ``Monitor``, which needs the
scalar reward already.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv, VectorWrapper

from p3bench.envs import SCALAR_ENVIRONMENT_ID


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
        if not isinstance(env, VectorEnv):
            raise TypeError(
                f"WeightedSumReward wraps a gymnasium VectorEnv, not {type(env).__name__}: for a single env use "
                f"SingleWeightedSumReward, for SB3's make_vec_env the id '{SCALAR_ENVIRONMENT_ID}'"
            )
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


def _refuse_outside_monitor(env: gym.Env) -> None:
    """One clear line instead of SB3 Monitor's ``float()`` error on the vector reward it would see first."""
    try:
        from stable_baselines3.common.monitor import Monitor
    except ImportError:  # without SB3 there is no Monitor to sit outside of
        return
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, Monitor):
            raise TypeError(
                "SingleWeightedSumReward must sit inside SB3's Monitor (which needs a scalar reward): use "
                f"make_vec_env('{SCALAR_ENVIRONMENT_ID}', env_kwargs={{'dataset': ..., 'uncertainty_penalty': ...}})"
            )
        layer = layer.env


class SingleWeightedSumReward(gym.Wrapper):
    """:class:`WeightedSumReward` for a single :class:`p3bench.envs.model_env.ModelEnv` (the wrapper behind
    ``p3bench/ModelScalar-v0``)."""

    def __init__(
        self, env: gym.Env, weights: tuple[float, float] = (1.0, 0.0), uncertainty_penalty: float = 0.0
    ) -> None:
        _refuse_outside_monitor(env)
        super().__init__(env)
        self.weights = np.asarray(weights, dtype=np.float32)
        self.uncertainty_penalty = float(uncertainty_penalty)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        observation, vector_reward, terminated, truncated, info = self.env.step(action)
        scalar = float(vector_reward @ self.weights - self.uncertainty_penalty * info["uncertainty"])
        info["vector_reward"] = vector_reward
        return observation, scalar, terminated, truncated, info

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


def weighted_sum(
    vector_reward: np.ndarray,
    weights: np.ndarray,
    uncertainty_penalty: float,
    uncertainty: np.ndarray,
    invalid: np.ndarray,
) -> np.ndarray:
    """``w . [r_hat, exp(-u / kappa)] - uncertainty_penalty * u``, with no penalty on an invalid prediction.

    An invalid (non-finite or exploding) prediction reports ``u`` = the ensemble's prediction bound (1e4), so
    MOPO's penalty would give that step ``-lambda * 1e4``, an outlier for the critic. The model env terminates
    such a step (no bootstrap) with ``r_hat`` = 0 and ``exp(-u / kappa)`` = 0, as P3's rollouts count it; the
    penalty is left out there too, so the step's reward is 0.
    """
    penalty = uncertainty_penalty * np.where(invalid, 0.0, np.asarray(uncertainty, np.float32))
    return (vector_reward @ weights - penalty).astype(np.float32)


class WeightedSumReward(VectorWrapper):
    """Scalar reward ``w . [r_hat, exp(-u / kappa)] - uncertainty_penalty * u`` (:func:`weighted_sum`).

    MOPO's penalized reward ``r_hat - lambda * u`` is ``weights=(1, 0), uncertainty_penalty=lambda``; the raw
    vector reward stays in ``info["vector_reward"]`` and the raw ``u`` in ``info["uncertainty"]``. A step
    whose prediction is invalid is terminated by the model env and gets reward 0 (no ``-lambda * 1e4``).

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
        scalar = weighted_sum(
            vector_reward, self.weights, self.uncertainty_penalty, info["uncertainty"], info["invalid_lanes"]
        )
        info["vector_reward"] = vector_reward
        return observations, scalar, terminated, truncated, info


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
        scalar = float(
            weighted_sum(
                vector_reward,
                self.weights,
                self.uncertainty_penalty,
                info["uncertainty"],
                info["invalid_lanes"],
            )
        )
        info["vector_reward"] = vector_reward
        return observation, scalar, terminated, truncated, info

"""An adapter that lets Stable-Baselines3 train directly on a batched model environment.

SB3's ``VecEnv`` contract is close to Gymnasium's same-step autoreset: finished environments reset inside
``step`` and their last observation goes to ``infos[i]["terminal_observation"]``. The adapter maps one onto
the other with array operations; the model steps all environments as one tensor batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnv


class SB3VecEnvAdapter(VecEnv):
    """Expose a scalar-reward Gymnasium ``VectorEnv`` (same-step autoreset) as an SB3 ``VecEnv``.

    :param env: e.g. ``WeightedSumReward(ModelVectorEnv(...), uncertainty_penalty=lam)``.
    """

    def __init__(self, env: VectorEnv) -> None:
        mode = env.metadata.get("autoreset_mode")
        if mode is not AutoresetMode.SAME_STEP:
            raise ValueError(
                f"SB3VecEnvAdapter needs autoreset_mode=AutoresetMode.SAME_STEP, the env has {mode}"
            )
        self.env = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self._actions: np.ndarray | None = None
        self._seed: int | None = None

    def reset(self) -> np.ndarray:
        observations, _ = self.env.reset(seed=self._seed)
        self._seed = None
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        observations, rewards, terminated, truncated, info = self.env.step(self._actions)
        if np.ndim(rewards) != 1:
            raise ValueError(
                "SB3 needs a scalar reward: wrap the model env in envs.wrappers.WeightedSumReward"
            )
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for lane in np.flatnonzero(dones):
            infos[lane]["terminal_observation"] = info["final_obs"][lane]
            infos[lane]["TimeLimit.truncated"] = bool(truncated[lane])
        return observations, np.asarray(rewards, np.float32), dones, infos

    def close(self) -> None:
        self.env.close()

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        self._seed = seed
        return [None if seed is None else seed + lane for lane in range(self.num_envs)]

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.env, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self.env, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        return [getattr(self.env, method_name)(*method_args, **method_kwargs)] * len(
            self._get_indices(indices)
        )

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

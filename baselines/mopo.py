"""MOPO-style baseline (Yu et al. 2020): Stable-Baselines3 SAC inside the learned model, reward ``r_hat - lambda u``.

- The MDP: :class:`~envs.model_env.ModelVectorEnv` with rollouts of length ``h`` branched from *any* dataset
  state (``start_observations`` = every dataset observation, ``horizon = h``; SB3 bootstraps through the
  truncation), its vector reward scalarized by :class:`~envs.wrappers.WeightedSumReward` with
  ``weights=(1, 0), uncertainty_penalty=lambda`` (MOPO's ``r - lambda max_i ||sigma_i||``).
- Rollouts are streamed: every SB3 environment step advances ``rollout_envs`` model trajectories as one
  tensor batch and is followed by ``gradient_steps`` SAC updates, so ``rollout_envs / gradient_steps`` model
  transitions enter the buffer per update (OfflineRL-Kit: ``50 h``).
- :class:`MixedReplayBuffer`: SB3's replay buffer of model transitions, plus the dataset's real transitions;
  every minibatch holds exactly ``round(real_ratio * batch_size)`` real rows (MOPO: 5%), the rest from the
  model buffer. Real rows carry the dataset's reward, unpenalized, and its terminals.
- A sweep (Fig. 1: lambda in {0.1, 0.3, 0.5}) trains one agent per lambda; the pool holds their actors.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from p3bench.baselines.common import (
    SB3Member,
    SweepBudget,
    TrainedMembers,
    TransitionTensors,
    train_sb3_sweep,
)
from p3bench.baselines.config import MOPOConfig
from p3bench.data.dataset import OfflineDataset
from p3bench.envs.model_env import ModelVectorEnv
from p3bench.envs.sb3 import SB3VecEnvAdapter
from p3bench.envs.wrappers import WeightedSumReward


class MixedReplayBuffer(ReplayBuffer):
    """SB3's replay buffer of model transitions that mixes in real dataset transitions at a fixed ratio.

    Every :meth:`sample` of ``batch_size`` rows has exactly :meth:`real_count` real rows (the last ones)
    drawn uniformly from the dataset, and ``batch_size - real_count`` model rows from SB3's buffer. The real
    transitions are tensors on the buffer's device, attached with :meth:`attach_real`; they are not pickled
    with the buffer (a checkpoint would copy the dataset), so attach them again after loading.

    :param real_ratio: the share of real rows per minibatch (MOPO: 0.05).
    :param seed: seeds the real rows' index generator.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: torch.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        real_ratio: float = 0.05,
        seed: int = 0,
    ) -> None:
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.real_ratio = float(real_ratio)
        self.real: TransitionTensors | None = None
        self.real_generator = torch.Generator(device="cpu").manual_seed(int(seed))

    def attach_real(self, transitions: TransitionTensors) -> None:
        """The real transitions to mix in (moved to the buffer's device)."""
        self.real = TransitionTensors(
            *(getattr(transitions, name).to(self.device) for name in TransitionTensors.__dataclass_fields__)
        )

    def real_count(self, batch_size: int) -> int:
        """Real rows in a minibatch of ``batch_size``: ``round(real_ratio * batch_size)``."""
        return int(round(self.real_ratio * batch_size))

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        real_rows = self.real_count(batch_size)
        model_rows = batch_size - real_rows
        if real_rows and self.real is None:
            raise RuntimeError("MixedReplayBuffer.sample: attach the real transitions first (attach_real)")
        parts: list[tuple[torch.Tensor, ...]] = []
        if model_rows:
            model = super().sample(model_rows, env)
            parts.append(
                (model.observations, model.actions, model.next_observations, model.dones, model.rewards)
            )
        if real_rows:
            index = torch.randint(len(self.real), (real_rows,), generator=self.real_generator).to(self.device)
            observations, actions, rewards, next_observations, not_done = self.real.minibatch(index)
            parts.append(
                (observations, actions, next_observations, (1.0 - not_done)[:, None], rewards[:, None])
            )
        fields = [torch.cat(column) for column in zip(*parts, strict=True)]
        return ReplayBufferSamples(*fields)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["real"] = None
        state["real_generator"] = self.real_generator.get_state()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        generator_state = state.pop("real_generator")
        self.__dict__.update(state)
        self.real_generator = torch.Generator(device="cpu")
        self.real_generator.set_state(generator_state)


def model_vec_env(
    model: Any,
    env: str,
    dataset: OfflineDataset,
    config: MOPOConfig,
    uncertainty_penalty: float,
    device: str | torch.device,
) -> SB3VecEnvAdapter:
    """MOPO's penalized model MDP as an SB3 ``VecEnv``: ``rollout_envs`` branched rollouts of length h."""
    vector = ModelVectorEnv(
        model,
        env,
        dataset.observations,
        num_envs=config.rollout_envs,
        horizon=config.rollout_length,
        kappa=config.kappa,
        device=device,
        clip_observations=config.clip_observations,
    )
    return SB3VecEnvAdapter(
        WeightedSumReward(vector, weights=(1.0, 0.0), uncertainty_penalty=uncertainty_penalty)
    )


def sac_settings(config: MOPOConfig, seed: int, device: str | torch.device) -> dict[str, Any]:
    return {
        "learning_rate": config.learning_rate,
        "buffer_size": config.model_buffer_size,
        # one step of uniform actions fills the model buffer enough for the first model share of a minibatch
        "learning_starts": config.rollout_envs,
        "batch_size": config.batch_size,
        "tau": config.tau,
        "gamma": config.gamma,
        "train_freq": (1, "step"),
        "gradient_steps": config.gradient_steps,
        "replay_buffer_class": MixedReplayBuffer,
        "replay_buffer_kwargs": {"real_ratio": config.real_ratio, "seed": seed},
        "policy_kwargs": {"net_arch": list(config.hidden_sizes)},
        "seed": seed,
        "device": device,
        "verbose": 0,
    }


def train_mopo(
    dataset: OfflineDataset,
    env: str,
    model: Any,
    config: MOPOConfig,
    seed: int,
    device: str | torch.device,
    checkpoint_path: Path,
    resume: bool = False,
) -> TrainedMembers:
    """Train one SAC agent per lambda of ``config.sweep_values``; return their actors, per-member accounting
    (``lambda``, updates, model steps, wall seconds, budget minutes, ``stopped_by``), the run's wall seconds and
    the members' learning-curve snapshots.

    :param checkpoint_path: the sweep's checkpoint (``checkpoint.pt``); agent and buffer files go beside it.
    """
    from stable_baselines3 import SAC

    real = TransitionTensors.from_dataset(dataset, device)

    def build(penalty: float) -> SAC:
        agent = SAC(
            "MlpPolicy",
            model_vec_env(model, env, dataset, config, penalty, device),
            **sac_settings(config, seed, device),
        )
        agent.replay_buffer.attach_real(real)
        return agent

    def restore(penalty: float, agent_file: Path, replay_file: Path | None) -> SAC:
        agent = SAC.load(
            agent_file, env=model_vec_env(model, env, dataset, config, penalty, device), device=device
        )
        if replay_file is not None:
            agent.load_replay_buffer(replay_file)
        agent.replay_buffer.attach_real(real)
        agent._last_obs = None  # the model env starts afresh: SB3 resets it on the next learn
        return agent

    def steps_for(agent: SAC, updates: int) -> int:
        remaining = max(updates - agent._n_updates, 0)
        warm_up = max(config.rollout_envs - agent.num_timesteps, 0) + config.rollout_envs
        return warm_up + (math.ceil(remaining / config.gradient_steps) + 1) * config.rollout_envs

    member = SB3Member(
        build=build,
        restore=restore,
        updates_done=lambda agent: int(agent._n_updates),
        steps_for=steps_for,
        saves_replay=True,
    )
    return train_sb3_sweep(
        "MOPO",
        "lambda",
        config.sweep_values,
        member,
        SweepBudget.of(config),
        config.checkpoint_every,
        checkpoint_path,
        resume,
    )

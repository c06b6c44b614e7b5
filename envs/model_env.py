"""Learned-model environments: the multi-reward MDP of the paper's Eq. (4), as Gymnasium environments.

One step of trajectory ``b`` takes its next state and reward from one randomly chosen elite's Gaussian
(appendix A.5) and reports the vector reward ``[r_hat, exp(-u / kappa)]`` (Eq. 4, MO-Gymnasium's convention:
a ``reward_space`` Box of shape (2,)), with ``u(s, a) = max_i ||sigma_i(s, a)||_2`` over the elites
(section 4.1). ``info`` carries the raw ``reward``, ``uncertainty`` and ``disagreement`` (MOReL's
``max_{i,j} ||mu_i - mu_j||``) of every trajectory.

- Start states: the dataset's initial states (rho_0 hat) by default, or any dataset state (``start="any"``,
  the branched rollouts of MOPO-style training, with a short ``horizon``).
- ``horizon`` (default 1000) truncates; the task's termination function terminates; a non-finite or
  exploding prediction terminates that trajectory too (counted in ``info["invalid"]``, flagged per lane in
  ``info["invalid_lanes"]``), so no NaN is passed on; its reward is 0 (``r_hat`` = 0, ``exp(-u / kappa)`` = 0).
- Actions outside [-1, 1] are clipped into the action space before the model sees them (as MuJoCo's
  ``ctrlrange`` clamps them in the real environment).
- Optional halting (MOReL's pessimistic MDP): a step whose ensemble disagreement exceeds a threshold ends
  the episode as terminated, with the penalty as its reward.

Randomness: every trajectory (lane) owns a ``torch.Generator`` seeded from ``(seed, lane)`` and draws its
noise in blocks, so lane ``b`` of a vector env and a single env seeded the same give the same trajectory, and
so do the two autoreset modes (a lane that waits for its reset step draws nothing).

Rendering (``render_mode="rgb_array"`` on the single env): the model's state is written into the real MuJoCo
task (its observation is ``qpos[1:]`` and ``qvel``, the x position is not observed and drawn as 0) and drawn
by Gymnasium's MuJoCo renderer; without a display, ``MUJOCO_GL`` defaults to ``egl``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from p3bench.dynamics.termination import clip_function, termination_function
from p3bench.errors import P3BenchError
from p3bench.tasks import get_task

#: How a model step is made from the elites (:class:`ModelVectorEnv`'s ``prediction``).
PREDICTIONS = ("sample", "mean", "ensemble-mean")


def _check_choice(value: str, choices: tuple[str, ...], option: str, example: str) -> None:
    """Refuse a ``value`` not in ``choices``, in one line naming ``option``."""
    if value not in choices:
        raise P3BenchError(
            f"{option}={value!r} is not one of {', '.join(choices)}.", f"e.g. {option}={example}."
        )


def check_prediction(prediction: str, option: str = "prediction") -> None:
    """Refuse a ``prediction`` not in :data:`PREDICTIONS`, in one line naming ``option``."""
    _check_choice(prediction, PREDICTIONS, option, "mean")


#: When a lane draws the elite that steps it (:class:`ModelVectorEnv`'s ``member_per``): every ``step``
#: (appendix A.5; PETS's TS1) or once per ``episode`` (PETS's TS-infinity: each rollout follows one member).
MEMBER_PER = ("step", "episode")


def check_member_per(member_per: str, option: str = "member_per") -> None:
    """Refuse a ``member_per`` not in :data:`MEMBER_PER`, in one line naming ``option``."""
    _check_choice(member_per, MEMBER_PER, option, "episode")


#: Steps of noise a lane draws at once (amortizes the per-lane generator call).
NOISE_BLOCK = 64


@dataclass(frozen=True)
class HaltingRule:
    """MOReL's halt: terminate with ``reward = -penalty`` when disagreement exceeds ``threshold``."""

    threshold: float
    penalty: float


class ModelVectorEnv(VectorEnv):
    """``num_envs`` trajectories through a learned model, stepped as one tensor batch on ``device``.

    Two of Gymnasium's autoreset modes (``metadata["autoreset_mode"]``, https://farama.org/Vector-Autoreset-Mode):

    - ``AutoresetMode.SAME_STEP`` (default; what :class:`p3bench.envs.sb3.SB3VecEnvAdapter` needs): a finished
      trajectory resets in the step that ends it; the returned observation is the new episode's first, and
      ``info["final_obs"]`` / ``info["_final_obs"]`` hold the last one.
    - ``AutoresetMode.NEXT_STEP`` (what MO-Gymnasium's ``MORecordEpisodeStatistics`` assumes): the step that
      ends a trajectory returns its last observation; the next step ignores that lane's action and returns the
      new episode's first observation with a zero reward and ``terminated = truncated = False``.

    :param model: a trained ensemble (:class:`p3bench.dynamics.ensemble.GaussianEnsemble`).
    :param env: the task name, for its termination function and spaces.
    :param start_observations: the pool of start states, shape ``(N, observation_dim)``.
    :param kappa: the temperature of the uncertainty reward ``exp(-u / kappa)`` (Table 4: 1.5).
    :param autoreset_mode: ``AutoresetMode.SAME_STEP`` or ``AutoresetMode.NEXT_STEP`` (or their values,
        ``"SameStep"`` / ``"NextStep"``).
    :param prediction: how a step's next state and reward come from the elites: ``"sample"`` (appendix A.5,
        the default) a sample of one randomly chosen elite's Gaussian; ``"mean"`` that elite's mean;
        ``"ensemble-mean"`` the mean of every elite's mean. The last two are deterministic models of a
        deterministic simulator, for model-based evaluation (``model:prediction=mean``).
    :param member_per: ``"step"`` (appendix A.5, the default) draws the elite of each lane anew every step;
        ``"episode"`` draws it when the lane's episode starts and keeps it to the end (PETS's TS-infinity), so
        a rollout is one member's trajectory, for model-based evaluation (``model:member_per=episode``).
    :param clip_observations: apply the environment's own velocity clip to each predicted next observation
        before the termination check (default; :func:`p3bench.dynamics.termination.clip_function`); off: the
        model's prediction as it is.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        model: Any,
        env: str,
        start_observations: np.ndarray,
        num_envs: int = 1,
        horizon: int = 1000,
        kappa: float = 1.5,
        halting: HaltingRule | None = None,
        device: str | torch.device | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
        prediction: str = "sample",
        member_per: str = "step",
        clip_observations: bool = True,
    ) -> None:
        check_prediction(prediction)
        check_member_per(member_per)
        self.member_per = member_per
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.prediction = prediction
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        self.model = model
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.num_envs = int(num_envs)
        self.horizon = int(horizon)
        self.kappa = float(kappa)
        self.halting = halting
        self.terminated_fn = termination_function(env)
        self.clip_fn = clip_function(env) if clip_observations else None
        self.start_observations = torch.as_tensor(start_observations, dtype=torch.float32, device=self.device)
        observation_dim = self.start_observations.shape[1]
        action_dim = int(model.action_dim)
        if int(model.observation_dim) != observation_dim:
            raise ValueError(
                f"the model predicts {model.observation_dim}-dimensional observations, the start states have "
                f"{observation_dim}"
            )
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (observation_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.reward_space = gym.spaces.Box(
            np.array([-np.inf, 0.0], np.float32), np.array([np.inf, 1.0], np.float32), dtype=np.float32
        )
        self._noise_width = observation_dim + 1
        self._generators: list[torch.Generator] = []
        self._noise = torch.zeros(self.num_envs, NOISE_BLOCK, self._noise_width + 2, device=self.device)
        self._noise_cursor = torch.zeros(self.num_envs, dtype=torch.long)
        self._observations = torch.zeros(self.num_envs, observation_dim, device=self.device)
        self._elapsed = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self._episode_elite = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self._lanes = torch.arange(self.num_envs, device=self.device)
        # NEXT_STEP: lanes whose episode ended in the previous step and that reset in this one
        self._pending_reset = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    # -- randomness ------------------------------------------------------------------------------------
    def _seed_lanes(self, seed: int | list[int] | None) -> None:
        if seed is None:
            seeds = [int(s) for s in np.random.SeedSequence().generate_state(self.num_envs)]
        elif isinstance(seed, int):
            seeds = [seed + lane for lane in range(self.num_envs)]
        else:
            seeds = [int(s) for s in seed]
        self._generators = [torch.Generator(device=self.device).manual_seed(s) for s in seeds]
        self._noise_cursor[:] = NOISE_BLOCK

    def _draw(self, lanes: torch.Tensor) -> torch.Tensor:
        """One row of noise per lane in ``lanes``: ``[uniform start, uniform elite, normal x (obs + 1)]``."""
        cursor = self._noise_cursor[lanes.cpu()]
        for lane in lanes[cursor >= NOISE_BLOCK].tolist():
            block = torch.randn(
                NOISE_BLOCK, self._noise_width + 2, generator=self._generators[lane], device=self.device
            )
            self._noise[lane] = block
            self._noise_cursor[lane] = 0
        cursor = self._noise_cursor[lanes.cpu()]
        rows = self._noise[lanes, cursor.to(self.device)]
        self._noise_cursor[lanes.cpu()] += 1
        return rows

    @staticmethod
    def _normal_to_index(normal: torch.Tensor, count: int) -> torch.Tensor:
        uniform = 0.5 * (1.0 + torch.erf(normal / np.sqrt(2.0)))
        return (uniform * count).long().clamp_(0, count - 1)

    def _start(self, lanes: torch.Tensor) -> None:
        draws = self._draw(lanes)
        index = self._normal_to_index(draws[:, 0], self.start_observations.shape[0])
        self._observations[lanes] = self.start_observations[index]
        # the start row's elite draw is otherwise unused: it picks the episode's member for member_per=episode
        self._episode_elite[lanes] = self._normal_to_index(draws[:, 1], int(self.model.elites))
        self._elapsed[lanes] = 0

    @property
    def episode_members(self) -> torch.Tensor:
        """``(num_envs,)``: the elite that steps each lane's current episode under ``member_per="episode"``."""
        return self._episode_elite.clone()

    def set_episode_members(self, members: torch.Tensor) -> None:
        """Fix the elite of each lane's *current* episode (``member_per="episode"``; later episodes draw
        anew). :func:`p3bench.envs.rollouts.policy_returns` uses it to give each member an equal share of a
        policy's rollouts (``stratify_members``)."""
        if self.member_per != "episode":
            raise P3BenchError(
                f"set_episode_members needs member_per='episode', this env has {self.member_per!r}.",
                "create it with member_per='episode'.",
            )
        members = torch.as_tensor(members, dtype=torch.long, device=self.device).reshape(-1)
        elites = int(self.model.elites)
        if members.numel() != self.num_envs or bool(((members < 0) | (members >= elites)).any()):
            raise P3BenchError(
                f"set_episode_members needs {self.num_envs} member indices in [0, {elites}).",
                "pass one elite index per lane.",
            )
        self._episode_elite = members.clone()

    # -- Gymnasium API --------------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | list[int] | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        if seed is not None or not self._generators:
            self._seed_lanes(seed)
        self._start(self._lanes)
        self._pending_reset[:] = False
        return self._observations.cpu().numpy().copy(), {}

    @torch.no_grad()
    def step(
        self, actions: np.ndarray | torch.Tensor
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = torch.as_tensor(actions, dtype=torch.float32, device=self.device).reshape(self.num_envs, -1)
        actions = actions.clamp(-1.0, 1.0)
        resetting = self._pending_reset.clone()
        live = self._lanes if not resetting.any() else torch.nonzero(~resetting).flatten()
        rewards = torch.zeros(self.num_envs, device=self.device)
        uncertainty = torch.zeros(self.num_envs, device=self.device)
        disagreement = torch.zeros(self.num_envs, device=self.device)
        terminated = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        halted = torch.zeros_like(terminated)
        invalid_lanes = torch.zeros_like(terminated)
        if live.numel():
            draws = self._draw(live)
            if self.member_per == "episode":
                elite_choice = self._episode_elite[live]
            else:
                elite_choice = self._normal_to_index(draws[:, 1], int(self.model.elites))
            noise = draws[:, 2:] if self.prediction == "sample" else torch.zeros_like(draws[:, 2:])
            # the keyword only when asked: a model of another library need not know it
            options = {"average_elites": True} if self.prediction == "ensemble-mean" else {}
            outcome = self.model.step(self._observations[live], actions[live], elite_choice, noise, **options)
            self._elapsed[live] += 1
            next_observations = outcome.next_observations
            if self.clip_fn is not None:
                next_observations = self.clip_fn(next_observations)
            self._observations[live] = next_observations
            terminated[live] = self.terminated_fn(next_observations) | outcome.invalid
            rewards[live] = outcome.rewards
            uncertainty[live] = outcome.uncertainty
            disagreement[live] = outcome.disagreement
            invalid_lanes[live] = outcome.invalid
            if self.halting is not None:
                halted[live] = outcome.disagreement > self.halting.threshold
                terminated |= halted
                rewards = torch.where(halted, torch.full_like(rewards, -self.halting.penalty), rewards)
        truncated = (self._elapsed >= self.horizon) & ~terminated & ~resetting
        done = terminated | truncated
        uncertainty_reward = torch.where(resetting, 0.0, torch.exp(-uncertainty / self.kappa))
        info: dict[str, Any] = {
            "reward": rewards.cpu().numpy(),
            "uncertainty": uncertainty.cpu().numpy(),
            "disagreement": disagreement.cpu().numpy(),
            "invalid": int(invalid_lanes.sum()),
            "invalid_lanes": invalid_lanes.cpu().numpy(),
            "halted": halted.cpu().numpy(),
        }
        if resetting.any():
            self._start(torch.nonzero(resetting).flatten())
        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            self._pending_reset = done
        elif done.any():
            finished = torch.nonzero(done).flatten()
            mask = done.cpu().numpy()
            final = np.empty(self.num_envs, dtype=object)
            finals = self._observations[finished].cpu().numpy()
            for slot, lane in enumerate(finished.tolist()):
                final[lane] = finals[slot]
            info["final_obs"], info["_final_obs"] = final, mask
            self._start(finished)
        vector_reward = torch.stack([rewards, uncertainty_reward], dim=1)
        return (
            self._observations.cpu().numpy().copy(),
            vector_reward.cpu().numpy().astype(np.float32),
            terminated.cpu().numpy(),
            truncated.cpu().numpy(),
            info,
        )


def _autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    """``mode`` as an :class:`AutoresetMode` the model env implements (one-line error otherwise)."""
    supported = (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP)
    try:
        parsed = AutoresetMode(mode)
    except ValueError:
        parsed = None
    if parsed not in supported:
        raise ValueError(
            f"autoreset_mode={mode!r} is not supported: use AutoresetMode.SAME_STEP or NEXT_STEP "
            f"(or {[m.value for m in supported]})"
        )
    return parsed


class ModelEnv(gym.Env):
    """A single learned-model environment: lane 0 of a one-lane :class:`ModelVectorEnv`.

    Passes ``gymnasium.utils.env_checker.check_env``; its reward is the vector of Eq. (4).

    :param render_mode: ``None`` or ``"rgb_array"`` (the model's state drawn by the real MuJoCo task).
    :param width: rendered frame width in pixels (Gymnasium's MuJoCo default, 480).
    :param height: rendered frame height in pixels.
    :param options: :class:`ModelVectorEnv` options (``horizon``, ``kappa``, ``halting``, ``device``).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        model: Any,
        env: str,
        start_observations: np.ndarray,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        **options: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode={render_mode!r} is not supported: use None or one of {self.metadata['render_modes']}"
            )
        self.env_name = env
        self.render_mode = render_mode
        self.vector = ModelVectorEnv(model, env, start_observations, num_envs=1, **options)
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space
        self.reward_space = self.vector.reward_space
        # after an episode ends the vector env has already drawn the next start state; reset() hands it out
        # instead of drawing again, so a single env stays in step with lane 0 of a vector env
        self._next_start: np.ndarray | None = None
        self._observation: np.ndarray | None = None  # the last observation handed out (what render() draws)
        self._mujoco: gym.Env | None = None
        if render_mode is not None:
            if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
                os.environ["MUJOCO_GL"] = "egl"  # headless: MuJoCo's default (glfw) needs a display
            self._mujoco = gym.make(
                get_task(env).gym_id,
                render_mode=render_mode,
                width=width,
                height=height,
                disable_env_checker=True,
            )
            self._mujoco.reset(seed=0)  # the renderer draws whatever state set_mujoco_state writes
            self.metadata = {**self.metadata, "render_fps": self._mujoco.metadata["render_fps"]}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is None and self._next_start is not None:
            self._observation, self._next_start = self._next_start, None
            return self._observation, {}
        if seed is None and not self.vector._generators:
            seed = int(self.np_random.integers(2**31))
        observation, _ = self.vector.reset(seed=seed)
        self._next_start = None
        self._observation = observation[0]
        return self._observation, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, bool, dict]:
        observation, reward, terminated, truncated, info = self.vector.step(np.asarray(action)[None])
        if terminated[0] or truncated[0]:
            self._next_start = observation[0]
            observation = info["final_obs"][:1]  # a single env returns the final state; the user resets
        single_info = {
            key: info[key][0] for key in ("reward", "uncertainty", "disagreement", "halted", "invalid_lanes")
        }
        single_info["invalid"] = info["invalid"]
        self._observation = observation[0]
        return observation[0], reward[0], bool(terminated[0]), bool(truncated[0]), single_info

    def render(self) -> np.ndarray | None:
        """The current model state drawn by MuJoCo (``render_mode="rgb_array"``): an ``(H, W, 3)`` uint8 frame."""
        if self._mujoco is None:
            gym.logger.warn("render() was called without a render_mode: pass render_mode='rgb_array'")
            return None
        if self._observation is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        self.set_mujoco_state(self._observation)
        return self._mujoco.render()

    def set_mujoco_state(self, observation: np.ndarray) -> gym.Env:
        """Write ``observation`` (``qpos[1:]``, then ``qvel``) into the real MuJoCo task; returns that task."""
        if self._mujoco is None:
            raise ValueError("set_mujoco_state needs render_mode='rgb_array'")
        mujoco_env = self._mujoco.unwrapped
        positions = mujoco_env.model.nq - 1  # the x position is not observed
        velocities = mujoco_env.model.nv
        if observation.shape != (positions + velocities,):
            raise ValueError(
                f"an observation of shape {observation.shape} is not {self.env_name}'s qpos[1:] and qvel "
                f"({positions + velocities} values)"
            )
        qpos = np.concatenate([[0.0], observation[:positions]]).astype(np.float64)
        mujoco_env.set_state(qpos, np.asarray(observation[positions:], np.float64))
        return mujoco_env

    def close(self) -> None:
        if self._mujoco is not None:
            self._mujoco.close()
            self._mujoco = None

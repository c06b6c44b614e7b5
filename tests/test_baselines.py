"""Baselines: each learner improves on its start where the answer is known, MOPO's buffer mixes exactly, MOReL
halts exactly, resume equals an uninterrupted run (TD3+BC, BC) or continues it (MOPO), and bad input is refused.

The learned model is replaced by small analytic models with the ensemble's ``step`` interface (next state =
state, reward / uncertainty / disagreement known functions of the action), so the optimum is known in closed
form; the task is ``halfcheetah``, whose termination function only checks that observations are finite.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces

from p3bench.baselines.bc import train_bc
from p3bench.baselines.common import (
    TransitionTensors,
    deterministic_policy,
    model_objectives,
    policy_from_state,
    save_checkpoint,
)
from p3bench.baselines.config import (
    MOPO_SETTINGS,
    MOPO_SWEEP,
    MOREL_SWEEP,
    TD3BC_SWEEP,
    BCConfig,
    MOPOConfig,
    MOReLConfig,
    TD3BCConfig,
    baseline_config,
    candidate_grid,
    default_candidate,
    published_default,
)
from p3bench.baselines.mopo import MixedReplayBuffer, model_vec_env, train_mopo
from p3bench.baselines.morel import (
    behavior_clone_ppo_actor,
    dataset_max_disagreement,
    discounted_returns,
    halting_threshold,
    pessimistic_vec_env,
    train_morel,
    warm_up_value_function,
)
from p3bench.baselines.td3bc import train_td3bc, train_td3bc_sweep
from p3bench.cli import main
from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.ensemble import PREDICTION_BOUND, StepResult
from p3bench.errors import P3BenchError
from tests.conftest import write_d4rl_file

ActionFunction = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _zero(observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    return torch.zeros(actions.shape[0])


class AnalyticModel:
    """The ensemble's ``step`` interface with known reward, uncertainty and disagreement; the state stays put.

    :param interrupt_after: raise ``KeyboardInterrupt`` on this many-plus-one-th step (to test resume).
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        reward: ActionFunction,
        uncertainty: ActionFunction = _zero,
        disagreement: ActionFunction = _zero,
        interrupt_after: int | None = None,
        invalid: ActionFunction | None = None,
    ) -> None:
        self.observation_dim, self.action_dim, self.elites = observation_dim, action_dim, 2
        self.reward, self.uncertainty, self.disagreement = reward, uncertainty, disagreement
        self.interrupt_after, self.calls = interrupt_after, 0
        self.invalid = invalid

    def step(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        elite_choice: torch.Tensor,
        noise: torch.Tensor,
    ) -> StepResult:
        self.calls += 1
        if self.interrupt_after is not None and self.calls > self.interrupt_after:
            raise KeyboardInterrupt
        invalid = (
            self.invalid(observations, actions).bool()
            if self.invalid is not None
            else torch.zeros(actions.shape[0], dtype=torch.bool)
        )
        bound = torch.full((actions.shape[0],), PREDICTION_BOUND)
        # invalid rows as the ensemble reports them: reward 0, uncertainty and disagreement at the bound
        return StepResult(
            next_observations=observations.clone(),
            rewards=torch.where(invalid, 0.0, self.reward(observations, actions)),
            uncertainty=torch.where(invalid, bound, self.uncertainty(observations, actions)),
            disagreement=torch.where(invalid, bound, self.disagreement(observations, actions)),
            invalid=invalid,
        )


def _dataset(
    length: int = 400,
    observation_dim: int = 2,
    action_dim: int = 1,
    seed: int = 0,
    actions: np.ndarray | None = None,
    rewards: np.ndarray | None = None,
    terminal_every: int = 0,
) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    observations = rng.standard_normal((length, observation_dim)).astype(np.float32)
    if actions is None:
        actions = rng.uniform(-1, 1, (length, action_dim)).astype(np.float32)
    terminals = np.zeros(length, bool)
    if terminal_every:
        terminals[terminal_every - 1 :: terminal_every] = True
    timeouts = np.zeros(length, bool)
    timeouts[9::10] = ~terminals[9::10]
    return OfflineDataset(
        observations=observations,
        actions=actions.astype(np.float32),
        rewards=(rewards if rewards is not None else np.zeros(length)).astype(np.float32),
        next_observations=rng.standard_normal((length, observation_dim)).astype(np.float32),
        terminals=terminals,
        timeouts=timeouts,
    )


# -- MOPO --------------------------------------------------------------------------------------------------------
def test_mopo_buffer_mixes_real_and_model_transitions_exactly_per_batch():
    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    buffer = MixedReplayBuffer(400, observation_space, action_space, "cpu", n_envs=4, real_ratio=0.05, seed=3)
    for _ in range(50):  # model transitions are marked by observation -1, reward -7
        buffer.add(
            -np.ones((4, 2)), -np.ones((4, 2)), np.zeros((4, 1)), -7 * np.ones(4), np.zeros(4), [{}] * 4
        )
    real = _dataset(length=30, rewards=np.arange(30.0), terminal_every=3)
    real.observations[:] = np.abs(real.observations) + 1.0  # real transitions: observations > 0
    buffer.attach_real(TransitionTensors.from_dataset(real))
    for batch_size in (256, 100, 20, 64, 1):
        for _ in range(5):
            batch = buffer.sample(batch_size)
            is_real = batch.observations[:, 0] > 0
            assert batch.observations.shape == (batch_size, 2)
            assert int(is_real.sum()) == round(0.05 * batch_size) == buffer.real_count(batch_size)
            assert torch.all(batch.rewards[~is_real] == -7)
            # real rows keep the dataset's own (unpenalized) reward and terminal flag
            rows = batch.rewards[is_real, 0].long()
            assert torch.all(batch.dones[is_real, 0] == torch.as_tensor(real.terminals)[rows].float())
    # pickled (SB3's save_replay_buffer) without the dataset, and the real rows' random stream survives
    restored = pickle.loads(pickle.dumps(buffer))
    assert restored.real is None
    restored.attach_real(TransitionTensors.from_dataset(real))
    torch.testing.assert_close(restored.sample(200).rewards[-10:], buffer.sample(200).rewards[-10:])


def test_mopo_terminates_an_invalid_prediction_with_reward_0_not_minus_lambda_times_the_bound():
    # actions above 0.5 make the prediction invalid (u = 1e4 there): MOPO's r - lambda u would be -2e4
    model = AnalyticModel(
        2,
        1,
        lambda s, a: 1.0 + a[:, 0],
        uncertainty=lambda s, a: torch.full((a.shape[0],), 0.1),
        invalid=lambda s, a: a[:, 0] > 0.5,
    )
    config = MOPOConfig(rollout_envs=4, rollout_length=5)
    env = model_vec_env(model, "halfcheetah", _dataset(), config, 2.0, "cpu")
    env.seed(0)
    env.reset()
    actions = np.array([[0.0], [0.9], [-0.3], [0.7]], np.float32)
    _, rewards, dones, infos = env.step(actions)
    invalid = actions[:, 0] > 0.5
    np.testing.assert_array_equal(dones, invalid)  # the invalid transitions end there ...
    assert all(not infos[lane]["TimeLimit.truncated"] for lane in np.flatnonzero(invalid))  # ... terminated
    np.testing.assert_allclose(rewards[invalid], 0.0)  # with the reward P3's rollouts give them, not -2e4
    np.testing.assert_allclose(rewards[~invalid], 1.0 + actions[~invalid, 0] - 2.0 * 0.1, rtol=1e-6)


def test_mopo_sac_improves_on_its_start_towards_the_known_penalized_optimum(tmp_path):
    # r = -(a - 0.8)^2, u = a^2: MOPO's r - lambda u with lambda = 1 peaks at a* = 0.8 / (1 + lambda) = 0.4
    model = AnalyticModel(2, 1, lambda s, a: -((a[:, 0] - 0.8) ** 2), lambda s, a: a[:, 0] ** 2)
    data = _dataset(rewards=np.zeros(400))
    data.rewards[:] = -((data.actions[:, 0] - 0.8) ** 2)
    config = MOPOConfig(
        rollout_length=5,
        uncertainty_penalty=1.0,
        updates=500,
        rollout_envs=16,
        gradient_steps=2,
        model_buffer_size=4000,
        batch_size=64,
        hidden_sizes=(32, 32),
        learning_rate=3e-3,
        checkpoint_every=10_000,
    )
    trained = train_mopo(data, "halfcheetah", model, config, 0, "cpu", tmp_path / "checkpoint.pt")
    policies, members = trained.policies, trained.members
    assert members[0]["updates"] == 500 and members[0]["stopped_by"] == "updates"
    assert members[0]["lambda"] == 1.0 and members[0]["model_steps"] > 0
    states = torch.as_tensor(data.observations)
    action = policies[0].deterministic_action(states)[:, 0].detach()

    def penalized(a: torch.Tensor) -> float:
        return float((-((a - 0.8) ** 2) - a**2).mean())

    assert penalized(action) > penalized(torch.zeros_like(action)) + 0.1  # SAC starts near a = 0
    assert abs(float(action.mean()) - 0.4) < 0.2


def test_mopo_resume_continues_from_its_checkpoint(tmp_path):
    def reward(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return -(a[:, 0] ** 2)

    config = MOPOConfig(
        updates=60,
        rollout_envs=8,
        gradient_steps=2,
        model_buffer_size=1000,
        batch_size=32,
        hidden_sizes=(16, 16),
        checkpoint_every=20,
        sweep=(0.1, 0.3),
    )
    data = _dataset()
    path = tmp_path / "checkpoint.pt"
    interrupted = AnalyticModel(2, 1, reward, interrupt_after=50)  # member 0 is at 60+ updates by then
    with pytest.raises(KeyboardInterrupt):
        train_mopo(data, "halfcheetah", interrupted, config, 0, "cpu", path, resume=False)
    state = torch.load(path, weights_only=False)
    assert len(state["finished"]) == 1 and state["current"]["index"] == 1
    assert (tmp_path / state["current"]["agent"]).exists() and (
        tmp_path / state["current"]["replay"]
    ).exists()
    saved_updates = int(state["current"]["agent"].split("-")[-1].removesuffix(".zip"))
    assert saved_updates >= 20
    resumed_model = AnalyticModel(2, 1, reward)
    temporary = Path(tempfile.gettempdir())
    logs_before = set(temporary.glob("SB3-*"))
    trained = train_mopo(data, "halfcheetah", resumed_model, config, 0, "cpu", path, resume=True)
    assert set(temporary.glob("SB3-*")) == logs_before  # SB3's logger leaves no /tmp/SB3-<time> folder
    policies, members = trained.policies, trained.members
    assert [member["lambda"] for member in members] == [0.1, 0.3] and len(policies) == 2
    assert [member["updates"] for member in members] == [60, 60]
    # the resumed member continued from its checkpoint: it needed fewer model steps than a fresh start
    fresh = AnalyticModel(2, 1, reward)
    single = dataclasses.replace(config, sweep=(0.3,))
    train_mopo(data, "halfcheetah", fresh, single, 0, "cpu", tmp_path / "fresh.pt")
    assert resumed_model.calls < fresh.calls
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix in (".zip", ".pkl")) == []


# -- MOReL -------------------------------------------------------------------------------------------------------
def test_a_resumed_morel_member_keeps_its_starts_cloning_loss_and_warm_up_model_steps(tmp_path):
    """A member restored from the checkpoint in another process never runs ``build``, which measured its
    behaviour-cloning loss and its critic's warm-up: both travel in the checkpoint, and the warm-up's model
    steps still count in the member's model steps."""
    config = MOReLConfig(
        pessimism=1.0,
        horizon=5,
        updates=6,
        envs=4,
        steps_per_env=8,
        epochs=1,
        batch_size=32,
        hidden_sizes=(8, 8),
        behavior_cloning_steps=20,
        checkpoint_every=2,
    )
    data = _dataset(length=200)
    whole_model = AnalyticModel(2, 1, lambda s, a: a[:, 0])
    whole = train_morel(data, "halfcheetah", whole_model, config, 0, "cpu", tmp_path / "whole.pt").members[0]
    path = tmp_path / "parts" / "checkpoint.pt"
    path.parent.mkdir()
    interrupted = AnalyticModel(2, 1, lambda s, a: a[:, 0], interrupt_after=whole_model.calls - 4)
    with pytest.raises(KeyboardInterrupt):
        train_morel(data, "halfcheetah", interrupted, config, 0, "cpu", path)
    assert torch.load(path, weights_only=False)["current"]["index"] == 0  # inside its only member
    resumed = train_morel(
        data, "halfcheetah", AnalyticModel(2, 1, lambda s, a: a[:, 0]), config, 0, "cpu", path, resume=True
    ).members[0]
    assert resumed["behavior_cloning_loss"] == whole["behavior_cloning_loss"]
    assert (
        resumed["value_warmup_model_steps"]
        == whole["value_warmup_model_steps"]
        == config.horizon * config.envs
    )
    assert resumed["value_warmup_loss"] == whole["value_warmup_loss"]
    assert resumed["model_steps"] > resumed["value_warmup_model_steps"]


def test_morel_threshold_is_the_dataset_maximum_and_halting_is_exact_with_the_penalty():
    model = AnalyticModel(2, 1, lambda s, a: 1.0 + a[:, 0], disagreement=lambda s, a: a[:, 0].abs())
    data = _dataset(length=103)
    tensors = TransitionTensors.from_dataset(data)
    largest = dataset_max_disagreement(model, tensors.observations, tensors.actions, batch_size=10)
    assert largest == pytest.approx(float(np.abs(data.actions).max()), abs=0)
    assert model.calls == 11  # ceil(103 / 10) batches, no loop per transition
    threshold = halting_threshold(largest, 2.0)
    assert threshold == pytest.approx(largest / 2.0)
    config = MOReLConfig(envs=5, horizon=50, halt_penalty=25.0)
    env = pessimistic_vec_env(model, "halfcheetah", data.initial_observations, config, threshold, "cpu")
    env.seed(0)
    env.reset()
    actions = np.array([[0.0], [threshold * 0.999], [threshold], [threshold * 1.001], [-1.0]], np.float32)
    _, rewards, dones, infos = env.step(actions)
    halted = np.abs(actions[:, 0]) > threshold  # strictly above the threshold
    np.testing.assert_array_equal(dones, halted)
    np.testing.assert_allclose(rewards[halted], -25.0)
    np.testing.assert_allclose(rewards[~halted], 1.0 + actions[~halted, 0], rtol=1e-6)
    assert all(not infos[lane]["TimeLimit.truncated"] for lane in np.flatnonzero(halted))  # terminated
    with pytest.raises(P3BenchError, match="pessimism"):
        halting_threshold(largest, 0.0)


def test_discounted_returns_end_at_each_episode_and_mark_unfinished_ones():
    rewards = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    dones = np.array([[False, False], [True, False], [False, True]])
    returns, complete = discounted_returns(rewards, dones, 0.5)
    np.testing.assert_allclose(returns, [[2.0, 1.75], [2.0, 1.5], [3.0, 1.0]])
    np.testing.assert_array_equal(complete, [[True, True], [True, True], [False, True]])


def test_morel_value_warmup_predicts_the_cloned_policys_returns_better_than_a_cold_critic():
    from stable_baselines3 import PPO

    # reward 1 + s_0 and the state stays put, horizon 3, gamma 0.5: from s the returns-to-go are
    # (1 + s_0) (1.75, 1.5, 1), so the least-squares value of s (time is not observed) is (1 + s_0) 4.25 / 3
    model = AnalyticModel(2, 1, lambda s, a: 1.0 + s[:, 0])
    data = _dataset(length=400)
    config = MOReLConfig(envs=16, horizon=3, hidden_sizes=(32, 32))
    env = pessimistic_vec_env(model, "halfcheetah", data.initial_observations, config, 1.0, "cpu")
    agent = PPO("MlpPolicy", env, gamma=0.5, policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu")
    behavior_clone_ppo_actor(agent, TransitionTensors.from_dataset(data), 100, 64, 0)
    starts = torch.as_tensor(data.initial_observations)
    truth = (1.0 + starts[:, 0]) * 4.25 / 3.0

    def error() -> float:
        with torch.no_grad():
            return float(((agent.policy.predict_values(starts)[:, 0] - truth) ** 2).mean())

    actor = [parameter.clone() for parameter in agent.policy.action_net.parameters()]
    cold = error()
    loss, model_steps = warm_up_value_function(agent, env, 30, 1500, 128, 0)
    warmed = error()
    assert warmed < 0.02 * cold and warmed < 0.01 * float(truth.var())
    assert model_steps == 30 * 16 and np.isfinite(loss)  # (the targets' own spread within a state stays)
    for before, after in zip(actor, agent.policy.action_net.parameters(), strict=True):
        assert torch.equal(before, after)  # only the critic moved: the cloned actor is untouched


def test_morel_ppo_improves_on_its_behaviour_cloned_start(tmp_path):
    # reward a, disagreement |a|: the data's actions lie in [-0.5, 0.5], so the threshold (pessimism 1) is
    # max |a| ~ 0.5; BC starts at the data's mean action 0 (reward 0); the best policy sits just below 0.5
    model = AnalyticModel(2, 1, lambda s, a: a[:, 0], disagreement=lambda s, a: a[:, 0].abs())
    rng = np.random.default_rng(1)
    data = _dataset(length=500, actions=rng.uniform(-0.5, 0.5, (500, 1)))
    config = MOReLConfig(
        pessimism=1.0,
        halt_penalty=5.0,
        horizon=10,
        updates=20,
        envs=32,
        steps_per_env=32,
        epochs=5,
        batch_size=256,
        hidden_sizes=(32, 32),
        initial_log_std=-1.0,
        learning_rate=3e-3,
        behavior_cloning_steps=300,
        checkpoint_every=100,
    )
    trained = train_morel(data, "halfcheetah", model, config, 0, "cpu", tmp_path / "checkpoint.pt")
    policies, members, extra = trained.policies, trained.members, trained.extra
    threshold = members[0]["threshold"]
    assert threshold == pytest.approx(extra["max_disagreement"]) and threshold == pytest.approx(0.5, abs=0.01)
    assert members[0]["behavior_cloning_loss"] < 0.1  # the clone fits the data's mean action
    # the critic was warmed on one horizon of every lane before PPO, and those model steps are counted
    assert members[0]["value_warmup_model_steps"] == config.horizon * config.envs
    assert members[0]["model_steps"] > members[0]["value_warmup_model_steps"]
    action = policies[0].deterministic_action(torch.as_tensor(data.observations))[:, 0].detach()
    per_step = torch.where(action.abs() > threshold, torch.full_like(action, -5.0), action)
    assert float(per_step.mean()) > 0.1  # the cloned start (mean action ~0) earns about 0 per step


# -- TD3+BC and BC ---------------------------------------------------------------------------------------------------
def _bandit(
    length: int = 2000, seed: int = 0
) -> tuple[OfflineDataset, Callable[[torch.Tensor], torch.Tensor]]:
    """One-step episodes; reward -(a - target(s))^2 with target(s) = 0.7 tanh(s_0); uniform random data."""

    def target(observations: torch.Tensor) -> torch.Tensor:
        return 0.7 * torch.tanh(observations[:, :1])

    data = _dataset(length=length, seed=seed, terminal_every=1)
    data.timeouts[:] = False
    data.rewards[:] = -((data.actions - target(torch.as_tensor(data.observations)).numpy()) ** 2)[:, 0]
    return data, target


def test_td3bc_improves_on_its_starting_policy():
    data, target = _bandit()
    tensors = TransitionTensors.from_dataset(data)
    config = TD3BCConfig(updates=1500, batch_size=128, hidden_sizes=(64, 64), learning_rate=1e-3)
    states = torch.as_tensor(np.random.default_rng(5).standard_normal((500, 2)), dtype=torch.float32)

    def true_reward(policy: torch.nn.Module) -> float:
        return float(-((policy.deterministic_action(states).detach() - target(states)) ** 2).mean())

    start, _ = train_td3bc(tensors, TD3BCConfig(updates=1, hidden_sizes=(64, 64)), 0)
    trained, accounting = train_td3bc(tensors, config, 0)
    assert accounting["updates"] == 1500 and accounting["stopped_by"] == "updates"
    assert true_reward(trained) > true_reward(start) + 0.05
    assert true_reward(trained) > -0.05  # the optimum is 0; uniform random actions score about -0.5


def test_bc_recovers_a_known_behaviour_policy():
    rng = np.random.default_rng(2)
    weight = torch.tensor([[0.9, -0.4], [0.3, 0.8], [-0.5, 0.2]])

    def behaviour(observations: torch.Tensor) -> torch.Tensor:
        return torch.tanh(observations @ weight.T)

    observations = rng.standard_normal((3000, 2)).astype(np.float32)
    data = _dataset(length=3000, action_dim=3, actions=behaviour(torch.as_tensor(observations)).numpy())
    data.observations[:] = observations
    config = BCConfig(updates=1500, hidden_sizes=(64, 64), learning_rate=1e-3)
    policy, accounting = train_bc(TransitionTensors.from_dataset(data), config, 0)
    fresh = torch.as_tensor(rng.standard_normal((1000, 2)), dtype=torch.float32)
    error = float((policy.deterministic_action(fresh).detach() - behaviour(fresh)).pow(2).mean())
    assert error < 5e-3 and accounting["loss"] < 5e-3


@pytest.mark.parametrize("learner", ["td3bc", "bc"])
def test_resume_equals_an_uninterrupted_run(tmp_path, learner):
    data, _ = _bandit(length=300)
    tensors = TransitionTensors.from_dataset(data)
    if learner == "td3bc":
        train, config = (
            train_td3bc,
            TD3BCConfig(updates=40, batch_size=32, hidden_sizes=(16, 16), checkpoint_every=10),
        )
    else:
        train, config = (
            train_bc,
            BCConfig(updates=40, batch_size=32, hidden_sizes=(16, 16), checkpoint_every=10),
        )
    whole, _ = train(tensors, config, 3, checkpoint_path=tmp_path / "whole.pt")

    def interrupt(update: int) -> None:
        if update == 23:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(tensors, config, 3, checkpoint_path=tmp_path / "parts.pt", on_update=interrupt)
    saved = torch.load(tmp_path / "parts.pt", weights_only=False)
    assert saved["update"] == 20 and saved["cpu_seconds"] >= 0
    save_checkpoint(tmp_path / "old.pt", {key: value for key, value in saved.items() if key != "cpu_seconds"})
    resumed, accounting = train(tensors, config, 3, checkpoint_path=tmp_path / "parts.pt", resume=True)
    assert accounting["updates"] == 40
    assert accounting["cpu_seconds"] >= saved["cpu_seconds"]  # the earlier session's CPU seconds carried over
    # a checkpoint from before CPU seconds were kept: they stay unknown, never counted from zero
    _, old = train(tensors, config, 3, checkpoint_path=tmp_path / "old.pt", resume=True)
    assert old["updates"] == 40 and old["cpu_seconds"] is None
    for key, value in whole.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[key], value, rtol=0, atol=0)


def _same_weights(left: torch.nn.Module, right: torch.nn.Module) -> bool:
    return all(torch.equal(value, right.state_dict()[key]) for key, value in left.state_dict().items())


def test_td3bc_sweep_is_each_alpha_alone_and_resumes_exactly(tmp_path):
    data, _ = _bandit(length=300)
    tensors = TransitionTensors.from_dataset(data)
    config = TD3BCConfig(
        sweep=(1.0, 5.0), updates=30, batch_size=32, hidden_sizes=(16, 16), checkpoint_every=10
    )
    whole = train_td3bc_sweep(tensors, config, 3, "cpu", tmp_path / "whole" / "checkpoint.pt")
    assert [member["alpha"] for member in whole.members] == [1.0, 5.0]
    assert [member["updates"] for member in whole.members] == [30, 30]
    alone, _ = train_td3bc(tensors, dataclasses.replace(config, sweep=None, alpha=5.0), 3)
    assert _same_weights(whole.policies[1], alone)  # a candidate is TD3+BC with its alpha, nothing shared
    assert not _same_weights(whole.policies[0], alone)
    # interrupted inside the second candidate, then resumed: the same two policies
    parts = tmp_path / "parts"
    parts.mkdir()
    first = dataclasses.replace(config, sweep=None, alpha=1.0)
    train_td3bc(tensors, first, 3, checkpoint_path=parts / "member0-checkpoint.pt")

    def interrupt(update: int) -> None:
        if update == 23:
            raise KeyboardInterrupt

    second = dataclasses.replace(config, sweep=None, alpha=5.0)
    with pytest.raises(KeyboardInterrupt):
        train_td3bc(tensors, second, 3, checkpoint_path=parts / "member1-checkpoint.pt", on_update=interrupt)
    resumed = train_td3bc_sweep(tensors, config, 3, "cpu", parts / "checkpoint.pt", resume=True)
    assert all(_same_weights(a, b) for a, b in zip(resumed.policies, whole.policies, strict=True))
    assert [len(snapshots) for snapshots in resumed.snapshots] == [len(config.snapshot_fractions)] * 2
    with pytest.raises(P3BenchError, match="per candidate"):
        TD3BCConfig(sweep=TD3BC_SWEEP, budget_minutes=1.0)  # the old whole-run share is refused for a grid


def test_snapshots_sit_at_fractions_of_the_budget_and_are_the_policy_there():
    data, _ = _bandit(length=300)
    tensors = TransitionTensors.from_dataset(data)
    fractions = (0.25, 0.5, 1.0)
    config = TD3BCConfig(updates=40, batch_size=32, hidden_sizes=(16, 16), snapshot_fractions=fractions)
    final, accounting = train_td3bc(tensors, config, 3)
    snapshots = accounting["snapshots"]
    assert [snapshot["updates"] for snapshot in snapshots] == [
        math.ceil(f * config.updates) for f in fractions
    ]
    assert [snapshot["fraction"] for snapshot in snapshots] == list(fractions)
    assert all(a["wall_seconds"] <= b["wall_seconds"] for a, b in zip(snapshots, snapshots[1:], strict=False))
    halfway, _ = train_td3bc(tensors, dataclasses.replace(config, updates=20), 3)
    assert _same_weights(policy_from_state(snapshots[1]["policy"]), halfway)
    assert _same_weights(policy_from_state(snapshots[2]["policy"]), final)
    for bad in ((0.5, 0.25), (0.0, 1.0), (0.5, 1.5)):
        with pytest.raises(P3BenchError, match="snapshot_fractions"):
            BCConfig(snapshot_fractions=bad)


def test_a_per_candidate_budget_gives_every_candidate_its_own_wall_clock(tmp_path):
    data, _ = _bandit(length=300)
    budget = 0.4  # seconds per candidate
    config = TD3BCConfig(
        sweep=(1.0, 2.5),
        updates=10**7,
        batch_size=32,
        hidden_sizes=(8, 8),
        budget_minutes=budget / 60,
        budget_scope="candidate",
        snapshot_fractions=(0.5, 1.0),
    )
    trained = train_td3bc_sweep(TransitionTensors.from_dataset(data), config, 0, "cpu", tmp_path / "c.pt")
    for member, snapshots in zip(trained.members, trained.snapshots, strict=True):
        assert member["stopped_by"] == "wall_clock" and budget <= member["wall_seconds"] < budget + 2.0
        assert member["budget_minutes"] == pytest.approx(budget / 60)
        # the time limit bound, so the half-way snapshot was taken at half of it
        assert budget / 2 <= snapshots[0]["wall_seconds"] < member["wall_seconds"]
    # the SB3 sweep: per candidate, each member gets the whole budget; for the run, they share it
    model = AnalyticModel(2, 1, lambda s, a: -(a[:, 0] ** 2))
    settings = dict(
        sweep=(0.1, 0.3),
        updates=10**6,
        rollout_envs=8,
        gradient_steps=2,
        model_buffer_size=1000,
        batch_size=32,
        hidden_sizes=(8, 8),
        budget_minutes=2 * budget / 60,
    )
    runs = {}
    for scope in ("candidate", "run"):
        config = MOPOConfig(**settings, budget_scope=scope)
        runs[scope] = train_mopo(
            _dataset(), "halfcheetah", model, config, 0, "cpu", tmp_path / scope / "c.pt"
        )
    for member in runs["candidate"].members:  # each candidate had the whole limit after its own start
        assert member["stopped_by"] == "wall_clock" and member["wall_seconds"] >= 2 * budget
        assert member["budget_minutes"] == pytest.approx(2 * budget / 60)
    # the old protocol: the members share the limit, so together they stay within it (building counts too)
    shared = runs["run"].members
    assert all(member["stopped_by"] == "wall_clock" for member in shared)
    assert sum(member["wall_seconds"] for member in shared) <= runs["run"].wall_seconds <= 2 * budget + 1.0
    assert shared[0]["budget_minutes"] < 2 * budget / 60 and runs["candidate"].wall_seconds > 4 * budget


def test_a_wall_clock_budget_stops_training_and_says_so():
    data, _ = _bandit(length=300)
    config = TD3BCConfig(updates=10**7, batch_size=32, hidden_sizes=(8, 8), budget_minutes=0.2 / 60)
    _, accounting = train_td3bc(TransitionTensors.from_dataset(data), config, 0)
    assert accounting["stopped_by"] == "wall_clock" and 0 < accounting["updates"] < 10**7
    assert 0.2 <= accounting["wall_seconds"] < 2.0


# -- candidate grids -------------------------------------------------------------------------------------------------
def test_candidate_grids_hold_the_papers_sweeps_and_the_published_default():
    for name in ("hopper-random", *MOPO_SETTINGS):
        grid = candidate_grid("mopo", name)
        assert list(grid) == sorted(set(grid)) and set(MOPO_SWEEP) <= set(grid)
        # the published default is what a run without a sweep uses, and it is one of the candidates
        assert published_default("mopo", name) == baseline_config("mopo", name, "paper").uncertainty_penalty
        assert published_default("mopo", name) in grid
    for algorithm, sweep, config in (
        ("morel", MOREL_SWEEP, MOReLConfig()),
        ("td3bc", TD3BC_SWEEP, TD3BCConfig()),
    ):
        assert candidate_grid(algorithm, "walker2d-medium") == sweep
        default = published_default(algorithm, "walker2d-medium")
        assert default in sweep and default == getattr(
            config, "pessimism" if algorithm == "morel" else "alpha"
        )
    assert candidate_grid("bc", "hopper-random") == () and published_default("bc", "hopper-random") is None
    entries = [{"lambda": value} for value in candidate_grid("mopo", "hopper-medium-replay")]
    chosen = default_candidate("mopo", "hopper-medium-replay", entries)
    assert entries[chosen]["lambda"] == MOPO_SETTINGS["hopper-medium-replay"][1]
    assert default_candidate("mopo", "hopper-medium-replay", [{"lambda": 0.1}]) is None
    assert default_candidate("bc", "hopper-random", [{}]) == 0


# -- the pool's model objectives -------------------------------------------------------------------------------------
def test_model_objectives_are_eq4_sums_over_the_horizon():
    kappa = 1.5
    # reward = the action, u = kappa ln 2 so exp(-u / kappa) = 1/2; no termination: every rollout runs H = 7
    model = AnalyticModel(
        2, 1, lambda s, a: a[:, 0], lambda s, a: torch.full((a.shape[0],), kappa * np.log(2.0))
    )
    policies = []
    for bias in (0.0, 0.5):
        policy = deterministic_policy(2, 1, (4,))
        with torch.no_grad():  # a constant action: tanh(bias)
            for parameter in policy.parameters():
                parameter.zero_()
            policy.mean_head.bias.fill_(float(np.arctanh(bias)))
        policies.append(policy)
    objectives = model_objectives(model, "halfcheetah", policies, _dataset().observations, 5, 7, kappa)
    np.testing.assert_allclose(objectives, [[0.0, 3.5], [3.5, 3.5]], atol=1e-5)


# -- the run command --------------------------------------------------------------------------------------------------
def test_bad_input_is_a_clear_error_before_any_work(capsys, p3bench_home):
    cases = [
        (["--algo", "mopoo"], "Unknown algorithm 'mopoo'. Did you mean 'mopo'?"),
        (["--algo", "mopo", "--lambda", "-1"], "lambda (--lambda) must be a finite number >= 0, got -1.0"),
        (["--algo", "mopo", "--lambda", "nan"], "lambda (--lambda) must be a finite number"),
        (["--algo", "morel", "--pessimism", "0"], "pessimism (--pessimism) must be a finite number > 0"),
        (["--algo", "morel", "--lambda", "0.3"], "--lambda does not apply to --algo morel"),
        (["--algo", "mopo", "--sweep", "--lambda", "0.3"], "cannot also take --lambda"),
        (["--algo", "bc", "--sweep"], "--sweep does not apply to --algo bc"),
        (["--algo", "bc", "--grid"], "--grid does not apply to --algo bc"),
        (["--algo", "p3", "--grid"], "P3's candidates are its pool"),
        (["--algo", "mopo", "--grid", "--lambda", "0.3"], "cannot also take --lambda"),
        (["--algo", "mopo", "--grid", "--sweep"], "--sweep and --grid each choose"),
        (["--algo", "td3bc", "--sweep", "--budget-minutes", "5"], "per candidate"),
        (["--algo", "td3bc", "--match-p3", "--budget-minutes", "5"], "pass only one of them"),
        (["--algo", "td3bc", "--match-p3", "2"], "No complete P3 run p3-hopper-random-paper-s0"),
        (
            ["--algo", "mopo", "--match-p3", "--no-clip-observations"],
            "No complete P3 run p3-hopper-random-paper-s0-no-clip to match",
        ),
        (["--algo", "p3", "--updates", "10"], "--updates does not apply to --algo p3"),
        (["--algo", "mopo", "--guided-updates", "300"], "--guided-updates does not apply to --algo mopo"),
        (["--algo", "bc", "--updates", "0"], "updates must be >= 1"),
        (["--algo", "bc", "--budget-minutes", "-2"], "--budget-minutes must be a finite number > 0"),
        (
            ["--algo", "td3bc", "--no-clip-observations"],
            "--no-clip-observations does not apply to --algo td3bc",
        ),
    ]
    for arguments, message in cases:
        assert main(["run", "--dataset", "hopper-random", *arguments]) == 1
        assert message in capsys.readouterr().err
    assert not (p3bench_home / "datasets").exists()  # refused before anything was built
    with pytest.raises(P3BenchError, match="mopo has no setting lamda"):
        baseline_config("mopo", "hopper-random", "quick", lamda=0.3)


def test_run_dispatches_baselines_with_record_pool_objectives_and_resume(tmp_path, p3bench_home):
    from p3bench.common.files import read_json
    from p3bench.data.importers import import_d4rl
    from p3bench.experiment import run_learner
    from p3bench.pools import load_pool_actor

    write_d4rl_file(tmp_path / "hopper.hdf5", length=600)
    import_d4rl(tmp_path / "hopper.hdf5", "hopper-medium")
    name, caps = "hopper-medium@d4rl", {"max_epochs": 2}
    tiny = {"hidden_sizes": (8, 8), "objective_episodes": 3, "objective_horizon": 5}
    # model-free first: no model is cached yet, so the pool has no model objectives
    bc = run_learner("bc", name, "quick", overrides={**tiny, "updates": 20}, model_overrides=caps)
    assert (
        "objectives" not in read_json(bc.directory / "pool.json")["entries"][0] and bc.record["model"] is None
    )
    morel = run_learner(
        "morel",
        name,
        "quick",
        overrides={
            **tiny,
            "sweep": (1.0, 5.0),
            "updates": 1,
            "envs": 4,
            "steps_per_env": 16,
            "batch_size": 32,
            "behavior_cloning_steps": 5,
        },
        model_overrides=caps,
    )
    record = read_json(morel.directory / "run.json")
    assert morel.directory.name == "morel-hopper-medium_at_d4rl-quick-s0-sweep-model-e2"
    assert record["status"] == "complete" and record["config"]["sweep"] == [1.0, 5.0]
    assert record["dataset"]["content_hash"] and record["package_versions"]["stable-baselines3"]
    assert record["budget"]["real_steps"] == 0 and record["budget"]["model_steps"] > 0
    assert record["budget"]["updates_by_policy"] == [1, 1] and record["budget"]["stopped_by"] == "updates"
    # CPU seconds beside wall seconds, per candidate and for the run (a process's CPU time, all its threads)
    cpus, walls = record["budget"]["cpu_seconds_by_policy"], record["budget"]["wall_seconds_by_policy"]
    assert len(cpus) == 2 and all(
        0 < cpu <= wall * torch.get_num_threads() + 0.05 for cpu, wall in zip(cpus, walls, strict=True)
    )
    assert record["budget"]["learner_cpu_seconds"] == pytest.approx(sum(cpus))
    actor, entries = load_pool_actor(morel.directory)
    assert actor.policy_count == 2 and [entry["pessimism"] for entry in entries] == [1.0, 5.0]
    assert all(len(entry["objectives"]) == 2 for entry in entries)
    # now the model is cached: TD3+BC's pool gets objectives; a second start needs --resume
    td3bc = run_learner("td3bc", name, "quick", overrides={**tiny, "updates": 30}, model_overrides=caps)
    assert len(read_json(td3bc.directory / "pool.json")["entries"][0]["objectives"]) == 2
    with pytest.raises(P3BenchError, match="--resume"):
        run_learner("td3bc", name, "quick", overrides={**tiny, "updates": 30}, model_overrides=caps)
    longer = run_learner(
        "td3bc", name, "quick", resume=True, overrides={**tiny, "updates": 50}, model_overrides=caps
    )
    assert longer.record["budget"]["total_updates"] == 50  # resumed at 30, not restarted
    wider = {**tiny, "hidden_sizes": (16, 16), "updates": 60}  # a resume never mixes two configs in one run
    with pytest.raises(P3BenchError, match=r"hidden_sizes \[8, 8\] then, \[16, 16\] now"):
        run_learner("td3bc", name, "quick", resume=True, overrides=wider, model_overrides=caps)
    # scalarized goes through the same dispatch (P3's own code)
    p3_tiny = {
        "perturbations": 2,
        "horizon": 5,
        "reference_count": 2,
        "guided_updates": 2,
        "extension_updates": 1,
        "behavior_cloning_steps": 5,
        "hidden_sizes": (8, 8),
    }
    scalarized = run_learner("scalarized", name, "quick", overrides=p3_tiny, model_overrides=caps)
    assert (
        scalarized.record["config"]["scalarization"] is True and scalarized.record["pool_size"] == 2
    )  # A.9: n


def test_the_clock_counts_cpu_seconds_beside_wall_seconds_and_carries_both_over_a_resume():
    """A sleeping learner spends wall seconds and no CPU seconds (what a paused or starved one looks like);
    a resume adds the earlier session's seconds to both; unknown CPU seconds stay unknown."""
    import time

    from p3bench.common.clock import RunClock, core_share, known_total

    clock = RunClock()
    time.sleep(0.2)
    assert clock.elapsed >= 0.2 and clock.cpu_elapsed is not None and clock.cpu_elapsed < 0.1
    assert core_share(clock.cpu_elapsed, clock.elapsed) < 0.5
    resumed = RunClock(spent_seconds=100.0, spent_cpu_seconds=40.0)
    assert 100.0 <= resumed.elapsed < 101.0 and 40.0 <= resumed.cpu_elapsed < 41.0
    assert RunClock(100.0, None).cpu_elapsed is None and core_share(None, 10.0) is None
    assert (
        core_share(5.0, 10.0) == 0.5 and known_total([1.0, 2.0]) == 3.0 and known_total([1.0, None]) is None
    )


def test_a_resumed_member_keeps_the_deadline_it_started_with_in_either_budget_scope():
    """A run-scoped budget shares what is left when a member starts among the members left; a member resumed
    from a checkpoint (its spent seconds counted in ``elapsed``) keeps that deadline instead of taking an equal
    share of what is left at the resume (which would give it more than its share)."""
    from p3bench.baselines.common import BudgetClock

    run = BudgetClock(10.0, spent_seconds=0.0, scope="run")  # 600 s for 2 members
    assert run.member_deadline(0.0, 2) == pytest.approx(300.0)
    resumed = BudgetClock(10.0, spent_seconds=200.0, scope="run")  # 200 s into the first member
    assert resumed.member_deadline(0.0, 2) == pytest.approx(300.0)  # not 200 + 400 / 2
    assert resumed.member_deadline(300.0, 1) == pytest.approx(600.0)  # the last member: all that is left
    candidate = BudgetClock(10.0, spent_seconds=200.0, scope="candidate")
    assert candidate.member_deadline(150.0, 3) == pytest.approx(750.0)
    assert BudgetClock(None).member_deadline(0.0, 2) is None

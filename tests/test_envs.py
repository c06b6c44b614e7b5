"""The learned-model environments: Gymnasium's checker, single/vector agreement, rewards, bad input, SB3,
autoreset modes with Gymnasium's and MO-Gymnasium's episode statistics, rendering."""

import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import RecordEpisodeStatistics
from mo_gymnasium.wrappers.vector import MORecordEpisodeStatistics

from p3bench.dynamics.config import EnsembleConfig
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.envs.model_env import HaltingRule, ModelEnv, ModelVectorEnv
from p3bench.envs.sb3 import SB3VecEnvAdapter
from p3bench.envs.wrappers import SingleWeightedSumReward, WeightedSumReward
from p3bench.errors import P3BenchError

#: ``gymnasium.make`` kwargs of a dataset small enough to build and train on in a test.
TINY_DATASET = {"dataset": "hopper-random", "dataset_size": 2000}


def _model(seed: int = 0) -> ProbabilisticEnsemble:
    config = EnsembleConfig(members=3, elites=2, hidden_sizes=(16, 16))
    return ProbabilisticEnsemble(11, 3, config, generator=torch.Generator().manual_seed(seed))


def _starts(count: int = 20) -> np.ndarray:
    starts = np.zeros((count, 11), np.float32)
    starts[:, 0] = 1.25  # healthy hopper height
    starts[:, 1:] = np.random.default_rng(0).uniform(-0.005, 0.005, (count, 10))
    return starts


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_single_env_passes_gymnasiums_checker():
    env = ModelEnv(_model(), "hopper", _starts(), horizon=50)
    check_env(env, skip_render_check=True)
    assert env.reward_space.shape == (2,)


def test_single_and_vector_envs_give_the_same_trajectory_for_the_same_seed():
    vector = ModelVectorEnv(_model(), "hopper", _starts(), num_envs=4, horizon=30)
    single = ModelEnv(_model(), "hopper", _starts(), horizon=30)
    vector_observation, _ = vector.reset(seed=7)
    single_observation, _ = single.reset(seed=7)
    np.testing.assert_array_equal(vector_observation[0], single_observation)
    actions = np.random.default_rng(1).uniform(-1, 1, (60, 4, 3)).astype(np.float32)
    for step in range(60):  # through at least one episode end and restart
        vector_observation, vector_reward, terminated, truncated, info = vector.step(actions[step])
        single_observation, single_reward, single_terminated, single_truncated, single_info = single.step(
            actions[step, 0]
        )
        # batch size changes the float rounding of the model's products (1 ulp), never the random numbers
        np.testing.assert_allclose(single_reward, vector_reward[0], rtol=1e-4, atol=1e-5)
        assert (single_terminated, single_truncated) == (bool(terminated[0]), bool(truncated[0]))
        if single_terminated or single_truncated:
            np.testing.assert_allclose(single_observation, info["final_obs"][0], rtol=1e-4, atol=1e-5)
            single_observation, _ = single.reset()
        np.testing.assert_allclose(single_observation, vector_observation[0], rtol=1e-4, atol=1e-5)


def test_mean_predictions_are_the_members_means_whatever_the_seed():
    config = EnsembleConfig(members=3, elites=2, hidden_sizes=(16, 16))
    model = ProbabilisticEnsemble(11, 3, config, generator=torch.Generator().manual_seed(0))
    starts, action = _starts(1), np.full((1, 3), 0.3, np.float32)

    def first_step(prediction: str, seed: int) -> np.ndarray:
        # NextStep: the step returns its own next state even when it ends the episode (an untrained model)
        env = ModelVectorEnv(
            model, "hopper", starts, num_envs=1, horizon=30, prediction=prediction, autoreset_mode="NextStep"
        )
        env.reset(seed=seed)
        return env.step(action)[0][0]

    def member_mean(member: int) -> np.ndarray:
        observation, chosen = torch.as_tensor(starts), torch.tensor([member])
        return model.step(observation, torch.as_tensor(action), chosen, torch.zeros(1, 12)).next_observations[
            0
        ]

    means = [member_mean(member).numpy() for member in range(2)]
    np.testing.assert_array_equal(first_step("ensemble-mean", 0), first_step("ensemble-mean", 1))
    np.testing.assert_allclose(first_step("ensemble-mean", 0), np.mean(means, 0), rtol=1e-5, atol=1e-6)
    # "mean": one randomly chosen elite's mean, no noise
    for seed in range(4):
        step = first_step("mean", seed)
        assert any(np.allclose(step, mean, rtol=1e-5, atol=1e-6) for mean in means)
    assert not np.allclose(first_step("sample", 0), first_step("sample", 1))  # a sample: the seed matters
    with pytest.raises(P3BenchError, match="prediction='median' is not one of"):
        ModelVectorEnv(model, "hopper", starts, prediction="median")


def test_member_per_episode_follows_one_member_for_a_whole_rollout_and_step_mixes_them():
    """With each member's mean (no noise) a step is exactly one member's prediction, so the member behind it
    is known: under ``member_per="episode"`` (TS-infinity) every lane keeps one member for its whole
    rollout, and the lanes use more than one; under ``"step"`` (appendix A.5) a lane changes member."""
    config = EnsembleConfig(members=3, elites=3, hidden_sizes=(16, 16))
    model = ProbabilisticEnsemble(17, 6, config, generator=torch.Generator().manual_seed(0))
    starts = np.random.default_rng(0).normal(0.0, 0.1, (8, 17)).astype(np.float32)
    action = torch.full((1, 6), 0.2)

    def members_behind(member_per: str, lanes: int = 6, steps: int = 8) -> list[list[int]]:
        env = ModelVectorEnv(
            model, "halfcheetah", starts, num_envs=lanes, horizon=50, prediction="mean", member_per=member_per
        )
        observations, _ = env.reset(seed=3)
        used: list[list[int]] = [[] for _ in range(lanes)]
        for _ in range(steps):
            following, *_ = env.step(np.full((lanes, 6), 0.2, np.float32))
            for lane in range(lanes):
                state = torch.as_tensor(observations[lane : lane + 1])
                matches = [
                    member
                    for member in range(3)
                    if np.allclose(
                        model.step(
                            state, action, torch.tensor([member]), torch.zeros(1, 18)
                        ).next_observations[0],
                        following[lane],
                        rtol=1e-5,
                        atol=1e-6,
                    )
                ]
                assert len(matches) == 1
                used[lane].append(matches[0])
            observations = following
        return used

    episode = members_behind("episode")
    assert all(len(set(lane)) == 1 for lane in episode) and len({lane[0] for lane in episode}) > 1
    assert any(len(set(lane)) > 1 for lane in members_behind("step"))
    with pytest.raises(P3BenchError, match="member_per='trajectory' is not one of step, episode"):
        ModelVectorEnv(model, "halfcheetah", starts, member_per="trajectory")


def test_vector_reward_is_eq4_and_info_has_the_raw_parts():
    env = ModelVectorEnv(_model(), "hopper", _starts(), num_envs=5, horizon=10, kappa=1.5)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros((5, 3), np.float32))
    assert reward.shape == (5, 2) and reward.dtype == np.float32
    np.testing.assert_allclose(reward[:, 0], info["reward"], rtol=1e-6)
    np.testing.assert_allclose(reward[:, 1], np.exp(-info["uncertainty"] / 1.5), rtol=1e-5)
    assert np.all((reward[:, 1] > 0) & (reward[:, 1] <= 1))


def test_horizon_truncates_and_termination_terminates():
    env = ModelVectorEnv(_model(), "halfcheetah", np.zeros((4, 11), np.float32), num_envs=3, horizon=5)
    env.reset(seed=0)
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(np.zeros((3, 3), np.float32))
        assert not terminated.any()
    assert truncated.all() and info["_final_obs"].all()
    fallen = np.zeros((4, 11), np.float32)  # z = 0: hopper is unhealthy from the first step
    hopper = ModelVectorEnv(_model(), "hopper", fallen, num_envs=3, horizon=5)
    hopper.reset(seed=0)
    _, _, terminated, truncated, _ = hopper.step(np.zeros((3, 3), np.float32))
    assert terminated.all() and not truncated.any()


@pytest.mark.parametrize("clip_observations", [True, False])
def test_predicted_velocities_are_clipped_as_the_environment_clips_them(clip_observations):
    """Hopper-v5 clips qvel (obs[5:]) to [-10, 10]; a model that predicts +100 on every velocity gives 10 with the
    clip (a healthy hopper: it goes on) and 100.x without it (Hopper-v5's |state| < 100 check: terminated)."""
    model = _model()
    with torch.no_grad():
        model.weights[-1].zero_()
        model.biases[-1].zero_()
        model.biases[-1][:, 0, 5:11] = 100.0  # ds of every velocity: +100; positions and reward: 0
    env = ModelVectorEnv(
        model,
        "hopper",
        _starts(),
        num_envs=3,
        horizon=10,
        prediction="ensemble-mean",
        clip_observations=clip_observations,
        autoreset_mode=AutoresetMode.NEXT_STEP,
    )
    start, _ = env.reset(seed=0)
    observation, _, terminated, _, _ = env.step(np.zeros((3, 3), np.float32))
    np.testing.assert_allclose(observation[:, :5], start[:, :5], atol=1e-6)  # positions are never clipped
    if clip_observations:
        np.testing.assert_allclose(observation[:, 5:], 10.0)
        assert not terminated.any()
    else:
        assert (observation[:, 5:] > 99.9).all() and terminated.all()


def test_actions_outside_the_action_space_are_clipped():
    first, second = (ModelVectorEnv(_model(), "hopper", _starts(), num_envs=2, horizon=10) for _ in range(2))
    first.reset(seed=3)
    second.reset(seed=3)
    out_of_bounds = np.array([[5.0, -7.0, 0.5], [1.5, 0.0, -2.0]], np.float32)
    a = first.step(out_of_bounds)
    b = second.step(np.clip(out_of_bounds, -1, 1))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_nan_predictions_terminate_and_are_counted_never_passed_on():
    model = _model()
    with torch.no_grad():
        model.weights[-1][:, 0, 0] = float("nan")  # poison the first output unit of every member
    env = ModelVectorEnv(model, "halfcheetah", _starts(), num_envs=4, horizon=10)
    env.reset(seed=0)
    observation, reward, terminated, _, info = env.step(np.zeros((4, 3), np.float32))
    assert info["invalid"] == 4 and terminated.all()
    assert np.isfinite(observation).all() and np.isfinite(reward).all()
    assert all(np.isfinite(final).all() for final in info["final_obs"])


def test_morel_halting_is_exact_and_penalized():
    probe = ModelVectorEnv(_model(), "halfcheetah", _starts(), num_envs=6, horizon=10)
    probe.reset(seed=2)
    _, _, _, _, info = probe.step(np.zeros((6, 3), np.float32))
    threshold = float(np.median(info["disagreement"]))
    env = ModelVectorEnv(
        _model(), "halfcheetah", _starts(), num_envs=6, horizon=10, halting=HaltingRule(threshold, 100.0)
    )
    env.reset(seed=2)
    _, reward, terminated, _, halted_info = env.step(np.zeros((6, 3), np.float32))
    np.testing.assert_allclose(halted_info["disagreement"], info["disagreement"], rtol=1e-6)
    expected = info["disagreement"] > threshold
    np.testing.assert_array_equal(terminated, expected)
    np.testing.assert_array_equal(halted_info["halted"], expected)
    np.testing.assert_allclose(reward[expected, 0], -100.0)
    np.testing.assert_allclose(reward[~expected, 0], info["reward"][~expected], rtol=1e-6)


def test_weighted_sum_gives_mopos_penalized_reward():
    env = WeightedSumReward(
        ModelVectorEnv(_model(), "hopper", _starts(), num_envs=4, horizon=10), uncertainty_penalty=0.5
    )
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros((4, 3), np.float32))
    np.testing.assert_allclose(reward, info["reward"] - 0.5 * info["uncertainty"], rtol=1e-5)
    single = SingleWeightedSumReward(
        ModelEnv(_model(), "hopper", _starts(), horizon=10), uncertainty_penalty=0.5
    )
    single.reset(seed=0)
    _, scalar, _, _, single_info = single.step(np.zeros(3, np.float32))
    assert scalar == pytest.approx(single_info["reward"] - 0.5 * single_info["uncertainty"], rel=1e-5)


def test_unmodified_sb3_sac_trains_inside_the_model_environment():
    from stable_baselines3 import SAC

    vector = WeightedSumReward(
        ModelVectorEnv(_model(), "hopper", _starts(), num_envs=4, horizon=50), uncertainty_penalty=1.0
    )
    adapter = SB3VecEnvAdapter(vector)
    agent = SAC(
        "MlpPolicy", adapter, learning_starts=50, batch_size=32, policy_kwargs={"net_arch": [32, 32]}, seed=0
    )
    agent.learn(300)
    assert agent.num_timesteps >= 300 and agent.replay_buffer.size() > 0
    actions, _ = agent.predict(adapter.reset(), deterministic=True)
    assert actions.shape == (4, 3)


def test_gymnasium_make_trains_and_caches_the_shared_model(capfd: pytest.CaptureFixture):
    env = gymnasium.make("p3bench/Model-v0", horizon=20, **TINY_DATASET)
    # the long work is announced before it starts (the README's call builds 1M transitions)
    announced = capfd.readouterr().err
    assert "dataset 'hopper-random' is not in the cache: building it now (2,000 transitions" in announced
    assert "no cached 'quick' dynamics model for 'hopper-random'" in announced
    assert announced.index("building it now") < announced.index("no cached 'quick'")
    observation, _ = env.reset(seed=0)
    assert observation.shape == (11,)
    _, reward, *_ = env.step(env.action_space.sample())
    assert reward.shape == (2,)
    # the cached dataset and model are loaded without a word
    gymnasium.make("p3bench/Model-v0", **TINY_DATASET)
    assert "p3bench:" not in capfd.readouterr().err
    vector = gymnasium.make_vec(
        "p3bench/Model-v0", 8, vectorization_mode="vector_entry_point", **TINY_DATASET
    )
    assert vector.reset(seed=0)[0].shape == (8, 11)
    # one cached model per (dataset, preset, seed): the vector env loaded the one the single env trained
    from p3bench.dynamics.training import list_models

    assert len(list_models()) == 1


def test_registered_env_takes_render_mode_and_skips_the_float_reward_check():
    env = gymnasium.make("p3bench/Model-v0", render_mode="rgb_array", width=32, height=24, **TINY_DATASET)
    assert env.spec.disable_env_checker and env.unwrapped.reward_space.shape == (2,)  # as mo_gymnasium.make
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker warned "reward ... must be a float" on the first step
        env.reset(seed=0)
        _, reward, *_ = env.step(env.action_space.sample())
    assert reward.shape == (2,)
    assert env.render().shape == (24, 32, 3)
    vector = gymnasium.make_vec(
        "p3bench/Model-v0",
        3,
        vectorization_mode="vector_entry_point",
        autoreset_mode="NextStep",
        **TINY_DATASET,
    )
    assert vector.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    with pytest.raises(ValueError, match="render_mode='human' is not supported"):
        ModelEnv(_model(), "hopper", _starts(), render_mode="human")


def test_rgb_array_draws_the_model_state_in_mujoco():
    env = ModelEnv(_model(), "hopper", _starts(), horizon=50, render_mode="rgb_array", width=64, height=48)
    observation, _ = env.reset(seed=0)
    first = env.render()
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8
    # the MuJoCo state written from the model's observation gives back that observation
    np.testing.assert_allclose(env.set_mujoco_state(observation)._get_obs(), observation, atol=1e-6)
    tilted = observation.copy()
    tilted[1] = 0.6  # torso angle (rad)
    env.set_mujoco_state(tilted)
    assert (env.unwrapped._mujoco.render() != first).any()
    assert env.metadata["render_fps"] == 125  # Hopper-v5's
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert ModelEnv(_model(), "hopper", _starts()).render() is None  # as Gymnasium's MuJoCo envs do


def _policy(observations: np.ndarray) -> np.ndarray:
    """A deterministic policy of the observation, so both autoreset modes take the same actions."""
    return np.tanh(3.0 * observations[:, 2:5]).astype(np.float32)


def _true_episodes(steps: int) -> list[list[tuple[int, np.ndarray]]]:
    """Per lane, the ``(length, vector return)`` of each episode, accumulated by hand in SAME_STEP mode."""
    env = ModelVectorEnv(_model(), "hopper", _starts(), num_envs=4, horizon=3)
    observations, _ = env.reset(seed=5)
    lengths, returns = np.zeros(4, int), np.zeros((4, 2))
    episodes: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(4)]
    for _ in range(steps):
        observations, reward, terminated, truncated, _ = env.step(_policy(observations))
        lengths += 1
        returns += reward
        for lane in np.flatnonzero(terminated | truncated):
            episodes[lane].append((int(lengths[lane]), returns[lane].copy()))
            lengths[lane], returns[lane] = 0, 0.0
    return episodes


def _recorded_episodes(env: gymnasium.vector.VectorEnv, steps: int) -> list[list[tuple[int, np.ndarray]]]:
    """Per lane, the ``(length, return)`` that an episode-statistics wrapper reports in ``info["episode"]``."""
    observations, _ = env.reset(seed=5)
    episodes: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(env.num_envs)]
    for _ in range(steps):
        observations, *_, info = env.step(_policy(observations))
        for lane in np.flatnonzero(info.get("_episode", [])):
            episodes[lane].append((int(info["episode"]["l"][lane]), np.asarray(info["episode"]["r"][lane])))
    return episodes


def _assert_same_episodes(recorded, truth, weights=None) -> None:
    for lane_recorded, lane_truth in zip(recorded, truth, strict=True):
        assert len(lane_recorded) >= len(lane_truth)
        for (length, episode_return), (true_length, true_return) in zip(
            lane_recorded, lane_truth, strict=False
        ):
            assert length == true_length
            expected = true_return if weights is None else true_return @ weights
            np.testing.assert_allclose(episode_return, expected, rtol=1e-4, atol=1e-5)


def test_both_autoreset_modes_give_true_episode_statistics_in_gymnasium_and_mo_gymnasium():
    truth = _true_episodes(30)
    lengths = {length for lane in truth for length, _ in lane}
    assert len(lengths) > 1 and 3 in lengths  # terminated episodes of several lengths and truncated ones
    # NEXT_STEP spends one step per episode on the reset: 60 steps cover the 30 of the truth
    next_step = ModelVectorEnv(
        _model(), "hopper", _starts(), num_envs=4, horizon=3, autoreset_mode=AutoresetMode.NEXT_STEP
    )
    assert next_step.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    _assert_same_episodes(_recorded_episodes(MORecordEpisodeStatistics(next_step), 60), truth)
    weights = np.array([1.0, 0.5])
    for mode in ("SameStep", "NextStep"):
        scalar = WeightedSumReward(
            ModelVectorEnv(_model(), "hopper", _starts(), num_envs=4, horizon=3, autoreset_mode=mode), weights
        )
        _assert_same_episodes(_recorded_episodes(RecordEpisodeStatistics(scalar), 60), truth, weights)


def test_next_step_returns_the_last_observation_then_resets_with_zero_reward():
    same = ModelVectorEnv(_model(), "hopper", _starts(), num_envs=3, horizon=1)  # every episode is one step
    nxt = ModelVectorEnv(_model(), "hopper", _starts(), num_envs=3, horizon=1, autoreset_mode="NextStep")
    same.reset(seed=1)
    nxt.reset(seed=1)
    still = np.zeros((3, 3), np.float32)
    new_starts, _, _, _, same_info = same.step(still)
    last, _, terminated, truncated, info = nxt.step(still)
    assert (terminated | truncated).all() and "final_obs" not in info
    np.testing.assert_allclose(last, np.stack(list(same_info["final_obs"])), rtol=1e-5, atol=1e-6)
    # the reset step ignores the actions and gives the start state SAME_STEP drew, with a zero reward
    first, reward, terminated, truncated, info = nxt.step(np.full((3, 3), 9.0, np.float32))
    assert not (terminated | truncated).any() and (reward == 0).all() and (info["uncertainty"] == 0).all()
    np.testing.assert_array_equal(first, new_starts)


def test_unsupported_autoreset_mode_and_sb3_adapter_on_next_step_are_refused():
    with pytest.raises(ValueError, match="autoreset_mode='Disabled' is not supported"):
        ModelVectorEnv(_model(), "hopper", _starts(), autoreset_mode="Disabled")
    next_step = ModelVectorEnv(
        _model(), "hopper", _starts(), num_envs=2, autoreset_mode=AutoresetMode.NEXT_STEP
    )
    with pytest.raises(ValueError, match="needs autoreset_mode=AutoresetMode.SAME_STEP"):
        SB3VecEnvAdapter(WeightedSumReward(next_step))


def test_sb3_make_vec_env_trains_ppo_on_the_registered_scalar_model_env():
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    kwargs = {**TINY_DATASET, "horizon": 20, "uncertainty_penalty": 1.0}
    vector = make_vec_env("p3bench/ModelScalar-v0", n_envs=8, env_kwargs=kwargs, seed=0)
    agent = PPO(
        "MlpPolicy", vector, n_steps=32, batch_size=64, n_epochs=2, policy_kwargs={"net_arch": [16]}, seed=0
    )
    agent.learn(512)
    assert agent.num_timesteps >= 512
    assert agent.ep_info_buffer and all(1 <= episode["l"] <= 20 for episode in agent.ep_info_buffer)
    # the scalar reward SB3 sees is MOPO's r_hat - lambda * u
    vector.reset()
    _, rewards, _, infos = vector.step(np.zeros((8, 3), np.float32))
    expected = [info["reward"] - 1.0 * info["uncertainty"] for info in infos]
    np.testing.assert_allclose(rewards, expected, rtol=1e-5)


def test_scalarizing_wrappers_as_sb3_wrapper_class_fail_in_one_clear_line():
    from stable_baselines3.common.env_util import make_vec_env

    def single() -> ModelEnv:
        return ModelEnv(_model(), "hopper", _starts(), horizon=10)

    with pytest.raises(TypeError, match="for SB3's make_vec_env the id 'p3bench/ModelScalar-v0'"):
        make_vec_env(single, n_envs=2, wrapper_class=WeightedSumReward)
    with pytest.raises(TypeError, match="must sit inside SB3's Monitor"):
        make_vec_env(single, n_envs=2, wrapper_class=SingleWeightedSumReward)

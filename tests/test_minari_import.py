"""A local Minari dataset (written by Minari itself) imports with its N + 1 observations handled."""

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from p3bench.cli import main
from p3bench.data.registry import load_dataset

minari = pytest.importorskip("minari")


def _write_minari_dataset(dataset_id: str, episodes: int) -> list[dict]:
    from minari.data_collector import EpisodeBuffer

    env = gym.make("Hopper-v5")
    buffers, recorded = [], []
    for index in range(episodes):
        observation, _ = env.reset(seed=index)
        observations, actions, rewards, terminations, truncations = [observation], [], [], [], []
        for _ in range(25):
            action = env.action_space.sample()
            observation, reward, terminated, truncated, _ = env.step(action)
            observations.append(observation)
            actions.append(action)
            rewards.append(reward)
            terminations.append(terminated)
            truncations.append(truncated)
            if terminated or truncated:
                break
        recorded.append(
            {
                "observations": np.array(observations),
                "rewards": np.array(rewards),
                "terminated": terminations[-1],
            }
        )
        buffers.append(
            EpisodeBuffer(
                id=index,
                observations=np.array(observations),
                actions=np.array(actions),
                rewards=np.array(rewards),
                terminations=np.array(terminations),
                truncations=np.array(truncations),
                infos={},
            )
        )
    minari.create_dataset_from_buffers(dataset_id, buffers, env="Hopper-v5", algorithm_name="random")
    return recorded


@pytest.mark.filterwarnings("ignore")
def test_local_minari_dataset_imports(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    recorded = _write_minari_dataset("p3test/hopper/medium-v0", episodes=4)
    assert main(["data", "import", "--minari", "p3test/hopper/medium-v0"]) == 0
    assert "hopper-medium@minari" in capsys.readouterr().out
    dataset = load_dataset("hopper-medium@minari")
    lengths = [len(episode["rewards"]) for episode in recorded]
    assert len(dataset) == sum(lengths) and dataset.num_episodes == len(recorded)
    np.testing.assert_array_equal(dataset.episode_lengths(), lengths)
    starts = dataset.episode_starts
    for episode, start in zip(recorded, starts, strict=True):
        steps = len(episode["rewards"])
        # N + 1 observations become N (s, s') pairs: s' of step t is s of step t + 1
        np.testing.assert_allclose(
            dataset.observations[start : start + steps], episode["observations"][:-1], rtol=1e-6
        )
        np.testing.assert_allclose(
            dataset.next_observations[start : start + steps], episode["observations"][1:], rtol=1e-6
        )
        np.testing.assert_allclose(dataset.rewards[start : start + steps], episode["rewards"], rtol=1e-6)
        end = start + steps - 1
        # every episode ends flagged: terminated, or a time-out where the recording stopped
        assert dataset.terminals[end] == episode["terminated"]
        assert dataset.terminals[end] or dataset.timeouts[end]
    assert dataset.metadata["source"] == "minari"


def test_missing_minari_dataset_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty"))
    assert main(["data", "import", "--minari", "mujoco/hopper/medium-v0"]) == 1
    error = capsys.readouterr().err
    assert (
        "Cannot open local Minari dataset 'mujoco/hopper/medium-v0'" in error
        and "MINARI_DATASETS_PATH" in error
    )

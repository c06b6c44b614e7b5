"""Behaviour policies: exported actors act as SB3's, training checkpoints and resumes, and the datasets that
need a behaviour policy build from its series."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from p3bench.cli import main
from p3bench.common.files import read_json, write_json
from p3bench.data import behavior
from p3bench.data.behavior import (
    BEHAVIOR_PRESETS,
    LevelChoiceConfig,
    choose_levels,
    replay_checkpoints,
    select_levels,
    ship_behavior,
    train_behavior,
)
from p3bench.data.build import plan_build
from p3bench.data.policies import export_sb3_policy, file_sha256, load_policy, save_policy
from p3bench.data.registry import list_datasets, load_dataset
from p3bench.errors import P3BenchError
from p3bench.tasks import get_task, normalized_score


def test_exported_sac_actor_acts_like_sb3(tmp_path: Path):
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "Hopper-v5", policy_kwargs={"net_arch": [16, 16]}, seed=0, device="cpu")
    observations = np.random.default_rng(0).standard_normal((32, 11)).astype(np.float32)
    policy = export_sb3_policy(model)
    expected, _ = model.predict(observations, deterministic=True)
    np.testing.assert_allclose(policy.act(observations), expected, atol=1e-6)
    save_policy(policy, tmp_path / "policy.pt", {"step": 0})
    loaded, provenance = load_policy(tmp_path / "policy.pt")
    np.testing.assert_allclose(loaded.act(observations), expected, atol=1e-6)
    assert provenance == {"step": 0}
    # stochastic actions: tanh(mu + sigma * eps), the same eps gives the same action
    noise = np.random.default_rng(1).standard_normal((32, 3))
    mean, log_std = model.actor.get_action_dist_params(torch.as_tensor(observations))[:2]
    sampled = torch.tanh(mean + log_std.exp() * torch.as_tensor(noise, dtype=torch.float32)).detach().numpy()
    np.testing.assert_allclose(loaded.act(observations, noise), sampled, atol=1e-5)


def test_exported_ppo_actor_includes_the_observation_normalizer():
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    environment = VecNormalize(make_vec_env("Hopper-v5", n_envs=2, seed=0))
    model = PPO("MlpPolicy", environment, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(128)  # moves the normalizer's statistics away from (0, 1)
    observations = np.random.default_rng(0).standard_normal((16, 11)).astype(np.float32)
    expected, _ = model.predict(environment.normalize_obs(observations), deterministic=True)
    policy = export_sb3_policy(model, environment)
    np.testing.assert_allclose(policy.act(observations), np.clip(expected, -1, 1), atol=1e-5)


def test_level_selection_rules():
    hopper = get_task("hopper")
    # a third of the way from REF_MIN to the expert's return (2500): a third of the expert's normalized score
    third = hopper.ref_min_score + (2500 - hopper.ref_min_score) / 3
    checkpoints = [
        {"step": s, "stochastic_return": r}
        for s, r in [(0, 10), (10, third - 50), (20, third + 20), (30, 2500), (40, 2400), (50, third)]
    ]
    levels = select_levels("hopper", checkpoints)
    # step 50 matches the target exactly but comes after the expert: medium is on the way to the expert
    assert levels["expert"]["step"] == 30 and levels["medium"]["step"] == 20
    assert "(expert - REF_MIN) / 3" in levels["medium"]["rule"]
    normalized = [normalized_score("hopper", r) for r in (third, 2500)]
    assert normalized[0] == pytest.approx(normalized[1] / 3)
    manifest = {"checkpoints": checkpoints, "levels": levels}
    # medium-replay: checkpoints before medium, each covering the steps until the next one
    assert [(entry["step"], covered) for entry, covered in replay_checkpoints(manifest)] == [
        (0, 10),
        (10, 10),
    ]


def _fake_rescorer(true_returns: dict[int, float], calls: list[int]):
    """A stand-in for a 50-episode evaluation: the checkpoint's 'true' return, and a log of who was scored."""

    def rescore(entry: dict) -> dict:
        calls.append(entry["step"])
        value = true_returns.get(entry["step"], entry["stochastic_return"])
        return {
            "episodes": 50,
            "seed": 1_000_000 + entry["step"],
            "stochastic_return": value,
            "stochastic_score": normalized_score("hopper", value),
            "seconds": 0.5,
        }

    return rescore


def test_choice_on_rescored_returns_undoes_a_lucky_expert_and_records_both_scores():
    # step 40 was lucky at its 10-episode evaluation (3300); over 50 fresh episodes it is 2600, below step 30
    training = {0: 10.0, 10: 700.0, 20: 1000.0, 30: 3000.0, 40: 3300.0, 50: 900.0}
    true = {30: 2950.0, 40: 2600.0, 20: 1200.0, 10: 960.0}
    checkpoints = [{"step": s, "stochastic_return": r} for s, r in training.items()]
    calls: list[int] = []
    config = LevelChoiceConfig(candidates=2, episodes=50)
    levels = choose_levels("hopper", checkpoints, _fake_rescorer(true, calls), config, choosing_episodes=10)
    assert levels["expert"]["step"] == 30, "the re-scored best, not the best 10-episode evaluation"
    hopper = get_task("hopper")
    target = hopper.ref_min_score + (2950.0 - hopper.ref_min_score) / 3  # ~970: 10 (960) beats 20 (1200)
    assert levels["medium"]["step"] == 10 and f"{target:.1f}" in levels["medium"]["rule"]
    expert = levels["expert"]
    assert expert["choosing_score"] == pytest.approx(normalized_score("hopper", 3000.0))
    assert expert["rescored_score"] == pytest.approx(normalized_score("hopper", 2950.0))
    assert expert["choosing_episodes"] == 10 and expert["rescored_episodes"] == 50
    assert [c["step"] for c in expert["candidates"]] == [40, 30]
    # medium's candidates are the two up to the expert nearest the target by training return: 20 and 10
    assert sorted(c["step"] for c in levels["medium"]["candidates"]) == [10, 20]
    assert sorted(calls) == [10, 20, 30, 40], "each candidate is re-scored once"
    # the re-scores are cached in the entries: choosing again evaluates nothing
    choose_levels("hopper", checkpoints, _fake_rescorer(true, calls), config)
    assert len(calls) == 4
    # only the available checkpoints (the shipped ones) are candidates
    levels = choose_levels(
        "hopper", checkpoints, _fake_rescorer(true, calls), config, available=lambda e: e["step"] != 30
    )
    assert levels["expert"]["step"] == 40 and "the checkpoints kept" in levels["expert"]["rule"]
    with pytest.raises(P3BenchError, match="at least 1 candidate"):
        choose_levels("hopper", checkpoints, _fake_rescorer(true, calls), LevelChoiceConfig(candidates=0))


def test_rescoring_a_shipped_checkpoint_is_a_fresh_50_episode_evaluation():
    directory, manifest = behavior.load_manifest("hopper")
    entry = min(manifest["checkpoints"], key=lambda e: e["step"])  # the untrained policy: short episodes
    record = behavior.rescore_checkpoint("hopper", directory, entry, LevelChoiceConfig())
    assert record["episodes"] == 50 and record["seed"] == 1_000_000 + entry["step"]
    assert record["stochastic_score"] == pytest.approx(
        normalized_score("hopper", record["stochastic_return"])
    )
    assert record["seconds"] > 0 and record["stochastic_return_std"] > 0
    again = behavior.rescore_checkpoint("hopper", directory, entry, LevelChoiceConfig())
    assert again["stochastic_return"] == record["stochastic_return"], "re-scoring is deterministic"


def test_shipped_manifests_record_the_rescored_choice():
    for env in ("halfcheetah", "hopper", "walker2d"):
        _, manifest = behavior.load_manifest(env)
        for level in ("medium", "expert"):
            entry = manifest["levels"][level]
            assert entry["rescored_episodes"] >= 50 and np.isfinite(entry["rescored_score"])
            assert entry["step"] in [c["step"] for c in entry["candidates"]]
            chosen = behavior.checkpoint_entry(manifest, entry["step"])
            assert chosen["rescore"]["stochastic_score"] == entry["rescored_score"]


def test_training_checkpoints_resumes_and_feeds_every_dataset_type(
    monkeypatch: pytest.MonkeyPatch, p3bench_home: Path, no_shipped_policies: Path
):
    config = BEHAVIOR_PRESETS["quick"]
    original = behavior.export_sb3_policy
    exports = {"count": 0}

    def interrupt_after_two_checkpoints(*args, **kwargs):
        exports["count"] += 1
        if exports["count"] == 3:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(behavior, "export_sb3_policy", interrupt_after_two_checkpoints)
    with pytest.raises(KeyboardInterrupt):
        train_behavior("hopper", config, seed=0)
    directory = p3bench_home / "behavior" / "hopper"
    assert [entry["step"] for entry in read_json(directory / "manifest.json")["checkpoints"]] == [0, 1024]
    monkeypatch.setattr(behavior, "export_sb3_policy", original)
    manifest = train_behavior("hopper", config, seed=0)
    steps = [entry["step"] for entry in manifest["checkpoints"]]
    assert steps == [0, 1024, 2048, 3072, 4096], "a resumed run continues from its last checkpoint"
    assert all((directory / entry["file"]).exists() for entry in manifest["checkpoints"])
    assert set(manifest["levels"]) == {"medium", "expert"}
    # the end of training chooses on fresh 50-episode evaluations and records them
    assert manifest["levels"]["expert"]["rescored_episodes"] == 50
    assert manifest["level_choice"]["rescore_seconds"] > 0
    with pytest.raises(P3BenchError, match="another config or seed"):
        train_behavior("hopper", dataclasses.replace(config, learning_rate=1e-3), seed=0)

    states = {row.name: row.state for row in list_datasets()}
    assert (
        states["hopper-medium"] == "can be built" and states["walker2d-medium"] == "needs a behaviour policy"
    )
    medium_step = manifest["levels"]["medium"]["step"]
    if medium_step == 0:  # a 4k-step run may pick its first checkpoint; force a later medium for the test
        manifest["levels"]["medium"] = {"step": 2048, "rule": "test"}
        from p3bench.common.files import write_json

        write_json(directory / "manifest.json", manifest)
        medium_step = 2048
    for name in ("hopper-medium", "hopper-expert", "hopper-medium-replay", "hopper-medium-expert"):
        assert main(["data", "build", name, "--size", "320", "--workers", "1"]) == 0
        dataset = load_dataset(name, size=320)
        assert len(dataset) == 320 and np.all(np.abs(dataset.actions) <= 1)
        assert "checkpoint step" in dataset.metadata["behavior_policy"]
    replay = plan_build("hopper-medium-replay")
    assert replay.size == medium_step, "medium-replay's default size is the training steps up to medium"
    assert [entry["step"] for entry, _ in replay.parts] == [s for s in steps if s < medium_step]
    mixed = plan_build("hopper-medium-expert", size=320)
    assert [count for _, count in mixed.parts] == [160, 160]
    # D4RL's recipe: medium-expert is the medium and the expert datasets (half size each), concatenated
    halves = [load_dataset(f"hopper-{level}", size=160) for level in ("medium", "expert")]
    medium_expert = load_dataset("hopper-medium-expert", size=320)
    for field in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(
            getattr(medium_expert, field), np.concatenate([getattr(half, field) for half in halves])
        )
    assert medium_expert.num_episodes == sum(half.num_episodes for half in halves)
    # a different policy series is a different cache entry
    assert plan_build("hopper-medium", size=320).policy_key in plan_build("hopper-medium", size=320).path.name


def test_ship_copies_what_a_build_needs_and_removes_what_a_reship_no_longer_needs(
    tmp_path: Path, no_shipped_policies: Path
):
    source = tmp_path / "training"
    (source / "checkpoints").mkdir(parents=True)

    def write_manifest(returns: dict[int, float]) -> None:
        checkpoints = []
        for step, stochastic_return in returns.items():
            file = source / "checkpoints" / f"step_{step:09d}.pt"
            file.write_bytes(f"policy at {step}".encode())
            checkpoints.append(
                {
                    "step": step,
                    "file": f"checkpoints/{file.name}",
                    "sha256": file_sha256(file),
                    "stochastic_return": stochastic_return,
                }
            )
        write_json(source / "manifest.json", {"checkpoints": checkpoints})

    # hopper: REF_MIN -20.3, so expert 3000 at step 20 puts medium (target ~987) at step 10
    write_manifest({0: -20.0, 10: 1000.0, 20: 3000.0, 30: 100.0})
    rescore = _fake_rescorer({}, [])
    destination = ship_behavior("hopper", source, rescore=rescore)
    assert sorted(path.name for path in (destination / "checkpoints").iterdir()) == [
        "step_000000000.pt",
        "step_000000010.pt",
        "step_000000020.pt",
    ]
    # longer training: a better expert at step 40 (medium stays at 10), so step 20 is no longer needed
    write_manifest({0: -20.0, 10: 1000.0, 20: 3000.0, 30: 100.0, 40: 3200.0})
    ship_behavior("hopper", source, rescore=rescore)
    shipped = read_json(destination / "manifest.json")
    assert shipped["levels"]["expert"]["step"] == 40 and shipped["levels"]["medium"]["step"] == 10
    assert sorted(path.name for path in (destination / "checkpoints").iterdir()) == [
        "step_000000000.pt",
        "step_000000010.pt",
        "step_000000040.pt",
    ]
    assert [entry["shipped"] for entry in shipped["checkpoints"]] == [True, True, False, False, True]


def test_info_into_a_pipe_closed_early_exits_quietly(p3bench_home: Path):
    command = "import sys; from p3bench.cli import main; sys.exit(main(['behavior', 'info', 'hopper']))"
    process = subprocess.Popen(
        [sys.executable, "-c", command], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    process.stdout.close()  # the reader goes away before the first line, as `| head -0` would
    _, stderr = process.communicate(timeout=120)
    assert b"Traceback" not in stderr and b"BrokenPipeError" not in stderr, stderr.decode()
    assert process.returncode == 141

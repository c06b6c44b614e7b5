"""Local dataset builds: deterministic, keyed by their inputs, physically consistent, and never half-written."""

import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from p3bench.cli import main
from p3bench.common.provenance import cpu_name
from p3bench.data.build import GENERATOR_VERSION, REFERENCE_MUJOCO, build_dataset, plan_build
from p3bench.data.registry import list_datasets, load_dataset
from p3bench.errors import P3BenchError


def test_random_build_is_deterministic_and_keyed(p3bench_home: Path):
    path = build_dataset("hopper-random", size=400, seed=3, workers=1)
    first = load_dataset("hopper-random", size=400, seed=3)
    rebuilt = build_dataset("hopper-random", size=400, seed=3, workers=1, force=True)
    assert (
        rebuilt == path
        and load_dataset("hopper-random", size=400, seed=3).content_hash() == first.content_hash()
    )
    other_seed = build_dataset("hopper-random", size=400, seed=4, workers=1)
    assert other_seed != path
    assert load_dataset("hopper-random", size=400, seed=4).content_hash() != first.content_hash()
    # the default dataset (1M, seed 0) is a different cache entry: a small build never passes for it
    assert plan_build("hopper-random").path != path and not plan_build("hopper-random").path.exists()
    for key in ("n400", "s3", f"g{GENERATOR_VERSION}", "uniform"):
        assert key in path.name


def test_a_build_reproduces_its_known_hash_under_the_pinned_mujoco(p3bench_home: Path, capsys):
    """Known answer: this build's SHA-256 under mujoco 4.0.1 (the pinned release; measured in session 23 on an
    AMD EPYC, where 4.0.1 also rebuilt the README table's 1M halfcheetah-random bit for bit, first built on a
    Xeon). mujoco 4.1.0 gives 437a02ae540ed315... for this build and changed halfcheetah-random's published 1M hash, so
    a MuJoCo that is not the pinned one fails here rather than silently changing every dataset and score."""
    import mujoco

    assert mujoco.__version__ == REFERENCE_MUJOCO, "pyproject.toml pins mujoco; install it as the README says"
    build_dataset("halfcheetah-random", size=2000, seed=1, workers=1)
    digest = load_dataset("halfcheetah-random", size=2000, seed=1).content_hash()
    assert digest.startswith("267dd3ac1c548cb9"), digest
    # the file says what made its bits: the MuJoCo release and the CPU
    assert main(["data", "info", "halfcheetah-random", "--size", "2000", "--seed", "1"]) == 0
    built_with = [line for line in capsys.readouterr().out.splitlines() if line.startswith("built with:")]
    assert built_with == [f"built with:         mujoco {REFERENCE_MUJOCO}, {cpu_name()}"]


def test_a_policy_build_has_the_same_bits_on_every_cpu(p3bench_home: Path, monkeypatch):
    """Known answer for a behaviour-policy build (generator 3): this hash was measured with MKL's reproducible
    kernels on an AMD EPYC (AVX2, session 23) and an Intel Xeon (AVX-512 and AMX, session 24); without them the
    same build hashed 705f1a93ee97a7fd and 9faf7c1e05cffa2e on those two. ``workers=1`` still collects in a spawned
    worker, started in that mode, and this process's own MKL setting does not leak into it or stay changed."""
    monkeypatch.delenv("MKL_CBWR", raising=False)
    build_dataset("hopper-medium-replay", size=5000, seed=1, workers=1)
    digest = load_dataset("hopper-medium-replay", size=5000, seed=1).content_hash()
    assert digest.startswith("b60a86a0277bad9a"), digest
    assert "MKL_CBWR" not in os.environ


@pytest.mark.parametrize("version", [REFERENCE_MUJOCO, "9.9.9"])
def test_a_build_under_another_mujoco_says_it_will_not_reproduce_the_hashes(
    p3bench_home: Path, monkeypatch, capsys, version
):
    import mujoco

    monkeypatch.setattr(mujoco, "__version__", version)
    build_dataset("hopper-random", size=200, seed=5, workers=1)
    lines = [line for line in capsys.readouterr().err.splitlines() if "mujoco" in line]
    if version == REFERENCE_MUJOCO:
        assert lines == []
    else:
        assert len(lines) == 1 and "mujoco 9.9.9 is installed" in lines[0]
        assert f"pip install mujoco=={REFERENCE_MUJOCO}" in lines[0]


def test_build_content_is_a_consistent_d4rl_dataset():
    path = build_dataset("hopper-random", size=3000, seed=0, workers=1)
    with h5py.File(path, "r") as handle:
        assert set(handle) == {
            "observations",
            "actions",
            "rewards",
            "next_observations",
            "terminals",
            "timeouts",
        }
        assert handle["observations"].shape == (3000, 11) and handle["actions"].shape == (3000, 3)
        assert handle.attrs["env_id"] == "Hopper-v5" and handle.attrs["dataset_type"] == "random"
        assert handle.attrs["behavior_policy"].startswith("uniform random")
    dataset = load_dataset("hopper-random", size=3000)
    assert np.all(np.abs(dataset.actions) <= 1.0)
    # within an episode, s' of step t is s of step t + 1
    inside = np.setdiff1d(np.arange(len(dataset) - 1), dataset.episode_ends)
    np.testing.assert_array_equal(dataset.next_observations[inside], dataset.observations[inside + 1])
    # a terminal step leaves Hopper's healthy region (in observation space), a non-terminal one does not
    z, angle, rest = (
        dataset.next_observations[:, 0],
        dataset.next_observations[:, 1],
        dataset.next_observations[:, 1:],
    )
    healthy = (z > 0.7) & (np.abs(angle) < 0.2) & np.all(np.abs(rest) < 100, axis=1)
    np.testing.assert_array_equal(dataset.terminals, ~healthy)
    assert not (dataset.terminals & dataset.timeouts).any()
    # uniform random hopper: REFERENCE measures +18.8 return on v5; normalized score near 1
    assert 0.0 < dataset.metadata["behavior_normalized_score"] < 3.0


def test_two_workers_build_the_same_content_as_one():
    one = build_dataset("halfcheetah-random", size=2000, seed=1, workers=1)
    hash_one = load_dataset("halfcheetah-random", size=2000, seed=1).content_hash()
    build_dataset("halfcheetah-random", size=2000, seed=1, workers=2, force=True)
    assert load_dataset("halfcheetah-random", size=2000, seed=1).content_hash() == hash_one
    dataset = load_dataset("halfcheetah-random", size=2000, seed=1)
    assert not dataset.terminals.any()  # halfcheetah never terminates
    assert one.exists()


def test_interrupted_build_leaves_no_file_and_rerun_succeeds(
    monkeypatch: pytest.MonkeyPatch, p3bench_home: Path
):
    original = h5py.Group.create_dataset
    calls = {"count": 0}

    def interrupted(self, *args, **kwargs):
        calls["count"] += 1
        if calls["count"] == 3:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", interrupted)
    assert main(["data", "build", "hopper-random", "--size", "200", "--workers", "1"]) == 130
    assert not [p for p in p3bench_home.rglob("*") if p.is_file()], (
        "nothing half-written may stay in the cache"
    )
    monkeypatch.setattr(h5py.Group, "create_dataset", original)
    assert main(["data", "build", "hopper-random", "--size", "200", "--workers", "1"]) == 0
    assert len(load_dataset("hopper-random", size=200)) == 200


def test_bad_build_arguments(no_shipped_policies: Path):
    with pytest.raises(P3BenchError, match="too small"):
        plan_build("hopper-random", size=0)
    with pytest.raises(P3BenchError, match="imported dataset and cannot be built"):
        plan_build("hopper-random@d4rl")
    with pytest.raises(P3BenchError, match="p3bench behavior train hopper"):
        plan_build("hopper-medium")


def test_data_list_shows_size_score_and_hash_of_built_files(p3bench_home: Path, capsys):
    build_dataset("hopper-random", size=500, workers=1)
    dataset = load_dataset("hopper-random", size=500)
    rows = {row.name: row for row in list_datasets()}
    assert rows["hopper-random"].state == "can be built" and rows["hopper-random"].transitions is None
    (built,) = [row for row in rows.values() if row.state.startswith("built (non-default")]
    assert built.transitions == 500 and built.content_hash == dataset.content_hash()
    assert built.episodes == dataset.num_episodes and built.generator_version == GENERATOR_VERSION
    assert built.behavior_score == pytest.approx(dataset.metadata["behavior_normalized_score"])
    assert main(["data", "list", "--markdown"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| name | state | transitions") and len(table) == 2 + 15 + 1
    assert any(dataset.content_hash()[:12] in line and "| 500 |" in line for line in table)


def test_shipped_behaviour_policies_are_intact_and_used_by_a_fresh_home(p3bench_home: Path):
    from p3bench.data.behavior import SHIPPED_DIRECTORY, behavior_source, load_manifest, replay_checkpoints
    from p3bench.data.policies import file_sha256

    for env in ("halfcheetah", "hopper", "walker2d"):
        assert behavior_source(env) == SHIPPED_DIRECTORY / env
        directory, manifest = load_manifest(env)
        shipped = [entry for entry in manifest["checkpoints"] if entry.get("shipped")]
        needed = {manifest["levels"]["medium"]["step"], manifest["levels"]["expert"]["step"]}
        needed |= {entry["step"] for entry, _ in replay_checkpoints(manifest)}
        assert {entry["step"] for entry in shipped} == needed
        for entry in shipped:
            assert file_sha256(directory / entry["file"]) == entry["sha256"]
        assert plan_build(f"{env}-medium-expert").path.name.startswith(f"{env}-medium-expert-n2000000")


def test_build_several_names_builds_each_once(p3bench_home: Path, capsys):
    # three names keep the test short; 'all' runs the same loop over the 15
    requested = ["hopper-random", "hopper-medium", "hopper-medium-expert"]
    assert main(["data", "build", *requested, "--size", "64", "--workers", "1"]) == 0
    assert "3 datasets ready" in capsys.readouterr().out
    for name in requested:
        assert len(load_dataset(name, size=64)) == 64
    # medium-expert's halves are themselves builds (medium at 32 and expert at 32), nothing else was made
    assert len(list(p3bench_home.rglob("*.hdf5"))) == 3 + 2
    assert main(["data", "build", *requested, "--size", "64", "--workers", "1"]) == 0
    assert capsys.readouterr().out.count("is already built") == 3


def test_build_all_without_behaviour_policies_fails_before_building_anything(
    no_shipped_policies: Path, p3bench_home: Path, capsys
):
    assert main(["data", "build", "all", "--size", "64", "--workers", "1"]) != 0
    assert "p3bench behavior train" in capsys.readouterr().err
    assert not list(p3bench_home.rglob("*.hdf5")), "the random datasets are not built before the error"


def test_lanes_of_a_short_job_hold_full_episodes_and_long_jobs_keep_sixteen():
    from p3bench.data.rollouts import (
        GROUPS_PER_JOB,
        LANES_PER_JOB,
        MAX_EPISODE_STEPS,
        MIN_EPISODES_PER_LANE,
        group_lanes,
        lane_budgets,
    )

    for steps in (1, 999, 3000, 10_000, 12_345, 47_999, 48_000, 62_500, 1_000_000):
        budgets = lane_budgets(steps)
        assert budgets.sum() == steps and 1 <= budgets.size <= LANES_PER_JOB
        if steps >= MIN_EPISODES_PER_LANE * MAX_EPISODE_STEPS:
            assert budgets.min() >= MIN_EPISODES_PER_LANE * MAX_EPISODE_STEPS
        # the groups cover every lane once, in order
        covered = [lane for group in range(GROUPS_PER_JOB) for lane in group_lanes(steps, group)]
        assert covered == list(range(budgets.size))
    assert lane_budgets(1_000_000).size == LANES_PER_JOB, "a 1M build keeps generator 1's 16 lanes"


def test_a_short_collection_job_completes_episodes():
    # one medium-replay checkpoint's share (10k steps) of HalfCheetah, whose episodes all last 1000 steps:
    # generator 1 cut it into 16 lanes of 625 steps and completed no episode
    from p3bench.data.rollouts import CollectionJob, collect_transitions

    (dataset,) = collect_transitions([CollectionJob("halfcheetah", None, 10_000, seed=0)], workers=1)
    dataset.metadata = {"max_episode_steps": 1000}
    complete = dataset.complete_episode_mask()
    assert len(dataset) == 10_000 and complete.sum() >= 9
    assert np.all(dataset.episode_lengths()[complete] == 1000)
    inside = np.setdiff1d(np.arange(len(dataset) - 1), dataset.episode_ends)
    np.testing.assert_array_equal(dataset.next_observations[inside], dataset.observations[inside + 1])


def test_every_medium_replay_gets_a_finite_behaviour_score(p3bench_home: Path):
    # a reduced halfcheetah-medium-replay: each of its 12 checkpoints collects ~1.7k steps, one lane each
    build_dataset("halfcheetah-medium-replay", size=24_000, workers=2)
    dataset = load_dataset("halfcheetah-medium-replay", size=24_000)
    assert dataset.metadata["generator_version"] == GENERATOR_VERSION
    assert np.isfinite(dataset.metadata["behavior_normalized_score"])
    plan = plan_build("halfcheetah-medium-replay", size=24_000)
    assert dataset.metadata["num_complete_episodes"] >= len(plan.parts), "a complete episode per checkpoint"


def test_the_paper_preset_runs_on_d4rls_full_sizes(p3bench_home: Path):
    # the comparison path (run --preset paper without --size) takes the default build of every name
    from p3bench.data.behavior import load_manifest, replay_checkpoints
    from p3bench.data.build import DEFAULT_SIZE
    from p3bench.experiment import PRESET_DATASET_SIZE

    assert PRESET_DATASET_SIZE["paper"] is None
    for env in ("halfcheetah", "hopper", "walker2d"):
        for kind in ("random", "medium", "expert"):
            assert plan_build(f"{env}-{kind}").size == DEFAULT_SIZE == 1_000_000
        assert plan_build(f"{env}-medium-expert").size == 2 * DEFAULT_SIZE
        _, manifest = load_manifest(env)
        covered = sum(steps for _, steps in replay_checkpoints(manifest))
        assert plan_build(f"{env}-medium-replay").size == covered == manifest["levels"]["medium"]["step"]

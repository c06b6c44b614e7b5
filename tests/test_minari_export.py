"""``p3bench data export --minari``: Minari's own API writes the dataset; Minari loads it back, and the
round trip through ``p3bench data import --minari`` keeps the content hash."""

from pathlib import Path

import numpy as np
import pytest

from p3bench.cli import main
from p3bench.data.build import GENERATOR_VERSION
from p3bench.data.registry import load_dataset
from p3bench.tasks import get_task, normalized_score

minari = pytest.importorskip("minari")

SIZE = 3000


@pytest.fixture
def minari_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "minari_datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def test_export_loads_in_minari_and_reimports_to_the_same_hash(minari_root: Path, capsys):
    # hopper-medium-replay: terminations (early checkpoints fall) and lane-end truncations, several policies
    assert main(["data", "build", "hopper-medium-replay", "--size", str(SIZE), "--workers", "1"]) == 0
    source = load_dataset("hopper-medium-replay", size=SIZE)
    assert source.terminals.any() and source.timeouts.any()
    assert main(["data", "export", "--minari", "hopper-medium-replay", "--size", str(SIZE)]) == 0
    dataset_id = f"p3bench/hopper/medium-replay-n{SIZE}-s0-v{GENERATOR_VERSION}"
    assert dataset_id in capsys.readouterr().out

    exported = minari.load_dataset(dataset_id)
    episodes = list(exported.iterate_episodes())
    assert len(episodes) == exported.total_episodes == source.num_episodes
    assert sum(len(episode.rewards) for episode in episodes) == exported.total_steps == len(source)
    starts, ends = source.episode_starts, source.episode_ends
    for episode, start, end in zip(episodes, starts, ends, strict=True):
        assert len(episode.observations) == len(episode.actions) + 1  # Minari's final observation
        np.testing.assert_array_equal(episode.observations[:-1], source.observations[start : end + 1])
        np.testing.assert_array_equal(episode.observations[-1], source.next_observations[end])
        np.testing.assert_array_equal(episode.terminations, source.terminals[start : end + 1])
        np.testing.assert_array_equal(episode.truncations, source.timeouts[start : end + 1])
    assert sum(int(np.sum(e.terminations)) for e in episodes) == int(source.terminals.sum())
    assert sum(int(np.sum(e.truncations)) for e in episodes) == int(source.timeouts.sum())

    for evaluation in (False, True):
        environment = exported.recover_environment(eval_env=evaluation)
        assert environment.spec.id == "Hopper-v5"
        environment.close()
    returns = np.array([float(np.sum(episode.rewards)) for episode in episodes])
    hopper = get_task("hopper")
    np.testing.assert_allclose(
        minari.get_normalized_score(exported, returns) * 100, normalized_score(hopper, returns), rtol=1e-9
    )
    metadata = exported.storage.metadata
    assert (metadata["ref_min_score"], metadata["ref_max_score"]) == (
        hopper.ref_min_score,
        hopper.ref_max_score,
    )
    assert metadata["p3bench_content_hash"] == source.content_hash()
    assert metadata["p3bench_generator_version"] == GENERATOR_VERSION
    assert metadata["behavior_normalized_score"] == pytest.approx(
        source.metadata["behavior_normalized_score"]
    )
    assert (
        "checkpoint step" in metadata["behavior_policy"] and source.content_hash() in metadata["description"]
    )

    # back through the importer: the same arrays (it reads its p3bench name from the export)
    assert main(["data", "import", "--minari", dataset_id]) == 0
    assert load_dataset("hopper-medium-replay@minari").content_hash() == source.content_hash()


def test_export_onto_an_existing_id_refuses_unless_forced(minari_root: Path, capsys):
    assert main(["data", "build", "hopper-random", "--size", "500", "--workers", "1"]) == 0
    arguments = [
        "data",
        "export",
        "--minari",
        "hopper-random",
        "--size",
        "500",
        "--id",
        "p3bench/test/one-v1",
    ]
    assert main(arguments) == 0
    marker = minari_root / "p3bench" / "test" / "one-v1" / "data" / "metadata.json"
    written = marker.stat().st_mtime_ns
    capsys.readouterr()
    assert main(arguments) == 1
    error = capsys.readouterr().err
    assert "already exists" in error and "--force" in error and len(error.strip().splitlines()) == 1
    assert marker.stat().st_mtime_ns == written, "a refused export touches nothing"
    assert main([*arguments, "--force"]) == 0
    assert minari.load_dataset("p3bench/test/one-v1").total_steps == 500
    assert not [path for path in minari_root.iterdir() if path.name.startswith(".")], "no staging left"


def test_export_errors_come_before_any_work(minari_root: Path, capsys):
    cases = [
        (["--minari", "hopper-random", "--size", "500"], "is not built"),
        (["--minari", "all", "--id", "p3bench/x/y-v1"], "--id names one dataset"),
        (["--minari", "hopper-random@d4rl"], "only locally built datasets"),
    ]
    for arguments, message in cases:
        assert main(["data", "export", *arguments]) == 1
        assert message in capsys.readouterr().err
    assert main(["data", "build", "hopper-random", "--size", "500", "--workers", "1"]) == 0
    for bad in ("mujoco/hopper/random-v0-p3bench", "no version"):
        assert main(["data", "export", "--minari", "hopper-random", "--size", "500", "--id", bad]) == 1
        assert "is not a Minari dataset id" in capsys.readouterr().err
    assert not minari_root.exists() or not any(minari_root.rglob("metadata.json"))


def test_interrupted_export_leaves_nothing_under_the_id(minari_root: Path, monkeypatch: pytest.MonkeyPatch):
    from minari.dataset.minari_dataset import MinariDataset

    from p3bench.data.minari_export import export_minari, plan_exports

    assert main(["data", "build", "hopper-random", "--size", "500", "--workers", "1"]) == 0
    (export,) = plan_exports("hopper-random", "p3bench/test/cut-v1", size=500)

    def interrupted(self, buffer):
        raise KeyboardInterrupt

    monkeypatch.setattr(MinariDataset, "update_dataset_from_buffer", interrupted)
    with pytest.raises(KeyboardInterrupt):
        export_minari(export, chunk_episodes=5)
    assert not (minari_root / "p3bench" / "test" / "cut-v1").exists()
    assert not [path for path in minari_root.iterdir() if path.name.startswith(".")]

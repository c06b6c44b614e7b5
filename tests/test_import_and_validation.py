"""D4RL files in the published layout import and round-trip; every kind of bad file gets a clear error."""

from pathlib import Path

import h5py
import numpy as np
import pytest

from p3bench.cli import main
from p3bench.data.hdf5 import read_hdf5
from p3bench.data.importers import import_d4rl, infer_minari_name
from p3bench.data.registry import list_datasets, load_dataset
from p3bench.errors import DatasetError, P3BenchError
from tests.conftest import write_d4rl_file


def test_d4rl_file_imports_and_round_trips(tmp_path: Path):
    source = tmp_path / "hopper-medium-v2.hdf5"
    arrays = write_d4rl_file(source)
    path = import_d4rl(source, "hopper-medium")
    assert path.name == "hopper-medium@d4rl.hdf5"
    dataset = load_dataset("hopper-medium@d4rl")
    for key, value in arrays.items():
        np.testing.assert_array_equal(getattr(dataset, key), value)
    assert dataset.metadata["source"] == "d4rl"
    assert dataset.metadata["content_hash"] == dataset.content_hash()
    assert dataset.num_episodes == 6  # 50-step episodes ending alternately in a terminal and a time-out
    np.testing.assert_array_equal(dataset.episode_lengths(), [50] * 6)
    # reading the imported file back with the same loader gives the same content as the original D4RL file
    assert read_hdf5(source).content_hash() == dataset.content_hash()
    with h5py.File(path, "r") as handle:
        assert {"observations", "actions", "rewards", "next_observations", "terminals", "timeouts"} <= set(
            handle
        )
        assert handle["terminals"].dtype == np.bool_ and handle["observations"].dtype == np.float32
    assert any(row.name == "hopper-medium@d4rl" and row.state == "imported" for row in list_datasets())


def test_rewards_stored_as_column_are_flattened(tmp_path: Path):
    source = tmp_path / "column.hdf5"
    write_d4rl_file(source)
    with h5py.File(source, "a") as handle:
        rewards = handle["rewards"][()]
        del handle["rewards"]
        handle.create_dataset("rewards", data=rewards[:, None])
    assert read_hdf5(source).rewards.shape == (300,)


def _corrupt(path: Path, key: str, value: np.ndarray | None) -> None:
    with h5py.File(path, "a") as handle:
        del handle[key]
        if value is not None:
            handle.create_dataset(key, data=value)


@pytest.mark.parametrize(
    ("mutation", "message"),
    [
        (lambda p: _corrupt(p, "timeouts", None), "lacks the D4RL key(s) timeouts"),
        (lambda p: _corrupt(p, "rewards", np.zeros(299, np.float32)), "mismatched lengths"),
        (
            lambda p: _corrupt(p, "actions", np.zeros((300, 6), np.float32)),
            "action size 6, but Hopper-v5 has 3",
        ),
        (lambda p: _corrupt(p, "observations", np.full((300, 11), np.nan, np.float32)), "NaN or inf"),
        (
            lambda p: _corrupt(p, "rewards", np.array([np.inf] + [0.0] * 299, np.float32)),
            "1 row(s) with NaN or inf",
        ),
    ],
)
def test_bad_d4rl_files_are_rejected_with_the_problem_named(tmp_path: Path, mutation, message, p3bench_home):
    source = tmp_path / "bad.hdf5"
    write_d4rl_file(source)
    mutation(source)
    with pytest.raises(DatasetError) as raised:
        import_d4rl(source, "hopper-medium")
    assert message in str(raised.value) and "Fix:" in str(raised.value)
    assert not list(p3bench_home.glob("datasets/**/*.hdf5")), "a rejected import must leave no file"


def test_observation_size_of_another_env(tmp_path: Path):
    source = tmp_path / "walker.hdf5"
    write_d4rl_file(source, observation_dim=17, action_dim=6)
    with pytest.raises(DatasetError, match="observation size 17, but Hopper-v5 has 11"):
        import_d4rl(source, "hopper-random")
    assert import_d4rl(source, "walker2d-random").exists()


def test_truncated_and_garbage_files(tmp_path: Path):
    source = tmp_path / "truncated.hdf5"
    write_d4rl_file(source)
    data = source.read_bytes()
    source.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        import_d4rl(source, "hopper-medium")
    garbage = tmp_path / "garbage.hdf5"
    garbage.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        read_hdf5(garbage)
    with pytest.raises(DatasetError, match="No dataset file"):
        read_hdf5(tmp_path / "missing.hdf5")


def test_tampered_cached_file_fails_its_hash(tmp_path: Path):
    source = tmp_path / "hopper.hdf5"
    write_d4rl_file(source)
    path = import_d4rl(source, "hopper-expert")
    with h5py.File(path, "a") as handle:
        handle["rewards"][0] = 123.0
    with pytest.raises(DatasetError, match="does not match its recorded content hash"):
        load_dataset("hopper-expert@d4rl")


def test_cli_errors_are_one_line_with_nonzero_exit(tmp_path: Path, capsys):
    source = tmp_path / "bad.hdf5"
    write_d4rl_file(source)
    _corrupt(source, "terminals", None)
    assert main(["data", "import", "--d4rl", str(source), "--name", "hopper-medium"]) == 1
    error = capsys.readouterr().err.strip()
    assert error.count("\n") == 0 and "lacks the D4RL key(s) terminals" in error and "Traceback" not in error
    assert main(["data", "info", "hopper-mediun"]) == 1
    assert "Did you mean 'hopper-medium'" in capsys.readouterr().err
    assert main(["data", "info", "hopper-random"]) == 1
    assert "p3bench data build hopper-random" in capsys.readouterr().err
    assert main(["report", "no-such-run"]) == 1
    assert "No run 'no-such-run'" in capsys.readouterr().err
    assert main(["eval", "no-such-run"]) == 1
    assert "No run 'no-such-run'" in capsys.readouterr().err


def test_missing_dataset_names_the_command_that_makes_it():
    with pytest.raises(P3BenchError, match="p3bench data import --d4rl"):
        load_dataset("hopper-medium@d4rl")


def test_minari_name_inference():
    assert infer_minari_name("mujoco/hopper/medium-v0", "Hopper-v5") == "hopper-medium"
    assert infer_minari_name("mujoco/halfcheetah/expert-v0", "HalfCheetah-v5") == "halfcheetah-expert"
    assert infer_minari_name("mujoco/hopper/simple-v0", "Hopper-v5") is None
    assert infer_minari_name("mujoco/ant/medium-v0", "Ant-v5") is None

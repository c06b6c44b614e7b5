"""``p3bench viz`` (issue #6): a rerun recording of a pool policy, read back with rerun's own reader."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from rerun.chunk import RrdReader

from p3bench.cli import main
from p3bench.common.files import write_json
from p3bench.dynamics.config import EnsembleConfig
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.errors import P3BenchError
from p3bench.p3.algorithm import PoolResult
from p3bench.p3.policy import PolicyShape
from p3bench.p3.pool import save_pool
from p3bench.runs import start_record
from p3bench.viz.recording import read_entity_rows, record_rollout

STEPS = 20
EPISODE_SEED = 7


@pytest.fixture(autouse=True)
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def tiny_model(directory: Path) -> None:
    """A 2-member Hopper ensemble whose predicted changes are tiny (so model rollouts stay healthy), stored as
    :func:`p3bench.dynamics.training.load_model` reads it."""
    generator = torch.Generator().manual_seed(0)
    config = EnsembleConfig(members=2, elites=2, hidden_sizes=(8,))
    model = ProbabilisticEnsemble(11, 3, config, generator=generator)
    model.set_normalization(
        torch.randn(64, 14, generator=generator), 1e-3 * torch.randn(64, 12, generator=generator)
    )
    directory.mkdir(parents=True)
    torch.save(model.checkpoint(), directory / "model.pt")
    write_json(directory / "config.json", config.to_dict())
    write_json(directory / "metadata.json", {"config": config.to_dict(), "elites": [0, 1]})


def tiny_run(home: Path, with_model: bool = True) -> Path:
    """A Hopper run of 3 near-zero-action policies (the hopper stands for the 20 steps) with an evaluation."""
    shape = PolicyShape(11, 3, (8,))
    generator = torch.Generator().manual_seed(1)
    entries = [{"policy": index, "objectives": [100.0 + index, 50.0 - index]} for index in range(3)]
    result = PoolResult(
        parameters=torch.stack([0.01 * shape.initial_parameters(generator) for _ in range(3)]),
        entries=entries,
        shape=shape,
        observation_mean=torch.zeros(11),
        observation_std=torch.ones(11),
        history=[],
        model_steps=0,
        wall_seconds=0.0,
        behavior_cloning_loss=float("nan"),
    )
    directory = home / "runs" / "p3-hopper-random-tiny-s0"
    model_directory = home / "models" / "hopper-random-tiny"
    if with_model:
        tiny_model(model_directory)
    start_record(
        directory,
        {
            "algorithm": "p3",
            "preset": "quick",
            "seed": 0,
            "dataset": {"name": "hopper-random", "size": 1000},
            "model": {"directory": str(model_directory), "seed": 0},
        },
    )
    save_pool(directory, result)
    write_json(
        directory / "evaluation.json",
        {
            "env": "hopper",
            "episode_seeds": [EPISODE_SEED, 8],
            "policies": [
                {"score_mean": float(index), "returns": [0.0, 0.0], "lengths": [1000, 1000]}
                for index in range(3)
            ],
            "selections": {"held_out": {"policy": 2}},
        },
    )
    return directory


def recorded_paths(path: Path) -> set[str]:
    return {chunk.entity_path for chunk in RrdReader(str(path)).stream().to_chunks()}


def test_recording_round_trip_has_every_entity_with_one_row_per_step(p3bench_home: Path, tmp_path: Path):
    directory = tiny_run(p3bench_home)
    output = tmp_path / "hopper.rrd"
    summary = record_rollout(directory.name, output, steps=STEPS)
    assert (summary.policy, summary.episode_seed) == (2, EPISODE_SEED)  # the held-out choice, episode 0
    assert summary.policy_reason.startswith("the held-out selection")
    assert summary.real_steps == STEPS and summary.model_steps == STEPS
    assert summary.evaluated_return is None  # the recorded 20 steps are not the evaluated 1000-step episode
    rows = read_entity_rows(output)
    assert rows == summary.entity_rows
    per_step = [
        "/world/real/body/capsules",
        "/world/real/torso",
        "/real/reward",
        "/real/return",
        "/model_on_real/uncertainty",
        "/model_on_real/disagreement",
        "/model_on_real/reward",
        "/world/model/body/capsules",
        "/world/model/torso",
        "/model_rollout/reward",
        "/model_rollout/uncertainty",
        *(
            f"/compare/{name}/{side}"
            for name in ("torso_height", "torso_angle", "forward_velocity")
            for side in ("real", "model")
        ),
    ]
    assert sorted(rows) == sorted(per_step) and all(rows[entity] == STEPS for entity in per_step)
    static = {
        "/world",
        "/world/floor",
        "/world/real/torso_path",
        "/world/model/torso_path",
        "/pool/objective_space",
        "/pool/selected",
        "/info",
    }
    assert static <= recorded_paths(output)
    assert not list(tmp_path.glob("*.partial"))
    # the same seed gives the same real rollout
    again = record_rollout(directory, tmp_path / "again.rrd", steps=STEPS)
    assert again.real_return == summary.real_return


def test_without_the_model_the_model_entities_are_skipped_and_said_so(
    p3bench_home: Path, tmp_path: Path, capsys
):
    directory = tiny_run(p3bench_home, with_model=False)
    output = tmp_path / "no-model.rrd"
    assert (
        main(["viz", str(directory), "--policy", "0", "--steps", "5", "--seed", "3", "-o", str(output)]) == 0
    )
    printed = capsys.readouterr().out
    assert "not on this machine" in printed and "p3bench model train --dataset hopper-random" in printed
    rows = read_entity_rows(output)
    assert rows["/real/reward"] == 5 and rows["/world/real/body/capsules"] == 5
    assert not any(
        entity.startswith(("/model", "/world/model", "/compare/torso_height/model")) for entity in rows
    )
    assert "/pool/objective_space" in recorded_paths(output)


def test_a_run_without_weights_or_a_bad_policy_is_a_clear_error(p3bench_home: Path, tmp_path: Path, capsys):
    directory = tiny_run(p3bench_home, with_model=False)
    with pytest.raises(P3BenchError, match="Policy 3 is not in the pool"):
        record_rollout(directory, tmp_path / "x.rrd", policy=3, steps=2)
    (directory / "pool.pt").unlink()
    with pytest.raises(P3BenchError, match="has no policy weights") as error:
        record_rollout(directory, tmp_path / "x.rrd", steps=2)
    assert "p3bench run --algo p3 --dataset hopper-random --preset quick --seed 0" in error.value.fix
    assert main(["viz", "no-such-run"]) == 1
    assert "No run 'no-such-run'" in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()

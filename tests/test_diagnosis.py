"""``p3bench diagnose`` (issue 15, item 2): recorded real episodes that replay exactly, the model's error along
them with known answers, and the whole diagnosis of tiny P3 runs, whose invariants (the start as a pool entry,
the stored and the re-fitted start, the evaluated episodes) it must reproduce, written as JSON, Markdown and a
figure, with one-line errors before any work."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from p3bench.cli import main
from p3bench.common.files import read_json, write_json
from p3bench.evaluation.diagnosis import (
    DiagnosisConfig,
    diagnose_runs,
    model_error_along,
)
from p3bench.evaluation.fqe import fqe_config
from p3bench.evaluation.real_env import evaluate_in_real_env
from p3bench.evaluation.run import evaluate_run, run_dataset
from p3bench.p3.algorithm import ParetoPolicyPool
from p3bench.p3.config import P3Config
from p3bench.p3.pool import load_start_parameters
from p3bench.report.diagnosis import diagnosis_markdown, write_diagnosis
from p3bench.runs import read_record
from p3bench.tasks import get_task
from p3bench.viz.recording import load_run_model
from tests.test_evaluation import one_thread, random_actor  # noqa: F401 (one_thread: an autouse fixture)
from tests.test_model_card import DRIFT, OBS, constant_delta_model, drift_dataset
from tests.test_run import tiny_run as tiny_p3_run

HORIZONS = (1, 5, 25, 100)


def test_recorded_real_episodes_replay_exactly_and_change_no_return():
    actor = random_actor(11, 3, 2, seed=3, scale=0.3)
    plain = evaluate_in_real_env("hopper", actor, 2, seed=4, workers=1, progress=False)
    recorded = evaluate_in_real_env("hopper", actor, 2, seed=4, workers=2, progress=False, record=True)
    np.testing.assert_array_equal(plain.returns, recorded.returns)
    trajectories = recorded.trajectories
    np.testing.assert_allclose(trajectories.rewards.sum(1), recorded.returns.reshape(-1))
    np.testing.assert_array_equal(trajectories.lengths, recorded.lengths.reshape(-1))
    # episode 1 of policy 1, replayed from its seed with the recorded actions: the recorded states, step by step
    row = 3
    env = gym.make("Hopper-v5")
    observation, _ = env.reset(seed=int(recorded.seeds[1]))
    for step in range(int(trajectories.lengths[row])):
        np.testing.assert_array_equal(trajectories.observations[row, step], observation.astype(np.float32))
        observation, reward, terminated, _, _ = env.step(trajectories.actions[row, step])
        assert reward == pytest.approx(trajectories.rewards[row, step])
    np.testing.assert_array_equal(trajectories.observations[row, step + 1], observation.astype(np.float32))
    assert terminated == trajectories.terminated[row]
    # the episodes in the dataset layout: s' of a step is s of the next within an episode, the ends flagged
    dataset = trajectories.as_dataset([0, row])
    assert len(dataset) == trajectories.lengths[[0, row]].sum() and dataset.num_episodes == 2
    inside = np.ones(len(dataset), bool)
    inside[dataset.episode_ends] = False
    np.testing.assert_array_equal(
        dataset.next_observations[:-1][inside[:-1]], dataset.observations[1:][inside[:-1]]
    )
    np.testing.assert_array_equal(dataset.terminals[dataset.episode_ends], trajectories.terminated[[0, row]])
    np.testing.assert_array_equal(dataset.timeouts[dataset.episode_ends], ~trajectories.terminated[[0, row]])


def test_an_exact_model_has_no_error_at_any_horizon_and_the_identity_model_the_known_one():
    """Along trajectories with s_{t+1} = s_t + d: the model that predicts d is exact; the one that predicts no
    change is h d off after h steps, E(h) = mean_j (h d_j)^2 / V_j for the training data's variance V, and its
    one-step error is E(1). Every window of h steps is a start (none capped here)."""
    trajectories = drift_dataset()
    variance = np.array([0.5, 2.0, 1.0])
    exact = model_error_along(constant_delta_model(DRIFT), trajectories, variance, HORIZONS, 1.5, 10_000, 0)
    assert exact["one_step"]["state_mse"] == pytest.approx(0.0, abs=1e-10)
    assert exact["open_loop"]["normalized_mse"] == pytest.approx([0.0] * 4, abs=1e-8)
    assert exact["open_loop"]["reward_error"] == pytest.approx([0.0] * 4, abs=1e-6)
    episodes, length = 4, 120
    assert exact["open_loop"]["starts"] == [episodes * (length - h + 1) for h in HORIZONS]
    identity = model_error_along(
        constant_delta_model(np.zeros(OBS)), trajectories, variance, HORIZONS, 1.5, 10_000, 0
    )
    expected = [float(np.mean((h * DRIFT.astype(np.float64)) ** 2 / variance)) for h in HORIZONS]
    assert identity["open_loop"]["normalized_mse"] == pytest.approx(expected, rel=1e-4)
    assert identity["one_step"]["state_mse"] == pytest.approx(expected[0], rel=1e-4)
    # every member predicts the same Gaussian everywhere: u is one constant, so it ranks nothing
    uncertainty = identity["uncertainty"]
    assert (
        uncertainty["mean"] == pytest.approx(uncertainty["max"])
        and identity["uncertainty_error_spearman"] is None
    )
    assert uncertainty["exp_minus_u_over_kappa"] == pytest.approx(np.exp(-uncertainty["mean"] / 1.5))
    capped = model_error_along(constant_delta_model(DRIFT), trajectories, variance, HORIZONS, 1.5, 10, 0)
    assert capped["open_loop"]["starts"] == [10] * 4


def test_the_settings_are_checked_when_made():
    for wrong in (
        {"episodes": 0},
        {"horizons": (1, 1)},
        {"horizons": (0, 5)},
        {"policies": (1,), "every": 2},
        {"policies": (-1,)},
        {"model_rollouts": 0},
    ):
        with pytest.raises(Exception, match="--") as error:
            DiagnosisConfig(**wrong)
        assert "\n" not in str(error.value)


def tiny_run(**overrides: object) -> Path:
    """The directory of :func:`tests.test_run.tiny_run`'s P3 run."""
    return tiny_p3_run(**overrides).directory


def same_numbers(first: dict, second: dict) -> None:
    for key in ("model", "recorded", "errors", "compared_return", "gap"):
        assert first[key] == second[key], key


def test_a_tiny_run_diagnosed_reproduces_its_start_its_evaluation_and_round_trips(tmp_path: Path):
    directory = tiny_run(guided_candidate_every=1)  # the pool keeps the BC start as entry 0
    entries = read_json(directory / "pool.json")["entries"]
    assert entries[0]["phase"] == "start" and entries[0]["policy"] == -1
    evaluate_run(
        directory,
        episodes=2,
        selection_episodes=1,
        fqe_config=fqe_config("quick", steps=10, hidden_sizes=(8,), batch_size=16),
        seed=3,
        workers=1,
        progress=False,
    )
    output = tmp_path / "diagnosis"
    arguments = ["diagnose", directory.name, "--episodes", "2", "--horizons", "1,5", "--model-rollouts", "3"]
    assert main([*arguments, "--open-loop-starts", "100000", "--workers", "1", "-o", str(output)]) == 0
    payload = read_json(output / "diagnosis.json")
    # the Markdown is made from the JSON alone, and the figure is a PNG
    assert diagnosis_markdown(payload) == (output / "diagnosis.md").read_text()
    assert (output / "diagnosis.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (run,) = payload["runs"]
    record = read_record(directory)
    assert run["run_id"] == directory.name and run["model"]["key"] == record["model"]["key"]
    assert (
        run["config"] == record["config"] and run["run_seed"] == 0 and run["seed"] == 3
    )  # evaluation's seed
    labels = [(policy["label"], policy["index"]) for policy in run["policies"]]
    assert labels == [("start", None), *(("pool", index) for index in range(len(entries)))]
    start, *pool = run["policies"]
    # the stored start and the pool's start entry are one policy: common random numbers give the same numbers
    assert run["start"]["source"] == "stored"
    same_numbers(start, pool[0])
    # the recorded episodes are the evaluated ones, and the pool's real returns are evaluation.json's
    evaluation = read_json(directory / "evaluation.json")
    assert (
        run["evaluation"]["recorded_episodes_checked"] == 2 and run["evaluation"]["recorded_mismatches"] == 0
    )
    for policy in pool:
        assert policy["real_return"] == evaluation["policies"][policy["index"]]["return_mean"]
    assert start["real_source"] == "recorded"
    horizon = record["config"]["horizon"]
    for policy in run["policies"]:
        # H = 5 < 1000: the gap is against the recorded episodes' first H steps
        assert policy["gap"] == pytest.approx(policy["model"]["return_mean"] - policy["compared_return"])
        assert policy["compared_return"] == policy["real_return_over_horizon"]
        assert horizon < 1000 and policy["errors"]["open_loop"]["horizons"] == [1, 5]
        # every transition is a start at h = 1: the open-loop error at h = 1 is the one-step error
        errors = policy["errors"]
        assert errors["open_loop"]["starts"][0] == errors["transitions"] == sum(policy["recorded"]["lengths"])
        assert errors["open_loop"]["normalized_mse"][0] == pytest.approx(
            errors["one_step"]["state_mse"], rel=1e-4
        )
    assert run["summary"]["pool_policies"] == len(entries)


def test_variants_side_by_side_and_a_start_fitted_again_equals_the_stored_one(tmp_path: Path):
    paper = tiny_run()
    ars = tiny_run(step_rule="ars")
    # an older pool: no stored start, so the diagnosis fits it again from the run's seed and config
    weights = torch.load(ars / "pool.pt", weights_only=True)
    stored = weights.pop("start_parameters")
    torch.save(weights, ars / "pool.pt")
    assert load_start_parameters(ars) is None
    record = read_record(ars)
    dataset = run_dataset(ars, record)
    model, _ = load_run_model(record, get_task("hopper"), "cpu")
    refit, _ = ParetoPolicyPool(
        dataset, "hopper", model, P3Config.from_dict(record["config"]), 0
    ).behavior_cloned_start()
    torch.testing.assert_close(refit, stored, rtol=0, atol=0)
    config = DiagnosisConfig(episodes=1, horizons=(1, 3), model_rollouts=2, every=2, workers=1)
    payload = diagnose_runs([paper, ars], config)
    written = write_diagnosis(payload, tmp_path / "compare")
    assert read_json(written[0]) == json.loads(json.dumps(payload))  # the JSON round-trips
    first, second = payload["runs"]
    assert (first["variant"], second["variant"]) == ("p3", "p3-step-ars")
    assert first["start"]["source"] == "stored" and second["start"]["source"] == "refit"
    assert second["start"]["refit_matches_recorded_loss"] is True
    same_numbers(first["policies"][0], second["policies"][0])  # one dataset, seed, BC config and model
    assert [policy["index"] for policy in first["policies"]] == [None, 0, 2]
    markdown = written[1].read_text()
    comparison = markdown.split("## The runs side by side")[1].split("\n## ")[0]
    assert first["run_id"] in comparison and second["run_id"] in comparison and "p3-step-ars" in comparison


def test_bad_input_is_one_line_before_any_work(p3bench_home: Path, tmp_path: Path, capsys):
    output = tmp_path / "never"

    def refused(*arguments: str) -> str:
        try:
            status = main(["diagnose", *arguments, "-o", str(output)])
        except SystemExit as stop:  # argparse's own errors
            status = stop.code
        error = capsys.readouterr().err
        assert status in (1, 2) and error.count("\n") == 1, error
        assert not output.exists()
        return error

    assert "No run 'no-such-run'" in refused("no-such-run")
    directory = tiny_run()
    capsys.readouterr()  # the run's own progress bars
    assert "outside run" in refused(directory.name, "--policies", "0,99")
    assert "longer than Hopper-v5's episodes" in refused(directory.name, "--horizons", "1,2000")
    assert "not allowed with argument" in refused(directory.name, "--policies", "0", "--every", "2")
    assert "whole number >= 1" in refused(directory.name, "--horizons", "0,5")
    status = main(["diagnose", directory.name, directory.name])
    assert status == 1 and "need one output directory" in capsys.readouterr().err
    # a baseline's pool (modules) is not a P3 pool
    baseline = p3bench_home / "runs" / "bc-hopper-random-fake"
    baseline.mkdir(parents=True)
    write_json(baseline / "run.json", {**read_record(directory), "algorithm": "bc"})
    write_json(baseline / "pool.json", {"kind": "modules", "entries": [{}]})
    (baseline / "policies.pt").write_bytes(b"")
    assert "is a bc run" in refused(str(baseline))
    # a run without its weights (as reports/runs/ keeps them), then one whose model is gone
    (directory / "pool.pt").rename(tmp_path / "pool.pt")
    assert "has no policy weights" in refused(directory.name)
    (tmp_path / "pool.pt").rename(directory / "pool.pt")
    model_directory = Path(read_record(directory)["model"]["directory"])
    (model_directory / "model.pt").unlink()
    assert "p3bench model train --dataset hopper-random --size 600" in refused(directory.name)

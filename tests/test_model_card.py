"""The model card: per-dimension holdout MSE and the open-loop error along the data, on cases with known answers,
recorded in the model's metadata and shown by ``p3bench model info``."""

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr

from p3bench.cli import main
from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics import training
from p3bench.dynamics.card import (
    HORIZONS,
    holdout_mse_per_dimension,
    open_loop_error,
    open_loop_starts,
    prediction_errors,
    state_variance,
)
from p3bench.dynamics.config import EnsembleConfig
from p3bench.dynamics.ensemble import ProbabilisticEnsemble

OBS, ACT = 3, 2
TINY = EnsembleConfig(members=3, elites=2, hidden_sizes=(16, 16), learning_rate=3e-3, max_epochs=2)
DRIFT = np.array([0.05, -0.02, 0.0], np.float32)


def drift_dataset(episodes=4, length=120, drift=DRIFT, seed=0):
    """Episodes along which ``s_{t+1} = s_t + drift`` exactly, from random starts, with random actions."""
    rng = np.random.default_rng(seed)
    starts = rng.standard_normal((episodes, 1, OBS)).astype(np.float32)
    steps = np.arange(length + 1, dtype=np.float32)[None, :, None]
    states = starts + steps * drift
    observations = states[:, :-1].reshape(-1, OBS)
    next_observations = states[:, 1:].reshape(-1, OBS)
    timeouts = np.zeros((episodes, length), bool)
    timeouts[:, -1] = True
    size = episodes * length
    return OfflineDataset(
        observations,
        rng.uniform(-1, 1, (size, ACT)).astype(np.float32),
        np.zeros(size, np.float32),
        next_observations,
        np.zeros(size, bool),
        timeouts.reshape(-1),
        {"name": "drift-test", "env": "drift"},
    )


def constant_delta_model(delta: np.ndarray) -> ProbabilisticEnsemble:
    """A model whose every member predicts the delta ``delta`` (and reward 0) for any input."""
    model = ProbabilisticEnsemble(OBS, ACT, TINY, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        model.weights[-1].zero_()
        model.biases[-1].zero_()
        model.target_std.fill_(2.0)
        model.target_mean.fill_(0.5)
        # standardized output (delta - mean) / std, so that the raw prediction is delta
        model.biases[-1][:, 0, :OBS] = (torch.as_tensor(delta) - 0.5) / 2.0
        model.biases[-1][:, 0, OBS] = -0.25
    return model.eval()


def test_open_loop_starts_keep_whole_windows_inside_episodes():
    dataset = drift_dataset(episodes=3, length=10)  # episodes end at rows 9, 19, 29
    starts = open_loop_starts(dataset, np.arange(30), horizon=4)
    assert starts.tolist() == [*range(0, 7), *range(10, 17), *range(20, 27)]
    assert open_loop_starts(dataset, np.array([6, 7, 25, 26, 27]), horizon=4).tolist() == [6, 25, 26]
    assert open_loop_starts(dataset, np.arange(30), horizon=11).size == 0


def test_identity_dynamics_have_zero_error_on_constant_trajectories():
    dataset = drift_dataset(drift=np.zeros(OBS, np.float32))
    starts = open_loop_starts(dataset, np.arange(len(dataset)), 100)
    result = open_loop_error(constant_delta_model(np.zeros(OBS)), dataset, starts)
    assert result["starts"] == starts.size > 0 and result["diverged"] == 0
    assert result["horizons"] == [1, 5, 25, 100]
    assert result["normalized_mse"] == pytest.approx([0.0] * 4, abs=1e-10)


def test_open_loop_error_grows_as_the_missed_drift_compounds():
    """The identity model misses a drift c per step: after h steps it is h c off, E(h) = mean_j (h c_j)^2 / Var_j;
    a model that predicts the drift has no error."""
    dataset = drift_dataset()
    starts = open_loop_starts(dataset, np.arange(0, len(dataset), 3), 100)
    variance = dataset.observations.astype(np.float64).var(axis=0)
    expected = [float(np.mean((h * DRIFT.astype(np.float64)) ** 2 / variance)) for h in (1, 5, 25, 100)]
    identity = open_loop_error(constant_delta_model(np.zeros(OBS)), dataset, starts)
    assert identity["normalized_mse"] == pytest.approx(expected, rel=1e-4)
    exact = open_loop_error(constant_delta_model(DRIFT), dataset, starts)
    assert exact["normalized_mse"] == pytest.approx([0.0] * 4, abs=1e-8)


def test_the_open_loop_rollout_takes_a_clip_and_the_card_records_whether_it_clipped():
    """A clip applied to each predicted state: a model drifting +1 per step under a clip at 2 stays at 2, so
    E(h) is mean_j (min(s0 + h, 2) - (s0 + h c))^2 / Var_j on a known case; a dataset of an unknown env
    (no clip) records ``clipped: False``."""
    dataset = drift_dataset(drift=np.zeros(OBS, np.float32))
    starts = open_loop_starts(dataset, np.arange(len(dataset)), 100)
    model = constant_delta_model(np.ones(OBS, np.float32))
    clipped = open_loop_error(model, dataset, starts, clip=lambda states: states.clamp(max=2.0))
    unclipped = open_loop_error(model, dataset, starts)
    s0 = dataset.observations[starts].astype(np.float64)
    variance = state_variance(dataset)
    for index, h in enumerate(HORIZONS):
        expected = float(np.mean((np.minimum(s0 + h, 2.0) - s0) ** 2 / variance))
        assert clipped["normalized_mse"][index] == pytest.approx(expected, rel=1e-4)
        assert unclipped["normalized_mse"][index] > clipped["normalized_mse"][index]
    from p3bench.dynamics.card import model_card

    rows = np.arange(len(dataset))
    inputs = torch.zeros(4, OBS + ACT)
    targets = torch.zeros(4, OBS + 1)
    assert model_card(model, dataset, rows, inputs, targets, seed=0)["open_loop"]["clipped"] is False


def test_the_summed_reward_error_and_another_datas_variance_have_their_known_answers():
    """A model that predicts reward 0 on data whose every reward is c is off by -h c over h steps; E(h) divided by
    a given variance V (the training data's, when the trajectories are a policy's) is mean_j (h d_j)^2 / V_j."""
    dataset = drift_dataset()
    dataset.rewards[:] = 0.3
    starts = open_loop_starts(dataset, np.arange(len(dataset)), 100)
    exact = open_loop_error(constant_delta_model(DRIFT), dataset, starts)
    assert exact["reward_error"] == pytest.approx([-0.3 * h for h in HORIZONS], rel=1e-5)
    assert exact["reward_absolute_error"] == pytest.approx([0.3 * h for h in HORIZONS], rel=1e-5)
    other = np.array([0.5, 2.0, 4.0])
    identity = open_loop_error(constant_delta_model(np.zeros(OBS)), dataset, starts, variance=other)
    expected = [float(np.mean((h * DRIFT.astype(np.float64)) ** 2 / other)) for h in HORIZONS]
    assert identity["normalized_mse"] == pytest.approx(expected, rel=1e-4)


def test_one_step_errors_equal_the_open_loop_error_at_h_1_and_u_is_the_largest_elite_sigma():
    """Two code paths, one answer: the per-transition errors of :func:`prediction_errors` (one batched prediction)
    average to the open-loop ``E(1)`` and reward error of the same starts (the rollout loop); ``u`` is
    ``max_i ||sigma_i||`` over the elites, and training's Spearman(u, error) is Spearman's rho of the two."""
    generator = torch.Generator().manual_seed(3)
    dataset = drift_dataset()
    dataset.rewards[:] = np.random.default_rng(3).standard_normal(len(dataset))
    model = constant_delta_model(np.zeros(OBS))
    with torch.no_grad():
        for weight in model.weights:
            weight.normal_(0, 0.3, generator=generator)
    starts = open_loop_starts(dataset, np.arange(len(dataset)), 1)
    assert starts.size == len(dataset)
    looped = open_loop_error(model, dataset, starts, (1,))
    inputs, targets = (torch.as_tensor(array) for array in training.transition_arrays(dataset))
    uncertainty, error = prediction_errors(model, inputs, targets)
    state_mse = float(np.mean(error[:, :OBS] ** 2 / state_variance(dataset)))
    assert state_mse > 0 and looped["normalized_mse"][0] == pytest.approx(state_mse, rel=1e-5)
    assert looped["reward_error"][0] == pytest.approx(float(error[:, OBS].mean()), rel=1e-4, abs=1e-6)
    _, std = model.predict(inputs[:, :OBS], inputs[:, OBS:], list(range(model.elites)))
    np.testing.assert_allclose(uncertainty, torch.linalg.vector_norm(std, dim=-1).amax(0).numpy(), rtol=1e-6)
    expected = spearmanr(uncertainty, np.linalg.norm(error, axis=1)).statistic
    assert training.uncertainty_error_correlation(model, inputs, targets) == pytest.approx(expected)


def test_diverging_rollouts_are_counted_and_left_out():
    dataset = drift_dataset()
    starts = open_loop_starts(dataset, np.arange(len(dataset)), 100)
    result = open_loop_error(constant_delta_model(np.full(OBS, 500.0)), dataset, starts)  # 1e4 after 20 steps
    assert result["diverged"] == starts.size
    variance = dataset.observations.astype(np.float64).var(axis=0)
    expected = [float(np.mean((h * (500.0 - DRIFT.astype(np.float64))) ** 2 / variance)) for h in (1, 5)]
    assert result["normalized_mse"][:2] == pytest.approx(expected, rel=1e-4)
    assert result["normalized_mse"][2:] == [None, None]


def test_holdout_mse_per_dimension_has_the_known_answer_and_matches_the_elite_mse():
    generator = torch.Generator().manual_seed(5)
    inputs = torch.randn(200, OBS + ACT, generator=generator)
    targets = torch.randn(200, OBS + 1, generator=generator) * torch.tensor([1.0, 2.0, 3.0, 0.5])
    model = constant_delta_model(np.zeros(OBS))
    # every member predicts raw [0, 0, 0, 0]: the error per dimension is E[((y - m) / s - (0 - m) / s)^2]
    expected = (targets / model.target_std).square().mean(0)
    per_dimension = holdout_mse_per_dimension(model, inputs, targets)
    assert per_dimension == pytest.approx(expected.tolist(), rel=1e-5)
    with torch.no_grad():
        for weight in model.weights:
            weight.normal_(0, 0.3, generator=generator)
    per_dimension = holdout_mse_per_dimension(model, inputs, targets)
    elites = training.holdout_mse(model, inputs, targets)[: model.elites]
    assert np.mean(per_dimension) == pytest.approx(float(elites.mean()), rel=1e-5)


def test_the_card_is_in_the_metadata_and_in_model_info(capsys):
    dataset = drift_dataset(episodes=6)
    trained = training.load_or_train(dataset, TINY, seed=0, progress=False)
    card = trained.metadata["card"]
    assert len(card["holdout_mse_per_dimension"]) == OBS + 1
    open_loop = card["open_loop"]
    assert open_loop["starts"] > 0 and len(open_loop["normalized_mse"]) == 4
    assert all(value is not None and value >= 0 for value in open_loop["normalized_mse"])
    assert training.load_or_train(dataset, TINY, seed=0, progress=False).metadata["card"] == card
    assert main(["model", "info"]) == 0
    printed = capsys.readouterr().out
    assert "holdout MSE per output dimension" in printed and "ds2" in printed
    outside = open_loop["starts_from_training_rows"]
    assert (
        f"({open_loop['starts']} starts ({outside} of them outside the holdout), {open_loop['diverged']} diverged)"
        in printed
    )
    # 6 episodes of 120 steps: 21 rows of each start a whole 100-step window, 126 in all, fewer than 512; the
    # holdout's own are topped up with every other such row, none twice
    assert open_loop["starts"] == 6 * 21 and 0 < outside < open_loop["starts"]
    assert "h=100" in printed and "Spearman(u, error)" in printed


def test_a_stored_card_is_recomputed_on_the_training_holdout_and_only_for_its_own_data(capsys, tmp_path):
    dataset = drift_dataset(episodes=6)
    trained = training.load_or_train(dataset, TINY, seed=0, progress=False)
    card = trained.metadata["card"]
    path = trained.directory / training.METADATA_FILE
    stale = {
        **trained.metadata,
        "card": {**card, "open_loop": {**card["open_loop"], "normalized_mse": [9.0] * 4}},
    }
    stale["card"]["open_loop"].pop("clipped")  # as a card made before session 28
    training.write_json(path, stale)
    refreshed = training.refresh_card(trained.directory, dataset)
    assert refreshed["card"] == card  # the same holdout split, the same numbers
    stored = training.read_json(path)
    assert stored["card"] == card and {k: v for k, v in stored.items() if k != "card"} == {
        k: v for k, v in trained.metadata.items() if k != "card"
    }
    with pytest.raises(training.P3BenchError, match="trained on data of hash"):
        training.refresh_card(trained.directory, drift_dataset(episodes=6, seed=1))
    assert main(["model", "card", str(tmp_path)]) == 1
    assert "holds no stored model" in capsys.readouterr().err

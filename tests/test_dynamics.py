"""The dynamics ensemble: batched members that are truly independent, raw-unit uncertainties, a training that
recovers known dynamics and noise, elites, resume, cache, failure handling, and termination functions that agree
with the real environments."""

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from p3bench.cli import main
from p3bench.data.build import build_dataset
from p3bench.data.dataset import OfflineDataset
from p3bench.data.registry import load_dataset
from p3bench.dynamics import training
from p3bench.dynamics.config import PRESETS, EnsembleConfig, get_preset
from p3bench.dynamics.ensemble import PREDICTION_BOUND, ProbabilisticEnsemble, live_rows
from p3bench.dynamics.termination import clip_function, termination_function
from p3bench.dynamics.training import (
    list_models,
    load_model,
    load_or_train,
    select_elites,
    train_ensemble,
)
from p3bench.errors import P3BenchError
from p3bench.tasks import get_task

OBS, ACT = 3, 2
TINY = EnsembleConfig(
    members=4, elites=3, hidden_sizes=(32, 32), learning_rate=3e-3, batch_size=128, max_epochs=8
)
A_MATRIX = np.array([[0.1, 0.2, 0.0], [0.0, -0.3, 0.1], [0.2, 0.0, 0.1]], np.float32)
B_MATRIX = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, -0.5]], np.float32)
REWARD_WEIGHTS = np.array([1.0, -1.0, 0.5], np.float32)


@pytest.fixture(autouse=True)
def one_thread():
    """Small networks run faster on one thread, and far faster when another process holds the other core."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def linear_dataset(length=4000, noise=0.1, reward_noise=0.2, scale=1.0, seed=0):
    """s' = s + (A s + B a) * scale + noise, r = (w . s) * scale + noise: dynamics and noise known exactly."""
    rng = np.random.default_rng(seed)
    observations = rng.standard_normal((length, OBS)).astype(np.float32)
    actions = rng.uniform(-1, 1, (length, ACT)).astype(np.float32)
    delta = (observations @ A_MATRIX + actions @ B_MATRIX) * scale
    next_observations = (
        observations + delta + (noise * scale) * rng.standard_normal((length, OBS)).astype(np.float32)
    )
    rewards = (observations @ REWARD_WEIGHTS) * scale + (reward_noise * scale) * rng.standard_normal(length)
    return OfflineDataset(
        observations,
        actions,
        rewards.astype(np.float32),
        next_observations.astype(np.float32),
        np.zeros(length, bool),
        np.zeros(length, bool),
        {"name": "linear-test", "env": "linear"},
    )


def random_model(config=TINY, seed=0):
    model = ProbabilisticEnsemble(OBS, ACT, config, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():  # non-trivial normalization and biases so the test exercises them
        model.input_mean.uniform_(-1, 1)
        model.input_std.uniform_(0.5, 2)
        model.target_mean.uniform_(-1, 1)
        model.target_std.uniform_(0.5, 3)
        for bias in model.biases:
            bias.normal_(0, 0.1)
    return model


def reference_member(model, member, inputs):
    """One member's output computed by hand with plain matrix products."""
    hidden = (inputs - model.input_mean) / model.input_std
    last = len(model.weights) - 1
    for layer, (weight, bias) in enumerate(zip(model.weights, model.biases, strict=True)):
        hidden = hidden @ weight[member] + bias[member, 0]
        if layer < last:
            hidden = hidden * torch.sigmoid(hidden)
    mean, logvar = hidden.split(model.target_dim, dim=-1)
    high, low = model.max_logvar[member, 0], model.min_logvar[member, 0]
    logvar = high - F.softplus(high - logvar)
    logvar = low + F.softplus(logvar - low)
    return mean, logvar


def batch(size=50, seed=1):
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(size, OBS, generator=generator), torch.rand(size, ACT, generator=generator) * 2 - 1


def test_shapes_and_batched_members_equal_a_per_member_reference():
    model = random_model()
    observations, actions = batch()
    inputs = torch.cat([observations, actions], 1)
    mean, logvar = model(inputs)
    assert mean.shape == logvar.shape == (TINY.members, 50, OBS + 1)
    raw_mean, raw_std = model.predict(observations, actions)
    assert raw_mean.shape == raw_std.shape == (TINY.members, 50, OBS + 1)
    assert model.predict(observations, actions, members=[2, 0])[0].shape == (2, 50, OBS + 1)
    for member in range(TINY.members):
        expected_mean, expected_logvar = reference_member(model, member, inputs)
        torch.testing.assert_close(mean[member], expected_mean, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(logvar[member], expected_logvar, rtol=1e-5, atol=1e-5)
        # raw units: the standardized Gaussian mapped through the target statistics
        torch.testing.assert_close(raw_mean[member], expected_mean * model.target_std + model.target_mean)
        torch.testing.assert_close(raw_std[member], torch.exp(0.5 * expected_logvar) * model.target_std)
    # a member subset returns exactly those members
    subset_mean, subset_std = model.predict(observations, actions, members=[2, 0])
    torch.testing.assert_close(subset_mean, raw_mean[[2, 0]])
    torch.testing.assert_close(subset_std, raw_std[[2, 0]])


def test_members_are_independent_in_value_and_gradient():
    model = random_model()
    observations, actions = batch()
    inputs = torch.cat([observations, actions], 1)
    before, _ = model(inputs)
    with torch.no_grad():
        for weight in model.weights:
            weight[1].mul_(3.0)
    after, _ = model(inputs)
    assert not torch.allclose(before[1], after[1])
    torch.testing.assert_close(before[[0, 2, 3]], after[[0, 2, 3]])
    # a loss on member 2 alone reaches only member 2's parameters
    mean, logvar = model(inputs)
    (mean[2].square().sum() + logvar[2].sum()).backward()
    for parameter in [*model.weights, *model.biases, model.max_logvar, model.min_logvar]:
        assert parameter.grad[[0, 1, 3]].abs().max() == 0
        assert parameter.grad[2].abs().max() > 0


def reference_loss(model, inputs, targets):
    """The training loss written plainly, per member, for autograd: the Gaussian NLL of each member's rows
    (mean over rows and dimensions), summed over members, plus the log-variance bound term."""
    target = (targets - model.target_mean) / model.target_std
    loss = model.config.logvar_bound_coefficient * (model.max_logvar.sum() - model.min_logvar.sum())
    for member in range(model.members):
        mean, logvar = reference_member(model, member, inputs[member])
        loss = loss + ((mean - target[member]) ** 2 * torch.exp(-logvar) + logvar).mean()
    return loss


def training_batch(model, rows=37, seed=4):
    generator = torch.Generator().manual_seed(seed)
    inputs = torch.randn(model.members, rows, OBS + ACT, generator=generator)
    targets = 2.0 * torch.randn(model.members, rows, OBS + 1, generator=generator)
    return inputs, targets


def bounded_model(config=TINY):
    """A random model whose log-variance bounds are tight, so that both soft clamps carry gradient."""
    model = random_model(config)
    with torch.no_grad():
        model.max_logvar.uniform_(-0.5, 0.5)
        model.min_logvar.uniform_(-1.5, -0.5)
        model.weights[-1].mul_(8.0)
    return model


def test_explicit_gradients_equal_autograd_on_the_plain_loss():
    """The loss's gradient, plus each layer's L2 weight decay on its weight matrix (Adam's ``weight_decay``)."""
    model = bounded_model(replace(TINY, weight_decay=(1e-2, 0.0, 3e-2)))
    inputs, targets = training_batch(model)
    parameters = [*model.weights, *model.biases, model.max_logvar, model.min_logvar]
    expected = reference_loss(model, inputs, targets)
    expected_gradients = list(torch.autograd.grad(expected, parameters))
    for layer, decay in enumerate((1e-2, 0.0, 3e-2)):
        expected_gradients[layer] = expected_gradients[layer] + decay * model.weights[layer].detach()
    loss = model.loss_and_gradients(inputs, targets)
    assert loss == pytest.approx(float(expected.detach()), rel=1e-5)
    for parameter, gradient in zip(parameters, expected_gradients, strict=True):
        assert gradient.abs().max() > 0
        torch.testing.assert_close(parameter.grad, gradient, rtol=1e-4, atol=1e-6)
    # overwritten, not accumulated: a second call on the same batch gives the same gradients
    model.loss_and_gradients(inputs, targets)
    for parameter, gradient in zip(parameters, expected_gradients, strict=True):
        torch.testing.assert_close(parameter.grad, gradient, rtol=1e-4, atol=1e-6)


def test_bfloat16_training_gradients_stay_within_a_percent_of_the_exact_ones():
    """Mixed precision rounds the products' operands to bfloat16 (8 bits of mantissa, relative 2^-9): the
    gradient of every parameter stays within 2% of the float32 one (measured 0.3-0.7% on the paper preset),
    the loss within 0.1%, and the parameters, their gradients and Adam's state stay float32."""
    exact = bounded_model(replace(TINY, weight_decay=(1e-2, 0.0, 3e-2)))
    low = bounded_model(replace(TINY, weight_decay=(1e-2, 0.0, 3e-2), training_precision="bfloat16"))
    low.load_state_dict(exact.state_dict())
    inputs, targets = training_batch(exact)
    assert low.loss_and_gradients(inputs, targets) == pytest.approx(
        exact.loss_and_gradients(inputs, targets), rel=1e-3
    )
    for mine, reference in zip(low.parameters(), exact.parameters(), strict=True):
        assert mine.dtype == mine.grad.dtype == torch.float32
        relative = float((mine.grad - reference.grad).norm() / reference.grad.norm())
        assert relative < 0.02, (tuple(mine.shape), relative)
    # and the products did run in bfloat16: the weight gradients are not the float32 ones
    assert not any(torch.equal(a.grad, b.grad) for a, b in zip(low.weights, exact.weights, strict=True))
    with pytest.raises(P3BenchError, match="training_precision='float16' is not one of float32, bfloat16"):
        replace(TINY, training_precision="float16")


def test_training_steps_equal_plain_autograd_and_adam():
    config = replace(TINY, weight_decay=(1e-3, 0.0, 2e-3))
    model, reference = bounded_model(config), bounded_model(config)
    reference.load_state_dict(model.state_dict())
    optimizer = training.make_optimizer(model, config)
    groups = [
        {"params": [weight], "weight_decay": decay}
        for weight, decay in zip(reference.weights, config.layer_weight_decay(), strict=True)
    ]
    groups.append({"params": [*reference.biases, reference.max_logvar, reference.min_logvar]})
    plain = torch.optim.Adam(groups, lr=config.learning_rate, foreach=False)
    for step in range(5):
        inputs, targets = training_batch(model, rows=29 + step, seed=10 + step)
        loss = training.training_step(model, optimizer, inputs, targets)
        plain.zero_grad()
        expected = reference_loss(reference, inputs, targets)
        expected.backward()
        plain.step()
        assert loss == pytest.approx(float(expected.detach()), rel=1e-5)
    # Adam divides by sqrt(v): where a gradient element is tiny (cancellation), the float rounding by which the
    # explicit gradient differs from autograd's is amplified up to ~1e-5 in 5 steps (2 of 40 global seeds hit
    # 2.6e-5 with atol 1e-6); 1e-4 is still under 1% of the 5 steps' movement (lr 3e-3 each)
    for name, value in reference.state_dict().items():
        torch.testing.assert_close(model.state_dict()[name], value, rtol=1e-4, atol=1e-4)
    assert not torch.equal(model.weights[0], bounded_model(config).weights[0])


def test_step_matches_predict_and_uses_the_callers_noise():
    model = random_model()
    observations, actions = batch(40)
    choice = torch.randint(0, TINY.elites, (40,), generator=torch.Generator().manual_seed(3))
    noise = torch.randn(40, OBS + 1, generator=torch.Generator().manual_seed(4))
    result = model.step(observations, actions, choice, noise)
    mean, std = model.predict(observations, actions, members=range(TINY.elites))
    rows = torch.arange(40)
    sample = mean[choice, rows] + std[choice, rows] * noise
    torch.testing.assert_close(result.next_observations, observations + sample[:, :OBS], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(result.rewards, sample[:, OBS], rtol=1e-4, atol=1e-4)
    # u = max over elites of ||sigma_i||_2 (Section 4.1), raw units
    torch.testing.assert_close(result.uncertainty, torch.linalg.vector_norm(std, dim=-1).amax(0))
    gaps = (mean[:, None] - mean[None]).norm(dim=-1)  # [elites, elites, B]
    torch.testing.assert_close(result.disagreement, gaps.amax(dim=(0, 1)), rtol=1e-4, atol=1e-5)
    assert result.next_observations.shape == (40, OBS) and result.rewards.shape == (40,)
    assert result.invalid.dtype == torch.bool and not result.invalid.any()
    # the same noise gives the same transition (antithetic pairs share model randomness); other noise does not
    again = model.step(observations, actions, choice, noise)
    torch.testing.assert_close(again.next_observations, result.next_observations)
    other = model.step(observations, actions, choice, -noise)
    assert not torch.allclose(other.next_observations, result.next_observations)
    # the elites only: changing a non-elite member changes nothing in a step
    with torch.no_grad():
        model.weights[-1][TINY.elites :].mul_(5.0)
    torch.testing.assert_close(model.step(observations, actions, choice, noise).rewards, result.rewards)


def test_compacted_live_rows_give_the_same_transitions():
    model = random_model()
    observations, actions = batch(30)
    choice = torch.randint(0, TINY.elites, (30,))
    noise = torch.randn(30, OBS + 1)
    full = model.step(observations, actions, choice, noise)
    live = torch.zeros(30, dtype=torch.bool)
    live[::3] = True
    indices, *compacted = live_rows(live, observations, actions, choice, noise)
    part = model.step(*compacted)
    assert part.rewards.shape == (10,)
    torch.testing.assert_close(part.next_observations, full.next_observations[indices])
    torch.testing.assert_close(part.uncertainty, full.uncertainty[indices])
    # a larger batch after a smaller one (the workspace grows) is still right
    torch.testing.assert_close(model.step(observations, actions, choice, noise).rewards, full.rewards)


def test_invalid_predictions_are_flagged_and_never_propagate():
    model = random_model()
    observations, actions = batch(6)
    observations[1, 0] = float("nan")
    observations[3, 2] = 2 * PREDICTION_BOUND  # an exploded state stays exploded
    actions[4, 0] = float("inf")
    result = model.step(observations, actions, torch.zeros(6, dtype=torch.long), torch.randn(6, OBS + 1))
    assert result.invalid.tolist() == [False, True, False, True, True, False]
    for tensor in (result.next_observations, result.rewards, result.uncertainty, result.disagreement):
        assert torch.isfinite(tensor[~torch.isnan(observations).any(1)]).all()
    assert (result.rewards[result.invalid] == 0).all()
    assert (result.uncertainty[result.invalid] == PREDICTION_BOUND).all()
    torch.testing.assert_close(result.next_observations[3], observations[3])  # the input observation back
    # a diverged network (NaN weights) marks every row invalid, with zero rewards and no NaN anywhere
    with torch.no_grad():
        model.biases[1][0, 0, 0] = float("nan")
    clean, actions = batch(5)
    broken = model.step(clean, actions, torch.zeros(5, dtype=torch.long), torch.randn(5, OBS + 1))
    assert broken.invalid.all() and (broken.rewards == 0).all()
    torch.testing.assert_close(broken.next_observations, clean)
    assert torch.isfinite(broken.uncertainty).all() and torch.isfinite(broken.disagreement).all()


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_training_recovers_known_dynamics_and_noise(precision):
    dataset = linear_dataset()
    config = EnsembleConfig(
        training_precision=precision,
        members=3,
        elites=2,
        hidden_sizes=(64, 64),
        learning_rate=3e-3,
        batch_size=128,
        max_epochs=40,
        patience=8,
    )
    trained = train_ensemble(dataset, config, seed=0, progress=False)
    observations, actions = (
        torch.from_numpy(dataset.observations[:500]),
        torch.from_numpy(dataset.actions[:500]),
    )
    mean, std = trained.model.predict(observations, actions, members=range(config.elites))
    truth = np.concatenate(
        [
            dataset.observations[:500] @ A_MATRIX + dataset.actions[:500] @ B_MATRIX,
            (dataset.observations[:500] @ REWARD_WEIGHTS)[:, None],
        ],
        1,
    )
    error = (mean - torch.from_numpy(truth)).abs().mean(dim=(0, 1))
    true_std = torch.tensor([0.1, 0.1, 0.1, 0.2])
    assert (error < 0.3 * true_std).all(), error
    predicted_std = std.mean(dim=(0, 1))
    assert ((predicted_std / true_std - 1).abs() < 0.15).all(), predicted_std
    metadata = trained.metadata
    assert len(metadata["holdout_mse"]) == 3 and metadata["stopped_by"] in ("early_stopping", "max_epochs")
    assert metadata["holdout_mse"] == sorted(metadata["holdout_mse"]) and metadata["elites"] == [0, 1]
    # holdout MSE in standardized units: close to the noise share of the target variance, far below 1
    assert max(metadata["holdout_mse"]) < 0.1


@pytest.mark.parametrize("fast", [False, True])
def test_bfloat16_training_says_when_this_device_would_emulate_it(monkeypatch, capsys, fast):
    """Without bfloat16 matrix units bfloat16 is emulated (14x slower than float32 on an AMD EPYC here): the
    training says so in one line before its first epoch, and says nothing where the units exist."""
    monkeypatch.setattr(training, "has_fast_bfloat16", lambda device: fast)
    config = replace(TINY, training_precision="bfloat16", max_epochs=1)
    train_ensemble(linear_dataset(300), config, seed=0, progress=False)
    lines = [line for line in capsys.readouterr().err.splitlines() if "bfloat16" in line]
    if fast:
        assert lines == []
    else:
        assert len(lines) == 1 and "no bfloat16 matrix units" in lines[0] and "float32 is faster" in lines[0]


def test_std_is_in_raw_target_units():
    small = train_ensemble(linear_dataset(1500), TINY, seed=0, progress=False).model
    large = train_ensemble(linear_dataset(1500, scale=10.0), TINY, seed=0, progress=False).model
    observations, actions = batch()
    _, std_small = small.predict(observations, actions)
    _, std_large = large.predict(observations, actions)
    torch.testing.assert_close(std_large, 10.0 * std_small, rtol=2e-3, atol=1e-5)
    choice, noise = torch.zeros(50, dtype=torch.long), torch.zeros(50, OBS + 1)
    torch.testing.assert_close(
        large.step(observations, actions, choice, noise).uncertainty,
        10.0 * small.step(observations, actions, choice, noise).uncertainty,
        rtol=2e-3,
        atol=1e-5,
    )


def test_elites_are_the_members_with_lowest_holdout_error(monkeypatch: pytest.MonkeyPatch):
    assert select_elites(torch.tensor([0.3, 0.1, 0.5, 0.2]), 4) == [1, 3, 0, 2]
    original = training.holdout_mse

    def sabotaged(model, inputs, targets):
        # member 0 of training order is made the worst after training: it must not be an elite
        mse = original(model, inputs, targets)
        if not model.training:
            mse = mse.clone()
            mse[0] = 100.0
        return mse

    monkeypatch.setattr(training, "holdout_mse", sabotaged)
    trained = train_ensemble(linear_dataset(1500), TINY, seed=0, progress=False)
    assert trained.metadata["member_order"][-1] == 0
    assert 0 not in trained.metadata["member_order"][: TINY.elites]
    assert trained.metadata["holdout_mse"][-1] == 100.0
    monkeypatch.setattr(training, "holdout_mse", original)
    # the sorted order is real: recomputed holdout MSE, elites first, matches what was recorded
    model = random_model()
    observations, actions = batch()
    before, _ = model.predict(observations, actions)
    model.reorder_members([2, 0, 3, 1])
    after, _ = model.predict(observations, actions)
    torch.testing.assert_close(after, before[[2, 0, 3, 1]])


def test_interrupted_training_resumes_to_the_same_model(monkeypatch: pytest.MonkeyPatch):
    dataset = linear_dataset(1500)
    config = replace(TINY, max_epochs=6, patience=100)
    uninterrupted = train_ensemble(dataset, config, seed=1, progress=False)
    original = training._save_checkpoint
    calls = {"count": 0}

    def interrupted(path, payload):
        original(path, payload)
        calls["count"] += 1
        if calls["count"] == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(training, "_save_checkpoint", interrupted)
    with pytest.raises(KeyboardInterrupt):
        load_or_train(dataset, config, seed=1, progress=False)
    assert [entry.state for entry in list_models()] == ["interrupted"]
    monkeypatch.setattr(training, "_save_checkpoint", original)
    resumed = load_or_train(dataset, config, seed=1, progress=False)
    assert resumed.metadata["resumed_from_epoch"] == [3]
    assert resumed.metadata["epochs"] == 6 and resumed.metadata["stopped_by"] == "max_epochs"
    assert not (resumed.directory / training.CHECKPOINT_FILE).exists()
    for key, value in uninterrupted.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value, rtol=1e-5, atol=1e-6)
    assert [entry.state for entry in list_models()] == ["trained"]


def test_the_holdout_is_capped_and_a_smaller_cap_holds_out_a_subset():
    ratio_only = replace(TINY, max_holdout=None)
    train_rows, holdout_rows = training._split(4000, ratio_only, seed=3)
    assert len(holdout_rows) == 400 and len(train_rows) == 3600
    assert np.union1d(train_rows, holdout_rows).tolist() == list(range(4000))
    _, capped = training._split(4000, replace(TINY, max_holdout=50), seed=3)
    assert len(capped) == 50 and np.isin(capped, holdout_rows).all()
    assert len(training._split(4000, replace(TINY, max_holdout=5000), seed=3)[1]) == 400
    assert PRESETS["paper"].max_holdout == 5000  # MBPO / MOPO's max_logging
    with pytest.raises(P3BenchError, match="max_holdout=0"):
        EnsembleConfig(max_holdout=0)


def test_keys_of_trainings_from_before_max_holdout_and_training_precision_are_unchanged():
    import hashlib
    import json

    def key_without(config, *names):
        fields = config.to_dict()
        for name in names:
            del fields[name]
        payload = {"dataset": "h", "config": fields, "seed": 0, "version": training.TRAINING_VERSION}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()

    old_key = key_without(replace(TINY, max_holdout=None), "max_holdout", "training_precision")
    assert training.model_key("h", replace(TINY, max_holdout=None), 0) == old_key
    assert training.model_key("h", replace(TINY, max_holdout=50), 0) != old_key
    capped = key_without(replace(TINY, max_holdout=50), "training_precision")
    assert training.model_key("h", replace(TINY, max_holdout=50), 0) == capped
    assert training.model_key("h", replace(TINY, max_holdout=50, training_precision="bfloat16"), 0) != capped


def _interrupt_after_epoch_3(
    monkeypatch: pytest.MonkeyPatch, dataset: OfflineDataset, config: EnsembleConfig, seed: int
) -> None:
    """Train until the checkpoint of epoch 3 is written, then stop as a Ctrl-C would."""
    original = training._save_checkpoint

    def interrupted(path, payload):
        original(path, payload)
        if payload["epoch"] == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(training, "_save_checkpoint", interrupted)
    with pytest.raises(KeyboardInterrupt):
        load_or_train(dataset, config, seed=seed, progress=False)
    monkeypatch.setattr(training, "_save_checkpoint", original)


def test_a_training_continues_under_a_smaller_holdout(monkeypatch: pytest.MonkeyPatch):
    dataset = linear_dataset(1500)
    source_config = replace(TINY, max_holdout=None, max_epochs=6, patience=100)
    _interrupt_after_epoch_3(monkeypatch, dataset, source_config, seed=1)
    source = training.model_directory(dataset, source_config, 1)
    config = replace(source_config, max_holdout=50)
    with pytest.raises(P3BenchError, match="differs from this one in learning_rate"):
        training.continue_training_from(source, dataset, replace(config, learning_rate=1e-2), seed=1)
    with pytest.raises(P3BenchError, match="not a training of this dataset at seed 2"):
        training.continue_training_from(source, dataset, config, seed=2)
    with pytest.raises(P3BenchError, match="holds no training checkpoint"):
        training.continue_training_from(source.parent / "missing", dataset, config, seed=1)
    directory = training.continue_training_from(source, dataset, config, seed=1)
    assert directory == training.model_directory(dataset, config, 1) != source
    with pytest.raises(P3BenchError, match="already holds this training"):
        training.continue_training_from(source, dataset, config, seed=1)
    continued = load_or_train(dataset, config, seed=1, progress=False)
    metadata = continued.metadata
    assert metadata["holdout_size"] == 50 and metadata["epochs"] == 6
    assert metadata["continued_from"]["epoch"] == 3 and metadata["continued_from"]["holdout_size"] == 150
    assert metadata["continued_from"]["key"] == training.model_key(dataset.content_hash(), source_config, 1)
    assert len(metadata["history"]) == 6  # the source's three epochs, then this training's three


def test_another_machines_checkpoint_of_this_training_resumes_exactly(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
):
    """A committed (or copied) checkpoint of the same key resumes where it stopped, patience and all, and ends
    with the weights of an uninterrupted training; a finished model is taken as the cached one."""
    dataset = linear_dataset(1500)
    config = replace(TINY, max_epochs=6, patience=100)
    whole = load_or_train(dataset, config, seed=1, progress=False)
    whole_state = {name: value.clone() for name, value in whole.model.state_dict().items()}
    shutil.rmtree(whole.directory)
    _interrupt_after_epoch_3(monkeypatch, dataset, config, seed=1)
    committed = tmp_path / "committed"
    shutil.move(training.model_directory(dataset, config, 1), committed)  # the cache of another machine
    with pytest.raises(P3BenchError, match="not a training of this dataset at seed 2"):
        training.continue_training_from(committed, dataset, config, seed=2)
    directory = training.continue_training_from(committed, dataset, config, seed=1)
    assert directory == training.model_directory(dataset, config, 1)
    resumed = load_or_train(dataset, config, seed=1, progress=False)
    assert resumed.metadata["resumed_from_epoch"] == [3] and resumed.metadata["continued_from"] is None
    # two processes trained it (the interrupted one, then this one): each says which epochs, on what machine
    assert [segment["epochs"] for segment in resumed.metadata["segments"]] == [[0, 3], [3, 6]]
    assert all(segment["machine"]["cpu"] for segment in resumed.metadata["segments"])
    for name, value in resumed.model.state_dict().items():
        assert torch.equal(value, whole_state[name]), name
    finished = tmp_path / "finished"
    shutil.move(directory, finished)
    assert training.continue_training_from(finished, dataset, config, seed=1) == directory
    assert load_or_train(dataset, config, seed=1, progress=False).metadata["key"] == resumed.metadata["key"]
    with pytest.raises(P3BenchError, match="already holds this training"):
        training.continue_training_from(finished, dataset, config, seed=1)
    with pytest.raises(P3BenchError, match="not a training of this dataset at seed 0"):
        training.continue_training_from(finished, dataset, config, seed=0)


def test_a_training_missing_from_the_cache_continues_from_the_model_sources(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys
):
    dataset = linear_dataset(1500)
    config = replace(TINY, max_epochs=6, patience=100)
    _interrupt_after_epoch_3(monkeypatch, dataset, config, seed=1)
    sources = tmp_path / "reports-models"
    sources.mkdir()
    directory = training.model_directory(dataset, config, 1)
    shutil.move(directory, sources / directory.name)
    # the committed folder lists how far its trainings got
    assert main(["model", "info", "--dir", str(sources)]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith(directory.name)]
    cells = row.split()
    assert cells[1] == directory.name.rsplit("-", 1)[0] and cells[2:5] == ["1", "float32", "interrupted"]
    assert cells[6] == "3"  # epochs
    assert "still training" in row and float(cells[5]) > 0  # the elites' best holdout MSE so far
    assert main(["model", "info", "--dir", str(tmp_path / "absent")]) == 1
    assert "is not a directory" in capsys.readouterr().err
    monkeypatch.setenv("P3BENCH_MODEL_SOURCES", f"{tmp_path / 'empty-but-absent'}")
    with pytest.raises(P3BenchError, match="not a directory"):
        load_or_train(dataset, config, seed=1, progress=False)
    assert not directory.exists()  # refused before any work
    monkeypatch.setenv("P3BENCH_MODEL_SOURCES", str(sources))
    resumed = load_or_train(dataset, config, seed=1, progress=False)
    assert resumed.metadata["resumed_from_epoch"] == [3] and resumed.metadata["epochs"] == 6
    assert f"continuing the training in {sources / directory.name}" in capsys.readouterr().err
    assert (sources / directory.name / training.CHECKPOINT_FILE).exists()  # the source is copied, not moved
    # a finished committed model is copied as it is, and said so (not "continuing the training")
    finished = tmp_path / "finished-models"
    shutil.copytree(directory, finished / directory.name)
    shutil.rmtree(directory)
    monkeypatch.setenv("P3BENCH_MODEL_SOURCES", str(finished))
    copied = load_or_train(dataset, config, seed=1, progress=False)
    assert copied.metadata["epochs"] == 6 and copied.metadata["resumed_from_epoch"] == [3]
    assert (
        capsys.readouterr().err.strip() == f"p3bench: using the trained model in {finished / directory.name}"
    )


def test_a_checkpoint_with_one_optimizer_group_per_layer_still_resumes():
    """Checkpoints written when each layer's weight had its own Adam group load into the single group."""
    model = bounded_model()
    groups = [{"params": [weight], "weight_decay": 1e-5} for weight in model.weights]
    groups.append({"params": [*model.biases, model.max_logvar, model.min_logvar], "weight_decay": 0.0})
    old = torch.optim.Adam(groups, lr=1e-3)
    for seed in range(2):
        model.loss_and_gradients(*training_batch(model, seed=seed))
        old.step()
    optimizer = training.make_optimizer(model, TINY)
    optimizer.load_state_dict(training._regrouped(old.state_dict(), optimizer))
    for parameter in training._member_parameters(model):
        for name in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(optimizer.state[parameter][name], old.state[parameter][name])
        assert float(optimizer.state[parameter]["step"]) == 2.0
    smaller = torch.optim.Adam(list(model.weights), lr=1e-3)
    with pytest.raises(ValueError, match="parameters"):
        training._regrouped(smaller.state_dict(), optimizer)


def test_cache_hit_and_metadata(monkeypatch: pytest.MonkeyPatch, p3bench_home: Path):
    dataset = linear_dataset(1500)
    first = load_or_train(dataset, TINY, seed=0, progress=False)
    assert first.directory.parent == p3bench_home / "models"
    metadata = first.metadata
    for key in (
        "holdout_mse",
        "elites",
        "epochs",
        "stopped_by",
        "wall_time_s",
        "dataset_hash",
        "package_versions",
    ):
        assert key in metadata
    assert metadata["dataset_hash"] == dataset.content_hash() and metadata["stopped_by"] == "max_epochs"
    assert -1.0 <= metadata["uncertainty_error_spearman"] <= 1.0
    assert (first.directory / "config.json").exists() and (first.directory / "model.pt").exists()

    def no_training(*args, **kwargs):
        raise AssertionError("a cached model must not be retrained")

    monkeypatch.setattr(training, "train_ensemble", no_training)
    second = load_or_train(dataset, TINY, seed=0, progress=False)
    observations, actions = batch()
    torch.testing.assert_close(
        second.model.predict(observations, actions), first.model.predict(observations, actions)
    )
    assert second.metadata == metadata
    # another seed or config is another cache entry
    assert training.model_directory(dataset, TINY, 1) != first.directory
    assert training.model_directory(dataset, replace(TINY, learning_rate=1e-3), 0) != first.directory
    assert [entry.directory for entry in list_models()] == [first.directory]


def test_dimension_mismatch_is_a_clear_error():
    dataset = linear_dataset(1500)
    trained = load_or_train(dataset, replace(TINY, max_epochs=1), seed=0, progress=False)
    other = OfflineDataset(
        np.zeros((10, 5), np.float32),
        np.zeros((10, ACT), np.float32),
        np.zeros(10, np.float32),
        np.zeros((10, 5), np.float32),
        np.zeros(10, bool),
        np.zeros(10, bool),
    )
    with pytest.raises(P3BenchError, match="observations of size 3") as caught:
        load_model(trained.directory, dataset=other)
    assert caught.value.fix
    with pytest.raises(P3BenchError, match="expects observations of size 3"):
        trained.model.predict(torch.zeros(4, 5), torch.zeros(4, ACT))
    with pytest.raises(P3BenchError, match="no complete dynamics model"):
        load_model(trained.directory.parent / "missing")


def test_configs_and_presets():
    paper = PRESETS["paper"]
    assert (paper.members, paper.elites, paper.hidden_sizes, paper.batch_size) == (7, 5, (200,) * 4, 256)
    assert (paper.learning_rate, paper.weight_decay, paper.holdout_ratio) == (1e-4, 1e-5, 0.1)
    assert paper.layer_weight_decay() == (1e-5,) * 5 and len(PRESETS["lineage"].layer_weight_decay()) == 5
    assert get_preset("quick", max_epochs=3).max_epochs == 3
    assert EnsembleConfig.from_dict(PRESETS["lineage"].to_dict()) == PRESETS["lineage"]
    with pytest.raises(P3BenchError, match="elites"):
        EnsembleConfig(members=3, elites=4)
    with pytest.raises(P3BenchError, match="weight_decay"):
        EnsembleConfig(weight_decay=(1e-5, 1e-5))
    with pytest.raises(P3BenchError, match="Did you mean 'paper'"):
        get_preset("papr")


@pytest.mark.parametrize("env", ["hopper", "walker2d", "halfcheetah"])
def test_termination_functions_agree_with_the_real_environment(env):
    build_dataset(f"{env}-random", size=2000, workers=1)
    dataset = load_dataset(f"{env}-random", size=2000)
    predicted = termination_function(env)(torch.from_numpy(dataset.next_observations).double())
    np.testing.assert_array_equal(predicted.numpy(), dataset.terminals)
    if env != "halfcheetah":
        assert dataset.terminals.sum() > 10  # random rollouts do exercise the check
    nan_row = torch.full((1, dataset.observations.shape[1]), float("nan"))
    assert termination_function(env)(nan_row).all()
    # the observation clip: a real observation is already inside it, an outside one is clipped as the env does
    clip = clip_function(env)
    if env == "halfcheetah":
        assert clip is None
        return
    real = torch.from_numpy(dataset.next_observations)
    torch.testing.assert_close(clip(real), real)
    start = get_task(env).velocity_start
    wild = torch.full((2, real.shape[1]), 50.0)
    wild[1] = -50.0
    expected = wild.clone()
    expected[:, start:] = wild[:, start:].clamp(-10.0, 10.0)
    torch.testing.assert_close(clip(wild), expected)
    assert clip(nan_row).isnan().all()  # a diverged row stays diverged for the termination check


def test_the_committed_trainings_are_readable_trainings_of_the_paper_recipe():
    """``reports/models`` holds trainings other machines continue (README, "Trainings that outlive a machine"):
    each must load, and be the paper preset's recipe (stopping fields aside: a capped copy, such as the one a
    stored bench used, is committed too; and the training precision: the bfloat16 check of README "Mixed
    precision" is committed beside its float32 twin) under its own key."""
    root = Path(__file__).resolve().parents[1] / "reports" / "models"
    entries = list_models(root)
    assert entries, "reports/models lists no training"
    for entry in entries:
        assert entry.metadata, f"{entry.directory.name}: unreadable"
        config = EnsembleConfig.from_dict(entry.metadata["config"])
        stopping = {name: getattr(PRESETS["paper"], name) for name in training.CONTINUABLE_FIELDS}
        stopping["training_precision"] = PRESETS["paper"].training_precision
        assert replace(config, **stopping) == PRESETS["paper"], entry.directory.name
        if entry.state == "trained":
            key = entry.metadata["key"]
        else:
            key = torch.load(entry.directory / training.CHECKPOINT_FILE, weights_only=False)["key"]
        assert entry.directory.name.endswith(f"-{key[:16]}"), entry.directory.name


def test_a_second_process_asking_for_a_training_in_progress_waits_and_loads_it():
    """Two askers of one (dataset, config, seed) on one machine (a sweep's seed-0 estimator ensemble is seed 1's
    model) train it once: the second waits on the training's lock, then loads the first's model."""
    import threading

    from p3bench.common.files import exclusive_lock

    dataset = linear_dataset(600)
    config = replace(TINY, max_epochs=2, patience=100)
    directory = training.model_directory(dataset, config, 0)
    results: list[training.TrainedModel] = []
    with exclusive_lock(directory, "model training"):  # held as a first training would hold it
        waiter = threading.Thread(
            target=lambda: results.append(load_or_train(dataset, config, progress=False))
        )
        waiter.start()
        waiter.join(timeout=1.0)
        assert waiter.is_alive() and not directory.exists()  # waiting, not training beside it
        first = train_ensemble(dataset, config, seed=0, directory=directory, progress=False)
    waiter.join(timeout=60.0)
    assert not waiter.is_alive() and len(results) == 1
    assert results[0].metadata["wall_time_s"] == first.metadata["wall_time_s"]  # loaded, not trained again

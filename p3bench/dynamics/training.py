"""Training the dynamics ensemble on an offline dataset, with checkpoints, resume and a cache (Appendix A.5).

Recipe (Table 3, and the MBPO / MOPO lineage where the paper is silent):

1. hold out ``holdout_ratio`` of the transitions, at most ``max_holdout`` (a seeded permutation's first rows, so
   a smaller cap holds out a subset of a larger one's holdout); inputs ``[s, a]`` and targets
   ``[s' - s, r]`` are standardized with the training split's statistics;
2. each member draws its own bootstrap resample of the training split once, reshuffled every epoch; one epoch
   is one pass of ``ceil(n_train / batch_size)`` minibatches, every member stepping on its own minibatch in the
   same batched product;
3. loss: the Gaussian negative log-likelihood (summed over members, so each member's gradient is the one it
   would get alone) plus ``0.01 * (sum max_logvar - sum min_logvar)``; Adam with L2 weight decay on the
   weight matrices;
4. after every epoch each member's holdout MSE (standardized target units) is measured; a member that improved
   by more than 1% keeps a snapshot of its weights; training stops after ``patience`` epochs without any such
   improvement, or at ``max_epochs`` / ``max_minutes`` (checked between epochs); each member returns to its best
   snapshot;
5. members are sorted by holdout MSE, best first: the elites are the first ``elites`` members.

A finished model lives in ``models_dir()/<dataset name>-<key>/`` (``model.pt``, ``config.json``,
``metadata.json``), where the key hashes the dataset's content hash, the config and the seed. An interrupted
training leaves ``checkpoint.pt`` there (written atomically after every epoch) and the next call resumes from it.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import spearmanr
from tqdm import tqdm

from p3bench import paths
from p3bench.common.checks import check_seed, has_fast_bfloat16
from p3bench.common.files import as_json_values, atomic_path, exclusive_lock, read_json, write_json
from p3bench.common.provenance import machine_record, package_versions
from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.card import model_card, prediction_errors
from p3bench.dynamics.config import EnsembleConfig
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.errors import P3BenchError

#: Bump when a change to the recipe changes what training produces (it is part of the cache key).
TRAINING_VERSION = 1
MODEL_FILE = "model.pt"
CONFIG_FILE = "config.json"
METADATA_FILE = "metadata.json"
CHECKPOINT_FILE = "checkpoint.pt"
#: Rows per chunk when evaluating the holdout split (bounds memory on 1M-transition datasets).
EVALUATION_CHUNK = 8192


@dataclass
class TrainedModel:
    """A trained ensemble with where it is stored and what its training recorded.

    :param metadata: the contents of ``metadata.json`` (see :func:`train_ensemble`).
    """

    model: ProbabilisticEnsemble
    directory: Path | None
    metadata: dict[str, Any]


@dataclass(frozen=True)
class ModelEntry:
    """One cached model for ``p3bench model info``: ``state`` is ``trained`` or ``interrupted``."""

    directory: Path
    state: str
    metadata: dict[str, Any]


def transition_arrays(dataset: OfflineDataset) -> tuple[np.ndarray, np.ndarray]:
    """Inputs ``[s, a]`` and targets ``[s' - s, r]`` of every transition, float32."""
    observations = dataset.observations.astype(np.float32)
    inputs = np.concatenate([observations, dataset.actions.astype(np.float32)], axis=1)
    targets = np.concatenate(
        [
            dataset.next_observations.astype(np.float32) - observations,
            dataset.rewards.astype(np.float32)[:, None],
        ],
        axis=1,
    )
    return inputs, targets


def model_key(dataset_hash: str, config: EnsembleConfig, seed: int) -> str:
    """The cache key of a training: SHA-256 of the dataset content hash, the config, the seed and the recipe."""
    fields = config.to_dict()
    if fields["max_holdout"] is None:  # trainings from before the field existed held out the full ratio
        del fields["max_holdout"]
    if fields["training_precision"] == "float32":  # and trained in float32
        del fields["training_precision"]
    payload = {"dataset": dataset_hash, "config": fields, "seed": seed, "version": TRAINING_VERSION}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def model_directory(dataset: OfflineDataset, config: EnsembleConfig, seed: int) -> Path:
    """Where the model of ``(dataset, config, seed)`` is cached."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(dataset.metadata.get("name", "dataset")))
    return paths.models_dir() / f"{name}-{model_key(dataset.content_hash(), config, seed)[:16]}"


def _check_dimensions(model: ProbabilisticEnsemble, dataset: OfflineDataset, source: Path | str) -> None:
    observation_dim, action_dim = dataset.observations.shape[1], dataset.actions.shape[1]
    if (model.observation_dim, model.action_dim) != (observation_dim, action_dim):
        raise P3BenchError(
            f"The model at {source} was trained for observations of size {model.observation_dim} and actions of "
            f"size {model.action_dim}, but the dataset has {observation_dim} and {action_dim}.",
            "use a model trained on this dataset's environment, or train one with load_or_train.",
        )


def _split(length: int, config: EnsembleConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    holdout = max(1, int(round(config.holdout_ratio * length)))
    if config.max_holdout is not None:
        holdout = min(holdout, config.max_holdout)
    if length - holdout < 2:
        raise P3BenchError(
            f"A dataset of {length} transitions is too small to train a dynamics ensemble.",
            "use a dataset with at least a few hundred transitions.",
        )
    permutation = np.random.default_rng([seed, 1]).permutation(length)
    return np.sort(permutation[holdout:]), np.sort(permutation[:holdout])


def _bootstrap(train_size: int, config: EnsembleConfig, seed: int) -> np.ndarray:
    generator = np.random.default_rng([seed, 2])
    if config.bootstrap:
        return generator.integers(0, train_size, size=(config.members, train_size))
    return np.tile(np.arange(train_size), (config.members, 1))


def make_optimizer(model: ProbabilisticEnsemble, config: EnsembleConfig) -> torch.optim.Adam:
    """Adam (Table 3) over every parameter, in one group and fused (one kernel instead of about ten passes per
    tensor: the same update up to floating-point rounding).

    The L2 weight decay of each layer's weight matrix (biases and logvar bounds undecayed) is not the optimizer's:
    :meth:`ProbabilisticEnsemble.loss_and_gradients` adds ``decay * W`` to ``W``'s gradient, which is what Adam's
    ``weight_decay`` does, so one group serves every layer's decay and the per-group overhead is paid once (the
    decay is the model's ``config``'s, which :func:`train_ensemble` builds from the same config).
    """
    return torch.optim.Adam(_member_parameters(model), lr=config.learning_rate, fused=True)


def _regrouped(saved: dict[str, Any], optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """A saved optimizer state laid out in ``optimizer``'s parameter groups.

    Checkpoints written before :func:`make_optimizer` used one group held one group per layer, over the same
    parameters in the same order; the per-parameter state (keyed by that order) carries over unchanged.
    """
    flat = [index for group in saved["param_groups"] for index in group["params"]]
    groups, start = [], 0
    for group in optimizer.state_dict()["param_groups"]:
        count = len(group["params"])
        groups.append({**group, "params": flat[start : start + count]})
        start += count
    if start != len(flat):
        raise ValueError(f"the checkpoint's optimizer holds {len(flat)} parameters, this one {start}")
    return {"state": saved["state"], "param_groups": groups}


def _member_parameters(model: ProbabilisticEnsemble) -> list[torch.Tensor]:
    return [*model.weights, *model.biases, model.max_logvar, model.min_logvar]


@torch.no_grad()
def holdout_mse(model: ProbabilisticEnsemble, inputs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Every member's mean squared error on ``(inputs, targets)`` in the standardized target units of training.

    :return: ``[members]`` on the model's device.
    """
    total = torch.zeros(model.members, device=model.device, dtype=torch.float64)
    for start in range(0, inputs.shape[0], EVALUATION_CHUNK):
        mean, _ = model(inputs[start : start + EVALUATION_CHUNK])
        error = mean - model.standardize_targets(targets[start : start + EVALUATION_CHUNK])
        total += error.square().sum(dim=(1, 2)).double()
    return (total / (inputs.shape[0] * model.target_dim)).float()


def uncertainty_error_correlation(
    model: ProbabilisticEnsemble, inputs: torch.Tensor, targets: torch.Tensor
) -> float:
    """Spearman rank correlation, over ``(inputs, targets)``, between the uncertainty ``u(s, a)`` of Section 4.1
    (max over the elites of ``||sigma_i||_2``) and the real error ``||mean of the elites' means - truth||_2``,
    both in raw units (:func:`~p3bench.dynamics.card.prediction_errors`). High values mean ``u`` ranks
    transitions by how wrong the model really is."""
    uncertainty, error = prediction_errors(model, inputs, targets)
    return uncertainty_error_spearman(uncertainty, np.linalg.norm(error, axis=1))


def uncertainty_error_spearman(uncertainty: np.ndarray, error: np.ndarray) -> float:
    """Spearman's rho of ``u`` against the error per transition; NaN for fewer than 3 or a constant side."""
    if uncertainty.size < 3 or np.ptp(uncertainty) == 0 or np.ptp(error) == 0:
        return float("nan")
    return float(spearmanr(uncertainty, error).statistic)


def training_step(
    model: ProbabilisticEnsemble,
    optimizer: torch.optim.Optimizer,
    inputs: torch.Tensor,
    targets: torch.Tensor,
) -> float:
    """One Adam step on one minibatch per member; returns the loss.

    The loss is the Gaussian negative log-likelihood (up to a constant) averaged over each member's rows and
    summed over members, so that each member trains as if alone, plus the log-variance bound term; its gradient
    comes from :meth:`ProbabilisticEnsemble.loss_and_gradients` (an explicit backward pass).

    :param inputs: raw ``[members, batch, in]``.
    :param targets: raw ``[members, batch, obs_dim + 1]``.
    """
    loss = model.loss_and_gradients(inputs, targets)
    optimizer.step()
    return loss


def _save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write the per-epoch training checkpoint atomically (a kill mid-write keeps the previous one)."""
    with atomic_path(path) as temporary:
        torch.save(payload, temporary)


def _load_checkpoint(path: Path, key: str) -> dict[str, Any] | None:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # an unreadable checkpoint only costs the epochs it held
        return None
    return payload if payload.get("key") == key else None


def train_ensemble(
    dataset: OfflineDataset,
    config: EnsembleConfig | None = None,
    seed: int = 0,
    device: str | torch.device = "cpu",
    directory: Path | None = None,
    progress: bool = True,
) -> TrainedModel:
    """Train an ensemble on ``dataset`` (see the module docstring for the recipe).

    :param directory: where to checkpoint every epoch and, at the end, store the model; a checkpoint found
        there is resumed. ``None`` trains in memory only.
    :param progress: show a tqdm bar with the holdout MSE.
    :return: the trained model (elites first) and its metadata: ``holdout_mse`` per member, ``elites``,
        ``member_order`` (original index of each sorted member), ``epochs``, ``stopped_by`` (``early_stopping``,
        ``max_epochs`` or ``max_minutes``), ``wall_time_s``, ``dataset_hash``, ``uncertainty_error_spearman``,
        ``history`` (mean holdout MSE and training loss per epoch), ``segments`` (per process that trained it:
        its epochs ``[from, to)``, seconds and machine), ``card`` (the model card of
        :mod:`p3bench.dynamics.card`: holdout MSE per output dimension, open-loop error at h = 1, 5, 25, 100),
        ``package_versions`` and more.
    """
    config = config or EnsembleConfig()
    device = torch.device(device)
    if config.training_precision == "bfloat16" and not has_fast_bfloat16(str(device)):
        print(
            f"p3bench: {device} has no bfloat16 matrix units (AMX, AVX-512 BF16 or a bfloat16 GPU), so bfloat16 "
            "training is emulated and slower than float32 here; --model-precision float32 is faster.",
            file=sys.stderr,
        )
    dataset_hash = dataset.content_hash()
    key = model_key(dataset_hash, config, seed)
    inputs_array, targets_array = transition_arrays(dataset)
    train_rows, holdout_rows = _split(len(dataset), config, seed)
    train_inputs = torch.from_numpy(inputs_array[train_rows]).to(device)
    train_targets = torch.from_numpy(targets_array[train_rows]).to(device)
    holdout_inputs = torch.from_numpy(inputs_array[holdout_rows]).to(device)
    holdout_targets = torch.from_numpy(targets_array[holdout_rows]).to(device)
    bootstrap = _bootstrap(len(train_rows), config, seed)

    torch_generator = torch.Generator().manual_seed(seed)
    model = ProbabilisticEnsemble(
        dataset.observations.shape[1], dataset.actions.shape[1], config, device, generator=torch_generator
    )
    model.set_normalization(train_inputs, train_targets)
    optimizer = make_optimizer(model, config)
    snapshot = [parameter.detach().clone() for parameter in _member_parameters(model)]
    best = torch.full((config.members,), math.inf)
    shuffle = np.random.default_rng([seed, 3])
    epoch, epochs_since_update, elapsed, history, resumed_from = 0, 0, 0.0, [], []
    earlier_segments: list[dict[str, Any]] = []  # the machines of the epochs before this process's
    continued_from: dict[str, Any] | None = None

    checkpoint_path = directory / CHECKPOINT_FILE if directory is not None else None
    if checkpoint_path is not None and checkpoint_path.exists():
        state = _load_checkpoint(checkpoint_path, key)
        if state is not None:
            saved = ProbabilisticEnsemble.from_checkpoint(state["model"], device)
            _check_dimensions(saved, dataset, checkpoint_path)
            model.load_state_dict(saved.state_dict())
            optimizer.load_state_dict(_regrouped(state["optimizer"], optimizer))
            snapshot = [tensor.to(device) for tensor in state["snapshot"]]
            best = state["best"]
            shuffle.bit_generator.state = state["shuffle_state"]
            epoch, epochs_since_update = state["epoch"], state["epochs_since_update"]
            elapsed, history = state["elapsed"], state["history"]
            resumed_from = [*state["resumed_from"], epoch]
            earlier_segments = state.get("segments", [])
            continued_from = state.get("continued_from")

    steps_per_epoch = math.ceil(len(train_rows) / config.batch_size)
    first_epoch, first_elapsed = epoch, elapsed

    def segments() -> list[dict[str, Any]]:
        """Which machine trained which epochs, and for how long: a training may outlive its machine."""
        if epoch == first_epoch:
            return earlier_segments
        mine = {
            "epochs": [first_epoch, epoch],
            "elapsed_s": elapsed - first_elapsed,
            "machine": machine_record(),
        }
        return [*earlier_segments, mine]

    stopped_by = _stop_reason(config, epoch, epochs_since_update, elapsed)
    bar = tqdm(
        total=config.max_epochs,
        initial=epoch,
        desc="train dynamics",
        unit="epoch",
        disable=not progress,
        mininterval=1.0,
    )
    model.train()
    try:
        while stopped_by is None:
            started = time.perf_counter()
            # every member walks its own bootstrap resample in its own order
            order = torch.from_numpy(shuffle.permuted(bootstrap, axis=1)).to(device)
            loss_sum = 0.0
            for step in range(steps_per_epoch):
                batch = order[:, step * config.batch_size : (step + 1) * config.batch_size]
                loss_sum += training_step(model, optimizer, train_inputs[batch], train_targets[batch])
            mse = holdout_mse(model, holdout_inputs, holdout_targets).cpu()
            improved = (best - mse) / best > config.improvement_threshold
            improved |= torch.isinf(best)
            with torch.no_grad():
                for kept, parameter in zip(snapshot, _member_parameters(model), strict=True):
                    kept[improved.to(device)] = parameter.detach()[improved.to(device)]
            best = torch.where(improved, mse, best)
            epochs_since_update = 0 if bool(improved.any()) else epochs_since_update + 1
            epoch += 1
            elapsed += time.perf_counter() - started
            history.append({"holdout_mse": float(mse.mean()), "train_loss": loss_sum / steps_per_epoch})
            bar.update(1)
            bar.set_postfix(holdout_mse=f"{float(mse.mean()):.4f}", best=f"{float(best.min()):.4f}")
            stopped_by = _stop_reason(config, epoch, epochs_since_update, elapsed)
            if checkpoint_path is not None and stopped_by is None:
                _save_checkpoint(
                    checkpoint_path,
                    {
                        "key": key,
                        "seed": seed,
                        "config": config.to_dict(),
                        "continued_from": continued_from,
                        "model": model.checkpoint(),
                        "optimizer": optimizer.state_dict(),
                        "snapshot": [tensor.cpu() for tensor in snapshot],
                        "best": best,
                        "shuffle_state": shuffle.bit_generator.state,
                        "epoch": epoch,
                        "epochs_since_update": epochs_since_update,
                        "elapsed": elapsed,
                        "history": history,
                        "resumed_from": resumed_from,
                        "segments": segments(),
                    },
                )
    finally:
        bar.close()

    model.eval()
    with torch.no_grad():
        for kept, parameter in zip(snapshot, _member_parameters(model), strict=True):
            parameter.copy_(kept)
    final_mse = holdout_mse(model, holdout_inputs, holdout_targets).cpu()
    order = select_elites(final_mse, config.members)
    model.reorder_members(order)
    metadata = {
        "key": key,
        "training_version": TRAINING_VERSION,
        "dataset_name": dataset.metadata.get("name"),
        "dataset_hash": dataset_hash,
        "env": dataset.metadata.get("env"),
        "observation_dim": model.observation_dim,
        "action_dim": model.action_dim,
        "seed": seed,
        "config": config.to_dict(),
        "train_size": len(train_rows),
        "holdout_size": len(holdout_rows),
        "holdout_mse": [float(final_mse[index]) for index in order],
        "elites": list(range(config.elites)),
        "member_order": order,
        "epochs": epoch,
        "stopped_by": stopped_by,
        "wall_time_s": elapsed,
        "resumed_from_epoch": resumed_from,
        "segments": segments(),
        "continued_from": continued_from,
        "uncertainty_error_spearman": uncertainty_error_correlation(model, holdout_inputs, holdout_targets),
        "card": model_card(model, dataset, holdout_rows, holdout_inputs, holdout_targets, seed),
        "history": history,
        "device": str(device),
        "package_versions": package_versions(),
        "machine": machine_record(),  # the finishing machine's GEMM speed rescales wall_time_s (sweep plans)
    }
    metadata = as_json_values(metadata)  # the same plain-JSON values a cache hit reads back
    if directory is not None:
        _store(model, metadata, directory)
    return TrainedModel(model, directory, metadata)


def select_elites(holdout_mse: torch.Tensor, count: int) -> list[int]:
    """Indices of the ``count`` members with the lowest holdout MSE, best first (Appendix A.5)."""
    return torch.argsort(holdout_mse, stable=True)[:count].tolist()


def _stop_reason(config: EnsembleConfig, epoch: int, epochs_since_update: int, elapsed: float) -> str | None:
    if epoch > 0 and epochs_since_update >= config.patience:
        return "early_stopping"
    if config.max_epochs is not None and epoch >= config.max_epochs:
        return "max_epochs"
    if config.max_minutes is not None and elapsed >= 60.0 * config.max_minutes:
        return "max_minutes"
    return None


def _store(model: ProbabilisticEnsemble, metadata: dict[str, Any], directory: Path) -> None:
    # metadata.json is written last: its presence marks a complete model
    with atomic_path(directory / MODEL_FILE) as temporary:
        torch.save(model.checkpoint(), temporary)
    write_json(directory / CONFIG_FILE, model.config.to_dict())
    write_json(directory / METADATA_FILE, metadata)
    (directory / CHECKPOINT_FILE).unlink(missing_ok=True)


def load_model(
    directory: str | Path, device: str | torch.device = "cpu", dataset: OfflineDataset | None = None
) -> TrainedModel:
    """Load a stored model; with ``dataset``, check that its dimensions fit.

    :raises P3BenchError: when the directory holds no complete model, or its dimensions do not fit ``dataset``.
    """
    directory = Path(directory)
    if not (directory / METADATA_FILE).exists() or not (directory / MODEL_FILE).exists():
        raise P3BenchError(
            f"{directory} holds no complete dynamics model.", "train one with load_or_train (or delete it)."
        )
    payload = torch.load(directory / MODEL_FILE, map_location="cpu", weights_only=False)
    model = ProbabilisticEnsemble.from_checkpoint(payload, device)
    if dataset is not None:
        _check_dimensions(model, dataset, directory)
    model.eval()
    return TrainedModel(model, directory, read_json(directory / METADATA_FILE))


def refresh_card(directory: str | Path, dataset: OfflineDataset) -> dict[str, Any]:
    """Recompute a stored model's card (:func:`p3bench.dynamics.card.model_card`) with today's code, on the
    holdout split it was trained with, and store it in its ``metadata.json`` (atomically; nothing else
    changes). For cards made before the card learned something, e.g. before the open-loop rollout applied the
    environment's observation clip (session 28), which overstated how far hopper and walker2d rollouts drift.

    :raises P3BenchError: when ``dataset`` is not the data the model was trained on (its content hash).
    """
    trained = load_model(directory, dataset=dataset)
    meta = dict(trained.metadata)
    if dataset.content_hash() != meta["dataset_hash"]:
        raise P3BenchError(
            f"The model in {trained.directory} was trained on data of hash {meta['dataset_hash'][:12]}, not on "
            f"this {meta['dataset_name']} ({dataset.content_hash()[:12]}).",
            "build the dataset the model was trained on (its generator version and size), or leave the card.",
        )
    config = EnsembleConfig.from_dict(meta["config"])
    _, holdout_rows = _split(len(dataset), config, int(meta["seed"]))
    inputs, targets = transition_arrays(dataset)
    meta["card"] = model_card(
        trained.model,
        dataset,
        holdout_rows,
        torch.from_numpy(inputs[holdout_rows]),
        torch.from_numpy(targets[holdout_rows]),
        int(meta["seed"]),
    )
    write_json(trained.directory / METADATA_FILE, meta)
    return meta


def load_or_train(
    dataset: OfflineDataset,
    config: EnsembleConfig | None = None,
    seed: int = 0,
    device: str | torch.device = "cpu",
    progress: bool = True,
) -> TrainedModel:
    """The cached model of ``(dataset, config, seed)``: loaded when present, else trained (resuming an
    interrupted training) and stored under :func:`p3bench.paths.models_dir`. A training the cache lacks
    entirely is first looked for in :func:`p3bench.paths.model_sources` (a committed checkpoint or model of
    another machine) and, when found, continued exactly from there (:func:`continue_training_from`)."""
    config = config or EnsembleConfig()
    check_seed(seed)
    directory = model_directory(dataset, config, seed)
    # two processes of one machine asking for one training (a sweep's seed-0 estimator ensemble is seed 1's
    # model) would each train it: the second waits for the first and loads its model
    with exclusive_lock(directory, "model training"):
        committed = committed_training(directory)
        if committed is not None:
            # a finished committed model is only copied; an unfinished one is trained on from its checkpoint
            finished = (committed / METADATA_FILE).exists()
            action = "using the trained model in" if finished else "continuing the training in"
            print(f"p3bench: {action} {committed}", file=sys.stderr)
            continue_training_from(committed, dataset, config, seed)
        if (directory / METADATA_FILE).exists():
            return load_model(directory, device, dataset)
        directory.mkdir(parents=True, exist_ok=True)
        return train_ensemble(dataset, config, seed, device, directory, progress)


#: Fields a training may change when it continues another's checkpoint (:func:`continue_training_from`): they
#: decide only which rows are held out and when training stops, not what one epoch does to the weights.
CONTINUABLE_FIELDS = ("max_holdout", "patience", "improvement_threshold", "max_epochs", "max_minutes")


def continue_training_from(
    source: str | Path,
    dataset: OfflineDataset,
    config: EnsembleConfig | None = None,
    seed: int = 0,
) -> Path:
    """Seed the training of ``(dataset, config, seed)`` with the weights and optimizer state of the interrupted
    training in ``source``, which ran the same recipe under other stopping fields (:data:`CONTINUABLE_FIELDS`,
    e.g. a larger holdout). Returns the new model directory; :func:`load_or_train` then resumes it.

    The new holdout must be a subset of the source's holdout, so that early stopping is judged on rows neither
    training ever fitted: with the same seed and ratio, a smaller ``max_holdout`` keeps the first rows of the same
    permutation. The per-member best MSE and the patience counter start afresh on the new holdout; the source's
    key, epoch and config are recorded as ``continued_from`` in the checkpoint and in the final metadata.

    A ``source`` that is this very training (the same key: another machine's cache, or a directory committed
    under ``reports/models/``) is copied as it is: an interrupted one resumes at its epoch with its best MSE and
    patience counter, exactly as it would have on its own machine; a finished one is the cached model. Its key
    hashes the dataset's content, so a checkpoint of other bits (another generator, MuJoCo or CPU kernels) is
    refused here rather than silently trained anew.
    """
    config = config or EnsembleConfig()
    source = Path(source)
    source_path = source / CHECKPOINT_FILE if source.is_dir() else source
    key = model_key(dataset.content_hash(), config, seed)
    directory = model_directory(dataset, config, seed)
    if not source_path.is_file() and (source / METADATA_FILE).is_file() and (source / MODEL_FILE).is_file():
        if read_json(source / METADATA_FILE).get("key") != key:
            raise _not_this_training(source, dataset, seed)
        return _copy_training(source, directory, (MODEL_FILE, CONFIG_FILE, METADATA_FILE))
    if not source_path.is_file():
        raise P3BenchError(
            f"{source} holds no training checkpoint ({CHECKPOINT_FILE}).",
            "pass the directory of an interrupted training (see 'p3bench model info').",
        )
    state = torch.load(source_path, map_location="cpu", weights_only=False)
    if state.get("key") == key:
        return _copy_training(source_path.parent, directory, (CHECKPOINT_FILE,))
    source_config = _source_config(state, dataset, config, seed, source)
    differing = sorted(
        name
        for name, value in config.to_dict().items()
        if source_config.to_dict().get(name) != value and name not in CONTINUABLE_FIELDS
    )
    if differing:
        raise P3BenchError(
            f"The training in {source} differs from this one in {', '.join(differing)}, which change the weights.",
            f"continue only trainings that differ in {', '.join(CONTINUABLE_FIELDS)}; train the others anew.",
        )
    source_key = model_key(dataset.content_hash(), source_config, seed)
    _, old_holdout = _split(len(dataset), source_config, seed)
    _, new_holdout = _split(len(dataset), config, seed)
    if not np.isin(new_holdout, old_holdout).all():
        raise P3BenchError(
            "This training's holdout is not a subset of the source's, so early stopping would be judged on rows "
            "the source trained on.",
            "keep the seed and holdout_ratio, and a max_holdout no larger than the source's holdout.",
        )
    _refuse_existing(directory)
    directory.mkdir(parents=True, exist_ok=True)
    _save_checkpoint(
        directory / CHECKPOINT_FILE,
        {
            **state,
            "key": key,
            "best": torch.full((config.members,), math.inf),
            "epochs_since_update": 0,
            "continued_from": {
                "key": source_key,
                "epoch": state["epoch"],
                "config": source_config.to_dict(),
                "holdout_size": len(old_holdout),
            },
        },
    )
    return directory


def _holds_training(directory: Path) -> bool:
    """A finished model (its metadata) or an unfinished training (its checkpoint) is in ``directory``."""
    return (directory / METADATA_FILE).exists() or (directory / CHECKPOINT_FILE).exists()


def committed_training(directory: Path) -> Path | None:
    """Where :func:`load_or_train` would continue the training of cache ``directory`` from: the directory of the
    same name in one of :func:`p3bench.paths.model_sources` that holds a training (finished or a checkpoint),
    when ``directory`` holds none; else ``None``.

    :raises P3BenchError: ``$P3BENCH_MODEL_SOURCES`` names a missing directory (checked even when the cache
        holds the training, so that a typo is said at once).
    """
    sources = paths.model_sources()
    if _holds_training(directory):
        return None
    return next(
        (source / directory.name for source in sources if _holds_training(source / directory.name)), None
    )


def _refuse_existing(directory: Path) -> None:
    if _holds_training(directory):
        raise P3BenchError(
            f"{directory} already holds this training.", "resume it with 'p3bench model train' instead."
        )


def _copy_training(source: Path, directory: Path, names: tuple[str, ...]) -> Path:
    """Copy this training's files from ``source`` into its cache directory (metadata last: it marks a complete
    model), refusing to overwrite a training already there."""
    if source.resolve() == directory.resolve():
        return directory
    _refuse_existing(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for name in names:
        with atomic_path(directory / name) as temporary:
            shutil.copyfile(source / name, temporary)
    return directory


def _not_this_training(source: Path, dataset: OfflineDataset, seed: int) -> P3BenchError:
    return P3BenchError(
        f"The checkpoint in {source} is not a training of this dataset at seed {seed} with this recipe (this "
        f"dataset's content hash: {dataset.content_hash()[:12]}).",
        "pass the dataset, seed and preset it was trained with; data built under another generator or MuJoCo "
        "have other bits ('p3bench data info' shows the hash).",
    )


def _source_config(
    state: dict[str, Any], dataset: OfflineDataset, config: EnsembleConfig, seed: int, source: Path
) -> EnsembleConfig:
    """The config of the checkpointed training: stored in it, or (checkpoints written before configs were
    stored) ``config`` with the stopping fields at their defaults before :attr:`EnsembleConfig.max_holdout`
    existed, accepted only if it reproduces the checkpoint's key."""
    if state.get("config") is not None:
        candidates = [EnsembleConfig.from_dict(state["config"])]
    else:
        candidates = [
            replace(config, max_holdout=None),
            replace(config, max_holdout=None, max_epochs=None, max_minutes=None),
        ]
    for candidate in candidates:
        if model_key(dataset.content_hash(), candidate, seed) == state.get("key"):
            return candidate
    raise _not_this_training(source, dataset, seed)


def list_models(root: str | Path | None = None) -> list[ModelEntry]:
    """Every model directory under ``root`` (default :func:`p3bench.paths.models_dir`; or a folder of committed
    trainings, such as ``reports/models``): trained ones, with their metadata, and interrupted trainings, with
    :func:`training_progress` as theirs."""
    root = paths.models_dir() if root is None else Path(root)
    entries: list[ModelEntry] = []
    for directory in sorted(root.iterdir()) if root.exists() else []:
        if (directory / METADATA_FILE).exists():
            entries.append(ModelEntry(directory, "trained", read_json(directory / METADATA_FILE)))
        elif (directory / CHECKPOINT_FILE).exists():
            entries.append(
                ModelEntry(directory, "interrupted", training_progress(directory / CHECKPOINT_FILE))
            )
    return entries


def training_progress(path: Path) -> dict[str, Any]:
    """How far an interrupted training got (``{}`` for an unreadable checkpoint): ``seed`` (``None`` in a
    checkpoint written before it was stored), ``epochs``, ``wall_time_s``,
    ``epochs_since_update`` (early stopping comes after ``patience`` of them), the best holdout MSE of the
    members that would be the elites (``elite_best_mse``), the mean holdout MSE of its last epoch and of five
    epochs before, ``config``, ``continued_from`` and ``segments``."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # an unreadable checkpoint is listed, not fatal
        return {}
    config = state.get("config") or {}
    best = sorted(float(value) for value in state["best"])
    history = [epoch["holdout_mse"] for epoch in state["history"]]
    return {
        "seed": state.get("seed"),  # checkpoints before session 41 do not store it
        "epochs": int(state["epoch"]),
        "wall_time_s": float(state["elapsed"]),
        "epochs_since_update": int(state["epochs_since_update"]),
        "elite_best_mse": float(np.mean(best[: config.get("elites", len(best))])),
        "last_holdout_mse": history[-1] if history else None,
        "holdout_mse_5_epochs_before": history[-6] if len(history) > 5 else None,
        "config": config,
        "continued_from": state.get("continued_from"),
        "segments": state.get("segments", []),
    }


def remove_model(directory: str | Path) -> None:
    """Delete a cached model directory (for ``p3bench model`` housekeeping)."""
    shutil.rmtree(directory, ignore_errors=True)

"""Fitted Q Evaluation (FQE, Le et al. 2019) of every policy of a pool: paper Appendix A.4, Algorithm 3.

For each policy pi_i, a critic Q_{phi_i} is fitted by minimizing (Alg. 3 line 6)

    MSE( Q_{phi_i}(s, a),  r + gamma * (1 - terminal) * Q'_{phi'_i}(s', pi_i(s')) )

on minibatches of the dataset, with the target critic moved by ``phi'_i = beta phi'_i + (1 - beta) phi_i``
after every step (line 7), and ``V_hat(pi_i) = E_{s0 ~ D}[Q_{phi_i}(s0, pi_i(s0))]`` over the dataset's
episode starts (line 8). A terminal transition has no successor value; a time-out (time limit, or the end of
collection) is a truncation, so its target bootstraps from ``s'`` like any other step.

Every critic of the pool is one batched network: layer ``l``'s weights are ``[M, in, out]`` and a layer is one
``torch.baddbmm``, and the loss is the *sum* over critics of each critic's own minibatch mean, so each critic
gets exactly the gradient it would get alone (Adam and the target update are elementwise). Each critic draws
its own minibatch of ``batch_size`` transitions, and the next actions ``pi_i(s')`` of all M minibatches come
from one batched policy forward (:meth:`~p3bench.pools.BatchedActor.act_grouped`).

Randomness (initial weights and minibatch indices) is a counter-based hash of ``(seed, critic id, step, ...)``,
computed as tensor operations on the device: critic ``i`` draws the same numbers whether it is trained alone
or among 250 others, on any device, without a Python loop over critics (a test checks the independence).

Choices the paper leaves open (it gives gamma = 0.99 and beta = 0.995 only), stated in :class:`FQEConfig`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from p3bench.common.checks import check_bootstrap_gamma
from p3bench.data.dataset import OfflineDataset
from p3bench.errors import P3BenchError
from p3bench.pools import BatchedActor
from p3bench.tasks import unknown_name_error


@dataclass(frozen=True)
class FQEConfig:
    """FQE's hyperparameters. ``gamma`` and ``beta`` are Algorithm 3's; the rest the paper does not give.

    :param hidden_sizes: the critic MLP's hidden widths, ReLU (DOPE's FQE: MLP(256, 256)).
    :param learning_rate: Adam's step size (DOPE: 3e-4).
    :param batch_size: transitions per minibatch, per critic (DOPE: 256).
    :param steps: K_epoch of Algorithm 3, one minibatch per iteration. A.4 says "hundreds of epochs" find a
        near-optimal policy; we default to 10,000 iterations, 50 time constants ``1 / (1 - beta)`` of the
        target critic, because ``V_hat`` itself is reported and compared (rank correlations), not only its
        argmax, and a few hundred iterations move the target critic through fewer than two Bellman backups.
        On 2 CPU cores a 250-critic MLP(256, 256) step takes about 1 s, so this preset is meant for a GPU
        (see ``tests/benchmarks/test_evaluation_speed.py``); the ``quick`` preset runs on a CPU in minutes.
    :param gamma: discount factor (Alg. 3: 0.99).
    :param beta: target-critic averaging coefficient (Alg. 3: 0.995; DOPE's soft-target tau = 1 - beta).
    :param standardize_inputs: feed the critic ``(s, a)`` standardized by the dataset's mean and std (our
        choice; rewards and Q values stay in raw units, so ``V_hat`` is a discounted return).
    :param value_chunk: initial states per critic per forward when computing ``V_hat`` (memory only).
    :param critic_chunk: critics per forward/backward in a training step (speed only: a chunk's activations
        stay in cache; results do not depend on it).
    """

    hidden_sizes: tuple[int, ...] = (256, 256)
    learning_rate: float = 3e-4
    batch_size: int = 256
    steps: int = 10_000
    gamma: float = 0.99
    beta: float = 0.995
    standardize_inputs: bool = True
    value_chunk: int = 1024
    critic_chunk: int = 16

    def __post_init__(self) -> None:
        check_bootstrap_gamma("FQE", self.gamma)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


#: ``paper``: Algorithm 3's gamma and beta with DOPE's critic and optimizer; ``quick``: a CPU smoke run;
#: ``converged``: the target moved 10x faster than Algorithm 3's (beta 0.95, a time constant of 20 steps, so
#: 10,000 steps are about 500 Bellman backups where beta 0.995 gives 50, too few for gamma 0.99's effective
#: horizon of 100) with Adam 1e-3, chosen on the hopper bench (``reports/ope/README.md``, "session38/"): its
#: V_hat is on the Monte Carlo truth's scale (mean error 37.5 on hopper, 19.0 on walker2d, against 175.6 and
#: 134.5 for ``quick``), which ``paper`` and ``quick`` are not.
FQE_PRESETS: dict[str, FQEConfig] = {
    "paper": FQEConfig(),
    "quick": FQEConfig(hidden_sizes=(64, 64), steps=1_000),
    "converged": FQEConfig(hidden_sizes=(64, 64), steps=10_000, beta=0.95, learning_rate=1e-3),
}


def fqe_config(preset: str = "paper", **overrides: Any) -> FQEConfig:
    """The FQE config of a preset (:data:`FQE_PRESETS`), with field overrides."""
    if preset not in FQE_PRESETS:
        raise unknown_name_error("FQE preset", preset, sorted(FQE_PRESETS))
    return replace(FQE_PRESETS[preset], **overrides)


def critic_step_flops(input_dim: int, hidden_sizes: tuple[int, ...], critics: int, batch: int) -> int:
    """Multiply-add FLOPs of one FQE step's critic products: the target forward, the forward, and the
    backward (two products per layer, one for the first layer, whose input needs no gradient)."""
    sizes = [input_dim, *hidden_sizes, 1]
    layer_macs = [fan_in * fan_out for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True)]
    products = 2 * sum(layer_macs) + 2 * sum(layer_macs) - layer_macs[0]
    return 2 * critics * batch * products


# -- counter-based random numbers ------------------------------------------------------------------------------
_MASK = 0xFFFFFFFF
_SALT_WEIGHTS, _SALT_MINIBATCH = 0x5EED0001, 0x5EED0002


def _mix(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer hash (Wellons' "lowbias32") on int64 tensors holding values in [0, 2^32).

    Products may wrap in int64; masking keeps their exact low 32 bits, which is all the hash uses.
    """
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _MASK
    return x ^ (x >> 16)


def counter_hash(*keys: torch.Tensor | int) -> torch.Tensor:
    """A hash in [0, 2^32) of the broadcast ``keys`` (int64 tensors or ints), one value per element.

    The result lives on the device of the tensor keys (the CPU when all keys are ints).
    """
    device = next((key.device for key in keys if isinstance(key, torch.Tensor)), torch.device("cpu"))
    value: torch.Tensor | None = None
    for key in keys:
        key = torch.as_tensor(key, dtype=torch.int64, device=device) & _MASK
        value = _mix(key ^ 0x9E3779B9) if value is None else _mix(value ^ ((key + 0x9E3779B9) & _MASK))
    if value is None:
        raise ValueError("counter_hash needs at least one key")
    return value


def _uniform(*keys: torch.Tensor | int) -> torch.Tensor:
    """Uniform float32 numbers in [0, 1) from :func:`counter_hash`."""
    return (counter_hash(*keys).to(torch.float64) / 2.0**32).to(torch.float32)


# -- the batched critic ----------------------------------------------------------------------------------------
class BatchedCritic:
    """``M`` MLP critics ``Q(s, a)`` (ReLU hidden layers, linear output), layer weights ``[M, in, out]``.

    Initialization is PyTorch's ``nn.Linear`` default, ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` for weights and
    biases, drawn from :func:`counter_hash` of ``(seed, critic id, layer, element)``.

    :param critic_ids: ``[M]`` the identity of each critic's random numbers (its index in the pool).
    """

    def __init__(
        self,
        input_dim: int,
        hidden_sizes: tuple[int, ...],
        critic_ids: torch.Tensor,
        seed: int,
        device: str | torch.device = "cpu",
    ) -> None:
        self.device = torch.device(device)
        ids = critic_ids.to(self.device, torch.int64)
        sizes = [input_dim, *hidden_sizes, 1]
        self.parameters: list[torch.Tensor] = []
        for layer, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            bound = 1.0 / fan_in**0.5
            elements = torch.arange(fan_in * fan_out + fan_out, device=self.device)
            draws = _uniform(seed, _SALT_WEIGHTS, ids[:, None], layer, elements[None, :])
            values = (draws * 2 - 1) * bound
            weight = values[:, : fan_in * fan_out].reshape(-1, fan_in, fan_out).contiguous()
            bias = values[:, fan_in * fan_out :].reshape(-1, 1, fan_out).contiguous()
            self.parameters += [weight.requires_grad_(True), bias.requires_grad_(True)]

    @staticmethod
    def forward(parameters: list[torch.Tensor], inputs: torch.Tensor) -> torch.Tensor:
        """``Q`` of ``inputs`` ``[M, B, in]`` with the given parameters (the critic's or its target's): ``[M, B]``."""
        hidden = inputs
        last = len(parameters) // 2 - 1
        for layer in range(last + 1):
            hidden = torch.baddbmm(parameters[2 * layer + 1], hidden, parameters[2 * layer])
            if layer < last:
                hidden = torch.relu(hidden)
        return hidden.squeeze(-1)

    def __call__(self, inputs: torch.Tensor) -> torch.Tensor:
        return self.forward(self.parameters, inputs)


@dataclass(frozen=True)
class FQEResult:
    """Algorithm 3's output for every policy.

    :param values: ``[M]`` V_hat(pi_i), the mean over the dataset's initial states of ``Q_i(s0, pi_i(s0))``.
    :param final_loss: ``[M]`` each critic's TD loss, averaged over its last 100 steps (or fewer).
    :param loss_history: ``(step, mean TD loss over critics)`` about 20 times per run.
    :param config: the settings used.
    :param wall_seconds: training plus the value computation.
    :param initial_states: the number of initial states V_hat averages over.
    :param critic: the trained critics (not saved).
    """

    values: np.ndarray
    final_loss: np.ndarray
    loss_history: list[tuple[int, float]]
    config: FQEConfig
    wall_seconds: float
    initial_states: int
    critic: BatchedCritic = field(repr=False)


class _Standardizer:
    """``(s, a)`` to the critic's input: concatenated, standardized by the dataset's statistics."""

    def __init__(self, observations: torch.Tensor, actions: torch.Tensor, enabled: bool) -> None:
        joined = torch.cat([observations, actions], dim=1)
        if enabled:
            self.mean, self.std = joined.mean(0), joined.std(0).clamp_min(1e-6)
        else:
            self.mean, self.std = torch.zeros_like(joined[0]), torch.ones_like(joined[0])
        self.split = observations.shape[1]

    def observations(self, observations: torch.Tensor) -> torch.Tensor:
        return (observations - self.mean[: self.split]) / self.std[: self.split]

    def actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.mean[self.split :]) / self.std[self.split :]

    def __call__(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return (torch.cat([observations, actions], dim=-1) - self.mean) / self.std


def _adam(parameters: list[torch.Tensor], learning_rate: float) -> torch.optim.Optimizer:
    """Adam, fused into one kernel per tensor where this torch build has it (CPU since 2.4, CUDA)."""
    try:
        return torch.optim.Adam(parameters, lr=learning_rate, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(parameters, lr=learning_rate)


class FittedQEvaluation:
    """Algorithm 3's state for every policy of ``actor``: the critics, their targets, Adam and the data.

    :param dataset: the offline data D (the run's dataset: the same data P3 learned from).
    :param actor: the pool's policies; must live on ``device``.
    :param critic_ids: ``[M]`` the random-number identity of each critic (default ``0..M-1``); critic ``i``
        trained alone with id ``i`` equals critic ``i`` trained in the batch.
    """

    def __init__(
        self,
        dataset: OfflineDataset,
        actor: BatchedActor,
        config: FQEConfig,
        device: str | torch.device = "cpu",
        seed: int = 0,
        critic_ids: torch.Tensor | None = None,
    ) -> None:
        self.device = torch.device(device)
        self.actor, self.config, self.seed = actor, config, seed
        count = actor.policy_count
        if count == 0 or len(dataset) == 0:
            raise P3BenchError(
                "FQE needs at least one policy and one transition.", "check the pool and the dataset."
            )
        ids = torch.arange(count) if critic_ids is None else torch.as_tensor(critic_ids)
        observations = torch.as_tensor(dataset.observations, dtype=torch.float32, device=self.device)
        actions = torch.as_tensor(dataset.actions, dtype=torch.float32, device=self.device)
        self.standardize = _Standardizer(observations, actions, config.standardize_inputs)
        # standardized once here rather than per minibatch: only pi(s') is standardized in the loop
        self.inputs = self.standardize(observations, actions)
        self.rewards = torch.as_tensor(dataset.rewards, dtype=torch.float32, device=self.device)
        self.next_observations = torch.as_tensor(
            dataset.next_observations, dtype=torch.float32, device=self.device
        )
        self.standardized_next_observations = self.standardize.observations(self.next_observations)
        # terminal: no successor value; a time-out is a truncation and bootstraps
        self.continues = 1.0 - torch.as_tensor(dataset.terminals, dtype=torch.float32, device=self.device)
        self.initial = torch.as_tensor(dataset.initial_observations, dtype=torch.float32, device=self.device)
        self.critic = BatchedCritic(self.inputs.shape[1], tuple(config.hidden_sizes), ids, seed, self.device)
        self.target = [
            parameter.detach().clone() for parameter in self.critic.parameters
        ]  # line 3: phi' <- phi
        self.optimizer = _adam(self.critic.parameters, config.learning_rate)
        for parameter in self.critic.parameters:  # filled chunk by chunk in :meth:`step`
            parameter.grad = torch.zeros_like(parameter)
        self.ids_column = ids.to(self.device, torch.int64)[:, None]
        self.positions = torch.arange(config.batch_size, device=self.device)[None, :]

    def step(self, iteration: int) -> torch.Tensor:
        """Algorithm 3 lines 5-7 for every critic at once; return the ``[M]`` TD losses (on the device)."""
        config = self.config
        # line 5: every critic samples its own minibatch
        index = counter_hash(self.seed, _SALT_MINIBATCH, self.ids_column, iteration, self.positions)
        index = index % self.rewards.shape[0]
        with torch.no_grad():
            next_actions = self.actor.act_grouped(self.next_observations[index])  # pi_i(s'), critic i's batch
            next_inputs = torch.cat(
                [self.standardized_next_observations[index], self.standardize.actions(next_actions)], dim=-1
            )
        rewards, continues, inputs = self.rewards[index], self.continues[index], self.inputs[index]
        # Critics go through in chunks so that a chunk's activations ([chunk, B, 256] floats) stay in cache:
        # on a CPU the full [M, B, 256] tensors make ReLU and the products memory-bound (measured: the step
        # ran about 1.3x slower unchunked). Each critic's arithmetic is the same either way.
        per_critic = torch.empty(rewards.shape[0], device=self.device)
        chunk = max(1, config.critic_chunk)
        for start in range(0, rewards.shape[0], chunk):
            rows = slice(start, start + chunk)
            with torch.no_grad():
                next_values = BatchedCritic.forward(
                    [target[rows] for target in self.target], next_inputs[rows]
                )
                targets = rewards[rows] + config.gamma * continues[rows] * next_values
            views = [parameter[rows] for parameter in self.critic.parameters]
            losses = ((BatchedCritic.forward(views, inputs[rows]) - targets) ** 2).mean(1)  # line 6
            # the sum keeps each critic's gradient its own; gradients of the views avoid full-size zeros
            gradients = torch.autograd.grad(losses.sum(), views)
            for gradient, parameter in zip(gradients, self.critic.parameters, strict=True):
                parameter.grad[rows].copy_(gradient)
            per_critic[rows] = losses.detach()
        self.optimizer.step()
        with torch.no_grad():  # line 7: phi' = beta phi' + (1 - beta) phi
            for target_parameter, parameter in zip(self.target, self.critic.parameters, strict=True):
                target_parameter.lerp_(parameter, 1.0 - config.beta)
        return per_critic.detach()

    def values(self) -> torch.Tensor:
        """Line 8: ``[M]`` V_hat over the dataset's initial states."""
        return initial_values(
            self.critic, self.actor, self.standardize, self.initial, self.config.value_chunk
        )


def fitted_q_evaluation(
    dataset: OfflineDataset,
    actor: BatchedActor,
    config: FQEConfig = FQE_PRESETS["paper"],
    device: str | torch.device = "cpu",
    seed: int = 0,
    critic_ids: torch.Tensor | None = None,
    progress: bool = True,
) -> FQEResult:
    """Algorithm 3 for every policy of ``actor`` at once (``config.steps`` iterations); see the module docstring.

    Arguments as :class:`FittedQEvaluation`.
    """
    started = time.perf_counter()
    evaluation = FittedQEvaluation(dataset, actor, config, device, seed, critic_ids)
    recent = torch.zeros(actor.policy_count, device=evaluation.device)
    recent_count = 0
    history: list[tuple[int, float]] = []
    log_every = max(1, config.steps // 20)
    description = f"FQE {actor.policy_count} critics"
    with tqdm(range(config.steps), desc=description, unit="step", disable=not progress) as bar:
        for iteration in bar:
            per_critic = evaluation.step(iteration)
            if iteration >= config.steps - 100:
                recent += per_critic
                recent_count += 1
            if (iteration + 1) % log_every == 0:  # the only host synchronization of the loop
                loss = float(per_critic.mean())
                history.append((iteration + 1, loss))
                bar.set_postfix(loss=f"{loss:.4g}", refresh=False)
    values = evaluation.values()
    return FQEResult(
        values=values.cpu().numpy().astype(np.float64),
        final_loss=(recent / max(recent_count, 1)).cpu().numpy().astype(np.float64),
        loss_history=history,
        config=config,
        wall_seconds=time.perf_counter() - started,
        initial_states=int(evaluation.initial.shape[0]),
        critic=evaluation.critic,
    )


@torch.no_grad()
def initial_values(
    critic: BatchedCritic,
    actor: BatchedActor,
    standardize: _Standardizer,
    initial: torch.Tensor,
    chunk: int,
) -> torch.Tensor:
    """Alg. 3 line 8: ``[M]`` mean over the initial states ``[S, d]`` of ``Q_i(s0, pi_i(s0))``, in chunks."""
    count = actor.policy_count
    total = torch.zeros(count, dtype=torch.float64, device=initial.device)
    for start in range(0, initial.shape[0], chunk):  # a loop over chunks of states, not over policies
        states = initial[start : start + chunk].expand(count, -1, -1)
        total += critic(standardize(states, actor.act_grouped(states))).sum(1, dtype=torch.float64)
    return total / initial.shape[0]

"""Least-squares policy evaluation (LSTD-Q, Lagoudakis and Parr 2003) of every policy of a pool at once.

FQE (Algorithm 3) approaches the fixed point of the Bellman operator one target-network move at a time: with
gamma = 0.99 and beta = 0.995 that is about one backup per 200 steps, so 10,000 steps reach ~40% of an
effective horizon of 100 (issue 14 measured V_hat in the tens for values in the hundreds). LSTD-Q solves the
same fixed point in closed form on fixed features ``phi(s, a)``: for policy ``pi_i``,

    A_i w_i = b,   A_i = (1/n) sum_t phi(s_t, a_t) [phi(s_t, a_t) - gamma c_t phi(s'_t, pi_i(s'_t))]^T + lambda I,
                   b   = (1/n) sum_t phi(s_t, a_t) r_t,

with ``c_t = 0`` at a termination (no successor value) and 1 otherwise (a time-out bootstraps, as in FQE), and
``V_hat(pi_i) = mean_{s0 in D} phi(s0, pi_i(s0)) . w_i`` over the dataset's episode starts, as FQE's line 8.

Features are random Fourier features of the standardized ``[s, a]`` (Rahimi and Recht 2007),
``sqrt(2 / d) cos(x W + u)`` with ``W ~ N(0, 1 / bandwidth^2)`` and ``u ~ U(0, 2 pi)``, plus a constant.
The work is batched: ``Phi^T Phi`` and ``b`` once; then, per chunk of policies and of transitions, one batched
policy forward for ``pi_i(s')``, one feature map and one GEMM ``[d, rows] x [rows, m d]``, and per policy chunk
one batched ``torch.linalg.solve``. Cost per policy: about ``2 n d^2`` FLOPs (:func:`lstdq_flops`).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from p3bench.common.checks import check_bootstrap_gamma
from p3bench.data.dataset import OfflineDataset
from p3bench.errors import P3BenchError
from p3bench.evaluation.metrics import plausible_range
from p3bench.pools import BatchedActor
from p3bench.tasks import unknown_name_error


@dataclass(frozen=True)
class LSTDQConfig:
    """LSTD-Q's settings (chosen by measurement on ``p3bench ope-check``; see the README's selection section).

    :param features: random Fourier features ``d`` (a constant feature is added).
    :param bandwidth: the kernel width in standardized input units, as a multiple of ``sqrt(input dim)`` (the
        typical distance between two standardized inputs grows with it): ``W ~ N(0, 1 / (bandwidth^2 dim))``.
    :param repeats: independent feature draws whose ``V_hat`` are averaged (less variance from the draw).
    :param clip_to_reward_bounds: clip each ``Q_i(s0, pi_i(s0))`` into ``[min r, max r] / (1 - gamma)`` of the
        data, where every policy's true value lies: a linear fit extrapolates without bound on actions the data
        never took (the bench measured -861 for a true 171).
    :param ridge: ``lambda``, relative to the mean diagonal of ``Phi^T Phi / n`` (keeps ``A_i`` invertible
        where the data do not excite a feature).
    :param transitions: transitions used (a seeded subsample; ``None``: all).
    :param gamma: discount (Algorithm 3's 0.99, so LSTD-Q and FQE estimate the same quantity).
    :param policy_chunk: policies per batched product (memory: ``policy_chunk * row_chunk * d`` floats).
    :param row_chunk: transitions per batched product.
    """

    features: int = 1024
    bandwidth: float = 2.0
    repeats: int = 1
    clip_to_reward_bounds: bool = True
    ridge: float = 1e-3
    transitions: int | None = 200_000
    gamma: float = 0.99
    policy_chunk: int = 4
    row_chunk: int = 8192

    def __post_init__(self) -> None:
        check_bootstrap_gamma("LSTD-Q", self.gamma)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


LSTDQ_PRESETS: dict[str, LSTDQConfig] = {
    "default": LSTDQConfig(),
    "quick": LSTDQConfig(features=256, transitions=50_000),
}


def lstdq_config(preset: str = "default", **overrides: Any) -> LSTDQConfig:
    """The LSTD-Q config of a preset (:data:`LSTDQ_PRESETS`), with field overrides."""
    if preset not in LSTDQ_PRESETS:
        raise unknown_name_error("LSTD-Q preset", preset, sorted(LSTDQ_PRESETS))
    return replace(LSTDQ_PRESETS[preset], **overrides)


def lstdq_flops(rows: int, input_dim: int, features: int, policies: int) -> int:
    """Multiply-add FLOPs of the products: ``Phi^T Phi`` once, and per policy its next-state features and
    ``Phi^T Phi'_i`` (the solve, ``d^3 / 3`` per policy, is included; the policy forward is not)."""
    d = features + 1
    shared = 2 * rows * d * d + 2 * rows * input_dim * features
    per_policy = 2 * rows * d * d + 2 * rows * input_dim * features + 2 * d**3 // 3
    return shared + policies * per_policy


class RandomFourierFeatures:
    """``phi(s, a) = [sqrt(2 / d) cos(x W + u), 1]`` of ``x``, the standardized ``[s, a]``.

    :param mean: ``[in]`` the dataset's mean of ``[s, a]``.
    :param std: ``[in]`` its standard deviation.
    """

    def __init__(
        self, mean: torch.Tensor, std: torch.Tensor, features: int, bandwidth: float, seed: int
    ) -> None:
        generator = torch.Generator().manual_seed(seed)
        self.mean, self.std = mean, std.clamp_min(1e-6)
        device = mean.device
        width = bandwidth * math.sqrt(mean.shape[0])
        self.weights = (torch.randn(mean.shape[0], features, generator=generator) / width).to(device)
        self.phases = (torch.rand(features, generator=generator) * 2 * math.pi).to(device)
        self.scale = math.sqrt(2.0 / features)

    @property
    def size(self) -> int:
        return self.weights.shape[1] + 1

    def __call__(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        inputs = (torch.cat([observations, actions], dim=-1) - self.mean) / self.std
        features = torch.cos(inputs @ self.weights + self.phases) * self.scale
        return torch.cat([features, torch.ones_like(features[..., :1])], dim=-1)


@dataclass(frozen=True)
class LSTDQResult:
    """:param values: ``[M]`` V_hat; :param flops: the products' FLOPs (:func:`lstdq_flops`)."""

    values: np.ndarray
    config: LSTDQConfig
    wall_seconds: float
    flops: int
    transitions: int
    initial_states: int


def lstdq_values(
    dataset: OfflineDataset,
    actor: BatchedActor,
    config: LSTDQConfig = LSTDQ_PRESETS["default"],
    seed: int = 0,
    progress: bool = True,
    features: Any = None,
) -> LSTDQResult:
    """V_hat of every policy of ``actor`` by LSTD-Q (module docstring), on ``actor.device``: the mean over
    ``config.repeats`` independent draws of the random features (the transitions' subsample is shared).

    :param features: a feature map ``(observations, actions) -> [..., d]`` to use instead of random Fourier
        features (the tests use an exact tabular one; ``repeats`` is then 1).
    """
    started = time.perf_counter()
    draws = [
        _lstdq_once(dataset, actor, config, seed, repeat, progress, features)
        for repeat in range(1 if features is not None else max(1, config.repeats))
    ]
    return LSTDQResult(
        values=np.mean([draw.values for draw in draws], axis=0),
        config=config,
        wall_seconds=time.perf_counter() - started,
        flops=sum(draw.flops for draw in draws),
        transitions=draws[0].transitions,
        initial_states=draws[0].initial_states,
    )


@torch.no_grad()
def _lstdq_once(
    dataset: OfflineDataset,
    actor: BatchedActor,
    config: LSTDQConfig,
    seed: int,
    repeat: int,
    progress: bool,
    features: Any,
) -> LSTDQResult:
    """One feature draw (``repeat``) of :func:`lstdq_values`."""
    started = time.perf_counter()
    device = actor.device
    count = actor.policy_count
    if count == 0 or len(dataset) == 0:
        raise P3BenchError(
            "LSTD-Q needs at least one policy and one transition.", "check the pool and the data."
        )
    rows = np.arange(len(dataset))
    if config.transitions is not None and config.transitions < len(dataset):
        rows = np.sort(
            np.random.default_rng([seed, 0x15D]).choice(len(dataset), config.transitions, replace=False)
        )

    def tensor(array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array[rows], dtype=torch.float32, device=device)

    observations, actions = tensor(dataset.observations), tensor(dataset.actions)
    next_observations, rewards = tensor(dataset.next_observations), tensor(dataset.rewards)
    continues = 1.0 - tensor(dataset.terminals.astype(np.float32))
    initial = torch.as_tensor(dataset.initial_observations, dtype=torch.float32, device=device)
    if features is None:
        joined = torch.cat([observations, actions], dim=1)
        features = RandomFourierFeatures(
            joined.mean(0), joined.std(0), config.features, config.bandwidth, seed * 1009 + repeat
        )
    n = observations.shape[0]
    bounds = plausible_range(rewards, config.gamma)
    phi = features(observations, actions)  # [n, d], shared by every policy
    d = phi.shape[1]
    # products in float32 (the GEMMs), sums and the solve in float64: A_i can be ill-conditioned
    gram = (phi.T @ phi).double() / n
    b = (phi.T @ rewards).double() / n
    ridge = (
        config.ridge * float(torch.diagonal(gram).mean()) * torch.eye(d, dtype=torch.float64, device=device)
    )
    values = torch.empty(count, dtype=torch.float64)
    chunks = range(0, count, max(1, config.policy_chunk))
    for start in tqdm(chunks, desc=f"LSTD-Q {count} policies", unit="chunk", disable=not progress):
        policies = slice(start, min(start + config.policy_chunk, count))
        m = policies.stop - policies.start
        cross = torch.zeros(m, d, d, dtype=torch.float64, device=device)
        for first in range(0, n, config.row_chunk):
            block = slice(first, first + config.row_chunk)
            states = next_observations[block].expand(m, -1, -1)
            next_actions = _act(actor, policies, states)  # pi_i(s'), one forward for the chunk
            successor = features(states, next_actions) * continues[block, None]  # [m, rows, d]
            # one GEMM [d, rows] x [rows, m d] for the whole chunk (faster than m products of [rows, d])
            product = phi[block].T @ successor.transpose(0, 1).reshape(successor.shape[1], m * d)
            cross += product.reshape(d, m, d).transpose(0, 1)
        system = gram - config.gamma * cross / n + ridge  # [m, d, d]
        # one 2-D solve per policy: torch 2.13's batched CPU solve fails in MKL's DLASWP with more than one
        # thread ("Parameter 6 was incorrect"); m is a chunk of a few policies, so the loop costs nothing
        weights = torch.stack([torch.linalg.solve(system[i], b) for i in range(m)]).float()  # [m, d]
        starts = initial.expand(m, -1, -1)
        start_features = features(starts, _act(actor, policies, starts))  # [m, S, d]
        start_values = (start_features @ weights.unsqueeze(-1)).squeeze(-1)  # [m, S]: Q_i(s0, pi_i(s0))
        if config.clip_to_reward_bounds:  # a fixed point lies in [min r, max r] / (1 - gamma)
            start_values = start_values.clamp(bounds[0], bounds[1])
        values[policies] = start_values.mean(1).double().cpu()
    return LSTDQResult(
        values=values.numpy(),
        config=config,
        wall_seconds=time.perf_counter() - started,
        flops=lstdq_flops(n, observations.shape[1] + actions.shape[1], d - 1, count),
        transitions=n,
        initial_states=int(initial.shape[0]),
    )


def _act(actor: BatchedActor, policies: slice, states: torch.Tensor) -> torch.Tensor:
    """``[m, rows, a]`` actions of policies ``policies`` on their rows of ``states`` ``[m, rows, s]``."""
    if policies.start == 0 and policies.stop == actor.policy_count:
        return actor.act_grouped(states)
    m, rows = states.shape[0], states.shape[1]
    index = torch.arange(policies.start, policies.stop, device=states.device).repeat_interleave(rows)
    return actor.act(index, states.reshape(m * rows, -1)).reshape(m, rows, -1)

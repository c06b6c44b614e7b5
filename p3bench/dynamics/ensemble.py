"""The probabilistic dynamics ensemble of paper Section 4.1 and Appendix A.5.

``N`` Gaussian MLPs (Table 3: 7 members of 4 x 200 Swish layers) map a standardized ``(s, a)`` to the mean and
log-variance of ``[s' - s, r]``. Every member is computed in the same pass: a layer's weights are one tensor
``[members, in, out]`` and a layer is one ``torch.baddbmm``; no Python loop runs over members. The mean and
log-variance heads share one output product (``[members, hidden, 2 * (obs_dim + 1)]``).

Conventions (those of MOPO, Yu et al. 2020):

- inputs are standardized with the training split's mean and std (buffers, saved with the weights);
- the network fits standardized targets when ``standardize_targets`` is set, but every mean and std that
  :meth:`ProbabilisticEnsemble.predict` and :meth:`ProbabilisticEnsemble.step` return is in raw target units;
- the log-variance is softly clamped between learned per-member bounds ``min_logvar`` / ``max_logvar``
  (softplus), which the training loss keeps tight with ``0.01 * (sum max_logvar - sum min_logvar)``;
- after training the members are sorted by holdout MSE, best first, so the elites are members ``0..K-1`` and the
  rollout path reads them as views, without copying weights.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from p3bench.dynamics.config import EnsembleConfig
from p3bench.errors import P3BenchError

#: A predicted next observation, reward, uncertainty or disagreement whose magnitude exceeds this (or is not
#: finite) marks its trajectory ``invalid``. MuJoCo locomotion observations stay far below it (Hopper's health
#: check already ends episodes at |value| >= 100), so only a diverging model reaches it.
PREDICTION_BOUND = 1e4

#: Initial values of the log-variance bounds, in standardized target units (MBPO / MOPO).
INITIAL_MAX_LOGVAR = 0.5
INITIAL_MIN_LOGVAR = -10.0


@dataclass(frozen=True)
class StepResult:
    """One model step of ``B`` live trajectories (all tensors on the ensemble's device).

    :param next_observations: ``[B, obs_dim]``, observation plus the sampled delta; an invalid row holds its input
        observation unchanged.
    :param rewards: ``[B]``, the sampled reward (0 on invalid rows).
    :param uncertainty: ``[B]``, ``u(s, a) = max_i ||sigma_i(s, a)||_2`` over the elites, in raw units
        (Section 4.1); :data:`PREDICTION_BOUND` on invalid rows.
    :param disagreement: ``[B]``, ``max_{i<j} ||mu_i(s, a) - mu_j(s, a)||_2`` over pairs of elites, in raw units
        (MOReL's halting statistic; 0 with a single elite); :data:`PREDICTION_BOUND` on invalid rows.
    :param invalid: ``[B]`` bool, the prediction was not finite or exceeded :data:`PREDICTION_BOUND`; the caller
        must terminate these trajectories.
    """

    next_observations: torch.Tensor
    rewards: torch.Tensor
    uncertainty: torch.Tensor
    disagreement: torch.Tensor
    invalid: torch.Tensor


#: :attr:`EnsembleConfig.training_precision` -> the dtype of the training step's products
TRAINING_DTYPES: dict[str, torch.dtype] = {"float32": torch.float32, "bfloat16": torch.bfloat16}


@dataclass
class _TrainingWorkspace:
    """A training step's preallocated buffers (:meth:`ProbabilisticEnsemble.loss_and_gradients`):
    pre-activations, activations and the output layer in the training dtype; ``head`` is the output layer in
    float32 (the same tensor as ``output`` in float32 training); ``weights`` and ``weight_grads`` are the
    step's low-precision weight copies and weight gradients (``None`` in float32 training)."""

    pre: list[torch.Tensor]
    post: list[torch.Tensor]
    output: torch.Tensor
    head: torch.Tensor
    weights: list[torch.Tensor] | None
    weight_grads: list[torch.Tensor] | None


def live_rows(live: torch.Tensor, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Compact a batch to its live trajectories before a model step, so terminated ones cost nothing.

    :param live: ``[B]`` bool mask of trajectories still running.
    :param tensors: tensors whose first dimension is ``B`` (observations, actions, elite choices, noise).
    :return: ``(indices, *compacted)``: the live row indices (to scatter results back with
        ``full[indices] = result``) followed by each tensor restricted to those rows.
    """
    indices = torch.nonzero(live, as_tuple=False).squeeze(1)
    return (indices, *(tensor.index_select(0, indices) for tensor in tensors))


def _truncated_normal_(tensor: torch.Tensor, std: float, generator: torch.Generator | None) -> None:
    # MBPO's initialization: a normal truncated at two standard deviations, std 1 / (2 sqrt(fan_in))
    with torch.no_grad():
        tensor.normal_(0.0, 1.0, generator=generator).fmod_(2.0).mul_(std)


class ProbabilisticEnsemble(nn.Module):
    """A bootstrap ensemble of Gaussian MLPs over ``[delta observation, reward]`` (Section 4.1, Table 3).

    :param observation_dim: size of the observation vector.
    :param action_dim: size of the action vector.
    :param config: architecture (members, elites, hidden sizes); the training fields are not used here.
    :param device: where parameters, buffers and every returned tensor live.
    :param generator: random generator for the initial weights (seeded training passes one).
    :param prediction_bound: magnitude beyond which a prediction counts as exploded (:data:`PREDICTION_BOUND`).
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        config: EnsembleConfig | None = None,
        device: str | torch.device = "cpu",
        generator: torch.Generator | None = None,
        prediction_bound: float = PREDICTION_BOUND,
    ) -> None:
        super().__init__()
        self.config = config or EnsembleConfig()
        self.observation_dim = int(observation_dim)
        self.action_dim = int(action_dim)
        self.input_dim = self.observation_dim + self.action_dim
        self.target_dim = self.observation_dim + 1
        self.members = self.config.members
        self.elites = self.config.elites
        self.prediction_bound = float(prediction_bound)
        members, device = self.members, torch.device(device)
        widths = (self.input_dim, *self.config.hidden_sizes, 2 * self.target_dim)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:], strict=True):
            weight = torch.empty(members, fan_in, fan_out)
            _truncated_normal_(weight, 1.0 / (2.0 * math.sqrt(fan_in)), generator)
            self.weights.append(nn.Parameter(weight.to(device)))
            self.biases.append(nn.Parameter(torch.zeros(members, 1, fan_out, device=device)))
        # one pair of bounds per member keeps the members fully independent models
        self.max_logvar = nn.Parameter(
            torch.full((members, 1, self.target_dim), INITIAL_MAX_LOGVAR, device=device)
        )
        self.min_logvar = nn.Parameter(
            torch.full((members, 1, self.target_dim), INITIAL_MIN_LOGVAR, device=device)
        )
        self.register_buffer("input_mean", torch.zeros(self.input_dim, device=device))
        self.register_buffer("input_std", torch.ones(self.input_dim, device=device))
        self.register_buffer("target_mean", torch.zeros(self.target_dim, device=device))
        self.register_buffer("target_std", torch.ones(self.target_dim, device=device))
        self._folded_key: tuple[tuple[int, int], ...] | None = None
        self._folded: tuple[torch.Tensor, torch.Tensor] | None = None
        self._workspace: list[torch.Tensor] = []
        self._workspace_rows = 0
        self._training_key: tuple[int, int, str, str] | None = None
        self._training_buffers: _TrainingWorkspace | None = None

    @property
    def device(self) -> torch.device:
        return self.weights[0].device

    # ----------------------------------------------------------------------------------------------- setup
    def set_normalization(self, inputs: torch.Tensor, targets: torch.Tensor) -> None:
        """Store the mean and std of the training split's inputs ``[s, a]`` and targets ``[s' - s, r]``.

        A feature with (near) zero spread keeps std 1, so that standardization never divides by zero.
        """

        def spread(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            mean = values.mean(0)
            std = values.std(0, unbiased=False)
            return mean, torch.where(std < 1e-6, torch.ones_like(std), std)

        with torch.no_grad():
            mean, std = spread(inputs.to(self.device, torch.float32))
            self.input_mean.copy_(mean)
            self.input_std.copy_(std)
            if self.config.standardize_targets:
                mean, std = spread(targets.to(self.device, torch.float32))
                self.target_mean.copy_(mean)
                self.target_std.copy_(std)

    def reorder_members(self, order: Sequence[int]) -> None:
        """Permute the members in place (``order[k]`` becomes member ``k``); used to put the elites first."""
        index = torch.as_tensor(list(order), dtype=torch.long, device=self.device)
        if sorted(index.tolist()) != list(range(self.members)):
            raise ValueError(f"order {list(order)} is not a permutation of {self.members} members")
        with torch.no_grad():
            for parameter in (*self.weights, *self.biases, self.max_logvar, self.min_logvar):
                parameter.copy_(parameter.index_select(0, index))

    def with_elites(self, members: Sequence[int]) -> ProbabilisticEnsemble:
        """A copy whose elites, the members that :meth:`step` samples, are ``members`` (in that order; the
        others follow). ``with_elites(range(model.elites, model.members))`` steps only the members past the
        elites, which no rollout of a learner on this model ever sampled (the model-based estimator's
        ``members="non-elites"``)."""
        chosen = [int(member) for member in members]
        if not chosen or len(set(chosen)) != len(chosen) or not all(0 <= m < self.members for m in chosen):
            raise ValueError(f"members {chosen} are not distinct indices below {self.members}")
        payload = self.checkpoint()
        payload["config"] = {**payload["config"], "elites": len(chosen)}
        copy = type(self).from_checkpoint(payload, device=self.device)
        copy.reorder_members([*chosen, *(m for m in range(self.members) if m not in chosen)])
        return copy

    # -------------------------------------------------------------------------------------------- training
    def _network(
        self, hidden: torch.Tensor, weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor]
    ) -> torch.Tensor:
        """Standardized inputs ``[M, B, in]`` (or ``[B, in]``, shared) to the raw output layer ``[M, B, 2T]``."""
        if hidden.dim() == 2:
            hidden = hidden.unsqueeze(0).expand(weights[0].shape[0], -1, -1)
        last = len(weights) - 1
        for layer, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
            hidden = torch.baddbmm(bias, hidden, weight)
            if layer < last:
                hidden = F.silu(hidden)
        return hidden

    def _bounded_logvar(self, logvar: torch.Tensor, members: torch.Tensor | slice) -> torch.Tensor:
        # soft clamp (MBPO / MOPO): smooth, so the bounds themselves receive gradients
        max_logvar, min_logvar = self.max_logvar[members], self.min_logvar[members]
        logvar = max_logvar - F.softplus(max_logvar - logvar)
        return min_logvar + F.softplus(logvar - min_logvar)

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member's Gaussian, in the space the loss is computed in (for training).

        :param inputs: raw ``[s, a]``, ``[B, in]`` (the same rows for every member) or ``[members, B, in]``
            (one minibatch per member, as bootstrap training feeds them).
        :return: ``(mean, logvar)``, each ``[members, B, obs_dim + 1]``, in *standardized* target units (raw when
            ``standardize_targets`` is off); use :meth:`predict` for raw means and stds.
        """
        standardized = (inputs - self.input_mean) / self.input_std
        output = self._network(standardized, list(self.weights), list(self.biases))
        mean, logvar = output.split(self.target_dim, dim=-1)
        return mean, self._bounded_logvar(logvar, slice(None))

    def _training_workspace(self, batch: int) -> _TrainingWorkspace:
        """Preallocated buffers of a training step on ``batch`` rows per member, feature-major
        (``[members, width, batch]``), reused across steps (fresh activations every step cost page faults and
        cache misses); in the training precision's dtype, plus float32 copies where that is not float32."""
        dtype = TRAINING_DTYPES[self.config.training_precision]
        key = (self.members, batch, str(self.device), str(dtype))
        if self._training_key != key:
            shapes = [(self.members, width, batch) for width in self.config.hidden_sizes]
            output = torch.empty(self.members, 2 * self.target_dim, batch, device=self.device, dtype=dtype)
            low = dtype != torch.float32
            self._training_buffers = _TrainingWorkspace(
                pre=[torch.empty(shape, device=self.device, dtype=dtype) for shape in shapes],
                post=[torch.empty(shape, device=self.device, dtype=dtype) for shape in shapes],
                output=output,
                head=torch.empty(output.shape, device=self.device) if low else output,
                weights=[torch.empty_like(w, dtype=dtype) for w in self.weights] if low else None,
                weight_grads=[torch.empty_like(w, dtype=dtype) for w in self.weights] if low else None,
            )
            self._training_key = key
        assert self._training_buffers is not None
        return self._training_buffers

    def loss_and_gradients(self, inputs: torch.Tensor, targets: torch.Tensor) -> float:
        """The training loss of one minibatch per member, with its exact gradient written into every parameter's
        ``.grad`` (overwritten, not accumulated), by an explicit backward pass instead of autograd.

        The loss (Section 4.1, MBPO / MOPO) is, with ``mu_m`` and ``v_m`` member ``m``'s standardized mean and
        soft-clamped log-variance on its ``B`` rows of ``T`` target dimensions and ``c`` the bound coefficient,

            L = sum_m 1 / (B T) sum_{b,t} [(mu_m - y)^2 exp(-v_m) + v_m] + c (sum max_logvar - sum min_logvar),

        with ``v = lo + softplus(u - lo)``, ``u = hi - softplus(hi - raw)``. Its gradients, by the chain rule
        (``softplus' = sigmoid``): ``dL/dmu = 2 (mu - y) exp(-v) / (B T)``, ``dL/dv = (1 - (mu - y)^2 exp(-v))
        / (B T)``, ``dL/du = dL/dv sigmoid(u - lo)``, ``dL/draw = dL/du sigmoid(hi - raw)``, ``dL/dlo = sum_b
        dL/dv (1 - sigmoid(u - lo)) - c`` and ``dL/dhi = sum_b dL/du (1 - sigmoid(hi - raw)) + c``; then, layer by
        layer from the output, with ``h = z W + b`` and ``z' = silu(h)``: ``dW = z^T dh``, ``db = sum_b dh``,
        ``dz = dh W^T`` and ``dh = dz silu'(h)``. Each weight gradient then gets the L2 weight decay of its layer
        (Table 3), ``dW += decay * W``: the gradient of ``decay / 2 ||W||^2``, as Adam's ``weight_decay`` adds it
        (the returned ``L`` leaves that penalty out).

        Every product is one batched ``bmm`` over the members into preallocated buffers, computed feature-major
        (``h^T = W^T z^T``: the batch is the GEMM's contiguous dimension, which suits the vector kernels better
        than a width of 200), and each activation buffer is overwritten by its own gradient once it is no longer
        needed. With ``training_precision="bfloat16"`` the products, the hidden activations and their gradients
        are bfloat16 (the weights are rounded to it for the step); the parameters, Adam's state, the loss and
        the output head stay float32, and so do the gradient buffers, but the weight and bias gradients carry
        only bfloat16's precision (computed in it, then widened).

        :param inputs: raw ``[members, batch, in]``.
        :param targets: raw ``[members, batch, obs_dim + 1]``.
        :return: the loss ``L`` (a float).
        """
        members, batch, _ = inputs.shape
        target_dim = self.target_dim
        workspace = self._training_workspace(batch)
        pre, post, output, head = workspace.pre, workspace.post, workspace.output, workspace.head
        dtype = output.dtype
        weights, biases = list(self.weights), list(self.biases)
        decays = self.config.layer_weight_decay()
        for parameter in (*weights, *biases, self.max_logvar, self.min_logvar):
            if parameter.grad is None or parameter.grad.shape != parameter.shape:
                parameter.grad = torch.empty_like(parameter)
        with torch.no_grad():
            # (x - m) / s as one pass: x * (1 / s) + (-m / s); then read feature-major as a transposed view
            scale_in = self.input_std.reciprocal()
            standardized = torch.addcmul(-self.input_mean * scale_in, inputs, scale_in).transpose(1, 2)
            products = weights
            if workspace.weights is not None:  # the step's low-precision copies of the weights
                for copy, weight in zip(workspace.weights, weights, strict=True):
                    copy.copy_(weight)
                products = workspace.weights
                standardized = standardized.to(dtype)
            # forward, keeping each hidden layer's pre-activation h and activation z = silu(h)
            hidden = standardized
            for layer, (weight, bias) in enumerate(zip(products, biases, strict=True)):
                result = pre[layer] if layer < len(pre) else output
                torch.baddbmm(bias.transpose(1, 2).to(dtype), weight.transpose(1, 2), hidden, out=result)
                if layer < len(pre):
                    torch.ops.aten.silu.out(result, out=post[layer])
                    hidden = post[layer]
            if head is not output:
                head.copy_(output)
            # the head, [members, T, batch], float32: each member's block is contiguous
            mean, raw = head[:, :target_dim], head[:, target_dim:]
            high, low = self.max_logvar.transpose(1, 2), self.min_logvar.transpose(1, 2)
            target = self.standardize_targets(targets).transpose(1, 2).contiguous()
            upper_gap = high - raw
            upper = high - F.softplus(upper_gap)
            lower_gap = upper - low
            logvar = low + F.softplus(lower_gap)
            precision = torch.exp(-logvar)
            error = mean - target
            weighted = error.square().mul_(precision)
            scale = 1.0 / (batch * target_dim)
            coefficient = self.config.logvar_bound_coefficient
            loss = (weighted + logvar).sum() * scale + coefficient * (high.sum() - low.sum())
            # the output layer's gradient: d/dmu, then d/draw through both soft clamps
            grad_logvar = weighted.neg_().add_(1.0).mul_(scale)
            lower_slope = torch.sigmoid(lower_gap)
            upper_slope = torch.sigmoid(upper_gap)
            grad_upper = grad_logvar * lower_slope
            bound_shape = (members, target_dim)
            torch.sum(grad_logvar.sub_(grad_upper), dim=2, out=self.min_logvar.grad.view(bound_shape))
            self.min_logvar.grad.sub_(coefficient)
            torch.mul(grad_upper, upper_slope, out=raw)
            torch.sum(grad_upper.sub_(raw), dim=2, out=self.max_logvar.grad.view(bound_shape))
            self.max_logvar.grad.add_(coefficient)
            torch.mul(error.mul_(precision), 2.0 * scale, out=mean)
            # backward through the layers; head now holds dL/dh of the output layer, feature-major
            if head is not output:
                output.copy_(head)
            grad = output
            for layer in range(len(weights) - 1, -1, -1):
                below = post[layer - 1] if layer > 0 else standardized
                if workspace.weight_grads is None:
                    torch.bmm(below, grad.transpose(1, 2), out=weights[layer].grad)
                else:
                    torch.bmm(below, grad.transpose(1, 2), out=workspace.weight_grads[layer])
                    weights[layer].grad.copy_(workspace.weight_grads[layer])
                if decays[layer]:
                    weights[layer].grad.add_(weights[layer], alpha=decays[layer])
                if workspace.weight_grads is None:
                    torch.sum(grad, dim=2, out=biases[layer].grad.view(members, -1))
                else:  # summed in the low dtype (float32 accumulation inside), then widened: no float32 copy
                    biases[layer].grad.view(members, -1).copy_(grad.sum(dim=2))
                if layer > 0:
                    torch.bmm(products[layer], grad, out=post[layer - 1])
                    torch.ops.aten.silu_backward.grad_input(
                        post[layer - 1], pre[layer - 1], grad_input=pre[layer - 1]
                    )
                    grad = pre[layer - 1]
        return float(loss)

    def standardize_targets(self, targets: torch.Tensor) -> torch.Tensor:
        """Raw targets ``[s' - s, r]`` to the units of :meth:`forward`."""
        return (targets - self.target_mean) / self.target_std

    # ------------------------------------------------------------------------------------------ prediction
    @torch.no_grad()
    def predict(
        self, observations: torch.Tensor, actions: torch.Tensor, members: Sequence[int] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw mean and std of ``[s' - s, r]`` under each requested member (no gradients).

        :param observations: ``[B, obs_dim]``.
        :param actions: ``[B, action_dim]``.
        :param members: member indices (default: all); ``range(model.elites)`` gives the elites.
        :return: ``(mean, std)``, each ``[len(members), B, obs_dim + 1]``, in raw target units.
        """
        self._check_batch(observations, actions)
        inputs = torch.cat([observations, actions], dim=-1).to(torch.float32)
        if members is None:
            index: torch.Tensor | slice = slice(None)
            weights, biases = list(self.weights), list(self.biases)
        else:
            index = torch.as_tensor(list(members), dtype=torch.long, device=self.device)
            weights = [weight.index_select(0, index) for weight in self.weights]
            biases = [bias.index_select(0, index) for bias in self.biases]
        standardized = (inputs - self.input_mean) / self.input_std
        mean, logvar = self._network(standardized, weights, biases).split(self.target_dim, dim=-1)
        logvar = self._bounded_logvar(logvar, index)
        return mean * self.target_std + self.target_mean, torch.exp(0.5 * logvar) * self.target_std

    def _check_batch(self, observations: torch.Tensor, actions: torch.Tensor) -> None:
        if observations.shape[-1] != self.observation_dim or actions.shape[-1] != self.action_dim:
            raise P3BenchError(
                f"The ensemble expects observations of size {self.observation_dim} and actions of size "
                f"{self.action_dim}, got {observations.shape[-1]} and {actions.shape[-1]}.",
                "use a model trained on a dataset of the same environment.",
            )

    def _folded_first_layer(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The elites' first layer with input standardization folded in: ``x W' + b' = ((x - m) / s) W + b``.

        Saves two elementwise passes per step; recomputed whenever a parameter or buffer it reads changes
        (tracked by the tensors' in-place version counters, so training or loading invalidates it).
        """
        sources = (self.weights[0], self.biases[0], self.input_mean, self.input_std)
        key = tuple((tensor.data_ptr(), tensor._version) for tensor in sources)
        if key != self._folded_key or self._folded is None:
            weight = self.weights[0][: self.elites].detach()
            bias = self.biases[0][: self.elites].detach()
            folded_weight = (weight / self.input_std[:, None]).contiguous()
            shift = (self.input_mean / self.input_std) @ weight  # [elites, hidden]
            self._folded = (folded_weight, (bias - shift.unsqueeze(1)).contiguous())
            self._folded_key = key
        return self._folded

    def _workspace_for(self, rows: int) -> list[torch.Tensor]:
        """Preallocated activations ``[elites, rows, width]`` per layer, reused across steps.

        Allocated once for the largest batch seen and viewed contiguously for smaller (compacted) batches:
        fresh large allocations cost page faults on every step.
        """
        widths = (*self.config.hidden_sizes, 2 * self.target_dim)
        if rows > self._workspace_rows or not self._workspace or self._workspace[0].device != self.device:
            self._workspace = [
                torch.empty(self.elites * rows * width, device=self.device) for width in widths
            ]
            self._workspace_rows = rows
        return [
            flat[: self.elites * rows * width].view(self.elites, rows, width)
            for flat, width in zip(self._workspace, widths, strict=True)
        ]

    def step_flops(self, rows: int) -> int:
        """FLOPs of :meth:`step`'s layer products for ``rows`` trajectory-steps (every elite computes every
        row; element-wise work is not counted): the unit of the "TFLOP of ensemble work" figures."""
        per_evaluation = sum(2 * weight.shape[1] * weight.shape[2] for weight in self.weights)
        return self.elites * rows * per_evaluation

    @torch.no_grad()
    def step(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        elite_choice: torch.Tensor,
        noise: torch.Tensor,
        average_elites: bool = False,
    ) -> StepResult:
        """One model transition for each *live* trajectory, through the elites only (Appendix A.5).

        Pass only the trajectories still running (compact with :func:`live_rows`): the cost is proportional to
        the rows passed, so terminated trajectories cost nothing.

        :param observations: ``[B, obs_dim]`` current observations.
        :param actions: ``[B, action_dim]``.
        :param elite_choice: ``[B]`` LongTensor, the elite (an index in ``0..elites-1``) that provides each row's
            transition; a random elite per step mitigates model exploitation.
        :param noise: ``[B, obs_dim + 1]`` standard-normal draws supplied by the caller, so that antithetic ES
            pairs can share the model's random numbers; the sample is ``mu + sigma * noise``.
        :param average_elites: the transition is the mean of every elite's mean instead (``elite_choice`` and
            ``noise`` unused): the ensemble-mean prediction of model-based evaluation.
        :return: a :class:`StepResult`; rows flagged ``invalid`` must be terminated by the caller.
        """
        self._check_batch(observations, actions)
        rows = observations.shape[0]
        elites, target_dim = self.elites, self.target_dim
        buffers = self._workspace_for(rows)
        weight, bias = self._folded_first_layer()
        # the first layer reads the same raw [s, a] for every elite: broadcast, not copied
        inputs = torch.cat([observations, actions], dim=-1).to(torch.float32)
        hidden = inputs.unsqueeze(0).expand(elites, -1, -1)
        layers = list(zip(self.weights, self.biases, strict=True))
        for layer, output in enumerate(buffers):
            if layer == 0:
                torch.baddbmm(bias, hidden, weight, out=output)
            else:
                layer_weight, layer_bias = layers[layer]
                torch.baddbmm(layer_bias[:elites], hidden, layer_weight[:elites], out=output)
            if layer < len(buffers) - 1:
                F.silu(output, inplace=True)
            hidden = output
        mean, logvar = hidden.split(target_dim, dim=-1)  # standardized units
        logvar = self._bounded_logvar(logvar, slice(0, elites))
        variance = logvar.exp_()
        # ||sigma_raw||^2 = sum_t var_t * target_std_t^2: one small product instead of scale-square-sum
        uncertainty = (variance @ self.target_std.square()).sqrt_().amax(0)
        if elites > 1:
            first, second = torch.triu_indices(elites, elites, offset=1, device=self.device)
            gaps = (mean.index_select(0, first) - mean.index_select(0, second)) * self.target_std
            disagreement = torch.linalg.vector_norm(gaps, dim=-1).amax(0)
        else:
            disagreement = torch.zeros(rows, device=self.device)
        row = torch.arange(rows, device=self.device)
        if average_elites:
            sample = mean.mean(0)
        else:
            chosen_mean = mean[elite_choice, row]
            chosen_std = variance[elite_choice, row].sqrt_()
            sample = torch.addcmul(chosen_mean, chosen_std, noise.to(torch.float32))
        sample = sample * self.target_std + self.target_mean
        observations = observations.to(torch.float32)
        next_observations = observations + sample[:, : self.observation_dim]
        rewards = sample[:, self.observation_dim]
        bound = self.prediction_bound
        # |x| <= bound is False for NaN and inf, so one comparison catches every kind of failure
        valid = (
            (next_observations.abs() <= bound).all(1)
            & (sample.abs() <= bound).all(1)
            & (uncertainty <= bound)
            & (disagreement <= bound)
        )
        invalid = ~valid
        column = valid.unsqueeze(1)
        return StepResult(
            next_observations=torch.where(column, next_observations, observations),
            rewards=torch.where(valid, rewards, torch.zeros_like(rewards)),
            uncertainty=torch.where(valid, uncertainty, torch.full_like(uncertainty, bound)),
            disagreement=torch.where(valid, disagreement, torch.full_like(disagreement, bound)),
            invalid=invalid,
        )

    # ----------------------------------------------------------------------------------------- persistence
    def checkpoint(self) -> dict:
        """Weights, buffers and dimensions, on the CPU (device independent)."""
        return {
            "state_dict": {key: value.detach().cpu() for key, value in self.state_dict().items()},
            "observation_dim": self.observation_dim,
            "action_dim": self.action_dim,
            "config": self.config.to_dict(),
        }

    @classmethod
    def from_checkpoint(cls, payload: dict, device: str | torch.device = "cpu") -> ProbabilisticEnsemble:
        """Rebuild an ensemble saved by :meth:`checkpoint` on ``device``."""
        model = cls(
            payload["observation_dim"],
            payload["action_dim"],
            EnsembleConfig.from_dict(payload["config"]),
            device=device,
        )
        model.load_state_dict(payload["state_dict"])
        return model

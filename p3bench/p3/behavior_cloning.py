"""Behaviour cloning of P3's initial policy (A.6 (1)).

Loss: mean squared error between the policy's deterministic action ``pi(s)`` (tanh-squashed) and the
dataset's action, minimized by Adam over ``behavior_cloning_steps`` minibatches of
``behavior_cloning_batch_size`` transitions. All n policies of Algorithm 1 share this one start: they
diverge through their reference vectors and ES perturbations.
"""

from __future__ import annotations

import torch
from tqdm import tqdm

from p3bench.p3.policy import BatchedPolicy


def behavior_clone(
    policy: BatchedPolicy,
    initial: torch.Tensor,
    observations: torch.Tensor,
    actions: torch.Tensor,
    steps: int,
    batch_size: int,
    learning_rate: float,
    generator: torch.Generator,
) -> tuple[torch.Tensor, float]:
    """Fit flat parameters to the dataset's actions; return them and the final minibatch loss."""
    parameters = initial.clone().requires_grad_(True)
    optimizer = torch.optim.Adam([parameters], lr=learning_rate)
    loss_value = float("nan")
    with tqdm(range(steps), desc="behaviour cloning", leave=False, mininterval=1.0) as bar:
        for _ in bar:
            index = torch.randint(
                observations.shape[0], (batch_size,), generator=generator, device=observations.device
            )
            layers = policy.unpack(parameters[None])
            # one parameter row serves the whole minibatch: broadcast the batch dimension of every layer
            layers = [
                (weight.expand(batch_size, -1, -1), bias.expand(batch_size, -1, -1))
                for weight, bias in layers
            ]
            loss = torch.mean((policy.act(layers, observations[index]) - actions[index]) ** 2)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            loss_value = float(loss.detach())
            # refresh=False: the bar redraws at its mininterval, not on every step (a log file grew by megabytes)
            bar.set_postfix(loss=f"{loss_value:.4f}", refresh=False)
    return parameters.detach(), loss_value

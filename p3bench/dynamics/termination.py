"""Termination functions in observation space for model rollouts, batched in torch.

They reproduce the health checks of Gymnasium's MuJoCo v5 environments on the *next* observation (with the
default ``exclude_current_positions_from_observation``, so ``obs[0]`` is the torso height z and ``obs[1]`` its
angle for Hopper and Walker2d); the learned model predicts observations, not simulator states, so the checks
must be written on observations. A non-finite observation always terminates (the model diverged).

- Hopper-v5: unhealthy when not all(-100 < obs[1:] < 100), or z <= 0.7, or |angle| >= 0.2.
- Walker2d-v5: unhealthy when z is not in (0.8, 2.0) or the angle is not in (-1, 1).
- HalfCheetah-v5: never terminates.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from p3bench.tasks import get_task

TerminationFunction = Callable[[torch.Tensor], torch.Tensor]


def hopper_terminated(next_observations: torch.Tensor) -> torch.Tensor:
    """Hopper-v5's ``terminated`` for ``[B, 11]`` next observations, as a ``[B]`` bool tensor."""
    z, angle = next_observations[:, 0], next_observations[:, 1]
    state = next_observations[:, 1:]  # qpos[2:] and qvel: Gymnasium's state_vector()[2:]
    healthy = ((state > -100.0) & (state < 100.0)).all(1) & (z > 0.7) & (angle > -0.2) & (angle < 0.2)
    return ~(healthy & torch.isfinite(next_observations).all(1))


def walker2d_terminated(next_observations: torch.Tensor) -> torch.Tensor:
    """Walker2d-v5's ``terminated`` for ``[B, 17]`` next observations, as a ``[B]`` bool tensor."""
    z, angle = next_observations[:, 0], next_observations[:, 1]
    healthy = (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)
    return ~(healthy & torch.isfinite(next_observations).all(1))


def halfcheetah_terminated(next_observations: torch.Tensor) -> torch.Tensor:
    """HalfCheetah-v5 never terminates; only a non-finite (diverged) observation ends a model rollout."""
    return ~torch.isfinite(next_observations).all(1)


TERMINATION_FUNCTIONS: dict[str, TerminationFunction] = {
    "hopper": hopper_terminated,
    "walker2d": walker2d_terminated,
    "halfcheetah": halfcheetah_terminated,
}


def termination_function(task: str) -> TerminationFunction:
    """The termination function of ``task`` (``hopper``, ``walker2d``, ``halfcheetah``).

    :raises P3BenchError: for an unknown task, listing the valid names.
    """
    return TERMINATION_FUNCTIONS[get_task(task).name]

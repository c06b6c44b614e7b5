"""Termination functions and the observation clip in observation space for model rollouts, batched in torch.

They reproduce the health checks of Gymnasium's MuJoCo v5 environments on the *next* observation (with the
default ``exclude_current_positions_from_observation``, so ``obs[0]`` is the torso height z and ``obs[1]`` its
angle for Hopper and Walker2d); the learned model predicts observations, not simulator states, so the checks
must be written on observations. A non-finite observation always terminates (the model diverged).

- Hopper-v5: unhealthy when not all(-100 < obs[1:] < 100), or z <= 0.7, or |angle| >= 0.2.
- Walker2d-v5: unhealthy when z is not in (0.8, 2.0) or the angle is not in (-1, 1).
- HalfCheetah-v5: never terminates.

The same environments clip the joint velocities of the observation to [-10, 10] (Hopper-v5 and Walker2d-v5
``_get_obs``: ``np.clip(qvel, -10, 10)``), so no real observation lies outside that box: 6-26% of the steps of
walker2d-medium-replay sit on it. A learned model does not know the clip; its predictions step past it, and
fed back as inputs outside the data they compound (walker2d's early-stopped ensemble: 135 of 512 open-loop
starts leave the box at the first step, and the elites' mean states reach 1e5 within 25). :func:`clip_function`
applies the environment's own clip to predicted next observations, before the termination check; model
rollouts use it unless told not to (``clip_observations=False``). The paper says nothing of it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from p3bench.errors import P3BenchError
from p3bench.tasks import get_task

TerminationFunction = Callable[[torch.Tensor], torch.Tensor]
ClipFunction = Callable[[torch.Tensor], torch.Tensor]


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


def inert_fields(task: str | None) -> tuple[str, ...]:
    """Config fields that change nothing on ``task``: ``clip_observations`` where the environment clips no
    observation (halfcheetah), so that a config comparison (a resume, a stored estimate, a report row's name)
    does not split identical computations on them. ``()`` for an unknown or absent task (compare everything)."""
    try:
        return ("clip_observations",) if task is not None and clip_function(task) is None else ()
    except P3BenchError:
        return ()


def clip_function(task: str) -> ClipFunction | None:
    """The environment's observation clip for ``[B, obs_dim]`` next observations of ``task`` (a new tensor;
    ``None`` for a task that clips nothing): the joint velocities, ``obs[velocity_start:]``, to
    ``[-velocity_bound, velocity_bound]`` (see :class:`p3bench.tasks.Task`).

    :raises P3BenchError: for an unknown task, listing the valid names.
    """
    spec = get_task(task)
    if spec.velocity_start is None:
        return None
    start, bound = spec.velocity_start, spec.velocity_bound

    def clip(next_observations: torch.Tensor) -> torch.Tensor:
        # clamp keeps NaN, so a diverged row still fails the termination check's isfinite
        return torch.cat([next_observations[:, :start], next_observations[:, start:].clamp(-bound, bound)], 1)

    return clip

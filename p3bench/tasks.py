"""The three MuJoCo tasks of the suite and D4RL's normalized score.

This is the bottom layer: datasets, models, learners and the evaluator all read a task from here.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

import numpy as np

from p3bench.errors import P3BenchError


@dataclass(frozen=True)
class Task:
    """One MuJoCo locomotion task.

    :param name: the short name used in dataset names (``hopper``).
    :param gym_id: the Gymnasium environment id (``Hopper-v5``).
    :param observation_dim: size of the observation vector.
    :param action_dim: size of the action vector (actions lie in [-1, 1]).
    :param ref_min_score: D4RL's random-policy return (REF_MIN).
    :param ref_max_score: D4RL's expert return (REF_MAX).
    :param velocity_start: the first observation index of the joint velocities that the environment clips to
        ``[-velocity_bound, velocity_bound]`` in its ``_get_obs`` (Hopper-v5 and Walker2d-v5:
        ``np.clip(qvel, -10, 10)``); ``None`` when it clips nothing (HalfCheetah-v5).
    :param velocity_bound: that bound.
    """

    name: str
    gym_id: str
    observation_dim: int
    action_dim: int
    ref_min_score: float
    ref_max_score: float
    velocity_start: int | None = None
    velocity_bound: float = 10.0


TASKS: dict[str, Task] = {
    "halfcheetah": Task("halfcheetah", "HalfCheetah-v5", 17, 6, -280.178953, 12135.0),
    # obs = qpos[1:] (hopper 5, walker2d 8 entries), then clip(qvel, -10, 10)
    "hopper": Task("hopper", "Hopper-v5", 11, 3, -20.272305, 3234.3, velocity_start=5),
    "walker2d": Task("walker2d", "Walker2d-v5", 17, 6, 1.629008, 4592.3, velocity_start=8),
}


def unknown_name_error(kind: str, name: str, valid: list[str]) -> P3BenchError:
    """An error for an unknown ``name`` that lists the valid names and suggests the closest one."""
    close = difflib.get_close_matches(name, valid, n=1, cutoff=0.5)
    suggestion = f" Did you mean '{close[0]}'?" if close else ""
    return P3BenchError(
        f"Unknown {kind} '{name}'.{suggestion}",
        f"use one of: {', '.join(valid)}.",
    )


def get_task(name: str) -> Task:
    """Return the task called ``name`` (``hopper``), or raise an error that lists the valid names."""
    try:
        return TASKS[name]
    except KeyError:
        raise unknown_name_error("environment", name, sorted(TASKS)) from None


def normalized_score(task: str | Task, episode_return: float | np.ndarray) -> float | np.ndarray:
    """D4RL normalized score, x100: ``100 * (return - REF_MIN) / (REF_MAX - REF_MIN)``.

    :param task: a :class:`Task` or its name.
    :param episode_return: one return or an array of returns.
    :return: the score(s), 0 for the random policy and 100 for D4RL's expert.
    """
    spec = task if isinstance(task, Task) else get_task(task)
    score = (
        100.0
        * (np.asarray(episode_return, dtype=np.float64) - spec.ref_min_score)
        / (spec.ref_max_score - spec.ref_min_score)
    )
    return float(score) if score.ndim == 0 else score

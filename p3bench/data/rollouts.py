"""Rollouts in the real Gymnasium MuJoCo environments: transition collection and return evaluation.

Collection splits every job into lanes (independent environment instances, each with its own seeds and step
budget) run as :data:`GROUPS_PER_JOB` Gymnasium ``SyncVectorEnv`` groups, with one batched policy forward per
step and group. Groups are spread over worker processes (both cores), and the content depends only on the jobs
and seeds, never on the number of workers.

Lane sizing (generator version 2): a job gets up to :data:`LANES_PER_JOB` lanes, but never so many that a
lane's budget falls below :data:`MIN_EPISODES_PER_LANE` full episodes (:data:`MAX_EPISODE_STEPS` each), so a
short job (one medium-replay checkpoint's 10k steps) still completes whole episodes; a job shorter than that
runs in one lane. Generator 1 always used 16 lanes, which cut every 1,000-step HalfCheetah episode of a
10k-step job. Jobs of at least 16 x 3,000 steps (every 1M build) get the 16 lanes of generator 1, with the
same seeds, so their content is unchanged.

Reproducible kernels (generator version 3): a policy job's groups always run in spawned workers that start with
:data:`REPRODUCIBLE_KERNELS`, MKL's conditional numerical reproducibility mode. MKL otherwise picks its float32
matrix kernels by CPU, the behaviour network's actions then differ in their last bits, and MuJoCo turns that
into other trajectories: under generator 2 a policy dataset rebuilt on another CPU hashed differently (measured
in session 23). A 5,000-transition ``hopper-medium-replay`` build (seed 1) hashes ``b60a86a0277bad9a`` under
this mode on an AMD EPYC (AVX2) and on an Intel Xeon (AVX-512, AMX), and otherwise ``705f1a93ee97a7fd`` and
``9faf7c1e05cffa2e`` (session 24). Only build workers run in this mode: it slows a training process's GEMMs.
Uniform-random jobs use no matrix kernel and run wherever ``workers`` says.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from tqdm import tqdm

from p3bench.common.workers import report_progress, run_tasks, worker_count
from p3bench.data.dataset import OfflineDataset
from p3bench.tasks import get_task

LANES_PER_GROUP = 8
GROUPS_PER_JOB = 2
#: The most lanes of one job.
LANES_PER_JOB = LANES_PER_GROUP * GROUPS_PER_JOB
#: Gymnasium's time limit for all three tasks.
MAX_EPISODE_STEPS = 1000
#: A lane's budget holds at least this many full-length episodes (unless the whole job is shorter).
MIN_EPISODES_PER_LANE = 3


@dataclass(frozen=True)
class CollectionJob:
    """Collect ``steps`` transitions of one policy.

    :param env: task name.
    :param policy_path: a behaviour-policy file, or ``None`` for uniform random actions.
    :param steps: number of transitions.
    :param seed: the build seed.
    :param part: distinguishes jobs of one build (the checkpoints of medium-replay), so seeds differ.
    """

    env: str
    policy_path: str | None
    steps: int
    seed: int
    part: int = 0


def lane_count(steps: int) -> int:
    """Lanes of a job of ``steps``: as many as fit :data:`MIN_EPISODES_PER_LANE` full episodes each, 1 to
    :data:`LANES_PER_JOB`."""
    return int(np.clip(steps // (MIN_EPISODES_PER_LANE * MAX_EPISODE_STEPS), 1, LANES_PER_JOB))


def lane_budgets(steps: int) -> np.ndarray:
    """Split ``steps`` over :func:`lane_count` lanes as evenly as possible (earlier lanes take the rest)."""
    lanes = lane_count(steps)
    budgets = np.full(lanes, steps // lanes, dtype=np.int64)
    budgets[: steps % lanes] += 1
    return budgets


def group_lanes(steps: int, group: int) -> range:
    """The lanes that group ``group`` (of :data:`GROUPS_PER_JOB`) of a job of ``steps`` runs; may be empty."""
    lanes = lane_count(steps)
    per_group = -(-lanes // GROUPS_PER_JOB)
    return range(min(lanes, group * per_group), min(lanes, (group + 1) * per_group))


#: Transitions a group collects between two progress reports.
PROGRESS_EVERY = 1000


def _initialize_worker() -> None:
    """A collection worker: one torch thread (the build runs one worker per core)."""
    import torch

    torch.set_num_threads(1)


def _collect_group(job: CollectionJob, group: int) -> dict[str, np.ndarray]:
    """Run one group of lanes to their budgets; return its transitions, lanes concatenated in order."""
    task = get_task(job.env)
    lanes = group_lanes(job.steps, group)
    budgets = lane_budgets(job.steps)[list(lanes)]
    if not lanes:  # a short job runs in fewer lanes than one per group
        return _empty_transitions(task.observation_dim, task.action_dim)
    sequences = [np.random.SeedSequence([job.seed, job.part, lane]) for lane in lanes]
    generators = [np.random.default_rng(sequence) for sequence in sequences]
    env_seeds = [int(sequence.generate_state(1)[0]) for sequence in sequences]
    policy = None
    if job.policy_path is not None:
        from p3bench.data.policies import load_policy

        policy, _ = load_policy(job.policy_path)

    count, capacity = len(budgets), int(budgets.max(initial=0))
    observations = np.zeros((count, capacity, task.observation_dim), np.float32)
    next_observations = np.zeros_like(observations)
    actions = np.zeros((count, capacity, task.action_dim), np.float32)
    rewards = np.zeros((count, capacity), np.float32)
    terminals = np.zeros((count, capacity), bool)
    timeouts = np.zeros((count, capacity), bool)
    cursor = np.zeros(count, np.int64)
    active = budgets > 0
    envs = SyncVectorEnv(
        [lambda: gym.make(task.gym_id) for _ in range(count)], autoreset_mode=AutoresetMode.SAME_STEP
    )
    observation, _ = envs.reset(seed=env_seeds)
    unreported = 0
    while active.any():
        if policy is None:
            action = np.stack([rng.uniform(-1.0, 1.0, task.action_dim) for rng in generators])
        else:
            noise = np.stack([rng.standard_normal(task.action_dim) for rng in generators])
            action = policy.act(observation, noise)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)  # the executed action is what is stored
        next_observation, reward, terminated, truncated, info = envs.step(action)
        final = next_observation.copy()
        if "_final_obs" in info:
            for lane in np.flatnonzero(info["_final_obs"]):
                final[lane] = info["final_obs"][lane]
        rows = np.flatnonzero(active)
        columns = cursor[rows]
        observations[rows, columns] = observation[rows]
        actions[rows, columns] = action[rows]
        rewards[rows, columns] = reward[rows]
        next_observations[rows, columns] = final[rows]
        terminals[rows, columns] = terminated[rows]
        timeouts[rows, columns] = truncated[rows] & ~terminated[rows]
        cursor[rows] += 1
        finished = rows[cursor[rows] == budgets[rows]]
        # the end of a lane's budget truncates its last episode: a time-out, not a termination
        last = cursor[finished] - 1
        timeouts[finished, last] |= ~terminals[finished, last]
        active[finished] = False
        observation = next_observation
        unreported += rows.size
        if unreported >= PROGRESS_EVERY:
            report_progress(unreported)
            unreported = 0
    envs.close()
    if unreported:
        report_progress(unreported)
    return {
        name: np.concatenate([array[lane, : budgets[lane]] for lane in range(count)])
        for name, array in (
            ("observations", observations),
            ("actions", actions),
            ("rewards", rewards),
            ("next_observations", next_observations),
            ("terminals", terminals),
            ("timeouts", timeouts),
        )
    }


#: The environment of a worker that runs a behaviour policy: MKL's reproducible mode, the same bits on every
#: x86 CPU (see the module docstring). MKL reads it once, when it loads, so it is set before the worker starts.
REPRODUCIBLE_KERNELS = {"MKL_CBWR": "COMPATIBLE"}


def _empty_transitions(observation_dim: int, action_dim: int) -> dict[str, np.ndarray]:
    """The arrays of a group without lanes: no transitions, the right dtypes and widths."""
    return {
        "observations": np.zeros((0, observation_dim), np.float32),
        "actions": np.zeros((0, action_dim), np.float32),
        "rewards": np.zeros(0, np.float32),
        "next_observations": np.zeros((0, observation_dim), np.float32),
        "terminals": np.zeros(0, bool),
        "timeouts": np.zeros(0, bool),
    }


def default_workers() -> int:
    """Both cores of the target machine; fewer where fewer exist."""
    return max(1, min(2, os.cpu_count() or 1))


def collect_transitions(
    jobs: list[CollectionJob], workers: int | None = None, description: str = "collect"
) -> list[OfflineDataset]:
    """Collect every job; return one dataset per job (no metadata), episodes intact.

    The bar advances by transitions as they are collected, in this process or in the workers.

    :param workers: processes to use (default: :func:`default_workers`, capped at the number of groups and
        CPUs); 1 runs in this process, unless a job runs a policy: those always run in workers started with
        :data:`REPRODUCIBLE_KERNELS` (one, for ``workers=1``). A worker that dies ends the call within a second with a one-line
        :class:`~p3bench.errors.P3BenchError` (:func:`p3bench.common.workers.run_tasks`).
    """
    tasks = [(job, group) for job in jobs for group in range(GROUPS_PER_JOB)]
    workers = worker_count(workers, len(tasks), default_workers())
    total = sum(job.steps for job in jobs)
    reproducible = any(job.policy_path is not None for job in jobs)
    with tqdm(total=total, desc=description, unit="step", unit_scale=True, mininterval=1.0) as bar:
        results = run_tasks(
            _collect_group,
            tasks,
            workers,
            description,
            initializer=_initialize_worker,
            on_progress=bar.update,
            environment=REPRODUCIBLE_KERNELS if reproducible else None,
        )
        bar.update(total - bar.n)
    datasets = []
    for index in range(len(jobs)):
        groups = results[index * GROUPS_PER_JOB : (index + 1) * GROUPS_PER_JOB]
        datasets.append(
            OfflineDataset(**{key: np.concatenate([g[key] for g in groups]) for key in groups[0]})
        )
    return datasets


def evaluate_returns(
    env: str,
    act: Callable[[np.ndarray, np.random.Generator], np.ndarray],
    episodes: int,
    seed: int,
) -> np.ndarray:
    """Undiscounted returns of ``episodes`` full episodes, all run side by side in one vector env.

    :param act: maps a batch of observations (and a generator, for stochastic policies) to actions.
    """
    task = get_task(env)
    envs = SyncVectorEnv(
        [lambda: gym.make(task.gym_id) for _ in range(episodes)], autoreset_mode=AutoresetMode.SAME_STEP
    )
    generator = np.random.default_rng(seed)
    observation, _ = envs.reset(seed=[seed + lane for lane in range(episodes)])
    returns = np.zeros(episodes)
    running = np.ones(episodes, bool)
    while running.any():
        observation, reward, terminated, truncated, _ = envs.step(np.clip(act(observation, generator), -1, 1))
        returns += np.where(running, reward, 0.0)
        running &= ~(terminated | truncated)
    envs.close()
    return returns


def timed(function: Callable[[], object]) -> tuple[object, float]:
    """Run ``function`` and return its result with the wall time in seconds."""
    start = time.perf_counter()
    result = function()
    return result, time.perf_counter() - start

"""Every policy of a pool in the real Gymnasium MuJoCo v5 environment, all episodes as one batch.

``M`` policies x ``E`` episodes are ``M * E`` episodes (row ``m * E + e`` is episode ``e`` of policy ``m``),
spread round-robin over W shards of environment slots
(:class:`~p3bench.evaluation.environment_worker.EnvironmentShard`): this process steps one shard and W - 1
spawned worker processes step the others, so W processes use W cores. Per round, this process makes ONE
batched policy forward for every live episode of every shard (row ``b`` acting with its own policy's
parameters), sends each worker its actions, steps its own shard while the workers step theirs, and collects
their results. Actions are deterministic (P3's tanh MLP has no noise).

Episode ``e`` has the same reset seed for every policy (common random numbers: all policies face the same
``E`` start states), derived from ``seed`` alone, so a policy evaluated alone gets exactly the returns it gets
inside a pool (a test checks it).

With ``record=True`` every episode's states, actions and rewards are kept (:class:`RealTrajectories`), so that
a model can be checked along a policy's own real trajectories (:mod:`p3bench.evaluation.diagnosis`).

The policy side is the :class:`BatchedActor` protocol, so that a baseline's policies (SB3 networks) can be
scored by the same loop: anything that maps ``(policy_index[N], observations[N, d])`` to ``actions[N, a]``.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from p3bench.common.workers import check_spawn_allowed, describe_exit, start_ignoring_interrupts, worker_count
from p3bench.data.dataset import OfflineDataset
from p3bench.data.rollouts import default_workers
from p3bench.errors import P3BenchError
from p3bench.evaluation.environment_worker import EnvironmentShard, serve
from p3bench.pools import BatchedActor
from p3bench.tasks import get_task, normalized_score

#: Environment instances per worker: enough rows per batched forward that the forward and the pipe cost a
#: few percent of the MuJoCo steps, few enough that memory stays small (about 1 MB per Walker2d instance).
SLOTS_PER_WORKER = 256


@dataclass(frozen=True)
class RealTrajectories:
    """The recorded episodes of :func:`evaluate_in_real_env` (``record=True``); row ``m * E + e`` is episode ``e``
    of policy ``m``, as in :class:`RealEvaluation`.

    :param observations: ``[R, T + 1, obs_dim]`` float32, ``s_0 .. s_L`` of each episode of length ``L <= T``
        (the time limit); later entries are 0.
    :param actions: ``[R, T, action_dim]`` float32, the executed (clipped) actions ``a_0 .. a_{L-1}``.
    :param rewards: ``[R, T]`` float64, ``r_0 .. r_{L-1}``.
    :param lengths: ``[R]`` episode lengths ``L``.
    :param terminated: ``[R]`` the episode ended by termination (else by the time limit).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray

    def as_dataset(
        self, rows: list[int] | np.ndarray, metadata: dict[str, Any] | None = None
    ) -> OfflineDataset:
        """Episodes ``rows`` in D4RL's flat layout, back to back: a terminated episode ends with ``terminals``, one
        cut by the time limit with ``timeouts``, so every dataset-side tool (the model card's open-loop error,
        :func:`~p3bench.dynamics.training.transition_arrays`) reads them as it reads a dataset."""
        parts = []
        for row in rows:
            length = int(self.lengths[row])
            end = np.zeros(length, bool)
            end[-1:] = True
            ended_by_termination = bool(self.terminated[row])
            parts.append(
                OfflineDataset(
                    self.observations[row, :length],
                    self.actions[row, :length],
                    self.rewards[row, :length].astype(np.float32),
                    self.observations[row, 1 : length + 1],
                    end & ended_by_termination,
                    end & (not ended_by_termination),
                )
            )
        return OfflineDataset.concatenate(parts, metadata)


@dataclass(frozen=True)
class RealEvaluation:
    """Returns of ``M`` policies over ``E`` episodes each in the real environment.

    :param env: task name.
    :param returns: ``[M, E]`` undiscounted returns.
    :param lengths: ``[M, E]`` episode lengths (real steps).
    :param terminated: ``[M, E]`` the episode ended by termination (not by the 1000-step limit).
    :param seeds: ``[E]`` the reset seed of each episode index, the same for every policy.
    :param wall_seconds: wall time of the whole evaluation.
    :param startup_seconds: the part of it spent starting the workers and resetting the first episodes.
    :param workers: processes stepping MuJoCo, this one included (1: this process alone).
    :param discounted_returns: ``[M, E]`` ``sum_t discount^t r_t`` of each episode from its start state (the
        quantity an off-policy estimator such as FQE estimates), when a ``discount`` was asked for.
    :param discount: the discount of ``discounted_returns``.
    :param trajectories: every episode's states, actions and rewards, when ``record`` was asked for.
    """

    env: str
    returns: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    seeds: np.ndarray
    wall_seconds: float
    startup_seconds: float
    workers: int
    discounted_returns: np.ndarray | None = None
    discount: float | None = None
    trajectories: RealTrajectories | None = None

    @property
    def scores(self) -> np.ndarray:
        """``[M, E]`` D4RL normalized scores (x100)."""
        return np.asarray(normalized_score(self.env, self.returns))

    @property
    def real_steps(self) -> int:
        """Real environment steps spent on all episodes."""
        return int(self.lengths.sum())

    def summary(self, episodes: slice = slice(None)) -> dict[str, np.ndarray]:
        """Per-policy mean return, mean and std of the normalized score over ``episodes``."""
        scores = self.scores[:, episodes]
        return {
            "return_mean": self.returns[:, episodes].mean(1),
            "score_mean": scores.mean(1),
            "score_std": scores.std(1),
        }


def episode_seeds(seed: int, episodes: int) -> np.ndarray:
    """The reset seed of episode ``e`` (``0 <= e < episodes``), derived from ``seed`` and ``e`` alone.

    The constant entry keeps these seeds apart from data collection's ``SeedSequence([seed, part, lane])``.
    """
    return np.array(
        [int(np.random.SeedSequence([seed, 0xE7A1, e]).generate_state(1)[0]) for e in range(episodes)],
        dtype=np.int64,
    )


class _LocalShard:
    """A shard in this process, with the same send / receive interface as a worker."""

    def __init__(self, *arguments: Any) -> None:
        self.shard = EnvironmentShard(*arguments)
        self.answer: Any = None

    def send(self, message: tuple[Any, ...]) -> None:
        self.answer = self.shard.reset() if message[0] == "reset" else self.shard.step(message[1])

    def receive(self) -> Any:
        return self.answer

    def close(self) -> None:
        self.shard.close()


class _WorkerShard:
    """A shard in a spawned worker process (which imports gymnasium, not torch)."""

    def __init__(self, context: multiprocessing.context.SpawnContext, *arguments: Any) -> None:
        self.connection, child = context.Pipe()
        self.process = context.Process(target=serve, args=(child, *arguments), daemon=True)
        start_ignoring_interrupts(self.process)
        child.close()

    def send(self, message: tuple[Any, ...]) -> None:
        self.connection.send(message)

    def receive(self) -> Any:
        try:
            status, payload = self.connection.recv()
        except (EOFError, ConnectionResetError):
            self.process.join(timeout=5)
            raise P3BenchError(
                f"real-environment evaluation: worker process (pid {self.process.pid}) "
                f"{describe_exit(self.process.exitcode)} before answering; nothing was written.",
                "rerun the command (with fewer --workers if memory ran out).",
            ) from None
        if status == "error":
            raise RuntimeError(f"a real-environment worker failed:\n{payload}")
        return payload

    def close(self) -> None:
        if self.process.is_alive():
            with suppress(BrokenPipeError, OSError):
                self.connection.send(("close",))
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.terminate()
        self.connection.close()


@contextmanager
def _single_thread_forward(device: torch.device) -> Iterator[None]:
    # the forward is tiny; idle torch threads would otherwise spin on the cores the MuJoCo workers need
    previous = torch.get_num_threads()
    if device.type == "cpu":
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def evaluate_in_real_env(
    env: str,
    actor: BatchedActor,
    episodes: int,
    seed: int = 0,
    workers: int | None = None,
    slots_per_worker: int = SLOTS_PER_WORKER,
    progress: bool = True,
    discount: float | None = None,
    record: bool = False,
) -> RealEvaluation:
    """Run ``episodes`` deterministic episodes of every policy of ``actor`` in ``env``'s Gymnasium v5 env.

    :param env: task name (``hopper``).
    :param actor: the policies; the forward runs on ``actor.device``.
    :param episodes: episodes per policy, E.
    :param seed: the seed the episodes' reset seeds come from (:func:`episode_seeds`).
    :param workers: processes stepping MuJoCo (default: both cores), this one included: this process steps
        one shard while ``workers - 1`` spawned workers step the others. The returns do not depend on it.
    :param slots_per_worker: environment instances per worker.
    :param discount: also accumulate each episode's discounted return at this discount (``gamma``).
    :param record: also keep every episode's states, actions and rewards (:class:`RealTrajectories`; about
        ``M * E * T * (obs_dim + action_dim) * 4`` bytes for the time limit ``T``).
    """
    task = get_task(env)
    count = actor.policy_count
    total = count * episodes
    seeds = episode_seeds(seed, episodes)
    workers = worker_count(workers, total, default_workers())
    if workers > 1:
        check_spawn_allowed("evaluate_in_real_env")
    row_seeds = np.tile(seeds, count)  # row m * E + e has episode e's seed
    started = time.perf_counter()
    returns = np.zeros(total)
    discounted = np.zeros(total)
    lengths = np.zeros(total, dtype=np.int64)
    terminated = np.zeros(total, bool)
    limit = gym.spec(task.gym_id).max_episode_steps if record else 0
    states = np.zeros((total, limit + 1, task.observation_dim) if record else (0,), np.float32)
    acted = np.zeros((total, limit, task.action_dim) if record else (0,), np.float32)
    step_rewards = np.zeros((total, limit) if record else (0,))
    context = multiprocessing.get_context("spawn")
    shards: list[_LocalShard | _WorkerShard] = []
    try:
        for worker in range(workers):
            rows = list(
                range(worker, total, workers)
            )  # round-robin: both workers get early and late policies
            arguments = (task.gym_id, rows, [int(row_seeds[r]) for r in rows], slots_per_worker)
            # this process steps the first shard itself while the workers step theirs: W processes, not W + 1
            shards.append(_LocalShard(*arguments) if worker == 0 else _WorkerShard(context, *arguments))
        sending_order = [*shards[1:], shards[0]]  # the workers first, so that they run while this one steps
        for shard in sending_order:
            shard.send(("reset",))
        answers = [shard.receive() for shard in shards]
        startup_seconds = time.perf_counter() - started
        live_rows = [answer[0] for answer in answers]
        observations = [answer[1] for answer in answers]
        with (
            _single_thread_forward(actor.device),
            tqdm(
                total=total, desc=f"real {task.gym_id}", unit="episode", disable=not progress, mininterval=1.0
            ) as bar,
        ):
            while any(rows.size for rows in live_rows):
                rows = np.concatenate(live_rows)
                with torch.no_grad():  # one batched forward for every live episode of every worker
                    actions = actor.act(
                        torch.as_tensor(rows // episodes, device=actor.device),
                        torch.as_tensor(
                            np.concatenate(observations), dtype=torch.float32, device=actor.device
                        ),
                    )
                actions = actions.clamp(-1.0, 1.0).cpu().numpy()
                if record:  # s_t and the executed a_t of every live episode, at its own step t
                    states[rows, lengths[rows]] = np.concatenate(observations)
                    acted[rows, lengths[rows]] = actions
                splits = np.cumsum([part.size for part in live_rows])[:-1]
                parts = dict(zip(map(id, shards), np.split(actions, splits), strict=True))
                for shard in sending_order:
                    shard.send(("step", parts[id(shard)]))
                finished = 0
                live_rows, observations = [], []
                for shard in shards:
                    stepped, rewards, ended, cut, reached, next_rows, next_observations = shard.receive()
                    if record:  # s_{t+1} as the step reached it: an episode's final state is kept too
                        step_rewards[stepped, lengths[stepped]] = rewards
                        states[stepped, lengths[stepped] + 1] = reached
                    returns[stepped] += rewards  # a row is stepped at most once per round
                    if discount is not None:
                        discounted[stepped] += rewards * discount ** lengths[stepped]
                    lengths[stepped] += 1
                    terminated[stepped] |= ended
                    finished += int((ended | cut).sum())
                    live_rows.append(next_rows)
                    observations.append(next_observations)
                bar.update(finished)
                bar.set_postfix(real_steps=f"{int(lengths.sum()):,}", refresh=False)
    finally:
        for shard in shards:
            shard.close()
    return RealEvaluation(
        env=task.name,
        returns=returns.reshape(count, episodes),
        lengths=lengths.reshape(count, episodes),
        terminated=terminated.reshape(count, episodes),
        seeds=seeds,
        wall_seconds=time.perf_counter() - started,
        startup_seconds=startup_seconds,
        workers=workers,
        discounted_returns=discounted.reshape(count, episodes) if discount is not None else None,
        discount=discount,
        trajectories=RealTrajectories(states, acted, step_rewards, lengths.copy(), terminated.copy())
        if record
        else None,
    )

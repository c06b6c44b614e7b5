"""A shard of real MuJoCo environments that runs a queue of seeded episodes, in this or a worker process.

This module imports neither torch nor the rest of the evaluator, so that a spawned worker starts in well
under a second: the worker only steps MuJoCo, the policy forward stays with the caller.

A shard owns a fixed number of *slots* (environment instances) and a queue of episodes ``(row, seed)``.
A slot whose episode ends is reset at once with the next queued episode's seed, so a shard never steps a
finished episode and holds ``slots`` environments however many episodes it runs (each Walker2d instance is
about 1 MB). Gymnasium's ``SyncVectorEnv`` / ``AsyncVectorEnv`` step every sub-environment on every call,
finished or not; a pool's episodes end at very different times (a falling hopper after 20 steps, a runner
at the 1000-step limit), so stepping only live slots is what keeps the cost equal to the real steps taken.
``reset(seed=...)`` reseeds an environment completely, so an episode's trajectory depends only on its seed
and its policy's actions, never on which slot or shard ran it.
"""

from __future__ import annotations

import traceback
from multiprocessing.connection import Connection

import gymnasium as gym
import numpy as np


class EnvironmentShard:
    """Runs episodes ``rows[i]`` with seeds ``seeds[i]`` in order, on at most ``slots`` environments at once.

    :param gym_id: Gymnasium id (``Hopper-v5``); ``gym.make`` adds the 1000-step time limit.
    :param rows: the global episode index of every queued episode, in the order they start.
    :param seeds: the reset seed of every queued episode.
    :param slots: the number of environment instances.
    """

    def __init__(self, gym_id: str, rows: list[int], seeds: list[int], slots: int) -> None:
        self.queue = list(zip(rows, seeds, strict=True))[::-1]  # popped from the end: first row first
        count = max(1, min(slots, len(rows)))
        self.envs = [gym.make(gym_id) for _ in range(count)]
        self.slot_row = np.full(count, -1, dtype=np.int64)
        self.observations = np.zeros((count, self.envs[0].observation_space.shape[0]))

    def _start(self, slot: int) -> None:
        if self.queue:
            row, seed = self.queue.pop()
            self.observations[slot] = self.envs[slot].reset(seed=seed)[0]
            self.slot_row[slot] = row
        else:
            self.slot_row[slot] = -1

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        """Start the first episodes; return ``(rows, observations)`` of the live slots."""
        for slot in range(len(self.envs)):
            self._start(slot)
        live = self.slot_row >= 0
        return self.slot_row[live].copy(), self.observations[live].copy()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """Step every live slot with its row of ``actions`` (in the order :meth:`reset` / :meth:`step` gave).

        :return: ``(stepped_rows, rewards, terminated, truncated, reached, rows, observations)``: the episode
            each reward belongs to with its flags and the observation the step reached (an episode's final one
            included, which the slot's reset then replaces), then the live slots' episodes and observations for
            the next action (a slot whose episode ended already holds its next episode's first observation).
        """
        live = np.flatnonzero(self.slot_row >= 0)
        stepped_rows = self.slot_row[live].copy()
        rewards = np.zeros(live.size)
        terminated = np.zeros(live.size, bool)
        truncated = np.zeros(live.size, bool)
        reached = np.zeros((live.size, self.observations.shape[1]))
        for position, slot in enumerate(
            live
        ):  # MuJoCo steps one environment at a time, as SyncVectorEnv does
            observation, reward, end, cut, _ = self.envs[slot].step(actions[position])
            self.observations[slot] = observation
            reached[position] = observation
            rewards[position], terminated[position], truncated[position] = reward, end, cut
            if end or cut:
                self._start(slot)
        alive = self.slot_row >= 0
        return (
            stepped_rows,
            rewards,
            terminated,
            truncated,
            reached,
            self.slot_row[alive].copy(),
            self.observations[alive].copy(),
        )

    def close(self) -> None:
        for env in self.envs:
            env.close()


def serve(connection: Connection, gym_id: str, rows: list[int], seeds: list[int], slots: int) -> None:
    """A worker process's loop: build a shard, then answer ``("reset",)``, ``("step", actions)``, ``("close",)``.

    Every answer is ``("ok", payload)``, or ``("error", traceback)`` after which the worker exits, so that the
    caller raises instead of waiting forever.
    """
    shard = None
    try:
        shard = EnvironmentShard(gym_id, rows, seeds, slots)
        while True:
            message = connection.recv()
            if message[0] == "reset":
                connection.send(("ok", shard.reset()))
            elif message[0] == "step":
                connection.send(("ok", shard.step(message[1])))
            else:
                break
    except Exception:
        connection.send(("error", traceback.format_exc()))
    finally:
        if shard is not None:
            shard.close()
        connection.close()

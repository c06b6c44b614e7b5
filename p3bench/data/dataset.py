"""The in-memory offline dataset in D4RL's flat layout, with its episode structure and content hash."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Array keys of D4RL's HDF5 layout, in the order they are hashed and written.
ARRAY_KEYS: tuple[str, ...] = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminals",
    "timeouts",
)
FLOAT_KEYS = ("observations", "actions", "rewards", "next_observations")
BOOL_KEYS = ("terminals", "timeouts")


@dataclass
class OfflineDataset:
    """Transitions ``(s, a, r, s', terminal, timeout)`` stored flat, episodes back to back.

    An episode ends at a step whose ``terminals`` (the environment terminated: no bootstrap) or
    ``timeouts`` (truncation by a time limit or by the end of collection: bootstrap) flag is set;
    a final step with neither flag ends an unfinished episode.

    :param metadata: HDF5 attributes (env id, dataset type, behaviour policy, seed, ...).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """The six D4RL arrays by key."""
        return {key: getattr(self, key) for key in ARRAY_KEYS}

    @property
    def episode_ends(self) -> np.ndarray:
        """Index of the last step of every episode (the final step counts even when unflagged)."""
        ends = np.flatnonzero(self.terminals | self.timeouts)
        if len(self) and (ends.size == 0 or ends[-1] != len(self) - 1):
            ends = np.append(ends, len(self) - 1)
        return ends

    @property
    def episode_starts(self) -> np.ndarray:
        """Index of the first step of every episode."""
        ends = self.episode_ends
        return np.concatenate([[0], ends[:-1] + 1]).astype(np.int64) if ends.size else ends

    @property
    def num_episodes(self) -> int:
        return int(self.episode_ends.size)

    @property
    def initial_observations(self) -> np.ndarray:
        """Observations at episode starts: the empirical initial-state distribution rho_0 hat."""
        return self.observations[self.episode_starts]

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of every episode (vectorized with ``np.add.reduceat``)."""
        if not len(self):
            return np.zeros(0)
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts)

    def episode_lengths(self) -> np.ndarray:
        """Number of steps of every episode."""
        return self.episode_ends - self.episode_starts + 1

    def complete_episode_mask(self) -> np.ndarray:
        """True for episodes that ended by termination or by the environment's time limit.

        Episodes cut by the end of collection (or by the end of the file) are not complete; their
        returns would bias a score downwards. A ``timeouts`` flag at the time limit counts as complete;
        the ``max_episode_steps`` metadata tells them apart when present.
        """
        ends = self.episode_ends
        limit = int(self.metadata.get("max_episode_steps", 0) or 0)
        terminated = self.terminals[ends]
        if limit:
            return terminated | (self.episode_lengths() >= limit)
        return terminated | self.timeouts[ends]

    def content_hash(self) -> str:
        """SHA-256 of the six arrays (dtype, shape and bytes, in :data:`ARRAY_KEYS` order)."""
        digest = hashlib.sha256()
        for key in ARRAY_KEYS:
            array = np.ascontiguousarray(getattr(self, key))
            digest.update(f"{key}:{array.dtype.str}:{array.shape};".encode())
            digest.update(array.tobytes())
        return digest.hexdigest()

    @classmethod
    def concatenate(
        cls, parts: list[OfflineDataset], metadata: dict[str, Any] | None = None
    ) -> OfflineDataset:
        """Join datasets end to end (each part must end on an episode boundary to keep episodes intact)."""
        joined = {key: np.concatenate([getattr(part, key) for part in parts]) for key in ARRAY_KEYS}
        return cls(**joined, metadata=dict(metadata or {}))

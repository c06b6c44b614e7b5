"""Reference vectors in the normalized objective space: Eq. (5) and the Pareto extension of Eq. (8)."""

from __future__ import annotations

import numpy as np


def reference_vectors(count: int, tau_a: float = 0.1, tau_b: float = 0.9) -> np.ndarray:
    """Eq. (5): ``v_i = (tau_b - (i - 1) tau_c, tau_a + (i - 1) tau_c)``, ``tau_c = (tau_b - tau_a) / (n - 1)``.

    ``v_1 = (tau_b, tau_a)`` favours the model return, ``v_n = (tau_a, tau_b)`` the uncertainty objective.

    :return: shape ``(count, 2)``; one vector ``(tau_b, tau_a)`` when ``count == 1``.
    """
    if not 0.0 < tau_a < tau_b < 1.0:
        raise ValueError(f"Eq. (5) needs 0 < tau_a < tau_b < 1, got tau_a={tau_a}, tau_b={tau_b}")
    if count < 1:
        raise ValueError("at least one reference vector")
    if count == 1:
        return np.array([[tau_b, tau_a]])
    tau_c = (tau_b - tau_a) / (count - 1)
    steps = np.arange(count)
    return np.stack([tau_b - steps * tau_c, tau_a + steps * tau_c], axis=1)


def extension_vectors(vector: np.ndarray, epsilon: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (8): ``v+ = v + (epsilon, -epsilon)`` and ``v- = v - (epsilon, -epsilon)``, ``0 < epsilon < tau_a``."""
    shift = np.array([epsilon, -epsilon])
    return np.asarray(vector, dtype=np.float64) + shift, np.asarray(vector, dtype=np.float64) - shift

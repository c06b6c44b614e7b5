"""The min-norm problem of Eq. (7): the MGDA direction (Desideri, 2012).

``min_alpha || sum_i alpha_i g_i ||_2`` over the simplex, from the Gram matrix ``G_ij = g_i . g_j``:

- two vectors: the exact closed form ``gamma = clip((G22 - G12) / (G11 + G22 - 2 G12), 0, 1)``;
- three or more: Frank-Wolfe over the simplex (Jaggi, 2013) in its away-step form (Lacoste-Julien and
  Jaggi, 2015), which converges linearly where plain Frank-Wolfe zig-zags towards an optimum inside a face;
  every step is an exact line search, and it stops on the duality gap. It starts from the best pair's closed
  form, its iteration counter does advance, and weights are clipped to [0, 1] only (the widely copied
  reference implementation does neither).
"""

from __future__ import annotations

import numpy as np


def two_vector_min_norm(g11: float, g12: float, g22: float) -> float:
    """``gamma`` minimizing ``|| gamma a + (1 - gamma) b ||^2`` given ``a.a``, ``a.b``, ``b.b``."""
    denominator = g11 + g22 - 2.0 * g12
    if denominator <= 1e-20:  # a == b: every gamma gives the same point
        return 0.5
    return float(np.clip((g22 - g12) / denominator, 0.0, 1.0))


def min_norm_weights(gram: np.ndarray, iterations: int = 1000, tolerance: float = 1e-8) -> np.ndarray:
    """Weights ``alpha`` on the simplex minimizing ``alpha^T G alpha`` (Eq. 7).

    :param gram: the Gram matrix of the gradients, shape ``(m, m)``.
    :param iterations: Frank-Wolfe steps at most.
    :param tolerance: stop when the Frank-Wolfe duality gap ``alpha^T G alpha - min_i (G alpha)_i`` (an upper
        bound on the distance to the optimum of ``alpha^T G alpha``) falls below it, relative to ``max G_ii``.
    :return: ``alpha`` of shape ``(m,)``, non-negative, summing to 1.
    """
    gram = np.asarray(gram, dtype=np.float64)
    count = gram.shape[0]
    if count == 1:
        return np.ones(1)
    if count == 2:
        gamma = two_vector_min_norm(gram[0, 0], gram[0, 1], gram[1, 1])
        return np.array([gamma, 1.0 - gamma])
    # start from the best pair's closed form, as in Sener & Koltun (2018)
    best, alpha = np.inf, np.full(count, 1.0 / count)
    for i in range(count):
        for j in range(i + 1, count):
            gamma = two_vector_min_norm(gram[i, i], gram[i, j], gram[j, j])
            value = (
                gamma**2 * gram[i, i] + 2 * gamma * (1 - gamma) * gram[i, j] + (1 - gamma) ** 2 * gram[j, j]
            )
            if value < best:
                best, alpha = value, np.zeros(count)
                alpha[i], alpha[j] = gamma, 1.0 - gamma
    scale = max(float(np.max(np.diag(gram))), 1e-300)
    for _ in range(iterations):
        gradient = gram @ alpha  # half the gradient of alpha^T G alpha
        toward = int(np.argmin(gradient))
        support = np.flatnonzero(alpha > 0)
        away = int(support[np.argmax(gradient[support])])
        gap = float(alpha @ gradient - gradient[toward])  # Frank-Wolfe duality gap
        if gap <= tolerance * scale:
            break
        if gradient[toward] - alpha @ gradient <= alpha @ gradient - gradient[away] or alpha[away] >= 1.0:
            direction = -alpha.copy()
            direction[toward] += 1.0
            largest = 1.0
        else:  # an away step: move weight off the worst vertex in use (linear convergence on the simplex)
            direction = alpha.copy()
            direction[away] -= 1.0
            largest = alpha[away] / (1.0 - alpha[away])
        curvature = float(direction @ gram @ direction)
        if curvature <= 1e-30:
            break
        step = float(np.clip(-(gradient @ direction) / curvature, 0.0, largest))  # exact line search
        alpha = alpha + step * direction
        alpha[np.abs(alpha) < 1e-15] = 0.0
    alpha = np.clip(alpha, 0.0, None)
    return alpha / alpha.sum()


def min_norm_direction(gradients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The MGDA direction ``sum_i alpha_i g_i`` for gradients stacked as rows, and its weights ``alpha``."""
    gradients = np.asarray(gradients, dtype=np.float64)
    alpha = min_norm_weights(gradients @ gradients.T)
    return alpha @ gradients, alpha

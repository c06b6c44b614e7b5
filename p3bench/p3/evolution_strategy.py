"""Antithetic evolution strategies: the gradient estimator of Eqs. (21)-(22) with rank shaping (A.6 (3)).

``grad F_nu(theta) = 1 / (2 k nu) sum_i [F(theta + nu eps_i) - F(theta - nu eps_i)] eps_i`` (Eq. 21), with
``F = (J^r, J^u, Psi)`` (Eq. 22) evaluated on one trajectory per perturbed policy. All three gradients come
from the same 2k rollouts. With rank shaping, each objective's 2k values are replaced by OpenAI-ES's
centered ranks (ranks over the 2k values in [0, 2k - 1], divided by 2k - 1, minus 0.5), so that outlier
perturbations carry no more weight than any other; the objectives then share one scale, which suits MGDA.
"""

from __future__ import annotations

import torch


def centered_ranks(values: torch.Tensor) -> torch.Tensor:
    """Centered ranks over the last dimension: ``rank / (count - 1) - 0.5`` in [-0.5, 0.5] (ties by order)."""
    count = values.shape[-1]
    ranks = torch.empty_like(values)
    order = values.argsort(dim=-1)
    positions = torch.arange(count, dtype=values.dtype, device=values.device).expand_as(values)
    ranks.scatter_(-1, order, positions)
    return ranks / max(count - 1, 1) - 0.5


def antithetic_gradients(
    perturbations: torch.Tensor,
    values_plus: torch.Tensor,
    values_minus: torch.Tensor,
    nu: float,
    rank_shaping: bool = True,
) -> torch.Tensor:
    """ES gradients of several objectives for several policies at once (Eq. 21).

    :param perturbations: ``eps``, shape ``(policies, k, parameters)``.
    :param values_plus: ``F(theta + nu eps_i)``, shape ``(policies, k, objectives)``.
    :param values_minus: ``F(theta - nu eps_i)``, same shape.
    :param rank_shaping: replace each objective's 2k values of a policy by centered ranks; without it the
        values are used as given (callers pass normalized objectives so that objectives share a scale).
    :return: shape ``(policies, objectives, parameters)``.
    """
    k = perturbations.shape[1]
    if rank_shaping:
        shaped = centered_ranks(torch.cat([values_plus, values_minus], dim=1).transpose(1, 2))  # (n, m, 2k)
        difference = shaped[..., :k] - shaped[..., k:]
    else:
        difference = (values_plus - values_minus).transpose(1, 2)
    return torch.bmm(difference, perturbations) / (2.0 * k * nu)

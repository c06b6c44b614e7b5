"""Antithetic evolution strategies: the gradient estimator of Eqs. (21)-(22) with rank shaping (A.6 (3)).

``grad F_nu(theta) = 1 / (2 k nu) sum_i [F(theta + nu eps_i) - F(theta - nu eps_i)] eps_i`` (Eq. 21), with
``F = (J^r, J^u, Psi)`` (Eq. 22) evaluated on one trajectory per perturbed policy. All three gradients come
from the same 2k rollouts. With rank shaping, each objective's 2k values are replaced by OpenAI-ES's
centered ranks (ranks over the 2k values in [0, 2k - 1], divided by 2k - 1, minus 0.5), so that outlier
perturbations carry no more weight than any other; the objectives then share one scale, which suits MGDA.

Two step rules (:data:`p3bench.p3.config.STEP_RULES`), which differ only in the factor before the sum:

- ``paper``: Eq. (21) as it reads, ``1 / (2 k nu)``, applied to the (rank-shaped) values. With centered
  ranks the sum no longer estimates a gradient of F's scale, so ``1 / nu`` sets the step's length: Table 4's
  (eta, nu, k) = (0.02, 0.03, 30) then move ``eta / (2 k nu) ~ 0.011`` per unit of the sum.
- ``ars``: ARS's update (Mania et al. 2018, Alg. 2 with all b = k directions),
  ``alpha / (b sigma_R) sum_i (r_i+ - r_i-) eps_i``, with sigma_R the (population) std of the 2k values
  used (after rank shaping, when on) of that policy and objective, and no ``1 / nu``: the step is
  invariant to nu's scale and to the values' scale. Table 4's (eta, nu, k) for HalfCheetah are ARS's
  HalfCheetah settings (Mania et al. 2018, Table 9), which were tuned for this rule.

``paper`` is the default until the runs on hopper-random and halfcheetah-random decide (issue 15, item 3).
"""

from __future__ import annotations

import torch


def centered_ranks(values: torch.Tensor) -> torch.Tensor:
    """Centered ranks over the last dimension: ``rank / (count - 1) - 0.5`` in [-0.5, 0.5].

    Equal values get distinct ranks in ``argsort``'s order (not stable: arbitrary but deterministic on one
    machine), as OpenAI-ES's ``compute_centered_ranks`` does; so a tied antithetic pair adds ``+-1 / (2k - 1)``
    of noise to its direction instead of nothing. Ties arise mostly at the objective floor of Eq. (6)
    (:data:`~p3bench.p3.normalization.OBJECTIVE_FLOOR`). Kept so that runs stay comparable (README, "P3").
    """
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
    step_rule: str = "paper",
) -> torch.Tensor:
    """ES gradients of several objectives for several policies at once (Eq. 21, or ARS's update).

    :param perturbations: ``eps``, shape ``(policies, k, parameters)``.
    :param values_plus: ``F(theta + nu eps_i)``, shape ``(policies, k, objectives)``.
    :param values_minus: ``F(theta - nu eps_i)``, same shape.
    :param rank_shaping: replace each objective's 2k values of a policy by centered ranks; without it the
        values are used as given (callers pass normalized objectives so that objectives share a scale).
    :param step_rule: ``paper`` (``1 / (2 k nu)``, Eq. 21) or ``ars`` (``1 / (k sigma_R)``, no ``nu``).
    :return: shape ``(policies, objectives, parameters)``.
    """
    k = perturbations.shape[1]
    values = torch.cat([values_plus, values_minus], dim=1).transpose(1, 2)  # (n, m, 2k)
    if rank_shaping:
        values = centered_ranks(values)
    difference = values[..., :k] - values[..., k:]
    summed = torch.bmm(difference, perturbations)
    if step_rule == "paper":
        return summed / (2.0 * k * nu)
    if step_rule == "ars":
        # all 2k values equal: every difference is 0, so any positive floor gives the zero step
        sigma = values.std(dim=-1, correction=0).clamp_min(torch.finfo(values.dtype).tiny)
        return summed / (k * sigma[..., None])
    raise ValueError(f"unknown ES step rule {step_rule!r}: use 'paper' or 'ars'")

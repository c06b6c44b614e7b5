"""Algorithm 2: one update direction of the two-stage method for the constrained problem of Eq. (6).

For each policy (batched over the n policies of Algorithm 1):

- line 2: if ``Psi(pi, v) < psi`` the policy is in the *correction stage*;
  line 3: it ascends ``J^r`` when ``J^r / J^u < v^1 / v^2`` (return lags its target share), else ``J^u``
  (lines 4-8);
- otherwise, the *ascending stage* (lines 9-12): MGDA on ``F = (J^r, J^u, Psi)``, the direction
  ``alpha* . grad F`` with ``alpha*`` from the min-norm problem of Eq. (7).

The caller applies the plain step ``theta <- theta + eta * direction`` (lines 5, 8, 12; no Adam).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from p3bench.p3.constraint import constraint_value
from p3bench.p3.min_norm import min_norm_weights
from p3bench.p3.normalization import OBJECTIVE_FLOOR

CORRECT_RETURN, CORRECT_UNCERTAINTY, ASCEND = 0, 1, 2
STAGE_NAMES = ("correction: J^r", "correction: J^u", "ascending: MGDA")


@dataclass(frozen=True)
class TwoStageStep:
    """The outcome of Algorithm 2 for a batch of policies.

    :param direction: ``(policies, parameters)``, to be scaled by the step size.
    :param stage: ``(policies,)``, one of :data:`CORRECT_RETURN`, :data:`CORRECT_UNCERTAINTY`, :data:`ASCEND`.
    :param weights: ``(policies, 3)``, the weights on ``(J^r, J^u, Psi)``'s gradients actually used.
    :param constraint: ``(policies,)``, Psi at the current policies.
    """

    direction: torch.Tensor
    stage: torch.Tensor
    weights: torch.Tensor
    constraint: torch.Tensor


def two_stage_step(
    objectives: torch.Tensor, references: torch.Tensor, gradients: torch.Tensor, psi: float = -1e-3
) -> TwoStageStep:
    """Algorithm 2, lines 2-12, for ``n`` policies.

    :param objectives: normalized ``J(theta_t)``, shape ``(n, 2)`` (estimated by the caller's stated rule).
    :param references: the reference vectors ``v_i``, shape ``(n, 2)``.
    :param gradients: gradients of ``(J^r, J^u, Psi)``, shape ``(n, 3, parameters)``.
    :param psi: the constraint threshold (Table 4: -1e-3).
    """
    constraint = constraint_value(objectives, references)
    floored = objectives.clamp_min(OBJECTIVE_FLOOR)
    references = references.to(objectives)
    return_lags = floored[:, 0] / floored[:, 1] < references[:, 0] / references[:, 1]
    stage = torch.where(
        constraint < psi,
        torch.where(return_lags, CORRECT_RETURN, CORRECT_UNCERTAINTY),
        torch.full_like(return_lags, ASCEND, dtype=torch.long),
    ).long()
    weights = torch.zeros(objectives.shape[0], 3, dtype=gradients.dtype, device=gradients.device)
    weights[stage == CORRECT_RETURN, 0] = 1.0
    weights[stage == CORRECT_UNCERTAINTY, 1] = 1.0
    for policy in torch.nonzero(stage == ASCEND).flatten().tolist():
        gram = (gradients[policy] @ gradients[policy].T).double().cpu().numpy()
        weights[policy] = torch.as_tensor(min_norm_weights(gram).astype(np.float64), dtype=gradients.dtype)
    direction = torch.einsum("nm,nmp->np", weights, gradients)
    return TwoStageStep(direction=direction, stage=stage, weights=weights, constraint=constraint)

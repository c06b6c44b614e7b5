"""The constraint of Eq. (6): ``Psi(pi, v) = -KL(v / ||v||_1 || J(pi) / ||J(pi)||_1) >= psi``."""

from __future__ import annotations

import torch

from p3bench.p3.normalization import OBJECTIVE_FLOOR


def constraint_value(objectives: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Psi of Eq. (6) for normalized objectives ``(..., 2)`` and reference vectors broadcastable to them.

    Eq. (6) needs ``J > 0``: values below :data:`~p3bench.p3.normalization.OBJECTIVE_FLOOR` are raised to it
    (a policy at the nadir of an objective then has a large but finite KL, and the correction stage moves it).
    """
    objectives = objectives.clamp_min(OBJECTIVE_FLOOR)
    reference = reference.to(objectives)
    p = reference / reference.sum(dim=-1, keepdim=True)
    q = objectives / objectives.sum(dim=-1, keepdim=True)
    return -(p * (p.log() - q.log())).sum(dim=-1)

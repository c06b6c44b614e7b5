"""The "0-1 normalized objective space" of section 4.2.1, which the paper does not define.

Choice (after RVEA, Cheng et al. 2016, which the paper cites): an ideal / nadir normalization whose bounds
are the element-wise maximum (ideal) and minimum (nadir) of the objective values of the *current
population*: every trajectory that the ES step rolled out, for all n policies and their 2k perturbations.
The bounds are computed once per ES step and held fixed for every value of that step (the policies'
J estimates, the perturbed values whose differences give the gradients, and Psi).

Why: the raw objectives live on unrelated scales (J^r can be negative, e.g. on halfcheetah-random; J^u lies
in [0, H]), and a fixed box from the data (e.g. H * max reward) puts every policy in a corner where most
reference vectors are unreachable. The population box always spans [0, 1] in both objectives, so every v_i
is reachable by moving relative to the other policies, and it adapts as the pool spreads out (as RVEA's
reference vectors adapt to the population's range). The cost is that the targets are relative: a policy
aimed at v_1 = (0.9, 0.1) seeks the high-return, high-uncertainty end of the current pool.

Values are floored at :data:`OBJECTIVE_FLOOR` after normalizing, because Psi (Eq. 6) needs J > 0.

A second box (``P3Config.objective_box = "policy-means"``, issue 15, not the default): the bounds are the
element-wise max and min of the n policies' *mean* objectives, the very points Algorithm 2 tests (lines 2-3).
The population box spans single rollouts, which can reach far past any policy's mean, so the means may fill only
a sliver of it (a median 0.19 of the J^r axis on halfcheetah-medium-replay) and the extreme reference vectors
lie outside what any policy can be tested at. With the policy-mean box the means span [0, 1] in both
objectives by construction; single rollouts then fall outside it, so their values are used unfloored where the
floor is not needed (:meth:`ObjectiveNormalizer.affine`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: Normalized objectives are kept at or above this, so that Psi's KL divergence stays finite.
OBJECTIVE_FLOOR = 1e-3
#: A box narrower than this (all policies alike, e.g. right after behaviour cloning) is widened to it.
MINIMUM_SPAN = 1e-8


@dataclass(frozen=True)
class ObjectiveNormalizer:
    """Affine map of raw objectives into the 0-1 box ``(J - nadir) / (ideal - nadir)``, floored."""

    ideal: torch.Tensor
    nadir: torch.Tensor

    @classmethod
    def from_population(cls, values: torch.Tensor) -> ObjectiveNormalizer:
        """Bounds from raw objective values of shape ``(..., objectives)`` (all trajectories of one ES step)."""
        flat = values.reshape(-1, values.shape[-1])
        return cls(ideal=flat.max(dim=0).values, nadir=flat.min(dim=0).values)

    @classmethod
    def from_policy_means(cls, values: torch.Tensor) -> ObjectiveNormalizer:
        """Bounds from the policies' mean objectives: ``values`` of shape ``(policies, rollouts, objectives)``."""
        return cls.from_population(values.mean(dim=1))

    @classmethod
    def identity(cls, objectives: int = 2) -> ObjectiveNormalizer:
        """The map that leaves values already in [0, 1] unchanged (for problems with known bounds)."""
        return cls(ideal=torch.ones(objectives), nadir=torch.zeros(objectives))

    def affine(self, values: torch.Tensor) -> torch.Tensor:
        """``(J - nadir) / (ideal - nadir)`` without the floor: values outside the box keep their order."""
        span = (self.ideal - self.nadir).clamp_min(MINIMUM_SPAN).to(values)
        return (values - self.nadir.to(values)) / span

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        return self.affine(values).clamp_min(OBJECTIVE_FLOOR)

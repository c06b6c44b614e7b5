"""P3's building blocks against known answers: Eqs. (5)-(8), (21), Algorithm 2 on the setting of Fig. 2."""

import itertools

import numpy as np
import pytest
import torch

from p3bench.p3.constraint import constraint_value
from p3bench.p3.evolution_strategy import antithetic_gradients, centered_ranks
from p3bench.p3.min_norm import min_norm_direction, min_norm_weights, two_vector_min_norm
from p3bench.p3.normalization import OBJECTIVE_FLOOR, ObjectiveNormalizer
from p3bench.p3.reference_vectors import extension_vectors, reference_vectors
from p3bench.p3.two_stage import ASCEND, CORRECT_RETURN, CORRECT_UNCERTAINTY, two_stage_step


def test_reference_vectors_eq5_and_extension_eq8():
    vectors = reference_vectors(5, 0.1, 0.9)
    np.testing.assert_allclose(vectors, [[0.9, 0.1], [0.7, 0.3], [0.5, 0.5], [0.3, 0.7], [0.1, 0.9]])
    plus, minus = extension_vectors(vectors[1], 0.05)
    np.testing.assert_allclose(plus, [0.75, 0.25])
    np.testing.assert_allclose(minus, [0.65, 0.35])
    with pytest.raises(ValueError, match="tau_a < tau_b"):
        reference_vectors(5, 0.9, 0.1)


def _brute_force_min_norm(gram: np.ndarray, resolution: int = 200) -> float:
    count = gram.shape[0]
    best = np.inf
    for cells in itertools.product(range(resolution + 1), repeat=count - 1):
        if sum(cells) > resolution:
            continue
        alpha = np.array([*cells, resolution - sum(cells)]) / resolution
        best = min(best, alpha @ gram @ alpha)
    return best


@pytest.mark.parametrize("count", [2, 3, 4])
def test_min_norm_matches_brute_force_over_the_simplex(count):
    rng = np.random.default_rng(count)
    for _ in range(8):
        gradients = rng.standard_normal((count, 6))
        gram = gradients @ gradients.T
        alpha = min_norm_weights(gram)
        assert alpha.min() >= 0 and alpha.sum() == pytest.approx(1.0)
        resolution = 400 if count == 2 else (120 if count == 3 else 40)
        assert alpha @ gram @ alpha <= _brute_force_min_norm(gram, resolution) + 1e-9


def test_min_norm_known_cases():
    assert two_vector_min_norm(1.0, 0.0, 1.0) == pytest.approx(0.5)  # orthogonal unit vectors: the midpoint
    assert two_vector_min_norm(1.0, 2.0, 4.0) == 1.0  # b = 2a: a alone is shortest
    direction, alpha = min_norm_direction(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    np.testing.assert_allclose(direction, [0.5, 0.5], atol=1e-6)
    # the MGDA direction does not decrease any objective: g_i . d >= |d|^2 > 0
    rng = np.random.default_rng(0)
    gradients = rng.standard_normal((3, 10)) + 2.0
    direction, _ = min_norm_direction(gradients)
    assert np.all(gradients @ direction >= direction @ direction - 1e-8)


def test_constraint_is_zero_on_the_reference_ray_and_negative_elsewhere():
    reference = torch.tensor([0.7, 0.3])
    assert constraint_value(torch.tensor([0.35, 0.15]), reference).item() == pytest.approx(0.0, abs=1e-7)
    off = constraint_value(torch.tensor([0.3, 0.7]), reference).item()
    p, q = np.array([0.7, 0.3]), np.array([0.3, 0.7])
    assert off == pytest.approx(-(p * np.log(p / q)).sum(), rel=1e-5)
    # J <= 0 is floored, so Psi stays finite
    assert np.isfinite(constraint_value(torch.tensor([0.0, -1.0]), reference).item())


def test_normalizer_maps_population_box_to_unit_box():
    values = torch.tensor([[-300.0, 10.0], [-100.0, 50.0], [-200.0, 30.0]])  # negative returns (hc-random)
    normalizer = ObjectiveNormalizer.from_population(values)
    normalized = normalizer(values)
    np.testing.assert_allclose(
        normalized.numpy(), [[OBJECTIVE_FLOOR, OBJECTIVE_FLOOR], [1.0, 1.0], [0.5, 0.5]]
    )
    # identical policies (right after behaviour cloning) do not divide by zero
    assert torch.isfinite(ObjectiveNormalizer.from_population(torch.ones(4, 2))(torch.ones(4, 2))).all()


def test_centered_ranks():
    ranks = centered_ranks(torch.tensor([[3.0, -1.0, 10.0, 0.0]]))
    np.testing.assert_allclose(ranks.numpy(), [[1 / 6, -0.5, 0.5, -1 / 6]], atol=1e-7)


def test_es_estimate_matches_the_true_gradient_of_a_quadratic():
    torch.manual_seed(0)
    dimension, k, nu = 8, 4000, 0.05
    matrix = torch.randn(dimension, dimension) / 3
    hessian = -(matrix @ matrix.T) - torch.eye(dimension)
    theta = torch.randn(dimension)

    def objective(x: torch.Tensor) -> torch.Tensor:
        return 0.5 * torch.einsum("...i,ij,...j->...", x, hessian, x)

    eps = torch.randn(1, k, dimension)
    plus = objective(theta + nu * eps)[..., None]
    minus = objective(theta - nu * eps)[..., None]
    estimate = antithetic_gradients(eps, plus, minus, nu, rank_shaping=False)[0, 0]
    truth = hessian @ theta
    # antithetic ES is unbiased for a quadratic; with 4000 pairs the error is a few percent
    cosine = torch.nn.functional.cosine_similarity(estimate, truth, dim=0)
    assert cosine > 0.99 and (estimate.norm() / truth.norm()).item() == pytest.approx(1.0, rel=0.05)
    shaped = antithetic_gradients(eps, plus, minus, nu, rank_shaping=True)[0, 0]
    assert torch.nn.functional.cosine_similarity(shaped, truth, dim=0) > 0.95  # ranks keep the direction


def _hand_case() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """k = 2 unit perturbations in 2-D, one objective: F(+eps) = (4, 1), F(-eps) = (2, 3)."""
    eps = torch.eye(2)[None]
    return eps, torch.tensor([[[4.0], [1.0]]]), torch.tensor([[[2.0], [3.0]]])


@pytest.mark.parametrize(
    ("rank_shaping", "step_rule", "expected"),
    [
        # differences (2, -2); 1 / (2 k nu) = 1 / 2
        (False, "paper", [1.0, -1.0]),
        # values (4, 1, 2, 3): population std sqrt(1.25); 1 / (k sigma) = 1 / (2 sqrt(1.25))
        (False, "ars", [2.0 / (2.0 * 1.25**0.5), -2.0 / (2.0 * 1.25**0.5)]),
        # centered ranks (1/2, -1/2, -1/6, 1/6): differences (2/3, -2/3), times 1 / 2
        (True, "paper", [1.0 / 3.0, -1.0 / 3.0]),
        # the ranks' std is sqrt(5) / 6: (2/3) / (2 sqrt(5) / 6) = 2 / sqrt(5)
        (True, "ars", [2.0 / 5**0.5, -2.0 / 5**0.5]),
    ],
)
def test_both_step_rules_on_a_hand_computed_case(rank_shaping, step_rule, expected):
    eps, plus, minus = _hand_case()
    gradient = antithetic_gradients(eps, plus, minus, 0.5, rank_shaping, step_rule)
    assert gradient.shape == (1, 1, 2)
    np.testing.assert_allclose(gradient[0, 0].numpy(), expected, rtol=1e-6)


def test_ars_step_is_independent_of_nu_and_of_the_values_scale_and_the_paper_step_is_not():
    generator = torch.Generator().manual_seed(0)
    eps = torch.randn(3, 6, 5, generator=generator)
    plus, minus = torch.randn(3, 6, 2, generator=generator), torch.randn(3, 6, 2, generator=generator)
    for shaping in (False, True):
        small = antithetic_gradients(eps, plus, minus, 0.01, shaping, "ars")
        large = antithetic_gradients(eps, 100.0 * plus, 100.0 * minus, 1.0, shaping, "ars")
        torch.testing.assert_close(small, large)
        paper_small = antithetic_gradients(eps, plus, minus, 0.01, shaping, "paper")
        paper_large = antithetic_gradients(eps, plus, minus, 1.0, shaping, "paper")
        torch.testing.assert_close(paper_small, 100.0 * paper_large)
    # every value equal: the zero step, not a division by zero
    flat = antithetic_gradients(eps, torch.ones(3, 6, 2), torch.ones(3, 6, 2), 0.03, False, "ars")
    assert torch.equal(flat, torch.zeros_like(flat))


def test_correction_stage_ascends_the_objective_that_line_3_says():
    references = torch.tensor([[0.9, 0.1], [0.1, 0.9], [0.5, 0.5]])
    objectives = torch.tensor([[0.5, 0.5], [0.5, 0.5], [0.4, 0.4]])  # first: return lags; second: J^u lags
    gradients = torch.randn(3, 3, 4)
    step = two_stage_step(objectives, references, gradients, psi=-1e-3)
    assert step.stage.tolist() == [CORRECT_RETURN, CORRECT_UNCERTAINTY, ASCEND]
    torch.testing.assert_close(step.direction[0], gradients[0, 0])
    torch.testing.assert_close(step.direction[1], gradients[1, 1])
    assert step.weights[2].sum().item() == pytest.approx(1.0) and (step.weights[2] >= 0).all()


# -- the setting of Fig. 2: Lin et al. (2019)'s problem, whose Pareto front is concave (non-convex) -------
SQRT_D = np.sqrt(2.0)


def _objectives(x: torch.Tensor) -> torch.Tensor:
    """Maximize J_1 = exp(-|x - 1/sqrt(d)|^2), J_2 = exp(-|x + 1/sqrt(d)|^2), both in (0, 1]."""
    center = torch.full_like(x, 1 / SQRT_D)
    return torch.stack([torch.exp(-((x - center) ** 2).sum(-1)), torch.exp(-((x + center) ** 2).sum(-1))], -1)


def _es_objectives(x: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    values = _objectives(x)
    return torch.cat([values, constraint_value(values, reference)[..., None]], dim=-1)


def _run_algorithm_2(reference: torch.Tensor, start: torch.Tensor, steps: int = 600) -> torch.Tensor:
    """Algorithm 2 with the ES estimator of Eq. (21) (k = 30, nu = 0.03, rank shaping), as P3 runs it.

    J(theta_t) is estimated as the mean over the 2k antithetic evaluations (P3's stated rule).
    """
    generator = torch.Generator().manual_seed(0)
    x, k, nu, eta = start.clone(), 30, 0.03, 0.03
    for _ in range(steps):
        eps = torch.randn(1, k, 2, generator=generator)
        plus, minus = _es_objectives(x + nu * eps, reference), _es_objectives(x - nu * eps, reference)
        gradients = antithetic_gradients(eps, plus, minus, nu)
        estimate = torch.cat([plus, minus], dim=1)[..., :2].mean(dim=1)
        x = x + eta * two_stage_step(estimate, reference[None], gradients, psi=-1e-3).direction[0]
    return x


def test_algorithm_2_reaches_every_targeted_region_including_the_concave_part():
    start = torch.tensor([0.3, -0.9])  # a common start, off the front
    finals = []
    for reference in torch.as_tensor(reference_vectors(5, 0.1, 0.9), dtype=torch.float32):
        x = _run_algorithm_2(reference, start)
        final = _objectives(x)
        finals.append(final)
        kl = -constraint_value(final, reference).item()
        assert kl <= 1e-3, f"v={reference.tolist()}: KL {kl:.2e} outside the targeted region"
        # and on the Pareto front: the Pareto set of this problem is the segment x_1 = x_2 in [-1/sqrt2, 1/sqrt2]
        assert abs(x[0] - x[1]).item() < 0.02, f"v={reference.tolist()}: x={x.tolist()} is not Pareto optimal"
    # the middle vector targets J_1 = J_2 on the concave part of the front: x = 0, J = (e^-1, e^-1)
    np.testing.assert_allclose(finals[2].numpy(), [np.exp(-1), np.exp(-1)], atol=0.02)
    # the pool is ordered along the front as the reference vectors are
    assert all(a[0] > b[0] and a[1] < b[1] for a, b in zip(finals[:-1], finals[1:], strict=True))


def test_weighted_sum_cannot_reach_the_concave_part():
    x = torch.tensor([0.3, -0.9])
    for _ in range(1500):
        x = x.detach().requires_grad_(True)
        (gradient,) = torch.autograd.grad(_objectives(x).mean(), x)  # equal weights (0.5, 0.5)
        x = x + 0.05 * gradient
    final = _objectives(x.detach())
    # equal weights end near an extreme of the front, far from the balanced point (e^-1, e^-1)
    assert abs(final[0] - final[1]).item() > 0.5


def test_policy_mean_box_spans_the_means_and_keeps_rollouts_order_outside_it():
    # two policies, three rollouts each: their means are (0, 10) and (10, 30)
    values = torch.tensor(
        [[[-5.0, 0.0], [0.0, 10.0], [5.0, 20.0]], [[8.0, 25.0], [10.0, 30.0], [12.0, 35.0]]]
    )
    normalizer = ObjectiveNormalizer.from_policy_means(values)
    np.testing.assert_allclose(normalizer.nadir.numpy(), [0.0, 10.0])
    np.testing.assert_allclose(normalizer.ideal.numpy(), [10.0, 30.0])
    means = normalizer(values.mean(dim=1))
    np.testing.assert_allclose(means.numpy(), [[OBJECTIVE_FLOOR, OBJECTIVE_FLOOR], [1.0, 1.0]])
    affine = normalizer.affine(values)
    # below the box the unfloored values keep their order (the floored ones would tie at OBJECTIVE_FLOOR)
    assert affine[0, 0, 0] < affine[0, 1, 0] and affine[0, 0, 0].item() == pytest.approx(-0.5)
    floored = normalizer(values)
    assert floored[0, 0, 0].item() == floored[0, 1, 0].item() == pytest.approx(OBJECTIVE_FLOOR)
    assert affine[1, 2, 1].item() == pytest.approx(1.25)  # above the box nothing is capped

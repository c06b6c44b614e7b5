"""Algorithm 1 end to end on a tiny model: budget accounting, the pool, the extension switch, resume."""

import dataclasses

import numpy as np
import pytest
import torch

from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.config import EnsembleConfig
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.dynamics.termination import termination_function
from p3bench.errors import P3BenchError
from p3bench.p3.algorithm import ParetoPolicyPool
from p3bench.p3.config import P3Config, p3_config
from p3bench.p3.objectives import ModelRandomness, rollout_objectives
from p3bench.p3.policy import BatchedPolicy, PolicyShape


def _dataset(length: int = 400, seed: int = 0) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    observations = rng.standard_normal((length, 17)).astype(np.float32)
    terminals = np.zeros(length, bool)
    timeouts = np.zeros(length, bool)
    timeouts[49::50] = True
    return OfflineDataset(
        observations=observations,
        actions=np.tanh(rng.standard_normal((length, 6))).astype(np.float32),
        rewards=rng.standard_normal(length).astype(np.float32),
        next_observations=observations + 0.01,
        terminals=terminals,
        timeouts=timeouts,
    )


def _model() -> ProbabilisticEnsemble:
    config = EnsembleConfig(members=3, elites=2, hidden_sizes=(16, 16))
    return ProbabilisticEnsemble(17, 6, config, generator=torch.Generator().manual_seed(0))


TINY = P3Config(
    perturbations=3,
    horizon=6,
    reference_count=2,
    guided_updates=3,
    extension_updates=2,
    behavior_cloning_steps=20,
    checkpoint_every=2,
    hidden_sizes=(8, 8),
)


def test_paper_budget_accounting():
    config = p3_config("walker2d", "paper")
    assert config.total_updates == 1000 and config.updates_per_policy == 200 and config.pool_size == 250
    assert (config.step_size, config.perturbations, config.perturbation_std) == (1.5e-2, 40, 2.5e-2)
    assert (config.reference_count, config.guided_updates, config.extension_updates) == (5, 150, 25)
    assert (config.kappa, config.psi, config.epsilon, config.horizon) == (1.5, -1e-3, 5e-2, 1000)


def test_batched_policy_matches_its_module_export():
    shape = PolicyShape(5, 2, (8, 8))
    parameters = torch.randn(4, shape.parameter_count)
    policy = BatchedPolicy(shape, torch.randn(5), torch.rand(5) + 0.5)
    observations = torch.randn(4, 5)
    actions = policy(parameters, observations)
    assert actions.shape == (4, 2) and actions.abs().max() <= 1
    for row in range(4):
        torch.testing.assert_close(
            policy.to_module(parameters[row])(observations[row : row + 1])[0], actions[row]
        )


def test_antithetic_pairs_share_the_models_random_numbers():
    model, shape = _model(), PolicyShape(17, 6, (8, 8))
    policy = BatchedPolicy(shape, torch.zeros(17), torch.ones(17))
    parameters = torch.randn(1, shape.parameter_count).expand(4, -1).contiguous()
    starts = torch.randn(10, 17)
    # rows 0, 1 share stream 0 and rows 2, 3 stream 1: identical policies give identical totals only within a stream
    totals = rollout_objectives(
        model,
        termination_function("halfcheetah"),
        policy,
        parameters,
        starts,
        torch.tensor([0, 0, 1, 1]),
        ModelRandomness(2, model.elites, model.target_dim, 0, torch.device("cpu")),
        8,
        1.5,
    )
    objectives = totals.objectives()
    torch.testing.assert_close(objectives[0], objectives[1])
    torch.testing.assert_close(objectives[2], objectives[3])
    assert not torch.allclose(objectives[0], objectives[2])


def test_algorithm_1_fills_the_pool_as_the_budget_says(tmp_path):
    result = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), TINY, seed=0).run()
    n, t_l = TINY.reference_count, TINY.extension_updates
    assert result.parameters.shape[0] == len(result.entries) == TINY.pool_size == n * 2 * t_l
    # T_g + 2 T_l updates per policy: T_g guided, then T_l steps that update both extension branches
    assert len(result.history) == TINY.iterations == TINY.guided_updates + t_l
    updates = sum(len(record["stages"]) for record in result.history)
    assert updates == n * TINY.updates_per_policy == TINY.total_updates
    phases = [entry["phase"] for entry in result.entries]
    assert phases.count("v+") == phases.count("v-") == n * t_l
    for entry in result.entries:
        assert entry["update"] >= TINY.guided_updates and len(entry["objectives"]) == 2
    # Eq. (8): the extension vectors are v_i +- (epsilon, -epsilon) around v_1 = (0.9, 0.1), v_2 = (0.1, 0.9)
    first_policy = {entry["phase"]: entry["reference"] for entry in result.entries if entry["policy"] == 0}
    np.testing.assert_allclose(first_policy["v+"], [0.95, 0.05], atol=1e-6)
    np.testing.assert_allclose(first_policy["v-"], [0.85, 0.15], atol=1e-6)
    # section 4.2.2 (default): both extension phases start from pi_i, so their first stored policies are equal
    starts = {(e["policy"], e["phase"]): i for i, e in reversed(list(enumerate(result.entries)))}
    torch.testing.assert_close(result.parameters[starts[(0, "v+")]], result.parameters[starts[(0, "v-")]])


def test_sequential_extension_continues_from_the_v_plus_phase():
    config = dataclasses.replace(TINY, extension_start="sequential")
    result = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), config, seed=0).run()
    entries = [(e["phase"], e["update"]) for e in result.entries if e["policy"] == 0]
    assert [update for _, update in entries] == list(range(TINY.guided_updates, TINY.updates_per_policy))
    assert [phase for phase, _ in entries] == ["v+"] * TINY.extension_updates + [
        "v-"
    ] * TINY.extension_updates
    assert len(result.entries) == TINY.pool_size


@pytest.mark.parametrize(
    "switch", ["scalarization", "pareto_extension", "behavior_cloning", "rank_shaping", "state_normalization"]
)
def test_ablations_keep_the_budget_and_pool_size(switch):
    """Every ablation spends P3's budget; each keeps P3's pool size except scalarization, whose pool is A.9's n
    final policies (``scalarization_pool="trajectory"``: P3's size, the last 2 T_l of each)."""
    value = switch == "scalarization"
    config = dataclasses.replace(TINY, **{switch: value})
    result = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), config, seed=1).run()
    updates = sum(len(record["stages"]) for record in result.history)
    assert updates == TINY.total_updates and len(result.entries) == config.pool_size
    if switch != "scalarization":
        assert config.pool_size == TINY.pool_size
        return
    n, last = TINY.reference_count, TINY.updates_per_policy - 1
    assert sorted((e["policy"], e["update"]) for e in result.entries) == [(i, last) for i in range(n)]
    dense = dataclasses.replace(config, scalarization_pool="trajectory")
    trajectory = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), dense, seed=1).run()
    assert len(trajectory.entries) == dense.pool_size == TINY.pool_size
    # the same run: the final policies are the trajectory pool's last ones
    final_rows = [i for i, e in enumerate(trajectory.entries) if e["update"] == last]
    torch.testing.assert_close(trajectory.parameters[final_rows], result.parameters)


@pytest.mark.parametrize(("every", "behavior_cloning"), [(1, True), (2, True), (2, False)])
def test_guided_candidates_grow_the_pool_by_exactly_the_kept_policies(every, behavior_cloning):
    base = dataclasses.replace(TINY, behavior_cloning=behavior_cloning)
    plain = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), base, seed=2).run()
    config = dataclasses.replace(base, guided_candidate_every=every)
    kept = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), config, seed=2).run()
    n, t_g = TINY.reference_count, TINY.guided_updates
    candidates = [e for e in kept.entries if e["phase"] in ("start", "guided")]
    updates = list(range(0, t_g, every))
    if behavior_cloning:  # the start is one policy shared by the n: stored once
        expected = [(-1, "start", 0)] + [(i, "guided", u) for i in range(n) for u in updates if u > 0]
    else:
        expected = [(i, "guided", u) for i in range(n) for u in updates]
    assert sorted((e["policy"], e["phase"], e["update"]) for e in candidates) == sorted(expected)
    assert len(candidates) == config.candidate_count == len(expected)
    assert (
        len(kept.entries)
        == kept.parameters.shape[0]
        == config.pool_size
        == plain.parameters.shape[0] + len(expected)
    )
    # Algorithm 1's own pool is untouched: the same policies in the same order
    algorithm_1 = [i for i, e in enumerate(kept.entries) if e["phase"] not in ("start", "guided")]
    torch.testing.assert_close(kept.parameters[algorithm_1], plain.parameters)
    # the candidates are the policies the guided phase went through: distinct, and not the pool's
    rows = [i for i, e in enumerate(kept.entries) if e["phase"] in ("start", "guided")]
    assert torch.cdist(kept.parameters[rows], kept.parameters[rows]).fill_diagonal_(1.0).min() > 0
    assert torch.cdist(kept.parameters[rows], plain.parameters).min() > 0


def test_ars_step_is_the_paper_step_times_2_nu_over_the_ranks_std():
    # with rank shaping and no ties, every objective's 2k centered ranks have the same std, so the MGDA weights
    # and the stage do not change and the first update of the ARS rule is the paper's times 2 nu / sigma_ranks
    k, nu = TINY.perturbations, TINY.perturbation_std
    moves = {}
    for rule in ("paper", "ars"):
        config = dataclasses.replace(TINY, step_rule=rule, guided_candidate_every=1)
        result = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), config, seed=4).run()
        by_key = {(e["policy"], e["update"]): i for i, e in enumerate(result.entries)}
        start = result.parameters[by_key[(-1, 0)]]
        moves[rule] = torch.stack([result.parameters[by_key[(i, 1)]] - start for i in range(2)])
    sigma_ranks = float((torch.arange(2 * k) / (2 * k - 1) - 0.5).std(correction=0))
    torch.testing.assert_close(moves["ars"], moves["paper"] * (2 * nu / sigma_ranks), rtol=1e-4, atol=1e-7)


def test_scalarization_weights_are_fixed_by_the_seed():
    config = dataclasses.replace(TINY, scalarization=True)

    def weights(seed: int) -> list[list[float]]:
        result = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), config, seed=seed).run()
        return result.history[0]["references"]

    first, again, other = weights(5), weights(5), weights(6)
    assert first == again and first != other
    for row in first:  # on the simplex, one weight vector per policy
        assert min(row) >= 0 and sum(row) == pytest.approx(1.0)
    assert len(first) == TINY.reference_count and first[0] != first[1]


def test_resume_ends_with_the_same_pool_as_an_uninterrupted_run(tmp_path):
    reference = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), TINY, seed=3).run()

    def interrupt(record):
        if record["update"] == 2:  # after the checkpoint at 2 updates, before the next one
            raise KeyboardInterrupt

    checkpoint = tmp_path / "checkpoint.pt"
    with pytest.raises(KeyboardInterrupt):
        ParetoPolicyPool(_dataset(), "halfcheetah", _model(), TINY, seed=3, checkpoint_path=checkpoint).run(
            on_update=interrupt
        )
    resumed = ParetoPolicyPool(
        _dataset(), "halfcheetah", _model(), TINY, seed=3, checkpoint_path=checkpoint
    ).run()
    torch.testing.assert_close(resumed.parameters, reference.parameters)
    assert [e["objectives"] for e in resumed.entries] == [e["objectives"] for e in reference.entries]
    # the learning-curve snapshots taken before the interruption came back from the checkpoint
    assert [s["updates"] for s in resumed.snapshots] == [s["updates"] for s in reference.snapshots]
    for ours, theirs in zip(resumed.snapshots, reference.snapshots, strict=True):
        torch.testing.assert_close(ours["parameters"], theirs["parameters"])


def test_snapshots_hold_the_population_at_fractions_of_the_total_updates():
    result = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), TINY, seed=3).run()
    branches = [len(record["references"]) for record in result.history]
    done = np.cumsum(branches)  # policy updates after each ES step: Algorithm 1's T counts these
    assert done[-1] == TINY.total_updates and len(result.snapshots) == len(TINY.snapshot_fractions)
    for snapshot, fraction in zip(result.snapshots, TINY.snapshot_fractions, strict=True):
        step = int(np.argmax(done >= fraction * TINY.total_updates))  # the first step that reaches it
        assert snapshot["fraction"] == fraction and snapshot["update"] == step + 1
        assert snapshot["updates"] == done[step] and snapshot["parameters"].shape[0] == branches[step]
    # a snapshot inside the extension phase is the population that the pool stores before the next step
    inside = next(
        s for s in result.snapshots if s["update"] < TINY.iterations and "v+" in s["phase_of_branch"]
    )
    stored = [
        index
        for index, entry in enumerate(result.entries)
        if entry["phase"] == "v+" and entry["update"] == inside["update"]
    ]
    assert len(stored) == TINY.reference_count
    torch.testing.assert_close(result.parameters[stored], inside["parameters"][: len(stored)])
    none = ParetoPolicyPool(
        _dataset(), "halfcheetah", _model(), dataclasses.replace(TINY, snapshot_fractions=()), seed=3
    ).run()
    assert none.snapshots == [] and torch.equal(none.parameters, result.parameters)  # bookkeeping only


def test_guided_outcome_reports_order_and_kl():
    from p3bench.p3.diagnostics import guided_outcome, stage_shares

    history = [
        {
            "update": 0,
            "phase": "guided",
            "stages": ["correction: J^r", "ascending: MGDA"],
            "references": [[0.9, 0.1], [0.1, 0.9]],
            "normalized_objectives": [[0.9, 0.1], [0.2, 0.8]],
            "objectives": [[10.0, 1.0], [2.0, 8.0]],
            "constraint": [0.0, -0.0106],
        },
        {"update": 1, "phase": "extension", "stages": ["ascending: MGDA"] * 4},
    ]
    outcome = guided_outcome(history, psi=-1e-3)
    assert outcome["ordered"] and outcome["within_threshold"] == [True, False]
    assert outcome["kl"] == pytest.approx([0.0, 0.0106])
    shares = stage_shares(history)
    assert shares["ascending: MGDA"] == pytest.approx(5 / 6) and shares["correction: J^r"] == pytest.approx(
        1 / 6
    )


def test_reach_by_vector_counts_each_policys_guided_updates_by_hand():
    from p3bench.p3.diagnostics import reach_by_vector

    def update(index: int, stages: list[str], objectives: list[list[float]], kl: list[float]) -> dict:
        return {
            "update": index,
            "phase": "guided",
            "stages": stages,
            "references": [[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]],
            "normalized_objectives": objectives,
            "constraint": [-value for value in kl],
        }

    history = [
        update(
            0,
            ["correction: J^r", "ascending: MGDA", "correction: J^u"],
            [[0.2, 0.1], [0.5, 0.5], [0.9, 1.0]],
            [0.3, 0.0, 0.2],
        ),
        update(
            1,
            ["ascending: MGDA", "ascending: MGDA", "correction: J^u"],
            [[0.3, 0.2], [0.6, 0.6], [0.7, 0.8]],
            [0.0005, 0.0, 0.2],
        ),
        update(
            2,
            ["correction: J^r", "correction: J^u", "correction: J^u"],
            [[0.1, 0.1], [0.4, 0.5], [0.5, 0.9]],
            [0.3, 0.01, 0.2],
        ),
        {"update": 3, "phase": "extension", "stages": ["ascending: MGDA"] * 6},  # not the guided phase
    ]
    reach = reach_by_vector(history, psi=-1e-3)
    assert reach["updates"] == 3
    assert reach["within_threshold_share"] == pytest.approx([1 / 3, 2 / 3, 0.0])
    assert reach["stage_shares"][0] == pytest.approx(
        {"correction: J^r": 2 / 3, "correction: J^u": 0.0, "ascending: MGDA": 1 / 3}
    )
    assert reach["stage_shares"][2]["correction: J^u"] == 1.0
    # spreads per update: J^r 0.7, 0.4, 0.4 and J^u 0.9, 0.6, 0.8; each update's J^r and J^u rise together
    assert reach["median_spread"] == pytest.approx([0.4, 0.8])
    assert 0.9 < reach["median_correlation"] <= 1.0
    assert reach_by_vector([{"phase": "extension", "stages": []}], psi=-1e-3) == {}


def test_policy_mean_box_puts_the_policies_means_at_the_box_edges():
    config = dataclasses.replace(TINY, objective_box="policy-means")
    result = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), config, seed=0).run()
    population = ParetoPolicyPool(_dataset(), "halfcheetah", _model(), TINY, seed=0).run()
    assert len(result.entries) == config.pool_size
    for record in result.history:
        # each objective's lowest mean maps to the floor and its highest to 1 (unless all means are equal)
        normalized = np.asarray(record["normalized_objectives"])
        raw = np.asarray(record["objectives"])
        nadir, ideal = np.asarray(record["box"])
        np.testing.assert_allclose(nadir, raw.min(0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ideal, raw.max(0), rtol=1e-5, atol=1e-5)
        spread = ideal - nadir > 1e-6
        np.testing.assert_allclose(normalized.max(0)[spread], 1.0, rtol=1e-4)
        np.testing.assert_allclose(normalized.min(0)[spread], 1e-3, rtol=1e-4)
        assert 0.0 <= record["floored_share"] <= 1.0
    # the population box holds every rollout, so the policies' means lie inside it
    for record in population.history:
        nadir, ideal = np.asarray(record["box"])
        raw = np.asarray(record["objectives"])
        assert np.all(raw >= nadir - 1e-4) and np.all(raw <= ideal + 1e-4)
    with pytest.raises(P3BenchError, match="at least 2 policies"):
        dataclasses.replace(TINY, objective_box="policy-means", reference_count=1)
    with pytest.raises(P3BenchError, match="objective box"):
        dataclasses.replace(TINY, objective_box="means")

"""Off-policy estimation (issue 14): LSTD-Q against an exact answer, batching invariance, the discounted truth of
the real-environment evaluator, and the ``ope-check`` bench end to end on tiny settings."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from p3bench.cli import main
from p3bench.common.files import read_json
from p3bench.data.dataset import OfflineDataset
from p3bench.data.registry import load_dataset
from p3bench.errors import P3BenchError
from p3bench.evaluation.estimators import parse_estimator
from p3bench.evaluation.lstdq import LSTDQConfig, lstdq_values
from p3bench.evaluation.metrics import agreement, outside_range, plausible_range
from p3bench.evaluation.ope_check import bench_path
from p3bench.evaluation.real_env import evaluate_in_real_env
from tests.test_evaluation import random_actor

STATES, ACTIONS, GAMMA = 5, 2, 0.9


class TabularActor:
    """Deterministic tabular policies: ``table[i, s]`` is policy i's action index, sent as -0.5 / +0.5."""

    def __init__(self, table: np.ndarray) -> None:
        self.table = torch.as_tensor(table)

    @property
    def policy_count(self) -> int:
        return self.table.shape[0]

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    def act(self, policy_index: torch.Tensor, observations: torch.Tensor) -> torch.Tensor:
        chosen = self.table[policy_index, observations.argmax(-1)]
        return (chosen.float() - 0.5)[:, None]

    def act_grouped(self, observations: torch.Tensor) -> torch.Tensor:
        policies = torch.arange(self.policy_count)[:, None].expand(-1, observations.shape[1])
        return (self.table[policies, observations.argmax(-1)].float() - 0.5)[..., None]


def tabular_features(observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    index = observations.argmax(-1) * ACTIONS + (actions[..., 0] > 0).long()
    return torch.nn.functional.one_hot(index, STATES * ACTIONS).float()


def test_lstdq_is_exact_on_a_tabular_mdp():
    rng = np.random.default_rng(3)
    successor = rng.integers(STATES, size=(STATES, ACTIONS))
    reward = rng.normal(size=(STATES, ACTIONS))
    terminal = rng.random((STATES, ACTIONS)) < 0.2
    pairs = [(s, a) for s in range(STATES) for a in range(ACTIONS)]
    eye = np.eye(STATES, dtype=np.float32)
    dataset = OfflineDataset(
        observations=np.stack([eye[s] for s, _ in pairs]),
        actions=np.array([[a - 0.5] for _, a in pairs], np.float32),
        rewards=np.array([reward[s, a] for s, a in pairs], np.float32),
        next_observations=np.stack([eye[successor[s, a]] for s, a in pairs]),
        terminals=np.array([terminal[s, a] for s, a in pairs]),
        timeouts=np.array([not terminal[s, a] for s, a in pairs]),  # every row starts an episode
        metadata={},
    )
    table = rng.integers(ACTIONS, size=(3, STATES))
    config = LSTDQConfig(ridge=0.0, transitions=None, gamma=GAMMA, policy_chunk=2)
    result = lstdq_values(dataset, TabularActor(table), config, progress=False, features=tabular_features)
    for policy in range(3):
        # Q = R + gamma P_pi Q on the (s, a) pairs, solved exactly
        transition = np.zeros((len(pairs), len(pairs)))
        for row, (s, a) in enumerate(pairs):
            if not terminal[s, a]:
                following = successor[s, a]
                transition[row, following * ACTIONS + table[policy, following]] = 1.0
        q = np.linalg.solve(np.eye(len(pairs)) - GAMMA * transition, reward.reshape(-1))
        starts = [s * ACTIONS + table[policy, s] for s, _ in pairs]  # V over every row's state
        assert result.values[policy] == pytest.approx(q[starts].mean(), rel=1e-4, abs=1e-4)


def _small_dataset(seed: int = 0, length: int = 400) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    observations = rng.standard_normal((length, 11)).astype(np.float32)
    terminals = np.zeros(length, bool)
    terminals[49::50] = True
    return OfflineDataset(
        observations=observations,
        actions=rng.uniform(-1, 1, (length, 3)).astype(np.float32),
        rewards=rng.standard_normal(length).astype(np.float32),
        next_observations=np.roll(observations, -1, axis=0),
        terminals=terminals,
        timeouts=np.zeros(length, bool),
        metadata={},
    )


def test_lstdq_values_do_not_depend_on_chunking():
    dataset, actor = _small_dataset(), random_actor(11, 3, count=5, seed=2)
    # a well-conditioned system (ridge 0.05 on 400 rows), so float32 rounding cannot move the answer
    config = LSTDQConfig(features=64, transitions=None, ridge=0.05)
    together = lstdq_values(dataset, actor, config, progress=False)
    apart = lstdq_values(
        dataset,
        actor,
        LSTDQConfig(features=64, transitions=None, ridge=0.05, policy_chunk=1, row_chunk=37),
        progress=False,
    )
    np.testing.assert_allclose(together.values, apart.values, rtol=1e-4, atol=1e-4)
    assert together.flops > 0 and np.isfinite(together.values).all()


def test_lstdq_gives_the_same_values_on_two_threads():
    # torch's batched CPU solve failed in MKL with two threads (d = 257 here); the solve is per policy now
    dataset, actor = _small_dataset(), random_actor(11, 3, count=3, seed=4)
    config = LSTDQConfig(features=256, transitions=None, ridge=0.05)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = lstdq_values(dataset, actor, config, progress=False).values
        torch.set_num_threads(2)
        two = lstdq_values(dataset, actor, config, progress=False).values
    finally:
        torch.set_num_threads(previous)
    np.testing.assert_allclose(one, two, rtol=1e-4, atol=1e-4)


def test_estimator_specs_parse_and_refuse_clearly():
    estimator = parse_estimator("lstdq:features=64,ridge=0.01,transitions=none")
    assert (
        estimator.config.features == 64
        and estimator.config.ridge == 0.01
        and estimator.config.transitions is None
    )
    assert parse_estimator("fqe-quick:hidden_sizes=8x8,steps=10").config.hidden_sizes == (8, 8)
    assert parse_estimator("model-heldout:prediction=mean").config.prediction == "mean"
    assert parse_estimator("model").config.prediction == "sample"  # appendix A.5's sampled steps by default
    with pytest.raises(P3BenchError, match="prediction='median'"):
        parse_estimator("model:prediction=median")
    with pytest.raises(P3BenchError, match="Did you mean 'lstdq'"):
        parse_estimator("lstqd")
    with pytest.raises(P3BenchError, match="features=lots"):
        parse_estimator("lstdq:features=lots")
    with pytest.raises(P3BenchError, match="not FIELD=VALUE"):
        parse_estimator("lstdq:colour=red")
    assert parse_estimator("model:clip_observations=no").config.clip_observations is False
    with pytest.raises(P3BenchError, match="clip_observations='flase' .* is not true or false"):
        parse_estimator("model:clip_observations=flase")  # a typo must not read as false


def test_discounted_returns_of_the_real_evaluator():
    actor = random_actor(11, 3, count=2, seed=1)
    undiscounted = evaluate_in_real_env("hopper", actor, 2, seed=4, workers=1, progress=False, discount=1.0)
    np.testing.assert_allclose(undiscounted.discounted_returns, undiscounted.returns, rtol=1e-12)
    discounted = evaluate_in_real_env("hopper", actor, 2, seed=4, workers=1, progress=False, discount=0.9)
    assert (np.abs(discounted.discounted_returns) < np.abs(discounted.returns) + 1e-9).all()
    assert (
        evaluate_in_real_env("hopper", actor, 2, seed=4, workers=1, progress=False).discounted_returns is None
    )


def test_agreement_metrics_by_hand():
    truth = np.array([10.0, 20.0, 30.0])
    perfect = agreement(truth + 1.0, truth, truth * 3)
    assert perfect["discounted"]["spearman_rho"] == pytest.approx(1.0)
    assert perfect["discounted"]["regret_at_1"] == 0.0 and perfect["absolute_error"] == pytest.approx(1.0)
    reversed_ = agreement(-truth, truth, truth)
    assert reversed_["discounted"]["spearman_rho"] == pytest.approx(-1.0)
    assert reversed_["discounted"]["regret_at_1"] == pytest.approx(
        1.0
    )  # picks the worst: (30 - 10) / (30 - 10)


def test_ope_check_end_to_end_and_rows_accumulate(capsys, p3bench_home):
    common = ["ope-check", "hopper", "--dataset", "hopper-random", "--size", "2000", "--policies", "3"]
    common += ["--episodes", "2", "--workers", "1"]
    assert main([*common, "--estimators", "lstdq:features=32,transitions=1000"]) == 0
    out = capsys.readouterr().out
    assert "lstdq:features=32,transitions=1000" in out and "regret@1" in out
    folder = p3bench_home / "copies"
    folder.mkdir()
    assert main([*common, "--estimators", "fqe-quick:steps=20,hidden_sizes=8x8", "-o", str(folder)]) == 0
    payload = read_json(bench_path("hopper", "hopper-random", 0.99))
    assert read_json(folder / bench_path("hopper", "hopper-random", 0.99).name) == payload  # -o FOLDER
    assert [row["estimator"] for row in payload["estimators"]] == [
        "lstdq:features=32,transitions=1000",
        "fqe-quick:steps=20,hidden_sizes=8x8",
    ]
    assert len(payload["policies"]) == 3 and len(payload["truth"]["discounted_mean"]) == 3
    steps = [policy["step"] for policy in payload["policies"]]
    scores = [policy["stored_score"] for policy in payload["policies"]]
    assert scores == sorted(scores) and len(set(steps)) == 3  # spread over the score range
    for row in payload["estimators"]:
        assert len(row["values"]) == 3 and row["discounted"]["regret_at_1"] is not None
    fqe = payload["estimators"][
        1
    ]  # FQE flags values outside what the data's rewards allow; LSTD-Q clips into it
    rewards = load_dataset("hopper-random", size=2000).rewards
    assert fqe["plausible_range"] == pytest.approx([rewards.min() / 0.01, rewards.max() / 0.01], rel=1e-6)
    low, high = fqe["plausible_range"]
    assert fqe["outside_range"] == [i for i, value in enumerate(fqe["values"]) if not low <= value <= high]
    assert "outside_range" not in payload["estimators"][0] and "implausible" in capsys.readouterr().out


def test_the_plausible_value_range_is_the_rewards_bounds_over_one_minus_gamma():
    assert plausible_range(np.array([-1.0, 0.5, 2.0]), 0.9) == pytest.approx((-10.0, 20.0))
    assert plausible_range(torch.tensor([3.0]), 0.0) == (3.0, 3.0)
    assert outside_range(np.array([-11.0, 0.0, 20.0, 7993.0]), (-10.0, 20.0)) == [0, 3]
    with pytest.raises(P3BenchError, match="gamma in"):
        plausible_range(np.array([1.0]), 1.0)


def test_ope_check_refuses_bad_input_before_work(capsys, p3bench_home):
    assert main(["ope-check", "hopper", "--dataset", "walker2d-random"]) == 1
    assert "not a hopper dataset" in capsys.readouterr().err
    assert main(["ope-check", "hopper", "-o", str(p3bench_home / "missing" / "bench.json")]) == 1
    assert "the folder" in capsys.readouterr().err and not (p3bench_home / "ope-check").exists()
    assert main(["ope-check", "hopper", "--estimators", "lstdq;fqe-quick:gamma=0.9"]) == 1
    assert "different discounts" in capsys.readouterr().err
    assert not (p3bench_home / "ope-check").exists()


def test_lstdq_values_stay_within_the_rewards_bounds():
    dataset = _small_dataset(seed=5, length=200)
    dataset.rewards = np.random.default_rng(5).uniform(0.0, 1.0, 200).astype(np.float32)
    actor = random_actor(11, 3, count=6, seed=7, scale=3.0)  # actions far from the data's: extrapolation
    loose = LSTDQConfig(features=128, transitions=None, ridge=1e-8, gamma=0.9, clip_to_reward_bounds=False)
    unclipped = lstdq_values(dataset, actor, loose, progress=False)
    bounded = lstdq_values(
        dataset, actor, LSTDQConfig(features=128, transitions=None, ridge=1e-8, gamma=0.9), progress=False
    )
    assert ((bounded.values >= 0.0) & (bounded.values <= 10.0 + 1e-6)).all()
    assert not ((unclipped.values >= 0.0) & (unclipped.values <= 10.0)).all()  # the unclipped fit leaves them


# -- model-based evaluation ------------------------------------------------------------------------------------------
def _constant_policies(values: tuple[float, ...], observation_dim: int, action_dim: int) -> list:
    from p3bench.baselines.common import deterministic_policy

    policies = []
    for value in values:
        policy = deterministic_policy(observation_dim, action_dim, (4,))
        with torch.no_grad():  # a constant action: tanh(arctanh(value)) = value
            for parameter in policy.parameters():
                parameter.zero_()
            policy.mean_head.bias.fill_(float(np.arctanh(value)))
        policies.append(policy)
    return policies


def test_policy_returns_discount_is_the_geometric_sum_and_batching_does_not_change_it():
    from p3bench.dynamics.config import EnsembleConfig
    from p3bench.dynamics.ensemble import ProbabilisticEnsemble
    from p3bench.envs.rollouts import policy_returns
    from p3bench.pools import ModulePoolActor
    from tests.test_baselines import AnalyticModel

    horizon, gamma = 12, 0.9
    model = AnalyticModel(2, 1, lambda s, a: a[:, 0])  # reward = the action, no termination (halfcheetah)
    actor = ModulePoolActor(_constant_policies((0.0, 0.5, -0.25), 2, 1), "cpu")
    starts = np.zeros((4, 2), np.float32)
    outcome = policy_returns(model, "halfcheetah", actor, starts, 3, horizon, discount=gamma)
    geometric = (1 - gamma**horizon) / (1 - gamma)
    np.testing.assert_allclose(outcome.returns[:, 0], [0.0, 0.5 * geometric, -0.25 * geometric], rtol=1e-5)
    np.testing.assert_allclose(outcome.returns[:, 1], geometric, rtol=1e-5)  # u = 0: exp(0) every step
    np.testing.assert_array_equal(outcome.lengths, horizon)
    assert outcome.model_steps == 3 * 3 * horizon
    # a real (random) ensemble, noise and elite draws included: batches of 2 lanes give the same numbers as one
    ensemble = ProbabilisticEnsemble(
        17, 6, EnsembleConfig(hidden_sizes=(8,)), generator=torch.Generator().manual_seed(1)
    )
    actor = ModulePoolActor(_constant_policies((0.1, -0.3, 0.7), 17, 6), "cpu")
    starts = np.random.default_rng(0).standard_normal((10, 17)).astype(np.float32)
    whole = policy_returns(ensemble, "halfcheetah", actor, starts, 4, 9, discount=0.95, seed=3)
    split = policy_returns(
        ensemble, "halfcheetah", actor, starts, 4, 9, discount=0.95, seed=3, lanes_per_batch=5
    )
    np.testing.assert_allclose(split.returns, whole.returns, rtol=1e-6)
    assert not np.allclose(whole.returns[0], whole.returns[2])  # the policies differ, and so do their values


def test_common_random_numbers_give_identical_policies_identical_estimates_wherever_they_sit():
    """Under ``common_random_numbers`` rollout j of every policy starts from the same state with the same elite
    and noise draws: copies of one policy get exactly one estimate, whatever their place in the pool or the
    batching, while without it each copy draws its own (a real random ensemble, elite and noise draws included)."""
    from p3bench.dynamics.config import EnsembleConfig
    from p3bench.dynamics.ensemble import ProbabilisticEnsemble
    from p3bench.envs.rollouts import policy_returns
    from p3bench.pools import ModulePoolActor

    ensemble = ProbabilisticEnsemble(
        17, 6, EnsembleConfig(hidden_sizes=(8,)), generator=torch.Generator().manual_seed(1)
    )
    twice = _constant_policies((0.1, -0.3, 0.1, 0.1), 17, 6)  # policies 0, 2 and 3 act alike
    actor = ModulePoolActor(twice, "cpu")
    starts = np.random.default_rng(0).standard_normal((10, 17)).astype(np.float32)
    common = policy_returns(ensemble, "halfcheetah", actor, starts, 4, 9, seed=3, common_random_numbers=True)
    np.testing.assert_array_equal(common.returns[0], common.returns[2])
    np.testing.assert_array_equal(common.returns[0], common.returns[3])
    assert not np.allclose(common.returns[0], common.returns[1])
    split = policy_returns(
        ensemble, "halfcheetah", actor, starts, 4, 9, seed=3, common_random_numbers=True, lanes_per_batch=4
    )
    np.testing.assert_allclose(split.returns, common.returns, rtol=1e-6)
    alone = policy_returns(
        ensemble,
        "halfcheetah",
        ModulePoolActor(twice[:1], "cpu"),
        starts,
        4,
        9,
        seed=3,
        common_random_numbers=True,
    )
    np.testing.assert_allclose(alone.returns[0], common.returns[3], rtol=1e-6)  # its place does not matter
    own = policy_returns(ensemble, "halfcheetah", actor, starts, 4, 9, seed=3)
    assert not np.allclose(own.returns[0], own.returns[2])  # independent draws: the copies differ
    from p3bench.evaluation.estimators import canonical_spec, parse_estimator

    spec = "model-heldout:gamma=1,common_random_numbers=true"
    assert parse_estimator(spec).config.common_random_numbers
    assert canonical_spec(spec) == spec
    stored = dataclasses.asdict(parse_estimator("model-heldout").config)
    del stored["common_random_numbers"]  # an estimate stored before the field ran without it: the same name
    assert canonical_spec("model-heldout", stored) == "model-heldout"


def test_member_returns_and_stratified_members_give_each_members_own_return():
    """A model whose reward is the stepping member's index plus the action, so each member's return is known:
    under ``member_per="episode"`` a rollout is one member's, ``member_returns`` holds each member's own
    return, and ``stratify_members`` gives the 3 members 2 of the 6 rollouts each (their plain mean is then
    the members' mean); the min over members is member 0's."""
    from p3bench.envs.rollouts import policy_returns
    from p3bench.pools import ModulePoolActor
    from tests.test_baselines import AnalyticModel

    class MemberReward(AnalyticModel):
        def step(self, observations, actions, elite_choice, noise):
            outcome = super().step(observations, actions, elite_choice, noise)
            return dataclasses.replace(outcome, rewards=outcome.rewards + elite_choice.float())

    model = MemberReward(2, 1, lambda s, a: a[:, 0])
    model.elites = 3
    actor = ModulePoolActor(_constant_policies((0.0, 0.5), 2, 1), "cpu")
    starts = np.zeros((4, 2), np.float32)
    horizon = 10
    stratified = policy_returns(
        model, "halfcheetah", actor, starts, 6, horizon, member_per="episode", stratify_members=True
    )
    own = np.array([[(member + action) * horizon for member in range(3)] for action in (0.0, 0.5)])
    np.testing.assert_allclose(stratified.member_returns[:, :, 0], own, rtol=1e-6)
    np.testing.assert_allclose(stratified.returns[:, 0], own.mean(1), rtol=1e-6)
    np.testing.assert_allclose(stratified.member_returns[:, :, 0].min(1), [0.0, 0.5 * horizon], rtol=1e-6)
    drawn = policy_returns(model, "halfcheetah", actor, starts, 6, horizon, member_per="episode", seed=1)
    seen = ~np.isnan(drawn.member_returns[:, :, 0])
    np.testing.assert_allclose(drawn.member_returns[:, :, 0][seen], own[seen], rtol=1e-6)  # drawn: still own
    assert policy_returns(model, "halfcheetah", actor, starts, 2, horizon).member_returns is None  # per step
    with pytest.raises(P3BenchError, match="stratify_members needs member_per='episode'"):
        policy_returns(model, "halfcheetah", actor, starts, 6, horizon, stratify_members=True)


def test_policy_returns_progress_bar_counts_every_batch_to_its_end(capsys):
    """The bar (the model-based estimator's) reaches batches x horizon, also when a batch's rollouts all end
    early (hopper falls at once from z = 0), and changes nothing in the result."""
    from p3bench.envs.rollouts import policy_returns
    from p3bench.pools import ModulePoolActor
    from tests.test_baselines import AnalyticModel

    model = AnalyticModel(11, 3, lambda s, a: a[:, 0])
    actor = ModulePoolActor(_constant_policies((0.0, 0.5, -0.25), 11, 3), "cpu")
    fallen = np.zeros((4, 11), np.float32)  # z = 0: unhealthy from the first step
    quiet = policy_returns(model, "hopper", actor, fallen, 2, 30, lanes_per_batch=2)
    shown = policy_returns(model, "hopper", actor, fallen, 2, 30, lanes_per_batch=2, progress=True)
    np.testing.assert_array_equal(quiet.returns, shown.returns)
    assert quiet.lengths.max() < 30  # every batch ended early
    bar = capsys.readouterr().err
    assert "model rollouts" in bar and "90/90" in bar  # 3 batches of one policy x 30 steps


def test_model_based_estimator_recovers_a_constant_reward_and_uses_another_seed():
    from p3bench.evaluation.estimators import estimate_values
    from p3bench.pools import ModulePoolActor

    # halfcheetah-shaped data where nothing moves and every reward is 2: V = 2 (1 - gamma^H) / (1 - gamma)
    rng = np.random.default_rng(0)
    length = 3000
    observations = rng.standard_normal((length, 17)).astype(np.float32)
    terminals = np.zeros(length, bool)
    timeouts = np.zeros(length, bool)
    timeouts[99::100] = True
    dataset = OfflineDataset(
        observations=observations,
        actions=rng.uniform(-1, 1, (length, 6)).astype(np.float32),
        rewards=np.full(length, 2.0, np.float32),
        next_observations=observations.copy(),
        terminals=terminals,
        timeouts=timeouts,
        metadata={"name": "static-test", "env": "halfcheetah"},
    )
    actor = ModulePoolActor(_constant_policies((0.0, 0.4), 17, 6), "cpu")
    own = parse_estimator(
        "model-quick:gamma=0.9,horizon=40,rollouts=4,model_seed_offset=0,model_max_epochs=8"
    )
    other = parse_estimator("model-quick:gamma=0.9,horizon=40,rollouts=4,model_max_epochs=8")
    held_out = parse_estimator(
        "model-quick:gamma=0.9,horizon=40,rollouts=4,model_seed_offset=0,model_max_epochs=8,members=non-elites"
    )
    first = estimate_values(own, dataset, actor, seed=0, progress=False)
    second = estimate_values(other, dataset, actor, seed=0, progress=False)
    third = estimate_values(held_out, dataset, actor, seed=0, progress=False)
    pessimistic = estimate_values(
        parse_estimator(
            "model-quick:gamma=0.9,horizon=40,rollouts=4,model_seed_offset=0,model_max_epochs=8,"
            "members=non-elites,member_per=episode,aggregate=min"
        ),
        dataset,
        actor,
        seed=0,
        progress=False,
    )
    expected = 2.0 * (1 - 0.9**40) / (1 - 0.9)
    for estimate in (first, second, third, pessimistic):
        np.testing.assert_allclose(estimate.values, expected, rtol=0.1)
    assert first.details["model_directory"] != second.details["model_directory"]  # seed + 1: another ensemble
    # the non-elite members of the same ensemble: no second training, other members, so other numbers
    assert third.details["model_directory"] == first.details["model_directory"]
    assert not np.array_equal(third.values, first.values)
    row = second.as_dict()
    assert row["family"] == "model" and row["model_steps"] == 2 * 4 * 40 and row["flops"] > 0


def test_model_based_settings_are_checked_in_one_line():
    for spec, message in [
        ("model:model_preset=nope", "model_preset='nope' is not an ensemble preset"),
        ("model:rollouts=0", "rollouts, horizon and lanes_per_batch must be >= 1"),
        ("model:gamma=1.5", "gamma=1.5 must lie in (0, 1]"),
        ("model:model_seed_offset=-1", "model_seed_offset=-1 must be >= 0"),
        ("model:members=some", "members='some' is not one of elites, non-elites, all"),
        ("model:member_per=trajectory", "member_per='trajectory' is not one of step, episode"),
        ("model:aggregate=max", "aggregate='max' is not one of mean, min"),
        (
            "model:aggregate=min",
            "aggregate=min takes the lowest member's return, which needs member_per=episode",
        ),
        ("model:aggregate=min,member_per=episode,rollouts=4", "needs rollouts >= 5 (got 4)"),
        (
            "model:aggregate=min,member_per=episode,prediction=ensemble-mean",
            "prediction=ensemble-mean steps every rollout with the members' mean",
        ),
    ]:
        with pytest.raises(
            P3BenchError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")
        ):
            parse_estimator(spec)


def test_with_elites_makes_the_chosen_members_the_ones_that_step():
    from p3bench.dynamics.config import EnsembleConfig
    from p3bench.dynamics.ensemble import ProbabilisticEnsemble

    ensemble = ProbabilisticEnsemble(
        11, 3, EnsembleConfig(hidden_sizes=(8,)), generator=torch.Generator().manual_seed(2)
    )
    copy = ensemble.with_elites(range(ensemble.elites, ensemble.members))
    assert (copy.members, copy.elites) == (7, 2) and (ensemble.members, ensemble.elites) == (7, 5)
    inputs = torch.randn(4, 14)
    mean, logvar = ensemble(inputs)
    copied_mean, copied_logvar = copy(inputs)
    order = [5, 6, 0, 1, 2, 3, 4]  # the chosen first, then the rest in their order
    torch.testing.assert_close(copied_mean, mean[order])
    torch.testing.assert_close(copied_logvar, logvar[order])
    torch.testing.assert_close(ensemble(inputs)[0], mean)  # the original is untouched
    for members in ([], [0, 0], [7]):
        with pytest.raises(ValueError, match="distinct indices below 7"):
            ensemble.with_elites(members)

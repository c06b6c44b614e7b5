"""The evaluator (issue #6): real-environment scores, selections, FQE, rank metrics and hypervolume."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy import stats

from p3bench.common.files import read_json
from p3bench.data.build import build_dataset
from p3bench.data.dataset import OfflineDataset
from p3bench.data.registry import load_dataset
from p3bench.errors import P3BenchError
from p3bench.evaluation.fqe import FQE_PRESETS, fitted_q_evaluation, fqe_config
from p3bench.evaluation.fqe_tradeoff import measure_fqe_tradeoff, parse_milestones, parse_sizes
from p3bench.evaluation.metrics import hypervolume_2d, rank_correlations, regret_at_k
from p3bench.evaluation.real_env import RealEvaluation, evaluate_in_real_env
from p3bench.evaluation.run import evaluate_run
from p3bench.evaluation.selection import held_out_selection, offline_selection, online_selection
from p3bench.p3.algorithm import PoolResult
from p3bench.p3.policy import BatchedPolicy, PolicyShape
from p3bench.p3.pool import save_pool
from p3bench.pools import PoolActor
from p3bench.runs import start_record
from p3bench.tasks import get_task, normalized_score


@pytest.fixture(autouse=True)
def one_thread():
    # the tests' tensors are tiny: a second thread only adds synchronization (and contention on 2 cores)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def random_actor(observation_dim: int, action_dim: int, count: int, seed: int = 0, scale: float = 1.0):
    shape = PolicyShape(observation_dim, action_dim, (8,))
    generator = torch.Generator().manual_seed(seed)
    parameters = torch.stack([shape.initial_parameters(generator) * scale for _ in range(count)])
    policy = BatchedPolicy(shape, torch.zeros(observation_dim), torch.ones(observation_dim))
    return PoolActor(policy, parameters)


def test_normalized_score_of_known_returns():
    hopper = get_task("hopper")
    assert normalized_score("hopper", hopper.ref_min_score) == pytest.approx(0.0)
    assert normalized_score("hopper", hopper.ref_max_score) == pytest.approx(100.0)
    # 100 * (1000 + 20.272305) / (3234.3 + 20.272305) = 31.34889
    middle = (hopper.ref_min_score + hopper.ref_max_score) / 2
    assert np.allclose(normalized_score("hopper", np.array([middle, 1000.0])), [50.0, 31.34889], atol=1e-4)


def test_batched_real_evaluation_equals_each_policy_alone():
    actor = random_actor(11, 3, count=3, seed=1)
    pooled = evaluate_in_real_env("hopper", actor, episodes=2, seed=5, workers=2, progress=False)
    assert pooled.returns.shape == (3, 2) and pooled.workers == 2
    assert pooled.real_steps == pooled.lengths.sum() > 0
    for index in range(3):
        alone = evaluate_in_real_env(
            "hopper", actor.subset([index]), episodes=2, seed=5, workers=1, slots_per_worker=1, progress=False
        )
        np.testing.assert_array_equal(alone.returns[0], pooled.returns[index])
        np.testing.assert_array_equal(alone.lengths[0], pooled.lengths[index])
    # the episodes of one policy differ (different start states), and the same seed gives the same seeds
    assert pooled.returns[0, 0] != pooled.returns[0, 1]
    np.testing.assert_array_equal(pooled.seeds, alone.seeds)
    np.testing.assert_allclose(pooled.scores, normalized_score("hopper", pooled.returns))


def fake_evaluation() -> RealEvaluation:
    # policy 1 is best on the first 2 episodes, policy 2 over all 5
    returns = np.array(
        [
            [10.0, 10.0, 10.0, 10.0, 10.0],
            [50.0, 50.0, 0.0, 0.0, 0.0],
            [40.0, 40.0, 40.0, 40.0, 40.0],
        ]
    )
    lengths = np.arange(15, dtype=np.int64).reshape(3, 5) + 1
    return RealEvaluation("hopper", returns, lengths, np.ones((3, 5), bool), np.arange(5), 0.0, 0.0, 1)


def test_online_and_held_out_selection_with_their_costs():
    evaluation = fake_evaluation()
    online = online_selection(evaluation)
    assert online.policy == 2 and online.selection_real_steps == evaluation.lengths.sum() == 120
    assert online.return_mean == 40.0
    held_out = held_out_selection(evaluation, selection_episodes=2)
    assert held_out.policy == 1
    # it reports the selected policy's fresh episodes only, and pays for the selection episodes only
    assert held_out.selection_episodes == [0, 1] and held_out.report_episodes == [2, 3, 4]
    assert set(held_out.selection_episodes).isdisjoint(held_out.report_episodes)
    assert held_out.return_mean == 0.0
    assert held_out.score_mean == pytest.approx(normalized_score("hopper", 0.0))
    assert held_out.selection_real_steps == int(evaluation.lengths[:, :2].sum())
    assert held_out.report_real_steps == int(evaluation.lengths[1, 2:].sum())
    offline = offline_selection(evaluation, np.array([3.0, 1.0, 2.0]))
    assert offline.policy == 0 and offline.selection_real_steps == 0 and offline.return_mean == 10.0
    with pytest.raises(P3BenchError):
        held_out_selection(evaluation, selection_episodes=5)
    # one candidate (BC): nothing to choose, so every rule takes it at 0 real steps, reported on all E episodes
    single = replace(
        evaluation,
        returns=evaluation.returns[1:2],
        lengths=evaluation.lengths[1:2],
        terminated=evaluation.terminated[1:2],
    )
    for rule in (online_selection(single), held_out_selection(single, selection_episodes=2)):
        assert rule.policy == 0 and rule.selection_real_steps == 0 and rule.selection_episodes == []
        assert rule.report_episodes == [0, 1, 2, 3, 4] and rule.return_mean == 20.0


def synthetic_dataset(terminal: bool, size: int = 1000, reward: float = 2.0) -> OfflineDataset:
    """Random states and actions, a constant reward; time-outs every 10 steps unless every step is terminal."""
    rng = np.random.default_rng(0)
    observations = rng.standard_normal((size, 4)).astype(np.float32)
    timeouts = np.zeros(size, bool)
    timeouts[9::10] = not terminal
    return OfflineDataset(
        observations=observations,
        actions=rng.uniform(-1, 1, (size, 2)).astype(np.float32),
        rewards=np.full(size, reward, np.float32),
        next_observations=np.roll(observations, -1, axis=0),
        terminals=np.full(size, terminal),
        timeouts=timeouts,
    )


SMALL_FQE = {"hidden_sizes": (32, 32), "learning_rate": 1e-3, "batch_size": 64, "gamma": 0.9, "beta": 0.9}


def test_fqe_recovers_the_analytic_value_and_bootstraps_through_time_outs():
    actor = random_actor(4, 2, count=2)
    # no terminals (time-outs bootstrap): V = r / (1 - gamma) = 20
    config = fqe_config("quick", steps=1500, **SMALL_FQE)
    result = fitted_q_evaluation(synthetic_dataset(terminal=False), actor, config, progress=False)
    assert result.initial_states == 100
    np.testing.assert_allclose(result.values, 20.0, rtol=0.02)
    # every step terminal: V = r exactly
    config = fqe_config("quick", steps=1000, **SMALL_FQE)
    result = fitted_q_evaluation(synthetic_dataset(terminal=True), actor, config, progress=False)
    np.testing.assert_allclose(result.values, 2.0, rtol=0.01)
    assert len(result.loss_history) == 20 and np.all(result.final_loss < 0.05)


def test_fqe_moves_one_bellman_backup_per_target_time_constant():
    """Why the ``converged`` preset moves its target faster: with a constant reward of 1 at gamma 0.99, the
    target average (time constant ``1 / (1 - beta)`` steps) makes FQE a value iteration of about
    ``n (1 - beta)`` backups after ``n`` steps, so ``V_hat ~ (1 - gamma^(n (1 - beta))) / (1 - gamma)``: 14 of
    100 for Algorithm 3's beta 0.995 after 3,000 steps, 78 for beta 0.95."""
    actor = random_actor(4, 2, count=1)
    dataset = synthetic_dataset(terminal=False, reward=1.0)
    assert FQE_PRESETS["converged"].beta == 0.95 and FQE_PRESETS["paper"].beta == 0.995
    for beta in (0.95, 0.995):
        config = fqe_config(
            "converged", steps=3000, hidden_sizes=(32, 32), batch_size=64, gamma=0.99, beta=beta
        )
        result = fitted_q_evaluation(dataset, actor, config, progress=False)
        backups = 3000 * (1 - beta)
        np.testing.assert_allclose(result.values, (1 - 0.99**backups) / 0.01, rtol=0.1)


def test_batched_critics_are_independent():
    dataset = synthetic_dataset(terminal=False)
    dataset.rewards = np.random.default_rng(1).standard_normal(len(dataset)).astype(np.float32)
    actor = random_actor(4, 2, count=3, seed=2)
    config = fqe_config("quick", steps=60, **SMALL_FQE)
    batched = fitted_q_evaluation(dataset, actor, config, seed=3, progress=False)
    alone = fitted_q_evaluation(
        dataset, actor.subset([1]), config, seed=3, critic_ids=torch.tensor([1]), progress=False
    )
    np.testing.assert_allclose(alone.values[0], batched.values[1], rtol=1e-5)
    for together, single in zip(batched.critic.parameters, alone.critic.parameters, strict=True):
        torch.testing.assert_close(single[0], together[1], rtol=1e-5, atol=1e-6)
    assert not np.isclose(batched.values[0], batched.values[1])  # the critics did differ
    # chunking the critics through a step is a speed choice only
    chunked = fitted_q_evaluation(dataset, actor, replace(config, critic_chunk=2), seed=3, progress=False)
    np.testing.assert_allclose(chunked.values, batched.values, rtol=1e-5)


def test_rank_metrics_against_scipy_and_regret_by_hand():
    estimates = np.array([0.1, 0.4, 0.35, 0.8, 0.2, 0.2])
    truths = np.array([1.0, 3.0, 4.0, 2.0, 0.5, 0.7])
    correlations = rank_correlations(estimates, truths)
    assert correlations["spearman_rho"] == pytest.approx(stats.spearmanr(estimates, truths).statistic)
    assert correlations["kendall_tau"] == pytest.approx(stats.kendalltau(estimates, truths).statistic)
    assert np.isnan(rank_correlations(np.ones(3), np.arange(3.0))["spearman_rho"])
    # the top estimate (0.8) is policy 3, true value 2; the best true value is 4: regret (4 - 2) / 4
    assert regret_at_k(estimates, truths) == pytest.approx(0.5)
    assert regret_at_k(estimates, truths, normalization="range") == pytest.approx(2 / 3.5)
    assert regret_at_k(estimates, truths, k=3) == 0.0  # the top 3 by estimate include policy 2
    assert regret_at_k(truths, truths) == 0.0


def test_hypervolume_2d_by_hand():
    staircase = np.array([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]])
    assert hypervolume_2d(staircase, np.zeros(2)) == pytest.approx(6.0)
    # dominated points, duplicates and points outside the reference box add nothing
    extra = np.vstack([staircase, [[1.0, 1.0], [2.0, 2.0], [-1.0, 5.0], [4.0, 0.0]]])
    assert hypervolume_2d(extra, np.zeros(2)) == pytest.approx(6.0)
    assert hypervolume_2d(staircase, np.array([1.0, 1.0])) == pytest.approx(1.0)
    assert hypervolume_2d(np.array([[2.0, 3.0]]), np.array([0.5, 1.0])) == pytest.approx(3.0)
    assert hypervolume_2d(np.zeros((0, 2)), np.zeros(2)) == 0.0


def fake_run(home, size: int = 600):
    """A run directory with a 3-policy hopper pool from random parameters and the run's dataset."""
    build_dataset("hopper-random", size=size, workers=1)
    dataset = load_dataset("hopper-random", size=size)
    shape = PolicyShape(11, 3, (8, 8))
    generator = torch.Generator().manual_seed(0)
    entries = [
        {
            "policy": index,
            "phase": "v+",
            "update": 0,
            "reference": [0.5, 0.5],
            "objectives": [float(10 * index), float(5 - index)],
            "normalized_objectives": [index / 2, 1 - index / 2],
            "constraint": 0.0,
        }
        for index in range(3)
    ]
    result = PoolResult(
        parameters=torch.stack([shape.initial_parameters(generator) for _ in range(3)]),
        entries=entries,
        shape=shape,
        observation_mean=torch.as_tensor(dataset.observations.mean(0)),
        observation_std=torch.as_tensor(dataset.observations.std(0) + 1e-6),
        history=[],
        model_steps=0,
        wall_seconds=0.0,
        behavior_cloning_loss=float("nan"),
    )
    directory = home / "runs" / "p3-hopper-random-fake"
    start_record(
        directory,
        {"dataset": {"name": "hopper-random", "size": size, "content_hash": dataset.content_hash()}},
    )
    return directory, result


def test_evaluate_run_refuses_without_a_pool_then_writes_a_complete_evaluation(p3bench_home):
    directory, result = fake_run(p3bench_home)
    with pytest.raises(P3BenchError, match="no pool"):
        evaluate_run(directory)
    save_pool(directory, result)
    config = fqe_config("quick", steps=50, hidden_sizes=(16,), batch_size=32)
    written = evaluate_run(
        directory, episodes=3, selection_episodes=1, fqe_config=config, workers=1, progress=False
    )
    payload = read_json(directory / "evaluation.json")
    assert payload["pool_size"] == 3 and len(payload["policies"]) == 3 and payload["env"] == "hopper"
    policy = payload["policies"][0]
    assert len(policy["returns"]) == len(policy["scores"]) == len(policy["lengths"]) == 3
    assert policy["score_mean"] == pytest.approx(np.mean(normalized_score("hopper", policy["returns"])))
    selections = payload["selections"]
    assert selections["online"]["selection_real_steps"] == payload["real_environment"]["real_steps"]
    assert (
        selections["held_out"]["report_episodes"] == [1, 2] and selections["fqe"]["selection_real_steps"] == 0
    )
    assert len(payload["fqe"]["values"]) == 3 and payload["fqe"]["config"]["steps"] == 50
    low, high = payload["fqe"]["plausible_range"]  # the data's [min r, max r] / (1 - gamma)
    gamma = payload["fqe"]["config"]["gamma"]
    rewards = load_dataset("hopper-random", size=read_json(directory / "run.json")["dataset"]["size"]).rewards
    assert (low, high) == pytest.approx((rewards.min() / (1 - gamma), rewards.max() / (1 - gamma)), rel=1e-6)
    assert payload["fqe"]["outside_range"] == [
        i for i, value in enumerate(payload["fqe"]["values"]) if not low <= value <= high
    ]
    for key in ("spearman_rho", "kendall_tau", "regret_at_1", "regret_at_1_range"):
        assert key in payload["metrics"]
    hypervolume = payload["hypervolume"]
    # normalized points (0, 1), (0.5, 0.5), (1, 0) above (0, 0): only (0.5, 0.5) strictly dominates it
    assert hypervolume["normalized_objectives"]["value"] == pytest.approx(0.25)
    # raw points (0, 5), (10, 4), (20, 3) above the nadir (0, 3): (10 - 0) * (4 - 3) = 10
    assert hypervolume["objectives"] == {"reference": [0.0, 3.0], "value": pytest.approx(10.0)}
    assert payload["wall_seconds"]["total"] >= payload["wall_seconds"]["fqe"] > 0
    assert written["metrics"] == payload["metrics"]
    with pytest.raises(P3BenchError):
        evaluate_run(directory, episodes=3, selection_episodes=3, fqe_config=config, workers=1)


def test_evaluate_run_adds_an_offline_pick_per_estimator_and_discounted_agreement(p3bench_home):
    directory, result = fake_run(p3bench_home)
    save_pool(directory, result)
    config = fqe_config("quick", steps=20, hidden_sizes=(16,), batch_size=32)
    spec = "lstdq:features=16,transitions=none"
    payload = evaluate_run(
        directory,
        episodes=3,
        selection_episodes=1,
        fqe_config=config,
        workers=1,
        progress=False,
        estimators=(spec,),
    )
    chosen = payload["selections"][f"offline:{spec}"]
    values = payload["offline"][spec]["values"]
    assert chosen["selection_real_steps"] == 0 and chosen["policy"] == int(np.argmax(values))
    assert payload["discount"] == config.gamma
    assert all(len(policy["discounted_returns"]) == 3 for policy in payload["policies"])
    for agreement in (payload["offline"][spec]["agreement"], payload["metrics"]["discounted"]):
        assert set(agreement) >= {"discounted", "undiscounted", "absolute_error"}
    with pytest.raises(P3BenchError, match="different discounts"):
        evaluate_run(
            directory,
            episodes=3,
            selection_episodes=1,
            fqe_config=config,
            workers=1,
            estimators=("lstdq:gamma=0.9",),
        )


def test_an_undiscounted_estimator_stands_beside_fqe_and_is_judged_against_the_undiscounted_return(
    p3bench_home, monkeypatch
):
    """gamma 1 may sit beside FQE's 0.99 in a pool's evaluation: its own truth is the undiscounted real return
    (what a pool is ranked by), so an estimator that returns exactly that return has zero error and ranks
    perfectly. LSTD-Q and FQE refuse gamma 1 (no fixed point), in one line naming the estimator that can."""
    import p3bench.evaluation.run as run_module
    from p3bench.evaluation.estimators import Estimate

    directory, result = fake_run(p3bench_home)
    save_pool(directory, result)
    config = fqe_config("quick", steps=20, hidden_sizes=(16,), batch_size=32)
    undiscounted = "model-quick:gamma=1,horizon=40,rollouts=2"
    oracle: dict[str, np.ndarray] = {}

    def exact(estimator, dataset, actor, **keywords):  # the real undiscounted return, read from the episodes
        return Estimate(estimator, oracle["returns"], 0.0, 0)

    real_evaluate = run_module.evaluate_in_real_env

    def remembered(*arguments, **keywords):
        real = real_evaluate(*arguments, **keywords)
        oracle["returns"] = real.returns.mean(1)
        return real

    monkeypatch.setattr(run_module, "evaluate_in_real_env", remembered)
    monkeypatch.setattr(run_module, "estimate_values", exact)
    payload = evaluate_run(
        directory,
        episodes=3,
        selection_episodes=1,
        fqe_config=config,
        workers=1,
        progress=False,
        estimators=(undiscounted,),
    )
    agreement = payload["offline"][undiscounted]["agreement"]
    assert agreement["discounted"] == agreement["undiscounted"]
    assert agreement["absolute_error"] == pytest.approx(0.0, abs=1e-9)
    assert agreement["undiscounted"]["regret_at_1"] == 0.0
    assert payload["metrics"]["discounted"] != agreement  # FQE is still judged at its own gamma
    for refused in ("lstdq:gamma=1", "fqe-quick:gamma=1"):
        with pytest.raises(P3BenchError, match="needs 0 < gamma < 1") as error:
            evaluate_run(
                directory, episodes=3, selection_episodes=1, fqe_config=config, estimators=(refused,)
            )
        assert "model-heldout:gamma=1,horizon=1000" in str(error.value)


def test_a_second_evaluation_reuses_what_matches_and_computes_only_the_new_estimator(
    p3bench_home, monkeypatch
):
    import p3bench.evaluation.run as run_module

    directory, result = fake_run(p3bench_home)
    save_pool(directory, result)
    config = fqe_config("quick", steps=20, hidden_sizes=(16,), batch_size=32)
    first_spec, second_spec = "lstdq:features=16,transitions=none", "lstdq:features=32,transitions=none"
    options = dict(episodes=3, selection_episodes=1, fqe_config=config, workers=1, progress=False)
    first = evaluate_run(directory, estimators=(first_spec,), **options)
    assert first["reused"] == {"real_environment": False, "fqe": False, "offline": [], "curves": False}

    def refused(*arguments, **keywords):
        raise AssertionError("recomputed a part the stored evaluation holds")

    with monkeypatch.context() as patch:
        patch.setattr(run_module, "evaluate_in_real_env", refused)
        patch.setattr(run_module, "fitted_q_evaluation", refused)
        second = evaluate_run(directory, estimators=(first_spec, second_spec), **options)
    assert second["reused"] == {
        "real_environment": True,
        "fqe": True,
        "offline": [first_spec],
        "curves": False,
    }
    # an estimate stored before a config field existed is reused when the field's default is the value
    # asked for (the behaviour before the field), and recomputed when it is not
    stored = read_json(directory / "evaluation.json")
    del stored["offline"][first_spec]["config"]["row_chunk"]
    (directory / "evaluation.json").write_text(__import__("json").dumps(stored))
    older = evaluate_run(directory, estimators=(first_spec, second_spec), **options)
    assert sorted(older["reused"]["offline"]) == sorted([first_spec, second_spec])
    changed = f"{first_spec},row_chunk=4096"  # not the default (8192)
    evaluate_run(directory, estimators=(changed,), **options)
    stored = read_json(directory / "evaluation.json")
    del stored["offline"][changed]["config"]["row_chunk"]
    (directory / "evaluation.json").write_text(__import__("json").dumps(stored))
    recomputed = evaluate_run(directory, estimators=(changed,), **options)
    # recomputed; the two estimates it does not name are kept as they were (adding one keeps the others)
    assert sorted(recomputed["reused"]["offline"]) == sorted([first_spec, second_spec])
    assert recomputed["offline"][first_spec]["values"] == first["offline"][first_spec]["values"]
    assert f"offline:{second_spec}" in recomputed["selections"]
    # a kept estimate that no longer holds (here: its values lost) is dropped, not carried
    stored = read_json(directory / "evaluation.json")
    stored["offline"][second_spec]["values"][0] = None
    (directory / "evaluation.json").write_text(__import__("json").dumps(stored))
    pruned = evaluate_run(directory, estimators=(changed,), **options)
    assert second_spec not in pruned["offline"] and f"offline:{second_spec}" not in pruned["selections"]
    assert first_spec in pruned["offline"]
    for key in ("selections", "metrics", "policies", "real_environment"):
        kept = (
            {name: value for name, value in second[key].items() if name != f"offline:{second_spec}"}
            if (isinstance(second[key], dict))
            else second[key]
        )
        assert kept == first[key], key
    assert second["offline"][first_spec]["values"] == first["offline"][first_spec]["values"]
    assert second["wall_seconds"]["real_environment"] == first["wall_seconds"]["real_environment"]
    assert second["selections"][f"offline:{second_spec}"]["selection_real_steps"] == 0
    # another seed, a changed pool or --fresh: the real episodes are run again
    calls = []

    def counted(*arguments, **keywords):
        calls.append(1)
        return real_evaluate(*arguments, **keywords)

    real_evaluate = run_module.evaluate_in_real_env
    monkeypatch.setattr(run_module, "evaluate_in_real_env", counted)
    evaluate_run(directory, estimators=(first_spec,), fresh=True, **options)
    evaluate_run(directory, estimators=(first_spec,), seed=1, **options)
    save_pool(directory, replace(result, parameters=result.parameters * 0.5))
    changed = evaluate_run(directory, estimators=(first_spec,), **options)
    assert len(calls) == 3 and changed["reused"]["real_environment"] is False


def test_the_pool_fingerprint_covers_every_weights_file_and_the_snapshots(tmp_path):
    from p3bench.evaluation.run import pool_fingerprint

    (tmp_path / "pool.json").write_text("{}")
    seen = {pool_fingerprint(tmp_path)}
    for name in ("policies.pt", "pool.pt", "snapshots/pool.json", "snapshots/policies.pt"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_bytes(b"weights")
        seen.add(pool_fingerprint(tmp_path))
    (tmp_path / "policies.pt").write_bytes(b"other weights")
    seen.add(pool_fingerprint(tmp_path))
    assert len(seen) == 6  # every file, and every change of one, is another pool


def test_the_learners_own_ensemble_is_checked_against_the_run_record_before_any_work(p3bench_home):
    directory, result = fake_run(p3bench_home)
    save_pool(directory, result)
    record = read_json(directory / "run.json")
    record["model"] = {"directory": str(p3bench_home / "models" / "hopper-random-0123456789abcdef")}
    (directory / "run.json").write_text(__import__("json").dumps(record))
    options = dict(episodes=3, selection_episodes=1, workers=1, progress=False)
    with pytest.raises(P3BenchError, match="not the run's own ensemble hopper-random-0123456789abcdef"):
        evaluate_run(directory, fqe_config="quick", estimators=("model-heldout",), **options)
    assert not (directory / "evaluation.json").exists()


def test_a_seed_1_runs_other_ensemble_counts_from_its_own_model_seed_whatever_the_evaluation_seed(
    p3bench_home,
):
    """``model`` (offset 1) must never be the learner's own ensemble: for a seed-1 run evaluated with the
    default ``--seed 0`` it is seed 2, and ``model-heldout`` (offset 0) is the learner's seed-1 ensemble."""
    from p3bench.evaluation.estimators import parse_estimator
    from p3bench.evaluation.model_based import ensemble_directory
    from p3bench.evaluation.run import _check_own_ensemble, learner_model_seed

    directory, result = fake_run(p3bench_home)
    dataset = load_dataset("hopper-random", size=600)
    heldout, other = parse_estimator("model-heldout"), parse_estimator("model")
    own = ensemble_directory(dataset, heldout.config, 1)
    record = {"seed": 1, "model": {"seed": 1, "directory": str(own)}}
    model_seed = learner_model_seed(record, seed=0)
    assert model_seed == 1
    assert learner_model_seed({"seed": 3}, seed=0) == 3 and learner_model_seed({}, seed=5) == 5
    assert ensemble_directory(dataset, heldout.config, model_seed) == own
    assert ensemble_directory(dataset, other.config, model_seed) == ensemble_directory(
        dataset, heldout.config, 2
    )
    assert ensemble_directory(dataset, other.config, model_seed) != own
    _check_own_ensemble([heldout, other], record, dataset, model_seed)  # the own ensemble is found: no error
    with pytest.raises(P3BenchError, match="not the run's own ensemble"):
        _check_own_ensemble([heldout], record, dataset, 0)  # what the evaluation's seed 0 used to resolve to


def test_a_non_finite_estimate_is_never_the_offline_pick_and_none_finite_is_refused():
    returns = np.array([[1.0, 1.0], [5.0, 5.0], [3.0, 3.0]])
    lengths = np.full((3, 2), 10)
    evaluation = RealEvaluation("hopper", returns, lengths, np.ones((3, 2), bool), np.arange(2), 0.0, 0.0, 1)
    assert offline_selection(evaluation, np.array([np.nan, 1.0, 2.0])).policy == 2
    assert offline_selection(evaluation, np.array([1.0, np.inf, np.nan])).policy == 0
    assert offline_selection(evaluation, np.array([2.0, 2.0, -np.inf])).policy == 0  # ties: the lowest index
    with pytest.raises(P3BenchError, match="no finite value for any of the 3 policies"):
        offline_selection(evaluation, np.array([np.nan, np.nan, np.inf]), "fqe")


def test_gamma_1_estimators_stand_beside_fqe_but_fqe_at_gamma_1_takes_no_discounted_one():
    from p3bench.evaluation.estimators import check_estimators

    assert len(check_estimators(["model:gamma=1", "lstdq-quick"], gamma=0.99, undiscounted=True)) == 2
    with pytest.raises(P3BenchError, match=r"different discounts \(0.99, 1.0\)"):
        check_estimators(
            ["lstdq-quick"], gamma=1.0, undiscounted=True
        )  # its truth would be the gamma-1 return
    with pytest.raises(P3BenchError, match="different discounts"):
        check_estimators(["lstdq-quick", "model:gamma=1"])


def test_an_evaluation_stage_is_done_only_when_its_estimates_are_todays_computations():
    """A name alone does not make an estimate current: one stored before the observation clip, under the same
    spec, is another computation and is redone; one stored under another spelling of the same one is not."""
    import dataclasses

    from p3bench.common.files import as_json_values
    from p3bench.evaluation.estimators import parse_estimator
    from p3bench.evaluation.run import estimates_current

    spec = "model-heldout:gamma=1,horizon=1000"
    config = as_json_values(dataclasses.asdict(parse_estimator(spec).config))
    current = {spec: {"config": config, "values": [1.0, 2.0]}}
    assert estimates_current(current, (spec,), "hopper")
    assert estimates_current(current, ("model-heldout:horizon=1000,gamma=1",), "hopper")
    assert not estimates_current(current, (spec, "lstdq-quick"), "hopper")  # one missing
    before_clip = {key: value for key, value in config.items() if key != "clip_observations"}
    assert not estimates_current({spec: {"config": before_clip, "values": [1.0, 2.0]}}, (spec,), "hopper")
    assert not estimates_current({spec: {"config": config, "values": [1.0, None]}}, (spec,), "hopper")
    assert not estimates_current(current, ("model:not_a_field=1",), "hopper")


def test_fqe_tradeoff_milestones_equal_shorter_runs(p3bench_home):
    directory, result = fake_run(p3bench_home)
    save_pool(directory, result)
    with pytest.raises(P3BenchError, match="no evaluation.json"):
        measure_fqe_tradeoff(directory, load_dataset("hopper-random", size=600), progress=False)
    small = {"batch_size": 32}
    config = fqe_config("quick", steps=5, hidden_sizes=(8,), **small)
    evaluate_run(directory, episodes=2, selection_episodes=1, fqe_config=config, workers=1, progress=False)
    dataset = load_dataset("hopper-random", size=600)
    payload = measure_fqe_tradeoff(
        directory, dataset, sizes=((8,), (16,)), milestones=(5, 10), progress=False, **small
    )
    rows = payload["rows"]
    assert [(row["hidden_sizes"], row["steps"]) for row in rows] == [
        ([8], 5),
        ([8], 10),
        ([16], 5),
        ([16], 10),
    ]
    assert (
        rows[1]["wall_seconds"] >= rows[0]["wall_seconds"]
        and rows[1]["critic_tflop"] == 2 * rows[0]["critic_tflop"]
    )
    # the 5-step milestone of a 10-step run is exactly a 5-step FQE: its rank metrics match evaluate_run's
    evaluation = read_json(directory / "evaluation.json")
    np.testing.assert_allclose(rows[0]["values"], evaluation["fqe"]["values"], rtol=1e-6)
    assert rows[0]["spearman_rho"] == evaluation["metrics"]["spearman_rho"]
    assert read_json(directory / "fqe_tradeoff.json")["rows"] == rows
    with pytest.raises(P3BenchError, match="Cannot read critic sizes"):
        parse_sizes("64by64")
    assert parse_milestones("500,250,500") == (250, 500)


def test_curves_score_every_snapshot_with_the_evaluations_start_states(p3bench_home):
    from p3bench.p3.pool import save_snapshots
    from p3bench.pipeline import EvaluationInput, evaluation_done

    directory, result = fake_run(p3bench_home)
    generator = torch.Generator().manual_seed(1)
    early = torch.stack([result.shape.initial_parameters(generator) for _ in range(2)])
    snapshot = {
        "update": 1,
        "wall_seconds": 0.5,
        "policy_of_branch": [0, 1],
        "phase_of_branch": ["guided"] * 2,
    }
    # the last snapshot holds the pool's own policies, so its scores must be the pool's on the same episodes
    result = replace(
        result,
        snapshots=[
            {**snapshot, "fraction": 0.5, "updates": 2, "parameters": early},
            {
                **snapshot,
                "fraction": 1.0,
                "updates": 4,
                "wall_seconds": 1.0,
                "parameters": result.parameters,
                "policy_of_branch": [0, 1, 2],
                "phase_of_branch": ["v+"] * 3,
            },
        ],
    )
    save_pool(directory, result)
    assert save_snapshots(directory / "snapshots", result)
    spec = EvaluationInput(directory, 3, 1, "quick", workers=1, progress=False, curve_episodes=2)
    assert not evaluation_done(spec)
    payload = evaluate_run(directory, 3, 1, "quick", workers=1, progress=False, curve_episodes=2)
    assert evaluation_done(spec)
    curves = read_json(directory / "curves.json")
    assert payload["curves"]["episodes"] == 2 and payload["curves"]["snapshots"] == 5 == len(
        curves["snapshots"]
    )
    assert curves["fractions"] == [0.5, 1.0] and curves["episode_seeds"] == payload["episode_seeds"][:2]
    final = [row for row in curves["snapshots"] if row["fraction"] == 1.0]
    assert [row["candidate"] for row in final] == [0, 1, 2] and all(row["updates"] == 4 for row in final)
    for row, policy in zip(final, payload["policies"], strict=True):
        assert row["returns"] == policy["returns"][:2]
        assert row["score_mean"] == pytest.approx(np.mean(policy["scores"][:2]))
    (directory / "curves.json").unlink()
    assert not evaluation_done(spec)  # the snapshots are not scored any more
    assert not evaluation_done(replace(spec, curve_episodes=3))


def test_a_model_estimate_stored_before_the_observation_clip_is_not_reused_as_a_clipped_one():
    """Model rollouts clipped nothing before ``clip_observations`` existed, so a stored model-based estimate
    without the field is what ``clip_observations=false`` computes, never the clipped default."""
    import dataclasses

    from p3bench.common.files import as_json_values
    from p3bench.evaluation.estimators import parse_estimator
    from p3bench.evaluation.run import _same_estimate
    from p3bench.runs import PREDATED_BEHAVIOUR

    assert PREDATED_BEHAVIOUR["clip_observations"] is False
    clipped = parse_estimator("model-heldout:gamma=1,horizon=1000")
    assert clipped.config.clip_observations is True
    old_config = as_json_values(dataclasses.asdict(clipped.config))
    del old_config["clip_observations"]
    kept = {"config": old_config, "values": [1.0, 2.0]}
    assert not _same_estimate(
        kept, clipped, dataset=None, model_seed=0
    )  # refused on the config, before the model
    # asked for by what it computed (any spelling), the same stored estimate is found; the clipped one is not
    from p3bench.evaluation.run import _stored_estimate

    stored = {"model-heldout:gamma=1,horizon=1000": kept}
    unclipped = parse_estimator("model-heldout:horizon=1000,clip_observations=false,gamma=1")
    assert _stored_estimate(stored, unclipped, "hopper") is kept
    assert _stored_estimate(stored, clipped, "hopper") is kept  # its own spec: then refused on its config
    assert _stored_estimate(stored, parse_estimator("model-heldout:gamma=1"), "hopper") is None


def test_a_stored_estimate_whose_spec_changed_meaning_is_carried_under_what_it_computed(p3bench_home):
    """``model-heldout`` stored before the observation clip existed ran unclipped: adding another estimator
    keeps it as ``model-heldout:clip_observations=false`` (on hopper; on halfcheetah the clip is inert), and
    an ensemble is matched by its directory's name, not by the machine's root."""
    import dataclasses as dc

    from p3bench.evaluation.estimators import parse_estimator
    from p3bench.evaluation.model_based import ensemble_directory
    from p3bench.evaluation.run import _carried_estimates, _same_estimate

    estimator = parse_estimator("model-heldout")
    config = dc.asdict(estimator.config)
    del config["clip_observations"]  # written before the field existed
    stored = {"model-heldout": {"config": config, "values": [1.0, 2.0]}}
    asked = [parse_estimator("lstdq-quick")]
    kept = _carried_estimates(stored, asked, None, 0, "hopper", 0.99, progress=False)
    assert [other.spec for other in kept] == ["model-heldout:clip_observations=false"]
    assert kept[0].config.clip_observations is False
    kept = _carried_estimates(stored, asked, None, 0, "halfcheetah", 0.99, progress=False)
    assert [other.spec for other in kept] == ["model-heldout"]
    # asked for by its canonical name, it is not carried twice
    asked = [parse_estimator("model-heldout:clip_observations=false")]
    assert _carried_estimates(stored, asked, None, 0, "hopper", 0.99, progress=False) == []
    # lost values: dropped under either name
    stored["model-heldout"]["values"] = [None, 2.0]
    assert _carried_estimates(stored, [], None, 0, "hopper", 0.99, progress=False) == []

    dataset = synthetic_dataset(terminal=False, size=60)
    name = ensemble_directory(dataset, estimator.config, 0).name
    entry = {"config": dc.asdict(estimator.config), "values": [1.0], "model_directory": f"/elsewhere/{name}"}
    assert _same_estimate(entry, estimator, dataset, 0, "hopper")
    assert not _same_estimate(entry, estimator, dataset, 1, "hopper")  # another seed's ensemble


def test_an_evaluation_killed_after_its_real_episodes_keeps_them_for_the_rerun(p3bench_home, monkeypatch):
    import p3bench.evaluation.run as run_module

    directory, result = fake_run(p3bench_home)
    save_pool(directory, result)
    config = fqe_config("quick", steps=20, hidden_sizes=(16,), batch_size=32)
    options = dict(episodes=3, selection_episodes=1, fqe_config=config, workers=1, progress=False)

    def killed(*arguments, **keywords):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(run_module, "fitted_q_evaluation", killed)
        with pytest.raises(KeyboardInterrupt):
            evaluate_run(directory, **options)
    partial = directory / run_module.REAL_EPISODES_FILE
    assert partial.exists() and not (directory / "evaluation.json").exists()

    def refused(*arguments, **keywords):
        raise AssertionError("spent the real steps again")

    with monkeypatch.context() as patch:
        patch.setattr(run_module, "evaluate_in_real_env", refused)
        rerun = evaluate_run(directory, **options)
    assert rerun["reused"]["real_environment"] and not rerun["reused"]["fqe"]
    assert not partial.exists()  # the finished evaluation.json holds them now
    fresh = evaluate_run(directory, fresh=True, **options)
    assert [p["returns"] for p in fresh["policies"]] == [p["returns"] for p in rerun["policies"]]
    # other settings (more episodes) do not reuse the partial file's episodes
    with monkeypatch.context() as patch:
        patch.setattr(run_module, "fitted_q_evaluation", killed)
        with pytest.raises(KeyboardInterrupt):
            evaluate_run(directory, **{**options, "episodes": 4})
    assert read_json(partial)["episodes"] == 4


def test_a_model_estimator_says_that_it_trains_its_missing_ensemble_first(p3bench_home, capsys, monkeypatch):
    """A model-based estimator whose ensemble is not trained trains it inside the evaluation (hours at the
    paper preset): the evaluation says so, with the command that trains it alone; a trained one is silent."""
    from p3bench.dynamics.training import METADATA_FILE
    from p3bench.evaluation.estimators import parse_estimator
    from p3bench.evaluation.model_based import ensemble_directory
    from p3bench.evaluation.run import _say_if_it_trains

    monkeypatch.delenv("P3BENCH_MODEL_SOURCES", raising=False)
    build_dataset("hopper-random", size=600, workers=1)
    dataset = load_dataset("hopper-random", size=600)
    other = parse_estimator("model:gamma=1,horizon=10")
    _say_if_it_trains(other, dataset, 0, "hopper-random")
    notice = capsys.readouterr().err
    assert "first trains its ensemble (paper preset, seed 1)" in notice
    assert "p3bench model train --dataset hopper-random --preset paper --seed 1" in notice
    capped = parse_estimator("model:model_max_epochs=3,model_precision=bfloat16")
    _say_if_it_trains(capped, dataset, 2, "hopper-random")  # 600 transitions, not the name's 1M
    assert (
        "--preset paper --seed 3 --size 600 --model-max-epochs 3 --model-precision bfloat16`"
        in capsys.readouterr().err
    )
    _say_if_it_trains(parse_estimator("lstdq-quick"), dataset, 0, "hopper-random")
    assert capsys.readouterr().err == ""  # not model-based: nothing to train
    trained = ensemble_directory(dataset, other.config, 0)
    trained.mkdir(parents=True)
    (trained / METADATA_FILE).write_text("{}")
    _say_if_it_trains(other, dataset, 0, "hopper-random")
    assert capsys.readouterr().err == ""

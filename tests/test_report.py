"""``p3bench report`` (issue #6): Tables 1 and 2, the FQE compute table and the figures, from stored results."""

from __future__ import annotations

import csv
import io
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from p3bench.cli import main
from p3bench.common.files import read_json, write_json
from p3bench.errors import P3BenchError
from p3bench.p3.config import p3_config
from p3bench.report.build import write_report
from p3bench.report.results import collect_results, p3_config_changes
from p3bench.report.statistics import bootstrap_interval, summarize
from p3bench.report.tables import OFFLINE

ROOT = Path(__file__).resolve().parents[1]

EPISODES, SELECTION_EPISODES = 4, 1


def write_run(
    root: Path,
    run_id: str,
    scores: list[list[float]],
    *,
    algorithm: str = "p3",
    seed: int = 0,
    config: dict | None = None,
    held_out: int = 0,
    online: int = 0,
    fqe: int = 0,
    extra_entry: dict | None = None,
    budget: dict | None = None,
    generator: int = 1,
    entry_values: list[dict] | None = None,
    curves: list[dict] | None = None,
    model: dict | None = None,
    estimators: dict[str, int] | None = None,
    estimator_configs: dict[str, dict] | None = None,
    machine: dict | None = None,
) -> Path:
    """A run directory with run.json, pool.json and evaluation.json of known per-episode scores ``[M][E]``
    (``entry_values``: per-policy entry fields; ``curves``: the snapshot rows of a curves.json;
    ``estimator_configs``: the stored config of a further estimator's estimate)."""
    directory = root / run_id
    directory.mkdir(parents=True)
    count = len(scores)
    write_json(
        directory / "run.json",
        {
            "algorithm": algorithm,
            "preset": "quick",
            "seed": seed,
            "run_id": run_id,
            "dataset": {
                "name": "hopper-random",
                "size": 50_000,
                "source": "built",
                "behavior_normalized_score": 1.25,
                "generator_version": generator,
                "content_hash": "abc",
            },
            "config": config if config is not None else p3_config("hopper", "quick").as_dict(),
            "budget": {
                "total_updates": 90,
                "model_steps": 1_000_000 * (seed + 1),
                "real_steps": 0,
                "learner_wall_seconds": 60.0,
                "model_wall_seconds": 30.0,
                **(budget or {}),
            },
            **({"model": model} if model is not None else {}),
            **({"machine": machine} if machine is not None else {}),
        },
    )
    entries = [
        {
            "policy": index,
            "objectives": [100.0 + 10 * index, 50.0 - index],
            **(extra_entry or {}),
            **(entry_values[index] if entry_values else {}),
        }
        for index in range(count)
    ]
    if curves is not None:
        write_json(directory / "curves.json", {"episodes": 2, "unit": "updates", "snapshots": curves})
    write_json(directory / "pool.json", {"kind": "flat_mlp", "entries": entries})
    policies = [
        {
            "index": index,
            "scores": row,
            "returns": [10.0 * value for value in row],
            "lengths": [1000] * EPISODES,
            "score_mean": float(np.mean(row)),
            "score_std": float(np.std(row)),
            "fqe_value": float(count - index),
        }
        for index, row in enumerate(scores)
    ]

    def selection(policy: int, report: list[int], cost: int) -> dict:
        chosen = np.array(scores[policy])[report]
        return {
            "policy": policy,
            "report_episodes": report,
            "selection_episodes": [],
            "selection_real_steps": cost,
            "score_mean": float(chosen.mean()),
            "score_std": float(chosen.std()),
        }

    everything = list(range(EPISODES))
    write_json(
        directory / "evaluation.json",
        {
            "env": "hopper",
            "seed": seed,
            "episode_seeds": list(range(EPISODES)),
            "policies": policies,
            "selections": {
                "held_out": selection(
                    held_out, everything[SELECTION_EPISODES:], 1000 * SELECTION_EPISODES * count
                ),
                "online": selection(online, everything, 1000 * EPISODES * count),
                "fqe": selection(fqe, everything, 0),
                **{
                    f"offline:{spec}": selection(pick, everything, 0)
                    for spec, pick in (estimators or {}).items()
                },
            },
            "wall_seconds": {"fqe": 96.4, **{f"offline:{spec}": 12.0 for spec in estimators or {}}},
            "offline": {spec: {"config": config} for spec, config in (estimator_configs or {}).items()},
            "fqe": {
                "config": {"hidden_sizes": [64, 64], "steps": 1000},
                "values": [p["fqe_value"] for p in policies],
            },
            "metrics": {"spearman_rho": -0.5 + 0.1 * seed, "kendall_tau": -0.4, "regret_at_1": 0.1},
        },
    )
    return directory


def _csv_rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    """Three P3 seeds, a MOPO sweep, a TD3+BC policy, a no-StateNorm ablation and a scalarized run."""
    root = tmp_path / "runs"
    # held-out reports episodes 1..3 of policy 1: per-seed means 10, 20, 33
    for seed, value in enumerate((10.0, 20.0, 33.0)):
        write_run(
            root,
            f"p3-hopper-random-quick-s{seed}",
            [[0.0, 0.0, 0.0, 0.0], [99.0, value, value, value]],
            seed=seed,
            held_out=1,
            online=1,
        )
    write_run(
        root,
        "mopo-hopper-random-quick-s0",
        [[5.0, 6.0, 7.0, 8.0], [1.0, 2.0, 3.0, 4.0]],
        algorithm="mopo",
        config={},
        extra_entry={"lambda": 0.5},
    )
    write_run(
        root,
        "td3bc-hopper-random-quick-s0",
        [[4.0, 6.0, 8.0, 10.0]],
        algorithm="td3bc",
        config={},
        extra_entry={"alpha": 2.5},
    )
    ablation = {**p3_config("hopper", "quick").as_dict(), "state_normalization": False}
    write_run(root, "p3-nostatenorm-s0", [[1.0, 1.0, 3.0, 5.0]], config=ablation)
    scalarized = {**p3_config("hopper", "quick").as_dict(), "scalarization": True}
    write_run(
        root,
        "scalarized-hopper-random-quick-s0",
        [[2.0, 2.0, 2.0, 2.0]],
        algorithm="scalarized",
        config=scalarized,
    )
    (root / "not-evaluated").mkdir()
    write_json(root / "not-evaluated" / "run.json", {"algorithm": "p3"})
    return root


def test_every_row_says_whether_it_had_p3s_wall_clock_budget(runs: Path):
    from p3bench.report.tables import table_1_rows, table_2_rows

    # P3's learner took 60 s on every seed (write_run's default); MOPO and TD3+BC took 60 s on seed 0
    write_run(
        runs,
        "morel-hopper-random-quick-s0",
        [[1.0] * 4],
        algorithm="morel",
        config={},
        budget={"learner_wall_seconds": 45.0, "stopped_by": "wall_clock"},
    )
    write_run(
        runs,
        "bc-hopper-random-quick-s0",
        [[1.0] * 4],
        algorithm="bc",
        config={},
        budget={"learner_wall_seconds": 12.0, "stopped_by": "updates"},
    )
    write_run(runs, "td3bc-hopper-random-quick-s7", [[1.0] * 4], algorithm="td3bc", seed=7, config={})
    results, _ = collect_results([], runs)
    verdicts = {(row.method, row.selection): row.wall_budget for row in table_1_rows(results)}
    assert verdicts[("P3", "held-out")] == verdicts[("P3", OFFLINE)] == "reference"
    assert verdicts[("MOPO", "held-out")] == verdicts[("MOPO", OFFLINE)] == "matched"
    assert verdicts[("MOReL", "held-out")] == "unmatched (75% of P3)"
    assert verdicts[("BC", OFFLINE)] == "finished its updates first"
    # TD3+BC: seed 0 matched, seed 7 has no P3 run to compare with; the row says both
    assert verdicts[("TD3+BC", "held-out")] == "matched/no P3 run"
    ablations = {row.method: row.wall_budget for row in table_2_rows(results)}
    assert ablations["P3: no StateNorm"] == "matched"


def test_an_estimator_row_is_named_by_what_it_computed_not_by_the_spec_it_was_asked_for(tmp_path: Path):
    """The same spec stored before the observation clip (no ``clip_observations`` in its config: it ran
    unclipped) and after it are two rules; a spec's field order does not make a third."""
    import dataclasses

    from p3bench.evaluation.estimators import canonical_spec, parse_estimator

    spec = "model-heldout:horizon=1000,gamma=1"
    clipped = dataclasses.asdict(parse_estimator(spec).config)
    old = {key: value for key, value in clipped.items() if key != "clip_observations"}
    runs, scores = tmp_path / "runs", [[10.0] * 4, [20.0] * 4, [30.0] * 4]
    write_run(
        runs,
        "p3-hopper-random-quick-s0",
        scores,
        fqe=0,
        online=2,
        estimators={spec: 1},
        estimator_configs={spec: old},
    )
    write_run(
        runs,
        "p3-hopper-random-quick-s1",
        scores,
        seed=1,
        fqe=0,
        online=2,
        estimators={"model-heldout:gamma=1,horizon=1000": 2},
        estimator_configs={"model-heldout:gamma=1,horizon=1000": clipped},
    )
    results, _ = collect_results([], runs)
    write_report(results, tmp_path / "out")
    rows = {row["selection"]: row for row in _csv_rows(tmp_path / "out" / "table1.csv")}
    unclipped_rule = "offline pick (model-heldout:gamma=1,horizon=1000,clip_observations=false)"
    clipped_rule = "offline pick (model-heldout:gamma=1,horizon=1000)"
    assert (
        float(rows[unclipped_rule]["score_mean"]) == 20.0 and float(rows[clipped_rule]["score_mean"]) == 30.0
    )
    assert rows[unclipped_rule]["seeds"] == "0" and rows[clipped_rule]["seeds"] == "1"
    assert rows[clipped_rule]["selector"] == "model-heldout:gamma=1,horizon=1000, 12 s"
    assert canonical_spec("lstdq-quick") == "lstdq-quick" and canonical_spec("nonsense:x=1") == "nonsense:x=1"
    assert canonical_spec("model:gamma=0.9999999") == "model:gamma=0.9999999"  # never rounded into gamma=1
    # on halfcheetah, which clips nothing, the old and the clipped estimate are one computation and one name
    assert canonical_spec(spec, old, env="halfcheetah") == canonical_spec(spec, clipped, env="halfcheetah")
    assert canonical_spec(spec, old, env="halfcheetah") == "model-heldout:gamma=1,horizon=1000"
    assert (
        canonical_spec("fqe-quick:steps=500,hidden_sizes=32x32") == "fqe-quick:hidden_sizes=32x32,steps=500"
    )


def test_every_offline_estimator_is_a_rule_of_its_own_and_names_its_compute(tmp_path: Path):
    runs = tmp_path / "runs"
    scores = [[10.0] * 4, [20.0] * 4, [30.0] * 4]
    write_run(
        runs, "p3-hopper-random-quick-s0", scores, fqe=0, online=2, estimators={"lstdq-quick": 1, "model": 2}
    )
    results, _ = collect_results([], runs)
    write_report(results, tmp_path / "out")
    rows = {row["selection"]: row for row in _csv_rows(tmp_path / "out" / "table1.csv")}
    # FQE first, then the other estimators by name, then the rules that spend real steps
    assert list(rows) == [
        OFFLINE,
        "offline pick (lstdq-quick)",
        "offline pick (model)",
        "held-out",
        "oracle best-of-pool",
    ]
    assert [float(rows[rule]["score_mean"]) for rule in rows][:3] == [10.0, 20.0, 30.0]
    assert rows["offline pick (model)"]["selection_real_steps"] == "0"
    assert rows[OFFLINE]["selector"] == "FQE 64x64, 1000 steps, 96 s"
    assert rows["offline pick (lstdq-quick)"]["selector"] == "lstdq-quick, 12 s"
    assert rows["held-out"]["selector"] == "–"
    markdown = (tmp_path / "out" / "table1.md").read_text()
    assert "### Offline pick (lstdq-quick), 0 real steps to select" in markdown


def test_the_selection_table_scores_every_pick_against_the_online_best_and_the_chance_of_a_random_pass(
    tmp_path: Path,
):
    from p3bench.report.selection import render_selection_table, selection_records, selection_summary

    runs = tmp_path / "runs"
    # a spread pool: only the best (30) and 27 are within 5 points of it; FQE picks 10 (fails), the model 27
    spread = [[10.0] * 4, [20.0] * 4, [27.0] * 4, [30.0] * 4]
    write_run(runs, "p3-hopper-random-quick-s0", spread, fqe=0, online=3, estimators={"model": 2})
    # a flat pool: every candidate within reach, so any pick passes
    flat = [[31.0] * 4, [32.0] * 4, [33.0] * 4]
    write_run(runs, "p3-hopper-random-quick-s1", flat, seed=1, fqe=0, online=2, estimators={"model": 0})
    write_run(runs, "bc-hopper-random-quick-s0", [[5.0] * 4], algorithm="bc", config={})  # one candidate
    results, _ = collect_results([], runs)
    records = selection_records(results)
    assert [(r["seed"], r["selector"], r["pick"], r["gap"], r["passes"]) for r in records] == [
        ("0", OFFLINE, "10.0", "20.0", "no"),
        ("0", "offline pick (model)", "27.0", "3.0", "yes"),
        ("1", OFFLINE, "31.0", "2.0", "yes"),
        ("1", "offline pick (model)", "31.0", "2.0", "yes"),
    ]
    assert [r["random_pick_passes"] for r in records] == ["0.500", "0.500", "1.000", "1.000"]
    assert {r["method"] for r in records} == {"P3: our version"}  # BC's single policy is no selection
    assert records[0]["spearman_rho"] == "-0.50"  # FQE's stored rank agreement
    assert records[0]["selector_compute"] == "FQE 64x64, 1000 steps, 96 s"  # which FQE, at what cost
    assert selection_summary(records) == {OFFLINE: (1, 2), "offline pick (model)": (2, 2)}
    write_report(results, tmp_path / "out")
    markdown = (tmp_path / "out" / "selection.md").read_text()
    # against random picks' expectation (0.5 + 1.0), and on the one set that a random pick mostly fails
    assert "| offline pick (model) | 27.0 (–) pass | 31.0 (–) pass | 2 of 2 (1.5) | 1 of 1 |" in markdown
    assert (
        "| offline pick (FQE) | 10.0 (-0.50) fail | 31.0 (-0.40) pass | 1 of 2 (1.5) | 0 of 1 |" in markdown
    )
    assert "30.0 / 0.500" in markdown and "33.0 / 1.000" in markdown
    assert _csv_rows(tmp_path / "out" / "selection.csv")[1]["gap"] == "3.0"
    # two sets of one label (the same method and seed, another model) are two columns, named by run
    write_run(runs, "p3-hopper-random-quick-s0-model-e70", flat, fqe=2, online=2)
    results, _ = collect_results([], runs)
    markdown = render_selection_table(selection_records(results)).markdown
    header = markdown.split("\n| selector |")[1].split("\n")[0]
    assert "P3: our version s0 (p3-hopper-random-quick-s0)" in header
    assert "P3: our version s0 (p3-hopper-random-quick-s0-model-e70)" in header


def _p3_mopo_td3bc(runs: Path, p3: dict, mopo: dict, td3bc: dict) -> None:
    """A P3 run and a MOPO (per-candidate budget) and a TD3+BC run beside it, each with its own ``write_run``
    keywords, on the same data and seed."""
    write_run(runs, "p3-hopper-random-quick-s0", [[1.0] * 4, [2.0] * 4], **p3)
    write_run(
        runs,
        "mopo-hopper-random-quick-s0",
        [[1.0] * 4, [3.0] * 4],
        algorithm="mopo",
        config={"budget_scope": "candidate"},
        **mopo,
    )
    write_run(
        runs, "td3bc-hopper-random-quick-s0", [[1.0] * 4, [3.0] * 4], algorithm="td3bc", config={}, **td3bc
    )


def test_a_learner_that_shared_its_core_says_so_beside_its_budget(tmp_path: Path):
    """CPU seconds per wall second (issue 16: "the baseline was starved" is answered from the table): a
    candidate that had 0.67 of its core says so beside "matched", P3's own run beside "reference"; records without
    CPU seconds, shares of at least 0.9, and runs with two torch threads get no note."""
    from p3bench.report.tables import table_1_rows

    runs = tmp_path / "runs"
    _p3_mopo_td3bc(
        runs,
        {"budget": {"learner_wall_seconds": 600.0, "learner_cpu_seconds": 500.0}},
        {"budget": {"wall_seconds_by_policy": [600.0, 600.0], "cpu_seconds_by_policy": [590.0, 400.0]}},
        {"budget": {"learner_wall_seconds": 700.0, "learner_cpu_seconds": 660.0}},
    )
    write_run(runs, "bc-hopper-random-quick-s0", [[1.0] * 4], algorithm="bc", config={})
    results, _ = collect_results([], runs)
    rows = {(row.method, row.selection): row for row in table_1_rows(results)}
    assert rows[("P3", OFFLINE)].wall_budget == "reference; core share 0.83"
    assert rows[("MOPO", OFFLINE)].wall_budget == "matched; core share 0.67"  # its least-served candidate
    assert rows[("TD3+BC", OFFLINE)].wall_budget == "matched"  # 0.94 of its core
    assert rows[("BC", OFFLINE)].wall_budget.startswith("unmatched")  # no CPU seconds recorded: no note
    assert "core share" not in rows[("BC", OFFLINE)].wall_budget
    record = read_json(runs / "mopo-hopper-random-quick-s0" / "run.json")
    write_json(runs / "mopo-hopper-random-quick-s0" / "run.json", {**record, "torch_threads": 2})
    results, _ = collect_results([], runs)
    rows = {(row.method, row.selection): row for row in table_1_rows(results)}
    assert (
        rows[("MOPO", OFFLINE)].wall_budget == "matched"
    )  # two threads: the share says nothing of contention


def test_every_row_says_whether_its_rollouts_clipped_and_when_a_second_bought_less(tmp_path: Path):
    """The observation clip is a column (and a matrix mark), not a Table 2 variant; a baseline whose records
    read a GEMM speed under half of P3's says so beside "matched"; one candidate costs no real steps."""
    from p3bench.report.tables import UNCLIPPED_MARK, table_1_rows

    runs = tmp_path / "runs"
    unclipped = {**p3_config("hopper", "quick").as_dict(), "clip_observations": False}
    _p3_mopo_td3bc(
        runs,
        {"config": unclipped, "machine": {"gemm_gflops_1_thread": 90.0}},
        {"machine": {"gemm_gflops_1_thread": 40.0}},
        {"machine": {"gemm_gflops_1_thread": 80.0}},
    )
    results, _ = collect_results([], runs)
    rows = {(row.method, row.selection): row for row in table_1_rows(results)}
    assert rows[("P3", OFFLINE)].wall_budget == "reference"  # still P3 itself, not an ablation of Table 2
    assert rows[("MOPO", OFFLINE)].wall_budget == "matched; GEMM x0.44 of P3's"
    assert rows[("TD3+BC", OFFLINE)].wall_budget == "matched"  # 80 against 90: within 1.5x, no note
    write_report(results, tmp_path / "out")
    csv_rows = {(row["method"], row["selection"]): row for row in _csv_rows(tmp_path / "out" / "table1.csv")}
    # P3 unclipped by its config, MOPO by a record from before the field (it ran unclipped), TD3+BC: no rollouts
    assert [csv_rows[(method, OFFLINE)]["model_rollouts"] for method in ("P3", "MOPO", "TD3+BC")] == [
        "unclipped",
        "unclipped",
        "–",
    ]
    markdown = (tmp_path / "out" / "table1.md").read_text()
    p3_mopo_td3bc = f"| 1.0 ± 0.0{UNCLIPPED_MARK} | 1.0 ± 0.0{UNCLIPPED_MARK} | 1.0 ± 0.0 |"
    assert p3_mopo_td3bc in markdown
    # a second P3 seed: its cell is over seeds, so the one-seed cells of the same matrix are marked
    write_run(runs, "p3-hopper-random-quick-s1", [[1.0] * 4, [2.0] * 4], seed=1, config=unclipped)
    results, _ = collect_results([], runs)
    write_report(results, tmp_path / "again")
    markdown = (tmp_path / "again" / "table1.md").read_text()
    assert f"| 1.0 ± 0.0{UNCLIPPED_MARK} | 1.0 ± 0.0¹{UNCLIPPED_MARK} | 1.0 ± 0.0¹ |" in markdown


def test_two_runs_of_one_seed_in_one_row_are_a_clear_error(tmp_path: Path, capsys):
    """A clipped rerun beside the unclipped run of the same seed would be averaged as two seeds: refused."""
    runs = tmp_path / "runs"
    write_run(runs, "p3-hopper-random-quick-s0", [[1.0] * 4])
    write_run(runs, "p3-hopper-random-quick-s0-no-clip", [[2.0] * 4])
    assert main(["report", "--runs-dir", str(runs), "-o", str(tmp_path / "out")]) == 1
    error = capsys.readouterr().err
    assert "has two runs of one seed (p3-hopper-random-quick-s0, p3-hopper-random-quick-s0-no-clip)" in error
    assert error.count("\n") == 1 and not (tmp_path / "out" / "table1.md").exists()


def test_every_row_says_how_its_model_was_trained(tmp_path: Path):
    runs = tmp_path / "runs"
    stopped = {
        "epochs": 107,
        "stopped_by": "early_stopping",
        "holdout_mse": [0.01, 0.02, 0.06],
        "elites": [0, 1],
    }
    write_run(
        runs, "p3-hopper-random-quick-s0", [[1.0] * 4], model={**stopped, "uncertainty_error_spearman": 0.9}
    )
    capped = {
        "epochs": 16,
        "stopped_by": "max_epochs",
        "holdout_mse": [0.03],
        "elites": [0],
        "config": {"training_precision": "bfloat16"},
    }
    write_run(runs, "p3-hopper-random-quick-s1", [[1.0] * 4], seed=1, model=capped)
    # a sweep's chain loads the cell's model for P3 and names it in every record, TD3+BC's too, which never used it
    write_run(runs, "td3bc-hopper-random-quick-s0", [[1.0] * 4], algorithm="td3bc", config={}, model=stopped)
    results, _ = collect_results([], runs)
    write_report(results, tmp_path / "out")
    rows = {(row["method"], row["selection"]): row for row in _csv_rows(tmp_path / "out" / "table1.csv")}
    p3 = rows[("P3", "held-out")]
    # two seeds, one early-stopped and one capped: both labels, the elites' MSE averaged (0.015 and 0.03)
    assert p3["model_training"] == "107 ep, early stop/16 ep, capped, bfloat16"
    assert float(p3["model_holdout_mse"]) == pytest.approx(0.0225)
    assert float(p3["model_u_error_spearman"]) == pytest.approx(0.9)
    td3bc = rows[("TD3+BC", "held-out")]
    assert (td3bc["model_training"], td3bc["model_holdout_mse"], td3bc["model_u_error_spearman"]) == (
        "–",
        "",
        "",
    )
    assert td3bc["model_minutes"] == ""
    assert "16 ep, capped" in (tmp_path / "out" / "table1.md").read_text()


def test_table_1_rows_numbers_and_provenance_by_hand(runs: Path, tmp_path: Path):
    results, notes = collect_results([], runs)
    assert len(results) == 7 and notes == [
        f"skipped not-evaluated: no evaluation.json (run 'p3bench eval {runs / 'not-evaluated'}')"
    ]
    write_report(results, tmp_path / "out")
    rows = {(row["method"], row["selection"]): row for row in _csv_rows(tmp_path / "out" / "table1.csv")}
    assert (
        list(rows)
        == [
            ("P3", OFFLINE),
            ("P3", "held-out"),
            ("P3", "oracle best-of-pool"),
            ("MOPO", OFFLINE),
            ("MOPO", "held-out"),
            ("MOPO", "oracle best-of-pool"),
            ("TD3+BC", OFFLINE),
            ("TD3+BC", "held-out"),
            ("TD3+BC", "published default"),
            ("TD3+BC", "oracle best-of-pool"),
        ]
    )  # ablations go to Table 2 only; P3 first, then the baselines in the paper's order, each under every rule;
    # MOPO's pool holds no published-default lambda (1.0 on hopper-random), so it has no such row
    held_out = rows[("P3", "held-out")]
    # per-seed scores 10, 20, 33: mean 21, population std sqrt(((-11)^2 + (-1)^2 + 12^2) / 3) = sqrt(266 / 3)
    assert float(held_out["score_mean"]) == pytest.approx(21.0, abs=1e-4)
    assert float(held_out["score_std"]) == pytest.approx(math.sqrt(266 / 3), abs=1e-4)
    assert (held_out["n"], held_out["over"], held_out["seeds"]) == ("3", "seeds", "0,1,2")
    assert 10.0 <= float(held_out["ci_low"]) <= 21.0 <= float(held_out["ci_high"]) <= 33.0
    # provenance: data, behaviour score, generator, budget averaged over the seeds (model steps 1M, 2M, 3M)
    assert (held_out["data"], held_out["generator_version"], held_out["behavior_score"]) == (
        "local",
        "1",
        "1.2500",
    )
    assert (
        held_out["model_steps"] == "2000000"
        and held_out["updates"] == "90"
        and (held_out["learner_minutes"], held_out["model_minutes"]) == ("1", "0.5000")
    )
    assert (
        held_out["selection_real_steps"] == "2000" and held_out["runs"].count("p3-hopper-random-quick-s") == 3
    )
    # the oracle reports policy 1 on all four episodes: means (99 + 3v) / 4 = 32.25, 39.75, 49.5
    oracle = rows[("P3", "oracle best-of-pool")]
    assert float(oracle["score_mean"]) == pytest.approx(np.mean([32.25, 39.75, 49.5]), abs=1e-4)
    # one seed: mean and std over the selected policy's report episodes (MOPO: policy 0, episodes 1..3)
    mopo = rows[("MOPO", "held-out")]
    assert (float(mopo["score_mean"]), mopo["n"], mopo["over"]) == (7.0, "3", "episodes")
    assert float(mopo["score_std"]) == pytest.approx(np.std([6.0, 7.0, 8.0]), abs=1e-4)
    assert float(mopo["ci_low"]) <= 7.0 <= float(mopo["ci_high"])
    single = rows[("TD3+BC", "published default")]  # its one policy, alpha 2.5, on all episodes
    assert (float(single["score_mean"]), single["n"], single["selection_real_steps"]) == (7.0, "4", "0")
    # runs of the old protocol (no budget scope) are rendered and labelled as such
    assert single["protocol"] == "old protocol: single config" and single["candidates"] == "1: alpha 2.5"
    assert (
        mopo["protocol"] == "old protocol: sweep, whole-run budget"
        and held_out["protocol"] == "pool (Algorithm 1)"
    )
    markdown = (tmp_path / "out" / "table1.md").read_text()
    headline = markdown.index("### Offline pick (FQE, 0 real steps to select): the headline")
    assert headline < markdown.index("### Held-out online pick") < markdown.index("### Oracle best-of-pool")
    assert "| Dataset | P3 | MOPO | TD3+BC |" in markdown
    assert (
        "| hopper-random (50k, quick, generator 1) | 21.0 ± 9.4 |" in markdown
        and "percentile bootstrap" in markdown
    )
    latex = (tmp_path / "out" / "table1.tex").read_text()
    assert r"\begin{tabular}" in latex and r"21.0 $\pm$ 9.4" in latex and "percentile bootstrap" in latex


def test_runs_on_generator_1_and_2_data_are_separate_labelled_rows(runs: Path, tmp_path: Path):
    # a generator-2 rebuild of the same name, size and preset: its runs are never pooled with generator 1's
    write_run(
        runs, "p3-hopper-random-quick-s0-g2", [[0.0] * 4, [1.0, 50.0, 50.0, 50.0]], held_out=1, generator=2
    )
    results, _ = collect_results([], runs)
    write_report(results, tmp_path / "out")
    rows = [
        row
        for row in _csv_rows(tmp_path / "out" / "table1.csv")
        if (row["method"], row["selection"]) == ("P3", "held-out")
    ]
    by_generator = {row["generator_version"]: row for row in rows}
    assert set(by_generator) == {"1", "2"}
    assert (by_generator["1"]["n"], float(by_generator["2"]["score_mean"])) == ("3", 50.0)
    markdown = (tmp_path / "out" / "table1.md").read_text()
    assert "| hopper-random (50k, quick, generator 1) | 21.0 ± 9.4 |" in markdown
    assert "| hopper-random (50k, quick, generator 2) | 50.0 ± 0.0¹ |" in markdown  # one seed beside three


def test_table_2_holds_p3_and_its_ablations(runs: Path, tmp_path: Path):
    results, _ = collect_results([], runs)
    outcome = write_report(results, tmp_path / "out")
    rows = [(row["method"], row["selection"]) for row in _csv_rows(tmp_path / "out" / "table2.csv")]
    assert rows == [
        ("P3: scalarization", "held-out"),
        ("P3: scalarization", "oracle best-of-pool"),
        ("P3: no StateNorm", "held-out"),
        ("P3: no StateNorm", "oracle best-of-pool"),
        ("P3: our version", "held-out"),
        ("P3: our version", "oracle best-of-pool"),
    ]
    assert not any("Table 2 holds P3 itself only" in note for note in outcome.notes)
    names = sorted(path.name for path in (tmp_path / "out" / "figures").iterdir())
    assert names == [
        "fig4_objective_space_hopper-random-n50000-quick.png",
        "fig5_fqe_rank.png",
        "fig6_rank_correlation.png",
    ]


def test_variant_labels_name_every_change_from_the_preset():
    config = {
        **p3_config("hopper", "quick").as_dict(),
        "rank_shaping": False,
        "kappa": 2.0,
        "checkpoint_every": 9,
    }
    record = {"algorithm": "p3", "preset": "quick", "dataset": {"name": "hopper-random"}, "config": config}
    assert p3_config_changes(record) == ["kappa=2", "no RankShaping"]
    # the scalarization ablation: A.9's pool is plain "scalarization"; a record from before the field kept the
    # last 2 T_l of each weight vector, a variant of its own
    scalarized = {**p3_config("hopper", "quick").as_dict(), "scalarization": True}
    record = {**record, "algorithm": "scalarized", "config": scalarized}
    assert p3_config_changes(record) == ["scalarization"]
    del scalarized["scalarization_pool"]
    assert p3_config_changes(record) == ["scalarization", "trajectory pool"]


def test_regeneration_is_byte_identical(runs: Path, tmp_path: Path):
    first, second = tmp_path / "first", tmp_path / "second"
    assert main(["report", "--runs-dir", str(runs), "-o", str(first)]) == 0
    assert main(["report", "--runs-dir", str(runs), "-o", str(second)]) == 0
    files = sorted(path.relative_to(first) for path in first.rglob("*") if path.is_file())
    assert len(files) == 12 and files == sorted(  # tables 1, 2 and the selection table, 3 figures
        path.relative_to(second) for path in second.rglob("*") if path.is_file()
    )
    for name in files:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    before = {name: (first / name).read_bytes() for name in files}
    assert main(["report", "--runs-dir", str(runs), "-o", str(first)]) == 0  # over the old files: unchanged
    assert all((first / name).read_bytes() == data for name, data in before.items())
    assert not list(first.rglob("*.partial"))


def test_runs_by_id_or_path_and_clear_errors(runs: Path, tmp_path: Path, capsys):
    results, _ = collect_results(
        ["p3-hopper-random-quick-s1", str(runs / "mopo-hopper-random-quick-s0")], runs
    )
    assert [result.run_id for result in results] == [
        "mopo-hopper-random-quick-s0",
        "p3-hopper-random-quick-s1",
    ]
    with pytest.raises(P3BenchError, match="No run 'no-such-run'") as error:
        collect_results(["no-such-run"], runs)
    assert "--runs-dir" in error.value.fix and "e.g. mopo-hopper-random-quick-s0" in error.value.fix
    with pytest.raises(P3BenchError, match="was not evaluated") as error:
        collect_results(["not-evaluated"], runs)
    assert "p3bench eval" in error.value.fix
    with pytest.raises(P3BenchError, match="There is no runs directory"):
        collect_results([], tmp_path / "nowhere")
    assert main(["report", "no-such-run", "--runs-dir", str(runs), "-o", str(tmp_path / "out")]) == 1
    assert "No run 'no-such-run'" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_fqe_compute_table_only_with_several_fqe_configs(runs: Path, tmp_path: Path):
    results, _ = collect_results(["p3-hopper-random-quick-s0"], runs)
    outcome = write_report(results, tmp_path / "without")
    assert not (tmp_path / "without" / "fqe_compute.csv").exists()
    assert any("FQE compute table skipped" in note for note in outcome.notes)
    rows = [
        {
            "hidden_sizes": [64, 64],
            "steps": steps,
            "wall_seconds": steps / 100,
            "critic_tflop": 0.5,
            "spearman_rho": rho,
            "kendall_tau": rho / 2,
            "regret_at_1": 0.0,
        }
        for steps, rho in ((500, 0.25), (250, 0.125))
    ]
    write_json(
        runs / "p3-hopper-random-quick-s0" / "fqe_tradeoff.json",
        {"config": {"batch_size": 256}, "rows": rows},
    )
    results, _ = collect_results(["p3-hopper-random-quick-s0"], runs)
    write_report(results, tmp_path / "with")
    table = _csv_rows(tmp_path / "with" / "fqe_compute.csv")
    assert [(row["critic"], row["steps"], row["spearman_rho"], row["batch_size"]) for row in table] == [
        ("64x64", "250", "0.125", "256"),
        ("64x64", "500", "0.250", "256"),
    ]


def test_bootstrap_interval_is_deterministic_and_brackets_the_mean():
    values = [3.0, 9.0, 4.0, 12.0, 7.0]
    low, high = bootstrap_interval(values)
    assert (low, high) == bootstrap_interval(values)
    assert min(values) <= low <= np.mean(values) <= high <= max(values)
    assert bootstrap_interval([2.5]) == (2.5, 2.5)
    spread = summarize(values, "episodes")
    assert (spread.mean, spread.std, spread.count) == (7.0, pytest.approx(np.std(values)), 5)
    # a wider sample gives a wider interval around the same mean
    wide_low, wide_high = bootstrap_interval([7.0 + 2 * (value - 7.0) for value in values])
    assert wide_low < low and wide_high > high


def test_fair_protocol_rows_state_candidates_budgets_and_the_published_default(runs: Path, tmp_path: Path):
    lambdas = [0.1, 0.5, 1.0]  # hopper-random's published default is 1.0 (MOPO_DEFAULT_SETTING)
    write_run(
        runs,
        "mopo-hopper-random-quick-s0-grid",
        [[1.0] * 4, [2.0] * 4, [4.0, 5.0, 6.0, 7.0]],
        algorithm="mopo",
        config={"budget_scope": "candidate", "budget_p3_multiple": 1.0, "budget_minutes": 1.0},
        entry_values=[{"lambda": value} for value in lambdas],
        budget={
            "budget_minutes_by_policy": [1.0, 1.0, 1.0],
            "updates_by_policy": [100, 200, 300],
            "wall_seconds_by_policy": [61.0, 59.0, 60.5],
            "stopped_by_policy": ["wall_clock"] * 3,
            "published_updates": 3_000_000,
        },
    )
    results, _ = collect_results(["p3-hopper-random-quick-s0", "mopo-hopper-random-quick-s0-grid"], runs)
    write_report(results, tmp_path / "out")
    rows = {
        row["selection"]: row for row in _csv_rows(tmp_path / "out" / "table1.csv") if row["method"] == "MOPO"
    }
    default = rows["published default"]
    assert default["selected_policies"] == str(lambdas.index(1.0)) and float(default["score_mean"]) == 5.5
    assert default["selection_real_steps"] == "0" and default["n"] == "4"
    assert default["protocol"] == "candidates, per-candidate budget"
    assert default["candidates"] == "3: lambda 0.1, 0.5, 1"
    assert default["budget_per_candidate"] == "1.0 min (x1 P3)" and default["updates_per_candidate"] == "200"
    assert default["published_updates"] == "3000000"
    # one candidate had less than P3's 60 s: the run is not compute-matched, and the row says by how much
    assert {row["wall_vs_p3"] for row in rows.values()} == {"unmatched (98% of P3)"}
    assert float(rows["held-out"]["selection_real_steps"]) > 0 == float(rows[OFFLINE]["selection_real_steps"])
    markdown = (tmp_path / "out" / "table1.md").read_text()
    assert "200 of 3.0M (0.0%)" in markdown and "### Published-default config alone" in markdown


def test_learning_curves_draw_the_best_snapshot_and_p3s_mean_or_the_default(runs: Path, tmp_path: Path):
    from p3bench.report.plots import curve_points

    def rows(candidates: list[int], scores: list[list[float]], walls: list[float]) -> list[dict]:
        return [
            {
                "fraction": fraction,
                "candidate": candidate,
                "updates": 10 * (position + 1),
                "wall_seconds": walls[position] + candidate,
                "score_mean": scores[position][candidate],
            }
            for position, fraction in enumerate((0.5, 1.0))
            for candidate in candidates
        ]

    p3 = runs / "p3-hopper-random-quick-s0"
    shutil.rmtree(runs / "mopo-hopper-random-quick-s0")  # the grid run below is MOPO's seed 0 now
    write_json(
        p3 / "curves.json", {"unit": "policy updates", "snapshots": rows([0, 1], [[1, 3], [5, 9]], [30, 60])}
    )
    write_run(
        runs,
        "mopo-hopper-random-quick-s0-grid",
        [[1.0] * 4, [2.0] * 4],
        algorithm="mopo",
        config={"budget_scope": "candidate"},
        entry_values=[{"lambda": 0.5}, {"lambda": 1.0}],
        curves=rows([0, 1], [[8, 2], [4, 6]], [60, 120]),
    )
    results, _ = collect_results([], runs)
    by_id = {result.run_id: result for result in results}
    ours = curve_points(by_id["p3-hopper-random-quick-s0"])
    assert [point.score for point in ours["best"]] == [3, 9] and [p.score for p in ours["second"]] == [2, 7]
    assert [point.compute_seconds for point in ours["best"]] == [30, 60]  # one learner: its own clock
    mopo = curve_points(by_id["mopo-hopper-random-quick-s0-grid"])
    assert [point.score for point in mopo["best"]] == [8, 6] and [p.score for p in mopo["second"]] == [2, 6]
    # compute: both candidates' clocks together (60 + 61, 120 + 121), i.e. about 2 P3 runs at the end
    assert [point.compute_seconds for point in mopo["best"]] == [121, 241]
    outcome = write_report(results, tmp_path / "out")
    names = {path.name for path in (tmp_path / "out" / "figures").iterdir()}
    assert {"fig3_curves_hopper-random-n50000-quick.png", "fig3_compute.png"} <= names
    assert not any(note.startswith("Fig. 3") for note in outcome.notes)


def test_the_committed_runs_of_the_old_protocol_still_render_and_say_so(tmp_path: Path):
    results, _ = collect_results([], ROOT / "reports" / "runs")
    outcome = write_report(results, tmp_path / "out")
    rows = _csv_rows(tmp_path / "out" / "table1.csv")
    baselines = [row for row in rows if row["method"] != "P3"]
    assert baselines and {row["protocol"] for row in baselines} == {"old protocol: single config"}
    assert {row["method"] for row in rows if row["selection"] == OFFLINE} >= {"P3", "MOPO", "MOReL", "TD3+BC"}
    assert any(note.startswith("Fig. 3 skipped") for note in outcome.notes)  # they kept no snapshots

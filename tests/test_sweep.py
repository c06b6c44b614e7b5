"""``p3bench sweep`` and the stages it shares with ``p3bench run``, on tiny chains (2k transitions, tiny learners).

The local executor's results are made once per module and are the reference: a rerun skips every finished cell,
``p3bench report`` reads the results directory as it is, a chain killed with SIGKILL fails its cell within
seconds (the other cell goes on) and its rerun reaches the same results, and Ray (a cluster started in the test,
and a head plus a worker node started with ``ray start``) returns results equal to the local executor's.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import io
import json
import multiprocessing
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
import torch

from p3bench.baselines.config import TD3BC_SWEEP, TD3BCConfig
from p3bench.cli import main
from p3bench.common.files import read_json
from p3bench.common.progress_log import ProgressLog
from p3bench.pipeline import (
    DataInput,
    EvaluationInput,
    LearnerInput,
    ModelInput,
    SelectionInput,
    data_done,
    data_stage,
    evaluation_done,
    evaluation_stage,
    learner_done,
    learner_stage,
    model_done,
    model_stage,
    selection_done,
    selection_stage,
)
from p3bench.sweep import SweepConfig, results_done, run_sweep
from tests.test_run import TINY

ROOT = Path(__file__).resolve().parents[1]
BASELINE_TINY = {"hidden_sizes": (8, 8), "objective_episodes": 3, "objective_horizon": 5}
OVERRIDES = {"p3": TINY, "td3bc": {**BASELINE_TINY, "updates": 30}, "bc": {**BASELINE_TINY, "updates": 20}}
CELLS = ("hopper-random-s0", "hopper-random-s1")
P3_MULTIPLE = 30.0
#: The learners' run ids in a tiny cell: TD3+BC runs its candidate grid, at 30 times P3's wall clock.
#: Run-id suffixes: P3's model is capped at 2 epochs (``-model-e2``); the model-free learners' ids ignore the cap.
SUFFIXES = {"p3": "-model-e2", "td3bc": f"-grid-p3x{P3_MULTIPLE:g}", "bc": f"-p3x{P3_MULTIPLE:g}"}
requires_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason="Ray is not installed (pip install -e '.[ray]'; CI installs it, as the README's set-up line says)",
)


def tiny_config(results: Path, **changes: object) -> SweepConfig:
    """Two cells (hopper-random, seeds 0 and 1) of P3, TD3+BC (its alpha grid) and BC on 2000 transitions, each
    baseline candidate with 30 times P3's learner wall clock (so that the update limit, not a busy machine's
    clock, stops the tiny learners, and the executors' results can be compared exactly)."""
    settings = dict(
        datasets=("hopper-random",),
        seeds=(0, 1),
        results=results,
        algorithms=("p3", "td3bc", "bc"),
        preset="quick",
        size=2000,
        episodes=2,
        selection_episodes=1,
        overrides=OVERRIDES,
        model_overrides={"max_epochs": 2},
        workers=2,
        rates_from=(),
        refresh_seconds=1.0,
        p3_multiple=P3_MULTIPLE,
        curve_episodes=2,
    )
    settings.update(changes)
    return SweepConfig(**settings)


def comparable(results: Path) -> dict[str, dict]:
    """Per run: pool weights, pool entries (less their wall clock and the budget derived from P3's), real returns,
    FQE values, selections."""
    runs = {}
    for directory in sorted(path for path in results.iterdir() if (path / "run.json").exists()):
        weights = directory / ("pool.pt" if (directory / "pool.pt").exists() else "policies.pt")
        entries = read_json(directory / "pool.json")["entries"]
        evaluation = read_json(directory / "evaluation.json")
        runs[directory.name] = {
            "weights": torch.load(weights, weights_only=True),
            "entries": [
                {k: v for k, v in entry.items() if k not in ("wall_seconds", "cpu_seconds", "budget_minutes")}
                for entry in entries
            ],
            "returns": [policy["returns"] for policy in evaluation["policies"]],
            "fqe": evaluation["fqe"]["values"],
            "selections": evaluation["selections"],
        }
    return runs


def same(left: object, right: object) -> bool:
    """Equal, tensors exactly, inside any nesting of dicts and lists."""
    if isinstance(left, torch.Tensor):
        return isinstance(right, torch.Tensor) and torch.equal(left, right)
    if isinstance(left, dict):
        return (
            isinstance(right, dict)
            and left.keys() == right.keys()
            and all(same(left[k], right[k]) for k in left)
        )
    if isinstance(left, list | tuple):
        return len(left) == len(right) and all(same(a, b) for a, b in zip(left, right, strict=True))
    return left == right


def assert_same_results(results: Path, reference: Path) -> None:
    ours, theirs = comparable(results), comparable(reference)
    assert sorted(ours) == sorted(theirs) and len(ours) == 6
    for name, run in ours.items():
        assert same(run, theirs[name]), name


class StampedStream(io.StringIO):
    """stderr for a sweep that remembers when each text first appeared."""

    def __init__(self) -> None:
        super().__init__()
        self.first_seen: dict[str, float] = {}

    def write(self, text: str) -> int:
        count = super().write(text)
        for line in text.splitlines():
            self.first_seen.setdefault(" ".join(line.split()), time.monotonic())
        return count

    def isatty(self) -> bool:
        return False


@pytest.fixture(scope="module")
def local_results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The local executor's results of the two tiny cells: the reference every other test compares with."""
    base = tmp_path_factory.mktemp("local")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("P3BENCH_HOME", str(base / "home"))
        stream = StampedStream()
        outcome = run_sweep(tiny_config(base / "results"), stream)
    assert [result.finished for result in outcome.results] == [True, True], stream.getvalue()
    return base / "results"


# --- the stages --------------------------------------------------------------------------------------------


def test_each_stage_is_skipped_when_its_files_are_intact_and_redone_when_not(tmp_path):
    data_input = DataInput("hopper-random", "quick", 600, workers=1)
    assert not data_done(data_input)
    data = data_stage(data_input)
    assert data_done(data_input) and len(data.dataset) == 600
    model_input = ModelInput(data, "quick", 0, overrides={"max_epochs": 1}, progress=False)
    assert not model_done(model_input)
    model = model_stage(model_input)
    assert model_done(model_input) and model.trained.metadata["epochs"] == 1
    learner_input = LearnerInput("p3", data, model, "quick", 0, dataset_size=600, overrides=TINY)
    assert not learner_done(learner_input.directory)
    outcome = learner_stage(learner_input)
    assert learner_done(outcome.directory) and outcome.record["status"] == "complete"
    (outcome.directory / "pool.pt").rename(tmp_path / "pool.pt")  # weights gone: not done
    assert not learner_done(outcome.directory)
    (tmp_path / "pool.pt").rename(outcome.directory / "pool.pt")
    evaluation_input = EvaluationInput(outcome.directory, 2, 1, "quick", workers=1, progress=False)
    assert not evaluation_done(evaluation_input)
    evaluation_stage(evaluation_input)
    assert evaluation_done(evaluation_input)
    other_settings = EvaluationInput(outcome.directory, 3, 1, "quick", workers=1, progress=False)
    assert not evaluation_done(other_settings)  # the file is another evaluation's
    # an estimator asked for is missing: not done; one added by hand later does not undo the stage
    added = dataclasses.replace(evaluation_input, estimators=("lstdq:features=16,transitions=none",))
    assert not evaluation_done(added)
    evaluation_stage(added)
    assert evaluation_done(added) and evaluation_done(evaluation_input)
    selection_input = SelectionInput((outcome.directory,), tmp_path / "selection.json")
    assert not selection_done(selection_input)
    rows = selection_stage(selection_input).rows
    evaluation = read_json(outcome.directory / "evaluation.json")
    assert rows[0]["fqe"]["policy"] == evaluation["selections"]["fqe"]["policy"]
    assert rows[0]["fqe"]["selection_real_steps"] == 0 and rows[0]["pool_size"] == 4
    assert selection_done(selection_input)
    evaluation_stage(other_settings)  # a new evaluation: the selection over the old one is stale
    assert not selection_done(selection_input)
    # a truncated dataset file is not intact: the data stage is not done (and rebuilds it)
    path = next((Path(os.environ["P3BENCH_HOME"]) / "datasets").rglob("*.hdf5"))
    path.write_bytes(path.read_bytes()[:1000])
    assert not data_done(data_input)
    assert data_stage(data_input).dataset.content_hash() == data.dataset.content_hash()


def test_a_chain_refuses_a_checkpoint_of_other_settings_before_its_model_stage():
    """A learner checkpoint made under another config fails the cell with the difference named, and no model
    is trained for it (the model stage comes after the check)."""
    from p3bench.common.files import write_json
    from p3bench.runs import run_directory
    from p3bench.sweep import ChainSpec, run_chain

    spec = ChainSpec(
        "hopper-random", 0, ("p3",), size=600, overrides={"p3": TINY}, model_overrides={"max_epochs": 1}
    )
    directory = run_directory(spec.run_ids()["p3"])
    directory.mkdir(parents=True)
    from p3bench.p3.config import p3_config

    started = p3_config("hopper", "quick", **{**TINY, "perturbations": 99}).as_dict()
    write_json(directory / "run.json", {"config": started, "status": "interrupted"})
    (directory / "checkpoint.pt").write_bytes(b"")
    result = run_chain(spec)
    assert not result.finished and "other settings: perturbations 99 then, 2 now" in result.error
    assert [name for name, _, _ in result.stages] == ["data"]
    assert not (Path(os.environ["P3BENCH_HOME"]) / "models").exists()


def test_a_sweep_refuses_before_any_work_to_overwrite_held_results_of_other_settings(tmp_path):
    """Results held under a learner's id but made before the observation clip are not that learner's results:
    the driver neither skips to them nor silently writes a new run over them, and says how to keep them."""
    import dataclasses

    from p3bench.common.files import as_json_values, write_json
    from p3bench.errors import P3BenchError
    from p3bench.p3.config import p3_config
    from p3bench.sweep import ChainSpec, check_held_settings, results_done

    spec = ChainSpec("hopper-random", 0, ("p3",), preset="quick")
    run = tmp_path / spec.run_ids()["p3"]
    run.mkdir()
    stored = as_json_values(dataclasses.asdict(p3_config("hopper", "quick")))
    write_json(run / "pool.json", {"kind": "flat_mlp", "entries": []})
    (run / "pool.pt").write_bytes(b"weights")
    (run / "evaluation.json").write_text("{}")
    write_json(run / "run.json", {"config": stored, "status": "complete"})
    check_held_settings(tmp_path, spec)  # made under today's settings: held
    assert results_done(tmp_path, run.name, spec.learner_config("p3"), spec.env)
    del stored["clip_observations"]
    write_json(run / "run.json", {"config": stored, "status": "complete"})
    assert not results_done(tmp_path, run.name, spec.learner_config("p3"), spec.env)
    with pytest.raises(
        P3BenchError, match="holds complete results made under other settings .clip_observations"
    ):
        check_held_settings(tmp_path, spec)
    check_held_settings(
        tmp_path, ChainSpec("halfcheetah-random", 0, ("p3",), preset="quick")
    )  # not held there


# --- the local executor ------------------------------------------------------------------------------------


def test_a_local_sweep_writes_every_cell_a_rerun_skips_them_and_report_reads_the_results(
    local_results, tmp_path, monkeypatch, capsys
):
    runs = sorted(path.name for path in local_results.iterdir() if (path / "run.json").exists())
    assert runs == sorted(
        f"{algorithm}-hopper-random-quick-s{seed}-n2000{suffix}"
        for algorithm, suffix in SUFFIXES.items()
        for seed in (0, 1)
    )
    for run in runs:
        assert read_json(local_results / run / "run.json")["status"] == "complete"
        assert read_json(local_results / run / "run.json")["torch_threads"] == 1
        assert not (local_results / run / "checkpoint.pt").exists()  # results, not caches
        # the learning curves came back: the snapshot pool and its real scores
        curves = read_json(local_results / run / "curves.json")
        assert len(curves["snapshots"]) == len(
            read_json(local_results / run / "snapshots" / "pool.json")["entries"]
        )
    p3 = read_json(local_results / "p3-hopper-random-quick-s0-n2000-model-e2" / "run.json")
    td3bc = read_json(local_results / f"td3bc-hopper-random-quick-s0-n2000{SUFFIXES['td3bc']}" / "run.json")
    # every candidate of the grid got its own P3_MULTIPLE x P3's learner wall clock on the same data and seed
    assert td3bc["config"]["sweep"] == list(TD3BC_SWEEP) and td3bc["config"]["budget_scope"] == "candidate"
    seconds = p3["budget"]["learner_wall_seconds"]
    assert td3bc["budget"]["budget_minutes_by_policy"] == [pytest.approx(P3_MULTIPLE * seconds / 60)] * 3
    assert td3bc["budget"]["matched_to"]["run"] == "p3-hopper-random-quick-s0-n2000-model-e2"
    for cell in CELLS:
        assert "Traceback" not in (local_results / "logs" / f"{cell}.log").read_text()
        rows = read_json(local_results / "cells" / f"{cell}-quick.json")["rows"]
        assert sorted(row["algorithm"] for row in rows) == ["bc", "p3", "td3bc"]
        defaults = {row["algorithm"]: row["published_default"] for row in rows}
        assert defaults["p3"] is None and defaults["bc"]["policy"] == 0
        assert TD3BC_SWEEP[defaults["td3bc"]["policy"]] == TD3BCConfig().alpha
    # a rerun, even from an empty cache, finds every cell done and runs nothing
    monkeypatch.setenv("P3BENCH_HOME", str(tmp_path / "fresh"))
    stream = StampedStream()
    outcome = run_sweep(tiny_config(local_results), stream)
    assert outcome.results == () and all(plan.done for plan in outcome.plans)
    assert not (tmp_path / "fresh" / "datasets").exists()
    assert "2 of 2 cell(s) finished" in stream.getvalue()
    # p3bench report reads the results directory as it is
    assert main(["report", "--runs-dir", str(local_results), "-o", str(tmp_path / "report")]) == 0
    printed = capsys.readouterr().out
    assert "6 runs" in printed and "TD3+BC" in printed and "BC" in printed
    table = (tmp_path / "report" / "table1.md").read_text()
    assert "hopper-random" in table and "P3" in table


def test_learners_finished_in_the_cache_count_in_the_plan_and_are_handed_over_without_rerunning(
    local_results, tmp_path, monkeypatch
):
    """A learner finished in this node's cache but not under ``--results`` (another results directory, a
    driver stopped before it wrote) is cached in the plan, costs nothing in its estimate, and a sweep hands
    its results over without training or scoring anything again."""
    from p3bench.sweep import plan_sweep

    monkeypatch.setenv("P3BENCH_HOME", str(local_results.parent / "home"))  # the fixture's cache
    config = tiny_config(tmp_path / "results")
    plans = plan_sweep(config)
    for plan in plans:
        assert not plan.done and plan.todo == [] and plan.measured_seconds == 0.0
    stream = StampedStream()
    outcome = run_sweep(config, stream)
    assert [result.finished for result in outcome.results] == [True, True], stream.getvalue()
    for result in outcome.results:
        assert all(skipped for _, _, skipped in result.stages)  # every stage was cached
    assert_same_results(tmp_path / "results", local_results)


def test_learners_held_finished_but_unevaluated_are_evaluated_on_an_empty_cache_not_trained_again(
    local_results, tmp_path, monkeypatch
):
    """Learners finished under ``--results`` whose evaluation did not run (a session ended between the two, and
    the next one got a new machine with an empty cache) are placed in the chain's run directories: the plan and
    the chain count them as done, only their evaluations run, and the results equal the reference."""
    from p3bench.sweep import plan_sweep

    results = tmp_path / "results"
    shutil.copytree(local_results, results)
    for evaluation in results.glob("*/evaluation.json"):
        evaluation.unlink()
    shutil.rmtree(results / "cells")
    monkeypatch.setenv("P3BENCH_HOME", str(tmp_path / "empty"))
    config = tiny_config(results)
    for plan in plan_sweep(config):
        assert not plan.done
        assert all(plan.cached[f"{algorithm} learner"] for algorithm in ("p3", "td3bc", "bc"))
        assert not any(plan.cached[f"{algorithm} evaluation"] for algorithm in ("p3", "td3bc", "bc"))
    stream = StampedStream()
    outcome = run_sweep(config, stream)
    assert [result.finished for result in outcome.results] == [True, True], stream.getvalue()
    for result in outcome.results:
        skipped = {stage: cached for stage, _, cached in result.stages}
        assert all(skipped[f"{algorithm} learner"] for algorithm in ("p3", "td3bc", "bc"))
        assert not any(skipped[f"{algorithm} evaluation"] for algorithm in ("p3", "td3bc", "bc"))
    assert_same_results(results, local_results)


def test_the_plan_prices_baseline_candidates_at_the_held_p3_runs_own_wall_clock(
    local_results, tmp_path, monkeypatch
):
    """With P3's results held, every baseline candidate's budget is that run's learner wall clock (times
    ``p3_multiple``), so the plan prices a grid at exactly that, not at P3's rate measured over other runs."""
    from p3bench.sweep import plan_sweep

    results = tmp_path / "results"
    shutil.copytree(local_results, results)
    monkeypatch.setenv("P3BENCH_HOME", str(tmp_path / "empty"))
    config = tiny_config(results)
    for plan in plan_sweep(config):
        identifiers = plan.spec.run_ids()
        for algorithm in ("td3bc", "bc"):
            shutil.rmtree(results / identifiers[algorithm])
    for plan in plan_sweep(config):
        identifiers = plan.spec.run_ids()
        p3_seconds = read_json(results / identifiers["p3"] / "run.json")["budget"]["learner_wall_seconds"]
        for algorithm, count in (("td3bc", len(TD3BC_SWEEP)), ("bc", 1)):
            estimate = plan.estimates[f"{algorithm} learner"]
            assert estimate.seconds == pytest.approx(count * P3_MULTIPLE * p3_seconds)
            assert f"the held run {identifiers['p3']}" in estimate.source
            assert not plan.cached[f"{algorithm} learner"]


def test_a_resumed_learners_estimate_counts_only_what_its_checkpoint_has_not_spent(
    local_results, tmp_path, monkeypatch
):
    """A learner with a checkpoint in the cache is priced at its estimate less the wall seconds the checkpoint
    has spent (its own, or its members' summed for a grid that lists them), so a resumed sweep's ETA is not the
    whole budget again; one with no checkpoint keeps the whole estimate."""
    from p3bench.runs import run_directory
    from p3bench.sweep import plan_sweep

    results = tmp_path / "results"
    shutil.copytree(local_results, results)
    monkeypatch.setenv("P3BENCH_HOME", str(tmp_path / "cache"))
    config = tiny_config(results)
    for plan in plan_sweep(config):
        for algorithm in ("td3bc", "bc"):
            shutil.rmtree(results / plan.spec.run_ids()[algorithm])
    whole = {plan.spec.cell: dict(plan.estimates) for plan in plan_sweep(config)}
    first = plan_sweep(config)[0]
    identifiers = first.spec.run_ids()
    grid = run_directory(identifiers["td3bc"])
    grid.mkdir(parents=True)
    torch.save({"members": ["member0-checkpoint.pt", "member1-checkpoint.pt"]}, grid / "checkpoint.pt")
    torch.save({"wall_seconds": 0.25}, grid / "member0-checkpoint.pt")
    torch.save({"wall_seconds": 0.5}, grid / "member1-checkpoint.pt")
    single = run_directory(identifiers["bc"])
    single.mkdir(parents=True)
    torch.save({"wall_seconds": 1e9}, single / "checkpoint.pt")
    for plan in plan_sweep(config):
        before, after = whole[plan.spec.cell], plan.estimates
        if plan.spec.cell != first.spec.cell:
            assert after["td3bc learner"] == before["td3bc learner"]
            continue
        assert after["td3bc learner"].seconds == pytest.approx(before["td3bc learner"].seconds - 0.75)
        assert "less 1 s spent before (its checkpoint)" in after["td3bc learner"].source
        assert after["bc learner"].seconds == 0.0  # more spent than estimated: nothing left, never negative


def test_a_chain_killed_with_sigkill_fails_its_cell_within_seconds_and_resumes_to_the_same_results(
    local_results, tmp_path, monkeypatch
):
    monkeypatch.setenv("P3BENCH_HOME", str(tmp_path / "home"))
    config = tiny_config(tmp_path / "results")
    stream, outcome = StampedStream(), {}
    sweep = threading.Thread(target=lambda: outcome.setdefault("first", run_sweep(config, stream)))
    sweep.start()
    killed_at = None
    deadline = time.monotonic() + 120
    while sweep.is_alive() and killed_at is None and time.monotonic() < deadline:
        # after P3's evaluation, while a later learner of the chain runs
        if any(
            line.startswith(("hopper-random-s0 td3bc", "hopper-random-s0 bc")) for line in stream.first_seen
        ):
            victim = next(
                child
                for child in multiprocessing.active_children()
                if child.name.endswith("hopper-random-s0")
            )
            os.kill(victim.pid, signal.SIGKILL)
            killed_at = time.monotonic()
        time.sleep(0.05)
    sweep.join(timeout=300)
    assert killed_at is not None, stream.getvalue()
    # the learner finished before the kill is under --results already (delivered as it finished)
    assert results_done(config.results, "p3-hopper-random-quick-s0-n2000-model-e2"), sorted(
        os.listdir(config.results)
    )
    first = outcome["first"]
    failed = {result.cell: result for result in first.results if not result.finished}
    assert list(failed) == ["hopper-random-s0"] and "SIGKILL" in failed["hopper-random-s0"].error
    noticed = next(
        time for line, time in stream.first_seen.items() if line.startswith("hopper-random-s0 failed")
    )
    assert noticed - killed_at < 5.0  # an error within seconds, not a hang
    assert [result.finished for result in first.results if result.cell == "hopper-random-s1"] == [True]
    lock = tmp_path / "home" / "sweep-logs" / "hopper-random-s0.lock"
    assert lock.exists()  # the killed chain's lock is left behind, its process gone
    # exit status: the CLI says 1 when a cell failed (here, the rerun finishes it: 0)
    second = run_sweep(config, StampedStream())
    assert [(result.cell, result.finished) for result in second.results] == [("hopper-random-s0", True)]
    assert not lock.exists()  # taken over (a dead holder) and released when the chain ended
    assert_same_results(tmp_path / "results", local_results)
    # the cell's log keeps both runs (appended), and of its progress bars only their latest states
    log = (
        tmp_path / "results" / "logs" / "hopper-random-s0.log"
    ).read_bytes()  # bytes: no newline translation
    assert log.count(b"=== ") == 2 and b"\r" not in log


def test_a_sweep_of_a_cell_that_another_sweep_is_running_is_refused_before_any_work(tmp_path, monkeypatch):
    """Two sweeps of one cell at once would write one log and one selection file: the second fails that cell
    with a one-line error naming the holder and the way round, and leaves the holder's lock alone."""
    home = tmp_path / "home"
    monkeypatch.setenv("P3BENCH_HOME", str(home))
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        lock = home / "sweep-logs" / "hopper-random-s0.lock"
        lock.parent.mkdir(parents=True)
        lock.write_text(str(holder.pid))
        outcome = run_sweep(tiny_config(tmp_path / "results", seeds=(0,), workers=1), StampedStream())
        (result,) = outcome.results
        assert not result.finished and result.error.count("\n") == 0
        assert f"pid {holder.pid}" in result.error and "another $P3BENCH_HOME" in result.error
        assert not (home / "sweep-logs" / "hopper-random-s0.log").exists()  # refused before any work
        assert lock.read_text() == str(holder.pid)
    finally:
        holder.kill()
        holder.wait()


# --- the command line --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--datasets", "hoper-random"], "Did you mean 'hopper-random'?"),
        (["--datasets", "hopper-random", "--seeds", "0,-1"], "-1 is not a seed"),
        (["--datasets", "hopper-random", "--seeds", "0,0"], "names an item twice"),
        (["--datasets", "hopper-random", "--algos", "p3,mopp"], "Did you mean 'mopo'?"),
        (["--datasets", "hopper-random", "--executor", "dask"], "Unknown executor 'dask'"),
        (["--datasets", "hopper-random", "--workers", "0"], "not a whole number >= 1"),
        (
            ["--datasets", "hopper-random", "--address", "10.0.0.1:6379"],
            "--address applies to --executor ray",
        ),
        (["--datasets", "hopper-random", "--gpus", "1"], "--gpus applies to --executor ray"),
        (["--datasets", "hopper-random", "--episodes", "2", "--selection-episodes", "2"], "1 <= K < E"),
        (["--datasets", "hopper-random", "--algos", "td3bc,p3"], "runs a baseline before P3"),
        (["--datasets", "hopper-random", "--algos", "bc"], "put p3 first in --algos"),
        (["--datasets", "hopper-random", "--p3-multiple", "0"], "not a number above 0"),
    ],
)
def test_bad_sweep_options_are_one_line_errors_before_any_work(arguments, message, capsys, p3bench_home):
    try:
        status = main(["sweep", *arguments, "--plan"])  # --plan: a check that is missing runs nothing
    except SystemExit as stop:  # argparse's own errors (exit status 2)
        status = stop.code
    assert status in (1, 2)
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1
    assert not (p3bench_home / "datasets").exists() and not (p3bench_home / "results").exists()


def test_ray_missing_is_a_one_line_error_naming_the_extra(monkeypatch, capsys, p3bench_home):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    assert main(["sweep", "--datasets", "hopper-random", "--executor", "ray"]) == 1
    error = capsys.readouterr().err
    assert 'pip install "p3bench[ray]"' in error and error.count("\n") == 1


def test_the_plan_shows_cells_cache_and_core_hours_from_stored_records(monkeypatch, capsys, tmp_path):
    monkeypatch.chdir(ROOT)  # the rates come from the committed reports/runs
    command = ["sweep", "--datasets", "hopper-random,walker2d-medium", "--seeds", "0,1", "--plan"]
    assert main([*command, "--results", str(tmp_path / "results")]) == 0
    plan = capsys.readouterr().err
    for cell in ("hopper-random-s0", "hopper-random-s1", "walker2d-medium-s0", "walker2d-medium-s1"):
        assert cell in plan
    total = float(plan.split("estimate: ")[1].split()[0])
    assert total > 1.0  # the paper-preset learners of the stored runs take tens of minutes each
    # the total by kind of stage, and each cell's row splits its core-hours the same way
    kinds = re.search(r"model ([\d.]+), learners ([\d.]+), evaluations ([\d.]+)", plan)
    assert kinds is not None and abs(sum(map(float, kinds.groups())) - total) < 0.05, plan
    row = next(line.split() for line in plan.splitlines() if line.startswith("hopper-random-s0"))
    numbers = [float(value) for value in row if re.fullmatch(r"\d+\.\d\d", value)]
    assert len(numbers) == 4 and abs(sum(numbers[1:]) - numbers[0]) < 0.02, row
    assert "p3 learner: measured on this dataset (" in plan  # hopper-random's stored runs
    # the sweep trains to early stopping: its model cost comes from the stored early-stopped models
    # (reports/issue15/runs: hopper-random's, halfcheetah-medium-replay's, ...), not from the epoch-capped ones
    stored = re.search(r"model: scaled by size from (\d+) early-stopped model\(s\)", plan)
    assert stored is not None and int(stored.group(1)) >= 1, plan
    assert "measured on other datasets" in plan  # walker2d-medium has no stored P3 run
    assert "stored run(s) record another CPU's GEMM speed" in plan  # how seconds from other CPUs carry over
    # each baseline candidate gets P3's wall clock: a grid of 3 costs (at most) 3 P3 learners
    assert "td3bc learner: at most 3 candidate(s) x 1 x P3's learner" in plan
    assert "bc learner: at most 1 candidate(s) x 1 x P3's learner" in plan and "data: no measurement" in plan
    assert not (tmp_path / "results" / "logs").exists()  # a plan runs nothing


def test_a_progress_log_keeps_lines_and_the_latest_state_of_redrawn_ones(monkeypatch):
    clock = iter([0.0, 10.0, 100.0, 100.0, 100.0, 100.0])
    monkeypatch.setattr("p3bench.common.progress_log.time.monotonic", lambda: next(clock, 200.0))
    file = io.StringIO()
    log = ProgressLog(file, interval=60.0)
    log.write("start\n")
    log.write("\rbar 1")  # 10 s after the start: not yet a snapshot
    log.write("\rbar 2\r")  # 100 s: a snapshot of the latest state
    log.write("bar 3")
    log.write("\n" + "half")
    log.write(" line\n\runfinished")
    log.close()
    assert file.getvalue() == "start\nbar 2\nbar 3\nhalf line\nunfinished\n"


def test_the_live_table_logs_every_change_of_state_and_floors_an_eta_with_unmeasured_stages():
    """In a log (not a terminal) the table writes a new block whenever a cell's state changes, also between two
    stages of one learner ("p3 learner" -> "p3 evaluation"), and while the states stay only once per heartbeat
    (10 minutes by default); a cell with an
    unmeasured stage gets a floor ("> N min") from its measured stages, a fully measured one a plain ETA."""
    from types import SimpleNamespace

    from p3bench.sweep import CellPlan, Estimate, LiveTable

    def plan(cell: str, bc_evaluation: float | None) -> CellPlan:
        estimates = {
            "p3 learner": Estimate(1200.0, "measured"),
            "bc evaluation": Estimate(bc_evaluation, "none"),
        }
        spec = SimpleNamespace(cell=cell, algorithms=("p3", "bc"), skip=(), run_ids=lambda: {"p3": "p3-run"})
        return CellPlan(spec, {"p3 learner": False, "bc evaluation": False}, estimates)

    stream = io.StringIO()
    table = LiveTable(
        [plan("hopper-random-s0", None), plan("walker2d-random-s0", 600.0)], stream, refresh=0.0
    )
    assert "> 20 min" in table.text() and "30 min" in table.text()
    table.update("hopper-random-s0", "p3 learner")
    table.draw()
    table.draw()
    assert stream.getvalue().count("p3 learner") == 1  # the same states: no second block
    table.update("hopper-random-s0", "p3 evaluation")
    table.draw()
    assert stream.getvalue().count("p3 evaluation") == 1 and stream.getvalue().count("p3 learner") == 1
    # a stage of hours still shows its elapsed time: one block per heartbeat while nothing changes
    table.last_logged -= table.heartbeat
    table.draw()
    table.draw()
    assert stream.getvalue().count("p3 evaluation") == 2


def test_the_plan_counts_committed_trainings(monkeypatch, tmp_path):
    """With ``$P3BENCH_MODEL_SOURCES``, a committed finished model is as good as cached (it is copied, not
    trained) and a committed checkpoint makes the from-scratch estimate an upper bound, naming its epoch."""
    from types import SimpleNamespace

    import torch

    from p3bench.sweep import Estimate, _committed_model

    sources, cache = tmp_path / "committed", tmp_path / "cache"
    model_input = SimpleNamespace(directory=cache / "hopper-random-0123456789abcdef")
    estimate = Estimate(3600.0, "scaled by size from 2 early-stopped model(s)")
    monkeypatch.setenv("P3BENCH_MODEL_SOURCES", str(sources))
    sources.mkdir()
    assert _committed_model(model_input, estimate) == (False, estimate)  # nothing committed
    committed = sources / model_input.directory.name
    committed.mkdir()
    state = {
        "epoch": 63,
        "elapsed": 1.0,
        "epochs_since_update": 0,
        "best": [0.1],
        "history": [],
        "config": {},
    }
    torch.save(state, committed / "checkpoint.pt")
    cached, bound = _committed_model(model_input, estimate)
    assert not cached and bound.seconds == 3600.0
    assert "an upper bound: it continues the committed training at epoch 63" in bound.source
    (committed / "metadata.json").write_text("{}")
    assert _committed_model(model_input, estimate) == (True, estimate)
    model_input.directory.mkdir(parents=True)  # the cache holds its own training: the committed one is unused
    (model_input.directory / "checkpoint.pt").write_bytes(b"")
    assert _committed_model(model_input, estimate) == (False, estimate)


def test_model_cost_comes_from_early_stopped_models_and_capped_ones_are_a_floor():
    from p3bench.sweep import Rates

    def record(directory: str, seconds: float, stopped_by: str) -> tuple[dict, None]:
        model = {"directory": directory, "wall_time_s": seconds, "stopped_by": stopped_by}
        return {"preset": "paper", "dataset": {"size": 1000}, "model": model}, None

    rates = Rates([])
    rates.records = [record("a", 100.0, "max_epochs"), record("b", 300.0, "max_epochs")]
    floor = rates.model("paper", 2000)
    assert floor.seconds == pytest.approx(400.0) and "capped model(s): a floor" in floor.source
    rates.records.append(record("c", 900.0, "early_stopping"))
    converged = rates.model("paper", 2000)
    assert converged.seconds == pytest.approx(1800.0) and "1 early-stopped model(s)" in converged.source
    # a capped sweep is measured by every model
    assert rates.model("paper", 2000, to_convergence=False).seconds == pytest.approx(
        2 * (100 + 300 + 900) / 3
    )
    assert rates.model("quick", 2000).source == "no measurement"
    # a bfloat16 training is priced by bfloat16 models once any is stored, and says so while none is
    guessed = rates.model("paper", 2000, precision="bfloat16")
    assert guessed.seconds == converged.seconds and guessed.source.endswith(
        "trained in float32, not bfloat16"
    )
    fast = record("d", 300.0, "early_stopping")
    fast[0]["model"]["config"] = {"training_precision": "bfloat16"}
    rates.records.append(fast)
    measured = rates.model("paper", 2000, precision="bfloat16")
    assert measured.seconds == pytest.approx(600.0) and "not bfloat16" not in measured.source
    assert rates.model("paper", 2000).seconds == pytest.approx(1800.0)  # float32 ignores the bfloat16 model


def test_an_evaluations_cost_is_the_sum_of_its_parts_not_the_last_invocations_total():
    """An evaluation that a later ``eval`` extended stores that invocation's time as ``total`` (one estimator
    added, the rest reused), so the plan prices an evaluation by its parts, each kept at the seconds of the
    evaluation that computed it; an old record without parts keeps its total."""
    from p3bench.sweep import Rates

    def record(wall: dict) -> tuple[dict, dict]:
        run = {"algorithm": "mopo", "preset": "paper", "dataset": {"name": "hopper-random", "size": 1000}}
        return run, {"wall_seconds": wall}

    rates = Rates([], gemm_gflops=50.0, cpu="This CPU")
    extended = {
        "real_environment": 150.0,
        "fqe": 130.0,
        "offline:lstdq-quick": 70.0,
        "curves": 10.0,
        "total": 60.0,
    }
    rates.records = [record(extended)]
    assert rates.evaluation("mopo", "paper", "hopper-random", 1000).seconds == pytest.approx(360.0)
    rates.records = [record({"total": 40.0})]
    assert rates.evaluation("mopo", "paper", "hopper-random", 1000).seconds == pytest.approx(40.0)
    # one invocation that computed every part: its total
    rates.records = [record({"real_environment": 3.0, "fqe": 39.0, "total": 43.0})]
    assert rates.evaluation("mopo", "paper", "hopper-random", 1000).seconds == pytest.approx(43.0)


def test_measured_seconds_are_rescaled_by_the_recorded_machine_speed():
    """Seconds measured on another CPU carry over as a ratio of GEMM speeds (the machines vary here): a run
    from a machine twice as fast as this one costs twice its seconds here; a record of this CPU model (whose
    GEMM speed differs only by the load of the moment) or with no machine speed is taken as it is, and the plan
    says how many were rescaled."""
    from p3bench.sweep import Rates

    def record(
        seconds: float, gemm: float | None, model_gemm: float | None = None, cpu: str = "Other CPU"
    ) -> tuple[dict, None]:
        machine = {"gemm_gflops_1_thread": gemm, "cpu": cpu} if gemm else {}
        model = {"directory": f"m{seconds}", "wall_time_s": seconds, "stopped_by": "early_stopping"}
        if model_gemm:
            model["machine"] = {"gemm_gflops_1_thread": model_gemm}
        run = {"algorithm": "p3", "preset": "paper", "dataset": {"name": "hopper-random", "size": 1000}}
        return {**run, "machine": machine, "model": model, "budget": {"learner_wall_seconds": seconds}}, None

    rates = Rates([], gemm_gflops=50.0, cpu="This CPU")
    rates.records = [record(100.0, 100.0)]
    learner = rates.learner("p3", "paper", "hopper-random", 1000)
    assert learner.seconds == pytest.approx(200.0)
    assert (
        rates.speed_note().startswith("machine: 1 of 1 stored run(s) record another CPU's")
        and "x2.00 of it" in rates.speed_note()
    )
    rates.records.append(record(300.0, None))  # an old record: no machine speed, taken as measured here
    assert rates.learner("p3", "paper", "hopper-random", 1000).seconds == pytest.approx((200.0 + 300.0) / 2)
    assert "1 of 2 stored run(s)" in rates.speed_note() and "1 state no speed" in rates.speed_note()
    # this CPU model, measured while the machine was busier (GEMM 25 against 50 now): seconds as they are
    rates.records = [record(400.0, 25.0, cpu="This CPU")]
    assert rates.learner("p3", "paper", "hopper-random", 1000).seconds == pytest.approx(400.0)
    assert "1 ran on this CPU model (This CPU) and are taken as measured" in rates.speed_note()
    # a model states the machine that trained it, which may not be its run's: the model's own speed wins
    rates.records = [record(100.0, 100.0, model_gemm=25.0)]
    assert rates.model("paper", 2000).seconds == pytest.approx(100.0 * 2 * 0.5)
    rates.records = [record(300.0, None)]
    assert rates.model("paper", 1000).seconds == pytest.approx(300.0)


def test_run_records_state_the_machine_speed_measured_for_each_record(tmp_path, monkeypatch):
    from p3bench.common import provenance
    from p3bench.runs import start_record

    record = start_record(tmp_path, {"algorithm": "p3"})
    machine = read_json(tmp_path / "run.json")["machine"]
    assert machine == record["machine"] and machine["cpu"] and machine["processor"]
    assert machine["gemm_gflops_1_thread"] > 0.1
    # each record measures its own speed: a process that starts several runs (a sweep's chain) must not give
    # them all the reading of its first one, which the table's "GEMM xR of P3's" would then misstate
    provenance.gemm_gflops()  # the plan's once-per-process reading is cached, the records' are not
    monkeypatch.setattr(provenance, "measure_gemm_gflops", lambda: 12.345)
    (tmp_path / "second").mkdir()
    second = start_record(tmp_path / "second", {"algorithm": "mopo"})
    assert second["machine"]["gemm_gflops_1_thread"] == 12.35


# --- Ray ---------------------------------------------------------------------------------------------------
# Ray addresses its nodes by the machine's interface address, whatever --node-ip-address says. Our machines may
# send test traffic to loopback only, so every Ray test runs in a network namespace of its own that holds
# nothing but loopback (``unshare -n``, as root): there Ray's only address is 127.0.0.1.


def _loopback_namespace_available() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"], capture_output=True)
    return probe.returncode == 0


requires_loopback_namespace = pytest.mark.skipif(
    not _loopback_namespace_available(),
    reason="needs `unshare -n` (root): the Ray tests run in a loopback-only network namespace",
)

_RAY_DRIVER = """
import json, sys
from pathlib import Path
import ray
from p3bench.sweep import run_sweep
from tests.test_sweep import StampedStream, tiny_config
address = sys.argv[2] if len(sys.argv) > 2 else None
if address is None:
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
outcome = run_sweep(tiny_config(Path(sys.argv[1]), executor="ray", address=address), StampedStream())
nodes = sorted({node["NodeManagerAddress"] for node in ray.nodes()}) if ray.is_initialized() else []
print(json.dumps({"finished": [result.finished for result in outcome.results], "nodes": nodes}))
"""


def _in_loopback_namespace(script: str, env: dict[str, str], timeout: float = 600) -> dict:
    """Run ``script`` (bash) in a fresh network namespace whose only interface is loopback; return the JSON
    line the Ray driver printed last."""
    result = subprocess.run(
        ["unshare", "-n", "bash", "-c", f"ip link set lo up && {script}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def _ray_env(home: Path) -> dict[str, str]:
    return {
        **os.environ,
        "P3BENCH_HOME": str(home),
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_MODE": "disabled",  # a throwaway cluster in a loopback-only namespace: no token to share
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": str(ROOT),
    }


@requires_ray
@requires_loopback_namespace
def test_ray_tasks_in_a_cluster_started_by_the_test_give_the_local_results(local_results, tmp_path):
    driver = tmp_path / "driver.py"
    driver.write_text(_RAY_DRIVER)
    # ray.init(num_cpus=2) in the driver: a local cluster, its workers with their own cache (ray-home)
    outcome = _in_loopback_namespace(
        f"exec {sys.executable} {driver} {tmp_path / 'results'}", _ray_env(tmp_path / "ray-home")
    )
    assert outcome["finished"] == [True, True] and outcome["nodes"] == ["127.0.0.1"]
    assert (tmp_path / "ray-home" / "datasets").exists()  # the chains ran on the cluster's cache
    assert_same_results(tmp_path / "results", local_results)


@requires_ray
@requires_loopback_namespace
def test_ray_start_head_and_worker_nodes_give_the_local_results(local_results, tmp_path):
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or "ray"
    temp = Path(tempfile.mkdtemp(prefix="p3ray", dir="/tmp"))  # Ray's socket paths must stay short
    homes = [tmp_path / "head-home", tmp_path / "worker-home"]
    driver = tmp_path / "driver.py"
    driver.write_text(_RAY_DRIVER)
    port = 6391
    common = "--num-cpus 1 --disable-usage-stats"
    script = " && ".join(
        [
            f"P3BENCH_HOME={homes[0]} {ray_cli} start --head --port {port} --include-dashboard false "
            f"--temp-dir {temp} {common} > /dev/null",
            f"P3BENCH_HOME={homes[1]} {ray_cli} start --address 127.0.0.1:{port} {common} > /dev/null",
            f"({sys.executable} {driver} {tmp_path / 'results'} 127.0.0.1:{port}; status=$?; "
            f"{ray_cli} stop --force > /dev/null 2>&1; exit $status)",
        ]
    )
    try:
        outcome = _in_loopback_namespace(script, _ray_env(tmp_path / "driver-home"))
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    assert outcome["finished"] == [True, True]
    # one chain on each node, each with its own cache: no shared file system; the driver built nothing
    assert [len(list((home / "sweep-logs").glob("*.log"))) for home in homes] == [1, 1]
    assert not (tmp_path / "driver-home" / "datasets").exists()
    assert_same_results(tmp_path / "results", local_results)
    assert json.loads((tmp_path / "results" / "cells" / "hopper-random-s1-quick.json").read_text())["rows"]


def test_the_plan_prices_the_ensembles_only_the_estimators_use_and_each_training_once(tmp_path, monkeypatch):
    """A model-based estimator rolls out in an ensemble of seed ``seed + model_seed_offset``, which its
    evaluation would train first (hours): the plan makes it a stage priced as a model, counts it once when
    another cell's model stage trains it anyway (seed 0's offset-1 ensemble is seed 1's model), and adds none
    for the learner's own ensemble; a cell with no model-based learner trains its offset-0 ensemble too."""
    from p3bench.sweep import Rates, estimator_ensemble_stage, plan_sweep

    monkeypatch.delenv("P3BENCH_MODEL_SOURCES", raising=False)
    rates = Rates([], gemm_gflops=50.0, cpu="This CPU")
    model = {"directory": "m", "wall_time_s": 100.0, "stopped_by": "max_epochs"}
    rates.records = [({"preset": "quick", "dataset": {"size": 1000}, "model": model}, None)]
    tiny = "model_preset=quick,model_max_epochs=2,gamma=1,horizon=10"
    estimators = (f"model:{tiny}", f"model-heldout:{tiny}", f"model:{tiny},member_per=episode", "lstdq-quick")
    config = tiny_config(tmp_path / "results", estimators=estimators, algorithms=("p3", "bc"))
    first, second = plan_sweep(config, rates)

    def stage(seed: int) -> str:
        return estimator_ensemble_stage("quick", {"max_epochs": 2}, seed)

    assert stage(1) == "estimators' ensemble (quick, max_epochs=2, seed 1)"
    assert [name for name in first.cached if "ensemble" in name] == [stage(1)]
    assert [name for name in second.cached if "ensemble" in name] == [stage(2)]
    counted = first.estimates[stage(1)]
    assert counted.seconds == 0.0 and counted.source == "counted once, in hopper-random-s1's model stage"
    own = second.estimates[stage(2)]
    assert own.seconds == pytest.approx(200.0) and "trained model(s)" in own.source  # 2,000 transitions
    assert second.stage_seconds()["model"] == pytest.approx(400.0)  # its own model and seed 2's
    assert not first.cached[stage(1)]
    # a model-free cell trains no model, so its offset-0 ensemble is an extra, priced as one
    model_free = tiny_config(tmp_path / "results", estimators=(f"model-heldout:{tiny}",), algorithms=("bc",))
    for plan in plan_sweep(model_free, rates):
        assert plan.estimates[stage(plan.spec.seed)].seconds == pytest.approx(200.0)
    # two ensembles of one seed (two presets) are two rows, each priced
    both = tiny_config(
        tmp_path / "results", estimators=(f"model:{tiny}", "model:model_preset=paper"), algorithms=("bc",)
    )
    rows = [name for name in plan_sweep(both, rates)[0].cached if "ensemble" in name]
    assert rows == [stage(1), estimator_ensemble_stage("paper", {}, 1)]


def test_an_estimator_of_the_chains_own_ensemble_is_an_extra_only_when_the_model_stage_does_not_train_it():
    """``model-heldout`` at the chain's preset rolls out in the chain's own model: no stage of its own while a
    model-based learner still runs (the model stage trains it), one when every such learner is held."""
    from p3bench.sweep import ChainSpec, _extra_ensembles

    spec = ChainSpec(
        "hopper-random", 3, ("p3", "bc"), estimators=("model-heldout:model_preset=quick", "model")
    )
    assert _extra_ensembles(spec, trains_own=True) == [("paper", {}, 4)]
    assert _extra_ensembles(spec, trains_own=False) == [("quick", {}, 3), ("paper", {}, 4)]


def test_a_chain_trains_the_estimators_ensemble_as_a_stage_before_the_evaluation_uses_it():
    """The ensemble a model-based estimator needs (here seed 1's, for a seed-0 cell of a model-free learner) is a
    stage of the chain, timed and named in the live table, and the evaluation then rolls out in it."""
    from p3bench.runs import run_directory
    from p3bench.sweep import ChainSpec, estimator_ensemble_stage, run_chain

    estimator = "model:model_preset=quick,model_max_epochs=1,gamma=1,horizon=5,rollouts=2"
    spec = ChainSpec(
        "hopper-random",
        0,
        ("bc",),
        size=600,
        episodes=2,
        selection_episodes=1,
        baseline_budget="preset",
        estimators=(estimator,),
        overrides={"bc": {**BASELINE_TINY, "updates": 5}},
        curve_episodes=0,
    )
    reported: list[str] = []
    result = run_chain(spec, report=reported.append)
    assert result.finished, result.error
    stage = estimator_ensemble_stage("quick", {"max_epochs": 1}, 1)
    assert [name for name, _, _ in result.stages] == ["data", "model", stage, "bc learner", "bc evaluation"]
    assert stage in reported and not dict((name, skipped) for name, _, skipped in result.stages)[stage]
    data = data_stage(DataInput("hopper-random", "quick", 600))
    trained = ModelInput(data, "quick", 1, overrides={"max_epochs": 1}).directory
    assert model_done(ModelInput(data, "quick", 1, overrides={"max_epochs": 1}))
    evaluation = read_json(run_directory(spec.run_ids()["bc"]) / "evaluation.json")
    assert Path(evaluation["offline"][estimator]["model_directory"]).name == trained.name
    # one more estimator redoes the evaluation, which keeps the stored model estimate: no ensemble is trained
    shutil.rmtree(trained)
    again = run_chain(dataclasses.replace(spec, estimators=(estimator, "lstdq-quick")))
    assert again.finished, again.error
    assert [name for name, _, _ in again.stages] == ["data", "model", "bc learner", "bc evaluation"]
    assert not trained.exists()
    extended = read_json(run_directory(spec.run_ids()["bc"]) / "evaluation.json")
    assert extended["offline"][estimator]["values"] == evaluation["offline"][estimator]["values"]
    assert "lstdq-quick" in extended["offline"]


def test_a_resumed_model_training_is_priced_at_what_is_left_and_never_below_early_stoppings_floor(tmp_path):
    """A training that resumes from a checkpoint costs the estimate less what the checkpoint spent; one already
    past the estimate still needs ``patience - epochs_since_update`` epochs at its mean epoch time."""
    from p3bench.sweep import Estimate, _training_less_spent

    checkpoint = tmp_path / "checkpoint.pt"
    state = {"epoch": 10, "elapsed": 1000.0, "epochs_since_update": 2, "best": [0.1], "history": []}
    torch.save({**state, "config": {"patience": 5, "elites": 1}}, checkpoint)
    left = _training_less_spent(Estimate(3600.0, "scaled"), checkpoint)
    assert (
        left.seconds == pytest.approx(2600.0)
        and "less 1000 s spent by its checkpoint (epoch 10)" in left.source
    )
    floor = _training_less_spent(Estimate(500.0, "scaled"), checkpoint)
    assert floor.seconds == pytest.approx(300.0)  # 3 more epochs of 100 s at the least
    assert "past the estimate: at least the 3 epoch(s) early stopping needs" in floor.source
    assert _training_less_spent(Estimate(None, "none"), checkpoint).seconds is None
    torch.save({**state, "config": {"patience": 5, "elites": 1, "max_epochs": 12}}, checkpoint)
    capped = _training_less_spent(Estimate(3600.0, "scaled"), checkpoint)
    assert (
        capped.seconds == pytest.approx(200.0)
        and "at most the 2 epoch(s) its cap of 12 leaves" in capped.source
    )
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    assert _training_less_spent(Estimate(3600.0, "scaled"), tmp_path / "broken.pt").seconds == 3600.0

"""``p3bench run``: the whole chain on tiny settings writes a complete, resumable run record."""

import os
import subprocess
import sys

import pytest
import torch

from p3bench.baselines.config import BCConfig
from p3bench.cli import main
from p3bench.common.files import read_json
from p3bench.experiment import run_learner
from p3bench.p3.config import ABLATIONS, variant_suffix
from p3bench.p3.pool import load_pool

TINY = {
    "perturbations": 2,
    "horizon": 5,
    "reference_count": 2,
    "guided_updates": 2,
    "extension_updates": 1,
    "behavior_cloning_steps": 10,
    "hidden_sizes": (8, 8),
}


def test_run_writes_record_pool_and_refuses_to_overwrite(p3bench_home, capsys):
    outcome = run_learner(
        "p3",
        "hopper-random",
        "quick",
        seed=0,
        overrides=TINY,
        model_overrides={"max_epochs": 2},
        dataset_size=600,
    )
    record = read_json(outcome.directory / "run.json")
    assert record["status"] == "complete" and record["algorithm"] == "p3" and record["seed"] == 0
    assert record["dataset"]["content_hash"] and record["dataset"]["size"] == 600
    assert record["config"]["reference_count"] == 2 and record["package_versions"]["torch"]
    assert record["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert record["model"]["stopped_by"] == "max_epochs"
    assert record["budget"]["model_steps"] > 0 and record["pool_size"] == 4
    assert record["budget"]["model_tflop"] > 0
    budget = record["budget"]  # a process's CPU seconds: at most its threads x its wall seconds
    assert (
        0 < budget["learner_cpu_seconds"] <= budget["learner_wall_seconds"] * record["torch_threads"] + 0.05
    )
    assert abs(sum(record["stage_shares"].values()) - 1.0) < 1e-9
    reach = record[
        "reach_by_vector"
    ]  # how often each of the 2 policies met its reference vector's constraint
    assert reach["updates"] == TINY["guided_updates"] and len(reach["within_threshold_share"]) == 2
    assert all(abs(sum(shares.values()) - 1.0) < 1e-9 for shares in reach["stage_shares"])
    parameters, shape, _, _, entries = load_pool(outcome.directory)
    assert parameters.shape == (4, shape.parameter_count) and len(entries) == 4
    # a second run with the same id needs --resume (here: the run is complete, so resuming only re-saves it)
    assert (
        main(
            [
                "run",
                "--dataset",
                "hopper-random",
                "--preset",
                "quick",
                "--size",
                "600",
                "--model-max-epochs",
                "2",
            ]
        )
        == 1
    )
    assert "p3bench eval" in capsys.readouterr().err
    again = run_learner(
        "p3",
        "hopper-random",
        "quick",
        seed=0,
        resume=True,
        overrides=TINY,
        model_overrides={"max_epochs": 2},
        dataset_size=600,
    )
    torch.testing.assert_close(load_pool(again.directory)[0], parameters)
    # p3bench eval: real-environment scores, the three selections, FQE agreement, written beside the run
    arguments = [
        "eval",
        outcome.directory.name,
        "--episodes",
        "2",
        "--selection-episodes",
        "1",
        "--fqe-preset",
        "quick",
    ]
    assert main([*arguments, "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    for expected in ("online", "held_out", "fqe", "Spearman rho", "hypervolume", "evaluation.json"):
        assert expected in printed
    evaluation = read_json(outcome.directory / "evaluation.json")
    assert len(evaluation["policies"]) == 4 and evaluation["real_environment"]["real_steps"] > 0
    assert evaluation["selections"]["fqe"]["selection_real_steps"] == 0
    # the learning curves: the population kept at each snapshot fraction, scored on the default 5 episodes
    snapshots = read_json(outcome.directory / "snapshots" / "pool.json")["entries"]
    assert sorted({entry["fraction"] for entry in snapshots}) == list(
        again.record["config"]["snapshot_fractions"]
    )
    curves = read_json(outcome.directory / "curves.json")
    assert len(curves["snapshots"]) == len(snapshots) and curves["episodes"] == 5
    assert curves["unit"].startswith("policy updates") and evaluation["curves"]["snapshots"] == len(snapshots)
    # --match-p3 X: a baseline candidate gets X times this P3 run's learner wall clock, recorded as such
    quick = ["--dataset", "hopper-random", "--preset", "quick", "--size", "600", "--model-max-epochs", "2"]
    command = ["run", "--algo", "bc", *quick, "--updates", "30", "--match-p3", "3", "--no-eval"]
    assert main(command) == 0
    matched = read_json(outcome.directory.parent / "bc-hopper-random-quick-s0-n600-p3x3" / "run.json")
    p3_seconds = read_json(outcome.directory / "run.json")["budget"]["learner_wall_seconds"]
    assert matched["config"]["budget_scope"] == "candidate" and matched["config"]["budget_p3_multiple"] == 3
    assert matched["config"]["budget_minutes"] == pytest.approx(3 * p3_seconds / 60)
    assert matched["budget"]["matched_to"] == {
        "run": outcome.directory.name,
        "learner_wall_seconds": p3_seconds,
        "multiple": 3.0,
    }
    assert matched["budget"]["budget_minutes_by_policy"] == [pytest.approx(3 * p3_seconds / 60)]
    assert matched["budget"]["published_updates"] == BCConfig().updates
    # whichever limit came first stopped it, and the record says which
    assert (matched["budget"]["total_updates"] == 30) == (matched["budget"]["stopped_by"] == "updates")


def test_the_machine_record_names_the_kernels_torch_dispatches_to_not_only_the_cpu():
    # the same CPU under ATEN_CPU_CAPABILITY=default runs other kernels, so other float bits: the record says so
    code = "from p3bench.common.provenance import machine_record; print(machine_record()['cpu_capability'])"
    environment = {**os.environ, "ATEN_CPU_CAPABILITY": "default"}
    forced = subprocess.run(
        [sys.executable, "-c", code], env=environment, capture_output=True, text=True, check=True
    )
    assert forced.stdout.strip() == "DEFAULT"


def test_unknown_algorithm_is_a_clear_error(capsys):
    assert main(["run", "--algo", "mopo", "--dataset", "hopper-random", "--lambda", "-1"]) == 1
    assert "lambda (--lambda) must be a finite number >= 0" in capsys.readouterr().err
    assert main(["run", "--algo", "p4", "--dataset", "hopper-random"]) == 1
    assert "Unknown algorithm 'p4'. Did you mean 'p3'?" in capsys.readouterr().err


def test_cli_passes_every_run_option_through(monkeypatch):
    import p3bench.experiment

    seen = {}

    def fake_run_learner(*args, **kwargs):
        seen["args"], seen["kwargs"] = args, kwargs
        raise KeyboardInterrupt  # stop before any work; the CLI reports it and exits 130

    monkeypatch.setattr(p3bench.experiment, "run_learner", fake_run_learner)
    command = [
        "run",
        "--algo",
        "scalarized",
        "--dataset",
        "walker2d-random",
        "--preset",
        "quick",
        "--seed",
        "4",
    ]
    assert (
        main([*command, "--size", "900", "--model-max-epochs", "3", "--model-max-minutes", "1.5", "--resume"])
        == 130
    )
    assert seen["args"] == ("scalarized", "walker2d-random", "quick", 4, "cpu", True)
    assert seen["kwargs"] == {
        "model_overrides": {"max_minutes": 1.5, "max_epochs": 3},
        "dataset_size": 900,
        "budget_reference": None,
    }


def tiny_run(**overrides: object):
    """A quick-preset P3 run with :data:`TINY`'s settings (and ``overrides``) on 600 hopper-random transitions."""
    return run_learner(
        "p3",
        "hopper-random",
        "quick",
        seed=0,
        overrides={**TINY, **overrides},
        model_overrides={"max_epochs": 2},
        dataset_size=600,
    )


def test_ablations_and_the_step_rule_reach_the_config_the_record_and_the_run_id(p3bench_home, capsys):
    default = tiny_run()
    # neither resumes nor is refused by the default run: each has its own id, directory and checkpoint
    ablated = tiny_run(**ABLATIONS["no-rank-shaping"], step_rule="ars")
    assert ablated.directory != default.directory
    assert default.record["run_id"] == "p3-hopper-random-quick-s0-n600-model-e2"  # the model is capped
    assert ablated.record["run_id"] == "p3-hopper-random-quick-s0-n600-no-rank-shaping-step-ars-model-e2"
    recorded = read_json(ablated.directory / "run.json")["config"]
    assert recorded["rank_shaping"] is False and recorded["step_rule"] == "ars"
    assert read_json(default.directory / "run.json")["config"]["step_rule"] == "paper"
    assert not torch.equal(load_pool(ablated.directory)[0], load_pool(default.directory)[0])


def test_every_ablation_and_step_rule_names_its_own_run_id():
    suffixes = [variant_suffix(fields) for fields in ABLATIONS.values()]
    assert suffixes == [f"-{name}" for name in ABLATIONS]
    assert variant_suffix({}) == variant_suffix({"step_rule": "paper"}) == ""
    assert variant_suffix({"rank_shaping": True, "pareto_extension": True}) == ""  # defaults name nothing
    assert variant_suffix({"behavior_cloning": False, "step_rule": "ars"}) == "-no-bc-step-ars"
    assert variant_suffix({"guided_candidate_every": 10}) == "-candidates10"
    assert variant_suffix({"guided_updates": 300}) == "-tg300"
    assert variant_suffix({"guided_updates": 150}) == ""  # Table 4's T_g names nothing
    assert variant_suffix({"guided_updates": 300}, preset="quick") == ""  # a smoke run's T_g is its own
    assert variant_suffix({"clip_observations": False}) == "-no-clip"
    assert (
        variant_suffix({"objective_box": "policy-means", "clip_observations": False}) == "-box-means-no-clip"
    )
    assert variant_suffix({"objective_box": "population"}) == ""
    assert variant_suffix({"clip_observations": True}) == ""


def test_a_record_from_before_the_observation_clip_reads_as_unclipped():
    """Runs before session 28 stored no ``clip_observations``: they ran without the clip, and read back so."""
    from p3bench.baselines.config import baseline_config, config_from_dict
    from p3bench.p3.config import P3Config

    record = P3Config().as_dict()
    assert record.pop("clip_observations") is True
    assert P3Config.from_dict(record).clip_observations is False
    assert P3Config.from_dict(P3Config().as_dict()) == P3Config()
    # scalarized runs before session 29 kept the last 2 T_l policies of each weight vector
    assert record.pop("scalarization_pool") == "final"
    assert P3Config.from_dict(record).scalarization_pool == "trajectory"
    # a new baseline run clips by default (its config is built from the preset, not read from a record)
    for algorithm in ("mopo", "morel"):
        assert baseline_config(algorithm, "hopper-random", "paper").clip_observations is True
        assert baseline_config(algorithm, "hopper-random", "quick").clip_observations is True
        assert config_from_dict(algorithm, {}).clip_observations is True
        off = baseline_config(algorithm, "hopper-random", "paper", clip_observations=False)
        assert off.clip_observations is False
    assert not hasattr(config_from_dict("td3bc", {}), "clip_observations")


def test_a_checkpoint_resumes_only_under_the_config_model_and_data_it_started_with(tmp_path):
    """The session-28 case: a MOPO start recorded before the clip existed must not resume as a clipped run;
    more updates or minutes may, and so may a run with no checkpoint."""
    import dataclasses

    from p3bench.baselines.config import baseline_config
    from p3bench.common.files import as_json_values, write_json
    from p3bench.errors import P3BenchError
    from p3bench.pipeline import check_resume

    model = tmp_path / "models" / "hopper-random-0cfbca650bbb1094"
    config = baseline_config("mopo", "hopper-random", "paper", uncertainty_penalty=0.3)
    stored = as_json_values(dataclasses.asdict(config))
    del stored["clip_observations"]  # the record predates the field: it ran unclipped
    run = tmp_path / "mopo-hopper-random-paper-s0-lambda0.3"
    run.mkdir()
    record = {"config": stored, "model": {"directory": str(model)}, "dataset": {"content_hash": "ab" * 32}}
    write_json(run / "run.json", record)
    check_resume(run, config, model, "ab" * 32)  # no checkpoint yet: nothing to mix
    (run / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(P3BenchError, match=r"other settings: clip_observations False then, True now\. Fix"):
        check_resume(run, config, model, "ab" * 32)
    unclipped = dataclasses.replace(config, clip_observations=False)
    check_resume(run, dataclasses.replace(unclipped, updates=10, budget_minutes=90.0), model, "ab" * 32)
    with pytest.raises(P3BenchError, match="rollout_length 5 then, 1 now"):
        check_resume(run, dataclasses.replace(unclipped, rollout_length=1), model, "ab" * 32)
    with pytest.raises(P3BenchError, match="model hopper-random-0cfbca650bbb1094 then, other now"):
        check_resume(run, unclipped, tmp_path / "other", "ab" * 32)
    check_resume(run, unclipped, None, "ab" * 32)  # a model-free learner: the model is not compared
    check_resume(
        run, dataclasses.replace(unclipped, budget_p3_multiple=1.0), model, "ab" * 32
    )  # minutes' source
    check_resume(run, config, model, "ab" * 32, env="halfcheetah")  # the clip changes nothing there
    with pytest.raises(
        P3BenchError, match="rename that directory to the run id --no-clip-observations gives"
    ):
        check_resume(run, config, model, "ab" * 32, env="hopper")
    with pytest.raises(P3BenchError, match="dataset abababababab then, cdcdcdcdcdcd now"):
        check_resume(run, unclipped, model, "cd" * 32)


def test_a_complete_run_of_other_settings_is_not_done_and_is_never_overwritten(tmp_path):
    """A complete run from before the observation clip sits under the id a clipped run has today: it is not
    that run (so no stage or sweep skips to it, and no budget is taken from it), and the learner stage refuses
    to write a new run over it. A field that changes nothing under the config (P3's scalarization pool without
    the scalarization ablation) does not count."""
    import dataclasses

    from p3bench.baselines.config import baseline_config
    from p3bench.common.files import as_json_values, write_json
    from p3bench.errors import P3BenchError
    from p3bench.p3.config import p3_config
    from p3bench.pipeline import check_resume, learner_done

    def complete_run(name: str, stored: dict):
        run = tmp_path / name
        run.mkdir()
        write_json(run / "run.json", {"config": stored, "status": "complete"})
        write_json(run / "pool.json", {"kind": "flat_mlp", "entries": []})
        (run / "pool.pt").write_bytes(b"weights")
        return run

    config = baseline_config("mopo", "hopper-random", "paper")
    stored = as_json_values(dataclasses.asdict(config))
    del stored["clip_observations"]  # the record predates the field: it ran unclipped
    run = complete_run("mopo-hopper-random-paper-s0-grid", stored)
    assert learner_done(run)  # complete, with its pool
    assert not learner_done(run, config, "hopper")
    assert learner_done(run, dataclasses.replace(config, clip_observations=False), "hopper")
    assert learner_done(
        run, dataclasses.replace(config, budget_minutes=99.0, clip_observations=False), "hopper"
    )
    assert learner_done(run, config, "halfcheetah")  # the clip changes nothing there
    with pytest.raises(
        P3BenchError, match="complete results were made under other settings: clip_observations"
    ):
        check_resume(run, config, None, None, "hopper")
    p3 = p3_config("hopper", "paper")
    old_p3 = as_json_values(p3.as_dict())
    del old_p3["scalarization_pool"]  # reads as "trajectory", which only the scalarization ablation uses
    assert learner_done(complete_run("p3-hopper-random-paper-s0", old_p3), p3, "hopper")
    scalarized = p3_config("hopper", "paper", scalarization=True)
    assert not learner_done(tmp_path / "p3-hopper-random-paper-s0", scalarized, "hopper")


def test_a_run_on_a_capped_model_has_its_own_run_id():
    from p3bench.pipeline import learner_id

    plain = learner_id("p3", "halfcheetah-random", "paper", 0, None, {"step_rule": "ars"})
    assert plain == "p3-halfcheetah-random-paper-s0-step-ars"
    capped = learner_id(
        "p3", "halfcheetah-random", "paper", 0, None, {"step_rule": "ars"}, {"max_epochs": 70}
    )
    assert capped == plain + "-model-e70"
    assert learner_id(
        "mopo", "hopper-random", "paper", 1, None, {}, {"max_minutes": 30, "max_epochs": None}
    ) == ("mopo-hopper-random-paper-s1-model-m30")
    # a model-free learner does not use the model: its id does not change
    assert (
        learner_id("td3bc", "hopper-random", "paper", 0, None, {}, {"max_epochs": 70})
        == "td3bc-hopper-random-paper-s0"
    )


@pytest.mark.parametrize("algorithm", ["mopo", "morel", "td3bc", "bc"])
@pytest.mark.parametrize(
    "flag", [["--ablation", "no-bc"], ["--step-rule", "ars"], ["--objective-box", "policy-means"]]
)
def test_p3_flags_are_refused_for_baselines_in_one_line(capsys, algorithm, flag):
    assert main(["run", "--algo", algorithm, "--dataset", "hopper-random", *flag]) == 1
    error = capsys.readouterr().err.strip()
    assert error == (
        f"p3bench: error: {flag[0]} does not apply to --algo {algorithm}. Fix: use it with --algo p3 or scalarized."
    )


def test_cli_passes_the_ablation_and_the_step_rule_as_config_overrides(monkeypatch):
    import p3bench.experiment

    seen = {}

    def fake_run_learner(*args, **kwargs):
        seen["kwargs"] = kwargs
        raise KeyboardInterrupt

    monkeypatch.setattr(p3bench.experiment, "run_learner", fake_run_learner)
    command = [
        "run",
        "--dataset",
        "hopper-random",
        "--ablation",
        "no-state-normalization",
        "--step-rule",
        "ars",
    ]
    assert main(command) == 130
    assert seen["kwargs"]["overrides"] == {"state_normalization": False, "step_rule": "ars"}
    assert main(["run", "--algo", "scalarized", "--dataset", "hopper-random", "--ablation", "no-bc"]) == 130
    assert seen["kwargs"]["overrides"] == {"behavior_cloning": False}
    assert main(["run", "--dataset", "hopper-random", "--objective-box", "policy-means"]) == 130
    assert seen["kwargs"]["overrides"] == {"objective_box": "policy-means"}

"""The ``p3bench`` command: parses arguments, then calls one function per subcommand.

Every :class:`~p3bench.errors.P3BenchError` becomes a one-line message on stderr and exit status 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from p3bench import __version__, paths
from p3bench.common.clock import core_share
from p3bench.common.workers import raise_terminated
from p3bench.errors import P3BenchError, Terminated


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line like every other error of p3bench (exit status 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _number_type(kind: type, minimum: float, inclusive: bool, wanted: str) -> Callable[[str], float]:
    """An argparse ``type=``: parse ``kind`` and refuse values below ``minimum`` (one rule for every option)."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {wanted}") from None
        if value < minimum or (value == minimum and not inclusive) or value != value:
            raise argparse.ArgumentTypeError(f"{text} is not {wanted}")
        return value

    return parse


#: A seed: a whole number >= 0, for every --seed of every command.
SEED = _number_type(int, 0, True, "a seed (a whole number >= 0)")
#: A count of things (episodes, workers, transitions, updates): a whole number >= 1.
COUNT = _number_type(int, 1, True, "a whole number >= 1")
#: An amount above zero (minutes). The baselines' settings (--lambda, --pessimism, --updates, --budget-minutes)
#: keep the checks of their config (:func:`p3bench.baselines.config.baseline_config`), also before any work.
AMOUNT = _number_type(float, 0, False, "a number above 0")

#: A pool index.
INDEX = _number_type(int, 0, True, "a pool index (a whole number >= 0)")
WHOLE = _number_type(int, 0, True, "a whole number >= 0")


def _list_type(item: Callable[[str], object], wanted: str) -> Callable[[str], tuple]:
    """An argparse ``type=`` for ``a,b,c``: each item parsed by ``item``, at least one, none twice."""

    def parse(text: str) -> tuple:
        parts = [part.strip() for part in text.split(",")]
        if not all(parts):
            raise argparse.ArgumentTypeError(f"{text!r} is not {wanted} (an empty item)")
        values = tuple(item(part) for part in parts)
        if len(set(values)) != len(values):
            raise argparse.ArgumentTypeError(f"{text!r} names an item twice")
        return values

    return parse


def _known_name(kind: str, names: Sequence[str]) -> Callable[[str], str]:
    """An argparse ``type=`` that accepts one of ``names`` (with the closest name suggested otherwise)."""

    def parse(text: str) -> str:
        if text not in names:
            from p3bench.tasks import unknown_name_error

            raise argparse.ArgumentTypeError(unknown_name_error(kind, text, list(names)).problem)
        return text

    return parse


def _datasets(text: str) -> tuple:
    from p3bench.sweep import datasets_argument

    try:
        return datasets_argument(text)
    except P3BenchError as error:
        raise argparse.ArgumentTypeError(error.problem) from None


#: Seeds of a sweep: ``0,1``.
SEEDS = _list_type(SEED, "a list of seeds")
#: A number >= 0 (GPUs per task).
SHARE = _number_type(float, 0, True, "a number >= 0")

#: Subcommands announced but not built yet (name: what it will do); each answers with a clear error.
NOT_BUILT: dict[str, str] = {}


def _cpu_note(budget: dict[str, Any]) -> str:
    """`` (CPU 1,150 s, 0.99 of a core)``: the learner's CPU seconds beside its wall seconds, if recorded."""
    share = core_share(budget.get("learner_cpu_seconds"), budget.get("learner_wall_seconds"))
    return "" if share is None else f" (CPU {budget['learner_cpu_seconds']:,.0f} s, {share:.2f} of a core)"


def _print_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(row[i])) for row in [header, *rows]) for i in range(len(header))]
    for row in [header, ["-" * width for width in widths], *rows]:
        print("  ".join(str(cell).ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip())


def command_data_list(arguments: argparse.Namespace) -> None:
    from p3bench.data.registry import list_datasets

    header = ["name", "state", "transitions", "episodes", "behaviour score", "hash", "detail / how"]
    rows = [
        [
            row.name,
            row.state,
            f"{row.transitions:,}" if row.transitions is not None else "",
            f"{row.episodes:,}" if row.episodes is not None else "",
            f"{row.behavior_score:.1f}" if row.behavior_score is not None else "",
            row.content_hash[:12] if row.content_hash else "",
            row.detail,
        ]
        for row in list_datasets()
    ]
    if arguments.markdown:  # the README's table
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        for row in rows:
            print("| " + " | ".join(cell.replace("|", "/") for cell in row) + " |")
        return
    print(f"datasets under {paths.datasets_dir()}")
    _print_table(rows, header)


def command_data_info(arguments: argparse.Namespace) -> None:
    from p3bench.data.registry import dataset_path, load_dataset

    dataset = load_dataset(arguments.name, arguments.size, arguments.seed)
    path = dataset_path(arguments.name, arguments.size, arguments.seed)
    returns = dataset.episode_returns()
    complete = dataset.complete_episode_mask()
    meta = dataset.metadata
    lines = {
        "name": meta.get("name", arguments.name),
        "path": str(path),
        "source": meta.get("source", "?"),
        "env": meta.get("env_id", "?"),
        "transitions": len(dataset),
        "episodes": f"{dataset.num_episodes} ({int(complete.sum())} complete, {int(dataset.terminals.sum())} terminated)",
        "episode return": (
            f"mean {returns[complete].mean():.1f}, std {returns[complete].std():.1f}, "
            f"min {returns[complete].min():.1f}, max {returns[complete].max():.1f} (complete episodes)"
            if complete.any()
            else "no complete episode"
        ),
        "behaviour policy": meta.get("behavior_policy", "?"),
        "behaviour score": f"{meta.get('behavior_normalized_score', float('nan')):.2f} (D4RL normalized)",
        "seed": meta.get("seed", "?"),
        "generator version": meta.get("generator_version", "?"),
        "content hash": dataset.content_hash(),
        "built with": _built_with(meta),
    }
    for key, value in lines.items():
        print(f"{key + ':':<20}{value}")


def _built_with(meta: dict) -> str:
    """The MuJoCo and CPU a dataset was built with: both decide its bits (README, "The 15 datasets")."""
    mujoco = (meta.get("package_versions") or {}).get("mujoco", "?")
    cpu = (meta.get("machine") or {}).get("cpu", "an unrecorded CPU (built before session 23)")
    return f"mujoco {mujoco}, {cpu}"


def command_data_build(arguments: argparse.Namespace) -> None:
    import time

    from p3bench.data.build import build_dataset, is_built, plan_build
    from p3bench.data.names import ALL_NAMES

    names = list(ALL_NAMES) if arguments.name == ["all"] else arguments.name
    plans = [
        plan_build(name, arguments.size, arguments.seed) for name in names
    ]  # every error before any work
    start_all = time.perf_counter()
    for name, plan in zip(names, plans, strict=True):
        if not arguments.force and is_built(plan):  # verified, not only present
            print(f"{name} is already built: {plan.path}")
            continue
        start = time.perf_counter()
        path = build_dataset(
            name, arguments.size, arguments.seed, workers=arguments.workers, force=arguments.force
        )
        print(f"built {name} ({plan.size} transitions) in {time.perf_counter() - start:.1f} s: {path}")
    if len(names) > 1:
        print(
            f"{len(names)} datasets ready in {time.perf_counter() - start_all:.1f} s; see 'p3bench data list'"
        )


def command_data_import(arguments: argparse.Namespace) -> None:
    from p3bench.data.importers import import_d4rl, import_minari

    if bool(arguments.d4rl) == bool(arguments.minari):
        raise P3BenchError(
            "Give exactly one of --d4rl PATH or --minari ID.", "see 'p3bench data import --help'."
        )
    if arguments.d4rl:
        if not arguments.name:
            raise P3BenchError("--d4rl needs --name ENV-TYPE.", "e.g. --name hopper-medium.")
        path = import_d4rl(arguments.d4rl, arguments.name)
    else:
        path = import_minari(arguments.minari, arguments.name)
    print(f"imported to {path} (use it as '{path.stem}')")


def command_data_export(arguments: argparse.Namespace) -> None:
    import time

    from p3bench.data.minari_export import export_minari, minari_root, plan_exports

    exports = plan_exports(
        arguments.minari, arguments.id, arguments.size, arguments.seed, arguments.force
    )  # every error before any work
    start_all = time.perf_counter()
    for export in exports:
        start = time.perf_counter()
        path = export_minari(export)
        print(
            f"exported {export.name} as Minari '{export.dataset_id}' in {time.perf_counter() - start:.1f} s: {path}"
        )
    if len(exports) > 1:
        print(
            f"{len(exports)} datasets exported to {minari_root()} in {time.perf_counter() - start_all:.1f} s"
        )


def command_behavior_train(arguments: argparse.Namespace) -> None:
    from p3bench.data.behavior import BEHAVIOR_PRESETS, DEFAULT_PRESET, train_behavior
    from p3bench.tasks import get_task

    get_task(arguments.env)
    arguments.preset = arguments.preset or DEFAULT_PRESET[arguments.env]
    if arguments.preset not in BEHAVIOR_PRESETS:
        from p3bench.tasks import unknown_name_error

        raise unknown_name_error("behaviour preset", arguments.preset, sorted(BEHAVIOR_PRESETS))
    config = BEHAVIOR_PRESETS[arguments.preset]
    if arguments.steps:
        config = dataclasses.replace(config, total_steps=arguments.steps)
    manifest = train_behavior(arguments.env, config, seed=arguments.seed)
    _print_manifest(manifest)


def _print_manifest(manifest: dict) -> None:
    levels = manifest.get("levels", {})
    chosen = {entry["step"]: level for level, entry in levels.items()}
    rows = [
        [
            str(entry["step"]),
            f"{entry['stochastic_return']:.1f}",
            f"{entry['stochastic_score']:.1f}",
            f"{entry['deterministic_score']:.1f}",
            f"{entry['wall_seconds'] / 60:.1f}",
            chosen.get(entry["step"], ""),
        ]
        for entry in manifest["checkpoints"]
    ]
    _print_table(rows, ["step", "return", "score", "det. score", "minutes", "level"])
    for level, entry in levels.items():
        rescored = (
            f"; {entry['rescored_score']:.1f} over {entry['rescored_episodes']} fresh episodes, "
            f"{entry['choosing_score']:.1f} at the evaluation that made it a candidate"
            if "rescored_score" in entry
            else ""
        )
        print(f"{level}: step {entry['step']} ({entry['rule']}{rescored})")


def command_behavior_info(arguments: argparse.Namespace) -> None:
    from p3bench.data.behavior import load_manifest

    directory, manifest = load_manifest(arguments.env)
    print(f"behaviour policies of {arguments.env}: {directory}")
    _print_manifest(manifest)


def command_behavior_ship(arguments: argparse.Namespace) -> None:
    from pathlib import Path

    from p3bench.common.files import read_json
    from p3bench.data.behavior import MANIFEST, ship_behavior
    from p3bench.tasks import get_task

    get_task(arguments.env)
    source = Path(arguments.source) if arguments.source else paths.behavior_dir() / arguments.env
    if not (source / MANIFEST).is_file():
        raise P3BenchError(
            f"{source} holds no behaviour training ({MANIFEST} is missing).",
            f"train with 'p3bench behavior train {arguments.env}' or pass --source DIR.",
        )
    destination = ship_behavior(arguments.env, source)
    manifest = read_json(destination / MANIFEST)
    for level, entry in manifest["levels"].items():
        print(
            f"{level}: step {entry['step']}, {entry['rescored_score']:.1f} over {entry['rescored_episodes']} "
            f"fresh episodes ({entry['choosing_score']:.1f} at its training evaluation)"
        )
    print(f"re-scoring: {manifest['level_choice']['rescore_seconds']:.1f} s of evaluation")
    print(f"shipped to {destination}")


def command_model_train(arguments: argparse.Namespace) -> None:
    from p3bench.data.registry import load_dataset
    from p3bench.dynamics.config import get_preset
    from p3bench.dynamics.training import load_or_train

    dataset = load_dataset(arguments.dataset, arguments.size, build_if_missing=True)
    config = get_preset(arguments.preset, **_model_caps(arguments))  # the caps used to be dropped here
    if arguments.continue_from:
        from p3bench.dynamics.training import continue_training_from

        directory = continue_training_from(arguments.continue_from, dataset, config, arguments.seed)
        print(f"continuing the training in {arguments.continue_from} as {directory}")
    trained = load_or_train(dataset, config, seed=arguments.seed, device=arguments.device)
    meta = trained.metadata
    print(f"model of {arguments.dataset} ({len(dataset)} transitions): {trained.directory}")
    print(
        f"elite holdout MSE {np.mean(meta['holdout_mse'][: meta['config']['elites']]):.5f}, {meta['epochs']} epochs "
        f"(stopped by {meta['stopped_by']}), {meta['wall_time_s']:.0f} s, "
        f"Spearman(u, error) {meta['uncertainty_error_spearman']:.3f}"
    )


def _model_caps(arguments: argparse.Namespace) -> dict:
    caps = {
        "max_minutes": arguments.model_max_minutes,
        "max_epochs": arguments.model_max_epochs,
        # float32 is the default: naming it must not rename the run (the model's key is the same)
        "training_precision": None if arguments.model_precision == "float32" else arguments.model_precision,
    }
    return {key: value for key, value in caps.items() if value is not None}


def command_model_info(arguments: argparse.Namespace) -> None:
    from p3bench.dynamics.training import list_models

    rows = []
    root = Path(arguments.dir) if arguments.dir else paths.models_dir()
    if arguments.dir and not root.is_dir():
        raise P3BenchError(f"--dir {root} is not a directory.", "pass a folder of model directories.")
    entries = list_models(root)
    for entry in entries:
        meta = entry.metadata
        precision = ((meta or {}).get("config") or {}).get("training_precision") or "float32"
        if entry.state != "trained":
            seed = meta.get("seed") if meta else None
            rows.append(
                [
                    entry.directory.name,
                    _dataset_of(entry.directory),
                    "-" if seed is None else str(seed),
                    precision if meta else "-",
                    entry.state,
                    *_progress_cells(meta),
                ]
            )
            continue
        elites = meta["config"]["elites"]
        rows.append(
            [
                entry.directory.name,
                str(meta.get("dataset_name")),
                str(meta.get("seed", "-")),
                precision,
                entry.state,
                f"{np.mean(meta['holdout_mse'][:elites]):.5f}",
                str(meta["epochs"]),
                str(meta["stopped_by"]),
                f"{meta['wall_time_s']:.0f}",
                f"{meta['uncertainty_error_spearman']:.3f}",
            ]
        )
    print(f"models under {root}")
    _print_table(
        rows,
        [
            "model",
            "dataset",
            "seed",
            "precision",
            "state",
            "elite MSE",
            "epochs",
            "stopped by",
            "seconds",
            "Spearman(u, err)",
        ],
    )
    for entry in entries:
        if entry.state == "trained":
            print(f"\n{entry.directory.name}:")
            print("\n".join(f"  {line}" for line in _model_card_lines(entry.metadata)))


def command_model_card(arguments: argparse.Namespace) -> None:
    from p3bench.common.files import read_json
    from p3bench.data.registry import load_dataset
    from p3bench.dynamics.training import METADATA_FILE, refresh_card

    path = Path(arguments.directory) / METADATA_FILE
    if not path.is_file():
        raise P3BenchError(
            f"{arguments.directory} holds no stored model ({METADATA_FILE}).", "pass a model directory."
        )
    meta = read_json(path)
    dataset = load_dataset(meta["dataset_name"], int(meta["train_size"]) + int(meta["holdout_size"]))
    meta = refresh_card(arguments.directory, dataset)
    print(f"{Path(arguments.directory).name}: card recomputed and stored in {path}")
    print("\n".join(f"  {line}" for line in _model_card_lines(meta)))


def _dataset_of(directory: Path) -> str:
    """The dataset name of a model directory ``<dataset>-<16 hex digits of key>``."""
    return directory.name.rsplit("-", 1)[0]


def _progress_cells(progress: dict) -> list[str]:
    """The ``model info`` cells of an interrupted training: its elites' best MSE so far, its epochs, how its
    holdout MSE still moves (the mean over the last five epochs), its seconds."""
    if not progress:
        return ["", "", "unreadable checkpoint", "", ""]
    trend = ""
    if progress["holdout_mse_5_epochs_before"]:
        change = (progress["last_holdout_mse"] / progress["holdout_mse_5_epochs_before"]) ** 0.2 - 1
        trend = (
            f"still training: {100 * change:+.2f}%/epoch, {progress['epochs_since_update']} without a 1% gain"
        )
    return [
        f"{progress['elite_best_mse']:.5f}",
        str(progress["epochs"]),
        trend or "still training",
        f"{progress['wall_time_s']:.0f}",
        "",
    ]


def _model_card_lines(meta: dict) -> list[str]:
    """The model card of :mod:`p3bench.dynamics.card` as text (models trained before it have none)."""
    card = meta.get("card")
    if card is None:
        return ["no model card (trained before the card was recorded)"]
    observation_dim = int(meta["observation_dim"])
    names = [f"ds{index}" for index in range(observation_dim)] + ["r"]
    per_dimension = ", ".join(
        f"{name} {value:.4f}" for name, value in zip(names, card["holdout_mse_per_dimension"], strict=True)
    )
    open_loop = card["open_loop"]
    errors = ", ".join(
        f"h={horizon} {'n/a' if value is None else f'{value:.4g}'}"
        for horizon, value in zip(open_loop["horizons"], open_loop["normalized_mse"], strict=True)
    )
    return [
        f"holdout MSE per output dimension (standardized; ds = s' - s): {per_dimension}",
        f"Spearman(u, error) {meta['uncertainty_error_spearman']:.3f}",
        f"open-loop MSE / Var(s) along the data ({open_loop['starts']} starts"
        + (
            f" ({open_loop['starts_from_training_rows']} of them outside the holdout)"
            if open_loop.get("starts_from_training_rows")
            else ""
        )
        + f", {open_loop['diverged']} diverged"
        f"{_clip_note(open_loop, meta.get('env'))}): {errors}",
    ]


def _clip_note(open_loop: dict, env: str | None) -> str:
    """How the card's open-loop rollout treated the observation clip that the model envs apply (session 28):
    a card made before then did not clip, which on hopper and walker2d overstates the rollouts' drift."""
    from p3bench.dynamics.termination import clip_function

    if "clipped" in open_loop:
        return ", clipped as the model envs clip" if open_loop["clipped"] else ""
    if env is None or clip_function(env) is None:
        return ""
    return ", unclipped: the card predates the clip that the model envs now apply"


def _baseline_overrides(arguments: argparse.Namespace) -> dict:
    """The baseline config fields set by ``--lambda``, ``--pessimism``, ``--sweep``, ``--grid``, ``--updates``,
    ``--budget-minutes`` and ``--budget-minutes-per-candidate``; each flag is refused where the algorithm has no
    such setting (``--match-p3`` is resolved by :func:`_match_p3`)."""
    from p3bench.baselines import BASELINES
    from p3bench.baselines.config import MOPO_SWEEP, MOREL_SWEEP, TD3BC_SWEEP, candidate_grid

    algorithm = arguments.algo
    flags = {
        "--lambda": (arguments.uncertainty_penalty, ("mopo",), "uncertainty_penalty"),
        "--pessimism": (arguments.pessimism, ("morel",), "pessimism"),
        "--updates": (arguments.updates, BASELINES, "updates"),
        "--budget-minutes": (arguments.budget_minutes, BASELINES, "budget_minutes"),
        "--budget-minutes-per-candidate": (
            arguments.budget_minutes_per_candidate,
            BASELINES,
            "budget_minutes",
        ),
        "--match-p3": (arguments.match_p3, BASELINES, "budget_p3_multiple"),
    }
    budgets = [
        flag
        for flag in ("--budget-minutes", "--budget-minutes-per-candidate", "--match-p3")
        if flags[flag][0] is not None
    ]
    if len(budgets) > 1:
        raise P3BenchError(
            f"{' and '.join(budgets)} each set the wall-clock budget.", "pass only one of them."
        )
    overrides = {}
    for flag, (value, algorithms, field) in flags.items():
        if value is None:
            continue
        if algorithm not in algorithms:
            raise P3BenchError(
                f"{flag} does not apply to --algo {algorithm}.",
                f"use it with --algo {' / '.join(algorithms)}"
                + (" (P3's budget is its preset's ES schedule)" if algorithm in ("p3", "scalarized") else "")
                + ".",
            )
        overrides[field] = value
    if budgets and budgets[0] != "--budget-minutes":
        overrides["budget_scope"] = "candidate"
    if arguments.sweep and arguments.grid:
        raise P3BenchError("--sweep and --grid each choose the candidates.", "pass only one of them.")
    for option, chosen in (("--sweep", arguments.sweep), ("--grid", arguments.grid)):
        if not chosen:
            continue
        sweeps = {
            "mopo": ("--lambda", MOPO_SWEEP),
            "morel": ("--pessimism", MOREL_SWEEP),
            "td3bc": ("--alpha", TD3BC_SWEEP),
        }
        if algorithm not in sweeps:
            raise P3BenchError(
                f"{option} does not apply to --algo {algorithm}"
                + (
                    " (P3's candidates are its pool)."
                    if algorithm in ("p3", "scalarized")
                    else " (one policy)."
                ),
                "use it with --algo mopo, morel or td3bc.",
            )
        flag, values = sweeps[algorithm]
        if option == "--grid":
            values = candidate_grid(algorithm, arguments.dataset)
        if flag in [name for name, (value, _, _) in flags.items() if value is not None]:
            raise P3BenchError(
                f"{option} runs {flag} over {', '.join(f'{v:g}' for v in values)}; it cannot also take {flag}.",
                f"drop {flag} or {option}.",
            )
        overrides["sweep"] = values
    return overrides


def _match_p3(arguments: argparse.Namespace, overrides: dict) -> dict | None:
    """``--match-p3 [X]``: each candidate's budget is X times the learner wall clock of P3's run on the same
    dataset, preset, size, seed and clip setting (read from its run record before any work); returns what it was matched to,
    and sets ``budget_minutes`` in ``overrides``."""
    if arguments.match_p3 is None:
        return None
    from p3bench.pipeline import learner_id, matched_minutes, p3_learner_reference
    from p3bench.runs import run_directory

    # the P3 run of the same model rollouts: a baseline without the observation clip matches P3's -no-clip run
    p3_overrides = {"clip_observations": False} if overrides.get("clip_observations") is False else {}
    p3_run = learner_id(
        "p3",
        arguments.dataset,
        arguments.preset,
        arguments.seed,
        arguments.size,
        p3_overrides,
        _model_caps(arguments),
    )
    reference = p3_learner_reference(run_directory(p3_run))
    overrides["budget_minutes"] = matched_minutes(reference, arguments.match_p3)
    return {**reference, "multiple": float(arguments.match_p3)}


def _p3_overrides(arguments: argparse.Namespace) -> dict:
    """The P3 config fields set by ``--ablation`` (Table 2's switches), ``--step-rule``, ``--objective-box`` and
    ``--guided-updates`` (all refused for the baselines, which have none of them), and ``--no-clip-observations``
    (P3 and the model-based baselines)."""
    from p3bench.p3.config import ABLATIONS

    overrides: dict = {}
    for flag, value in (
        ("--ablation", arguments.ablation),
        ("--step-rule", arguments.step_rule),
        ("--objective-box", arguments.objective_box),
        ("--guided-updates", arguments.guided_updates),
    ):
        if value is not None and arguments.algo not in ("p3", "scalarized"):
            raise P3BenchError(
                f"{flag} does not apply to --algo {arguments.algo}.", "use it with --algo p3 or scalarized."
            )
    if arguments.ablation is not None:
        overrides.update(ABLATIONS[arguments.ablation])
    if arguments.step_rule is not None:
        overrides["step_rule"] = arguments.step_rule
    if arguments.objective_box is not None:
        overrides["objective_box"] = arguments.objective_box
    if arguments.guided_updates is not None:
        overrides["guided_updates"] = arguments.guided_updates
    if not arguments.clip_observations:
        if arguments.algo not in ("p3", "scalarized", "mopo", "morel"):
            raise P3BenchError(
                f"--no-clip-observations does not apply to --algo {arguments.algo} (no model rollouts).",
                "use it with --algo p3, scalarized, mopo or morel.",
            )
        overrides["clip_observations"] = False
    return overrides


def _print_baseline_run(outcome: object, evaluation: dict | None) -> None:
    entries, record = outcome.result.entries, outcome.record
    scored = evaluation["policies"] if evaluation else [{}] * len(entries)
    sweep_key = next((key for key in ("lambda", "pessimism", "alpha") if key in entries[0]), None)
    rows = [
        [
            str(index),
            f"{entry[sweep_key]:g}" if sweep_key else "",
            str(entry["updates"]),
            entry["stopped_by"],
            f"{entry['objectives'][0]:.1f}" if "objectives" in entry else "",
            f"{entry['objectives'][1]:.1f}" if "objectives" in entry else "",
            f"{score['score_mean']:.1f}" if score else "",
            f"{score['fqe_value']:.1f}" if score and score.get("fqe_value") is not None else "",
        ]
        for index, (entry, score) in enumerate(zip(entries, scored, strict=True))
    ]
    _print_table(rows, ["#", sweep_key or "", "updates", "stopped by", "J^r", "J^u", "score", "V_hat"])
    budget = record["budget"]
    print(f"pool of {record['pool_size']} {record['algorithm']} policies in {outcome.directory}")
    print(
        f"budget: {budget['total_updates']:,} {budget['unit']} (limit {budget['updates_per_policy']:,} per policy"
        + (
            f", {budget['budget_minutes']:.3g} min"
            + (" per candidate" if budget.get("budget_scope") == "candidate" else " for the run")
            if budget["budget_minutes"]
            else ""
        )
        + f"; stopped by {budget['stopped_by']}); model steps {budget['model_steps']:,}; real steps 0; "
        f"learner {budget['learner_wall_seconds']:.0f} s{_cpu_note(budget)}, model {budget['model_wall_seconds']:.0f} s"
    )
    if "objectives" not in entries[0]:
        print(
            "no model objectives: no cached dynamics model for this dataset (run a model-based learner first)"
        )
    if evaluation:
        _print_evaluation(evaluation)
    else:
        print(f"not evaluated (--no-eval): run 'p3bench eval {outcome.directory.name}'")


def command_run(arguments: argparse.Namespace) -> None:
    from p3bench.baselines import BASELINES
    from p3bench.experiment import run_learner

    overrides = {**_baseline_overrides(arguments), **_p3_overrides(arguments)}
    budget_reference = _match_p3(arguments, overrides)
    outcome = run_learner(
        arguments.algo,
        arguments.dataset,
        arguments.preset,
        arguments.seed,
        arguments.device,
        arguments.resume,
        model_overrides=_model_caps(arguments),
        dataset_size=arguments.size,
        budget_reference=budget_reference,
        **({"overrides": overrides} if overrides else {}),
    )
    evaluation = None
    if arguments.eval:  # the evaluation and selection stages, as in the sweep
        from p3bench.pipeline import (
            SELECTION_FILE,
            EvaluationInput,
            SelectionInput,
            evaluation_stage,
            selection_stage,
        )

        evaluation = evaluation_stage(
            EvaluationInput(
                outcome.directory,
                arguments.episodes,
                arguments.selection_episodes,
                arguments.fqe_preset or arguments.preset,
                arguments.device,
                arguments.seed,
                arguments.workers,
                estimators=tuple(filter(None, arguments.estimators.split(";"))),
                curve_episodes=arguments.curve_episodes,
            )
        ).payload
        selection_stage(SelectionInput((outcome.directory,), outcome.directory / SELECTION_FILE))
    if arguments.record:
        _record(str(outcome.directory), arguments.record, None, 1000, None, arguments.device)
    if arguments.algo in BASELINES:
        _print_baseline_run(outcome, evaluation)
        return
    scored = evaluation["policies"] if evaluation else [{}] * len(outcome.result.entries)
    rows = [
        [
            str(index),
            str(entry["policy"]),
            entry["phase"],
            str(entry["update"]),
            "(" + ", ".join(f"{value:.2f}" for value in entry["reference"]) + ")",
            f"{entry['objectives'][0]:.1f}",
            f"{entry['objectives'][1]:.1f}",
            f"{entry['constraint']:.4f}",
            f"{score['score_mean']:.1f}" if score else "",
            f"{score['fqe_value']:.1f}" if score and score.get("fqe_value") is not None else "",
        ]
        for index, (entry, score) in enumerate(zip(outcome.result.entries, scored, strict=True))
    ]
    _print_table(rows, ["#", "pi_i", "phase", "update", "reference v", "J^r", "J^u", "Psi", "score", "V_hat"])
    record = outcome.record
    shares = ", ".join(f"{stage} {share:.0%}" for stage, share in record["stage_shares"].items())
    print(f"pool of {record['pool_size']} policies in {outcome.directory}")
    print(
        f"stages: {shares}; model steps {record['budget']['model_steps']:,}; "
        f"P3 {record['budget']['learner_wall_seconds']:.0f} s{_cpu_note(record['budget'])}, "
        f"model {record['budget']['model_wall_seconds']:.0f} s"
    )
    outcome_of_guided = record.get("guided_outcome") or {}
    if outcome_of_guided:
        print(f"after {outcome_of_guided['update'] + 1} guided updates (normalized objectives, KL to v_i):")
        reach = record.get("reach_by_vector") or {}
        reached = reach.get("within_threshold_share") or [None] * len(outcome_of_guided["kl"])
        ascending = [shares["ascending: MGDA"] for shares in reach.get("stage_shares", [])] or reached
        for reference, objectives, kl, met, mgda in zip(
            outcome_of_guided["references"],
            outcome_of_guided["normalized_objectives"],
            outcome_of_guided["kl"],
            reached,
            ascending,
            strict=True,
        ):
            during = (
                ""
                if met is None
                else f"; within |psi| in {met:.0%} of the guided updates, MGDA in {mgda:.0%}"
            )
            print(
                f"  v = ({reference[0]:.2f}, {reference[1]:.2f}): J = ({objectives[0]:.3f}, {objectives[1]:.3f}), "
                f"KL {kl:.4f}{during}"
            )
        print(f"  ordered as the reference vectors: {'yes' if outcome_of_guided['ordered'] else 'no'}")
    if evaluation:
        _print_evaluation(evaluation)
    else:
        print(f"not evaluated (--no-eval): run 'p3bench eval {outcome.directory.name}'")


def _print_evaluation(payload: dict) -> None:
    rows = []
    offline = [key for key in payload["selections"] if key.startswith("offline:")]
    for method in ("online", "held_out", "fqe", *offline):
        selection = payload["selections"][method]
        rows.append(
            [
                method,
                str(selection["policy"]),
                f"{selection['score_mean']:.1f} +- {selection['score_std']:.1f}",
                f"{len(selection['report_episodes'])} episodes",
                f"{selection['selection_real_steps']:,}",
            ]
        )
    _print_table(rows, ["selection", "policy", "score", "reported on", "real steps to select"])
    pool, metrics, volume = payload["pool"], payload["metrics"], payload["hypervolume"]

    def shown(value: float | None) -> str:
        return "n/a" if value is None else f"{value:.3f}"

    print(
        f"pool: best {pool['score_best']:.1f} (oracle), mean {pool['score_mean']:.1f}, worst {pool['score_worst']:.1f}"
    )
    print(
        f"FQE vs real: Spearman rho {shown(metrics['spearman_rho'])}, Kendall tau {shown(metrics['kendall_tau'])}, "
        f"regret@1 {shown(metrics['regret_at_1'])}"
    )
    for spec, entry in (payload.get("offline") or {}).items():
        ranks = entry["agreement"]
        print(
            f"{spec} vs real: Spearman rho {shown(ranks['undiscounted']['spearman_rho'])} (discounted "
            f"{shown(ranks['discounted']['spearman_rho'])}), regret@1 {shown(ranks['undiscounted']['regret_at_1'])}"
            f" (range-normalized), {entry['wall_seconds']:.0f} s"
        )
    print(
        "hypervolume: "
        + ", ".join(
            f"{label} {entry['value']:.4g} above {entry['reference']}"
            for label, entry in volume.items()
            if entry
        )
    )
    print(
        f"real steps {payload['real_environment']['real_steps']:,} in {payload['wall_seconds']['real_environment']:.0f} s; "
        f"FQE {payload['wall_seconds']['fqe']:.0f} s ({payload['fqe']['config']['steps']} steps)"
    )
    curves = payload.get("curves")
    if curves:
        print(
            f"learning curves: {curves['snapshots']} snapshot policies x {curves['episodes']} episodes in "
            f"{curves['file']} ({curves['wall_seconds']:.0f} s)"
        )


def command_eval(arguments: argparse.Namespace) -> None:
    from p3bench.evaluation.run import evaluate_run
    from p3bench.runs import read_record, resolve_run

    directory = resolve_run(arguments.run)
    preset = arguments.fqe_preset or read_record(directory).get("preset", "paper")
    payload = evaluate_run(
        directory,
        arguments.episodes,
        arguments.selection_episodes,
        preset,
        arguments.device,
        arguments.seed,
        arguments.workers,
        estimators=tuple(filter(None, arguments.estimators.split(";"))),
        curve_episodes=arguments.curve_episodes,
        fresh=arguments.fresh,
    )
    _print_evaluation(payload)
    print(f"written to {directory / 'evaluation.json'}")


def command_fqe_tradeoff(arguments: argparse.Namespace) -> None:
    from p3bench.evaluation.fqe_tradeoff import (
        TRADEOFF_FILE,
        measure_fqe_tradeoff,
        parse_milestones,
        parse_sizes,
    )
    from p3bench.evaluation.run import run_dataset
    from p3bench.runs import read_record, resolve_run

    directory = resolve_run(arguments.run)
    sizes, milestones = parse_sizes(arguments.sizes), parse_milestones(arguments.steps)
    dataset = run_dataset(directory, read_record(directory))
    payload = measure_fqe_tradeoff(directory, dataset, sizes, milestones, arguments.device, arguments.seed)
    _print_table(
        [
            [
                "x".join(map(str, row["hidden_sizes"])),
                str(row["steps"]),
                f"{row['wall_seconds']:.0f}",
                f"{row['critic_tflop']:.2f}",
                *(
                    "" if row[key] is None else f"{row[key]:.3f}"
                    for key in ("spearman_rho", "kendall_tau", "regret_at_1")
                ),
            ]
            for row in payload["rows"]
        ],
        ["critic", "steps", "seconds", "TFLOP", "rho", "tau", "regret@1"],
    )
    print(f"{payload['policies']} policies; written to {directory / TRADEOFF_FILE}")


def command_sweep(arguments: argparse.Namespace) -> None:
    from pathlib import Path

    from p3bench.experiment import check_learner
    from p3bench.sweep import ChainSpec, SweepConfig, check_baseline_budget, default_results, run_sweep

    check_baseline_budget(arguments.algos, arguments.baseline_budget)
    for dataset in arguments.datasets:  # every setting of every chain, before any work
        chain = ChainSpec(
            dataset,
            0,
            arguments.algos,
            arguments.preset,
            baseline_budget=arguments.baseline_budget,
            grids=arguments.grid,
            p3_multiple=arguments.p3_multiple,
        )
        for algorithm in arguments.algos:
            check_learner(
                algorithm, dataset, arguments.preset, 0, arguments.device, chain.learner_overrides(algorithm)
            )
        if "@" not in dataset:
            from p3bench.data.build import plan_build

            plan_build(dataset, arguments.size)
    results = Path(arguments.results) if arguments.results else default_results()
    _check_writable_directory(results, "--results")
    config = SweepConfig(
        datasets=arguments.datasets,
        seeds=arguments.seeds,
        results=results,
        algorithms=arguments.algos,
        preset=arguments.preset,
        size=arguments.size,
        executor=arguments.executor,
        address=arguments.address,
        workers=arguments.workers,
        gpus=arguments.gpus,
        device=arguments.device,
        episodes=arguments.episodes,
        selection_episodes=arguments.selection_episodes,
        fqe_preset=arguments.fqe_preset,
        baseline_budget=arguments.baseline_budget,
        estimators=tuple(filter(None, arguments.estimators.split(";"))),
        model_overrides=_model_caps(arguments),
        refresh_seconds=arguments.refresh,
        grids=arguments.grid,
        p3_multiple=arguments.p3_multiple,
        curve_episodes=arguments.curve_episodes,
    )
    outcome = run_sweep(config, plan_only=arguments.plan)
    if outcome.failed:
        raise P3BenchError(
            f"{len(outcome.failed)} of {len(outcome.plans)} cell(s) failed: "
            + "; ".join(f"{result.cell}: {result.error}" for result in outcome.failed),
            "see each cell's log under " + str(results / "logs") + ", then rerun the same command "
            "(finished stages are skipped).",
        )


def _check_writable_directory(directory: object, option: str) -> None:
    """Create ``directory`` and prove it writable, before any work (one line otherwise)."""
    import tempfile
    from pathlib import Path

    try:
        Path(directory).mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".write-check-"):
            pass
    except OSError as error:
        raise P3BenchError(
            f"{option} {directory} is not a writable directory ({error.strerror or type(error).__name__}).",
            f"pass a directory you can write to {option}.",
        ) from None


def command_ope_check(arguments: argparse.Namespace) -> None:
    import shutil
    from pathlib import Path

    from p3bench.evaluation.ope_check import bench_path, ope_check

    output = Path(arguments.output) if arguments.output else None
    # checked before any work: a folder (existing, or named with a trailing '/') gets the stored file's name
    into_folder = output is not None and (output.is_dir() or arguments.output.endswith(("/", os.sep)))
    if output is not None and not into_folder and not output.parent.is_dir():
        raise P3BenchError(
            f"-o {arguments.output}: the folder {output.parent} does not exist.",
            "create it, or pass an existing folder (e.g. reports/ope/).",
        )
    payload = ope_check(
        arguments.env,
        arguments.dataset,
        arguments.size,
        tuple(filter(None, arguments.estimators.split(";"))),
        arguments.policies,
        arguments.episodes,
        arguments.seed,
        arguments.device,
        arguments.workers,
    )
    truth, rows = payload["truth"], payload["estimators"]
    print(
        f"{len(payload['policies'])} {payload['env']} checkpoints, {truth['episodes']} real episodes each "
        f"(gamma {truth['gamma']}); estimators fitted on {payload['dataset']['name']} "
        f"({payload['dataset']['size']:,} transitions, generator {payload['dataset']['generator_version']})"
    )
    _print_table(
        [
            [
                str(policy["step"]),
                f"{score:.1f}",
                f"{value:.1f} +- {sem:.1f}",
                *(f"{row['values'][index]:.1f}" for row in rows),
            ]
            for index, (policy, score, value, sem) in enumerate(
                zip(
                    payload["policies"],
                    payload["truth_scores"],
                    truth["discounted_mean"],
                    truth["discounted_sem"],
                    strict=True,
                )
            )
        ],
        ["step", "score", "V (real, disc.)", *(row["estimator"] for row in rows)],
    )

    def shown(value: float | None) -> str:
        return "n/a" if value is None else f"{value:.2f}"

    _print_table(
        [
            [
                row["estimator"],
                shown(row["discounted"]["spearman_rho"]),
                shown(row["discounted"]["kendall_tau"]),
                shown(row["discounted"]["regret_at_1"]),
                shown(row["undiscounted"]["spearman_rho"]),
                shown(row["undiscounted"]["regret_at_1"]),
                f"{row['absolute_error']:.1f}",
                f"{row['relative_error']:.2f}",
                str(len(row["outside_range"])) if "outside_range" in row else "-",
                f"{row['wall_seconds']:.0f}",
                f"{row['gflop_per_second']:.0f}",
            ]
            for row in rows
        ],
        [
            "estimator",
            "rho",
            "tau",
            "regret@1",
            "rho (undisc.)",
            "regret (undisc.)",
            "|error|",
            "rel. error",
            "implausible",
            "s",
            "GFLOP/s",
        ],
    )
    path = bench_path(payload["env"], payload["dataset"]["name"], truth["gamma"])
    print(f"written to {path}")
    if output is not None:
        target = output / path.name if into_folder else output
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, target)
        print(f"copied to {target}")


def command_report(arguments: argparse.Namespace) -> None:
    from pathlib import Path

    from p3bench.report.build import write_report
    from p3bench.report.results import collect_results, default_runs_dir

    runs_dir = Path(arguments.runs_dir) if arguments.runs_dir else default_runs_dir()
    results, notes = collect_results(arguments.runs, runs_dir)
    outcome = write_report(results, arguments.output)
    print(f"{len(results)} runs: {', '.join(result.run_id for result in results)}")
    _print_table(
        [
            [
                row.setting.name,
                row.setting.preset,
                row.method,
                row.selection,
                f"{row.spread.mean:.1f}",
                row.spread.over,
            ]
            for row in outcome.table_1
        ],
        ["dataset", "preset", "method", "selection", "score", "spread over"],
    )
    for note in [*notes, *outcome.notes]:
        print(f"note: {note}")
    for path in outcome.written:
        print(f"wrote {path}")


def command_diagnose(arguments: argparse.Namespace) -> None:
    from pathlib import Path

    from p3bench.evaluation.diagnosis import DiagnosisConfig, diagnose_prepared, prepare_runs
    from p3bench.report.diagnosis import write_diagnosis

    config = DiagnosisConfig(
        episodes=arguments.episodes,
        horizons=arguments.horizons,
        model_rollouts=arguments.model_rollouts,
        open_loop_starts=arguments.open_loop_starts,
        policies=arguments.policies,
        every=arguments.every or 1,
        seed=arguments.seed,
        workers=arguments.workers,
        device=arguments.device,
    )
    if arguments.output is None and len(arguments.runs) > 1:
        raise P3BenchError(
            f"{len(arguments.runs)} runs need one output directory.", "pass -o reports/diagnosis/NAME."
        )
    prepared = prepare_runs(arguments.runs, config)  # every run checked and loaded before any measurement
    output = arguments.output or str(Path("reports") / "diagnosis" / prepared[0].directory.name)
    _check_writable_directory(output, "-o")
    payload = diagnose_prepared(prepared, config)
    written = write_diagnosis(payload, output)
    _print_table(
        [
            [
                run["run_id"],
                run["variant"],
                str(run["summary"]["pool_policies"]),
                f"{run['summary']['start_real_score']:.1f}",
                f"{run['summary']['start_gap']:.0f}",
                ""
                if run["summary"]["pool_real_score_best"] is None
                else f"{run['summary']['pool_real_score_best']:.1f}",
                "" if run["summary"]["pool_gap_mean"] is None else f"{run['summary']['pool_gap_mean']:.0f}",
                f"{run['wall_seconds']['total']:.0f}",
            ]
            for run in payload["runs"]
        ],
        [
            "run",
            "variant",
            "policies",
            "start score",
            "start gap",
            "pool best score",
            "pool mean gap",
            "seconds",
        ],
    )
    for path in written:
        print(f"wrote {path}")


def _record(
    run: str, output: str | None, policy: int | None, steps: int, seed: int | None, device: str
) -> None:
    """Write a rerun recording of a run's policy (``p3bench viz``, ``p3bench run --record``) and say what it holds."""
    from p3bench.viz.recording import record_rollout

    summary = record_rollout(run, output, policy, steps, seed, device)
    evaluated = (
        f" (evaluation.json: {summary.evaluated_return:.1f} for this episode)"
        if summary.evaluated_return is not None
        else ""
    )
    print(f"policy {summary.policy} ({summary.policy_reason}), episode seed {summary.episode_seed}")
    print(
        f"real rollout: {summary.real_steps} steps, return {summary.real_return:.1f}{evaluated}, "
        f"score {summary.real_score:.1f}"
    )
    print(
        f"model: {summary.model_note}"
        + (f"; {summary.model_steps} model steps" if summary.model_steps else "")
    )
    _print_table(
        [[entity, str(rows)] for entity, rows in summary.entity_rows.items()], ["entity", "steps logged"]
    )
    print(f"wrote {summary.path} (open it with 'rerun {summary.path}')")


def command_viz(arguments: argparse.Namespace) -> None:
    _record(
        arguments.run, arguments.output, arguments.policy, arguments.steps, arguments.seed, arguments.device
    )


def _add_evaluation_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", type=COUNT, default=10, help="real episodes per policy (the paper: 10)")
    parser.add_argument(
        "--selection-episodes", type=COUNT, default=3, help="episodes held-out selection chooses on"
    )
    parser.add_argument(
        "--fqe-preset", default=None, help="paper, quick or converged (default: the run's preset)"
    )
    parser.add_argument("--workers", type=COUNT, default=None, help="MuJoCo worker processes (default: 2)")
    parser.add_argument(
        "--estimators",
        default="",
        help="';'-separated further offline estimators, each with its own 0-real-step pick (e.g. 'lstdq'; "
        "see 'p3bench ope-check'); a stored evaluation's estimates not named here are kept while its real "
        "episodes are reused",
    )
    parser.add_argument(
        "--curve-episodes",
        type=WHOLE,
        default=5,
        help="real episodes per learning-curve snapshot, into curves.json (default: 5; 0: skip)",
    )


def _not_built(name: str) -> Callable[[argparse.Namespace], None]:
    def command(arguments: argparse.Namespace) -> None:
        raise P3BenchError(
            f"'p3bench {name}' is not built yet: it will {NOT_BUILT[name]}.", "see the open issues."
        )

    return command


def _add_model_caps(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model-max-minutes", type=AMOUNT, default=None, help="cap ensemble training (minutes)"
    )
    parser.add_argument("--model-max-epochs", type=COUNT, default=None, help="cap ensemble training (epochs)")
    parser.add_argument(
        "--model-precision",
        choices=("float32", "bfloat16"),
        default=None,
        help="dtype of the ensemble training step's products (default: float32; bfloat16 is mixed precision, "
        "faster on CPUs with AMX / AVX-512 BF16; README: 'Dynamics models')",
    )


def build_parser() -> argparse.ArgumentParser:
    from p3bench.p3.config import ABLATIONS, OBJECTIVE_BOXES, STEP_RULES

    parser = _Parser(prog="p3bench", description="Model-based offline RL benchmark around P3.")
    parser.add_argument("--version", action="version", version=f"p3bench {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    data = commands.add_parser("data", help="build, import, list and inspect datasets").add_subparsers(
        dest="data_command", required=True
    )
    listing = data.add_parser(
        "list", help="the 15 dataset names and their state, size, behaviour score, hash"
    )
    listing.add_argument("--markdown", action="store_true", help="print a Markdown table (the README's)")
    listing.set_defaults(function=command_data_list)
    for verb, function, help_text in (
        ("info", command_data_info, "size, episodes, returns, behaviour score, hash and path"),
        ("build", command_data_build, "build a dataset locally (deterministic)"),
    ):
        sub = data.add_parser(verb, help=help_text)
        if verb == "build":
            sub.add_argument(
                "name", nargs="+", help="<env>-<type> (one or more), e.g. hopper-random; 'all': the 15"
            )
        else:
            sub.add_argument("name", help="<env>-<type>, e.g. hopper-random; imported: hopper-medium@d4rl")
        sub.add_argument("--size", type=COUNT, default=None, help="transitions (default: D4RL's size)")
        sub.add_argument("--seed", type=SEED, default=0)
        if verb == "build":
            sub.add_argument("--workers", type=COUNT, default=None, help="processes (default: 2)")
            sub.add_argument("--force", action="store_true", help="rebuild even if cached")
        sub.set_defaults(function=function, writes_home=verb == "build")
    importer = data.add_parser("import", help="import a D4RL HDF5 file or a local Minari dataset")
    importer.add_argument("--d4rl", metavar="PATH", help="a D4RL HDF5 file")
    importer.add_argument("--minari", metavar="ID", help="a local Minari dataset id")
    importer.add_argument("--name", help="the p3bench name to import as, e.g. hopper-medium")
    importer.set_defaults(function=command_data_import, writes_home=True)
    exporter = data.add_parser("export", help="write a built dataset as a Minari dataset (needs [minari])")
    exporter.add_argument(
        "--minari", metavar="NAME", required=True, help="<env>-<type> (a local build), or 'all' for the 15"
    )
    exporter.add_argument("--id", default=None, help="Minari id (default: p3bench/<env>/<type>-v<generator>)")
    exporter.add_argument(
        "--size", type=COUNT, default=None, help="the build's transitions (default: D4RL's)"
    )
    exporter.add_argument("--seed", type=SEED, default=0, help="the build's seed")
    exporter.add_argument(
        "--force", action="store_true", help="replace an existing Minari dataset of that id"
    )
    exporter.set_defaults(function=command_data_export)

    behavior = commands.add_parser("behavior", help="train and inspect behaviour policies").add_subparsers(
        dest="behavior_command", required=True
    )
    train = behavior.add_parser("train", help="train with SB3, keeping a checkpoint series (resumable)")
    train.add_argument("env", help="halfcheetah, hopper or walker2d")
    train.add_argument(
        "--preset",
        default=None,
        help="sac, sac-4env, ppo or quick (default: sac-4env)",
    )
    train.add_argument("--steps", type=COUNT, default=None, help="override the preset's total steps")
    train.add_argument("--seed", type=SEED, default=0)
    train.set_defaults(function=command_behavior_train, writes_home=True)
    for verb, function, help_text in (
        ("info", command_behavior_info, "checkpoints, scores and the medium / expert choice"),
        ("ship", command_behavior_ship, "re-score, choose, copy the series into the package (developers)"),
    ):
        sub = behavior.add_parser(verb, help=help_text)
        sub.add_argument("env")
        if verb == "ship":
            sub.add_argument(
                "--source",
                default=None,
                help="training directory (default: $P3BENCH_HOME/behavior/ENV); the package's own "
                "p3bench/behavior_policies/ENV re-chooses among the shipped checkpoints in place",
            )
        sub.set_defaults(function=function)

    model = commands.add_parser("model", help="train and list dynamics ensembles").add_subparsers(
        dest="model_command", required=True
    )
    model_train = model.add_parser("train", help="train (or load) the ensemble of a dataset; resumable")
    model_train.add_argument("--dataset", required=True)
    model_train.add_argument("--size", type=COUNT, default=None, help="dataset size (default: the dataset's)")
    model_train.add_argument("--seed", type=SEED, default=0)
    model_train.add_argument("--preset", default="paper", help="paper (Table 3), quick or lineage")
    model_train.add_argument("--device", default="cpu")
    model_train.add_argument(
        "--continue-from",
        metavar="DIR",
        default=None,
        help="start from the checkpoint of an interrupted training of the same recipe under other stopping "
        "fields (e.g. the full 10%% holdout before max_holdout); early stopping starts afresh on this holdout",
    )
    _add_model_caps(model_train)
    model_train.set_defaults(function=command_model_train, writes_home=True)
    model_info = model.add_parser("info", help="cached models with holdout metrics")
    model_info.add_argument(
        "--dir", help="list this folder of model directories instead of the cache (e.g. reports/models)"
    )
    model_info.set_defaults(function=command_model_info)
    model_card = model.add_parser(
        "card", help="recompute a stored model's card with today's code (e.g. the clipped open-loop error)"
    )
    model_card.add_argument("directory", help="a model directory (with metadata.json)")
    model_card.set_defaults(function=command_model_card)

    run = commands.add_parser("run", help="run a learner on a dataset and save its pool")
    run.add_argument("--algo", default="p3", help="p3, scalarized, mopo, morel, td3bc or bc")
    run.add_argument("--dataset", required=True)
    run.add_argument("--preset", default="paper", help="paper (Tables 3, 4) or quick (minutes, a smoke run)")
    run.add_argument("--seed", type=SEED, default=0)
    run.add_argument("--size", type=COUNT, default=None, help="dataset size (default: the preset's)")
    run.add_argument("--device", default="cpu")
    run.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoint")
    run.add_argument(
        "--lambda",
        dest="uncertainty_penalty",
        type=float,
        default=None,
        help="mopo: the penalty lambda of r - lambda u",
    )
    run.add_argument(
        "--pessimism", type=float, default=None, help="morel: threshold = max dataset disagreement / this"
    )
    run.add_argument(
        "--sweep",
        action="store_true",
        help="mopo: lambda in {0.1, 0.3, 0.5} (Fig. 1); morel: pessimism in {1, 3, 5}; td3bc: alpha in "
        "{1, 2.5, 5}; one pool",
    )
    run.add_argument(
        "--grid",
        action="store_true",
        help="mopo, morel, td3bc: the fair protocol's candidate grid (issue 16): --sweep's values, and for mopo "
        "the task's OfflineRL-Kit lambda too; one pool (run id ...-grid)",
    )
    run.add_argument(
        "--updates",
        type=int,
        default=None,
        help="baselines: updates per policy (default: the preset's; paper: published)",
    )
    run.add_argument(
        "--budget-minutes",
        type=float,
        default=None,
        help="baselines: wall-clock limit of the whole run (all policies; the old protocol)",
    )
    run.add_argument(
        "--budget-minutes-per-candidate",
        type=AMOUNT,
        default=None,
        help="baselines: wall-clock limit of each candidate (each policy of a sweep or grid)",
    )
    run.add_argument(
        "--match-p3",
        type=AMOUNT,
        nargs="?",
        const=1.0,
        default=None,
        metavar="X",
        help="baselines: each candidate gets X (default 1: compute-matched) times the learner wall clock of "
        "P3's run on the same dataset, preset, size, seed and clip setting (run it first); X != 1 names the run "
        "...-p3xX",
    )
    run.add_argument(
        "--ablation",
        choices=list(ABLATIONS),
        default=None,
        help="p3, scalarized: one of Table 2's ablations (part of the run id)",
    )
    run.add_argument(
        "--step-rule",
        choices=list(STEP_RULES),
        default=None,
        help="p3, scalarized: the ES step, Eq. 21 as it reads (paper, default) or ARS's update (ars)",
    )
    run.add_argument(
        "--objective-box",
        choices=list(OBJECTIVE_BOXES),
        default=None,
        help="p3, scalarized: the normalized objective space's box, over all rollouts of an ES step "
        "(population, default) or over the policies' means (policy-means, run id -box-means; issue 15)",
    )
    run.add_argument(
        "--guided-updates",
        type=COUNT,
        default=None,
        help="p3, scalarized: T_g, ES updates per policy towards its reference vector (default: the preset's; "
        "Table 4: 150; run id -tgN), to measure whether a pool is still improving in the model at T_g",
    )
    run.add_argument(
        "--clip-observations",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="p3, scalarized, mopo, morel: clip predicted joint velocities to [-10, 10] as Hopper-v5 and "
        "Walker2d-v5 do (default); --no-clip-observations: the model's predictions as they are (run id -no-clip)",
    )
    _add_model_caps(run)
    run.add_argument(
        "--eval", action=argparse.BooleanOptionalAction, default=True, help="score the pool at the end"
    )
    _add_evaluation_options(run)
    run.add_argument(
        "--record",
        metavar="FILE.rrd",
        default=None,
        help="after the run, write a rerun recording of its policy",
    )
    run.set_defaults(function=command_run, writes_home=True)

    evaluate = commands.add_parser("eval", help="score a run's pool in the real environment; FQE selection")
    evaluate.add_argument("run", help="a run id (see 'p3bench run' output) or a run directory")
    evaluate.add_argument("--device", default="cpu")
    evaluate.add_argument("--seed", type=SEED, default=0)
    evaluate.add_argument(
        "--fresh",
        action="store_true",
        help="recompute everything (default: reuse the stored evaluation's real episodes, FQE and estimators "
        "when the pool and settings are the same, so adding an estimator costs that estimator alone)",
    )
    _add_evaluation_options(evaluate)
    evaluate.set_defaults(function=command_eval, writes_home=True)

    tradeoff = commands.add_parser(
        "fqe-tradeoff", help="FQE rank agreement against critic size and steps, on a scored run"
    )
    tradeoff.add_argument("run", help="a run id or directory that 'p3bench eval' has scored")
    tradeoff.add_argument(
        "--sizes", default="64x64,256x256", help="critic hidden sizes (default: 64x64,256x256)"
    )
    tradeoff.add_argument(
        "--steps",
        default="250,500,1000,2000",
        help="FQE step counts to read V_hat at (default: 250,500,1000,2000)",
    )
    tradeoff.add_argument("--device", default="cpu")
    tradeoff.add_argument("--seed", type=SEED, default=0)
    tradeoff.set_defaults(function=command_fqe_tradeoff, writes_home=True)

    from p3bench.experiment import ALGORITHMS
    from p3bench.sweep import BASELINE_BUDGETS, DEFAULT_ALGORITHMS, EXECUTORS

    sweep = commands.add_parser(
        "sweep", help="every (dataset, seed) chain of a comparison; resumable; local processes or Ray"
    )
    sweep.add_argument(
        "--datasets", type=_datasets, required=True, help="'all' (the 15) or NAME,NAME,... e.g. hopper-random"
    )
    sweep.add_argument(
        "--algos",
        type=_list_type(_known_name("algorithm", ALGORITHMS), "a list of algorithms"),
        default=DEFAULT_ALGORITHMS,
        help=f"learners of every chain (default: {','.join(DEFAULT_ALGORITHMS)})",
    )
    sweep.add_argument("--seeds", type=SEEDS, default=(0,), help="seeds, e.g. 0,1 (default: 0)")
    sweep.add_argument(
        "--preset",
        type=_known_name("preset", ("paper", "quick")),
        default="paper",
        help="paper (Tables 3, 4) or quick (a smoke run)",
    )
    sweep.add_argument("--size", type=COUNT, default=None, help="dataset size (default: the preset's)")
    sweep.add_argument(
        "--executor", type=_known_name("executor", EXECUTORS), default="local", help="local (default) or ray"
    )
    sweep.add_argument("--address", default=None, help="ray: the cluster's head, e.g. HEAD_IP:6379")
    sweep.add_argument(
        "--results", default=None, help="where results are written (default: $P3BENCH_HOME/results)"
    )
    sweep.add_argument(
        "--workers", type=COUNT, default=None, help="chains at a time (local: default and cap the CPUs)"
    )
    sweep.add_argument("--gpus", type=SHARE, default=0.0, help="ray: GPUs each chain declares (default: 0)")
    sweep.add_argument("--device", default="cpu")
    sweep.add_argument("--episodes", type=COUNT, default=10, help="real episodes per policy (the paper: 10)")
    sweep.add_argument(
        "--selection-episodes", type=COUNT, default=3, help="episodes held-out selection chooses on"
    )
    sweep.add_argument(
        "--fqe-preset",
        type=_known_name("FQE preset", ("paper", "quick", "converged")),  # FQE_PRESETS, without torch
        default="quick",
        help="paper, quick or converged (default: quick, as the comparison runs)",
    )
    sweep.add_argument(
        "--baseline-budget",
        type=_known_name("baseline budget", BASELINE_BUDGETS),
        default="p3",
        help="p3 (default): each baseline candidate gets --p3-multiple times P3's learner wall clock on the "
        "same data and seed (compute-matched); preset: their preset's own budget",
    )
    sweep.add_argument(
        "--p3-multiple",
        type=AMOUNT,
        default=1.0,
        help="with --baseline-budget p3: each candidate's budget in P3 learner wall clocks (default: 1; "
        "e.g. 4 for the catch-up runs; != 1 names the runs ...-p3xX)",
    )
    sweep.add_argument(
        "--grid",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the baselines run their candidate grids (default; --no-grid: their single preset config)",
    )
    sweep.add_argument(
        "--curve-episodes",
        type=WHOLE,
        default=5,
        help="real episodes per learning-curve snapshot (default: 5; 0: skip)",
    )
    sweep.add_argument(
        "--estimators",
        default="",
        help="';'-separated further offline estimators in every evaluation (e.g. 'lstdq'; see 'p3bench ope-check')",
    )
    _add_model_caps(sweep)
    sweep.add_argument(
        "--refresh", type=AMOUNT, default=5.0, help="seconds between redraws of the live table (default: 5)"
    )
    sweep.add_argument("--plan", action="store_true", help="print the plan (cells, cache, estimate) and stop")
    sweep.set_defaults(function=command_sweep, writes_home=True)

    bench = commands.add_parser(
        "ope-check", help="off-policy estimators against Monte Carlo truth on checkpoints of known value"
    )
    bench.add_argument("env", help="halfcheetah, hopper or walker2d")
    bench.add_argument(
        "--dataset",
        default=None,
        help="the data the estimators fit (default: ENV-medium-replay; 'A+B' joins datasets)",
    )
    bench.add_argument(
        "--estimators",
        default="lstdq;fqe-quick",
        help="';'-separated specs: fqe-paper, fqe-quick, lstdq, lstdq-quick, each with optional "
        "':field=value,...' (default: 'lstdq;fqe-quick')",
    )
    bench.add_argument("--size", type=COUNT, default=None, help="dataset size (default: the dataset's)")
    bench.add_argument("--policies", type=COUNT, default=12, help="checkpoints, spread over their scores")
    bench.add_argument("--episodes", type=COUNT, default=20, help="real episodes per checkpoint (the truth)")
    bench.add_argument("--seed", type=SEED, default=0)
    bench.add_argument("--device", default="cpu")
    bench.add_argument("--workers", type=COUNT, default=None, help="MuJoCo worker processes (default: 2)")
    bench.add_argument(
        "-o", "--output", default=None, help="also copy the stored JSON here (e.g. reports/ope/)"
    )
    bench.set_defaults(function=command_ope_check, writes_home=True)

    report = commands.add_parser("report", help="Tables 1 and 2 and Figs. 1/4, 5, 6 from stored results")
    report.add_argument(
        "runs", nargs="*", help="run ids or directories (default: every run under --runs-dir)"
    )
    report.add_argument("--runs-dir", default=None, help="stored runs (default: reports/runs)")
    report.add_argument("-o", "--output", default="reports", help="where to write (default: reports/)")
    report.set_defaults(function=command_report)

    diagnose = commands.add_parser(
        "diagnose",
        help="model return vs real return and the model's error along each policy's own real trajectories, "
        "for a P3 pool and its BC start (issue 15); several runs side by side",
    )
    diagnose.add_argument("runs", nargs="+", help="run ids or run directories (with their weights)")
    diagnose.add_argument(
        "--episodes", type=COUNT, default=3, help="real episodes recorded per policy (default: 3)"
    )
    diagnose.add_argument(
        "--horizons",
        type=_list_type(COUNT, "a list of horizons"),
        default=(1, 5, 25, 100),
        help="open-loop horizons (default: 1,5,25,100)",
    )
    diagnose.add_argument(
        "--model-rollouts",
        type=COUNT,
        default=10,
        help="model rollouts per policy for J^r, J^u (default: 10)",
    )
    diagnose.add_argument(
        "--open-loop-starts",
        type=COUNT,
        default=512,
        help="at most this many start states per policy and horizon (default: 512)",
    )
    chosen = diagnose.add_mutually_exclusive_group()
    chosen.add_argument(
        "--policies", type=_list_type(INDEX, "a list of pool indices"), default=None, help="e.g. 0,10,20"
    )
    chosen.add_argument("--every", type=COUNT, default=None, help="pool indices 0, K, 2K, ... (default: all)")
    diagnose.add_argument(
        "--seed",
        type=SEED,
        default=None,
        help="real episodes' seed (default: the run's evaluation seed, else 0)",
    )
    diagnose.add_argument("--workers", type=COUNT, default=None, help="MuJoCo worker processes (default: 2)")
    diagnose.add_argument("--device", default="cpu")
    diagnose.add_argument(
        "-o", "--output", default=None, help="output directory (default: reports/diagnosis/RUN for one run)"
    )
    diagnose.set_defaults(function=command_diagnose)

    viz = commands.add_parser("viz", help="a rerun recording (.rrd) of a pool policy, real and in the model")
    viz.add_argument("run", help="a run id or a run directory (with its weights)")
    viz.add_argument("--policy", type=INDEX, default=None, help="pool index (default: the held-out choice)")
    viz.add_argument("-o", "--output", default=None, help="FILE.rrd (default: in the run directory)")
    viz.add_argument("--steps", type=COUNT, default=1000, help="at most this many steps (default: 1000)")
    viz.add_argument(
        "--seed", type=SEED, default=None, help="episode reset seed (default: the evaluation's first)"
    )
    viz.add_argument("--device", default="cpu")
    viz.set_defaults(function=command_viz)

    for name, help_text in NOT_BUILT.items():
        sub = commands.add_parser(name, help=f"(not built yet) {help_text}")
        sub.add_argument("rest", nargs=argparse.REMAINDER)
        sub.set_defaults(function=_not_built(name))
    return parser


def _check_before_work(arguments: argparse.Namespace) -> None:
    """What argparse's types cannot see, checked before any command starts work: the device exists, the
    evaluation's episode counts fit together (before a run trains, not after), and ``$P3BENCH_HOME`` is
    writable for the commands that write there."""
    from p3bench.common.checks import check_device, check_writable_home

    if getattr(arguments, "device", None) is not None:
        check_device(arguments.device)
    if hasattr(arguments, "selection_episodes") and getattr(arguments, "eval", True):
        from p3bench.evaluation.run import check_episodes

        check_episodes(arguments.episodes, arguments.selection_episodes)
        from p3bench.evaluation.estimators import check_estimators

        # a pool's evaluation: gamma 1 may stand beside the others (compared with the undiscounted return)
        check_estimators(list(filter(None, arguments.estimators.split(";"))), undiscounted=True)
    if getattr(arguments, "writes_home", False):
        check_writable_home()
    if getattr(arguments, "executor", None) is not None:
        from p3bench.sweep import check_executor

        check_executor(arguments.executor, arguments.address, arguments.gpus)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status. A SIGTERM unwinds as Ctrl-C does
    (:class:`~p3bench.errors.Terminated`), so that worker processes are ended with it."""
    arguments = build_parser().parse_args(argv)
    np.set_printoptions(precision=3, suppress=True)
    # not where SIGTERM is ignored (as a parent may arrange), nor off the main thread (no handlers there)
    on_main = threading.current_thread() is threading.main_thread()
    on_main = on_main and signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN
    previous = signal.signal(signal.SIGTERM, raise_terminated) if on_main else None
    try:
        _check_before_work(arguments)
        arguments.function(arguments)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler, not at interpreter exit
    except BrokenPipeError:
        # the reader closed our output early (`p3bench behavior info hopper | head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit-time flush is silent
        return 141  # 128 + SIGPIPE, what a shell reports for a command whose reader went away
    except P3BenchError as error:
        print(f"p3bench: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as error:
        if on_main:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not escape this handler
        how = "terminated (SIGTERM)" if isinstance(error, Terminated) else "interrupted"
        print(
            f"p3bench: {how}; nothing half-written was kept. Rerun the same command to continue.",
            file=sys.stderr,
        )
        return 143 if isinstance(error, Terminated) else 130
    finally:
        if on_main:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
    return 0


if __name__ == "__main__":
    sys.exit(main())

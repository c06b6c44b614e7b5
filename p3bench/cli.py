"""The ``p3bench`` command: parses arguments, then calls one function per subcommand.

Every :class:`~p3bench.errors.P3BenchError` becomes a one-line message on stderr and exit status 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable, Sequence

import numpy as np

from p3bench import __version__, paths
from p3bench.errors import P3BenchError

NOT_BUILT = {
    "model": "train and inspect dynamics ensembles (issue #3)",
    "run": "run a learner (P3 or a baseline) on a dataset (issues #4, #5)",
    "eval": "score a run's pool in the real environment, FQE selection (issue #6)",
    "report": "regenerate the comparison tables and plots (issue #6)",
    "viz": "write rerun recordings of rollouts (issue #6)",
}


def _print_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(row[i])) for row in [header, *rows]) for i in range(len(header))]
    for row in [header, ["-" * width for width in widths], *rows]:
        print("  ".join(str(cell).ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip())


def command_data_list(arguments: argparse.Namespace) -> None:
    from p3bench.data.registry import list_datasets

    print(f"datasets under {paths.datasets_dir()}")
    _print_table(
        [[row.name, row.state, row.detail] for row in list_datasets()], ["name", "state", "detail / how"]
    )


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
    }
    for key, value in lines.items():
        print(f"{key + ':':<20}{value}")


def command_data_build(arguments: argparse.Namespace) -> None:
    import time

    from p3bench.data.build import build_dataset, plan_build

    plan = plan_build(arguments.name, arguments.size, arguments.seed)
    if plan.path.exists() and not arguments.force:
        print(f"{arguments.name} is already built: {plan.path}")
        return
    start = time.perf_counter()
    path = build_dataset(
        arguments.name, arguments.size, arguments.seed, workers=arguments.workers, force=arguments.force
    )
    print(f"built {arguments.name} ({plan.size} transitions) in {time.perf_counter() - start:.1f} s: {path}")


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


def command_behavior_train(arguments: argparse.Namespace) -> None:
    from p3bench.data.behavior import BEHAVIOR_PRESETS, train_behavior
    from p3bench.tasks import get_task

    get_task(arguments.env)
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
        print(f"{level}: step {entry['step']} ({entry['rule']})")


def command_behavior_info(arguments: argparse.Namespace) -> None:
    from p3bench.data.behavior import load_manifest

    directory, manifest = load_manifest(arguments.env)
    print(f"behaviour policies of {arguments.env}: {directory}")
    _print_manifest(manifest)


def command_behavior_ship(arguments: argparse.Namespace) -> None:
    from p3bench.data.behavior import ship_behavior

    print(f"shipped to {ship_behavior(arguments.env)}")


def _not_built(name: str) -> Callable[[argparse.Namespace], None]:
    def command(arguments: argparse.Namespace) -> None:
        raise P3BenchError(
            f"'p3bench {name}' is not built yet: it will {NOT_BUILT[name]}.", "see the open issues."
        )

    return command


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="p3bench", description="Model-based offline RL benchmark around P3."
    )
    parser.add_argument("--version", action="version", version=f"p3bench {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    data = commands.add_parser("data", help="build, import, list and inspect datasets").add_subparsers(
        dest="data_command", required=True
    )
    data.add_parser("list", help="the 15 dataset names and their state").set_defaults(
        function=command_data_list
    )
    for verb, function, help_text in (
        ("info", command_data_info, "size, episodes, returns, behaviour score, hash and path"),
        ("build", command_data_build, "build a dataset locally (deterministic)"),
    ):
        sub = data.add_parser(verb, help=help_text)
        sub.add_argument("name", help="<env>-<type>, e.g. hopper-random; imported: hopper-medium@d4rl")
        sub.add_argument("--size", type=int, default=None, help="transitions (default: D4RL's size)")
        sub.add_argument("--seed", type=int, default=0)
        if verb == "build":
            sub.add_argument("--workers", type=int, default=None, help="processes (default: 2)")
            sub.add_argument("--force", action="store_true", help="rebuild even if cached")
        sub.set_defaults(function=function)
    importer = data.add_parser("import", help="import a D4RL HDF5 file or a local Minari dataset")
    importer.add_argument("--d4rl", metavar="PATH", help="a D4RL HDF5 file")
    importer.add_argument("--minari", metavar="ID", help="a local Minari dataset id")
    importer.add_argument("--name", help="the p3bench name to import as, e.g. hopper-medium")
    importer.set_defaults(function=command_data_import)

    behavior = commands.add_parser("behavior", help="train and inspect behaviour policies").add_subparsers(
        dest="behavior_command", required=True
    )
    train = behavior.add_parser("train", help="train with SB3, keeping a checkpoint series (resumable)")
    train.add_argument("env", help="halfcheetah, hopper or walker2d")
    train.add_argument("--preset", default="sac", help="sac (default), ppo or quick")
    train.add_argument("--steps", type=int, default=None, help="override the preset's total steps")
    train.add_argument("--seed", type=int, default=0)
    train.set_defaults(function=command_behavior_train)
    for verb, function, help_text in (
        ("info", command_behavior_info, "checkpoints, scores and the medium / expert choice"),
        ("ship", command_behavior_ship, "copy the trained series into the package (developers)"),
    ):
        sub = behavior.add_parser(verb, help=help_text)
        sub.add_argument("env")
        sub.set_defaults(function=function)

    for name, help_text in NOT_BUILT.items():
        sub = commands.add_parser(name, help=f"(not built yet) {help_text}")
        sub.add_argument("rest", nargs=argparse.REMAINDER)
        sub.set_defaults(function=_not_built(name))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    arguments = build_parser().parse_args(argv)
    np.set_printoptions(precision=3, suppress=True)
    try:
        arguments.function(arguments)
    except P3BenchError as error:
        print(f"p3bench: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            "p3bench: interrupted; nothing half-written was kept. Rerun the same command to continue.",
            file=sys.stderr,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())

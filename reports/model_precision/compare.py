"""bfloat16 against float32 on a 1M dataset: the pass rule of README "Mixed precision" (session 41), fixed before
the bfloat16 training ran.

For each card metric, bfloat16 passes if its distance from the float32 model of the same seed is at most the
distance of the float32 model of another seed from it (the yardstick of what a seed changes), or 2% of the float32
value where that is smaller. Reads finished model directories (``metadata.json``) or, for a training still running,
its checkpoint's progress (then only the epochs and holdout curve are compared, and the verdict waits).

    python reports/model_precision/compare.py FLOAT32_SEED0 FLOAT32_SEED1 BFLOAT16_SEED0 [-o OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def card(directory: Path) -> dict:
    """The metrics the rule compares, from a finished model's ``metadata.json``."""
    metadata = json.loads((directory / "metadata.json").read_text())
    elites = int(metadata["config"]["elites"])
    loop = metadata["card"]["open_loop"]
    values = {
        "epochs": float(metadata["epochs"]),
        "elites_holdout_mse": float(np.mean(sorted(metadata["holdout_mse"])[:elites])),
        "spearman_u_error": float(metadata["uncertainty_error_spearman"]),
    }
    for horizon, value in zip(loop["horizons"], loop["normalized_mse"], strict=True):
        values[f"open_loop_h{horizon}"] = float(value)
    return {
        "directory": directory.name,
        "precision": metadata["config"].get("training_precision", "float32"),
        "seed": metadata["seed"],
        "wall_time_s": metadata["wall_time_s"],
        "seconds_per_epoch": metadata["wall_time_s"] / metadata["epochs"],
        "history": [epoch["holdout_mse"] for epoch in metadata["history"]],
        "metrics": values,
    }


def plot(reference: dict, other: dict, candidate: dict, path: Path) -> None:
    """Holdout MSE per epoch of the three trainings (each on its own seed's holdout rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6.4, 4.0), constrained_layout=True)
    for model, label in (
        (reference, "float32 seed 0"),
        (other, "float32 seed 1"),
        (candidate, "bfloat16 seed 0"),
    ):
        history = model["history"]
        axis.plot(range(1, len(history) + 1), history, label=f"{label} ({len(history)} epochs)")
    axis.set(
        xlabel="epoch", ylabel="mean holdout MSE (standardized)", yscale="log", title="hopper-random, 1M"
    )
    axis.legend()
    figure.savefig(path, dpi=120, metadata={"Software": None})
    plt.close(figure)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("float32_seed0", type=Path)
    parser.add_argument("float32_seed1", type=Path)
    parser.add_argument("bfloat16_seed0", type=Path)
    parser.add_argument("-o", "--output", type=Path)
    arguments = parser.parse_args()
    for path in (arguments.float32_seed0, arguments.float32_seed1, arguments.bfloat16_seed0):
        if not (path / "metadata.json").exists():
            print(
                f"error: {path} holds no finished model (metadata.json); wait for its training.",
                file=sys.stderr,
            )
            return 2
    reference, other, candidate = (
        card(arguments.float32_seed0),
        card(arguments.float32_seed1),
        card(arguments.bfloat16_seed0),
    )
    rows, passed = [], True
    print(
        "| metric | float32 seed 0 | float32 seed 1 | bfloat16 seed 0 | allowed distance | bfloat16's | pass |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, value in reference["metrics"].items():
        allowed = max(abs(other["metrics"][name] - value), 0.02 * abs(value))
        distance = abs(candidate["metrics"][name] - value)
        ok = distance <= allowed
        passed &= ok
        rows.append(
            {
                "metric": name,
                "float32_seed0": value,
                "float32_seed1": other["metrics"][name],
                "bfloat16_seed0": candidate["metrics"][name],
                "allowed": allowed,
                "distance": distance,
                "pass": ok,
            }
        )
        print(
            f"| {name} | {value:.5g} | {other['metrics'][name]:.5g} | {candidate['metrics'][name]:.5g} | "
            f"{allowed:.3g} | {distance:.3g} | {'yes' if ok else 'no'} |"
        )
    shared = min(len(reference["history"]), len(candidate["history"]))
    gaps = np.abs(np.array(candidate["history"][:shared]) / np.array(reference["history"][:shared]) - 1)
    print(
        f"holdout MSE per epoch, bfloat16 against float32 seed 0 over their first {shared} epochs: largest "
        f"relative gap {gaps.max():.1%}, median {np.median(gaps):.1%}"
    )
    print(
        f"seconds per epoch (each under its own session's load, not a speed measurement): float32 "
        f"{reference['seconds_per_epoch']:.0f}, bfloat16 {candidate['seconds_per_epoch']:.0f}"
    )
    print(f"verdict: bfloat16 {'passes' if passed else 'fails'} the card rule")
    if arguments.output:
        summary = {
            "rule": "README 'Mixed precision', session 41",
            "rows": rows,
            "passed": passed,
            "history_gap_max": float(gaps.max()),
            "history_gap_median": float(np.median(gaps)),
            "models": {
                key: {k: v for k, v in value.items() if k != "history"}
                for key, value in (
                    ("float32_seed0", reference),
                    ("float32_seed1", other),
                    ("bfloat16_seed0", candidate),
                )
            },
        }
        arguments.output.write_text(json.dumps(summary, indent=1) + "\n")
        plot(reference, other, candidate, arguments.output.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

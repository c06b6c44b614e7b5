"""Holdout MSE per epoch of the paper-preset ensembles trained towards early stopping in session 20 (issue 15,
item 1), read from their training checkpoints: ``python reports/model_convergence/plot.py CHECKPOINT...``
writes ``convergence.json`` and ``holdout_mse.png`` beside this file."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

HERE = Path(__file__).parent


def main(paths: list[str]) -> None:
    records = {}
    for path in paths:
        state = torch.load(path, map_location="cpu", weights_only=False)
        mse = [float(row["holdout_mse"]) for row in state["history"]]
        drops = [100 * (a - b) / a for a, b in zip(mse, mse[1:], strict=False)]
        records[Path(path).parent.name] = {
            "epochs": int(state["epoch"]),
            "elapsed_seconds": float(state["elapsed"]),
            "epochs_since_update": int(state["epochs_since_update"]),
            "holdout_mse": mse,
            "mean_drop_percent_last_10_epochs": sum(drops[-10:]) / max(len(drops[-10:]), 1),
        }
    (HERE / "convergence.json").write_text(json.dumps(records, indent=1))
    figure, axis = plt.subplots(figsize=(6, 4))
    for name, record in records.items():
        axis.plot(range(1, len(record["holdout_mse"]) + 1), record["holdout_mse"], label=name.rsplit("-", 1)[0])
    axis.set(xlabel="epoch", ylabel="holdout MSE (standardized, mean over members)", yscale="log")
    axis.set_title("paper ensemble (Table 3, lr 1e-4): not yet early-stopped")
    axis.legend()
    figure.tight_layout()
    figure.savefig(HERE / "holdout_mse.png", dpi=120)


if __name__ == "__main__":
    main(sys.argv[1:])

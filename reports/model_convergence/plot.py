"""Holdout MSE per epoch of the paper-preset ensembles trained towards early stopping (issue 15, item 1), read
from their training checkpoints or finished model directories:
``python reports/model_convergence/plot.py CHECKPOINT_OR_MODEL_DIR...`` writes ``convergence.json`` and
``holdout_mse.png`` beside this file. A training continued under another holdout (``model train
--continue-from``) is drawn from the epoch it continued at, marked with a dot; its MSE is on the new holdout."""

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
    for path in map(Path, paths):
        if path.is_dir():  # a finished model: its metadata holds the history
            meta = json.loads((path / "metadata.json").read_text())
            state = {
                "epoch": meta["epochs"],
                "elapsed": meta["wall_time_s"],
                "epochs_since_update": None,
                "history": meta["history"],
                "continued_from": meta.get("continued_from"),
                "stopped_by": meta["stopped_by"],
                "holdout_size": meta["holdout_size"],
            }
            name = path.name
        else:
            state = torch.load(path, map_location="cpu", weights_only=False)
            name = path.parent.name
            if state.get("config", {}).get(
                "max_holdout"
            ):  # the holdout of a checkpoint that records its config
                state["holdout_size"] = state["config"]["max_holdout"]
        mse = [float(row["holdout_mse"]) for row in state["history"]]
        drops = [100 * (a - b) / a for a, b in zip(mse, mse[1:], strict=False)]
        continued = state.get("continued_from")
        records[name] = {
            "epochs": int(state["epoch"]),
            "elapsed_seconds": float(state["elapsed"]),
            "epochs_since_update": state["epochs_since_update"],
            "stopped_by": state.get("stopped_by"),
            "holdout_size": state.get("holdout_size"),
            "continued_from": continued,
            "holdout_mse": mse,
            "mean_drop_percent_last_10_epochs": sum(drops[-10:]) / max(len(drops[-10:]), 1),
        }
    (HERE / "convergence.json").write_text(json.dumps(records, indent=1))
    figure, axis = plt.subplots(figsize=(6, 4))
    for name, record in records.items():
        mse = record["holdout_mse"]
        start = record["continued_from"]["epoch"] if record["continued_from"] else 0
        holdout = f"{record['holdout_size']} rows" if record["holdout_size"] else "10%"
        label = f"{name.rsplit('-', 1)[0]}: {holdout} holdout, {record['stopped_by'] or 'not stopped'}"
        axis.plot(range(start + 1, len(mse) + 1), mse[start:], label=label)
        if start:
            axis.plot([start + 1], [mse[start]], "o", color=axis.lines[-1].get_color())
    axis.set(xlabel="epoch", ylabel="holdout MSE (standardized, mean over members)", yscale="log")
    axis.set_title("paper ensemble (Table 3, lr 1e-4) towards early stopping")
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(HERE / "holdout_mse.png", dpi=120)


if __name__ == "__main__":
    main(sys.argv[1:])

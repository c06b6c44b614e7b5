"""Seconds per training epoch of the paper ensemble (Table 3) on 1M and 2M transitions (issue 15, item 1).

Trains two epochs (early stopping off) on the given dataset file and on that file twice over (2M transitions:
for timing only, its holdout repeats training rows), one thread, and writes the seconds per epoch (the holdout
evaluation included) to a JSON file::

    OMP_NUM_THREADS=1 taskset -c 1 python reports/model_speed/epoch_seconds.py \\
        $P3BENCH_HOME/datasets/hopper-random/hopper-random-n1000000-s0-g2-uniform.hdf5 epoch_seconds.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from p3bench.data.dataset import OfflineDataset
from p3bench.data.hdf5 import read_hdf5
from p3bench.dynamics.config import get_preset
from p3bench.dynamics.training import train_ensemble


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="an hdf5 dataset file of about 1M transitions")
    parser.add_argument("output", type=Path, help="where to write the JSON result")
    arguments = parser.parse_args()
    torch.set_num_threads(1)
    data = read_hdf5(arguments.dataset)
    results = {}
    for label, dataset in (("1M", data), ("2M", OfflineDataset.concatenate([data, data], data.metadata))):
        config = get_preset("paper", max_epochs=2, patience=10**6)
        started = time.perf_counter()
        metadata = train_ensemble(dataset, config, seed=0, progress=False).metadata
        results[label] = {
            "transitions": len(dataset),
            "train_size": metadata["train_size"],
            "epochs": metadata["epochs"],
            "epoch_seconds": metadata["wall_time_s"] / metadata["epochs"],
            "total_seconds": time.perf_counter() - started,
            "history": metadata["history"],
        }
        print(label, json.dumps(results[label]), flush=True)
    arguments.output.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()

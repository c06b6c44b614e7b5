"""How many of each stored P3 pool's FQE estimates lie outside the data's plausible range [min r, max r]/(1-gamma).

    P3BENCH_HOME=... python reports/ope/session40/outside_range.py

Reads reports/sweep/p3-*/evaluation.json (the offline FQE rows and the evaluation's own FQE block) and each run's
dataset (built under $P3BENCH_HOME); prints one line per FQE row.
"""

from __future__ import annotations

import glob
import json

import numpy as np

from p3bench.data.registry import load_dataset
from p3bench.evaluation.metrics import range_flag


def main() -> None:
    rewards: dict[str, np.ndarray] = {}
    for path in sorted(glob.glob("reports/sweep/p3-*/evaluation.json")):
        with open(path) as handle:
            evaluation = json.load(handle)
        name = evaluation["dataset"]["name"]
        rows = list(evaluation.get("offline", {}).items())  # estimator spec -> its stored estimate
        own = [policy.get("fqe_value") for policy in evaluation["policies"]]
        rows.append(
            ("fqe block (Table 1's FQE-quick)", {"values": own, "config": evaluation["fqe"]["config"]})
        )
        for spec, row in rows:
            if spec != rows[-1][0] and row.get("family") != "fqe":
                continue
            if name not in rewards:
                rewards[name] = load_dataset(name).rewards
            values = np.array([np.nan if value is None else value for value in row["values"]], dtype=float)
            flag = range_flag(values, rewards[name], row["config"]["gamma"])
            (low, high), outside = flag["plausible_range"], flag["outside_range"]
            print(
                f"{path.split('/')[2]}  {spec}: range {low:.0f} to {high:.0f}, "
                f"{len(outside)} of {len(values)} outside (max V_hat {np.nanmax(values):.4g})"
            )


if __name__ == "__main__":
    main()

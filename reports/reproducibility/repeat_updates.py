"""Repeat the first N ES updates of a stored P3 run with today's code and compare them with its recorded history.

    ATEN_CPU_CAPABILITY=avx2 OMP_NUM_THREADS=1 python reports/reproducibility/repeat_updates.py \
        reports/sweep/p3-walker2d-medium-replay-paper-s0 25

prints, per update of the guided phase (N <= T_g), whether each policy's raw objectives (J^r, J^u) equal the recorded ones bit for bit. It starts
from the run's stored behaviour-cloned start and the seed's generator (as ``ParetoPolicyPool._initial_state``
does after cloning), so it needs the run's ``pool.pt`` and its model (``P3BENCH_MODEL_SOURCES=reports/models``).
"""

from __future__ import annotations

import json
import sys

import torch

from p3bench.evaluation.diagnosis import DiagnosisConfig, _start, prepare_run
from p3bench.p3.algorithm import P3State, ParetoPolicyPool


def main(run: str, updates: int) -> None:
    prepared = prepare_run(run, DiagnosisConfig())
    seed = int(prepared.record.get("seed", 0))
    learner = ParetoPolicyPool(prepared.dataset, prepared.task.name, prepared.model, prepared.config, seed)
    start, _ = _start(prepared)
    generator = torch.Generator().manual_seed(seed)
    learner.shape.initial_parameters(generator)  # the draw _initial_state makes before behaviour cloning
    count = prepared.config.reference_count
    state = P3State(
        update=0,
        parameters=start.expand(count, -1).clone(),
        references=learner.base_references.clone(),
        policy_of_branch=list(range(count)),
        phase_of_branch=["guided"] * count,
        generator_state=generator.get_state(),
    )
    with open(f"{run}/pool.json") as handle:
        history = json.load(handle)["history"]
    print(f"torch kernels: {torch.backends.cpu.get_cpu_capability()}")
    for update in range(updates):
        raw = learner._update(state, generator)["raw_estimate"].tolist()
        same = [mine == recorded for mine, recorded in zip(raw, history[update]["objectives"], strict=True)]
        print(update, "bit for bit:", same, flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 1)

"""What ``p3bench diagnose`` costs on a HalfCheetah pool, measured on a small pool and scaled to 250 policies.

Builds ``halfcheetah-random`` at ``--size`` transitions in a fresh ``$P3BENCH_HOME``, trains the paper ensemble
(Table 3's architecture) for one epoch (its accuracy does not change the cost, which is set by its size), makes
a pool of ``--policies`` policies around the behaviour-cloned start (Table 4's halfcheetah config: H = 1000),
diagnoses it with the tool's defaults on one MuJoCo process, and writes each phase's wall and CPU seconds and
their scaling to a 250-policy pool to a JSON file::

    OMP_NUM_THREADS=1 nice -n 19 python reports/diagnosis/timing.py /tmp/timing-home timing.json

Scaling: the real episodes, the model rollouts and the errors along the trajectories grow with the number of
policies (each policy's real episodes always last 1,000 steps on HalfCheetah, which has no termination; the
open-loop starts are capped per policy); the model rollouts are scaled to full 1,000-step rollouts where an
invalid prediction ended some early; the start and the errors along the data are paid once per run.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch

TARGET_POLICIES = 250


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("home", type=Path, help="an empty directory, used as $P3BENCH_HOME")
    parser.add_argument("output", type=Path, help="where to write the JSON result")
    parser.add_argument("--size", type=int, default=20_000, help="halfcheetah-random transitions")
    parser.add_argument("--policies", type=int, default=8, help="pool policies diagnosed (plus the start)")
    arguments = parser.parse_args()
    os.environ["P3BENCH_HOME"] = str(arguments.home)
    torch.set_num_threads(1)

    from p3bench.data.build import build_dataset
    from p3bench.data.registry import load_dataset
    from p3bench.dynamics.config import get_preset
    from p3bench.dynamics.training import load_or_train
    from p3bench.evaluation.diagnosis import DiagnosisConfig, diagnose_runs
    from p3bench.p3.algorithm import ParetoPolicyPool, PoolResult
    from p3bench.p3.config import p3_config
    from p3bench.p3.pool import save_pool
    from p3bench.runs import run_directory, start_record

    build_dataset("halfcheetah-random", arguments.size, workers=1)
    dataset = load_dataset("halfcheetah-random", size=arguments.size)
    trained = load_or_train(dataset, get_preset("paper", max_epochs=1), seed=0)
    config = p3_config("halfcheetah", "paper")
    learner = ParetoPolicyPool(dataset, "halfcheetah", trained.model, config, seed=0)
    start, loss = learner.behavior_cloned_start()
    generator = torch.Generator().manual_seed(1)
    # policies about one ES perturbation radius apart, as a pool's neighbours are
    noise = config.perturbation_std * torch.randn(arguments.policies, start.numel(), generator=generator)
    result = PoolResult(
        parameters=start[None] + noise,
        entries=[{"policy": index, "phase": "v+", "update": 0} for index in range(arguments.policies)],
        shape=learner.shape,
        observation_mean=learner.policy.observation_mean,
        observation_std=learner.policy.observation_std,
        history=[],
        model_steps=0,
        wall_seconds=0.0,
        behavior_cloning_loss=loss,
        start_parameters=start,
    )
    directory = run_directory("p3-halfcheetah-random-timing-s0")
    directory.mkdir(parents=True, exist_ok=True)
    start_record(
        directory,
        {
            "run_id": directory.name,
            "algorithm": "p3",
            "preset": "paper",
            "seed": 0,
            "dataset": {
                "name": "halfcheetah-random",
                "size": len(dataset),
                "content_hash": dataset.content_hash(),
            },
            "model": {"directory": str(trained.directory), **trained.metadata},
            "config": config.as_dict(),
            "torch_threads": torch.get_num_threads(),
        },
    )
    save_pool(directory, result)
    settings = DiagnosisConfig(workers=1)
    run = diagnose_runs([directory], settings)["runs"][0]

    wall, cpu = run["wall_seconds"], run["cpu_seconds"]
    diagnosed = len(run["policies"])  # the pool's policies and the start
    lengths = [policy["model"]["length_mean"] for policy in run["policies"]]
    # a model step costs the same whatever the rollout's length: scale to full-horizon rollouts
    full_rollouts = config.horizon / (sum(lengths) / len(lengths))
    scale = (TARGET_POLICIES + 1) / diagnosed
    reference_share = 1.0 / (diagnosed + 1)  # the data's errors: one more "policy" of the same capped work
    per_run = {"start": cpu["start"], "model_errors_reference": cpu["model_errors"] * reference_share}
    scaled = {
        "model_returns": cpu["model_returns"] * full_rollouts * scale,
        "real_environment": cpu["real_environment"] * scale,
        "model_errors": cpu["model_errors"] * (1 - reference_share) * scale,
    }
    payload = {
        "settings": settings.as_dict(),
        "transitions": len(dataset),
        "policies_diagnosed": diagnosed,
        "real_steps": run["real_steps"],
        "model_rollout_length_mean": sum(lengths) / len(lengths),
        "wall_seconds": wall,
        "cpu_seconds": cpu,
        "cpu_share": cpu["total"] / wall["total"],
        "estimate_cpu_seconds_250_policies": {
            **per_run,
            **scaled,
            "total": sum(per_run.values()) + sum(scaled.values()),
        },
        "load_average": os.getloadavg(),
    }
    arguments.output.write_text(json.dumps(payload, indent=2) + "\n")
    print(json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()

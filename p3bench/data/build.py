"""``p3bench data build``: make a D4RL-style dataset locally, deterministically.

Recipes (D4RL's, on Gymnasium v5):

- ``random``: uniform random actions in [-1, 1].
- ``medium`` / ``expert``: the medium / expert behaviour checkpoint, actions sampled from its stochastic policy.
- ``medium-replay``: every training checkpoint before medium, each collecting in proportion to the training
  steps it covered (see :func:`p3bench.data.behavior.replay_checkpoints`); default size: those steps.
- ``medium-expert``: the ``medium`` and ``expert`` datasets of half the size each, concatenated (D4RL's recipe):
  the halves are those builds themselves, so building all 15 collects no transition twice.

The cache key (the file name) carries the name, size, seed, :data:`GENERATOR_VERSION` and the identity of the
policies used, so a non-default build never passes for the default one.
"""

from __future__ import annotations

import hashlib
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from p3bench import __version__, paths
from p3bench.common.provenance import machine_record, package_versions
from p3bench.data.behavior import checkpoint_entry, load_manifest, replay_checkpoints
from p3bench.data.dataset import OfflineDataset
from p3bench.data.hdf5 import read_hdf5, write_hdf5
from p3bench.data.names import DatasetName, parse_dataset_name
from p3bench.data.rollouts import MAX_EPISODE_STEPS, CollectionJob, collect_transitions
from p3bench.errors import DatasetError, P3BenchError
from p3bench.tasks import normalized_score

#: Bump when a change to the recipes or the rollout machinery changes what a build produces. 2: a short
#: collection job runs in fewer lanes, so that its episodes complete; 3: behaviour policies run under MKL's
#: reproducible kernels, so a policy dataset has the same bits on every x86 CPU (uniform-random datasets keep
#: generator 2's content; see :mod:`p3bench.data.rollouts`).
GENERATOR_VERSION = 3
DEFAULT_SIZE = 1_000_000
#: The MuJoCo that built and scored the generator-2 datasets of the README's table and every committed result;
#: ``pyproject.toml`` pins it. Another release simulates differently in the last bits, so a build gives other
#: content and hashes (measured in session 23: under mujoco 4.1.0 halfcheetah-random's 1M hash changed; 4.0.1 reproduces it).
REFERENCE_MUJOCO = "4.0.1"


@dataclass(frozen=True)
class BuildPlan:
    """Everything that determines a build's content, and the file it lands in.

    :param parts: ``(policy entry or None for uniform random, steps)`` in the order they are concatenated.
    :param policy_key: short identity of the policies used (``uniform`` for random).
    """

    name: DatasetName
    size: int
    seed: int
    parts: tuple[tuple[dict[str, Any] | None, int], ...]
    behavior_directory: Path | None
    policy_key: str

    @property
    def path(self) -> Path:
        base = self.name.base
        file_name = f"{base}-n{self.size}-s{self.seed}-g{GENERATOR_VERSION}-{self.policy_key}.hdf5"
        return paths.datasets_dir() / base / file_name


def _split_by_weight(total: int, weights: list[int]) -> list[int]:
    """Split ``total`` in proportion to ``weights`` (largest remainders get the leftover)."""
    weights_array = np.asarray(weights, dtype=np.float64)
    exact = total * weights_array / weights_array.sum()
    counts = np.floor(exact).astype(np.int64)
    leftover = total - counts.sum()
    counts[np.argsort(-(exact - counts), kind="stable")[:leftover]] += 1
    return counts.tolist()


def plan_build(reference: str | DatasetName, size: int | None = None, seed: int = 0) -> BuildPlan:
    """Work out what a build of ``reference`` would collect, without collecting anything.

    :raises P3BenchError: for imported names, a bad size, or a missing behaviour policy.
    """
    name = reference if isinstance(reference, DatasetName) else parse_dataset_name(reference)
    if name.source is not None:
        raise P3BenchError(
            f"'{name}' is an imported dataset and cannot be built.", f"build '{name.base}' instead."
        )
    if size is not None and size < 1:
        raise P3BenchError(f"--size {size} is too small.", "use at least 1 transition.")
    if seed < 0:
        raise P3BenchError(f"--seed {seed} is negative.", "use a seed >= 0.")
    if name.dataset_type == "random":
        total = size or DEFAULT_SIZE
        return BuildPlan(name, total, seed, ((None, total),), None, "uniform")
    directory, manifest = load_manifest(name.env)
    levels = manifest["levels"]
    if name.dataset_type in ("medium", "expert"):
        entries = [checkpoint_entry(manifest, levels[name.dataset_type]["step"])]
        total = size or DEFAULT_SIZE
        counts = [total]
    elif name.dataset_type == "medium-expert":
        entries = [checkpoint_entry(manifest, levels[level]["step"]) for level in ("medium", "expert")]
        total = size or 2 * DEFAULT_SIZE
        counts = [total - total // 2, total // 2]
    else:  # medium-replay
        series = replay_checkpoints(manifest)
        entries = [entry for entry, _ in series]
        total = size or sum(covered for _, covered in series)
        counts = _split_by_weight(total, [covered for _, covered in series])
    # medium-expert's recipe is in its key, so a file of the earlier recipe (separately seeded halves) is never reused
    recipe = "concatenated-builds:" if name.dataset_type == "medium-expert" else ""
    fingerprint = recipe + "".join(entry["sha256"] for entry in entries)
    identity = hashlib.sha256(fingerprint.encode()).hexdigest()[:10]
    parts = tuple((entry, count) for entry, count in zip(entries, counts, strict=True) if count > 0)
    return BuildPlan(name, total, seed, parts, directory, identity)


def describe_behavior(plan: BuildPlan) -> str:
    """A one-line identity of the behaviour policy (or policies) of a plan."""
    if plan.behavior_directory is None:
        return "uniform random actions in [-1, 1]"
    steps = ", ".join(str(entry["step"]) for entry, _ in plan.parts)
    return f"{plan.behavior_directory} checkpoint step(s) {steps} ({plan.policy_key})"


def _collection_jobs(plan: BuildPlan) -> list[CollectionJob]:
    """One collection job per policy of the plan (part ``index`` keeps the jobs' seeds apart)."""
    return [
        CollectionJob(
            env=plan.name.env,
            policy_path=None if entry is None else str(plan.behavior_directory / entry["file"]),
            steps=count,
            seed=plan.seed,
            part=index,
        )
        for index, (entry, count) in enumerate(plan.parts)
    ]


def is_built(plan: BuildPlan) -> bool:
    """Whether the plan's file is in the cache and intact (readable, valid, matching its content hash).

    A file that is not intact (truncated by a full disk, modified) is removed with a one-line notice, so the
    build that asked replaces it instead of answering "already built" over a broken file.
    """
    from p3bench.data.registry import read_dataset  # the registry builds through this module

    if not plan.path.exists():
        return False
    try:
        read_dataset(plan.path, plan.name)
    except DatasetError as error:
        print(
            f"p3bench: {plan.path.name} in the cache is not intact ({error.problem}); rebuilding it.",
            file=sys.stderr,
        )
        plan.path.unlink()
        return False
    return True


def _note_other_mujoco() -> None:
    """One line before a build under another MuJoCo than :data:`REFERENCE_MUJOCO`: its content will not hash
    as the README's table says (the build itself is valid)."""
    import mujoco

    if mujoco.__version__ != REFERENCE_MUJOCO:
        print(
            f"p3bench: mujoco {mujoco.__version__} is installed, not the {REFERENCE_MUJOCO} the suite pins: this "
            f"build will not reproduce the published hashes; pip install mujoco=={REFERENCE_MUJOCO} does.",
            file=sys.stderr,
        )


def build_dataset(
    reference: str | DatasetName,
    size: int | None = None,
    seed: int = 0,
    workers: int | None = None,
    force: bool = False,
) -> Path:
    """Build the dataset (unless already cached) and return its path.

    The file is written to a temporary name and renamed, so an interrupted build leaves no file in the
    cache and the rerun starts cleanly.
    """
    plan = plan_build(reference, size, seed)
    if not force and is_built(plan):
        return plan.path
    _note_other_mujoco()
    if plan.name.dataset_type == "medium-expert":
        parts = [
            read_hdf5(build_dataset(f"{plan.name.env}-{level}", count, seed, workers, force))
            for level, (_, count) in zip(("medium", "expert"), plan.parts, strict=True)
        ]
    else:
        parts = collect_transitions(_collection_jobs(plan), workers=workers, description=f"build {plan.name}")
    dataset = OfflineDataset.concatenate(parts)
    task = plan.name.task
    dataset.metadata = {"max_episode_steps": MAX_EPISODE_STEPS}
    complete = dataset.complete_episode_mask()
    returns = dataset.episode_returns()[complete]
    checkpoint_scores = [entry["stochastic_score"] for entry, _ in plan.parts if entry is not None]
    dataset.metadata = {
        "name": str(plan.name),
        "env": task.name,
        "env_id": task.gym_id,
        "dataset_type": plan.name.dataset_type,
        "source": "built",
        "size": plan.size,
        "seed": seed,
        "generator_version": GENERATOR_VERSION,
        "behavior_policy": describe_behavior(plan),
        "behavior_policy_key": plan.policy_key,
        # the score of the policy that generated the data, measured on its own complete episodes
        "behavior_normalized_score": float(normalized_score(task, returns.mean()))
        if returns.size
        else float("nan"),
        "behavior_checkpoint_scores": checkpoint_scores,
        "num_episodes": dataset.num_episodes,
        "num_complete_episodes": int(complete.sum()),
        "max_episode_steps": MAX_EPISODE_STEPS,
        "content_hash": dataset.content_hash(),
        "p3bench_version": __version__,
        "package_versions": package_versions(),
        # a policy dataset's bits depend on the CPU's matrix kernels (README, "The 15 datasets"): say which
        "machine": machine_record(),
    }
    return write_hdf5(dataset, plan.path)

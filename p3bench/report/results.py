"""Stored run results for the report: ``run.json``, ``pool.json`` and ``evaluation.json`` of each run.

A run is found by path (a directory holding ``run.json``), by id under the report's runs directory
(``reports/runs/`` by default: the committed small result files), or by id under ``$P3BENCH_HOME/runs``.
Only stored results are read: the report never evaluates a policy.

Each run is labelled with its *variant*: the algorithm's display name, and for P3 the ablation of the paper's
Table 2 that its config expresses (``scalarization``, ``no StateNorm``, ``no RankShaping``,
``no ParetoExtension``, ``no BehaviorCloning``; see :class:`p3bench.p3.config.P3Config`), plus any other
hyperparameter that differs from the run's preset, so that a changed run is never averaged with P3 itself.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from p3bench import paths
from p3bench.common.files import read_json
from p3bench.errors import P3BenchError
from p3bench.runs import PREDATED_BEHAVIOUR, RUN_RECORD

EVALUATION_FILE = "evaluation.json"
POOL_FILE = "pool.json"
#: Written by ``p3bench fqe-tradeoff`` (:mod:`p3bench.evaluation.fqe_tradeoff`).
FQE_TRADEOFF_FILE = "fqe_tradeoff.json"
#: The learning curves' scores (:mod:`p3bench.evaluation.curves`).
CURVES_FILE = "curves.json"

#: Display names of the learners (the paper's spelling).
ALGORITHM_NAMES = {
    "p3": "P3",
    "scalarized": "P3",
    "mopo": "MOPO",
    "morel": "MOReL",
    "td3bc": "TD3+BC",
    "bc": "BC",
}
#: Column order of Table 1 after P3's columns; unknown learners follow, alphabetically.
BASELINE_ORDER = ("MOPO", "MOReL", "TD3+BC", "BC")
#: P3's ablation switches (Table 2, Appendix A.9) and the label of a run that turns each one off.
ABLATION_SWITCHES = {
    "state_normalization": "no StateNorm",
    "rank_shaping": "no RankShaping",
    "pareto_extension": "no ParetoExtension",
    "behavior_cloning": "no BehaviorCloning",
}
P3_ALGORITHMS = ("p3", "scalarized")
P3_OWN_VERSION = "P3: our version"
#: Config fields that record bookkeeping, not what the learner does.
#: Config fields that do not make a P3 run a variant of Table 2: how often it saves, its snapshots, and the
#: observation clip, which is a property of the model rollouts shown on every row (``Model rollouts``,
#: :func:`rollout_clip_label`), not one of the paper's ablations.
NEUTRAL_CONFIG_FIELDS = ("checkpoint_every", "snapshot_fractions", "clip_observations")


def transitions_label(size: float) -> str:
    """``1.0M``, ``200k``, ``500``: a transition (or step) count for people."""
    if abs(size) >= 1e6:
        return f"{size / 1e6:.1f}M"
    if abs(size) >= 1e4:
        return f"{size / 1e3:.0f}k"
    return f"{size:.0f}"


@dataclass(frozen=True)
class DatasetSetting:
    """What a row of the tables compares on: the same data, the same size and the same preset (budget).

    :param name: the dataset name (``hopper-random``, ``hopper-medium@d4rl``).
    :param size: transitions.
    :param preset: the run preset (``paper``, ``quick``).
    :param generator: the dataset generator version of locally built data (from the run record's
        ``dataset.generator_version``; 0 for imported data, ``None`` where the record has none). Runs on
        data of different generators are never pooled into one row.
    """

    name: str
    size: int
    preset: str
    generator: int | None = None

    @property
    def generator_label(self) -> str:
        """``generator 1`` for locally built data; empty for imported data or an unknown generator."""
        return f"generator {self.generator}" if self.generator else ""

    @property
    def label(self) -> str:
        """The row label of the tables: ``hopper-random (1.0M, paper, generator 1)``."""
        parts = [transitions_label(self.size), self.preset, self.generator_label]
        return f"{self.name} ({', '.join(part for part in parts if part)})"

    @property
    def slug(self) -> str:
        """A file-name part: ``hopper-random-n1000000-paper`` (generator 1, the first, has no suffix; later
        generators add ``-g2``, so figures of both stay apart)."""
        suffix = f"-g{self.generator}" if self.generator and self.generator > 1 else ""
        return f"{self.name.replace('@', '_at_')}-n{self.size}-{self.preset}{suffix}"

    @property
    def short_label(self) -> str:
        """The paper's Fig. 6 abbreviation (``Hop-r``), with the size."""
        env, _, kind = self.name.partition("@")[0].partition("-")
        env_short = {"halfcheetah": "HC", "hopper": "Hop", "walker2d": "W"}.get(env, env)
        kind_short = {
            "random": "r",
            "medium": "m",
            "medium-replay": "mr",
            "expert": "e",
            "medium-expert": "me",
        }
        source = self.name.partition("@")[2]
        return (
            f"{env_short}-{kind_short.get(kind, kind)}"
            + (f"@{source}" if source else "")
            + f" {transitions_label(self.size)}"
            + (f" g{self.generator}" if self.generator else "")
        )


@dataclass(frozen=True)
class RunResult:
    """One run's stored files.

    :param run_id: the run's directory name.
    :param record: ``run.json``.
    :param evaluation: ``evaluation.json`` (the main evaluation).
    :param pool: ``pool.json`` (``None`` when it was not kept).
    :param extra_evaluations: other ``evaluation*.json`` files beside it (e.g. another FQE config), by file
        name.
    :param fqe_tradeoff: ``fqe_tradeoff.json`` (FQE at several critic sizes and step counts), when present.
    :param curves: ``curves.json`` (the learning-curve snapshots' real scores), when present.
    """

    run_id: str
    record: dict[str, Any]
    evaluation: dict[str, Any]
    pool: dict[str, Any] | None
    extra_evaluations: dict[str, dict[str, Any]]
    fqe_tradeoff: dict[str, Any] | None = None
    curves: dict[str, Any] | None = None

    @property
    def algorithm(self) -> str:
        return str(self.record.get("algorithm", "unknown"))

    @property
    def seed(self) -> int:
        return int(self.record.get("seed", self.evaluation.get("seed", 0)))

    @property
    def dataset(self) -> dict[str, Any]:
        return self.record.get("dataset") or {}

    @property
    def setting(self) -> DatasetSetting:
        dataset = self.dataset
        size = dataset.get("size") or (self.evaluation.get("dataset") or {}).get("size") or 0
        generator = dataset.get("generator_version")
        return DatasetSetting(
            str(dataset.get("name")),
            int(size),
            str(self.record.get("preset", "?")),
            None if generator is None else int(generator),
        )

    @property
    def is_p3_family(self) -> bool:
        return self.algorithm in P3_ALGORITHMS

    @property
    def variant(self) -> str:
        """``P3: our version``, ``P3: scalarization``, ``P3: no StateNorm``, ``MOPO``, ..."""
        name = ALGORITHM_NAMES.get(self.algorithm, self.algorithm)
        if not self.is_p3_family:
            return name
        changes = p3_config_changes(self.record)
        return f"P3: {', '.join(changes)}" if changes else P3_OWN_VERSION

    @property
    def pool_entries(self) -> list[dict[str, Any]]:
        return (self.pool or {}).get("entries", [])

    @property
    def policy_scores(self) -> list[float]:
        """Every policy's mean real normalized score, in pool order."""
        return [float(policy["score_mean"]) for policy in self.evaluation.get("policies", [])]


#: The learners whose candidates come from model rollouts (the observation clip applies to them).
MODEL_ROLLOUT_ALGORITHMS = ("p3", "scalarized", "mopo", "morel")


def rollout_clip_label(result: RunResult) -> str | None:
    """Whether a run's model rollouts clipped predicted joint velocities as the environment does: ``clipped``,
    ``unclipped`` (``clip_observations`` false, or a record from before the clip existed: it ran without), or
    ``None`` where the question does not arise (a model-free learner, or a task that clips nothing)."""
    from p3bench.data.names import parse_dataset_name
    from p3bench.dynamics.termination import inert_fields

    if result.algorithm not in MODEL_ROLLOUT_ALGORITHMS:
        return None
    try:
        env = parse_dataset_name(str(result.dataset.get("name"))).env
    except P3BenchError:
        return None
    if "clip_observations" in inert_fields(env):
        return None
    config = result.record.get("config") or {}
    return (
        "clipped" if config.get("clip_observations", PREDATED_BEHAVIOUR["clip_observations"]) else "unclipped"
    )


def p3_config_changes(record: dict[str, Any]) -> list[str]:
    """What a P3-family run changes with respect to P3 at its preset, as Table 2 labels, sorted.

    The reference is :func:`p3bench.p3.config.p3_config` of the run's environment and preset; a field the
    reference does not know (a config written by a newer version) counts as a change only when it is an
    ablation switch turned off.
    """
    from p3bench.data.names import parse_dataset_name
    from p3bench.p3.config import p3_config

    config = record.get("config") or {}
    changes: list[str] = []
    if record.get("algorithm") == "scalarized" or config.get("scalarization"):
        changes.append("scalarization")
        # A.9's pool is the n final policies; a denser one (every run before session 29) is another variant
        pool = config.get("scalarization_pool", PREDATED_BEHAVIOUR["scalarization_pool"])
        if pool != "final":
            changes.append(f"{pool} pool")
    for field, label in ABLATION_SWITCHES.items():
        if config.get(field) is False:
            changes.append(label)
    if config.get("extension_start", "from-pareto-policy") != "from-pareto-policy":
        changes.append(f"{config['extension_start']} extension")
    try:
        env = parse_dataset_name(str((record.get("dataset") or {}).get("name"))).env
        reference = p3_config(env, str(record.get("preset"))).as_dict()
    except P3BenchError:
        reference = {}
    handled = {
        "scalarization",
        "scalarization_pool",
        "extension_start",
        *ABLATION_SWITCHES,
        *NEUTRAL_CONFIG_FIELDS,
    }
    for field in sorted(set(config) & set(reference) - handled):
        if config[field] != reference[field]:
            changes.append(f"{field}={_compact(config[field])}")
    return sorted(changes)


def _compact(value: Any) -> str:
    if isinstance(value, list):
        return "(" + ", ".join(_compact(item) for item in value) + ")"
    return f"{value:g}" if isinstance(value, float) else str(value)


def default_runs_dir() -> Path:
    """``reports/runs`` of the working directory: the committed result files."""
    return Path("reports") / "runs"


def resolve_result_directory(reference: str, runs_dir: Path) -> Path:
    """A run directory by path, by id under ``runs_dir``, or by id under ``$P3BENCH_HOME/runs``."""
    candidates = [Path(reference), runs_dir / reference, paths.runs_dir() / reference]
    for candidate in candidates:
        if (candidate / RUN_RECORD).exists():
            return candidate
    known = sorted(
        {
            directory.name
            for root in (runs_dir, paths.runs_dir())
            if root.is_dir()
            for directory in root.iterdir()
            if (directory / RUN_RECORD).exists()
        }
    )
    raise P3BenchError(
        f"No run '{reference}' (looked for {RUN_RECORD} in {', '.join(str(path) for path in candidates)}).",
        "pass a run directory, or a run id under --runs-dir or $P3BENCH_HOME/runs"
        + (f", e.g. {known[0]}" if known else "")
        + ".",
    )


def load_result(directory: Path) -> RunResult:
    """Read one run's files.

    :raises P3BenchError: when the run has no ``evaluation.json`` (it was not evaluated).
    """
    if not (directory / EVALUATION_FILE).exists():
        raise P3BenchError(
            f"Run {directory.name} has no {EVALUATION_FILE}: it was not evaluated.",
            f"evaluate it with 'p3bench eval {directory}', then regenerate the report.",
        )
    try:
        record = read_json(directory / RUN_RECORD)
        evaluation = read_json(directory / EVALUATION_FILE)
        pool = read_json(directory / POOL_FILE) if (directory / POOL_FILE).exists() else None
        extra = {
            path.name: read_json(path)
            for path in sorted(directory.glob("evaluation*.json"))
            if path.name != EVALUATION_FILE
        }
        tradeoff = (
            read_json(directory / FQE_TRADEOFF_FILE) if (directory / FQE_TRADEOFF_FILE).exists() else None
        )
        curves = read_json(directory / CURVES_FILE) if (directory / CURVES_FILE).exists() else None
    except json.JSONDecodeError as error:
        raise P3BenchError(
            f"A result file of run {directory.name} is not valid JSON ({error}).",
            "restore it from git, or evaluate the run again with 'p3bench eval'.",
        ) from error
    return RunResult(directory.name, record, evaluation, pool, extra, tradeoff, curves)


def collect_results(
    references: Sequence[str], runs_dir: Path | None = None
) -> tuple[list[RunResult], list[str]]:
    """The runs to report on, sorted by run id, and notes on runs that were skipped.

    :param references: run ids or directories; empty: every run under ``runs_dir`` (runs without an
        evaluation are skipped, with a note).
    :param runs_dir: the directory of stored runs (default :func:`default_runs_dir`).
    :raises P3BenchError: for an unknown or unevaluated run named explicitly, or when nothing is left.
    """
    runs_dir = runs_dir or default_runs_dir()
    notes: list[str] = []
    if references:
        results = [load_result(resolve_result_directory(reference, runs_dir)) for reference in references]
    else:
        if not runs_dir.is_dir():
            raise P3BenchError(
                f"There is no runs directory {runs_dir}.",
                "run 'p3bench report' from the repository root, or pass --runs-dir DIR or run ids.",
            )
        results = []
        for directory in sorted(runs_dir.iterdir()):
            if not (directory / RUN_RECORD).exists():
                continue
            if not (directory / EVALUATION_FILE).exists():
                notes.append(
                    f"skipped {directory.name}: no {EVALUATION_FILE} (run 'p3bench eval {directory}')"
                )
                continue
            results.append(load_result(directory))
    if not results:
        raise P3BenchError(
            f"No evaluated run under {runs_dir}.",
            "evaluate runs with 'p3bench eval RUN' and copy their run.json, pool.json and evaluation.json there.",
        )
    identifiers = [result.run_id for result in results]
    duplicates = sorted({identifier for identifier in identifiers if identifiers.count(identifier) > 1})
    if duplicates:
        raise P3BenchError(
            f"Run id(s) {', '.join(duplicates)} were given more than once.", "name each run once."
        )
    return sorted(results, key=lambda result: result.run_id), notes

"""Tables 1 and 2 of the paper (and an FQE compute table) from stored evaluations, as Markdown, CSV and LaTeX.

Table 1 (paper Table 1) compares learners per dataset setting under one protocol (issue 16): every method is a
set of candidates (P3: its pool; a baseline: its config grid, or the one config of a run of the old protocol;
BC: one policy), and every method is shown under the same rules: the *offline pick* (the argmax of FQE's
estimate, 0 real steps: the headline), the *held-out* online pick (chosen on the first K episodes of every
candidate, reported on the other E - K, with its real-step cost), the *published default* config alone (a
baseline's; P3 has none), and the *oracle best-of-pool* (online selection, the paper's protocol, reported on the
very episodes that chose it: labelled, not a deployable choice). Every row states its candidates, the wall-clock
budget of each candidate and whether it matched P3's, and the updates made against the published count.

Table 2 (paper Table 2) compares P3 with its ablations (see :mod:`p3bench.report.results`), each with the
held-out and the oracle score.

Every row carries its provenance: where the data came from (locally built, with its generator version, or
imported), the behaviour policy's score, the preset and the budget (updates, model steps, real steps spent
learning and selecting, wall time), and the runs it averages. The tables are tidy (one row per setting,
method and selection) so that the CSV is directly usable; the Markdown file adds the paper's matrix layout on
top. All output is deterministic: sorted orders, fixed float formats, no dates.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from p3bench.baselines import needs_model
from p3bench.baselines.config import CONFIG_CLASSES, GRID_FIELDS, default_candidate, published_updates
from p3bench.common.clock import CONTENDED_SHARE, core_share
from p3bench.errors import P3BenchError
from p3bench.evaluation.estimators import canonical_spec
from p3bench.report.results import (
    ALGORITHM_NAMES,
    BASELINE_ORDER,
    P3_OWN_VERSION,
    DatasetSetting,
    RunResult,
    rollout_clip_label,
    transitions_label,
)
from p3bench.report.statistics import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CONFIDENCE, Spread, summarize

OFFLINE = "offline pick (FQE)"
HELD_OUT = "held-out"
DEFAULT_CONFIG = "published default"
ORACLE = "oracle best-of-pool"
#: Where each selection rule's record lives in ``evaluation.json``'s ``selections``.
SELECTION_KEYS = {OFFLINE: "fqe", HELD_OUT: "held_out", ORACLE: "online"}
SELECTION_ORDER = (OFFLINE, HELD_OUT, DEFAULT_CONFIG, ORACLE)
#: An evaluation's further offline estimators (``eval --estimators``) store their picks as ``offline:<spec>``;
#: each is a rule of its own, ``offline pick (<spec>)``, shown after FQE's.
ESTIMATOR_PREFIX = "offline:"


def estimator_selection(spec: str) -> str:
    """The rule label of the 0-real-step pick of the estimator ``spec`` (``offline pick (lstdq-quick)``)."""
    return f"offline pick ({spec})"


def _estimator_keys(result: RunResult) -> dict[str, str]:
    """Each further estimator's rule label -> its key in ``selections``. The label is the estimate's canonical
    spec (:func:`~p3bench.evaluation.estimators.canonical_spec`) from its stored config, so that two runs'
    rows share a label only when they computed the same thing (a model estimate stored before the observation
    clip is ``...,clip_observations=false`` on hopper and walker2d, whatever spec it was asked for by)."""
    evaluation = result.evaluation
    stored = evaluation.get("offline") or {}
    labels: dict[str, str] = {}
    for key in evaluation.get("selections") or {}:
        if key.startswith(ESTIMATOR_PREFIX):
            spec = key[len(ESTIMATOR_PREFIX) :]
            config = (stored.get(spec) or {}).get("config")
            label = canonical_spec(spec, config, evaluation.get("env"))
            labels.setdefault(estimator_selection(label), key)
    return labels


def selection_key(selection: str, result: RunResult | None = None) -> str:
    """Where ``selection``'s record lives in ``evaluation.json``'s ``selections`` (a further estimator's: in
    ``result``'s evaluation, by its label)."""
    if selection in SELECTION_KEYS:
        return SELECTION_KEYS[selection]
    if result is not None and selection in (keys := _estimator_keys(result)):
        return keys[selection]
    if selection.startswith("offline pick (") and selection.endswith(")"):
        return ESTIMATOR_PREFIX + selection[len("offline pick (") : -1]
    raise KeyError(selection)


def selection_rank(selection: str) -> tuple[int, str]:
    """Rule order: FQE's offline pick, the other estimators' (by name), held-out, published default, oracle."""
    if selection in SELECTION_ORDER:
        position = SELECTION_ORDER.index(selection)
        return (2 * position + (0 if position == 0 else 1), "")
    return (1, selection)


def estimator_selections(result: RunResult) -> list[str]:
    """The rule labels of the further offline estimators a run's evaluation holds, by name."""
    return sorted(_estimator_keys(result))


#: The matrices of Table 1's Markdown, one per rule, the headline first.
SELECTION_TITLES = {
    OFFLINE: "Offline pick (FQE, 0 real steps to select): the headline",
    HELD_OUT: "Held-out online pick (chosen on K episodes per candidate, reported on fresh episodes)",
    DEFAULT_CONFIG: "Published-default config alone (no selection)",
    ORACLE: "Oracle best-of-pool (online selection reported on its own episodes: biased upwards, not a pick)",
}
#: Table 2's row order: the paper's, then any other variant alphabetically, P3 itself last.
ABLATION_ORDER = (
    "P3: scalarization",
    "P3: no StateNorm",
    "P3: no RankShaping",
    "P3: no ParetoExtension",
    "P3: no BehaviorCloning",
)
MISSING = "–"

SCORE_CAPTION = (
    "D4RL normalized score (x100) in the real environment, mean ± std: over seeds where a cell has more than one "
    "seed, else over the selected policy's report episodes (population std, ddof 0). "
    f"{CONFIDENCE:.0%} CI: percentile bootstrap of the mean, {BOOTSTRAP_RESAMPLES:,} resamples with replacement "
    f"(numpy default_rng({BOOTSTRAP_SEED})), over the same values; 'n' and 'over' say which. "
    "Every method is a set of candidates chosen by the same rules. Offline pick (FQE, the headline): the argmax "
    "of the FQE estimate, reported on all E episodes, 0 real steps to select. Held-out: chosen on the first K "
    "episodes of every candidate, reported on the other E - K. Published default: the baseline's default config "
    "alone, reported on all E episodes (P3 has none; MOReL publishes no single pessimism, so its default is "
    "this suite's middle value). Oracle best-of-pool: online selection (the paper's "
    "protocol), reported on the episodes that chose it (biased upwards; not a deployable pick). A single "
    "candidate (BC) needs no choice: every rule gives its one policy, reported on all E episodes at 0 real "
    "steps to select. "
    "Real steps to select: real-environment steps the selection rule spends; learning real steps: those the "
    "learner spent (0 offline). Candidates: P3's pool, a baseline's config grid, or the single config of a run "
    "of the old protocol (one config, its wall clock the whole run's). Budget / candidate: each candidate's "
    "wall-clock limit (compute-matched xN: N times P3's learner wall clock on the same data and seed; a grid "
    "of 3 at x1 costs 3 P3 runs). Updates / candidate: the mean updates a candidate made, against the published "
    "count (P3: its T against Table 4's). Learner / model: the run's wall time in minutes learning (all its "
    "candidates), and training (or, cached, loading) its dynamics model (– for a model-free learner). Model training: the ensemble's epochs "
    "and what stopped it (early stop: the paper's rule; capped: an epoch or minute cap, so not trained to "
    "convergence); its elites' holdout MSE (standardized units) and Spearman(u, error) on its holdout (– for a "
    "model-free learner). Offline selector: the estimator behind a 0-real-step pick, its config and its wall "
    "seconds for the whole pool. Wall vs P3: each candidate's wall time "
    "against P3's learner on the same data and seed: matched (every candidate at least P3's), finished its "
    "updates first (stopped by its own update budget in less time) or unmatched (its share of P3's)."
)
TABLE_1_TITLE = "Table 1: results on the benchmark datasets (paper Table 1)"
TABLE_2_TITLE = "Table 2: ablation study of P3 (paper Table 2)"
FQE_TITLE = "FQE compute against rank correlation (paper Fig. 6, Appendix A.7)"


@dataclass(frozen=True)
class SelectedScore:
    """One run's reported score under one selection rule.

    :param selection: :data:`HELD_OUT`, :data:`ORACLE`, :data:`FQE` or :data:`SINGLE_POLICY`.
    :param policy: the chosen policy's index in the pool.
    :param score: its mean normalized score over the report episodes.
    :param episode_scores: its normalized score on each report episode.
    :param selection_real_steps: real steps spent to choose it.
    """

    selection: str
    policy: int
    score: float
    episode_scores: list[float]
    selection_real_steps: int


def selected_score(result: RunResult, selection: str) -> SelectedScore | None:
    """The score a run reports under ``selection``; ``None`` when its evaluation lacks that rule, or (for
    :data:`DEFAULT_CONFIG`) its pool lacks the published-default config.

    :data:`DEFAULT_CONFIG` is the candidate :func:`~p3bench.baselines.config.default_candidate` finds, reported
    on every episode at no selection cost.
    """
    evaluation = result.evaluation
    selections = evaluation.get("selections") or {}
    if selection == DEFAULT_CONFIG:
        index = default_candidate(result.algorithm, str(result.dataset.get("name")), result.pool_entries)
        if index is None or index >= len(evaluation.get("policies", [])):
            return None
        policy = evaluation["policies"][index]
        return SelectedScore(DEFAULT_CONFIG, index, float(policy["score_mean"]), list(policy["scores"]), 0)
    chosen = selections.get(selection_key(selection, result))
    if chosen is None:
        return None
    scores = evaluation["policies"][chosen["policy"]]["scores"]
    return SelectedScore(
        selection,
        int(chosen["policy"]),
        float(chosen["score_mean"]),
        [float(scores[episode]) for episode in chosen["report_episodes"]],
        int(chosen["selection_real_steps"]),
    )


@dataclass(frozen=True)
class TableRow:
    """One row: a method under one selection rule on one dataset setting, over its runs (seeds)."""

    setting: DatasetSetting
    method: str
    selection: str
    spread: Spread
    runs: tuple[RunResult, ...]
    scores: tuple[SelectedScore, ...]
    #: the learner's wall time against P3's on the same setting and seed (see :func:`wall_budget_label`)
    wall_budget: str = MISSING

    @property
    def column_label(self) -> str:
        """The column of the matrix layout: ``P3 (held-out)``, ``MOPO (offline pick (FQE))``."""
        return f"{self.method} ({self.selection})"


def method_sort_key(method: str) -> tuple[int, str]:
    if method == "P3":
        return (0, method)
    if method in BASELINE_ORDER:
        return (1 + BASELINE_ORDER.index(method), method)
    return (1 + len(BASELINE_ORDER), method)


def variant_sort_key(variant: str) -> tuple[int, str]:
    if variant in ABLATION_ORDER:
        return (ABLATION_ORDER.index(variant), variant)
    if variant == P3_OWN_VERSION:
        return (len(ABLATION_ORDER) + 1, variant)
    return (len(ABLATION_ORDER), variant)


def setting_sort_key(setting: DatasetSetting) -> tuple[str, int, str, int]:
    return (setting.name, setting.size, setting.preset, setting.generator or 0)


def _build_rows(
    results: Sequence[RunResult],
    cells: Callable[[RunResult], list[tuple[str, str]]],
    method_rank: Callable[[str], tuple[int, str]],
) -> list[TableRow]:
    """Group every run's ``(method, selection)`` cells by setting and summarize each group."""
    groups: dict[tuple[DatasetSetting, str, str], list[tuple[RunResult, SelectedScore]]] = {}
    for result in results:
        for method, selection in cells(result):
            score = selected_score(result, selection)
            if score is not None:
                groups.setdefault((result.setting, method, selection), []).append((result, score))
    references = {
        (result.setting, result.seed): result for result in results if result.variant == P3_OWN_VERSION
    }
    rows = []
    for (setting, method, selection), members in groups.items():
        members = sorted(members, key=lambda member: (member[0].seed, member[0].run_id))
        seeds = [run.seed for run, _ in members]
        if len(set(seeds)) < len(seeds):  # a spread over "seeds" would count one seed twice
            twice = sorted(run.run_id for run, _ in members if seeds.count(run.seed) > 1)
            raise P3BenchError(
                f"{method} on {setting.label} has two runs of one seed ({', '.join(twice)}), which a row "
                "would average as if they were seeds.",
                "move one of them out of the runs directory (e.g. a run of an older protocol into an archive "
                "folder), or report them from separate directories.",
            )
        wall_budget = _joined(
            [wall_budget_label(run, references.get((setting, run.seed))) for run, _ in members]
        )
        if len(members) > 1:
            spread = summarize([score.score for _, score in members], "seeds")
        else:
            spread = summarize(members[0][1].episode_scores, "episodes")
        rows.append(
            TableRow(
                setting,
                method,
                selection,
                spread,
                tuple(run for run, _ in members),
                tuple(score for _, score in members),
                wall_budget,
            )
        )
    return sorted(
        rows,
        key=lambda row: (
            setting_sort_key(row.setting),
            method_rank(row.method),
            selection_rank(row.selection),
        ),
    )


def table_1_rows(results: Sequence[RunResult]) -> list[TableRow]:
    """Table 1: P3 and every baseline under the same rules (offline pick, held-out, published default for a
    baseline, oracle best-of-pool), per dataset setting."""

    def cells(result: RunResult) -> list[tuple[str, str]]:
        estimators = estimator_selections(result)
        if result.variant == P3_OWN_VERSION:
            return [("P3", selection) for selection in (OFFLINE, *estimators, HELD_OUT, ORACLE)]
        if result.is_p3_family:  # ablations belong to Table 2
            return []
        name = ALGORITHM_NAMES.get(result.algorithm, result.algorithm)
        return [(name, selection) for selection in (OFFLINE, *estimators, *SELECTION_ORDER[1:])]

    return _build_rows(results, cells, method_sort_key)


def table_2_rows(results: Sequence[RunResult]) -> list[TableRow]:
    """Table 2: P3 and its ablation variants, held-out and oracle best-of-pool, per dataset setting."""

    def cells(result: RunResult) -> list[tuple[str, str]]:
        if not result.is_p3_family:
            return []
        return [(result.variant, HELD_OUT), (result.variant, ORACLE)]

    return _build_rows(results, cells, variant_sort_key)


# ------------------------------------------------------------------------------------------------ provenance
def _budget_value(record: dict[str, Any], *keys: str) -> float | None:
    budget = record.get("budget") or {}
    for key in keys:
        if budget.get(key) is not None:
            return float(budget[key])
    return None


def _minutes(record: dict[str, Any], key: str) -> float | None:
    seconds = _budget_value(record, key)
    return None if seconds is None else seconds / 60.0


#: :func:`wall_budget_label`'s verdicts.
WALL_REFERENCE, WALL_MATCHED, WALL_FINISHED_FIRST, WALL_NO_REFERENCE = (
    "reference",
    "matched",
    "finished its updates first",
    "no P3 run",
)


def wall_budget_label(result: RunResult, reference: RunResult | None) -> str:
    """Issue #7's fairness rule, per candidate (issue 16): does every candidate of a run get at least P3's
    wall-clock budget on the same data and seed?

    Learner time only: a shared, cached dynamics model is trained once for all of them. ``matched``: every
    candidate had at least P3's learner time; ``finished its updates first``: stopped by its own (published)
    update budget in less; else ``unmatched (N% of P3)`` for the shortest candidate. P3's own run
    (``reference``) says ``P3 (reference)``. Seconds are not work: where the two records' one-thread GEMM speed
    differs by more than 1.5x (the machine's load at their start, or another CPU), the label adds the ratio,
    e.g. ``matched; GEMM x0.45 of P3's``, so that a reader can see a second of one run buy less than the other's.
    """
    if result.variant == P3_OWN_VERSION:
        return WALL_REFERENCE + contention_note(result)
    walls = candidate_walls(result)
    reference_seconds = None if reference is None else _budget_value(reference.record, "learner_wall_seconds")
    if reference_seconds is None or not walls:
        return WALL_NO_REFERENCE
    own = min(walls)  # issue 16: every candidate gets at least P3's wall clock
    budget = result.record.get("budget") or {}
    stopped = budget.get("stopped_by_policy") or [budget.get("stopped_by")]
    if own >= reference_seconds:
        label = WALL_MATCHED
    elif all(stop == "updates" for stop in stopped):
        label = WALL_FINISHED_FIRST
    else:
        label = f"unmatched ({own / reference_seconds:.0%} of P3)"
    speeds = [(run.record.get("machine") or {}).get("gemm_gflops_1_thread") for run in (result, reference)]
    if all(speeds) and not 1 / 1.5 <= speeds[0] / speeds[1] <= 1.5:
        label += f"; GEMM x{speeds[0] / speeds[1]:.2f} of P3's"
    return label + contention_note(result)


def contention_note(result: RunResult) -> str:
    """``; core share 0.67`` where a one-thread CPU learner's least-served candidate had less than
    :data:`~p3bench.common.clock.CONTENDED_SHARE` of a core over its wall clock (CPU seconds per wall second: it
    shared its core with other work, or was paused), else nothing; also nothing for records without CPU seconds
    (before session 37) or runs on an accelerator or with more than one torch thread, where the share says
    nothing about contention."""
    record = result.record
    if str(record.get("device", "cpu")) != "cpu" or record.get("torch_threads") not in (None, 1):
        return ""
    budget = record.get("budget") or {}
    cpus, walls = budget.get("cpu_seconds_by_policy"), budget.get("wall_seconds_by_policy")
    if cpus and walls and len(cpus) == len(walls):  # per candidate
        pairs = list(zip(cpus, walls, strict=True))
    else:  # one learner (P3, BC): the run's
        pairs = [(budget.get("learner_cpu_seconds"), budget.get("learner_wall_seconds"))]
    shares = [share for share in (core_share(cpu, wall) for cpu, wall in pairs) if share is not None]
    if not shares or min(shares) >= CONTENDED_SHARE:
        return ""
    return f"; core share {min(shares):.2f}"


def candidate_walls(result: RunResult) -> list[float]:
    """Each candidate's learner wall seconds: the record's ``wall_seconds_by_policy``, else the pool entries'
    ``wall_seconds`` (records written before the fair protocol), else the run's (a single-policy run)."""
    budget = result.record.get("budget") or {}
    walls = budget.get("wall_seconds_by_policy")
    if walls is None:
        entries = [entry.get("wall_seconds") for entry in result.pool_entries]
        walls = entries if entries and None not in entries else None
    if walls is None:
        run = _budget_value(result.record, "learner_wall_seconds")
        walls = [] if run is None else [run]
    return [float(wall) for wall in walls]


def _mean_or_none(values: list[float | None]) -> float | None:
    known = [value for value in values if value is not None]
    return float(np.mean(known)) if known else None


def _joined(values: list[Any]) -> str:
    unique = sorted({MISSING if value is None else str(value) for value in values})
    return "/".join(unique)


def _data_source(dataset: dict[str, Any]) -> str:
    source = dataset.get("source")
    if source == "built":
        return "local"
    return f"imported ({source})" if source else MISSING


def protocol_label(result: RunResult) -> str:
    """How a run's candidates were made: P3's pool; a baseline's candidates with per-candidate or whole-run
    budgets; or, for records written before the fair protocol (no ``budget_scope``), the old protocol."""
    if result.is_p3_family:
        return "pool (Algorithm 1)"
    config = result.record.get("config") or {}
    several = len(result.evaluation.get("policies", [])) > 1
    if "budget_scope" not in config:
        return "old protocol: sweep, whole-run budget" if several else "old protocol: single config"
    if config["budget_scope"] == "candidate":
        return "candidates, per-candidate budget"
    return "candidates, whole-run budget" if several else "single config"


def candidates_label(result: RunResult) -> str:
    """``pool of 250``, ``4: lambda 0.1, 0.3, 0.5, 2.5``, ``1: one policy``."""
    count = len(result.evaluation.get("policies", []))
    if result.is_p3_family:
        return f"pool of {count}"
    key = GRID_FIELDS.get(result.algorithm, (None, None))[1]
    values = [entry.get(key) for entry in result.pool_entries] if key else []
    if not values or None in values:
        return f"{count}: one policy" if count == 1 else str(count)
    return f"{count}: {key} " + ", ".join(f"{float(value):g}" for value in values)


def candidate_budget(result: RunResult) -> tuple[float | None, str]:
    """Each candidate's wall-clock budget in minutes (``None``: none, or P3, whose budget is its updates) and
    how it was set: ``20.1 min (x1 P3)`` (compute-matched), ``20 min for the run (shared by 3)`` (the old rule)."""
    if result.is_p3_family:
        return None, "its T (updates)"
    config = result.record.get("config") or {}
    budget = result.record.get("budget") or {}
    count = max(len(result.evaluation.get("policies", [])), 1)
    minutes = [value for value in budget.get("budget_minutes_by_policy") or [] if value is not None]
    if config.get("budget_scope") == "candidate" and minutes:
        mean = float(np.mean(minutes))
        multiple = config.get("budget_p3_multiple")
        return mean, f"{mean:.1f} min" + (f" (x{multiple:g} P3)" if multiple else "")
    if config.get("budget_minutes"):
        total = float(config["budget_minutes"])
        shared = f" (shared by {count})" if count > 1 else ""
        return total / count, f"{total:g} min for the run{shared}"
    return None, "updates only"


def candidate_updates(result: RunResult) -> tuple[float | None, float | None]:
    """A candidate's mean updates and the published count: a baseline's mean ``updates_by_policy`` against
    :func:`~p3bench.baselines.config.published_updates`; P3's T against Table 4's (the paper preset's)."""
    from p3bench.data.names import parse_dataset_name
    from p3bench.p3.config import p3_config

    budget = result.record.get("budget") or {}
    if result.is_p3_family:
        try:
            env = parse_dataset_name(str(result.dataset.get("name"))).env
        except P3BenchError:  # a record without a known dataset name: no published count to state
            return _budget_value(result.record, "total_updates"), None
        return _budget_value(result.record, "total_updates"), float(p3_config(env, "paper").total_updates)
    made = budget.get("updates_by_policy")
    mean = float(np.mean(made)) if made else _budget_value(result.record, "total_updates")
    published = budget.get("published_updates")
    if published is None and result.algorithm in CONFIG_CLASSES:
        published = published_updates(result.algorithm)
    return mean, None if published is None else float(published)


def model_training_label(model: dict[str, Any] | None) -> str | None:
    """``107 ep, early stop``, ``70 ep, capped`` (``, bfloat16`` for a mixed-precision training): how the run's
    dynamics model was trained (issue 16, item 5: a reader must see which rows stand on a model trained to the
    paper's early stopping); ``None`` for a model-free learner."""
    if not model or model.get("epochs") is None:
        return None
    stopped = {"early_stopping": "early stop", "max_epochs": "capped", "max_minutes": "capped (min)"}
    label = f"{model['epochs']} ep, {stopped.get(model.get('stopped_by'), str(model.get('stopped_by')))}"
    precision = (model.get("config") or {}).get("training_precision", "float32")
    return label if precision == "float32" else f"{label}, {precision}"


def _learners_model(record: dict[str, Any]) -> dict[str, Any] | None:
    """The dynamics model a run's results stand on: its record's ``model``, except for a model-free learner
    (TD3+BC, BC), whose record may name the cell's model (a sweep's chain loads it for P3) that it never used."""
    return record.get("model") if needs_model(str(record.get("algorithm"))) else None


def _elite_holdout_mse(model: dict[str, Any] | None) -> float | None:
    if not model or not model.get("holdout_mse"):
        return None
    elites = len(model.get("elites") or []) or len(model["holdout_mse"])
    return float(np.mean(model["holdout_mse"][:elites]))


def selector_label(result: RunResult, selection: str) -> str | None:
    """The offline estimator behind a 0-real-step pick, its preset and its compute: ``FQE 64x64, 1000 steps,
    96 s``, ``lstdq-quick, 86 s`` (issue 14, item 4); ``None`` for the rules that spend real steps."""
    evaluation = result.evaluation
    walls = evaluation.get("wall_seconds") or {}
    if selection == OFFLINE:
        fqe = evaluation.get("fqe") or {}
        config = fqe.get("config") or {}
        if not config:
            return "FQE"
        sizes = "x".join(str(size) for size in config.get("hidden_sizes", []))
        wall = fqe.get("wall_seconds", walls.get("fqe"))
        return f"FQE {sizes}, {config.get('steps')} steps" + (f", {wall:.0f} s" if wall is not None else "")
    if selection in SELECTION_KEYS or selection == DEFAULT_CONFIG:
        return None
    key = selection_key(selection, result)
    wall = walls.get(key)
    label = selection[len("offline pick (") : -1]
    return label + (f", {wall:.0f} s" if wall is not None else "")


def provenance(row: TableRow) -> dict[str, Any]:
    """The row's provenance and budget, averaged over its runs (numbers) or joined (labels)."""
    records = [run.record for run in row.runs]
    datasets = [run.dataset for run in row.runs]
    budgets = [candidate_budget(run) for run in row.runs]
    updates = [candidate_updates(run) for run in row.runs]
    return {
        "protocol": _joined([protocol_label(run) for run in row.runs]),
        "candidates": _joined([candidates_label(run) for run in row.runs]),
        "budget_per_candidate": _joined([label for _, label in budgets]),
        "budget_minutes_per_candidate": _mean_or_none([minutes for minutes, _ in budgets]),
        "updates_per_candidate": _mean_or_none([made for made, _ in updates]),
        "published_updates": _mean_or_none([published for _, published in updates]),
        "seeds": ",".join(str(run.seed) for run in row.runs),
        "runs": ",".join(run.run_id for run in row.runs),
        "data": _joined([_data_source(dataset) for dataset in datasets]),
        "generator": _joined([dataset.get("generator_version") for dataset in datasets]),
        "behavior_score": _mean_or_none([dataset.get("behavior_normalized_score") for dataset in datasets]),
        "selection_real_steps": float(np.mean([score.selection_real_steps for score in row.scores])),
        "updates": _mean_or_none([_budget_value(record, "total_updates", "updates") for record in records]),
        "model_steps": _mean_or_none([_budget_value(record, "model_steps") for record in records]),
        "learning_real_steps": _mean_or_none([_budget_value(record, "real_steps") for record in records]),
        "learner_minutes": _mean_or_none([_minutes(record, "learner_wall_seconds") for record in records]),
        "model_minutes": _mean_or_none(
            [
                _minutes(record, "model_wall_seconds")
                for record in records
                if needs_model(str(record.get("algorithm")))
            ]
        ),
        "selector": _joined([selector_label(run, row.selection) for run in row.runs]),
        "model_training": _joined([model_training_label(_learners_model(record)) for record in records]),
        "model_rollouts": _joined([rollout_clip_label(run) or MISSING for run in row.runs]),
        "model_holdout_mse": _mean_or_none(
            [_elite_holdout_mse(_learners_model(record)) for record in records]
        ),
        "model_u_error_spearman": _mean_or_none(
            [(_learners_model(record) or {}).get("uncertainty_error_spearman") for record in records]
        ),
    }


# -------------------------------------------------------------------------------------------------- formats
def _fixed(value: float | None, digits: int = 1) -> str:
    return MISSING if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def _count(value: float | None) -> str:
    """``54.7M``, ``741k``, ``200``: a budget count for people (the CSV keeps the exact number)."""
    return MISSING if value is None else transitions_label(value)


def _exact(value: float | None) -> str:
    if value is None:
        return ""
    return f"{value:.0f}" if float(value).is_integer() else f"{value:.4f}"


DISPLAY_COLUMNS = (
    "Dataset",
    "Transitions",
    "Preset",
    "Method",
    "Selection",
    "Score",
    "95% CI",
    "n",
    "over",
    "Real steps to select",
    "Offline selector (compute)",
    "Seeds",
    "Protocol",
    "Candidates",
    "Budget / candidate",
    "Updates / candidate",
    "Data",
    "Generator",
    "Behaviour score",
    "Updates",
    "Model steps",
    "Learning real steps",
    "Learner (min)",
    "Model (min)",
    "Model training",
    "Model rollouts",
    "Model holdout MSE",
    "Spearman(u, error)",
    "Wall vs P3",
)


def _updates_label(made: float | None, published: float | None) -> str:
    """``41k of 3.0M (1.4%)``: the updates a candidate made against the published count."""
    if made is None:
        return MISSING
    if not published:
        return _count(made)
    return f"{_count(made)} of {_count(published)} ({made / published:.1%})"


def display_record(row: TableRow) -> dict[str, str]:
    """A row as people read it (Markdown and LaTeX): rounded scores, budget counts in k / M."""
    info = provenance(row)
    spread = row.spread
    return dict(
        zip(
            DISPLAY_COLUMNS,
            (
                row.setting.name,
                _count(row.setting.size),
                row.setting.preset,
                row.method,
                row.selection,
                f"{_fixed(spread.mean)} ± {_fixed(spread.std)}",
                f"[{_fixed(spread.ci_low)}, {_fixed(spread.ci_high)}]",
                str(spread.count),
                spread.over,
                _count(info["selection_real_steps"]),
                info["selector"],
                info["seeds"],
                info["protocol"],
                info["candidates"],
                info["budget_per_candidate"],
                _updates_label(info["updates_per_candidate"], info["published_updates"]),
                info["data"],
                info["generator"],
                _fixed(info["behavior_score"]),
                _count(info["updates"]),
                _count(info["model_steps"]),
                _count(info["learning_real_steps"]),
                _fixed(info["learner_minutes"]),
                _fixed(info["model_minutes"]),
                info["model_training"],
                info["model_rollouts"],
                _fixed(info["model_holdout_mse"], 4),
                _fixed(info["model_u_error_spearman"], 2),
                row.wall_budget,
            ),
            strict=True,
        )
    )


def csv_record(row: TableRow) -> dict[str, str]:
    """A row for machines: exact counts, scores to 4 decimals, run ids."""
    info = provenance(row)
    spread = row.spread
    return {
        "dataset": row.setting.name,
        "transitions": str(row.setting.size),
        "preset": row.setting.preset,
        "method": row.method,
        "selection": row.selection,
        "score_mean": f"{spread.mean:.4f}",
        "score_std": f"{spread.std:.4f}",
        "ci_low": f"{spread.ci_low:.4f}",
        "ci_high": f"{spread.ci_high:.4f}",
        "n": str(spread.count),
        "over": spread.over,
        "selected_policies": ",".join(str(score.policy) for score in row.scores),
        "selection_real_steps": _exact(info["selection_real_steps"]),
        "selector": info["selector"],
        "seeds": info["seeds"],
        "runs": info["runs"],
        "protocol": info["protocol"],
        "candidates": info["candidates"],
        "budget_per_candidate": info["budget_per_candidate"],
        "budget_minutes_per_candidate": _exact(info["budget_minutes_per_candidate"]),
        "updates_per_candidate": _exact(info["updates_per_candidate"]),
        "published_updates": _exact(info["published_updates"]),
        "data": info["data"],
        "generator_version": info["generator"],
        "behavior_score": _exact(info["behavior_score"]),
        "updates": _exact(info["updates"]),
        "model_steps": _exact(info["model_steps"]),
        "learning_real_steps": _exact(info["learning_real_steps"]),
        "learner_minutes": _exact(info["learner_minutes"]),
        "model_minutes": _exact(info["model_minutes"]),
        "model_training": info["model_training"],
        "model_rollouts": info["model_rollouts"],
        "model_holdout_mse": _exact(info["model_holdout_mse"]),
        "model_u_error_spearman": _exact(info["model_u_error_spearman"]),
        "wall_vs_p3": row.wall_budget,
    }


def to_csv(records: list[dict[str, str]], columns: Sequence[str]) -> str:
    """CSV text with a header even when there are no rows, ``\\n`` line ends."""
    frame = pd.DataFrame(records, columns=list(columns), dtype=str)
    buffer = io.StringIO()
    frame.to_csv(buffer, index=False, lineterminator="\n")
    return buffer.getvalue()


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"

    return "\n".join([line(header), line(["---"] * len(header)), *(line(row) for row in rows)]) + "\n"


LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "±": r"$\pm$",
    "–": "--",
}


def latex_escape(text: str) -> str:
    return "".join(LATEX_SPECIAL.get(character, character) for character in text)


def latex_table(caption: str, label: str, header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A ``booktabs`` table, small type, every cell escaped."""
    lines = [
        "% generated by 'p3bench report'; do not edit by hand",
        r"\begin{table*}[t]",
        r"\centering",
        r"\scriptsize",
        r"\setlength{\tabcolsep}{3pt}",
        r"\caption{" + latex_escape(caption) + "}",
        r"\label{" + label + "}",
        r"\begin{tabular}{" + "l" * len(header) + "}",
        r"\toprule",
        " & ".join(latex_escape(cell) for cell in header) + r" \\",
        r"\midrule",
        *(" & ".join(latex_escape(cell) for cell in row) + r" \\" for row in rows),
        r"\bottomrule",
        r"\end{tabular}",
        r"\end{table*}",
    ]
    return "\n".join(lines) + "\n"


#: The marks of a matrix cell (explained under "At a glance"): its ± is over one seed's report episodes, not
#: over seeds; its model rollouts did not clip the predicted velocities as the environment does.
EPISODES_MARK, UNCLIPPED_MARK = "¹", "†"
MATRIX_NOTE = (
    "Cells are mean ± std over seeds, or, for a cell of one seed, over its selected policy's report episodes; "
    f"where one matrix holds both kinds, the one-seed cells are marked {EPISODES_MARK} ('n' and 'over' below say "
    f"which for every row). {UNCLIPPED_MARK}: model rollouts without the environment's observation clip (runs "
    "before session 28 on hopper and walker2d; column 'Model rollouts' below)."
)


def _matrix_cell(row: TableRow, mark_episodes: bool) -> str:
    """``mean ± std`` with the marks of :data:`MATRIX_NOTE`."""
    marks = EPISODES_MARK if mark_episodes and row.spread.over == "episodes" else ""
    if any(rollout_clip_label(run) == "unclipped" for run in row.runs):
        marks += UNCLIPPED_MARK
    return f"{_fixed(row.spread.mean)} ± {_fixed(row.spread.std)}{marks}"


def _matrix(rows: Sequence[TableRow], by_setting_rows: bool) -> tuple[list[str], list[list[str]]]:
    """The paper's layout: settings x methods (Table 1) or variants x settings (Table 2), cells mean ± std; a
    column is a method alone when every row has the same selection rule."""
    settings = sorted({row.setting for row in rows}, key=setting_sort_key)
    one_rule = len({row.selection for row in rows}) == 1

    def label_of(row: TableRow) -> str:
        return row.method if one_rule else row.column_label

    columns = list(dict.fromkeys(label_of(row) for row in rows))
    mixed = len({row.spread.over for row in rows}) > 1
    cells = {(row.setting, label_of(row)): _matrix_cell(row, mixed) for row in rows}
    setting_names = [setting.label for setting in settings]
    if by_setting_rows:
        order = sorted(
            columns,
            key=lambda label: next(
                (method_sort_key(row.method), selection_rank(row.selection))
                for row in rows
                if label_of(row) == label
            ),
        )
        header = ["Dataset", *order]
        body = [
            [name, *(cells.get((setting, label), MISSING) for label in order)]
            for name, setting in zip(setting_names, settings, strict=True)
        ]
    else:
        order = sorted(
            columns,
            key=lambda label: next(
                (variant_sort_key(row.method), selection_rank(row.selection))
                for row in rows
                if label_of(row) == label
            ),
        )
        header = ["Variant", *setting_names]
        body = [[label, *(cells.get((setting, label), MISSING) for setting in settings)] for label in order]
    return header, body


@dataclass(frozen=True)
class RenderedTable:
    """A table in its three formats."""

    markdown: str
    csv: str
    latex: str


def render_score_table(
    rows: Sequence[TableRow], title: str, label: str, by_setting_rows: bool, empty_note: str
) -> RenderedTable:
    """Markdown (matrix layout, then every row with provenance), CSV (tidy, exact) and LaTeX (tidy)."""
    caption = f"{title}. {SCORE_CAPTION}"
    display = [display_record(row) for row in rows]
    body = [[record[column] for column in DISPLAY_COLUMNS] for record in display]
    parts = [
        f"# {title}\n",
        "_Generated by `p3bench report` from stored evaluations; do not edit by hand._\n",
    ]
    if rows and by_setting_rows:  # Table 1: one matrix per selection rule, the headline first
        parts += ["## At a glance (mean ± std)\n", f"{MATRIX_NOTE}\n"]
        for selection in sorted({row.selection for row in rows}, key=selection_rank):
            chosen = [row for row in rows if row.selection == selection]
            header, matrix = _matrix(chosen, by_setting_rows)
            title = (
                SELECTION_TITLES.get(selection)
                or f"{selection[0].upper()}{selection[1:]}, 0 real steps to select"
            )
            parts += [f"### {title}\n", markdown_table(header, matrix)]
    elif rows:
        header, matrix = _matrix(rows, by_setting_rows)
        parts += ["## At a glance (mean ± std)\n", f"{MATRIX_NOTE}\n", markdown_table(header, matrix)]
    else:
        parts.append(f"{empty_note}\n")
    parts += ["## Every row, with provenance\n", markdown_table(DISPLAY_COLUMNS, body), f"{caption}\n"]
    csv_columns = list(csv_record(rows[0]).keys()) if rows else _csv_columns()
    return RenderedTable(
        markdown="\n".join(parts),
        csv=to_csv([csv_record(row) for row in rows], csv_columns),
        latex=latex_table(caption, label, DISPLAY_COLUMNS, body),
    )


def _csv_columns() -> list[str]:
    return [
        "dataset",
        "transitions",
        "preset",
        "method",
        "selection",
        "score_mean",
        "score_std",
        "ci_low",
        "ci_high",
        "n",
        "over",
        "selected_policies",
        "selection_real_steps",
        "selector",
        "seeds",
        "runs",
        "protocol",
        "candidates",
        "budget_per_candidate",
        "budget_minutes_per_candidate",
        "updates_per_candidate",
        "published_updates",
        "data",
        "generator_version",
        "behavior_score",
        "updates",
        "model_steps",
        "learning_real_steps",
        "learner_minutes",
        "model_minutes",
        "model_training",
        "model_rollouts",
        "model_holdout_mse",
        "model_u_error_spearman",
        "wall_vs_p3",
    ]


# ---------------------------------------------------------------------------------------------- FQE compute
FQE_COLUMNS = (
    "dataset",
    "run",
    "source",
    "critic",
    "steps",
    "batch_size",
    "wall_seconds",
    "critic_tflop",
    "spearman_rho",
    "kendall_tau",
    "regret_at_1",
)


def _fqe_record(
    result: RunResult,
    source: str,
    hidden_sizes: Sequence[int],
    steps: Any,
    batch_size: Any,
    measured: dict[str, Any],
) -> dict[str, str]:
    return {
        "dataset": result.setting.name,
        "run": result.run_id,
        "source": source,
        "critic": "x".join(str(size) for size in hidden_sizes),
        "steps": str(steps),
        "batch_size": str(batch_size),
        "wall_seconds": _fixed(measured.get("wall_seconds"), 1),
        "critic_tflop": _fixed(measured.get("critic_tflop"), 3),
        "spearman_rho": _fixed(measured.get("spearman_rho"), 3),
        "kendall_tau": _fixed(measured.get("kendall_tau"), 3),
        "regret_at_1": _fixed(measured.get("regret_at_1"), 3),
    }


def fqe_compute_records(results: Sequence[RunResult]) -> list[dict[str, str]]:
    """FQE's compute against its rank agreement, per run that was measured with more than one FQE config.

    Two sources: ``fqe_tradeoff.json`` (``p3bench fqe-tradeoff``: critic sizes x step counts, each row one
    config), and several ``evaluation*.json`` files of one run with different FQE configs (keep one by copying
    ``evaluation.json`` to ``evaluation-<tag>.json`` before evaluating again with another ``--fqe-preset``).
    A run with a single FQE config adds nothing.
    """
    records = []
    for result in results:
        tradeoff = result.fqe_tradeoff or {}
        batch_size = (tradeoff.get("config") or {}).get("batch_size", "")
        rows = sorted(tradeoff.get("rows") or [], key=lambda row: (list(row["hidden_sizes"]), row["steps"]))
        for row in rows:
            records.append(
                _fqe_record(result, "fqe_tradeoff.json", row["hidden_sizes"], row["steps"], batch_size, row)
            )
        evaluations = {"evaluation.json": result.evaluation, **result.extra_evaluations}
        with_fqe = {name: payload for name, payload in evaluations.items() if payload.get("fqe")}
        configs = {json.dumps(payload["fqe"].get("config"), sort_keys=True) for payload in with_fqe.values()}
        if len(configs) < 2:
            continue
        for name, payload in sorted(
            with_fqe.items(), key=lambda item: (item[1]["fqe"]["config"].get("steps", 0), item[0])
        ):
            config = payload["fqe"]["config"]
            measured = {"wall_seconds": payload["fqe"].get("wall_seconds"), **(payload.get("metrics") or {})}
            records.append(
                _fqe_record(
                    result,
                    name,
                    config.get("hidden_sizes", []),
                    config.get("steps", ""),
                    config.get("batch_size", ""),
                    measured,
                )
            )
    return records


def render_fqe_table(records: list[dict[str, str]]) -> RenderedTable:
    caption = (
        f"{FQE_TITLE}. Each row is one FQE config applied to the same pool; rank correlations are between the "
        "FQE estimate and the mean undiscounted real return over all episodes (the evaluator's true value). "
        "fqe_tradeoff.json rows read one FQE run per critic size at several step counts (cumulative wall "
        "time; critic TFLOP counted by p3bench.evaluation.fqe.critic_step_flops)."
    )
    body = [[record[column] for column in FQE_COLUMNS] for record in records]
    markdown = "\n".join(
        [
            f"# {FQE_TITLE}\n",
            "_Generated by `p3bench report` from stored evaluations; do not edit by hand._\n",
            markdown_table(FQE_COLUMNS, body),
            f"{caption}\n",
        ]
    )
    return RenderedTable(
        markdown, to_csv(records, FQE_COLUMNS), latex_table(caption, "tab:fqe-compute", FQE_COLUMNS, body)
    )

"""Tables 1 and 2 of the paper (and an FQE compute table) from stored evaluations, as Markdown, CSV and LaTeX.

Table 1 (paper Table 1) compares learners per dataset setting. P3's headline is *held-out* selection (chosen on
the first K episodes of every policy, reported on the other E - K, so the report is unbiased); beside it, the
*oracle best-of-pool* (online selection, the paper's protocol, reported on the very episodes that chose it)
and *P3+FQE* (the argmax of FQE's estimate, no real steps). A baseline's sweep is a pool and is selected
held-out the same way; a baseline that returns one policy is reported on all its episodes.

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

from p3bench.report.results import (
    ALGORITHM_NAMES,
    BASELINE_ORDER,
    P3_OWN_VERSION,
    DatasetSetting,
    RunResult,
    transitions_label,
)
from p3bench.report.statistics import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CONFIDENCE, Spread, summarize

HELD_OUT = "held-out"
ORACLE = "oracle best-of-pool"
FQE = "FQE"
SINGLE_POLICY = "single policy"
#: Where each selection rule's record lives in ``evaluation.json``'s ``selections``.
SELECTION_KEYS = {HELD_OUT: "held_out", ORACLE: "online", FQE: "fqe"}
SELECTION_ORDER = (HELD_OUT, SINGLE_POLICY, ORACLE, FQE)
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
    "Held-out: chosen on the first K episodes of every policy, reported on the other E - K. "
    "Oracle best-of-pool: online selection (the paper's protocol), reported on the episodes that chose it "
    "(biased upwards). FQE: the argmax of the FQE estimate, reported on all E episodes, 0 real steps to select. "
    "Real steps to select: real-environment steps the selection rule spends; learning real steps: those the "
    "learner spent (0 offline). Learner / model: the run's wall time in minutes learning, and training (or, "
    "cached, loading) its dynamics model. Wall vs P3: the learner's wall time against P3's learner on the same data "
    "and seed: matched (at least P3's), finished its updates first (stopped by its own update budget in less "
    "time) or unmatched (its share of P3's)."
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
    """The score a run reports under ``selection``; ``None`` when its evaluation lacks that rule.

    A pool of one policy needs no selection: :data:`SINGLE_POLICY` reports it on every episode at no selection
    cost.
    """
    evaluation = result.evaluation
    selections = evaluation.get("selections") or {}
    if selection == SINGLE_POLICY:
        policy = evaluation["policies"][0]
        return SelectedScore(SINGLE_POLICY, 0, float(policy["score_mean"]), list(policy["scores"]), 0)
    chosen = selections.get(SELECTION_KEYS[selection])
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
        """The column of the matrix layout: ``P3 (held-out)``, ``P3+FQE``, ``MOPO (held-out)``."""
        return self.method if self.selection == FQE else f"{self.method} ({self.selection})"


def method_sort_key(method: str) -> tuple[int, str]:
    if method in ("P3", "P3+FQE"):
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
    reference_walls = {
        (result.setting, result.seed): _budget_value(result.record, "learner_wall_seconds")
        for result in results
        if result.variant == P3_OWN_VERSION
    }
    rows = []
    for (setting, method, selection), members in groups.items():
        members = sorted(members, key=lambda member: (member[0].seed, member[0].run_id))
        wall_budget = _joined(
            [wall_budget_label(run, reference_walls.get((setting, run.seed))) for run, _ in members]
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
            SELECTION_ORDER.index(row.selection),
        ),
    )


def _baseline_selection(result: RunResult) -> str:
    return SINGLE_POLICY if len(result.evaluation.get("policies", [])) == 1 else HELD_OUT


def table_1_rows(results: Sequence[RunResult]) -> list[TableRow]:
    """Table 1: P3 (held-out, oracle best-of-pool, FQE) and every baseline, per dataset setting."""

    def cells(result: RunResult) -> list[tuple[str, str]]:
        if result.variant == P3_OWN_VERSION:
            return [("P3", HELD_OUT), ("P3", ORACLE), ("P3+FQE", FQE)]
        if result.is_p3_family:  # ablations belong to Table 2
            return []
        return [(ALGORITHM_NAMES.get(result.algorithm, result.algorithm), _baseline_selection(result))]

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


def wall_budget_label(result: RunResult, reference_seconds: float | None) -> str:
    """Issue #7's fairness rule: does a run get at least P3's wall-clock budget on the same data and seed?

    Learner time only: a shared, cached dynamics model is trained once for all of them. ``matched``: at least
    P3's learner time; ``finished its updates first``: stopped by its own (published) update budget in less;
    else ``unmatched (N% of P3)``. P3's own run is the ``reference``.
    """
    if result.variant == P3_OWN_VERSION:
        return WALL_REFERENCE
    own = _budget_value(result.record, "learner_wall_seconds")
    if reference_seconds is None or own is None:
        return WALL_NO_REFERENCE
    if own >= reference_seconds:
        return WALL_MATCHED
    stopped_by = (result.record.get("budget") or {}).get("stopped_by")
    if stopped_by == "updates":
        return WALL_FINISHED_FIRST
    return f"unmatched ({own / reference_seconds:.0%} of P3)"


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


def provenance(row: TableRow) -> dict[str, Any]:
    """The row's provenance and budget, averaged over its runs (numbers) or joined (labels)."""
    records = [run.record for run in row.runs]
    datasets = [run.dataset for run in row.runs]
    return {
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
        "model_minutes": _mean_or_none([_minutes(record, "model_wall_seconds") for record in records]),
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
    "Seeds",
    "Data",
    "Generator",
    "Behaviour score",
    "Updates",
    "Model steps",
    "Learning real steps",
    "Learner (min)",
    "Model (min)",
    "Wall vs P3",
)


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
                info["seeds"],
                info["data"],
                info["generator"],
                _fixed(info["behavior_score"]),
                _count(info["updates"]),
                _count(info["model_steps"]),
                _count(info["learning_real_steps"]),
                _fixed(info["learner_minutes"]),
                _fixed(info["model_minutes"]),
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
        "seeds": info["seeds"],
        "runs": info["runs"],
        "data": info["data"],
        "generator_version": info["generator"],
        "behavior_score": _exact(info["behavior_score"]),
        "updates": _exact(info["updates"]),
        "model_steps": _exact(info["model_steps"]),
        "learning_real_steps": _exact(info["learning_real_steps"]),
        "learner_minutes": _exact(info["learner_minutes"]),
        "model_minutes": _exact(info["model_minutes"]),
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


def _matrix(rows: Sequence[TableRow], by_setting_rows: bool) -> tuple[list[str], list[list[str]]]:
    """The paper's layout: settings x methods (Table 1) or variants x settings (Table 2), cells mean ± std."""
    settings = sorted({row.setting for row in rows}, key=setting_sort_key)
    columns = list(dict.fromkeys(row.column_label for row in rows))
    cells = {
        (row.setting, row.column_label): f"{_fixed(row.spread.mean)} ± {_fixed(row.spread.std)}"
        for row in rows
    }
    setting_names = [setting.label for setting in settings]
    if by_setting_rows:
        order = sorted(
            columns,
            key=lambda label: next(
                (method_sort_key(row.method), SELECTION_ORDER.index(row.selection))
                for row in rows
                if row.column_label == label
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
                (variant_sort_key(row.method), SELECTION_ORDER.index(row.selection))
                for row in rows
                if row.column_label == label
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
    if rows:
        header, matrix = _matrix(rows, by_setting_rows)
        parts += ["## At a glance (mean ± std)\n", markdown_table(header, matrix)]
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
        "seeds",
        "runs",
        "data",
        "generator_version",
        "behavior_score",
        "updates",
        "model_steps",
        "learning_real_steps",
        "learner_minutes",
        "model_minutes",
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

"""The offline-selection scoreboard (issue 14): every 0-real-step pick of every stored candidate set against
that set's online best, and how hard each set is to pick from.

A pick *passes* when its score is within :data:`PASS_POINTS` normalized points of the online best (the oracle
best-of-pool: the candidate with the highest mean over all its report episodes). Beside each set stands the
share of its candidates that pass: the chance that a pick made uniformly at random passes. A set on which
nearly every candidate passes (a pool of near-identical policies) cannot tell selectors apart; so beside each
selector's count of passes stands the count that random picks would expect on the same sets (the sum of their
shares), and the count on the sets where that chance is at most :data:`INFORMATIVE_SHARE`.

One tidy record per (run, selector), written by ``p3bench report`` as ``selection.{md,csv,tex}``; the Markdown
adds a matrix (selectors x candidate sets) with each selector's count of passes.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

from p3bench.report.results import RunResult
from p3bench.report.tables import (
    MISSING,
    OFFLINE,
    ORACLE,
    RenderedTable,
    _fixed,
    estimator_selections,
    latex_table,
    markdown_table,
    selected_score,
    selection_key,
    selector_label,
    setting_sort_key,
    to_csv,
    variant_sort_key,
)

#: Issue 14's bar: an offline pick within this many normalized points of the online best passes.
PASS_POINTS = 5.0
#: A set on which a random pick passes with at most this chance is one that can tell selectors apart.
INFORMATIVE_SHARE = 0.5
SELECTION_TITLE = (
    "Offline selection: every 0-real-step pick against its candidate set's online best (issue 14)"
)
SELECTION_COLUMNS = (
    "dataset",
    "method",
    "seed",
    "run",
    "candidates",
    "online_best",
    "random_pick_passes",
    "selector",
    "selector_compute",
    "pick",
    "gap",
    "passes",
    "spearman_rho",
)


def _set_label(record: dict[str, str]) -> str:
    return f"{record['dataset']} {record['method']} s{record['seed']}"


def _column_labels(records: list[dict[str, str]]) -> dict[str, str]:
    """Run id -> its column label; runs that share a label (two MOPO-style grids of one seed: another budget,
    no clip) get their run id appended."""
    labels = {record["run"]: _set_label(record) for record in records}
    counts = Counter(labels.values())
    return {run: f"{label} ({run})" if counts[label] > 1 else label for run, label in labels.items()}


def _spearman(result: RunResult, selection: str) -> float | None:
    """The selector's Spearman rho against the mean undiscounted real return over the whole set."""
    evaluation = result.evaluation
    if selection == OFFLINE:
        value = (evaluation.get("metrics") or {}).get("spearman_rho")
    else:
        spec = selection_key(selection, result).split(":", 1)[1]
        agreement = ((evaluation.get("offline") or {}).get(spec) or {}).get("agreement") or {}
        value = (agreement.get("undiscounted") or {}).get("spearman_rho")
    return None if value is None else float(value)


def selection_records(results: Sequence[RunResult]) -> list[dict[str, str]]:
    """One record per (run with at least 2 candidates and an online best, offline selector), in setting,
    method, seed and selector order."""
    records = []
    ordered = sorted(
        results,
        key=lambda result: (
            setting_sort_key(result.setting),
            variant_sort_key(result.variant),
            result.seed,
            result.run_id,
        ),
    )
    for result in ordered:
        policies = result.evaluation.get("policies") or []
        best = selected_score(result, ORACLE)
        if len(policies) < 2 or best is None:
            continue
        scores = [float(policy["score_mean"]) for policy in policies]
        random_pass = sum(score >= best.score - PASS_POINTS for score in scores) / len(scores)
        for selection in [OFFLINE, *estimator_selections(result)]:
            pick = selected_score(result, selection)
            if pick is None:
                continue
            gap = best.score - pick.score
            records.append(
                {
                    "dataset": result.setting.label,
                    "method": result.variant,
                    "seed": str(result.seed),
                    "run": result.run_id,
                    "candidates": str(len(scores)),
                    "online_best": _fixed(best.score),
                    "random_pick_passes": _fixed(random_pass, 3),
                    "selector": selection,
                    "selector_compute": selector_label(result, selection) or MISSING,
                    "pick": _fixed(pick.score),
                    "gap": _fixed(gap),
                    "passes": "yes" if gap <= PASS_POINTS else "no",
                    "spearman_rho": _fixed(_spearman(result, selection), 2),
                }
            )
    return records


def _matrix(records: list[dict[str, str]]) -> tuple[list[str], list[list[str]]]:
    """Selectors x candidate sets (one column per run): ``pick (rho)`` with a pass mark; then each selector's
    passes against what random picks would expect on the same sets, and its passes on the informative sets."""
    labels = _column_labels(records)
    sets = {record["run"]: record for record in records}  # a run's records share its online best and share
    selectors = sorted({record["selector"] for record in records}, key=lambda s: (s != OFFLINE, s))
    cells = {(record["selector"], record["run"]): record for record in records}
    header = [
        "selector",
        *labels.values(),
        f"within {PASS_POINTS:g} points (random picks would expect)",
        f"on sets a random pick passes at most {INFORMATIVE_SHARE:.0%} of the time",
    ]
    rows = [
        [
            "online best / share of candidates within reach",
            *(f"{sets[run]['online_best']} / {sets[run]['random_pick_passes']}" for run in labels),
            "",
            "",
        ]
    ]
    for selector in selectors:
        row, passed, scored, expected, hard_passed, hard = [selector], 0, 0, 0.0, 0, 0
        for run in labels:
            record = cells.get((selector, run))
            if record is None:
                row.append(MISSING)
                continue
            passes = record["passes"] == "yes"
            share = float(record["random_pick_passes"])
            scored, passed, expected = scored + 1, passed + passes, expected + share
            if share <= INFORMATIVE_SHARE:
                hard, hard_passed = hard + 1, hard_passed + passes
            row.append(f"{record['pick']} ({record['spearman_rho']}) {'pass' if passes else 'fail'}")
        row += [f"{passed} of {scored} ({expected:.1f})", f"{hard_passed} of {hard}"]
        rows.append(row)
    return header, rows


def render_selection_table(records: list[dict[str, str]]) -> RenderedTable:
    caption = (
        f"{SELECTION_TITLE}. Pick: the real D4RL normalized score of the candidate the selector's argmax "
        "chose (mean over all report episodes, 0 real steps to select); rho: the selector's Spearman rank "
        "correlation with the candidates' mean undiscounted real return. Pass: within "
        f"{PASS_POINTS:g} points of the online best (the oracle best-of-pool). Share within reach: the fraction "
        "of the set's candidates within those points of the online best, i.e. the chance that a uniformly "
        "random pick passes; a set where it is near 1 cannot tell selectors apart. Each selector's count of "
        "passes is shown beside the count random picks would expect on the same sets (the sum of their "
        f"shares), and beside its passes on the sets where that chance is at most {INFORMATIVE_SHARE:.0%}."
    )
    header, rows = _matrix(records) if records else (["selector"], [])
    body = [[record[column] for column in SELECTION_COLUMNS] for record in records]
    markdown = "\n".join(
        [
            f"# {SELECTION_TITLE}\n",
            "_Generated by `p3bench report` from stored evaluations; do not edit by hand._\n",
            markdown_table(header, rows) if records else "No candidate set with an offline pick yet.\n",
            f"{caption}\n",
            "## Every pick\n",
            markdown_table(SELECTION_COLUMNS, body) if records else "",
        ]
    )
    return RenderedTable(
        markdown,
        to_csv(records, SELECTION_COLUMNS),
        latex_table(caption, "tab:selection", SELECTION_COLUMNS, body),
    )


def selection_summary(records: list[dict[str, str]]) -> dict[str, Any]:
    """``{selector: (passes, sets scored)}``, for a quick read in code and tests."""
    summary: dict[str, Any] = {}
    for record in records:
        passed, scored = summary.get(record["selector"], (0, 0))
        summary[record["selector"]] = (passed + (record["passes"] == "yes"), scored + 1)
    return summary

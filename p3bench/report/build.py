"""``p3bench report``: every table and figure from stored results, written atomically under one directory.

Layout of the output directory::

    table1.md  table1.csv  table1.tex     Table 1 (learners per dataset setting)
    table2.md  table2.csv  table2.tex     Table 2 (P3's ablations)
    fqe_compute.{md,csv,tex}              only when a run was evaluated with several FQE configs
    selection.{md,csv,tex}                every offline pick against its set's online best (issue 14)
    figures/fig3_curves_<setting>.png     Fig. 3: learning curves (one per setting with curves.json)
    figures/fig3_compute.png              score against compute across methods (issue 16, item 3)
    figures/fig4_objective_space_<setting>.png   Figs. 1 and 4 (one per dataset setting)
    figures/fig5_fqe_rank.png             Fig. 5
    figures/fig6_rank_correlation.png     Fig. 6

Regeneration from the same results gives the same bytes (a test checks it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from p3bench.common.files import atomic_path
from p3bench.report.plots import (
    compute_figure,
    fqe_rank_figure,
    learning_curve_figure,
    objective_space_figure,
    rank_correlation_figure,
    save_figure,
)
from p3bench.report.results import RunResult
from p3bench.report.selection import render_selection_table, selection_records
from p3bench.report.tables import (
    TABLE_1_TITLE,
    TABLE_2_TITLE,
    RenderedTable,
    TableRow,
    fqe_compute_records,
    render_fqe_table,
    render_score_table,
    setting_sort_key,
    table_1_rows,
    table_2_rows,
)

FIGURES_DIR = "figures"


@dataclass
class ReportOutcome:
    """What a report wrote, and what it left out and why."""

    written: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    table_1: list[TableRow] = field(default_factory=list)
    table_2: list[TableRow] = field(default_factory=list)


def _write_text(path: Path, text: str) -> Path:
    with atomic_path(path) as temporary:
        temporary.write_bytes(text.encode("utf-8"))
    return path


def _write_table(directory: Path, stem: str, table: RenderedTable) -> list[Path]:
    return [
        _write_text(directory / f"{stem}.md", table.markdown),
        _write_text(directory / f"{stem}.csv", table.csv),
        _write_text(directory / f"{stem}.tex", table.latex),
    ]


def write_report(results: Sequence[RunResult], output_dir: str | Path) -> ReportOutcome:
    """Write Tables 1 and 2, the FQE compute table (when there is one), the selection table and Figs. 1/4, 3,
    5 and 6.

    :param results: the runs (see :func:`p3bench.report.results.collect_results`).
    :param output_dir: where to write (created if needed).
    """
    directory = Path(output_dir)
    outcome = ReportOutcome()
    outcome.table_1 = table_1_rows(results)
    outcome.table_2 = table_2_rows(results)
    outcome.written += _write_table(
        directory,
        "table1",
        render_score_table(
            outcome.table_1,
            TABLE_1_TITLE,
            "tab:results",
            True,
            "No run of P3 or a baseline is evaluated yet.",
        ),
    )
    outcome.written += _write_table(
        directory,
        "table2",
        render_score_table(
            outcome.table_2,
            TABLE_2_TITLE,
            "tab:ablations",
            False,
            "No evaluated run of P3 or of an ablation (algorithm 'scalarized', or a P3 config with a switch off).",
        ),
    )
    if not any(row.method != "P3: our version" for row in outcome.table_2):
        outcome.notes.append("Table 2 holds P3 itself only: no ablation run is evaluated yet")
    fqe_records = fqe_compute_records(results)
    if fqe_records:
        outcome.written += _write_table(directory, "fqe_compute", render_fqe_table(fqe_records))
    else:
        outcome.notes.append(
            "FQE compute table skipped: no run has fqe_tradeoff.json or evaluations with several FQE configs"
        )

    choices = selection_records(results)
    if choices:
        outcome.written += _write_table(directory, "selection", render_selection_table(choices))
    else:
        outcome.notes.append("Selection table skipped: no evaluated set of 2 or more candidates")

    figures = directory / FIGURES_DIR
    settings = sorted({result.setting for result in results}, key=setting_sort_key)
    for setting in settings:
        figure = objective_space_figure(setting, [result for result in results if result.setting == setting])
        if figure is None:
            outcome.notes.append(f"Fig. 4 skipped for {setting.name}: no pool.json with model objectives")
            continue
        outcome.written.append(save_figure(figure, figures / f"fig4_objective_space_{setting.slug}.png"))
    for setting in settings:
        figure = learning_curve_figure(setting, results)
        if figure is None:
            outcome.notes.append(
                f"Fig. 3 skipped for {setting.label}: no run has curves.json (runs of the old protocol kept no "
                "snapshots)"
            )
            continue
        outcome.written.append(save_figure(figure, figures / f"fig3_curves_{setting.slug}.png"))
    for name, figure, missing in (
        (
            "fig3_compute.png",
            compute_figure(results),
            "Fig. 3 (compute) skipped: no run with curves.json beside a P3 run of the same setting and seed",
        ),
        ("fig5_fqe_rank.png", fqe_rank_figure(results), "Fig. 5 skipped: no P3 run with FQE values"),
        (
            "fig6_rank_correlation.png",
            rank_correlation_figure(results),
            "Fig. 6 skipped: no P3 run with rank correlations",
        ),
    ):
        if figure is None:
            outcome.notes.append(missing)
        else:
            outcome.written.append(save_figure(figure, figures / name))
    return outcome

"""The paper's figures from stored results, as deterministic PNGs (matplotlib's Agg canvas, no pyplot state).

- Figs. 1 and 4 (and Fig. 9's comparison): a pool in the model's objective space, the uncertainty objective
  J^u on x and the model return J^r on y, every policy coloured by its real normalized score; the policies of
  the other learners and P3 variants on the same dataset setting are drawn on the same axes with their own
  markers, and each pool's held-out choice is ringed. One figure per dataset setting.
- Fig. 5: the rank of FQE's estimate against the rank of the true value (mean real return) of every policy of
  P3's pool, one panel per dataset setting.
- Fig. 6: Spearman's rho and Kendall's tau of FQE against the true values, per dataset setting (mean over
  seeds, error bar the std when there are several).

PNG output carries no ``Software`` or date metadata, so the bytes depend on the data and the installed
matplotlib and fonts only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from scipy.stats import rankdata

from p3bench.common.files import atomic_path
from p3bench.report.results import P3_OWN_VERSION, DatasetSetting, RunResult
from p3bench.report.tables import setting_sort_key, variant_sort_key

#: Markers of the other runs drawn beside P3's pool (P3 itself: circles).
OTHER_MARKERS = ("s", "^", "D", "v", "P", "X", "*", "<", ">")
#: Pool-entry fields that name a baseline's sweep value, for labelling its points.
SWEEP_FIELDS = ("lambda", "pessimism", "penalty", "weight", "weights", "sweep")
COLOURMAP = "viridis"
DPI = 110


def save_figure(figure: Figure, path: Path) -> Path:
    """Write ``figure`` as a PNG atomically, without the metadata that would change between runs."""
    FigureCanvasAgg(figure)
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png", dpi=DPI, metadata={"Software": None})
    return path


def _first_seed_per_variant(results: Sequence[RunResult]) -> list[RunResult]:
    chosen: dict[str, RunResult] = {}
    for result in sorted(results, key=lambda result: (result.seed, result.run_id)):
        chosen.setdefault(result.variant, result)
    return sorted(chosen.values(), key=lambda result: (variant_sort_key(result.variant), result.variant))


def _sweep_label(entry: dict) -> str | None:
    for field in SWEEP_FIELDS:
        if field in entry:
            value = entry[field]
            shown = ", ".join(f"{item:g}" for item in value) if isinstance(value, list) else f"{value:g}"
            return f"{field} {shown}"
    return None


def _objectives(result: RunResult) -> tuple[np.ndarray, np.ndarray] | None:
    """``(points[M, 2] as (J^r, J^u), real scores[M])`` of the pool policies that carry model objectives."""
    entries, scores = result.pool_entries, result.policy_scores
    if not entries or len(entries) != len(scores):
        return None
    keep = [index for index, entry in enumerate(entries) if len(entry.get("objectives") or []) == 2]
    if not keep:
        return None
    points = np.array([entries[index]["objectives"] for index in keep], dtype=np.float64)
    return points, np.array([scores[index] for index in keep])


def objective_space_figure(setting: DatasetSetting, results: Sequence[RunResult]) -> Figure | None:
    """Figs. 1 and 4: every run of ``setting`` (its lowest seed per variant) in the (J^u, J^r) plane."""
    drawn = [(result, pool) for result in _first_seed_per_variant(results) if (pool := _objectives(result))]
    if not drawn:
        return None
    all_scores = np.concatenate([scores for _, (_, scores) in drawn])
    norm = Normalize(
        vmin=float(all_scores.min()), vmax=float(all_scores.max()) + (1e-9 if np.ptp(all_scores) == 0 else 0)
    )
    figure = Figure(layout="constrained", figsize=(6.4, 4.8))
    axes = figure.add_subplot()
    others = iter(OTHER_MARKERS)
    mappable = None
    for result, (points, scores) in drawn:
        own = result.variant == P3_OWN_VERSION
        marker = "o" if own else next(others, "o")
        mappable = axes.scatter(
            points[:, 1],
            points[:, 0],
            c=scores,
            cmap=COLOURMAP,
            norm=norm,
            marker=marker,
            s=22 if own else 60,
            edgecolors="none" if own else "black",
            linewidths=0.8,
            label=f"{result.variant} (seed {result.seed}, {len(scores)} policies)",
            zorder=2 if own else 3,
        )
        held_out = (result.evaluation.get("selections") or {}).get("held_out")
        entries = result.pool_entries
        if (
            held_out is not None
            and held_out["policy"] < len(entries)
            and entries[held_out["policy"]].get("objectives")
        ):
            chosen = entries[held_out["policy"]]["objectives"]
            axes.scatter(
                [chosen[1]], [chosen[0]], s=160, facecolors="none", edgecolors="red", linewidths=1.4, zorder=4
            )
        if not own:
            for entry in entries:
                label = _sweep_label(entry)
                if label and len(entry.get("objectives") or []) == 2:
                    axes.annotate(
                        label,
                        (entry["objectives"][1], entry["objectives"][0]),
                        fontsize=7,
                        xytext=(4, 4),
                        textcoords="offset points",
                    )
    axes.scatter([], [], s=160, facecolors="none", edgecolors="red", label="held-out choice")
    axes.set_xlabel(r"$J^u$: model uncertainty objective (Eq. 4; higher = more certain)")
    axes.set_ylabel(r"$J^r$: model return (Eq. 4)")
    axes.set_title(
        f"{setting.name} ({setting.size:,} transitions, {setting.preset} preset)\n"
        "pools in the model's objective space (paper Figs. 1, 4)",
        fontsize=10,
    )
    axes.legend(fontsize=7, loc="best")
    axes.grid(alpha=0.3)
    colourbar = figure.colorbar(mappable, ax=axes)
    colourbar.set_label("real D4RL normalized score")
    return figure


def _p3_with_fqe(results: Sequence[RunResult]) -> list[tuple[DatasetSetting, RunResult]]:
    """P3's own runs with FQE values, the lowest seed per setting, sorted by setting."""
    chosen: dict[DatasetSetting, RunResult] = {}
    for result in sorted(results, key=lambda result: (result.seed, result.run_id)):
        values = (result.evaluation.get("fqe") or {}).get("values") or []
        if (
            result.variant == P3_OWN_VERSION
            and len(values) >= 2
            and all(value is not None for value in values)
        ):
            chosen.setdefault(result.setting, result)
    return sorted(chosen.items(), key=lambda item: setting_sort_key(item[0]))


def _true_values(result: RunResult) -> np.ndarray:
    """The evaluator's true value: each policy's mean undiscounted real return over all its episodes."""
    return np.array([np.mean(policy["returns"]) for policy in result.evaluation["policies"]])


def fqe_rank_figure(results: Sequence[RunResult]) -> Figure | None:
    """Fig. 5: the ordinal rank of every P3 policy by FQE against its rank by true value."""
    panels = _p3_with_fqe(results)
    if not panels:
        return None
    columns = min(3, len(panels))
    rows = math.ceil(len(panels) / columns)
    figure = Figure(layout="constrained", figsize=(4.0 * columns, 3.8 * rows))
    for position, (setting, result) in enumerate(panels):
        axes = figure.add_subplot(rows, columns, position + 1)
        estimate_ranks = rankdata(np.array(result.evaluation["fqe"]["values"], dtype=np.float64))
        true_ranks = rankdata(_true_values(result))
        axes.scatter(estimate_ranks, true_ranks, s=10, alpha=0.7)
        limit = len(true_ranks) + 1
        axes.plot([0, limit], [0, limit], color="grey", linewidth=0.8, linestyle="--")
        metrics = result.evaluation.get("metrics") or {}
        rho, tau = metrics.get("spearman_rho"), metrics.get("kendall_tau")
        shown = ", ".join(
            f"{name} {value:.2f}" for name, value in ((r"$\rho$", rho), (r"$\tau$", tau)) if value is not None
        )
        axes.set_title(f"{setting.short_label} {setting.preset}, seed {result.seed}\n{shown}", fontsize=9)
        axes.set_xlabel("rank by FQE estimate")
        axes.set_ylabel("rank by true value (real return)")
        axes.grid(alpha=0.3)
    figure.suptitle("FQE rank against true rank of P3's policies (paper Fig. 5)", fontsize=10)
    return figure


def rank_correlation_figure(results: Sequence[RunResult]) -> Figure | None:
    """Fig. 6: Spearman's rho and Kendall's tau of FQE per dataset setting, over P3's own runs."""
    per_setting: dict[DatasetSetting, dict[str, list[float]]] = {}
    for result in results:
        metrics = result.evaluation.get("metrics") or {}
        if result.variant != P3_OWN_VERSION:
            continue
        for key in ("spearman_rho", "kendall_tau"):
            if metrics.get(key) is not None:
                per_setting.setdefault(result.setting, {"spearman_rho": [], "kendall_tau": []})[key].append(
                    float(metrics[key])
                )
    settings = sorted(per_setting, key=setting_sort_key)
    if not settings:
        return None
    figure = Figure(layout="constrained", figsize=(max(4.5, 1.3 * len(settings) + 2.0), 3.8))
    axes = figure.add_subplot()
    positions = np.arange(len(settings))
    width = 0.38
    for offset, (key, label) in zip(
        (-width / 2, width / 2),
        (("spearman_rho", "Spearman's ρ"), ("kendall_tau", "Kendall's τ")),
        strict=True,
    ):
        means = [
            np.mean(per_setting[setting][key]) if per_setting[setting][key] else np.nan
            for setting in settings
        ]
        spreads = [
            np.std(per_setting[setting][key]) if len(per_setting[setting][key]) > 1 else 0.0
            for setting in settings
        ]
        several = any(len(per_setting[setting][key]) > 1 for setting in settings)
        axes.bar(positions + offset, means, width, yerr=spreads if several else None, capsize=3, label=label)
    axes.axhline(0.0, color="black", linewidth=0.8)
    axes.set_xticks(
        positions, [f"{setting.short_label}\n{setting.preset}" for setting in settings], fontsize=8
    )
    axes.set_ylim(-1.05, 1.05)
    axes.set_ylabel("rank correlation with the real return")
    axes.set_title("Rank correlation of FQE on P3's pools (paper Fig. 6)", fontsize=10)
    axes.legend(fontsize=8)
    axes.grid(axis="y", alpha=0.3)
    return figure

"""The paper's figures from stored results, as deterministic PNGs (matplotlib's Agg canvas, no pyplot state).

- Figs. 1 and 4 (and Fig. 9's comparison): a pool in the model's objective space, the uncertainty objective
  J^u on x and the model return J^r on y, every policy coloured by its real normalized score; the policies of
  the other learners and P3 variants on the same dataset setting are drawn on the same axes with their own
  markers, and each pool's held-out choice is ringed. One figure per dataset setting.
- Fig. 5: the rank of FQE's estimate against the rank of the true value (mean real return) of every policy of
  P3's pool, one panel per dataset setting.
- Fig. 6: Spearman's rho and Kendall's tau of FQE against the true values, per dataset setting (mean over
  seeds, error bar the std when there are several).
- Fig. 3 (issue 16, item 3): learning curves from each run's ``curves.json``, real normalized score against
  updates and against learner wall clock, per dataset setting, for P3, MOPO-, MOReL-style, TD3+BC (and BC);
  and one figure of score against compute (learner wall clock of all candidates, in P3 runs) across methods.
  What each line draws at a snapshot (the best snapshot policy, an oracle; P3's population mean; a baseline's
  published default) is said on the figure.

PNG output carries no ``Software`` or date metadata, so the bytes depend on the data and the installed
matplotlib and fonts only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from scipy.stats import rankdata

from p3bench.baselines.config import default_candidate
from p3bench.common.files import atomic_path
from p3bench.report.results import ALGORITHM_NAMES, P3_OWN_VERSION, DatasetSetting, RunResult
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


# ------------------------------------------------------------------------------------- learning curves (Fig. 3)
#: The learners of the learning-curve figures, in legend order (issue 16: P3, MOPO-, MOReL-style, TD3+BC; BC too).
CURVE_ALGORITHMS = ("p3", "mopo", "morel", "td3bc", "bc")
CURVE_COLOURS = {"p3": "C0", "mopo": "C1", "morel": "C2", "td3bc": "C3", "bc": "C4"}
#: What each curve of a method draws at a snapshot fraction (said on every figure).
BEST_LINE = "best snapshot policy (oracle: by its real score)"
SECOND_LINES = {"p3": "P3's population mean", "baseline": "published-default config"}


@dataclass(frozen=True)
class CurvePoint:
    """One point of a learning curve: a fraction of the budget and the snapshot drawn there.

    :param updates: the drawn snapshot's updates (in its learner's own unit).
    :param wall_seconds: the drawn snapshot's learner wall seconds (a baseline candidate's own clock).
    :param compute_seconds: the learner wall seconds of all the method's candidates at this fraction together.
    :param score: the real normalized score (mean over the snapshot's episodes).
    """

    fraction: float
    updates: float
    wall_seconds: float
    compute_seconds: float
    score: float


def curve_points(result: RunResult) -> dict[str, list[CurvePoint]]:
    """A run's learning curves from its ``curves.json``: ``best`` (at each fraction, the snapshot policy with
    the best real score: an oracle, labelled so) and ``second`` (P3: the population's mean score; a baseline:
    its published-default candidate, when the pool holds it); empty without ``curves.json``."""
    rows = (result.curves or {}).get("snapshots") or []
    default = None
    if not result.is_p3_family:
        default = default_candidate(result.algorithm, str(result.dataset.get("name")), result.pool_entries)
    lines: dict[str, list[CurvePoint]] = {"best": [], "second": []}
    for fraction in sorted({float(row["fraction"]) for row in rows}):
        at = [row for row in rows if float(row["fraction"]) == fraction]
        walls = {row.get("candidate", 0): float(row["wall_seconds"]) for row in at}
        compute = walls[0] if result.is_p3_family and 0 in walls else sum(walls.values())
        best = max(at, key=lambda row: row["score_mean"])
        lines["best"].append(
            CurvePoint(fraction, best["updates"], best["wall_seconds"], compute, best["score_mean"])
        )
        if result.is_p3_family:
            mean = float(np.mean([row["score_mean"] for row in at]))
            lines["second"].append(CurvePoint(fraction, best["updates"], best["wall_seconds"], compute, mean))
        else:
            chosen = [row for row in at if row.get("candidate") == default]
            if chosen:
                row = chosen[0]
                lines["second"].append(
                    CurvePoint(fraction, row["updates"], row["wall_seconds"], compute, row["score_mean"])
                )
    return lines


def _seed_mean(lines: Sequence[list[CurvePoint]]) -> list[CurvePoint]:
    """The point-wise mean over seeds of curves with the same fractions (fractions every seed has)."""
    common = (
        sorted(set.intersection(*({point.fraction for point in line} for line in lines))) if lines else []
    )
    merged = []
    for fraction in common:
        points = [next(point for point in line if point.fraction == fraction) for line in lines]
        merged.append(
            CurvePoint(
                fraction,
                *(
                    float(np.mean([getattr(point, name) for point in points]))
                    for name in ("updates", "wall_seconds", "compute_seconds", "score")
                ),
            )
        )
    return merged


def _curve_runs(results: Sequence[RunResult]) -> dict[str, list[RunResult]]:
    """Per algorithm of :data:`CURVE_ALGORITHMS`, its runs with curves (P3 itself, not its ablations)."""
    chosen: dict[str, list[RunResult]] = {}
    for result in sorted(results, key=lambda result: (result.seed, result.run_id)):
        if result.algorithm not in CURVE_ALGORITHMS or not result.curves:
            continue
        if result.is_p3_family and result.variant != P3_OWN_VERSION:
            continue
        chosen.setdefault(result.algorithm, []).append(result)
    return chosen


def _method_label(result: RunResult) -> str:
    unit = (result.curves or {}).get("unit", "updates")
    return f"{ALGORITHM_NAMES.get(result.algorithm, result.algorithm)} ({unit})"


def learning_curve_figure(setting: DatasetSetting, results: Sequence[RunResult]) -> Figure | None:
    """Fig. 3 for one dataset setting: real normalized score against updates (each learner in its own unit, log
    axis) and against learner wall clock, for every learner with ``curves.json``, the mean over seeds; ``None``
    when no run of the setting has curves."""
    runs = _curve_runs([result for result in results if result.setting == setting])
    if not runs:
        return None
    figure = Figure(layout="constrained", figsize=(11.0, 4.4))
    by_updates, by_wall = figure.add_subplot(1, 2, 1), figure.add_subplot(1, 2, 2)
    for algorithm in CURVE_ALGORITHMS:
        if algorithm not in runs:
            continue
        lines = [curve_points(result) for result in runs[algorithm]]
        colour, label = CURVE_COLOURS[algorithm], _method_label(runs[algorithm][0])
        second = SECOND_LINES["p3" if algorithm == "p3" else "baseline"]
        for key, style, name in (("best", "-o", "best"), ("second", "--", second)):
            merged = _seed_mean([line[key] for line in lines if line[key]])
            if not merged:
                continue
            scores = [point.score for point in merged]
            by_updates.plot(
                [point.updates for point in merged], scores, style, color=colour, label=f"{label}: {name}"
            )
            by_wall.plot([point.wall_seconds / 60 for point in merged], scores, style, color=colour)
    by_updates.set_xscale("symlog", linthresh=1.0)
    by_updates.set_xlabel("updates, in each learner's own unit (symlog)")
    by_wall.set_xlabel("learner wall clock (minutes; a baseline candidate's own)")
    for axes in (by_updates, by_wall):
        axes.set_ylabel("real D4RL normalized score")
        axes.grid(alpha=0.3)
    by_updates.legend(fontsize=6, loc="best")
    seeds = sorted({result.seed for found in runs.values() for result in found})
    figure.suptitle(
        f"{setting.label}: learning curves (paper Fig. 3), mean over seeds {','.join(map(str, seeds))}\n"
        f"solid: {BEST_LINE}; dashed: {SECOND_LINES['p3']} / a baseline's {SECOND_LINES['baseline']}",
        fontsize=9,
    )
    return figure


def compute_figure(results: Sequence[RunResult]) -> Figure | None:
    """Score against compute across methods: at each snapshot fraction, the best snapshot's real score (oracle)
    against the learner wall clock of all the method's candidates together, in units of P3's learner wall
    clock on the same data and seed (a grid of 3 at P3's budget each ends at 3), the mean over the settings and
    seeds that have a P3 run; ``None`` without curves and a P3 reference."""
    references = {
        (result.setting, result.seed): float((result.record.get("budget") or {})["learner_wall_seconds"])
        for result in results
        if result.variant == P3_OWN_VERSION
        and (result.record.get("budget") or {}).get("learner_wall_seconds")
    }
    runs = _curve_runs(results)
    drawn = False
    figure = Figure(layout="constrained", figsize=(6.4, 4.4))
    axes = figure.add_subplot()
    for algorithm in CURVE_ALGORITHMS:
        scaled = []
        for result in runs.get(algorithm, []):
            reference = references.get((result.setting, result.seed))
            if not reference:
                continue
            scaled.append(
                [
                    CurvePoint(
                        point.fraction,
                        point.updates,
                        point.wall_seconds,
                        point.compute_seconds / reference,
                        point.score,
                    )
                    for point in curve_points(result)["best"]
                ]
            )
        merged = _seed_mean([line for line in scaled if line])
        if not merged:
            continue
        drawn = True
        axes.plot(
            [point.compute_seconds for point in merged],
            [point.score for point in merged],
            "-o",
            color=CURVE_COLOURS[algorithm],
            label=f"{ALGORITHM_NAMES.get(algorithm, algorithm)} ({len(scaled)} run(s))",
        )
    if not drawn:
        return None
    axes.axvline(1.0, color="grey", linewidth=0.8, linestyle=":")
    axes.set_xlabel("learner wall clock of all candidates, in P3 runs on the same data and seed")
    axes.set_ylabel("real D4RL normalized score")
    axes.set_title(
        f"Score against compute across methods (mean over settings and seeds)\n{BEST_LINE}", fontsize=9
    )
    axes.legend(fontsize=7)
    axes.grid(alpha=0.3)
    return figure

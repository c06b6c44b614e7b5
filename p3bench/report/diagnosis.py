"""The files of ``p3bench diagnose``: ``diagnosis.json`` (every number), ``diagnosis.md`` (the tables) and
``diagnosis.png`` (the figure), all made from the JSON payload of
:func:`p3bench.evaluation.diagnosis.diagnose_runs`, so the Markdown and the figure regenerate from the JSON alone.

- ``diagnosis.md``: one row per run (the variants side by side: step rules, ablations), then per run one row
  per diagnosed policy, the behaviour-cloned start first, with the behaviour data's own errors beside them;
- ``diagnosis.png``: left, each policy's model return ``J^r`` against its real return over the same horizon
  (the start a star, the diagonal ``J^r = real``: points far above it are policies the model overrates);
  right, the open-loop error ``E(h)`` along each policy's own real trajectories against h (the start bold,
  the data dashed).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from p3bench.common.files import atomic_path, write_json
from p3bench.report.plots import OTHER_MARKERS, save_figure
from p3bench.report.tables import MISSING, markdown_table

JSON_FILE = "diagnosis.json"
MARKDOWN_FILE = "diagnosis.md"
FIGURE_FILE = "diagnosis.png"
#: One colour per run (matplotlib's default cycle), in the order the runs were given.
RUN_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink")


def _shown(value: float | None, digits: int = 1) -> str:
    return MISSING if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def _small(value: float | None) -> str:
    """Errors and uncertainties span orders of magnitude: three significant digits."""
    return MISSING if value is None or not np.isfinite(value) else f"{value:.3g}"


def _trio(values: dict[str, Any], show: Any = _small) -> str:
    return " / ".join(show(values[key]) for key in ("start", "pool_median", "data"))


def _comparison(runs: Sequence[dict[str, Any]], horizons: Sequence[int]) -> str:
    longest = len(horizons) - 1
    header = [
        "run",
        "variant",
        "pool policies",
        "start: real score",
        "start: J^r / gap",
        "pool: best / mean real score",
        "pool: mean J^r / mean gap",
        "pool below start",
        "Spearman(J^r, real)",
        "one-step MSE/Var: start / pool / data",
        f"E(h={horizons[longest]}): start / pool / data",
        "mean u: start / pool / data",
        "rho(u, error): start / pool / data",
    ]
    rows = []
    for run in runs:
        summary = run["summary"]
        open_loop = summary["open_loop_normalized_mse"]
        pool_open_loop = open_loop["pool_median"]
        rows.append(
            [
                run["run_id"],
                run["variant"],
                str(summary["pool_policies"]),
                _shown(summary["start_real_score"]),
                f"{_shown(summary['start_model_return'])} / {_shown(summary['start_gap'])}",
                f"{_shown(summary['pool_real_score_best'])} / {_shown(summary['pool_real_score_mean'])}",
                f"{_shown(summary['pool_model_return_mean'])} / {_shown(summary['pool_gap_mean'])}",
                MISSING
                if summary["pool_share_below_start"] is None
                else f"{summary['pool_share_below_start']:.0%}",
                _shown(summary["model_real_spearman"], 2),
                _trio(summary["one_step_state_mse"]),
                " / ".join(
                    _small(value)
                    for value in (
                        open_loop["start"][longest],
                        None if pool_open_loop is None else pool_open_loop[longest],
                        open_loop["data"][longest],
                    )
                ),
                _trio(summary["uncertainty_mean"]),
                _trio(summary["uncertainty_error_spearman"], lambda value: _shown(value, 2)),
            ]
        )
    return markdown_table(header, rows)


def _policy_rows(run: dict[str, Any], horizons: Sequence[int]) -> str:
    # a run whose horizon H is shorter than the episodes is compared with the real return over H steps
    truncated = any(policy["compared_return"] != policy["real_return"] for policy in run["policies"])
    header = [
        "#",
        "phase",
        "update",
        "J^r (model)",
        "J^u (model)",
        "real return",
        "score",
        *([f"real return over H={run['config']['horizon']}"] if truncated else []),
        "gap J^r - real",
        "one-step MSE/Var",
        "one-step reward error",
        *(f"E(h={h})" for h in horizons),
        f"reward error (h={horizons[-1]})",
        "mean u",
        "rho(u, error)",
    ]

    def error_cells(errors: dict[str, Any]) -> list[str]:
        open_loop = errors["open_loop"]
        return [
            _small(errors["one_step"]["state_mse"]),
            _small(errors["one_step"]["reward_error"]),
            *(_small(value) for value in open_loop["normalized_mse"]),
            _small(open_loop["reward_error"][-1]),
            _small(errors["uncertainty"]["mean"]),
            _shown(errors["uncertainty_error_spearman"], 2),
        ]

    rows = [
        [
            "data",
            "behaviour data",
            "",
            "",
            "",
            "",
            "",
            *([""] if truncated else []),
            "",
            *error_cells(run["reference"]),
        ]
    ]
    for policy in run["policies"]:
        model = policy["model"]
        rows.append(
            [
                "start" if policy["label"] == "start" else str(policy["index"]),
                "BC start" if policy["label"] == "start" else str(policy.get("phase", "")),
                "" if policy.get("update") is None else str(policy["update"]),
                f"{_shown(model['return_mean'])} ± {_shown(model['return_standard_error'])}",
                _shown(model["uncertainty_return_mean"]),
                _shown(policy["real_return"]) + ("" if policy["real_source"] == "evaluation" else "*"),
                _shown(policy["real_score"]),
                *([_shown(policy["compared_return"])] if truncated else []),
                _shown(policy["gap"]),
                *error_cells(policy["errors"]),
            ]
        )
    return markdown_table(header, rows)


def diagnosis_markdown(payload: dict[str, Any]) -> str:
    """``diagnosis.md`` from the JSON payload alone."""
    settings = payload["settings"]
    horizons = settings["horizons"]
    runs = payload["runs"]
    lines = [
        "# Model-exploitation diagnosis (`p3bench diagnose`)",
        "",
        f"{len(runs)} run(s). Per policy: {settings['episodes']} recorded real episodes, "
        f"{settings['model_rollouts']} model rollouts (the run's horizon H and kappa, from the dataset's initial "
        f"states, the same random numbers for every policy), open-loop horizons {', '.join(map(str, horizons))} "
        f"(at most {settings['open_loop_starts']} starts per policy and horizon). Every number is in "
        f"`{JSON_FILE}`; this file and `{FIGURE_FILE}` are made from it.",
        "",
        "How to read it: `gap` is the model return J^r minus the real return over the same horizon. Errors are along each policy's own "
        "real trajectories: MSE/Var and E(h) are the squared error of the model's predicted state over the "
        "training data's state variance (1 is the error of predicting the data's mean state), E(h) after "
        "h steps open loop with the real actions; reward errors are the model's minus the real (summed over the "
        "h steps), positive where the model promises more. `data` is the same along the behaviour data. Model "
        "exploitation reads as pool gaps far above the start's, with pool errors far above the data's and the "
        "start's, and a low Spearman(J^r, real).",
        "",
        "## The runs side by side",
        "",
        _comparison(runs, horizons),
    ]
    for run in runs:
        model = run["model"]
        evaluation = run["evaluation"]
        checked = evaluation["recorded_episodes_checked"]
        lines += [
            "",
            f"## {run['run_id']}",
            "",
            f"- variant {run['variant']}, run seed {run['run_seed']}, dataset {run['dataset']['name']} "
            f"({run['dataset']['size']} transitions, hash {str(run['dataset']['content_hash'])[:12]})",
            f"- model {model['directory']} (key {str(model['key'])[:16]}), {model['epochs']} epochs, stopped by "
            f"{model['stopped_by']}",
            f"- BC start: {run['start']['source']} ({run['start']['note']})",
            f"- gap against {run['gap_against']}",
            f"- real returns: {evaluation['note']}; * marks the recorded episodes' mean (seed {run['seed']})"
            + (
                f"; the first {checked} recorded episodes of each pool policy were checked against "
                f"evaluation.json: {evaluation['recorded_mismatches']} policies differ"
                if checked
                else ""
            ),
            f"- {run['real_steps']:,} real steps; {run['wall_seconds']['total']:.0f} s wall, "
            f"{run['cpu_seconds']['total']:.0f} s CPU in the diagnosing process",
            "",
            _policy_rows(run, horizons),
        ]
    return "\n".join(lines) + "\n"


def diagnosis_figure(payload: dict[str, Any]) -> Figure:
    """``diagnosis.png`` from the JSON payload alone (module docstring)."""
    figure = Figure(layout="constrained", figsize=(12.0, 5.0))
    scatter, errors = figure.subplots(1, 2)
    horizons = payload["settings"]["horizons"]
    everything: list[float] = []
    for number, run in enumerate(payload["runs"]):
        colour = RUN_COLOURS[number % len(RUN_COLOURS)]
        marker = "o" if number == 0 else OTHER_MARKERS[(number - 1) % len(OTHER_MARKERS)]
        for policy in run["policies"]:
            start = policy["label"] == "start"
            point = (policy["compared_return"], policy["model"]["return_mean"])
            everything += point
            scatter.scatter(
                *point,
                marker="*" if start else marker,
                s=220 if start else 24,
                color=colour,
                edgecolors="black" if start else "none",
                zorder=3 if start else 2,
            )
            values = [
                np.nan if value is None else value
                for value in policy["errors"]["open_loop"]["normalized_mse"]
            ]
            errors.plot(
                horizons,
                values,
                color=colour,
                linewidth=2.4 if start else 0.6,
                alpha=1.0 if start else 0.35,
                zorder=3 if start else 2,
            )
        data = [
            np.nan if value is None else value for value in run["reference"]["open_loop"]["normalized_mse"]
        ]
        errors.plot(horizons, data, color=colour, linestyle="--", linewidth=1.6)
        scatter.scatter([], [], marker=marker, color=colour, label=f"{run['variant']}: pool")
        scatter.scatter(
            [], [], marker="*", s=120, color=colour, edgecolors="black", label=f"{run['variant']}: BC start"
        )
        errors.plot([], [], color=colour, linewidth=0.8, label=f"{run['variant']}: pool policies")
    errors.plot([], [], color="black", linewidth=2.4, label="BC start (bold)")
    errors.plot([], [], color="black", linestyle="--", linewidth=1.6, label="behaviour data")
    finite = [value for value in everything if np.isfinite(value)]
    if finite:
        low, high = min(finite), max(finite)
        scatter.plot([low, high], [low, high], color="grey", linewidth=0.8, label="J^r = real return")
    scatter.set_xlabel("real return over the run's horizon H (MuJoCo)")
    scatter.set_ylabel("model return J^r (Eq. 4, the run's horizon)")
    scatter.set_title("model return against real return", fontsize=10)
    scatter.legend(fontsize=7, loc="best")
    scatter.grid(alpha=0.3)
    errors.set_xscale("log")
    errors.set_yscale("log")
    errors.set_xlabel("open-loop horizon h (real actions from real states)")
    errors.set_ylabel("E(h): state MSE / Var(s) along the policy's real trajectories")
    errors.set_title("model error along each policy's own trajectories", fontsize=10)
    errors.legend(fontsize=7, loc="best")
    errors.grid(alpha=0.3, which="both")
    return figure


def write_diagnosis(payload: dict[str, Any], output: str | Path) -> list[Path]:
    """Write ``diagnosis.json``, ``diagnosis.md`` and ``diagnosis.png`` into ``output``; returns their paths."""
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    write_json(output / JSON_FILE, payload)
    with atomic_path(output / MARKDOWN_FILE) as temporary:
        temporary.write_text(diagnosis_markdown(payload))
    save_figure(diagnosis_figure(payload), output / FIGURE_FILE)
    return [output / JSON_FILE, output / MARKDOWN_FILE, output / FIGURE_FILE]

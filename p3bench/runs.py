"""Run records: where a learner's run lives, and what it records about itself.

A run directory ``$P3BENCH_HOME/runs/<run id>/`` holds ``run.json`` (the full config, seed, dataset and
model identity, package versions, wall time and budget), the learner's checkpoint while it runs, and its
result: ``pool.pt`` (weights) and ``pool.json`` (every policy's metadata).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from p3bench import paths
from p3bench.common.files import as_json_values, read_json, write_json
from p3bench.common.provenance import machine_record, package_versions
from p3bench.errors import P3BenchError

RUN_RECORD = "run.json"

#: Config fields whose behaviour before they existed is not their default: a stored config (a run record, an
#: estimate) without the field ran with this value (model rollouts clipped nothing before session 28; the
#: scalarization ablation kept the last 2 T_l policies of each weight vector before session 29).
PREDATED_BEHAVIOUR: dict[str, Any] = {"clip_observations": False, "scalarization_pool": "trajectory"}


def run_id(algorithm: str, dataset: str, preset: str, seed: int, dataset_size: int | None = None) -> str:
    """The deterministic id of a run, so that ``--resume`` finds it: ``p3-hopper-random-quick-s0``.

    A dataset size chosen by hand (not the preset's) is part of the id: ``p3-hopper-random-paper-s0-n200000``.
    """
    size = f"-n{dataset_size}" if dataset_size is not None else ""
    return f"{algorithm}-{dataset.replace('@', '_at_')}-{preset}-s{seed}{size}"


def run_directory(identifier: str) -> Path:
    return paths.runs_dir() / identifier


def resolve_run(reference: str) -> Path:
    """A run by id (under ``$P3BENCH_HOME/runs``) or by path."""
    candidate = Path(reference)
    directory = candidate if (candidate / RUN_RECORD).exists() else run_directory(reference)
    if not (directory / RUN_RECORD).exists():
        known = (
            sorted(p.name for p in paths.runs_dir().glob("*") if (p / RUN_RECORD).exists())
            if paths.runs_dir().exists()
            else []
        )
        raise P3BenchError(
            f"No run '{reference}' (looked in {directory}).",
            "pass a run id from 'p3bench run' output" + (f", e.g. {known[0]}" if known else "") + ".",
        )
    return directory


def start_record(directory: Path, payload: dict[str, Any]) -> dict[str, Any]:
    """Write the run record at the start of a run (status ``running``)."""
    record = {
        **payload,
        "status": "running",
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "package_versions": package_versions(),
        "machine": machine_record(),
    }
    write_json(directory / RUN_RECORD, record)
    return record


def finish_record(directory: Path, record: dict[str, Any], **results: Any) -> dict[str, Any]:
    """Mark the run complete with its results (budget spent, wall time, summaries)."""
    record = {**record, **results, "status": "complete", "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    write_json(directory / RUN_RECORD, record)
    return record


@contextmanager
def failures_recorded(directory: Path, record: dict[str, Any]) -> Iterator[None]:
    """Around a learner: if it raises (or is interrupted), the record says ``failed`` / ``interrupted`` with the
    error, instead of staying ``running`` forever."""
    try:
        yield
    except BaseException as error:
        status = "interrupted" if isinstance(error, KeyboardInterrupt) else "failed"
        write_json(
            directory / RUN_RECORD,
            {
                **record,
                "status": status,
                "error": f"{type(error).__name__}: {error}",
                "stopped": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            },
        )
        raise


def read_record(directory: Path) -> dict[str, Any]:
    return read_json(directory / RUN_RECORD)


def run_model_candidates(record: dict[str, Any]) -> list[Path]:
    """Where a run's dynamics model may be on this machine: the directory its record names, then the same name
    under :func:`p3bench.paths.models_dir` (a run made elsewhere); ``[]`` when the record names no model."""
    recorded = (record.get("model") or {}).get("directory")
    if not recorded:
        return []
    return list(dict.fromkeys([Path(recorded), paths.models_dir() / Path(recorded).name]))


def config_differences(
    stored: dict[str, Any], config: Any, ignore: Iterable[str] = ()
) -> dict[str, tuple[Any, Any]]:
    """The fields where a stored config (``as_dict`` in a record) differs from the dataclass ``config``, as
    ``{field: (stored, now)}``; empty when they agree.

    A field the stored config predates counts as its default, which keeps the behaviour from before the field,
    except those of :data:`PREDATED_BEHAVIOUR`, whose earlier behaviour differs from their default. Fields in
    ``ignore`` (e.g. a budget that a resume may raise) are not compared.
    """
    defaults = {
        field.name: field.default
        for field in dataclasses.fields(config)
        if field.default is not dataclasses.MISSING
    }
    defaults.update({k: v for k, v in PREDATED_BEHAVIOUR.items() if k in defaults})
    before = {**as_json_values(defaults), **as_json_values(stored)}
    now = as_json_values(dataclasses.asdict(config))
    skipped = set(ignore)
    return {
        key: (before.get(key), value)
        for key, value in now.items()
        if key not in skipped and before.get(key) != value
    } | {key: (value, None) for key, value in before.items() if key not in now and key not in skipped}

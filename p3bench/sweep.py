"""``p3bench sweep``: every (dataset, seed) chain of a comparison, resumable, on this machine or a Ray cluster.

A *cell* is one (dataset, seed) chain of the stages of :mod:`p3bench.pipeline`: data -> model -> every learner
-> its evaluation, then the cell's offline selection. The driver plans the cells (what is cached, the core-hours
their stages cost at measured rates), hands the unfinished ones to an executor and writes what each returns
under the results directory:

- ``local`` (default): one chain per core, each in its own spawned process with 1 torch thread; a process that
  dies (``kill -9``, the out-of-memory killer) fails its cell within :data:`POLL_SECONDS`, the others go on.
- ``ray``: each chain a Ray task with declared CPUs (and GPUs); Ray is imported only here, in
  :func:`_run_on_ray` (``pip install "p3bench[ray]"``).

Either way a chain returns its *results* (run records, pool files, evaluations and its log, as bytes), never its
caches (datasets, models, checkpoints stay in the node's ``$P3BENCH_HOME``), and the driver writes them under
``--results``: nodes need no shared file system, and ``p3bench report --runs-dir RESULTS`` reads the directory
as it is (one run directory per learner; ``cells/`` and ``logs/`` hold no ``run.json`` and are not runs).
A local chain also sends each learner's results as soon as its evaluation is done, so a chain stopped later
(a kill, the end of a session) leaves its finished learners under ``--results``; a Ray chain returns them
when it ends. A rerun skips every learner whose results are already under ``--results``; inside a chain each stage is
skipped when its own resume rule says it is done, and an interrupted learner resumes from its checkpoint.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

from p3bench import paths
from p3bench.baselines import BASELINES
from p3bench.baselines.config import GRID_FIELDS, candidate_grid
from p3bench.common import provenance
from p3bench.common.files import atomic_path, read_json
from p3bench.common.progress_log import ProgressLog
from p3bench.common.workers import (
    POLL_SECONDS,
    check_spawn_allowed,
    describe_exit,
    environment_of_children,
    exit_with_parent,
    quiet_on_termination,
    start_ignoring_interrupts,
    worker_count,
)
from p3bench.data.dataset import OfflineDataset
from p3bench.data.names import parse_dataset_name
from p3bench.dynamics.training import CHECKPOINT_FILE, METADATA_FILE, committed_training, training_progress
from p3bench.errors import P3BenchError
from p3bench.evaluation.curves import CURVES_FILE, DEFAULT_CURVE_EPISODES
from p3bench.evaluation.run import EVALUATION_FILE, estimates_current
from p3bench.pipeline import (
    UNCLIPPED_RUN_FIX,
    DataInput,
    EvaluationInput,
    LearnerInput,
    ModelInput,
    SelectionInput,
    check_resume,
    data_done,
    data_stage,
    difference_notes,
    estimator_ensembles,
    evaluation_done,
    evaluation_stage,
    learner_config,
    learner_done,
    learner_id,
    learner_spent_seconds,
    learner_stage,
    matched_minutes,
    model_done,
    model_stage,
    needs_model,
    p3_learner_reference,
    pool_files,
    ran_unclipped,
    same_ensemble,
    selection_stage,
    settings_differences,
)
from p3bench.runs import RUN_RECORD, run_directory, run_id
from p3bench.snapshots import SNAPSHOT_DIRECTORY

#: The learners a sweep runs by default, in chain order (P3 first: the baselines may take its wall clock).
DEFAULT_ALGORITHMS = ("p3", "mopo", "morel", "td3bc", "bc")
EXECUTORS = ("local", "ray")
#: How the baselines' wall-clock budget is set: ``p3``: each candidate gets ``p3_multiple`` times P3's learner
#: wall clock on the same data and seed (issue 16, item 2: x1 is compute-matched, so a grid of 3 costs 3 P3 runs);
#: ``preset``: the preset's own budget.
BASELINE_BUDGETS = ("p3", "preset")
CELLS_DIRECTORY = "cells"
LOGS_DIRECTORY = "logs"
RAY_HINT = 'install it with: pip install "p3bench[ray]"'


@dataclass(frozen=True)
class ChainSpec:
    """Everything one (dataset, seed) chain needs; picklable, so it travels to a process or a Ray node.

    :param skip: run ids whose results the driver already holds (their learner and evaluation are skipped).
    :param overrides: per algorithm, config fields to change (tests use tiny learners).
    :param grids: the baselines run their candidate grids (:func:`~p3bench.baselines.config.candidate_grid`),
        unless ``overrides`` fix their sweep or its field.
    :param p3_multiple: with ``baseline_budget="p3"``, each candidate's budget in P3 learner wall clocks.
    :param p3_reference: P3's run and learner wall clock when already known (its results are held).
    :param curve_episodes: real episodes per learning-curve snapshot.
    :param held_learners: result files (``IDENTIFIER/FILE``, as under ``--results``) of learners that the driver
        holds finished but not yet evaluated; the chain puts them in its run directories before any stage, so a
        node with an empty cache (a new machine, a Ray worker) evaluates them instead of training them again.
    """

    dataset: str
    seed: int
    algorithms: tuple[str, ...]
    preset: str = "quick"
    size: int | None = None
    device: str = "cpu"
    episodes: int = 10
    selection_episodes: int = 3
    fqe_preset: str = "quick"
    baseline_budget: str = "p3"
    estimators: tuple[str, ...] = ()
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    model_overrides: Mapping[str, Any] = field(default_factory=dict)
    skip: tuple[str, ...] = ()
    grids: bool = True
    p3_multiple: float = 1.0
    p3_reference: Mapping[str, Any] | None = None
    curve_episodes: int = DEFAULT_CURVE_EPISODES
    held_learners: Mapping[str, bytes] = field(default_factory=dict)

    @property
    def cell(self) -> str:
        return f"{self.dataset}-s{self.seed}"

    def learner_overrides(self, algorithm: str) -> dict[str, Any]:
        """A learner's config fields to change: the given ones; for a baseline also its candidate grid
        (``grids``) and, under ``baseline_budget="p3"``, a per-candidate budget scope and its P3 multiple (the
        minutes themselves are known only once P3 has run, so they are not part of the run id)."""
        overrides = dict(self.overrides.get(algorithm, {}))
        if algorithm not in BASELINES:
            return overrides
        grid = candidate_grid(algorithm, self.dataset)
        fixed = {"sweep", GRID_FIELDS.get(algorithm, ("sweep",))[0]} & set(overrides)
        if self.grids and grid and not fixed:
            overrides["sweep"] = grid
        if self.baseline_budget == "p3":
            overrides.setdefault("budget_scope", "candidate")
            overrides.setdefault("budget_p3_multiple", self.p3_multiple)
        return overrides

    @property
    def env(self) -> str:
        return parse_dataset_name(self.dataset).env

    def learner_config(self, algorithm: str) -> Any:
        """The config a learner of this chain runs under (a held or cached run of another counts as not done)."""
        return learner_config(
            algorithm, self.dataset, self.env, self.preset, self.learner_overrides(algorithm)
        )

    def run_ids(self) -> dict[str, str]:
        """Each learner's run id, as ``p3bench run`` names it."""
        return {
            algorithm: learner_id(
                algorithm,
                self.dataset,
                self.preset,
                self.seed,
                self.size,
                self.learner_overrides(algorithm),
                self.model_overrides,
            )
            for algorithm in self.algorithms
        }

    def evaluation_input(self, directory: Path, dataset: OfflineDataset | None = None) -> EvaluationInput:
        """The evaluation of the learner run in ``directory`` at this chain's settings (one process)."""
        return EvaluationInput(
            directory,
            self.episodes,
            self.selection_episodes,
            self.fqe_preset,
            self.device,
            self.seed,
            workers=1,
            dataset=dataset,
            progress=False,
            estimators=self.estimators,
            curve_episodes=self.curve_episodes,
        )


@dataclass(frozen=True)
class ChainResult:
    """What a chain hands back: its state, its error (one line), its result files and each stage's seconds.

    :param files: ``"<run id>/<file>"`` or ``"logs/<cell>.log"`` -> content.
    :param stages: ``(stage, seconds, skipped)`` in the order they ran.
    """

    cell: str
    finished: bool
    error: str | None
    files: Mapping[str, bytes]
    stages: tuple[tuple[str, float, bool], ...]
    wall_seconds: float


def _one_line(error: BaseException) -> str:
    text = str(error) if isinstance(error, P3BenchError) else f"{type(error).__name__}: {error}"
    return " ".join(text.split())


def run_chain(
    spec: ChainSpec,
    report: Callable[[str], None] | None = None,
    deliver: Callable[[dict[str, bytes]], None] | None = None,
) -> ChainResult:
    """Run one chain, skipping every stage that is done; never raises for a failed stage (the result says).

    :param report: called with each stage's name as it starts (the live table's state).
    :param deliver: called with a learner's result files as soon as its evaluation is done, so that a chain
        stopped later (a kill, the end of a session) leaves its finished learners under ``--results``; the
        result then carries only the learners not delivered (and the log).
    """
    started = time.perf_counter()
    log_path = paths.home() / "sweep-logs" / f"{spec.cell}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    lock = log_path.with_suffix(".lock")
    holder = _claim_cell(lock)
    if holder is not None:  # before any work: a second sweep of the cell would share its log and selection
        message = (
            f"cell {spec.cell} is being run by another sweep on this machine (pid {holder}); run this sweep's "
            "learners when it ends, or in another $P3BENCH_HOME (README, 'Sweeps': one cell on two cores)"
        )
        return ChainResult(spec.cell, False, message, {}, (), time.perf_counter() - started)
    try:
        return _run_claimed_chain(spec, log_path, started, report, deliver)
    finally:
        lock.unlink(missing_ok=True)


def _claim_cell(lock: Path) -> int | None:
    """Take the cell's lock file (its holder's pid) for this process; return the pid of a live process that holds
    it instead, or ``None`` once taken. A lock whose process is gone (a chain killed with ``kill -9``) is taken over."""
    holder = 0
    for _ in range(2):
        try:
            descriptor = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                holder = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                holder = 0
            if holder and holder != os.getpid() and _alive(holder):
                return holder
            lock.unlink(missing_ok=True)  # stale: its process died
            continue
        with os.fdopen(descriptor, "w") as handle:
            handle.write(str(os.getpid()))
        return None
    return holder  # taken again between our takeover and our claim: another sweep has it


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _run_claimed_chain(
    spec: ChainSpec,
    log_path: Path,
    started: float,
    report: Callable[[str], None] | None,
    deliver: Callable[[dict[str, bytes]], None] | None,
) -> ChainResult:
    """:func:`run_chain` once the cell is this process's."""
    stages: list[tuple[str, float, bool]] = []
    error: str | None = None
    delivered: set[str] = set()

    def hand_over(identifier: str) -> None:
        if deliver is not None:
            deliver(_learner_files(identifier))
            delivered.add(identifier)

    # appended, so a rerun of the cell (other learners, a resume after a kill) keeps the earlier runs' logs;
    # progress bars keep their latest state, not every redraw (ProgressLog)
    with open(log_path, "a") as file:
        log = ProgressLog(file)
        log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')}: learners {','.join(spec.algorithms)} ===\n")
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):  # type: ignore[type-var]
            try:
                _run_stages(spec, stages, report or (lambda stage: None), hand_over)
            except Exception as failure:  # the cell fails; the sweep goes on
                traceback.print_exc(file=log)  # type: ignore[arg-type]
                error = _one_line(failure)
        log.close()
    files = _result_files(spec, delivered)
    files[f"{LOGS_DIRECTORY}/{spec.cell}.log"] = log_path.read_bytes()
    return ChainResult(spec.cell, error is None, error, files, tuple(stages), time.perf_counter() - started)


def _timed(name: str, report: Callable[[str], None]) -> float:
    """Say that stage ``name`` starts; return its start time."""
    report(name)
    return time.perf_counter()


def _run_stages(
    spec: ChainSpec,
    stages: list[tuple[str, float, bool]],
    report: Callable[[str], None],
    hand_over: Callable[[str], None],
) -> None:
    identifiers = spec.run_ids()
    place_held_learners(spec)
    todo = [algorithm for algorithm in spec.algorithms if identifiers[algorithm] not in spec.skip]
    if not todo:
        return
    data_input = DataInput(spec.dataset, spec.preset, spec.size, workers=1)
    start = _timed("data", report)
    cached = data_done(data_input)
    data = data_stage(data_input)
    stages.append(("data", time.perf_counter() - start, cached))
    model_input = ModelInput(
        data,
        spec.preset,
        spec.seed,
        spec.device,
        train=any(needs_model(algorithm) for algorithm in todo),
        overrides=dict(spec.model_overrides),
        progress=False,
    )
    unfinished = [a for a in todo if (run_directory(identifiers[a]) / "checkpoint.pt").exists()]
    dataset_hash = data.dataset.content_hash() if unfinished else None
    for algorithm in unfinished:  # a checkpoint of other settings is refused before the model stage trains
        directory = run_directory(identifiers[algorithm])
        config = spec.learner_config(algorithm)
        if not learner_done(directory, config, spec.env):
            ensemble = model_input.directory if needs_model(algorithm) else None
            check_resume(directory, config, ensemble, dataset_hash, data.env)
    start = _timed("model", report)
    cached = model_done(model_input)
    model = model_stage(model_input)
    stages.append(("model", time.perf_counter() - start, cached))
    extras = _extra_ensembles(spec, model_input.train)
    # read the evaluations only when an estimator needs an ensemble of its own (most chains have none)
    directories = [
        run_directory(identifiers[algorithm])
        for algorithm in (todo if extras else [])
        if not evaluation_done(spec.evaluation_input(run_directory(identifiers[algorithm]), data.dataset))
    ]
    for preset, overrides, seed in extras:
        if not _ensemble_needed(spec, (preset, overrides, seed), directories, data.dataset):
            continue
        # an evaluation would train it inside itself (hours) before writing anything: a stage of its own
        name = estimator_ensemble_stage(preset, overrides, seed)
        start = _timed(name, report)
        extra = ModelInput(data, preset, seed, spec.device, overrides=overrides, progress=False)
        cached = model_done(extra)
        model_stage(extra)
        stages.append((name, time.perf_counter() - start, cached))
    reference = spec.p3_reference
    for algorithm in todo:
        overrides = spec.learner_overrides(algorithm)
        budget_reference = None
        if algorithm in BASELINES and spec.baseline_budget == "p3":
            if reference is None:  # check_baseline_budget refuses this before any work; a chain says it too
                raise P3BenchError(
                    f"{algorithm}'s budget is P3's learner wall clock, but P3 has not run on {spec.cell}.",
                    "put p3 first in --algos, or pass --baseline-budget preset.",
                )
            overrides.setdefault("budget_minutes", matched_minutes(reference, spec.p3_multiple))
            budget_reference = {**reference, "multiple": spec.p3_multiple}
        learner_input = LearnerInput(
            algorithm,
            data,
            model,
            spec.preset,
            spec.seed,
            spec.device,
            False,
            spec.size,
            overrides,
            budget_reference,
            dict(spec.model_overrides),
        )
        directory = learner_input.directory
        start = _timed(f"{algorithm} learner", report)
        cached = learner_done(
            directory,
            learner_config(algorithm, spec.dataset, data.env, spec.preset, overrides),
            data.env,
        )
        if not cached:
            resume = (directory / "checkpoint.pt").exists()
            learner_stage(replace(learner_input, resume=resume))
        stages.append((f"{algorithm} learner", time.perf_counter() - start, cached))
        if algorithm == "p3" and spec.baseline_budget == "p3":
            reference = p3_learner_reference(directory)
        evaluation_input = spec.evaluation_input(directory, data.dataset)
        start = _timed(f"{algorithm} evaluation", report)
        cached = evaluation_done(evaluation_input)
        if not cached:
            evaluation_stage(evaluation_input)
        stages.append((f"{algorithm} evaluation", time.perf_counter() - start, cached))
        hand_over(identifiers[algorithm])


#: The start of the name of a stage that trains an ensemble only the model-based estimators use.
ESTIMATOR_ENSEMBLE_STAGE = "estimators' ensemble"


def estimator_ensemble_stage(preset: str, overrides: Mapping[str, Any], seed: int) -> str:
    """The stage name of an ensemble that only the model-based estimators use (priced as a model): its preset,
    the fields it changes and its seed, so that two such ensembles of one cell never share a row."""
    changes = "".join(f", {name}={value}" for name, value in sorted(overrides.items()))
    return f"{ESTIMATOR_ENSEMBLE_STAGE} ({preset}{changes}, seed {seed})"


def _extra_ensembles(spec: ChainSpec, trains_own: bool) -> list[tuple[str, dict[str, Any], int]]:
    """The ensembles of the chain's model-based estimators (:func:`~p3bench.pipeline.estimator_ensembles`)
    other than the one its model stage trains (``trains_own``: a learner still to run needs the model; with
    every model-based learner held, the stage does not train it, so an estimator's use of it is an extra)."""
    own = (spec.preset, dict(spec.model_overrides), spec.seed)
    return [
        ensemble
        for ensemble in estimator_ensembles(spec.estimators, spec.seed)
        if not (trains_own and same_ensemble(ensemble, own))
    ]


def _ensemble_needed(
    spec: ChainSpec,
    ensemble: tuple[str, dict[str, Any], int],
    directories: Sequence[Path],
    dataset: OfflineDataset | None,
) -> bool:
    """Whether an evaluation still to run in ``directories`` computes an estimator that rolls out in
    ``ensemble``: not when each of them already stores that estimator's current estimate, which it reuses
    (an evaluation redone for another reason, e.g. one more estimator, keeps it)."""
    specs = tuple(
        text
        for text in spec.estimators
        if any(same_ensemble(ensemble, other) for other in estimator_ensembles((text,), spec.seed))
    )
    for directory in directories:
        try:
            stored = read_json(directory / EVALUATION_FILE)
        except (OSError, ValueError):
            return True
        if not estimates_current(stored.get("offline") or {}, specs, stored.get("env"), dataset, spec.seed):
            return True
    return False


def place_held_learners(spec: ChainSpec) -> None:
    """Write ``spec.held_learners`` into this node's run directories, each run whose directory does not hold
    a finished learner already (a finished local run is left as it is; an unfinished checkpoint there is
    replaced by the finished run)."""
    by_run: dict[str, dict[str, bytes]] = {}
    for name, content in spec.held_learners.items():
        identifier, _, relative = name.partition("/")
        by_run.setdefault(identifier, {})[relative] = content
    for identifier, files in by_run.items():
        directory = run_directory(identifier)
        if learner_done(directory):
            continue
        (directory / "checkpoint.pt").unlink(missing_ok=True)
        write_files(files, directory)


def _learner_files(identifier: str, directory: Path | None = None) -> dict[str, bytes]:
    """The small result files of one finished learner (pool, run record, snapshots, curves, evaluation),
    named ``IDENTIFIER/FILE`` as under ``--results``; none for a learner that is not done. ``directory``:
    where the run is (default: this node's run directory)."""
    directory = run_directory(identifier) if directory is None else directory
    if not learner_done(directory):
        return {}
    names = [*pool_files(directory), RUN_RECORD]
    snapshots = directory / SNAPSHOT_DIRECTORY
    names += [f"{SNAPSHOT_DIRECTORY}/{name}" for name in pool_files(snapshots)]
    names += [name for name in (CURVES_FILE, EVALUATION_FILE) if (directory / name).exists()]
    return {f"{identifier}/{name}": (directory / name).read_bytes() for name in names}


def _result_files(spec: ChainSpec, delivered: set[str]) -> dict[str, bytes]:
    """The small result files of every finished learner of the chain that the driver does not hold yet
    (neither held before the chain nor ``delivered`` during it)."""
    files: dict[str, bytes] = {}
    for identifier in spec.run_ids().values():
        if identifier not in spec.skip and identifier not in delivered:
            files.update(_learner_files(identifier))
    return files


def write_files(files: Mapping[str, bytes], results: Path) -> None:
    """Write result files under ``results`` atomically, each run's ``evaluation.json`` last (its presence
    marks the run's results complete)."""
    for name in sorted(files, key=lambda name: (name.endswith(EVALUATION_FILE), name)):
        with atomic_path(results / name) as temporary:
            temporary.write_bytes(files[name])


def results_done(results: Path, identifier: str, config: Any = None, env: str | None = None) -> bool:
    """The driver's resume rule for one learner: its run (made under ``config``, when given:
    :func:`~p3bench.pipeline.learner_done`), pool and evaluation are under ``results``."""
    directory = results / identifier
    return learner_done(directory, config, env) and (directory / EVALUATION_FILE).exists()


# --- the plan --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Estimate:
    """Seconds on one core for one stage, and where the number comes from (``None``: no measurement)."""

    seconds: float | None
    source: str


@dataclass(frozen=True)
class CellPlan:
    """A cell of the sweep: its chain, which stages are cached, and the estimated cost of the rest."""

    spec: ChainSpec
    cached: Mapping[str, bool]
    estimates: Mapping[str, Estimate]

    @property
    def done(self) -> bool:
        """Every learner's results are held under ``--results`` (finished in the cache is not enough: the
        chain still has to hand its results over)."""
        return set(self.spec.run_ids().values()) <= set(self.spec.skip)

    @property
    def todo(self) -> list[str]:
        """The stages still to run."""
        return [stage for stage, value in self.cached.items() if not value]

    @property
    def unmeasured(self) -> list[str]:
        """The stages still to run that have no measurement (not in :attr:`measured_seconds`)."""
        return [stage for stage in self.todo if self.estimates[stage].seconds is None]

    @property
    def measured_seconds(self) -> float:
        """The estimated seconds of the stages still to run that have a measurement."""
        return sum(self.stage_seconds().values())

    def stage_seconds(self) -> dict[str, float]:
        """:attr:`measured_seconds` by kind of stage: ``data``, ``model``, ``learners``, ``evaluations``."""
        kinds = {"data": 0.0, "model": 0.0, "learners": 0.0, "evaluations": 0.0}
        for stage in self.todo:
            kind = "model" if stage.startswith(ESTIMATOR_ENSEMBLE_STAGE) else stage
            kind = kind if kind in ("data", "model") else stage.split()[-1] + "s"
            kinds[kind] += self.estimates[stage].seconds or 0.0
        return kinds


def _stored_records(directories: Sequence[Path]) -> list[tuple[dict[str, Any], dict[str, Any] | None]]:
    """``(run.json, evaluation.json or None)`` of every complete run under the given directories."""
    found = []
    for root in directories:
        for directory in sorted(root.iterdir()) if root.is_dir() else []:
            try:
                record = read_json(directory / RUN_RECORD)
                evaluation = (
                    read_json(directory / EVALUATION_FILE) if (directory / EVALUATION_FILE).exists() else None
                )
            except (OSError, ValueError):
                continue
            if record.get("status") == "complete":
                found.append((record, evaluation))
    return found


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def _evaluation_seconds(wall: Mapping[str, float]) -> float | None:
    """What a stored evaluation cost in all: its parts' seconds (real episodes, FQE, each offline estimator,
    curves) summed, or its ``total`` if larger. ``total`` alone is the last ``eval`` invocation's time, which
    for an evaluation that a later ``eval`` extended (one estimator added, the rest reused) is far less."""
    parts = [float(seconds) for name, seconds in wall.items() if name != "total" and seconds is not None]
    total = wall.get("total")
    if not parts and total is None:
        return None
    return max(sum(parts), float(total or 0.0))


class Rates:
    """Measured seconds per stage, from stored run records (``reports/runs`` and the results directory).

    A learner's or evaluation's cost is the mean over runs of the same algorithm and preset on the same dataset
    and size when there are any, else on other datasets (said so); a model's is its training seconds per
    transition, scaled to the dataset's size.
    """

    def __init__(
        self, directories: Sequence[Path], gemm_gflops: float | None = None, cpu: str | None = None
    ) -> None:
        """:param gemm_gflops: this machine's one-thread GEMM speed (default: measured, about 20 ms); a record
        from another CPU model that states its machine's speed has its seconds rescaled by the ratio, one from
        this CPU model or with no speed is taken as measured here (:meth:`speed_note` says how many were
        rescaled).
        :param cpu: this machine's CPU model (default: :func:`~p3bench.common.provenance.cpu_name`)."""
        self.records = _stored_records(directories)
        self.gemm_gflops = gemm_gflops if gemm_gflops is not None else provenance.gemm_gflops()
        self.cpu = cpu if cpu is not None else provenance.cpu_name()

    def _speed_ratio(self, *holders: Mapping[str, Any]) -> float | None:
        """Seconds there x this = seconds here: the recorded machine's GEMM speed over this one's (the first
        holder that records one: a model's own record, then its run's); 1 for a record of this CPU model, whose
        GEMM speed differs from this one's only by the load at the two moments (measured: 38-96 GFLOP/s on one
        AMD EPYC beside 0-2 busy processes), so its seconds carry over as they are; ``None`` when none records
        a speed."""
        for holder in holders:
            machine = holder.get("machine") or {}
            speed = machine.get("gemm_gflops_1_thread")
            if speed:
                return 1.0 if machine.get("cpu") == self.cpu else float(speed) / self.gemm_gflops
        return None

    def _rescaled(self, values: list[tuple[float, float | None]], source: str) -> Estimate:
        """The mean of ``(seconds, speed ratio)`` pairs, each rescaled to this machine where its ratio is known."""
        return Estimate(_mean([value * (ratio or 1.0) for value, ratio in values]), source)

    def speed_note(self) -> str:
        """One line: how many stored records were rescaled to this machine's speed, and by how much."""
        ratios = [self._speed_ratio(record) for record, _ in self.records]
        same = sum((record.get("machine") or {}).get("cpu") == self.cpu for record, _ in self.records)
        other = [
            ratio
            for ratio, (record, _) in zip(ratios, self.records, strict=True)
            if ratio is not None and (record.get("machine") or {}).get("cpu") != self.cpu
        ]
        note = (
            f"machine: {len(other)} of {len(ratios)} stored run(s) record another CPU's GEMM speed and are "
            f"rescaled to this one's ({self.gemm_gflops:.0f} GFLOP/s on one thread now)"
        )
        if other:
            note += f"; they ran at x{_mean(other):.2f} of it"
        if same:
            note += f"; {same} ran on this CPU model ({self.cpu}) and are taken as measured"
        unknown = len(ratios) - len(other) - same
        if unknown:
            note += f"; {unknown} state no speed and are taken as measured (records before session 23)"
        return note

    def _matching(self, algorithm: str, preset: str) -> list[tuple[dict[str, Any], dict[str, Any] | None]]:
        return [
            pair
            for pair in self.records
            if pair[0].get("algorithm") == algorithm and pair[0].get("preset") == preset
        ]

    def _per_dataset(
        self, pairs: list[tuple[Any, Any]], dataset: str, size: int | None, value: Callable[[Any], Any]
    ) -> Estimate:
        measured = [
            (record, number)
            for record, number in ((pair[0], value(pair)) for pair in pairs)
            if number is not None
        ]
        same = [
            (number, self._speed_ratio(record))
            for record, number in measured
            if (record.get("dataset") or {}).get("name") == dataset
            and (size is None or (record.get("dataset") or {}).get("size") == size)
        ]
        if same:
            return self._rescaled(same, f"measured on this dataset ({len(same)} run(s))")
        if measured:
            other = [(number, self._speed_ratio(record)) for record, number in measured]
            return self._rescaled(other, f"measured on other datasets ({len(other)} run(s))")
        return Estimate(None, "no measurement")

    def learner(self, algorithm: str, preset: str, dataset: str, size: int | None) -> Estimate:
        return self._per_dataset(
            self._matching(algorithm, preset),
            dataset,
            size,
            lambda pair: (pair[0].get("budget") or {}).get("learner_wall_seconds"),
        )

    def evaluation(self, algorithm: str, preset: str, dataset: str, size: int | None) -> Estimate:
        return self._per_dataset(
            self._matching(algorithm, preset),
            dataset,
            size,
            lambda pair: _evaluation_seconds((pair[1] or {}).get("wall_seconds") or {}),
        )

    def model(
        self, preset: str, size: int | None, to_convergence: bool = True, precision: str = "float32"
    ) -> Estimate:
        """Training seconds of a model of ``size`` transitions, scaled by size from the stored runs' models.

        :param to_convergence: the sweep trains without an epoch or minute cap: only models that early-stopped
            measure that; without any, the capped ones give a floor, and the estimate says so.
        :param precision: the training's ``training_precision``: models trained in it when any are stored, else
            the others, and the estimate says that they were trained in another precision.
        """

        def trained_in(record: Mapping[str, Any]) -> str:
            config = (record.get("model") or {}).get("config") or {}
            return config.get("training_precision") or "float32"

        same = [pair for pair in self.records if trained_in(pair[0]) == precision]
        estimate = self._model(same or self.records, preset, size, to_convergence)
        if not same and estimate.seconds is not None:
            others = sorted({trained_in(record) for record, _ in self.records})
            estimate = Estimate(
                estimate.seconds, f"{estimate.source}, trained in {'/'.join(others)}, not {precision}"
            )
        return estimate

    def _model(
        self,
        records: list[tuple[dict[str, Any], dict[str, Any] | None]],
        preset: str,
        size: int | None,
        to_convergence: bool,
    ) -> Estimate:
        rates: dict[bool, dict[Any, tuple[float, float | None]]] = {True: {}, False: {}}
        for record, _ in records:
            model = record.get("model") or {}
            transitions = (record.get("dataset") or {}).get("size")
            if (
                size is not None
                and record.get("preset") == preset
                and model.get("wall_time_s")
                and transitions
            ):
                stopped = model.get("stopped_by") == "early_stopping"
                rates[stopped][model.get("directory")] = (
                    model["wall_time_s"] / transitions * size,
                    self._speed_ratio(model, record),
                )
        if not (rates[True] or rates[False]):
            return Estimate(None, "no measurement")
        if not to_convergence:
            every = {**rates[False], **rates[True]}
            return self._rescaled(list(every.values()), f"scaled by size from {len(every)} trained model(s)")
        if rates[True]:
            return self._rescaled(
                list(rates[True].values()), f"scaled by size from {len(rates[True])} early-stopped model(s)"
            )
        return self._rescaled(
            list(rates[False].values()),
            f"scaled by size from {len(rates[False])} capped model(s): a floor (early stopping takes longer)",
        )


def stored_run_folders(reports: Path) -> tuple[Path, ...]:
    """``reports/runs`` and every ``reports/*/runs`` (runs stored beside an issue's report), sorted."""
    return tuple(sorted({reports / "runs", *reports.glob("*/runs")}))


@dataclass(frozen=True)
class SweepConfig:
    """A sweep: the cells (datasets x seeds), the learners and settings of every chain, and where it runs.

    :param results: where the results are written (``p3bench report --runs-dir`` reads it).
    :param workers: chains at a time (local: capped at the CPUs; ray: the local cluster's CPUs when none runs).
    :param gpus: GPUs each Ray task declares.
    :param rates_from: directories of stored runs whose measured rates make the estimate (and ``results``);
        by default every ``runs`` folder under ``reports/`` (:func:`stored_run_folders`).
    """

    datasets: tuple[str, ...]
    seeds: tuple[int, ...]
    results: Path
    algorithms: tuple[str, ...] = DEFAULT_ALGORITHMS
    preset: str = "quick"
    size: int | None = None
    executor: str = "local"
    address: str | None = None
    workers: int | None = None
    gpus: float = 0.0
    device: str = "cpu"
    episodes: int = 10
    selection_episodes: int = 3
    fqe_preset: str | None = None
    baseline_budget: str = "p3"
    estimators: tuple[str, ...] = ()
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    model_overrides: Mapping[str, Any] = field(default_factory=dict)
    rates_from: tuple[Path, ...] = field(default_factory=lambda: stored_run_folders(Path("reports")))
    refresh_seconds: float = 5.0
    grids: bool = True
    p3_multiple: float = 1.0
    curve_episodes: int = DEFAULT_CURVE_EPISODES


def _p3_known(results: Path, spec: ChainSpec) -> Mapping[str, Any] | None:
    """P3's run and learner wall clock (:func:`~p3bench.pipeline.p3_learner_reference`) when its results are
    already held."""
    identifier = spec.run_ids().get("p3") or run_id("p3", spec.dataset, spec.preset, spec.seed, spec.size)
    if results_done(results, identifier, spec.learner_config("p3"), spec.env):
        return p3_learner_reference(results / identifier)
    return None


def check_baseline_budget(algorithms: Sequence[str], baseline_budget: str) -> None:
    """``baseline_budget="p3"`` derives every baseline candidate's budget from P3's learner wall clock on the same
    data and seed, so p3 must be among the learners, before every baseline (a P3 run whose results are held is
    skipped, not rerun). Checked before any work.

    :raises P3BenchError: naming the fix.
    """
    baselines = [index for index, algorithm in enumerate(algorithms) if algorithm in BASELINES]
    if baseline_budget != "p3" or not baselines:
        return
    if "p3" not in algorithms or list(algorithms).index("p3") > baselines[0]:
        raise P3BenchError(
            "--baseline-budget p3 gives each baseline candidate P3's learner wall clock on the same data and "
            f"seed, but --algos {','.join(algorithms)} runs a baseline before P3.",
            "put p3 first in --algos (held P3 results are not rerun), or pass --baseline-budget preset.",
        )


def _less_spent(estimate: Estimate, spent: float) -> Estimate:
    """``estimate`` less the wall seconds a resumed learner's checkpoint has already spent (never below 0)."""
    if spent <= 0 or estimate.seconds is None:
        return estimate
    return Estimate(
        max(estimate.seconds - spent, 0.0),
        f"{estimate.source}; less {spent:.0f} s spent before (its checkpoint)",
    )


def _learner_estimate(
    spec: ChainSpec, algorithm: str, measured: Estimate, estimates: Mapping[str, Estimate]
) -> Estimate:
    """A learner's estimated seconds: for a baseline whose candidates each get ``p3_multiple`` times P3's wall
    clock, that times its candidate count times P3's learner wall clock (an upper bound: a candidate may finish
    its updates first); otherwise what the stored runs measured. P3's wall clock is the held P3 run's own when
    its results are held (``spec.p3_reference``, exactly what the budgets are made of), else P3's estimate."""
    if algorithm not in BASELINES or spec.baseline_budget != "p3":
        return measured
    if spec.p3_reference is not None:
        seconds = float(spec.p3_reference["learner_wall_seconds"])
        p3 = Estimate(seconds, f"{seconds:.0f} s, the held run {spec.p3_reference['run']}")
    else:
        p3 = estimates.get("p3 learner")
    if p3 is None or p3.seconds is None:
        return measured
    count = len(spec.learner_overrides(algorithm).get("sweep") or (None,))
    return Estimate(
        p3.seconds * count * spec.p3_multiple,
        f"at most {count} candidate(s) x {spec.p3_multiple:g} x P3's learner ({p3.source})",
    )


def _committed_model(model_input: ModelInput, estimate: Estimate) -> tuple[bool, Estimate]:
    """Whether the model stage is as good as cached, and its estimate, given the trainings of
    ``$P3BENCH_MODEL_SOURCES``: a committed finished model is copied, not trained; a committed checkpoint is
    continued, so the estimate to convergence from scratch is an upper bound, and says so."""
    committed = committed_training(model_input.directory)
    if committed is None:
        return False, estimate
    if (committed / METADATA_FILE).exists():
        return True, estimate
    epochs = training_progress(committed / CHECKPOINT_FILE).get("epochs", "?")
    return False, Estimate(
        estimate.seconds,
        f"{estimate.source}; an upper bound: it continues the committed training at epoch {epochs} ({committed})",
    )


def _model_left(model_input: ModelInput, estimate: Estimate) -> tuple[bool, Estimate]:
    """:func:`_committed_model`, and for a training that will resume from a checkpoint (the cache's own, else a
    committed one) the estimate less what that checkpoint has spent (:func:`_training_less_spent`)."""
    cached, estimate = _committed_model(model_input, estimate)
    if cached:
        return cached, estimate
    resumed = model_input.directory / CHECKPOINT_FILE
    committed = committed_training(model_input.directory)
    if not resumed.exists() and committed is not None:
        resumed = committed / CHECKPOINT_FILE
    return False, _training_less_spent(estimate, resumed) if resumed.exists() else estimate


def _training_less_spent(estimate: Estimate, checkpoint: Path) -> Estimate:
    """A model training resumed from ``checkpoint``: the estimate less the seconds the checkpoint has spent, but
    never less than the epochs early stopping needs at the least (``patience - epochs_since_update``, at the
    checkpoint's mean epoch time), since a training past the estimate has not stopped."""
    progress = training_progress(checkpoint)
    if not progress or estimate.seconds is None or not progress["epochs"]:
        return estimate
    spent, epochs = progress["wall_time_s"], progress["epochs"]
    per_epoch = spent / epochs
    patience = int(progress["config"].get("patience") or 5)
    least = max(patience - progress["epochs_since_update"], 1)
    cap = progress["config"].get("max_epochs")
    most = max(int(cap) - epochs, 0) if cap else None  # an epoch cap ends it sooner
    if most is not None:
        least = min(least, most)
    seconds = max(estimate.seconds - spent, least * per_epoch)
    if most is not None:
        seconds = min(seconds, most * per_epoch)
    note = f"; less {spent:.0f} s spent by its checkpoint (epoch {epochs})"
    if seconds == least * per_epoch and seconds > estimate.seconds - spent:
        note += f", past the estimate: at least the {least} epoch(s) early stopping needs"
    elif most is not None and seconds == most * per_epoch:
        note += f", at most the {most} epoch(s) its cap of {cap} leaves"
    return Estimate(seconds, estimate.source + note)


def check_held_settings(results: Path, spec: ChainSpec) -> None:
    """Refuse, before any work, a cell whose results directory holds a complete run under a learner's id that
    was made under other settings (:func:`~p3bench.pipeline.settings_differences`: a run from before the
    observation clip sits under the id of a clipped run). The sweep would train the run the id names now and
    write it over those results; the user chooses instead.

    :raises P3BenchError: naming the run, each difference and the fix.
    """
    for algorithm, identifier in spec.run_ids().items():
        directory = results / identifier
        if not learner_done(directory):
            continue
        stored = read_json(directory / RUN_RECORD).get("config") or {}
        differences = settings_differences(stored, spec.learner_config(algorithm), spec.env)
        if differences:
            raise P3BenchError(
                f"{directory} holds complete results made under other settings "
                f"({'; '.join(difference_notes(differences))}); the sweep would overwrite them with a new run.",
                f"{UNCLIPPED_RUN_FIX}, or move it aside, then sweep again."
                if ran_unclipped(differences)
                else "move that directory aside (or sweep into another --results), then sweep again.",
            )


def plan_sweep(config: SweepConfig, rates: Rates | None = None) -> list[CellPlan]:
    """Every cell, what is already done (results held, data and model cached here) and the estimated cost."""
    from p3bench.data.build import plan_build

    rates = rates or Rates([*config.rates_from, config.results])
    plans = []
    trainings: list[tuple[str, tuple[str, dict[str, Any], int], str, str, dict[str, Estimate]]] = []
    for dataset in config.datasets:
        data_input = DataInput(dataset, config.preset, config.size)
        data = data_stage(data_input) if data_done(data_input) else None  # loaded once for every seed
        for seed in config.seeds:
            spec = ChainSpec(
                dataset,
                seed,
                tuple(config.algorithms),
                config.preset,
                config.size,
                config.device,
                config.episodes,
                config.selection_episodes,
                config.fqe_preset or config.preset,
                config.baseline_budget,
                estimators=tuple(config.estimators),
                overrides=config.overrides,
                model_overrides=config.model_overrides,
                grids=config.grids,
                p3_multiple=config.p3_multiple,
                curve_episodes=config.curve_episodes,
            )
            identifiers = spec.run_ids()
            check_held_settings(config.results, spec)
            held = tuple(
                identifier
                for algorithm, identifier in identifiers.items()
                if results_done(config.results, identifier, spec.learner_config(algorithm), spec.env)
            )
            unevaluated = {
                name: content
                for algorithm, identifier in identifiers.items()
                if identifier not in held
                and learner_done(config.results / identifier, spec.learner_config(algorithm), spec.env)
                for name, content in _learner_files(identifier, config.results / identifier).items()
            }
            spec = replace(
                spec,
                skip=held,
                p3_reference=_p3_known(config.results, spec),
                held_learners=unevaluated,
            )
            size = data_input.build_size or ("@" not in dataset and plan_build(dataset).size) or None
            cached: dict[str, bool] = {}
            estimates: dict[str, Estimate] = {}
            all_held = len(held) == len(identifiers)
            cached["data"] = all_held or data is not None
            estimates["data"] = Estimate(None, "no measurement (a data build keeps no record)")
            model_input = (
                None
                if data is None
                else ModelInput(data, config.preset, seed, overrides=dict(config.model_overrides))
            )
            cached["model"] = all_held or (model_input is not None and model_done(model_input))
            estimates["model"] = (
                rates.model(
                    config.preset,
                    size,
                    to_convergence=not {"max_epochs", "max_minutes"} & set(config.model_overrides),
                    precision=config.model_overrides.get("training_precision", "float32"),
                )
                if any(needs_model(algorithm) for algorithm in config.algorithms)
                else Estimate(0.0, "no model-based learner")
            )
            if model_input is not None and not cached["model"]:
                cached["model"], estimates["model"] = _model_left(model_input, estimates["model"])
            for algorithm in config.algorithms:
                # held under --results (evaluated, or finished and placed in the chain's run directory), or
                # finished in this node's cache (the chain skips it too)
                done = identifiers[algorithm] in held
                directory = run_directory(identifiers[algorithm])
                cached[f"{algorithm} learner"] = (
                    done
                    or any(name.startswith(f"{identifiers[algorithm]}/") for name in unevaluated)
                    or learner_done(directory, spec.learner_config(algorithm), spec.env)
                )
                cached[f"{algorithm} evaluation"] = done or (
                    cached[f"{algorithm} learner"] and evaluation_done(spec.evaluation_input(directory))
                )
                estimates[f"{algorithm} learner"] = _learner_estimate(
                    spec, algorithm, rates.learner(algorithm, config.preset, dataset, size), estimates
                )
                if not cached[f"{algorithm} learner"]:
                    estimates[f"{algorithm} learner"] = _less_spent(
                        estimates[f"{algorithm} learner"], learner_spent_seconds(directory)
                    )
                estimates[f"{algorithm} evaluation"] = rates.evaluation(
                    algorithm, config.preset, dataset, size
                )
            trains_own = any(
                needs_model(algorithm) and identifiers[algorithm] not in held
                for algorithm in config.algorithms
            )
            pending = [
                run_directory(identifiers[algorithm])
                for algorithm in config.algorithms
                if not cached[f"{algorithm} evaluation"]
            ]
            for preset, overrides, model_seed in _extra_ensembles(spec, trains_own):
                stage = estimator_ensemble_stage(preset, overrides, model_seed)
                extra = None if data is None else ModelInput(data, preset, model_seed, overrides=overrides)
                cached[stage] = not pending or (
                    extra is not None
                    and (
                        model_done(extra)
                        or not _ensemble_needed(spec, (preset, overrides, model_seed), pending, data.dataset)
                    )
                )
                estimates[stage] = rates.model(
                    preset,
                    size,
                    to_convergence="max_epochs" not in overrides,
                    precision=overrides.get("training_precision", "float32"),
                )
                if extra is not None and not cached[stage]:
                    cached[stage], estimates[stage] = _model_left(extra, estimates[stage])
                if not cached[stage]:
                    trainings.append((dataset, (preset, overrides, model_seed), spec.cell, stage, estimates))
            if not cached["model"] and trains_own:
                own = (config.preset, dict(config.model_overrides), seed)
                trainings.append((dataset, own, spec.cell, "model", estimates))
            plans.append(CellPlan(spec, cached, estimates))
    _count_each_training_once(trainings)
    return plans


def _count_each_training_once(
    trainings: list[tuple[str, tuple[str, dict[str, Any], int], str, str, dict[str, Estimate]]],
) -> None:
    """An estimators' ensemble that another cell trains anyway (seed 0's ``model_seed_offset=1`` ensemble is
    seed 1's model) is priced once: where a model stage trains it, else at its first cell. This holds for the
    cells of one machine's cache (:func:`~p3bench.dynamics.training.load_or_train` makes a second process wait
    for the first's training); Ray nodes with caches of their own each train it."""
    trainings.sort(key=lambda training: training[3] != "model")  # model stages first, else in plan order
    counted: list[tuple[str, tuple[str, dict[str, Any], int], str, str]] = []
    for dataset, ensemble, cell, stage, estimates in trainings:
        first = next(
            (c for c in counted if c[0] == dataset and same_ensemble(c[1], ensemble)),
            None,
        )
        if first is None:
            counted.append((dataset, ensemble, cell, stage))
        else:
            estimates[stage] = Estimate(0.0, f"counted once, in {first[2]}'s {first[3]} stage")


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(row[index]) for row in rows) for index in range(len(rows[0]))]
    return "\n".join(
        "  ".join(value.ljust(width) for value, width in zip(row, widths, strict=True)).rstrip()
        for row in rows
    )


def print_plan(
    plans: Sequence[CellPlan], config: SweepConfig, stream: TextIO, rates: Rates | None = None
) -> None:
    """The plan: one row per cell (what is cached, what is left, its measured core-hours and the stages that
    have no measurement), the total, and where each rate comes from."""
    print(
        f"sweep: {len(plans)} cell(s) ({len(config.datasets)} dataset(s) x {len(config.seeds)} seed(s)), "
        f"learners {','.join(config.algorithms)}, preset {config.preset}, executor {config.executor}; "
        f"results under {config.results}",
        file=stream,
    )
    rows = [
        ["cell", "state", "cached", "core-h", "model", "learners", "evals", "not measured (not in core-h)"]
    ]
    total = 0.0
    by_kind = {"model": 0.0, "learners": 0.0, "evaluations": 0.0}
    sources: dict[str, dict[str, list[str]]] = {}
    for plan in plans:
        todo, seconds = plan.todo, plan.measured_seconds
        total += seconds
        for stage in todo:
            source = plan.estimates[stage].source
            sources.setdefault(stage, {}).setdefault(source, []).append(plan.spec.cell)
        cached = [stage for stage, value in plan.cached.items() if value]
        kinds = plan.stage_seconds()
        for kind in by_kind:
            by_kind[kind] += kinds[kind]
        rows.append(
            [
                plan.spec.cell,
                "done" if plan.done else f"{len(todo)} stage(s) to run",
                "everything" if not todo else ", ".join(cached) or "nothing",
                f"{seconds / 3600:.2f}",
                *(f"{kinds[kind] / 3600:.2f}" for kind in by_kind),
                ", ".join(plan.unmeasured),
            ]
        )
    print(_table(rows), file=stream)
    print(
        f"estimate: {total / 3600:.2f} core-hours for the measured stages (1 torch thread per chain): "
        + ", ".join(f"{kind} {seconds / 3600:.2f}" for kind, seconds in by_kind.items()),
        file=stream,
    )
    for stage, by_source in sources.items():
        described = "; ".join(
            f"{source}" + ("" if len(cells) == len(plans) else f" for {len(cells)} cell(s)")
            for source, cells in by_source.items()
        )
        print(f"  {stage}: {described}", file=stream)
    rates = rates or Rates([*config.rates_from, config.results])
    print(f"  {rates.speed_note()}", file=stream)


# --- the live table --------------------------------------------------------------------------------------


class LiveTable:
    """The cells' state and ETA, redrawn to ``stream`` every ``refresh`` seconds (in place on a terminal; in
    a log file a new block is written when a state changed, and otherwise every ``heartbeat`` seconds, so the
    log stays readable and still shows elapsed time and ETA during a stage of hours). A cell with a stage that
    has no measurement shows its ETA as a floor (``> N min``), from the measured stages alone."""

    def __init__(
        self, plans: Sequence[CellPlan], stream: TextIO, refresh: float, heartbeat: float = 600.0
    ) -> None:
        self.stream, self.refresh, self.heartbeat = stream, refresh, heartbeat
        self.estimates = {plan.spec.cell: (plan.measured_seconds, bool(plan.unmeasured)) for plan in plans}
        self.states = {plan.spec.cell: "done (results held)" if plan.done else "queued" for plan in plans}
        self.started: dict[str, float] = {}
        self.finished: dict[str, float] = {}
        self.errors: dict[str, str] = {}
        self.last_draw, self.drawn_lines, self.last_states = 0.0, 0, dict[str, str]()
        self.last_logged = time.monotonic()
        self.terminal = stream.isatty()

    def update(self, cell: str, state: str) -> None:
        if cell not in self.started and state not in ("queued", "finished", "failed"):
            self.started[cell] = time.monotonic()
        if state in ("finished", "failed"):
            self.finished[cell] = time.monotonic()
        self.states[cell] = state

    def fail(self, cell: str, error: str) -> None:
        self.update(cell, "failed")
        self.errors[cell] = error

    def _eta(self, cell: str) -> str:
        estimate, floor = self.estimates[cell]
        state = self.states[cell]
        if state.startswith(("done", "finished", "failed")):
            return ""
        elapsed = time.monotonic() - self.started[cell] if cell in self.started else 0.0
        left = max(estimate - elapsed, 0.0)
        if floor:
            return f"> {left / 60:.0f} min" if left else "?"
        return f"{left / 60:.0f} min"

    def text(self) -> str:
        rows = [["cell", "state", "elapsed", "ETA"]]
        for cell, state in self.states.items():
            end = self.finished.get(cell, time.monotonic())
            elapsed = f"{(end - self.started[cell]) / 60:.1f} min" if cell in self.started else ""
            rows.append([cell, state, elapsed, self._eta(cell)])
        return _table(rows)

    def draw(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last_draw < self.refresh:
            return
        text = self.text()
        if self.terminal:
            if self.drawn_lines:
                self.stream.write(f"\x1b[{self.drawn_lines}F\x1b[J")
            self.stream.write(text + "\n")
            self.drawn_lines = text.count("\n") + 1
        elif force or self.states != self.last_states or now - self.last_logged >= self.heartbeat:
            self.stream.write(f"[{time.strftime('%H:%M:%S')}]\n{text}\n")
            self.last_logged = now
        self.stream.flush()
        self.last_draw, self.last_states = now, dict(self.states)


# --- executors -------------------------------------------------------------------------------------------


@quiet_on_termination
def _chain_process(spec: ChainSpec, connection: Any) -> None:
    """A local chain process: 1 torch thread, Ctrl-C left to the parent; stage names, then the result."""
    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_parent()  # a killed driver ends its chains, not only at their next stage
    torch.set_num_threads(1)
    result = run_chain(
        spec,
        report=lambda stage: connection.send(("stage", stage)),
        deliver=lambda files: connection.send(("files", files)),
    )
    connection.send(("result", result))
    connection.close()


def _run_locally(
    specs: Sequence[ChainSpec],
    workers: int,
    table: LiveTable,
    collect: Callable[[ChainResult], None],
    deliver: Callable[[dict[str, bytes]], None],
) -> None:
    """One spawned process per chain, at most ``workers`` at a time; a dead process fails its cell. Each
    learner's result files are handed to ``deliver`` as its chain finishes it."""
    check_spawn_allowed("p3bench sweep")
    context = multiprocessing.get_context("spawn")
    pending = list(specs)
    running: dict[str, tuple[Any, Any]] = {}
    try:
        while pending or running:
            while pending and len(running) < workers:
                spec = pending.pop(0)
                receiver, sender = context.Pipe(duplex=False)
                process = context.Process(
                    target=_chain_process, args=(spec, sender), name=f"p3bench-sweep-{spec.cell}", daemon=True
                )
                # one torch thread per chain, read by the child's torch as it loads
                with environment_of_children({"OMP_NUM_THREADS": "1"}):
                    start_ignoring_interrupts(process)
                sender.close()  # the child holds the only sending end: its death is an EOF here
                running[spec.cell] = (process, receiver)
                table.update(spec.cell, "starting")
            for cell, (process, receiver) in list(running.items()):
                result = None
                try:
                    while receiver.poll():
                        kind, payload = receiver.recv()
                        if kind == "stage":
                            table.update(cell, payload)
                        elif kind == "files":
                            deliver(payload)
                        else:
                            result = payload
                except EOFError:
                    pass
                if result is not None:
                    process.join(timeout=30)
                    collect(result)
                elif not process.is_alive():
                    process.join()
                    log = paths.home() / "sweep-logs" / f"{cell}.log"
                    collect(
                        ChainResult(
                            cell,
                            False,
                            f"its chain process (pid {process.pid}) {describe_exit(process.exitcode)}; "
                            f"log: {log}",
                            {},
                            (),
                            0.0,
                        )
                    )
                else:
                    continue
                receiver.close()
                del running[cell]
            table.draw()
            time.sleep(POLL_SECONDS)
    finally:
        for process, _ in running.values():
            if process.is_alive():
                process.terminate()
            process.join(timeout=5)
            if process.is_alive():
                process.kill()


def _ray_chain(spec: ChainSpec) -> ChainResult:
    """A Ray task: the chain with 1 torch thread on the node's own ``$P3BENCH_HOME``."""
    import torch

    torch.set_num_threads(1)
    return run_chain(spec)


def _run_on_ray(
    specs: Sequence[ChainSpec],
    config: SweepConfig,
    table: LiveTable,
    collect: Callable[[ChainResult], None],
) -> None:
    """Each chain a Ray task (1 CPU, ``config.gpus`` GPUs); results come back to the driver as values."""
    try:
        import ray
    except ImportError:
        raise P3BenchError("--executor ray needs Ray, which is not installed.", RAY_HINT + ".") from None
    started_here = not ray.is_initialized()
    if started_here:
        options: dict[str, Any] = {"log_to_driver": False, "include_dashboard": False}
        if config.address:
            ray.init(address=config.address, **options)
        else:
            ray.init(num_cpus=config.workers or os.cpu_count() or 1, **options)
    task = ray.remote(num_cpus=1, num_gpus=config.gpus, max_retries=0)(_ray_chain)
    try:
        waiting = {task.remote(spec): spec.cell for spec in specs}
        for cell in waiting.values():
            table.update(cell, "submitted")
        while waiting:
            done, _ = ray.wait(list(waiting), num_returns=1, timeout=POLL_SECONDS)
            for reference in done:
                cell = waiting.pop(reference)
                try:
                    collect(ray.get(reference))
                except ray.exceptions.RayError as error:
                    message = " ".join(str(error).split())[:300]
                    collect(ChainResult(cell, False, f"its Ray task failed: {message}", {}, (), 0.0))
            table.draw()
    finally:
        if started_here:
            ray.shutdown()


@dataclass(frozen=True)
class SweepOutcome:
    """Every cell's result (cells whose results were already held are not run and not listed)."""

    plans: tuple[CellPlan, ...]
    results: tuple[ChainResult, ...]

    @property
    def failed(self) -> list[ChainResult]:
        return [result for result in self.results if not result.finished]


def check_executor(executor: str, address: str | None, gpus: float = 0.0) -> None:
    """The executor exists, ``--address`` and ``--gpus`` go with ``ray`` only, and Ray is installed when asked
    for (checked before any work; Ray is not imported here)."""
    import importlib.util

    from p3bench.tasks import unknown_name_error

    if executor not in EXECUTORS:
        raise unknown_name_error("executor", executor, list(EXECUTORS))
    if address and executor != "ray":
        raise P3BenchError(
            "--address applies to --executor ray only.", "add --executor ray, or drop --address."
        )
    if gpus and executor != "ray":
        raise P3BenchError(
            "--gpus applies to --executor ray only (a local chain uses --device).",
            "add --executor ray, or drop --gpus.",
        )
    if executor == "ray" and importlib.util.find_spec("ray") is None:
        raise P3BenchError("--executor ray needs Ray, which is not installed.", RAY_HINT + ".")


def run_sweep(config: SweepConfig, stream: TextIO | None = None, plan_only: bool = False) -> SweepOutcome:
    """Plan the sweep, print the plan, run every unfinished cell on the executor and write its results; then
    the selection stage of every cell with results. A failed cell does not stop the others.

    :param stream: where the plan and the live table go (default: stderr).
    :param plan_only: print the plan and stop.
    """
    stream = stream or sys.stderr
    check_executor(config.executor, config.address, config.gpus)
    check_baseline_budget(config.algorithms, config.baseline_budget)
    rates = Rates([*config.rates_from, config.results])  # the stored records, read once for plan and print
    plans = plan_sweep(config, rates)
    print_plan(plans, config, stream, rates)
    if plan_only:
        return SweepOutcome(tuple(plans), ())
    todo = [plan.spec for plan in plans if not plan.done]
    table = LiveTable(plans, stream, config.refresh_seconds)
    results: list[ChainResult] = []

    def collect(result: ChainResult) -> None:
        write_files(result.files, config.results)
        results.append(result)
        if result.finished:
            table.update(result.cell, "finished")
        else:
            table.fail(result.cell, result.error or "failed")
        table.draw(force=True)

    if todo:
        table.draw(force=True)
        if config.executor == "ray":
            _run_on_ray(todo, config, table, collect)
        else:
            _run_locally(
                todo,
                worker_count(config.workers, len(todo)),
                table,
                collect,
                lambda files: write_files(files, config.results),
            )
    for plan in plans:
        select_cell(plan.spec, config.results)
    for result in results:
        if not result.finished:
            print(f"p3bench sweep: cell {result.cell} failed: {result.error}", file=stream)
    finished = len(plans) - sum(not result.finished for result in results)
    print(f"sweep: {finished} of {len(plans)} cell(s) finished; results under {config.results}", file=stream)
    return SweepOutcome(tuple(plans), tuple(results))


def select_cell(spec: ChainSpec, results: Path) -> None:
    """The selection stage of a cell, over the learners whose results are held (skipped when done)."""
    from p3bench.pipeline import selection_done

    runs = tuple(
        results / identifier
        for algorithm, identifier in spec.run_ids().items()
        if results_done(results, identifier, spec.learner_config(algorithm), spec.env)
    )
    if not runs:
        return
    selection = SelectionInput(runs, results / CELLS_DIRECTORY / f"{spec.cell}-{spec.preset}.json")
    if not selection_done(selection):
        selection_stage(selection)


def default_results() -> Path:
    """``$P3BENCH_HOME/results``: where a sweep writes unless ``--results`` says otherwise."""
    return paths.home() / "results"


def datasets_argument(text: str) -> tuple[str, ...]:
    """``all`` (the 15 names) or a comma-separated list of dataset names, each checked."""
    from p3bench.data.names import ALL_NAMES

    if text.strip() == "all":
        return tuple(ALL_NAMES)
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    for name in names:
        parse_dataset_name(name)
    return names


__all__ = [
    "ChainResult",
    "ChainSpec",
    "SweepConfig",
    "SweepOutcome",
    "plan_sweep",
    "run_chain",
    "run_sweep",
]

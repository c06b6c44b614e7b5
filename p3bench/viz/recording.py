"""A rerun recording of one pool policy: its real rollout in 3D, the model's view of it, and the pool.

What :func:`record_rollout` writes (timeline ``step``; ``t`` logs the state ``s_t`` and what follows from
acting in it):

- ``world/real/body/<kind>``: the real MuJoCo body at every step, one batch per geom type (capsules, boxes,
  ...; :mod:`p3bench.viz.geometry`), ``world/real/torso`` its torso, ``world/real/torso_path`` (static) the
  whole path; ``world/floor`` (static) the plane;
- ``real/reward`` and ``real/return``: the real reward ``r_t`` and the return so far;
- ``model_on_real/uncertainty``, ``model_on_real/disagreement``, ``model_on_real/reward``: the run's dynamics
  model evaluated on the real ``(s_t, a_t)``: ``u = max_i ||sigma_i||`` over the elites (Section 4.1),
  MOReL's ``max_{i,j} ||mu_i - mu_j||``, and the best elite's mean predicted reward;
- the model's own trajectory from the same start state, the policy acting in the model (a random elite and a
  Gaussian sample per step, as in P3's objective rollouts, seeded), until the model's termination function
  ends it or ``steps``: ``world/model/body/<kind>`` the predicted body (reconstructed from the predicted
  observation: ``qpos = [x, obs[:nq-1]]``, ``qvel = obs[nq-1:]``, with ``x`` integrated from the predicted
  forward velocity) drawn :data:`MODEL_OFFSET` beside the real one, ``world/model/torso``,
  ``world/model/torso_path``, ``model_rollout/reward`` and ``model_rollout/uncertainty``;
- ``compare/<dimension>/real`` and ``compare/<dimension>/model``: torso height, torso angle and forward
  velocity, real against predicted: the model-exploitation picture of the paper's Fig. 1;
- ``pool/objective_space`` and ``pool/selected`` (static): the pool's model objectives (J^u right, J^r up,
  each scaled to [0, 1] across the pool), coloured by real normalized score when the run is evaluated;
- ``info`` (static): a Markdown summary.

The model entities are skipped, and the summary says so, when the run's model is not on this machine; the
recording never trains a model.
"""

from __future__ import annotations

import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import rerun as rr
import torch
from matplotlib import colormaps
from rerun.chunk import RrdReader

from p3bench.common.files import atomic_path, read_json
from p3bench.data.names import parse_dataset_name
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.dynamics.termination import ClipFunction, clip_function, termination_function
from p3bench.dynamics.training import METADATA_FILE, MODEL_FILE, load_model
from p3bench.errors import P3BenchError
from p3bench.pools import check_pool_weights, load_pool_actor
from p3bench.runs import RUN_RECORD, read_record, resolve_run, run_model_candidates
from p3bench.tasks import Task, get_task, normalized_score
from p3bench.viz.geometry import BodyGeometry

TIMELINE = "step"
APPLICATION_ID = "p3bench"
#: Where the model's predicted body is drawn relative to the real one (metres): beside it, not over it.
MODEL_OFFSET = np.array([0.0, 1.0, 0.0])
MODEL_TINT = (235, 125, 40, 255)
REAL_COLOR = (40, 110, 220, 255)
MODEL_COLOR = (235, 125, 40, 255)


@dataclass
class RecordingSummary:
    """What a recording holds.

    :param evaluated_return: the return ``evaluation.json`` recorded for this very episode (same policy, same
        seed, same length), when there is one: the real rollout should reproduce it.
    :param entity_rows: rows per entity on the ``step`` timeline, read back from the file.
    :param model_note: how the model entities were made, or why they were skipped.
    """

    path: Path
    run_id: str
    policy: int
    policy_reason: str
    episode_seed: int
    real_steps: int
    real_return: float
    real_score: float
    evaluated_return: float | None
    model_note: str
    model_steps: int
    entity_rows: dict[str, int] = field(default_factory=dict)


def read_entity_rows(path: str | Path, timeline: str = TIMELINE) -> dict[str, int]:
    """Rows per entity on ``timeline`` in a ``.rrd`` file, read with rerun's own reader (static data excluded)."""
    rows: Counter[str] = Counter()
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if not chunk.is_static and timeline in chunk.timeline_names:
            rows[chunk.entity_path] += chunk.num_rows
    return dict(sorted(rows.items()))


def load_run_model(
    record: dict[str, Any], task: Task, device: str
) -> tuple[ProbabilisticEnsemble | None, str]:
    """The run's dynamics model from its recorded directory (or the same name under this machine's models).

    :return: the model (``None`` when absent) and a note saying which model it is or how to get it.
    """
    info = record.get("model") or {}
    candidates = run_model_candidates(record)
    if not candidates:
        return None, "the run record names no dynamics model (a model-free learner): model entities skipped"
    for candidate in candidates:
        if (candidate / METADATA_FILE).exists() and (candidate / MODEL_FILE).exists():
            model = load_model(candidate, device).model
            if (model.observation_dim, model.action_dim) != (task.observation_dim, task.action_dim):
                return None, f"the model at {candidate} does not fit {task.gym_id}: model entities skipped"
            return model, f"model {candidate.name} ({model.elites} elites)"
    dataset = record.get("dataset") or {}
    return None, (
        f"the run's dynamics model is not on this machine (looked in {', '.join(map(str, candidates))}): model "
        f"entities skipped; train it with 'p3bench model train --dataset {dataset.get('name')} "
        f"--size {dataset.get('size')} --preset {record.get('preset')} --seed {info.get('seed', 0)}'"
    )


def _act(actor: Any, policy: int, observation: np.ndarray) -> np.ndarray:
    actions = actor.act(
        torch.tensor([policy], device=actor.device),
        torch.as_tensor(observation[None], dtype=torch.float32, device=actor.device),
    )
    return actions.clamp(-1.0, 1.0).cpu().numpy()[0].astype(np.float64)


def _torso_body(model: mujoco.MjModel) -> int:
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    return body if body >= 0 else 1


def _compared_dimensions(nq: int, nv: int, observation_dim: int) -> dict[str, int]:
    """Observation indices of the torso height, angle and forward velocity (Gymnasium v5 layout)."""
    if observation_dim != nq - 1 + nv:
        return {f"observation_{index}": index for index in range(min(3, observation_dim))}
    return {"torso_height": 0, "torso_angle": 1, "forward_velocity": nq - 1}


def _scalar(value: float) -> rr.Scalars:
    return rr.Scalars([float(value)])


def _log_body(
    recording: rr.RecordingStream,
    prefix: str,
    geometry: BodyGeometry,
    data: mujoco.MjData,
    offset: np.ndarray,
) -> None:
    for kind, archetype in geometry.archetypes(data, offset).items():
        recording.log(f"{prefix}/body/{kind}", archetype)


def _log_pool(
    recording: rr.RecordingStream, entries: list[dict[str, Any]], scores: list[float] | None, policy: int
) -> int:
    """The pool in objective space (static); returns how many policies were drawn."""
    keep = [index for index, entry in enumerate(entries) if len(entry.get("objectives") or []) == 2]
    if not keep:
        return 0
    points = np.array([entries[index]["objectives"] for index in keep], dtype=np.float64)  # (J^r, J^u)
    low, span = points.min(0), np.where(np.ptp(points, 0) > 0, np.ptp(points, 0), 1.0)
    scaled = (points - low) / span
    positions = np.column_stack([scaled[:, 1], 1.0 - scaled[:, 0]])  # rerun's 2D y axis points down
    labels = [
        f"pi_{index}: J^r {entries[index]['objectives'][0]:.1f}, J^u {entries[index]['objectives'][1]:.1f}"
        + (f", score {scores[index]:.1f}" if scores else "")
        for index in keep
    ]
    if scores:
        values = np.array([scores[index] for index in keep])
        unit = (values - values.min()) / (np.ptp(values) if np.ptp(values) > 0 else 1.0)
        colors = (colormaps["viridis"](unit)[:, :3] * 255).astype(np.uint8)
    else:
        colors = np.tile(np.array([90, 90, 90], dtype=np.uint8), (len(keep), 1))
    recording.log(
        "pool/objective_space", rr.Points2D(positions, colors=colors, labels=labels, radii=0.008), static=True
    )
    if policy in keep:
        where = keep.index(policy)
        recording.log(
            "pool/selected",
            rr.Points2D(
                positions[where : where + 1], colors=[(230, 30, 30)], labels=[labels[where]], radii=0.02
            ),
            static=True,
        )
    return len(keep)


def _default_policy(evaluation: dict[str, Any] | None) -> tuple[int, str]:
    held_out = ((evaluation or {}).get("selections") or {}).get("held_out")
    if held_out is not None:
        return int(held_out["policy"]), "the held-out selection of evaluation.json"
    return 0, "the first policy (the run has no evaluation.json)"


def record_rollout(
    run: str | Path,
    output: str | Path | None = None,
    policy: int | None = None,
    steps: int = 1000,
    seed: int | None = None,
    device: str = "cpu",
) -> RecordingSummary:
    """Write a rerun recording (``.rrd``) of one policy of a run's pool; see the module docstring.

    :param run: a run id (under ``$P3BENCH_HOME/runs``) or a run directory.
    :param output: the ``.rrd`` path (default: ``recording-policy<I>-seed<S>.rrd`` in the run directory).
    :param policy: the pool index (default: the held-out selection, else 0).
    :param steps: at most this many real steps (and model steps); the episode may end sooner.
    :param seed: the episode's reset seed (default: the evaluation's first episode seed, so the real rollout
        is that evaluated episode; else 0). It also seeds the model rollout's random elites and noise.
    :raises P3BenchError: for an unknown run, a run without weights, or a policy outside the pool.
    """
    directory = resolve_run(str(run))
    check_pool_weights(directory)
    record = read_record(directory)
    evaluation_path = directory / "evaluation.json"
    evaluation = read_json(evaluation_path) if evaluation_path.exists() else None
    actor, entries = load_pool_actor(directory, device)
    if policy is None:
        policy, reason = _default_policy(evaluation)
    else:
        reason = "chosen with --policy"
    if not 0 <= policy < actor.policy_count:
        raise P3BenchError(
            f"Policy {policy} is not in the pool of run {directory.name} ({actor.policy_count} policies).",
            f"pass --policy between 0 and {actor.policy_count - 1}.",
        )
    if steps < 1:
        raise P3BenchError(f"--steps must be at least 1, got {steps}.", "pass e.g. --steps 1000.")
    env_name = (evaluation or {}).get("env") or parse_dataset_name(
        str((record.get("dataset") or {}).get("name"))
    ).env
    task = get_task(env_name)
    episode_seeds = list((evaluation or {}).get("episode_seeds") or [])
    if seed is None:
        seed = int(episode_seeds[0]) if episode_seeds else 0
    evaluated_episode = None  # (return, length) of this very episode in evaluation.json
    if evaluation and seed in episode_seeds:
        scored = evaluation["policies"][policy]
        episode = episode_seeds.index(seed)
        evaluated_episode = (float(scored["returns"][episode]), int(scored["lengths"][episode]))
    output = Path(output) if output is not None else directory / f"recording-policy{policy}-seed{seed}.rrd"
    if output.suffix != ".rrd":
        raise P3BenchError(f"The recording path {output} does not end in .rrd.", "pass -o FILE.rrd.")

    model, model_note = (
        load_run_model(record, task, device) if (directory / RUN_RECORD).exists() else (None, "no run record")
    )
    # the model ghost rolls out under the learner's own clip; a record without the field ran unclipped
    clipped = bool((record.get("config") or {}).get("clip_observations", False))
    clip_fn = clip_function(task.name) if clipped else None
    recording = rr.RecordingStream(
        APPLICATION_ID,
        recording_id=uuid.uuid5(uuid.NAMESPACE_URL, f"p3bench/{directory.name}/{policy}/{seed}"),
    )
    recording.set_log_time_enabled(False)
    recording.set_log_tick_enabled(False)
    with atomic_path(output) as temporary:
        recording.save(temporary)
        try:
            summary = _write_recording(
                recording, task, actor, entries, evaluation, policy, steps, seed, model, device, clip_fn
            )
        finally:
            recording.flush()
            recording.disconnect()
    info = RecordingSummary(
        path=output,
        run_id=directory.name,
        policy=policy,
        policy_reason=reason,
        episode_seed=seed,
        real_steps=summary["real_steps"],
        real_return=summary["real_return"],
        real_score=float(normalized_score(task, summary["real_return"])),
        evaluated_return=(
            evaluated_episode[0]
            if evaluated_episode is not None and evaluated_episode[1] == summary["real_steps"]
            else None
        ),
        model_note=model_note,
        model_steps=summary["model_steps"],
    )
    info.entity_rows = read_entity_rows(output)
    return info


def _write_recording(
    recording: rr.RecordingStream,
    task: Task,
    actor: Any,
    entries: list[dict[str, Any]],
    evaluation: dict[str, Any] | None,
    policy: int,
    steps: int,
    seed: int,
    model: ProbabilisticEnsemble | None,
    device: str,
    clip_fn: ClipFunction | None,
) -> dict[str, Any]:
    env = gym.make(task.gym_id)
    try:
        observation, _ = env.reset(seed=seed)
        simulation = env.unwrapped
        mj_model, data = simulation.model, simulation.data
        geometry = BodyGeometry(mj_model)
        torso = _torso_body(mj_model)
        dimensions = _compared_dimensions(mj_model.nq, mj_model.nv, task.observation_dim)
        recording.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        floor = geometry.floor(data)
        if floor is not None:
            recording.log("world/floor", floor, static=True)
        for name in dimensions:
            recording.log(
                f"compare/{name}/real", rr.SeriesLines(colors=[REAL_COLOR[:3]], names=["real"]), static=True
            )
            recording.log(
                f"compare/{name}/model",
                rr.SeriesLines(colors=[MODEL_COLOR[:3]], names=["model"]),
                static=True,
            )

        start_x = float(data.qpos[0])
        drawing = mujoco.MjData(
            mj_model
        )  # forward kinematics of the current state, apart from the simulation's
        observations, actions, rewards, torso_path = [], [], [], []
        real_return = 0.0
        for step in range(steps):
            recording.set_time(TIMELINE, sequence=step)
            drawing.qpos[:], drawing.qvel[:] = data.qpos, data.qvel
            mujoco.mj_kinematics(mj_model, drawing)
            _log_body(recording, "world/real", geometry, drawing, np.zeros(3))
            torso_position = np.array(drawing.xpos[torso], dtype=np.float64)
            torso_path.append(torso_position)
            recording.log("world/real/torso", rr.Points3D([torso_position], radii=0.04, colors=[REAL_COLOR]))
            for name, index in dimensions.items():
                recording.log(f"compare/{name}/real", _scalar(observation[index]))
            action = _act(actor, policy, observation)
            next_observation, reward, terminated, truncated, _ = env.step(action)
            real_return += float(reward)
            recording.log("real/reward", _scalar(reward))
            recording.log("real/return", _scalar(real_return))
            observations.append(np.asarray(observation, dtype=np.float64))
            actions.append(action)
            rewards.append(float(reward))
            observation = next_observation
            if terminated or truncated:
                break
        recording.log(
            "world/real/torso_path",
            rr.LineStrips3D([np.array(torso_path)], colors=[REAL_COLOR], radii=0.01),
            static=True,
        )
        model_steps = 0
        if model is not None:
            _log_model_on_real(recording, model, np.array(observations), np.array(actions), device)
            model_steps = _log_model_rollout(
                recording,
                model,
                task,
                actor,
                policy,
                observations[0],
                start_x,
                mj_model,
                simulation.dt,
                dimensions,
                steps,
                seed,
                device,
                clip_fn,
            )
        drawn = _log_pool(
            recording,
            entries,
            [float(item["score_mean"]) for item in evaluation["policies"]] if evaluation else None,
            policy,
        )
        recording.log(
            "info",
            rr.TextDocument(
                _info_text(
                    task, policy, seed, len(rewards), real_return, model is not None, model_steps, drawn
                ),
                media_type=rr.MediaType.MARKDOWN,
            ),
            static=True,
        )
        return {"real_steps": len(rewards), "real_return": real_return, "model_steps": model_steps}
    finally:
        env.close()


def _log_model_on_real(
    recording: rr.RecordingStream,
    model: ProbabilisticEnsemble,
    observations: np.ndarray,
    actions: np.ndarray,
    device: str,
) -> None:
    """The model's uncertainty, disagreement and best-elite mean reward on every real ``(s_t, a_t)``."""
    rows = observations.shape[0]
    result = model.step(
        torch.as_tensor(observations, dtype=torch.float32, device=device),
        torch.as_tensor(actions, dtype=torch.float32, device=device),
        torch.zeros(rows, dtype=torch.long, device=device),
        torch.zeros(rows, model.observation_dim + 1, device=device),
    )
    uncertainty = result.uncertainty.cpu().numpy()
    disagreement = result.disagreement.cpu().numpy()
    predicted_rewards = result.rewards.cpu().numpy()
    for step in range(rows):
        recording.set_time(TIMELINE, sequence=step)
        recording.log("model_on_real/uncertainty", _scalar(uncertainty[step]))
        recording.log("model_on_real/disagreement", _scalar(disagreement[step]))
        recording.log("model_on_real/reward", _scalar(predicted_rewards[step]))


def _log_model_rollout(
    recording: rr.RecordingStream,
    model: ProbabilisticEnsemble,
    task: Task,
    actor: Any,
    policy: int,
    start_observation: np.ndarray,
    start_x: float,
    mj_model: mujoco.MjModel,
    dt: float,
    dimensions: dict[str, int],
    steps: int,
    seed: int,
    device: str,
    clip_fn: ClipFunction | None,
) -> int:
    """The policy acting in the model from the real start state, under the run's own observation clip;
    returns the model steps taken."""
    generator = torch.Generator(device=device).manual_seed(int(seed))
    terminated_fn = termination_function(task.name)
    nq, nv = mj_model.nq, mj_model.nv
    reconstructible = task.observation_dim == nq - 1 + nv
    ghost_data = mujoco.MjData(mj_model)
    ghost = BodyGeometry(mj_model, color=MODEL_TINT)
    torso = _torso_body(mj_model)
    observation = np.asarray(start_observation, dtype=np.float64)
    x_position, torso_path = start_x, []
    for step in range(steps):
        recording.set_time(TIMELINE, sequence=step)
        if reconstructible:
            ghost_data.qpos[:] = np.concatenate([[x_position], observation[: nq - 1]])
            ghost_data.qvel[:] = observation[nq - 1 :]
            mujoco.mj_kinematics(mj_model, ghost_data)
            _log_body(recording, "world/model", ghost, ghost_data, MODEL_OFFSET)
            torso_position = np.array(ghost_data.xpos[torso], dtype=np.float64) + MODEL_OFFSET
            torso_path.append(torso_position)
            recording.log(
                "world/model/torso", rr.Points3D([torso_position], radii=0.04, colors=[MODEL_COLOR])
            )
        for name, index in dimensions.items():
            recording.log(f"compare/{name}/model", _scalar(observation[index]))
        action = _act(actor, policy, observation)
        result = model.step(
            torch.as_tensor(observation[None], dtype=torch.float32, device=device),
            torch.as_tensor(action[None], dtype=torch.float32, device=device),
            torch.randint(0, model.elites, (1,), generator=generator, device=device),
            torch.randn(1, model.observation_dim + 1, generator=generator, device=device),
        )
        recording.log("model_rollout/reward", _scalar(result.rewards[0].item()))
        recording.log("model_rollout/uncertainty", _scalar(result.uncertainty[0].item()))
        next_observation = result.next_observations
        if clip_fn is not None:
            next_observation = clip_fn(next_observation)
        observation = next_observation[0].cpu().numpy().astype(np.float64)
        if reconstructible:
            x_position += dt * float(observation[nq - 1])  # the predicted forward velocity
        if bool(result.invalid[0]) or bool(terminated_fn(next_observation)[0]):
            break
    if torso_path:
        recording.log(
            "world/model/torso_path",
            rr.LineStrips3D([np.array(torso_path)], colors=[MODEL_COLOR], radii=0.01),
            static=True,
        )
    return step + 1


def _info_text(
    task: Task,
    policy: int,
    seed: int,
    real_steps: int,
    real_return: float,
    with_model: bool,
    model_steps: int,
    pool_drawn: int,
) -> str:
    lines = [
        f"# Policy {policy} on {task.gym_id} (episode seed {seed})",
        "",
        f"- real rollout: {real_steps} steps, return {real_return:.1f}, "
        f"D4RL normalized score {float(normalized_score(task, real_return)):.1f}",
    ]
    if with_model:
        lines += [
            f"- the policy acting in the learned model from the same start state: {model_steps} model steps "
            "(orange body, drawn 1 m beside the real one; `compare/*` plots real against predicted)",
            "- `model_on_real/*`: the model's uncertainty, disagreement and predicted reward on the real (s, a)",
        ]
    else:
        lines.append("- no dynamics model on this machine: the model's view is not recorded")
    lines.append(
        f"- `pool/objective_space`: {pool_drawn} policies, J^u to the right and J^r up (each scaled to [0, 1]), "
        "coloured by real normalized score; red: this policy"
        if pool_drawn
        else "- the pool's entries carry no model objectives"
    )
    return "\n".join(lines) + "\n"

"""Behaviour policies: training with Stable-Baselines3, a checkpoint series, and the medium / expert choice.

A training run of one environment lives in a directory with:

- ``config.json``: the :class:`BehaviorTrainingConfig` and seed it runs with;
- ``checkpoints/step_XXXXXXXXX.pt``: the exported policy every ``checkpoint_interval`` steps, from step 0
  (the untrained policy, whose data opens medium-replay) on;
- ``manifest.json``: every checkpoint with its evaluated returns and normalized scores, and the choice of
  ``expert`` (the best checkpoint by the return of its stochastic policy) and ``medium`` (the checkpoint
  up to the expert whose stochastic return is nearest to one third of the expert's, D4RL's recipe: its
  medium policies were trained to about a third of the expert's performance), and ``training_complete``
  (whether the run reached its total steps; a partial run can still build datasets, and says so);
- ``resume/``: the full SB3 state (model, replay buffer or normalizer) to continue an interrupted run.

The stochastic policy is scored because it is the one that collects the data (as D4RL did).

Two stages of the choice. While training runs, each new checkpoint re-applies :func:`select_levels` to the
10-episode evaluations (cheap, provisional). When training ends and at ``p3bench behavior ship``,
:func:`choose_levels` re-scores the candidates over :attr:`LevelChoiceConfig.episodes` (50) episodes and
picks on those: the best of many 10-episode evaluations is biased upwards (the expert wins partly by luck),
a fresh evaluation of the few best is not. Both scores, the candidates and the cost are recorded; re-scores
are cached in the checkpoints' entries (``rescore``), so a re-ship does not repeat them.
Datasets are built from the run in ``$P3BENCH_HOME/behavior/<env>`` if there is one, else from the series
shipped in the package (``p3bench/behavior_policies/<env>``).
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from p3bench import paths
from p3bench.common.files import atomic_path, read_json, write_json
from p3bench.common.sb3 import silence_logger
from p3bench.data.policies import BehaviorPolicy, export_sb3_policy, file_sha256, load_policy, save_policy
from p3bench.data.rollouts import evaluate_returns
from p3bench.errors import P3BenchError
from p3bench.tasks import Task, get_task, normalized_score

SHIPPED_DIRECTORY = Path(__file__).resolve().parent.parent / "behavior_policies"
#: The preset ``p3bench behavior train ENV`` uses by default: the one whose training reached issue #7's
#: target here (PPO is faster per minute on HalfCheetah but plateaued near 40 normalized; SAC reached 61 at 670k).
DEFAULT_PRESET = {"hopper": "sac-4env", "walker2d": "sac-4env", "halfcheetah": "sac-4env"}
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class BehaviorTrainingConfig:
    """How a behaviour policy is trained (SB3 hyperparameters use SB3's names).

    :param algorithm: ``sac`` or ``ppo``.
    :param total_steps: environment steps of training.
    :param checkpoint_interval: steps between exported checkpoints (medium-replay's granularity).
    :param evaluation_episodes: episodes per checkpoint evaluation (stochastic and deterministic each).
    :param n_envs: parallel training environments.
    :param net_arch: hidden sizes of actor and critic.
    """

    algorithm: str = "sac"
    total_steps: int = 1_000_000
    checkpoint_interval: int = 10_000
    evaluation_episodes: int = 10
    n_envs: int = 1
    net_arch: tuple[int, ...] = (256, 256)
    learning_rate: float = 3e-4
    gamma: float = 0.99
    batch_size: int = 256
    # SAC only
    buffer_size: int = 1_000_000
    learning_starts: int = 10_000
    train_freq: int = 1
    gradient_steps: int = 1
    # PPO only
    n_steps: int = 512
    n_epochs: int = 10
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    log_std_init: float = 0.0
    normalize: bool = True
    activation: str = "tanh"
    ortho_init: bool = True
    max_grad_norm: float = 0.5

    def as_dict(self) -> dict[str, Any]:
        return {
            key: list(value) if isinstance(value, tuple) else value
            for key, value in dataclasses.asdict(self).items()
        }


#: Named presets (measurements behind them: README, "Behaviour policies"). ``sac``: SB3's default SAC;
#: ``sac-4env``: SAC on 4 environments with one update per vector step (0.25 updates per env step, about 3x
#: the env steps per second of ``sac``); ``ppo``: PPO with RL-Zoo-style MuJoCo settings on 8 environments;
#: ``quick``: proves the machinery in seconds.
BEHAVIOR_PRESETS: dict[str, BehaviorTrainingConfig] = {
    "sac": BehaviorTrainingConfig(),
    "sac-4env": BehaviorTrainingConfig(total_steps=1_500_000, n_envs=4),
    "ppo": BehaviorTrainingConfig(
        algorithm="ppo",
        total_steps=6_000_000,
        checkpoint_interval=50_000,
        n_envs=8,
        batch_size=64,
        net_arch=(256, 256),
        activation="relu",
        log_std_init=-2.0,
        ortho_init=False,
        max_grad_norm=0.7,
        gae_lambda=0.9,
    ),
    "quick": BehaviorTrainingConfig(
        algorithm="ppo",
        total_steps=4_096,
        checkpoint_interval=1_024,
        evaluation_episodes=2,
        n_envs=2,
        n_steps=256,
        batch_size=64,
        n_epochs=2,
        net_arch=(32, 32),
    ),
}


def _make_model(task: Task, config: BehaviorTrainingConfig, seed: int) -> tuple[Any, Any]:
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    environment = make_vec_env(task.gym_id, n_envs=config.n_envs, seed=seed)
    normalizer = None
    if config.algorithm == "sac":
        model = SAC(
            "MlpPolicy",
            environment,
            learning_rate=config.learning_rate,
            buffer_size=config.buffer_size,
            learning_starts=config.learning_starts,
            batch_size=config.batch_size,
            gamma=config.gamma,
            train_freq=config.train_freq,
            gradient_steps=config.gradient_steps,
            policy_kwargs={"net_arch": list(config.net_arch)},
            seed=seed,
            device="cpu",
        )
    elif config.algorithm == "ppo":
        if config.normalize:
            environment = normalizer = VecNormalize(environment, gamma=config.gamma)
        model = PPO(
            "MlpPolicy",
            environment,
            learning_rate=config.learning_rate,
            n_steps=config.n_steps,
            batch_size=config.batch_size,
            n_epochs=config.n_epochs,
            gamma=config.gamma,
            gae_lambda=config.gae_lambda,
            clip_range=config.clip_range,
            ent_coef=config.ent_coef,
            max_grad_norm=config.max_grad_norm,
            policy_kwargs={
                "net_arch": {"pi": list(config.net_arch), "vf": list(config.net_arch)},
                "log_std_init": config.log_std_init,
                "ortho_init": config.ortho_init,
                "activation_fn": torch.nn.ReLU if config.activation == "relu" else torch.nn.Tanh,
            },
            seed=seed,
            device="cpu",
        )
    else:
        raise P3BenchError(f"Unknown behaviour algorithm '{config.algorithm}'.", "use 'sac' or 'ppo'.")
    return model, normalizer


def _resume_model(task: Task, config: BehaviorTrainingConfig, seed: int, resume: Path) -> tuple[Any, Any]:
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    environment = make_vec_env(task.gym_id, n_envs=config.n_envs, seed=seed + 1)
    normalizer = None
    if config.algorithm == "sac":
        model = SAC.load(resume / "model.zip", env=environment, device="cpu")
        if (resume / "replay_buffer.pkl").exists():
            model.load_replay_buffer(resume / "replay_buffer.pkl")
        # else: the buffer was not kept (it is large); training continues on fresh experience
    else:
        if config.normalize:
            environment = normalizer = VecNormalize.load(str(resume / "normalizer.pkl"), environment)
        model = PPO.load(resume / "model.zip", env=environment, device="cpu")
    return model, normalizer


def _save_resume_state(model: Any, normalizer: Any, resume: Path) -> None:
    resume.mkdir(parents=True, exist_ok=True)
    with atomic_path(resume / "model.zip") as temporary:
        model.save(temporary.with_suffix(".zip"))
        temporary.with_suffix(".zip").replace(temporary)
    if hasattr(model, "replay_buffer") and model.replay_buffer is not None:
        with atomic_path(resume / "replay_buffer.pkl") as temporary:
            model.save_replay_buffer(temporary)
    if normalizer is not None:
        with atomic_path(resume / "normalizer.pkl") as temporary:
            normalizer.save(str(temporary))


def _stochastic_returns(env: str, policy: BehaviorPolicy, episodes: int, seed: int) -> np.ndarray:
    """Returns of ``episodes`` episodes of the stochastic policy (the one that collects data)."""
    action_dim = get_task(env).action_dim
    return evaluate_returns(
        env, lambda obs, rng: policy.act(obs, rng.standard_normal((len(obs), action_dim))), episodes, seed
    )


def evaluate_policy(env: str, policy: BehaviorPolicy, episodes: int, seed: int) -> dict[str, float]:
    """Mean returns of the stochastic and the deterministic policy over ``episodes`` episodes each."""
    task = get_task(env)
    stochastic = _stochastic_returns(env, policy, episodes, seed)
    deterministic = evaluate_returns(env, lambda obs, rng: policy.act(obs), episodes, seed + 10_000)
    return {
        "stochastic_return": float(stochastic.mean()),
        "stochastic_return_std": float(stochastic.std()),
        "deterministic_return": float(deterministic.mean()),
        "stochastic_score": float(normalized_score(task, stochastic.mean())),
        "deterministic_score": float(normalized_score(task, deterministic.mean())),
    }


def select_levels(env: str, checkpoints: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Choose ``expert`` (best stochastic return) and ``medium`` (the checkpoint up to the expert whose
    stochastic return is nearest to a third of the expert's; checkpoints are in training order).

    The third is of the expert's return above the random policy's (D4RL's REF_MIN), so that on tasks whose
    random return is far from zero (negative on HalfCheetah) medium still sits a third of the way up.
    Ties go to the earlier checkpoint. Each choice records its rule.
    """
    task = get_task(env)
    returns = np.array([entry["stochastic_return"] for entry in checkpoints])
    expert = int(np.argmax(returns))
    target = task.ref_min_score + (returns[expert] - task.ref_min_score) / 3.0
    medium = int(np.argmin(np.abs(returns[: expert + 1] - target)))
    return {
        "expert": {"step": checkpoints[expert]["step"], "rule": "best checkpoint by stochastic return"},
        "medium": {
            "step": checkpoints[medium]["step"],
            "rule": f"stochastic return nearest to REF_MIN + (expert - REF_MIN) / 3 = {target:.1f}, "
            "among checkpoints up to the expert",
        },
    }


@dataclass(frozen=True)
class LevelChoiceConfig:
    """How :func:`choose_levels` re-scores the candidates for expert and medium.

    :param candidates: checkpoints re-scored per level: the best ``candidates`` by their training evaluation
        for expert; the ``candidates`` up to the expert nearest to medium's target for medium.
    :param episodes: episodes of the stochastic policy per re-scoring (at least 50: the issue's bar).
    :param seed: base of the re-scoring seeds (checkpoint ``s`` uses ``seed + s``), away from the training
        evaluations' seeds.
    """

    candidates: int = 5
    episodes: int = 50
    seed: int = 1_000_000


#: Re-scores one manifest entry: returns its ``rescore`` record (see :func:`rescore_checkpoint`).
Rescorer = Callable[[dict[str, Any]], dict[str, Any]]


def rescore_checkpoint(
    env: str, directory: Path, entry: dict[str, Any], config: LevelChoiceConfig
) -> dict[str, Any]:
    """Evaluate the stochastic policy of one checkpoint over ``config.episodes`` episodes, timed."""
    policy, _ = load_policy(directory / entry["file"])
    seed = config.seed + int(entry["step"])
    start = time.perf_counter()
    returns = _stochastic_returns(env, policy, config.episodes, seed)
    return {
        "episodes": config.episodes,
        "seed": seed,
        "stochastic_return": float(returns.mean()),
        "stochastic_return_std": float(returns.std()),
        "stochastic_score": float(normalized_score(env, returns.mean())),
        "seconds": time.perf_counter() - start,
    }


def choose_levels(
    env: str,
    checkpoints: list[dict[str, Any]],
    rescore: Rescorer,
    config: LevelChoiceConfig = LevelChoiceConfig(),
    available: Callable[[dict[str, Any]], bool] | None = None,
    choosing_episodes: int | None = None,
) -> dict[str, dict[str, Any]]:
    """Choose ``expert`` and ``medium`` on re-scored returns (the rule of ``behavior ship``).

    Expert: of the ``config.candidates`` checkpoints with the best training-evaluation stochastic return,
    the best by a fresh ``config.episodes``-episode evaluation. Medium: the target is a third of the way
    from REF_MIN to the re-scored expert (:func:`select_levels`' rule); of the ``config.candidates``
    checkpoints up to the expert nearest to it by their training evaluation, the nearest by re-scoring.
    Ties go to the earlier checkpoint.

    :param checkpoints: manifest entries; each re-scored one gets (or reuses) its ``rescore`` record.
    :param rescore: evaluates one entry (:func:`rescore_checkpoint`, or a stand-in in tests).
    :param available: only these entries are candidates (the shipped ones, when the rest are gone).
    :param choosing_episodes: episodes of the training evaluations, recorded beside their scores.
    """
    if config.candidates < 1 or config.episodes < 1:
        raise P3BenchError(
            f"Level choice needs at least 1 candidate and 1 episode, got {config}.", "use the defaults."
        )
    order = sorted(range(len(checkpoints)), key=lambda index: checkpoints[index]["step"])
    pool = [index for index in order if available is None or available(checkpoints[index])]
    if not pool:
        raise P3BenchError("No checkpoint file is there to choose medium and expert from.", "retrain.")

    def training_return(index: int) -> float:
        return float(checkpoints[index]["stochastic_return"])

    def rescored_return(index: int) -> float:
        entry = checkpoints[index]
        cached = entry.get("rescore")
        if (
            not cached
            or cached.get("episodes") != config.episodes
            or cached.get("seed") != config.seed + entry["step"]
        ):
            entry["rescore"] = rescore(entry)
        return float(entry["rescore"]["stochastic_return"])

    def record(index: int, rule: str, candidates: list[int]) -> dict[str, Any]:
        def scores(position: int) -> dict[str, Any]:
            entry = checkpoints[position]
            return {
                "step": entry["step"],
                "choosing_score": float(normalized_score(env, training_return(position))),
                "rescored_score": entry["rescore"]["stochastic_score"],
            }

        return {
            **scores(index),
            "rule": rule,
            "choosing_episodes": choosing_episodes,
            "rescored_episodes": config.episodes,
            "candidates": [scores(position) for position in candidates],
        }

    task = get_task(env)
    restricted = "" if available is None or len(pool) == len(order) else "; candidates: the checkpoints kept"
    top = sorted(pool, key=lambda index: (-training_return(index), order.index(index)))[: config.candidates]
    expert = max(top, key=lambda index: (rescored_return(index), -order.index(index)))
    target = task.ref_min_score + (rescored_return(expert) - task.ref_min_score) / 3.0
    before = pool[: pool.index(expert) + 1]
    near = sorted(before, key=lambda index: (abs(training_return(index) - target), order.index(index)))
    near = near[: config.candidates]
    medium = min(near, key=lambda index: (abs(rescored_return(index) - target), order.index(index)))
    return {
        "expert": record(
            expert,
            f"best stochastic return over {config.episodes} fresh episodes, among the {len(top)} best "
            f"checkpoints by their training evaluation{restricted}",
            top,
        ),
        "medium": record(
            medium,
            f"stochastic return over {config.episodes} fresh episodes nearest to REF_MIN + (expert - REF_MIN) / 3"
            f" = {target:.1f} (expert re-scored), among the {len(near)} checkpoints up to the expert nearest "
            f"to it by their training evaluation{restricted}",
            near,
        ),
    }


def _choose_in_directory(
    env: str, directory: Path, manifest: dict[str, Any], config: LevelChoiceConfig, rescore: Rescorer | None
) -> None:
    """Apply :func:`choose_levels` to the checkpoints whose files ``directory`` holds; record its cost."""
    rescore = rescore or (lambda entry: rescore_checkpoint(env, directory, entry, config))
    manifest["levels"] = choose_levels(
        env,
        manifest["checkpoints"],
        rescore,
        config,
        available=lambda entry: (directory / entry["file"]).is_file(),
        choosing_episodes=manifest.get("config", {}).get("evaluation_episodes"),
    )
    steps = {c["step"] for level in manifest["levels"].values() for c in level["candidates"]}
    manifest["level_choice"] = {
        **dataclasses.asdict(config),
        "rescored_steps": sorted(steps),
        "rescore_seconds": sum(
            entry["rescore"].get("seconds", 0.0)
            for entry in manifest["checkpoints"]
            if entry["step"] in steps
        ),
    }


def train_behavior(
    env: str,
    config: BehaviorTrainingConfig,
    seed: int = 0,
    directory: Path | None = None,
    choice: LevelChoiceConfig = LevelChoiceConfig(),
) -> dict[str, Any]:
    """Train (or resume training of) the behaviour policy of ``env``; return the final manifest.

    Interrupting is safe at any point: every file is written atomically, and a rerun continues from the
    last checkpoint (the SB3 state saved with it; the environments restart their episodes). At the end,
    medium and expert are chosen on re-scored returns (:func:`choose_levels`, configured by ``choice``).
    """
    import torch

    task = get_task(env)
    directory = directory or paths.behavior_dir() / env
    stored_config = directory / "config.json"
    wanted = {"config": config.as_dict(), "seed": seed}
    if stored_config.exists() and read_json(stored_config) != wanted:
        raise P3BenchError(
            f"{directory} holds a behaviour training with another config or seed.",
            "pass the same preset and seed to resume, or remove that directory to start afresh.",
        )
    write_json(stored_config, wanted)
    manifest_path = directory / MANIFEST
    manifest: dict[str, Any] = (
        read_json(manifest_path)
        if manifest_path.exists()
        else {"env": env, "gym_id": task.gym_id, "config": wanted["config"], "seed": seed, "checkpoints": []}
    )
    resume = directory / "resume"
    torch.manual_seed(seed)
    if manifest["checkpoints"] and (resume / "model.zip").exists():
        model, normalizer = _resume_model(task, config, seed, resume)
    else:
        model, normalizer = _make_model(task, config, seed)
        manifest["checkpoints"] = []
    checkpoint_directory = directory / "checkpoints"

    def record_checkpoint(elapsed: float) -> None:
        step = int(model.num_timesteps)
        policy = export_sb3_policy(model, normalizer)
        scores = evaluate_policy(env, policy, config.evaluation_episodes, seed=seed * 7919 + step)
        file_name = f"step_{step:09d}.pt"
        provenance = {"env": env, "algorithm": config.algorithm, "step": step, "seed": seed, **scores}
        sha256 = save_policy(policy, checkpoint_directory / file_name, provenance)
        manifest["checkpoints"].append(
            {
                "step": step,
                "file": f"checkpoints/{file_name}",
                "sha256": sha256,
                "wall_seconds": elapsed,
                **scores,
            }
        )
        manifest["levels"] = select_levels(env, manifest["checkpoints"])
        manifest["training_complete"] = False
        _save_resume_state(model, normalizer, resume)
        write_json(manifest_path, manifest)

    start = time.perf_counter()
    previous_wall = manifest["checkpoints"][-1]["wall_seconds"] if manifest["checkpoints"] else 0.0
    if not manifest["checkpoints"]:
        record_checkpoint(0.0)
    with tqdm(
        total=config.total_steps, initial=int(model.num_timesteps), desc=f"behavior {env}", unit="step"
    ) as bar:
        silence_logger(model)
        while model.num_timesteps < config.total_steps:
            chunk = min(config.checkpoint_interval, config.total_steps - model.num_timesteps)
            model.learn(total_timesteps=chunk, reset_num_timesteps=False, progress_bar=False)
            record_checkpoint(previous_wall + time.perf_counter() - start)
            last = manifest["checkpoints"][-1]
            bar.set_postfix(
                score=f"{last['stochastic_score']:.1f}", best=manifest["levels"]["expert"]["step"]
            )
            bar.update(int(model.num_timesteps) - bar.n)
    _choose_in_directory(env, directory, manifest, choice, None)
    manifest["training_complete"] = True
    write_json(manifest_path, manifest)
    return manifest


def behavior_source(env: str) -> Path | None:
    """The directory whose policies build datasets of ``env``: the user's training run, else the shipped one."""
    for directory in (paths.behavior_dir() / env, SHIPPED_DIRECTORY / env):
        if (directory / MANIFEST).is_file():
            return directory
    return None


def behavior_status(env: str) -> str | None:
    """Where the behaviour policies of ``env`` come from and whether their training finished, e.g.
    ``local training, partial (130000 steps)``; ``None`` when there are none."""
    directory = behavior_source(env)
    if directory is None:
        return None
    manifest = read_json(directory / MANIFEST)
    origin = "shipped" if directory == SHIPPED_DIRECTORY / env else "local training"
    steps = max((entry["step"] for entry in manifest["checkpoints"]), default=0)
    state = "complete" if manifest.get("training_complete") else "partial"
    return f"{origin}, {state} ({steps} steps)"


def load_manifest(env: str) -> tuple[Path, dict[str, Any]]:
    """The behaviour manifest of ``env`` and its directory, or an error saying how to get one."""
    directory = behavior_source(env)
    if directory is None:
        raise P3BenchError(
            f"No behaviour policy for {env}: neither {paths.behavior_dir() / env} nor the package has one.",
            f"train one with 'p3bench behavior train {env}' (or install a p3bench release that ships them).",
        )
    return directory, read_json(directory / MANIFEST)


def checkpoint_entry(manifest: dict[str, Any], step: int) -> dict[str, Any]:
    """The manifest entry of the checkpoint at ``step``."""
    for entry in manifest["checkpoints"]:
        if entry["step"] == step:
            return entry
    raise P3BenchError(
        f"The behaviour manifest has no checkpoint at step {step}.", "retrain or reinstall it."
    )


def replay_checkpoints(manifest: dict[str, Any]) -> list[tuple[dict[str, Any], int]]:
    """Checkpoints that open medium-replay, each with the training steps it covered.

    Checkpoint ``j`` (at step ``s_j``) acted from ``s_j`` until the next checkpoint, so the series before
    the medium checkpoint covers exactly the training steps up to medium: a deterministic stand-in for
    the replay buffer of the agent until it reached medium.
    """
    medium_step = manifest["levels"]["medium"]["step"]
    series = sorted(
        (entry for entry in manifest["checkpoints"] if entry["step"] <= medium_step), key=lambda e: e["step"]
    )
    if len(series) < 2:
        raise P3BenchError(
            "The medium checkpoint is the first one, so there is no training history for medium-replay.",
            "train the behaviour policy longer, with checkpoints before it reaches medium.",
        )
    return [
        (entry, following["step"] - entry["step"])
        for entry, following in zip(series[:-1], series[1:], strict=True)
    ]


def ship_behavior(
    env: str,
    source: Path | None = None,
    choice: LevelChoiceConfig = LevelChoiceConfig(),
    rescore: Rescorer | None = None,
) -> Path:
    """Copy the checkpoints that a fresh-clone build needs (the replay series, medium, expert) into the package,
    and remove the shipped ones that it no longer needs.

    Medium and expert are chosen by :func:`choose_levels` among the checkpoints whose files ``source`` holds
    (all of a training run; only the shipped ones when ``source`` is the package's own directory, which
    re-chooses in place). The re-scores are written back to the source manifest too, so they are not repeated.
    """
    source = source or paths.behavior_dir() / env
    manifest = read_json(source / MANIFEST)
    _choose_in_directory(env, source, manifest, choice, rescore)  # the current rule, recorded
    manifest.setdefault("training_complete", False)
    needed = {step for step in (manifest["levels"]["medium"]["step"], manifest["levels"]["expert"]["step"])}
    needed |= {entry["step"] for entry, _ in replay_checkpoints(manifest)}
    destination = SHIPPED_DIRECTORY / env
    (destination / "checkpoints").mkdir(parents=True, exist_ok=True)
    in_place = source.resolve() == destination.resolve()
    if not in_place:
        write_json(source / MANIFEST, manifest)
    for entry in manifest["checkpoints"]:
        entry["shipped"] = entry["step"] in needed
        if entry["shipped"]:
            if not in_place:
                shutil.copy2(source / entry["file"], destination / entry["file"])
            if file_sha256(destination / entry["file"]) != entry["sha256"]:
                raise P3BenchError(
                    f"Checkpoint {entry['file']} does not match its recorded hash.", "retrain it."
                )
    # a re-ship after longer training moves medium and expert: the old ones are no longer read (git keeps them)
    kept = {entry["file"] for entry in manifest["checkpoints"] if entry["shipped"]}
    for shipped in (destination / "checkpoints").glob("*.pt"):
        if shipped.relative_to(destination).as_posix() not in kept:
            shipped.unlink()
    write_json(destination / MANIFEST, manifest)
    return destination

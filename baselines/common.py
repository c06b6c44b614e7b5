"""What every baseline shares: the budget clock, checkpoints, the dataset as tensors, the pool's model
objectives, and the driver that trains a sweep of Stable-Baselines3 agents with checkpoints and resume.

Model objectives (Eq. 4 of the paper): ``J^r = E[sum_h r_hat]`` and ``J^u = E[sum_h exp(-u / kappa)]`` over
``H`` model steps from the dataset's initial states, the mean over a batch of rollouts of each policy, so that
baseline pools can be drawn on P3's axes. All policies and all their rollouts run as one batch of lanes of a
:class:`~envs.model_env.ModelVectorEnv`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from p3bench.common.clock import RunClock
from p3bench.common.files import atomic_path
from p3bench.common.sb3 import silence_logger
from p3bench.data.dataset import OfflineDataset
from p3bench.data.policies import BehaviorPolicy
from p3bench.envs.rollouts import policy_returns
from p3bench.errors import P3BenchError
from p3bench.pools import ModulePoolActor
from p3bench.snapshots import budget_progress, due_fractions

#: Which limit ended a policy's training.
STOPPED_BY_UPDATES, STOPPED_BY_WALL_CLOCK = "updates", "wall_clock"


class BudgetClock(RunClock):
    """Wall-clock accounting that survives a resume: ``elapsed`` includes the seconds of earlier sessions, and
    ``cpu_elapsed`` this process's CPU seconds beside them (:mod:`p3bench.common.clock`).

    :param budget_minutes: the limit, or ``None`` for none.
    :param spent_seconds: seconds already spent before this session (from a checkpoint).
    :param scope: ``run`` (the limit of the whole run) or ``candidate`` (each candidate's own limit).
    :param spent_cpu_seconds: CPU seconds spent before this session, ``None`` when the checkpoint did not keep them.
    """

    def __init__(
        self,
        budget_minutes: float | None,
        spent_seconds: float = 0.0,
        scope: str = "run",
        spent_cpu_seconds: float | None = 0.0,
    ) -> None:
        super().__init__(spent_seconds, spent_cpu_seconds)
        self.budget_seconds = None if budget_minutes is None else 60.0 * float(budget_minutes)
        self.scope = scope

    def exhausted(self) -> bool:
        return self.budget_seconds is not None and self.elapsed >= self.budget_seconds

    def member_deadline(self, started: float, remaining_members: int) -> float | None:
        """The wall-clock deadline (in elapsed seconds) of the member that started at elapsed ``started``: its
        own budget after its start (scope ``candidate``), or an equal share of what was left when it started
        (scope ``run``). Both depend on ``started`` alone, so a member resumed from a checkpoint keeps the
        deadline it started with (a share of what is left *now* would grant it a second share)."""
        if self.budget_seconds is None:
            return None
        if self.scope == "candidate":
            return started + self.budget_seconds
        left = max(self.budget_seconds - started, 0.0)
        return started + left / max(remaining_members, 1)


@dataclass
class TrainedMembers:
    """What a baseline's trainer returns: one policy per candidate (sweep value) and what each cost.

    :param members: per candidate: its sweep value, updates, model steps, wall seconds, budget minutes and the
        limit that stopped it.
    :param snapshots: per candidate, its learning-curve snapshots (:func:`keep_snapshots`).
    :param extra: run-level facts for the pool file (e.g. MOReL's dataset maximum disagreement).
    """

    policies: list[BehaviorPolicy]
    members: list[dict[str, Any]]
    wall_seconds: float
    snapshots: list[list[dict[str, Any]]]
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class BaselineResult:
    """A finished baseline run: its pool and what was spent making it.

    :param policies: the pool's networks, one per sweep value (one for an unswept run).
    :param entries: one metadata dict per policy (sweep value, updates, ``objectives`` when a model exists).
    :param members: per policy: updates, model steps, wall seconds and the limit that stopped it.
    :param snapshot_policies: the learning-curve snapshots of every candidate, in order.
    :param snapshot_entries: one metadata dict per snapshot (candidate, sweep value, fraction, updates, wall).
    """

    policies: list[BehaviorPolicy]
    entries: list[dict[str, Any]]
    members: list[dict[str, Any]] = field(default_factory=list)
    wall_seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    snapshot_policies: list[BehaviorPolicy] = field(default_factory=list)
    snapshot_entries: list[dict[str, Any]] = field(default_factory=list)

    @property
    def updates(self) -> int:
        return int(sum(member["updates"] for member in self.members))

    @property
    def model_steps(self) -> int:
        return int(sum(member.get("model_steps", 0) for member in self.members))


# -- data and networks ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TransitionTensors:
    """The dataset's transitions on ``device``: ``not_done`` is 0 where the environment terminated (a time-out
    still bootstraps)."""

    observations: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_observations: torch.Tensor
    not_done: torch.Tensor

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @classmethod
    def from_dataset(cls, dataset: OfflineDataset, device: str | torch.device = "cpu") -> TransitionTensors:
        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(array, dtype=np.float32), device=device)

        return cls(
            tensor(dataset.observations),
            tensor(dataset.actions),
            tensor(dataset.rewards),
            tensor(dataset.next_observations),
            1.0 - tensor(dataset.terminals),
        )

    def minibatch(self, index: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (
            self.observations[index],
            self.actions[index],
            self.rewards[index],
            self.next_observations[index],
            self.not_done[index],
        )


def deterministic_policy(
    observation_dim: int,
    action_dim: int,
    hidden_sizes: Sequence[int],
    observation_mean: torch.Tensor | None = None,
    observation_std: torch.Tensor | None = None,
) -> BehaviorPolicy:
    """A ``tanh_gaussian`` :class:`BehaviorPolicy` whose deterministic action ``tanh(mu(s))`` is trained directly
    (TD3+BC, BC); the log-std head is unused. The normalizer is the dataset's state mean and std when given."""
    policy = BehaviorPolicy(
        {
            "observation_dim": int(observation_dim),
            "action_dim": int(action_dim),
            "hidden_sizes": [int(width) for width in hidden_sizes],
            "activation": "relu",
            "distribution": "tanh_gaussian",
            "observation_clip": None,
        }
    )
    with torch.no_grad():
        if observation_mean is not None:
            policy.observation_mean.copy_(observation_mean)
        if observation_std is not None:
            policy.observation_std.copy_(observation_std)
    return policy


def state_statistics(
    observations: torch.Tensor, enabled: bool = True, epsilon: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """The dataset's state mean and std (+ ``epsilon``, TD3+BC's normalization); zeros and ones when the
    normalization is switched off."""
    if not enabled:
        return torch.zeros_like(observations[0]), torch.ones_like(observations[0])
    return observations.mean(0), observations.std(0) + epsilon


class TwinCritic(nn.Module):
    """``count`` Q MLPs computed together: every layer is one ``baddbmm`` over weights ``[count, in, out]``.

    Initialized like ``nn.Linear`` (uniform in +-1/sqrt(fan_in)). :meth:`forward` returns ``[count, B]``.
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int],
        count: int = 2,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        widths = [observation_dim + action_dim, *hidden_sizes, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            weight = (torch.rand(count, fan_in, fan_out, generator=generator) * 2 - 1) * bound
            bias = (torch.rand(count, 1, fan_out, generator=generator) * 2 - 1) * bound
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(bias))
        self.count = count

    def forward(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        hidden = torch.cat([observations, actions], dim=-1).unsqueeze(0).expand(self.count, -1, -1)
        last = len(self.weights) - 1
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            hidden = torch.baddbmm(bias, hidden, weight)
            if layer < last:
                hidden = torch.relu(hidden)
        return hidden.squeeze(-1)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging ``target <- (1 - tau) target + tau source``, one fused op per parameter list."""
    target_parameters = list(target.parameters())
    torch._foreach_lerp_(target_parameters, list(source.parameters()), tau)


# -- checkpoints ----------------------------------------------------------------------------------------------
def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write a learner checkpoint atomically (a crash never leaves a half-written one)."""
    with atomic_path(path) as temporary:
        torch.save(payload, temporary)


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint at ``path``, or ``None`` when there is none."""
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError) as error:
        raise P3BenchError(
            f"Cannot read the checkpoint {path} ({type(error).__name__}).",
            "delete the run directory and start the run afresh.",
        ) from error


def policy_state(policy: BehaviorPolicy) -> dict[str, Any]:
    return {
        "architecture": policy.architecture,
        "state_dict": {key: value.detach().cpu().clone() for key, value in policy.state_dict().items()},
    }


def policy_from_state(payload: dict[str, Any]) -> BehaviorPolicy:
    policy = BehaviorPolicy(payload["architecture"])
    policy.load_state_dict(payload["state_dict"])
    return policy.eval()


# -- model objectives (Eq. 4) ------------------------------------------------------------------------------------
@torch.no_grad()
def model_objectives(
    model: Any,
    env: str,
    policies: Sequence[BehaviorPolicy],
    start_observations: np.ndarray,
    episodes: int,
    horizon: int,
    kappa: float = 1.5,
    seed: int = 0,
    device: str | torch.device = "cpu",
    clip_observations: bool = True,
) -> list[list[float]]:
    """``[J^r, J^u]`` of every policy: the mean over ``episodes`` model rollouts of its deterministic action.

    Every policy's rollouts are lanes stepped together (:func:`p3bench.envs.rollouts.policy_returns`); a lane's
    sums stop at the end of its first episode (horizon ``H``, the task's termination, or an invalid prediction).

    :param start_observations: rho_0 hat, the dataset's initial observations.
    :param clip_observations: the rollouts' observation clip (the learner's own setting; the model-free
        learners, which have none, take the default).
    """
    actor = ModulePoolActor(list(policies), device)
    outcome = policy_returns(
        model,
        env,
        actor,
        start_observations,
        episodes,
        horizon,
        kappa,
        seed=seed,
        clip_observations=clip_observations,
    )
    return outcome.returns.tolist()


# -- a sweep of Stable-Baselines3 agents ---------------------------------------------------------------------------
@dataclass(frozen=True)
class SB3Member:
    """How to make, restore and count one SB3 agent of a sweep.

    :param build: a fresh agent for a sweep value (including any behaviour-cloning start).
    :param restore: the agent of a sweep value from its saved files (``agent.zip`` and, where the learner has
        one, ``replay.pkl``), bound to a fresh environment.
    :param updates_done: the agent's count of updates (the budget's unit).
    :param steps_for: environment steps that ``learn`` still needs, from the agent's current state, to reach a
        given update count (an upper bound: the budget callback stops it exactly).
    :param saves_replay: whether the checkpoint includes the replay buffer (off-policy learners).
    :param start_details: what ``build`` measured about a sweep value's start (e.g. its behaviour-cloning
        loss), asked right after ``build``; kept in the checkpoint, so a member restored in another process
        still reports it, and written into the member's accounting.
    """

    build: Callable[[float], Any]
    restore: Callable[[float, Path, Path | None], Any]
    updates_done: Callable[[Any], int]
    steps_for: Callable[[Any, int], int]
    saves_replay: bool
    start_details: Callable[[float], dict[str, Any]] | None = None


def keep_snapshots(
    snapshots: list[dict[str, Any]],
    fractions: Sequence[float],
    progress: float,
    updates: int,
    wall_seconds: float,
    policy: Callable[[], BehaviorPolicy],
) -> None:
    """Append a learning-curve snapshot (the policy's weights, its updates and wall seconds) for every fraction
    of the budget that ``progress`` has reached and ``snapshots`` does not hold yet (:mod:`p3bench.snapshots`);
    ``policy`` is called only when one is due. ``progress = inf`` takes every fraction left (the final policy)."""
    due = due_fractions(fractions, len(snapshots), progress)
    if not due:
        return
    state = policy_state(policy())
    for fraction in due:
        snapshots.append(
            {
                "fraction": fraction,
                "updates": int(updates),
                "wall_seconds": float(wall_seconds),
                "policy": state,
            }
        )


def _stop_callback(
    member_updates: int,
    deadline: float | None,
    clock: BudgetClock,
    checkpoint_every: int,
    save: Callable[[Any], None],
    snapshot: Callable[[Any], None],
    updates_done: Callable[[Any], int],
    bar: tqdm,
) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class BudgetCallback(BaseCallback):
        """Stops ``learn`` at the update budget or the wall-clock deadline; snapshots and checkpoints on the
        way."""

        def __init__(self) -> None:
            super().__init__()
            self.stopped_by: str | None = None
            self.last_saved = -1

        def _on_step(self) -> bool:
            done = updates_done(self.model)
            if done > bar.n:
                bar.update(done - bar.n)
            snapshot(self.model)
            if done >= member_updates:
                self.stopped_by = STOPPED_BY_UPDATES
                return False
            if deadline is not None and clock.elapsed >= deadline:
                self.stopped_by = STOPPED_BY_WALL_CLOCK
                return False
            if done // checkpoint_every > self.last_saved // checkpoint_every and done > 0:
                save(self.model)
                self.last_saved = done
            return True

    return BudgetCallback()


@dataclass(frozen=True)
class SweepBudget:
    """The limits of every member of a sweep: its updates, the wall-clock budget and its scope, and the fractions
    of the member's budget at which its policy is kept (:class:`~baselines.config.BudgetFields`)."""

    member_updates: int
    budget_minutes: float | None
    scope: str
    snapshot_fractions: tuple[float, ...]

    @classmethod
    def of(cls, config: Any) -> SweepBudget:
        return cls(
            config.updates, config.budget_minutes, config.budget_scope, tuple(config.snapshot_fractions)
        )


def train_sb3_sweep(
    name: str,
    sweep_key: str,
    values: Sequence[float],
    member: SB3Member,
    budget: SweepBudget,
    checkpoint_every: int,
    checkpoint_path: Path,
    resume: bool,
) -> TrainedMembers:
    """Train one SB3 agent per sweep value, one after another, with checkpoints and resume.

    ``checkpoint_path`` (``checkpoint.pt``) records the finished members (their exported policies, snapshots and
    budget accounting) and the member in progress, whose agent (and replay buffer) files sit beside it, named by
    their update count and written before the checkpoint that points to them. A wall-clock budget applies per
    member (scope ``candidate``) or to the whole run (scope ``run``: each member gets an equal share of what is
    left as the run goes).

    :return: the exported policies, one dict per member (``sweep_key`` value, updates, model steps, wall
        seconds, its budget minutes, ``stopped_by``), the run's wall seconds and each member's learning-curve
        snapshots (:func:`keep_snapshots`).
    """
    from p3bench.data.policies import export_sb3_policy

    state = load_checkpoint(checkpoint_path) if resume else None
    state = state or {"finished": [], "current": None, "wall_seconds": 0.0, "cpu_seconds": 0.0}
    # a checkpoint written before CPU seconds were kept has none: the run's CPU seconds are then unknown
    clock = BudgetClock(budget.budget_minutes, state["wall_seconds"], budget.scope, state.get("cpu_seconds"))
    directory = checkpoint_path.parent
    member_updates = budget.member_updates

    def write_state() -> None:
        state["wall_seconds"], state["cpu_seconds"] = clock.elapsed, clock.cpu_elapsed
        save_checkpoint(checkpoint_path, state)

    for index, value in enumerate(values):
        if index < len(state["finished"]):
            continue
        current = state["current"] if state["current"] and state["current"]["index"] == index else None
        if current is not None:
            agent = member.restore(
                value,
                directory / current["agent"],
                directory / current["replay"] if current.get("replay") else None,
            )
            started = clock.elapsed - current["wall_seconds"]
            cpu_started = _minus(clock.cpu_elapsed, current.get("cpu_seconds"))
            snapshots: list[dict[str, Any]] = list(current.get("snapshots", []))
            details = dict(current.get("details", {}))
        else:
            agent = member.build(value)
            started, cpu_started = clock.elapsed, clock.cpu_elapsed
            snapshots = []
            details = member.start_details(value) if member.start_details is not None else {}
        deadline = clock.member_deadline(started, len(values) - index)
        member_seconds = None if deadline is None else deadline - started

        def save(
            agent: Any,
            index: int = index,
            started: float = started,
            cpu_started: float | None = cpu_started,
            snapshots: list = snapshots,
            details: dict = details,
        ) -> None:
            done = member.updates_done(agent)
            files = {"agent": f"member{index}-agent-{done}.zip"}
            with atomic_path(directory / files["agent"]) as temporary, temporary.open("wb") as handle:
                agent.save(handle)
            if member.saves_replay:
                files["replay"] = f"member{index}-replay-{done}.pkl"
                with atomic_path(directory / files["replay"]) as temporary, temporary.open("wb") as handle:
                    agent.save_replay_buffer(handle)
            previous = state["current"]
            state["current"] = {
                "index": index,
                "wall_seconds": clock.elapsed - started,
                "cpu_seconds": _minus(clock.cpu_elapsed, cpu_started),
                "snapshots": snapshots,
                "details": details,
                **files,
            }
            write_state()
            for key in ("agent", "replay"):  # the files of the previous checkpoint are no longer pointed to
                if previous and previous.get(key) and previous[key] != files.get(key):
                    (directory / previous[key]).unlink(missing_ok=True)

        def snapshot(
            agent: Any,
            progress: float | None = None,
            started: float = started,
            snapshots: list = snapshots,
            member_seconds: float | None = member_seconds,
        ) -> None:
            done, spent = member.updates_done(agent), clock.elapsed - started
            if progress is None:
                progress = budget_progress(done, member_updates, spent, member_seconds)
            keep_snapshots(
                snapshots, budget.snapshot_fractions, progress, done, spent, lambda: export_sb3_policy(agent)
            )

        label = f"{name} {sweep_key}={value:g}"
        with tqdm(total=member_updates, initial=member.updates_done(agent), desc=label, unit="update") as bar:
            callback = _stop_callback(
                member_updates, deadline, clock, checkpoint_every, save, snapshot, member.updates_done, bar
            )
            callback.last_saved = member.updates_done(agent)
            if member.updates_done(agent) < member_updates and not (
                deadline is not None and clock.elapsed >= deadline
            ):
                steps = member.steps_for(agent, member_updates)
                silence_logger(agent)
                agent.learn(steps, callback=callback, reset_num_timesteps=current is None)
            stopped_by = callback.stopped_by
            if stopped_by is None:
                stopped_by = (
                    STOPPED_BY_UPDATES
                    if member.updates_done(agent) >= member_updates
                    else STOPPED_BY_WALL_CLOCK
                )
        snapshot(agent, progress=math.inf)  # the fractions still due are the final policy's
        policy = export_sb3_policy(agent)
        state["finished"].append(
            {
                **details,
                "policy": policy_state(policy),
                "snapshots": snapshots,
                sweep_key: float(value),
                "updates": int(member.updates_done(agent)),
                "model_steps": int(agent.num_timesteps),
                "wall_seconds": clock.elapsed - started,
                "cpu_seconds": _minus(clock.cpu_elapsed, cpu_started),
                "budget_minutes": None if member_seconds is None else member_seconds / 60.0,
                "stopped_by": stopped_by,
            }
        )
        previous = state["current"]
        state["current"] = None
        write_state()
        for key in ("agent", "replay"):
            if previous and previous.get(key):
                (directory / previous[key]).unlink(missing_ok=True)
    policies = [policy_from_state(item["policy"]) for item in state["finished"]]
    members = [
        {key: value for key, value in item.items() if key not in ("policy", "snapshots")}
        for item in state["finished"]
    ]
    snapshots = [list(item.get("snapshots", [])) for item in state["finished"]]
    return TrainedMembers(policies, members, clock.elapsed, snapshots)


def _minus(now: float | None, start: float | None) -> float | None:
    """``now - start``, or ``None`` when either is unknown (CPU seconds of a run resumed from an older checkpoint)."""
    return None if now is None or start is None else now - start

"""Algorithm 1 (Pareto policy pool), with Algorithm 2 as its update, all policies as one batch.

Per update, every *branch* (a policy with its reference vector) rolls out its 2k antithetic perturbations
through the model as one batch; the three gradients of ``F = (J^r, J^u, Psi)`` (Eq. 22) come from those
rollouts (Eq. 21); Algorithm 2 turns them into a direction and the policy takes the plain step
``theta <- theta + eta * direction``.

Schedule (``T = n (T_g + 2 T_l)`` updates in total, so 200 per policy and 250 pool entries for Table 4):

1. ``T_g`` updates of the n policies towards ``v_1..v_n`` (Alg. 1 lines 5-8), from one behaviour-cloned start.
2. The Pareto extension (lines 9-13): ``T_l`` updates towards ``v_i^+`` and ``T_l`` towards ``v_i^-``
   (Eq. 8). With ``extension_start="from-pareto-policy"`` (section 4.2.2, default) both phases start from
   pi_i and run side by side as 2n branches; with ``"sequential"`` (Alg. 1 read literally) the v_i^- phase
   continues from where the v_i^+ phase ended. Before each of these updates the current policy is stored in
   the pool (line 12), with its objective estimates, its reference vector and its update index.
3. Off by default, departing from Alg. 1 (``guided_candidate_every = m > 0``): the pool also keeps the start
   and every m-th guided-phase policy as candidates, so that selection can fall back on policies nearer the
   data (the behaviour-cloned start, the early guided updates) when the model's optimum does not transfer.

For the learning curves (issue 16, item 3), the population after the ES step at which each of
``snapshot_fractions`` of the total updates ``T`` is reached is kept beside the pool (:mod:`p3bench.snapshots`).

Rules the paper leaves open, made here:

- the normalized objective space: :mod:`p3bench.p3.normalization` (population ideal / nadir, fixed per step;
  ``objective_box="policy-means"``: the ideal / nadir of the n policies' mean objectives);
- ``J(theta_t)`` for Algorithm 2's tests (lines 2-3) is the mean of the normalized objectives over the 2k
  antithetic rollouts of that update: 60 trajectories for k = 30, whose mean differs from ``J(theta_t)`` by
  O(nu^2) and whose noise is what the threshold psi = -1e-3 is compared with. No extra rollouts are spent.
- Each antithetic pair shares its start state and the model's random numbers (elite choice and noise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from p3bench.common.clock import RunClock
from p3bench.common.files import atomic_path
from p3bench.data.dataset import OfflineDataset
from p3bench.dynamics.ensemble import ProbabilisticEnsemble
from p3bench.dynamics.termination import clip_function, termination_function
from p3bench.p3.behavior_cloning import behavior_clone
from p3bench.p3.config import P3Config
from p3bench.p3.constraint import constraint_value
from p3bench.p3.evolution_strategy import antithetic_gradients
from p3bench.p3.normalization import OBJECTIVE_FLOOR, ObjectiveNormalizer
from p3bench.p3.objectives import ModelRandomness, rollout_objectives
from p3bench.p3.policy import BatchedPolicy, PolicyShape
from p3bench.p3.reference_vectors import extension_vectors, reference_vectors
from p3bench.p3.two_stage import ASCEND, STAGE_NAMES, two_stage_step
from p3bench.snapshots import due_fractions


@dataclass
class P3State:
    """Everything a run needs to continue exactly where it stopped (saved at checkpoints)."""

    update: int
    parameters: torch.Tensor
    references: torch.Tensor
    policy_of_branch: list[int]
    phase_of_branch: list[str]
    generator_state: torch.Tensor
    pool_parameters: list[torch.Tensor] = field(default_factory=list)
    pool_entries: list[dict[str, Any]] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)
    model_steps: int = 0
    wall_seconds: float = 0.0
    cpu_seconds: float | None = None  # None: a checkpoint written before CPU seconds were kept
    behavior_cloning_loss: float = float("nan")
    guided_parameters: torch.Tensor | None = None
    start_parameters: torch.Tensor | None = None
    policy_updates: int = 0
    snapshots: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class PoolResult:
    """The output of Algorithm 1: the pool, and what the run did to make it.

    :param start_parameters: ``[P]``, the behaviour-cloned start the n policies began from (A.6 (1)), kept so
        that the pool can be compared with it (issue 15: the start may beat every pool policy); ``None`` when
        the run did not start from behaviour cloning, or its checkpoint predates the field.
    """

    parameters: torch.Tensor
    entries: list[dict[str, Any]]
    shape: PolicyShape
    observation_mean: torch.Tensor
    observation_std: torch.Tensor
    history: list[dict[str, Any]]
    model_steps: int
    wall_seconds: float
    behavior_cloning_loss: float
    start_parameters: torch.Tensor | None = None
    snapshots: list[dict[str, Any]] = field(default_factory=list)
    cpu_seconds: float | None = None

    def policy(self) -> BatchedPolicy:
        return BatchedPolicy(self.shape, self.observation_mean, self.observation_std)


class ParetoPolicyPool:
    """Runs Algorithm 1 on one dataset and one trained model.

    :param checkpoint_path: where the state is saved every ``config.checkpoint_every`` updates and read back
        on resume; ``None`` to run without checkpoints.
    """

    def __init__(
        self,
        dataset: OfflineDataset,
        env: str,
        model: ProbabilisticEnsemble,
        config: P3Config,
        seed: int,
        device: str | torch.device = "cpu",
        checkpoint_path: Path | None = None,
    ) -> None:
        self.config, self.seed, self.model = config, seed, model
        self.device = torch.device(device)
        self.checkpoint_path = checkpoint_path
        self.terminated = termination_function(env)
        self.clip = clip_function(env) if config.clip_observations else None
        observations = torch.as_tensor(dataset.observations, device=self.device)
        self.observations = observations
        self.actions = torch.as_tensor(dataset.actions, device=self.device)
        self.start_pool = torch.as_tensor(dataset.initial_observations, device=self.device)
        if config.state_normalization:  # A.6 (2): the dataset's state mean and std
            mean, std = observations.mean(0), observations.std(0).clamp_min(1e-6)
        else:
            mean, std = torch.zeros(observations.shape[1]), torch.ones(observations.shape[1])
        self.shape = PolicyShape(observations.shape[1], self.actions.shape[1], tuple(config.hidden_sizes))
        self.policy = BatchedPolicy(self.shape, mean.to(self.device), std.to(self.device))
        self.base_references = torch.as_tensor(
            reference_vectors(config.reference_count, config.tau_a, config.tau_b), dtype=torch.float32
        )

    # -- set-up --------------------------------------------------------------------------------------------------
    def _clone(self, generator: torch.Generator) -> tuple[torch.Tensor, float]:
        """Behaviour cloning (A.6 (1)) from the next initialization that ``generator`` (seeded with the run's
        seed) draws, with its own generator seeded likewise: the seed and config fix the start."""
        config = self.config
        return behavior_clone(
            self.policy,
            self.shape.initial_parameters(generator).to(self.device),
            self.observations,
            self.actions,
            config.behavior_cloning_steps,
            config.behavior_cloning_batch_size,
            config.behavior_cloning_learning_rate,
            torch.Generator(device=self.device).manual_seed(self.seed),
        )

    def behavior_cloned_start(self) -> tuple[torch.Tensor, float]:
        """The behaviour-cloned start that :meth:`run` begins from with this seed and config, fitted again
        (deterministic for the same torch, device and thread count; other thread counts may round
        differently), with the final minibatch loss. With ``behavior_cloning`` off, the start such a run would
        have had. For runs whose pool predates :attr:`PoolResult.start_parameters`."""
        return self._clone(torch.Generator().manual_seed(self.seed))

    def _initial_state(self) -> P3State:
        config = self.config
        generator = torch.Generator().manual_seed(self.seed)
        count = config.reference_count
        start = None
        if config.behavior_cloning:
            start, loss = self._clone(generator)
            parameters = start.expand(count, -1).clone()
        else:
            parameters = torch.stack([self.shape.initial_parameters(generator) for _ in range(count)]).to(
                self.device
            )
            loss = float("nan")
        if config.scalarization:
            # random weights, uniform on the simplex (Dirichlet(1, 1): normalized exponentials), one per policy in
            # place of the reference vectors, drawn from the run's seeded generator so that a seed fixes them
            exponentials = -torch.log1p(-torch.rand(count, 2, generator=generator))
            references = (exponentials / exponentials.sum(1, keepdim=True)).to(torch.float32)
        else:
            references = self.base_references.clone()
        return P3State(
            update=0,
            parameters=parameters,
            references=references,
            policy_of_branch=list(range(count)),
            phase_of_branch=["guided"] * count,
            generator_state=generator.get_state(),
            behavior_cloning_loss=loss,
            start_parameters=None if start is None else start.detach().cpu().clone(),
            cpu_seconds=0.0,
        )

    def _schedule(self, update: int) -> str:
        """The phase of Algorithm 1 that ES step ``update`` (0-based) belongs to."""
        config = self.config
        guided = config.guided_updates
        if config.scalarization or not config.pareto_extension:
            return "guided" if update < guided else "stored"
        if update < guided:
            return "guided"
        if config.extension_start == "sequential":
            return "v+" if update < guided + config.extension_updates else "v-"
        return "extension"

    def _policy_update(self, iteration: int, phase: str) -> int:
        """The index of this update among the T_g + 2 T_l updates of its policy (Algorithm 1's counter)."""
        if self.config.parallel_extension and phase == "v-":
            return iteration + self.config.extension_updates
        return iteration

    def _enter_phase(self, state: P3State, phase: str) -> None:
        """Set up the branches when a phase begins (the extension vectors of Eq. 8)."""
        config = self.config
        count = config.reference_count
        if phase == "extension":  # both extension phases side by side, both from pi_i (section 4.2.2)
            plus, minus = zip(
                *(extension_vectors(v.numpy(), config.epsilon) for v in self.base_references), strict=True
            )
            state.references = torch.as_tensor(np.concatenate([plus, minus]), dtype=torch.float32)
            state.parameters = torch.cat([state.parameters, state.parameters]).clone()
            state.policy_of_branch = list(range(count)) * 2
            state.phase_of_branch = ["v+"] * count + ["v-"] * count
        elif phase in ("v+", "v-"):
            index = 0 if phase == "v+" else 1
            state.references = torch.as_tensor(
                np.stack([extension_vectors(v.numpy(), config.epsilon)[index] for v in self.base_references]),
                dtype=torch.float32,
            )
            state.phase_of_branch = [phase] * count
        elif phase == "stored":
            state.phase_of_branch = ["stored"] * count

    # -- one update of every branch (Algorithm 2) -------------------------------------------------------------------
    def _update(self, state: P3State, generator: torch.Generator) -> dict[str, Any]:
        config = self.config
        branches, parameter_count = state.parameters.shape
        k, nu = config.perturbations, config.perturbation_std
        eps = torch.randn(branches, k, parameter_count, generator=generator).to(self.device)
        perturbed = torch.cat(
            [state.parameters[:, None] + nu * eps, state.parameters[:, None] - nu * eps], dim=1
        ).reshape(branches * 2 * k, parameter_count)
        pair = torch.arange(branches * k, device=self.device).reshape(branches, 1, k)
        stream_of = torch.cat([pair, pair], dim=1).reshape(-1)  # +eps_i and -eps_i share stream i
        randomness = ModelRandomness(
            branches * k,
            self.model.elites,
            self.model.target_dim,
            int(torch.randint(2**62, (1,), generator=generator)),
            self.device,
        )
        totals = rollout_objectives(
            self.model,
            self.terminated,
            self.policy,
            perturbed,
            self.start_pool,
            stream_of,
            randomness,
            config.horizon,
            config.kappa,
            self.clip,
        )
        raw = totals.objectives().reshape(branches, 2 * k, 2)
        references = state.references.to(self.device)
        if config.objective_box == "policy-means":
            normalizer = ObjectiveNormalizer.from_policy_means(raw)  # fixed for this whole step
            # rollouts fall outside the means' box: unfloored, they keep their order in J^r's and J^u's ranks
            normalized = normalizer.affine(raw)
            estimate = normalizer(raw.mean(dim=1))  # J(theta_t): the 2k rollouts' mean, in [floor, 1]
        else:
            normalizer = ObjectiveNormalizer.from_population(raw)  # fixed for this whole step
            normalized = normalizer(raw)
            estimate = normalized.mean(dim=1)  # J(theta_t): the mean over the 2k antithetic rollouts
        if config.scalarization:
            scalar = (normalized * references[:, None]).sum(-1, keepdim=True)  # weighted sum, no constraint
            gradients = antithetic_gradients(
                eps, scalar[:, :k], scalar[:, k:], nu, config.rank_shaping, config.step_rule
            )
            direction = gradients[:, 0]
            stage = torch.full((branches,), ASCEND, dtype=torch.long)
            constraint = constraint_value(estimate, references)
        else:
            psi_values = constraint_value(normalized, references[:, None])  # Psi of every trajectory (Eq. 22)
            values = torch.cat([normalized, psi_values[..., None]], dim=-1)
            gradients = antithetic_gradients(
                eps, values[:, :k], values[:, k:], nu, config.rank_shaping, config.step_rule
            )
            step = two_stage_step(estimate, references, gradients, config.psi)
            direction, stage, constraint = step.direction, step.stage, step.constraint
        previous = state.parameters
        state.parameters = state.parameters + config.step_size * direction
        state.model_steps += totals.model_steps
        return {
            "previous": previous,
            "raw_estimate": raw.mean(dim=1),
            "estimate": estimate,
            "constraint": constraint,
            "stage": stage,
            "invalid": totals.invalid,
            "mean_length": float(totals.lengths.float().mean()),
            "box": [normalizer.nadir.tolist(), normalizer.ideal.tolist()],
            # rollouts at the floor in both objectives share one Psi value: ties in Psi's ranks
            "floored_share": float((normalized <= OBJECTIVE_FLOOR).all(dim=-1).float().mean()),
        }

    # -- the pool --------------------------------------------------------------------------------------------------
    def _store(
        self,
        state: P3State,
        outcome: dict[str, Any],
        branch: int,
        policy: int | None = None,
        phase: str | None = None,
    ) -> None:
        """Store the policy that ``branch`` updated from, with the estimates of that update's ES step."""
        phase = state.phase_of_branch[branch] if phase is None else phase
        state.pool_parameters.append(outcome["previous"][branch].detach().cpu().clone())
        state.pool_entries.append(
            {
                "policy": state.policy_of_branch[branch] if policy is None else policy,
                "phase": phase,
                "update": self._policy_update(state.update, phase),
                "reference": state.references[branch].tolist(),
                "objectives": outcome["raw_estimate"][branch].tolist(),
                "normalized_objectives": outcome["estimate"][branch].tolist(),
                "constraint": float(outcome["constraint"][branch]),
            }
        )

    def _store_guided_candidates(self, state: P3State, outcome: dict[str, Any]) -> None:
        """``guided_candidate_every = m > 0`` (departs from Alg. 1): store the guided-phase policies at updates
        0, m, 2m, ... as candidates; the behaviour-cloned start, shared by the n policies, is stored once
        (``policy`` -1, ``phase`` ``"start"``, with the estimates of branch 0's step, taken against v_1)."""
        every = self.config.guided_candidate_every
        if every == 0 or state.update % every != 0:
            return
        if state.update == 0 and self.config.behavior_cloning:
            self._store(state, outcome, 0, policy=-1, phase="start")
            return
        for branch in range(outcome["previous"].shape[0]):
            self._store(state, outcome, branch)

    def _keep_snapshots(self, state: P3State, progress: float) -> None:
        """Keep the population (every branch's current policy) for each snapshot fraction of the total updates
        that ``progress`` has reached (:mod:`p3bench.snapshots`); ``inf`` takes every fraction left."""
        for fraction in due_fractions(self.config.snapshot_fractions, len(state.snapshots), progress):
            state.snapshots.append(
                {
                    "fraction": fraction,
                    "update": state.update,
                    "updates": state.policy_updates,
                    "wall_seconds": state.wall_seconds,
                    "parameters": state.parameters.detach().cpu().clone(),
                    "policy_of_branch": list(state.policy_of_branch),
                    "phase_of_branch": list(state.phase_of_branch),
                }
            )

    # -- the run ---------------------------------------------------------------------------------------------------
    def _save(self, state: P3State) -> None:
        if self.checkpoint_path is None:
            return
        with atomic_path(self.checkpoint_path) as temporary:
            torch.save(state.__dict__, temporary)

    def _load(self) -> P3State | None:
        if self.checkpoint_path is None or not self.checkpoint_path.exists():
            return None
        return P3State(**torch.load(self.checkpoint_path, weights_only=True))

    def run(
        self, resume: bool = True, on_update: Callable[[dict[str, Any]], None] | None = None
    ) -> PoolResult:
        """Run (or continue) Algorithm 1 and return the pool."""
        config = self.config
        state = self._load() if resume else None
        if state is None:
            state = self._initial_state()
            self._save(state)
        generator = torch.Generator()
        generator.set_state(state.generator_state)
        total = config.iterations
        clock = RunClock(state.wall_seconds, state.cpu_seconds)
        with tqdm(total=total, initial=state.update, desc="P3 ES steps", unit="step") as bar:
            while state.update < total:
                phase = self._schedule(state.update)
                if state.update == 0 or phase != self._schedule(state.update - 1):
                    self._enter_phase(state, phase)
                outcome = self._update(state, generator)
                if phase == "guided":
                    self._store_guided_candidates(state, outcome)
                elif not config.final_pool_only or state.update == total - 1:
                    # Alg. 1 line 12: store pi_i before the update of line 13 (A.9's scalarization: once, last)
                    for branch in range(outcome["previous"].shape[0]):
                        self._store(state, outcome, branch)
                record = {
                    "update": state.update,
                    "phase": phase,
                    "stages": [STAGE_NAMES[s] for s in outcome["stage"].tolist()],
                    "objectives": outcome["raw_estimate"].tolist(),
                    "normalized_objectives": outcome["estimate"].tolist(),
                    "constraint": outcome["constraint"].tolist(),
                    "references": state.references.tolist(),
                    "invalid": outcome["invalid"],
                    "mean_length": outcome["mean_length"],
                    "box": outcome["box"],
                    "floored_share": outcome["floored_share"],
                }
                state.history.append(record)
                state.update += 1
                state.policy_updates += int(outcome["previous"].shape[0])  # one update per branch
                state.generator_state = generator.get_state()
                state.wall_seconds, state.cpu_seconds = clock.elapsed, clock.cpu_elapsed
                self._keep_snapshots(state, state.policy_updates / max(config.total_updates, 1))
                if phase == "guided" and state.update == config.guided_updates:
                    state.guided_parameters = state.parameters.clone()
                if state.update % config.checkpoint_every == 0 or state.update == total:
                    self._save(state)
                mean_objectives = outcome["raw_estimate"].mean(0)
                bar.set_postfix(
                    phase=phase,
                    J_r=f"{mean_objectives[0]:.1f}",
                    J_u=f"{mean_objectives[1]:.1f}",
                    len=f"{outcome['mean_length']:.0f}",
                )
                bar.update(1)
                if on_update is not None:
                    on_update(record)
        self._keep_snapshots(state, float("inf"))
        order = sorted(
            range(len(state.pool_entries)),
            key=lambda i: (
                state.pool_entries[i]["policy"],
                state.pool_entries[i]["phase"],
                state.pool_entries[i]["update"],
            ),
        )
        return PoolResult(
            parameters=torch.stack([state.pool_parameters[i] for i in order])
            if order
            else torch.zeros(0, self.shape.parameter_count),
            entries=[state.pool_entries[i] for i in order],
            shape=self.shape,
            observation_mean=self.policy.observation_mean.cpu(),
            observation_std=self.policy.observation_std.cpu(),
            history=state.history,
            model_steps=state.model_steps,
            wall_seconds=state.wall_seconds,
            cpu_seconds=state.cpu_seconds,
            behavior_cloning_loss=state.behavior_cloning_loss,
            start_parameters=state.start_parameters,
            snapshots=state.snapshots,
        )

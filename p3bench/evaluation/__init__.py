"""Scoring a policy pool: the real environment, policy selection, FQE and the pool's metrics (issue #6).

- :mod:`~p3bench.evaluation.real_env`: every policy x E episodes in the real MuJoCo env, one batched forward
  per round (:class:`~p3bench.pools.BatchedActor`, :class:`~p3bench.pools.PoolActor`).
- :mod:`~p3bench.evaluation.selection`: online and held-out selection with their real-step cost.
- :mod:`~p3bench.evaluation.fqe`: Fitted Q Evaluation (Algorithm 3), every critic in one batched network.
- :mod:`~p3bench.evaluation.metrics`: Spearman rho, Kendall tau, regret@1, the 2-D hypervolume.
- :mod:`~p3bench.evaluation.run`: :func:`~p3bench.evaluation.run.evaluate_run`, all of it on a run directory.

Nothing is imported here, so that the spawned MuJoCo workers (:mod:`~p3bench.evaluation.environment_worker`)
start without importing torch.
"""

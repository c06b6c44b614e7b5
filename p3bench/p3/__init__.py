"""Pareto Policy Pool (P3): Algorithms 1 and 2 of Xu et al. (ICLR 2022), one module per idea.

- :mod:`~p3bench.p3.reference_vectors`: Eq. (5) and the Pareto-extension vectors of Eq. (8).
- :mod:`~p3bench.p3.normalization`: the "0-1 normalized objective space" the paper leaves undefined.
- :mod:`~p3bench.p3.constraint`: Psi of Eq. (6).
- :mod:`~p3bench.p3.min_norm`: the min-norm problem of Eq. (7) (MGDA), Frank-Wolfe.
- :mod:`~p3bench.p3.evolution_strategy`: the antithetic ES estimator of Eqs. (21)-(22) with rank shaping.
- :mod:`~p3bench.p3.two_stage`: Algorithm 2 (correction stage, ascending stage).
"""

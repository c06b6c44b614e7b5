"""Learned-model environments as Gymnasium environments, in the ``p3bench/`` namespace.

``import p3bench`` (or ``import p3bench.envs``) registers ``p3bench/Model-v0`` (multi-objective, MO-Gymnasium's
convention: a ``reward_space`` and a vector reward, so Gymnasium's env checker is off for it, as
``mo_gymnasium.make`` does) and ``p3bench/ModelScalar-v0`` (the scalar ``w . r - lambda * u``)::

    env = gymnasium.make("p3bench/Model-v0", dataset="hopper-random")          # reward: [r_hat, exp(-u/kappa)]
    vec = gymnasium.make_vec("p3bench/Model-v0", num_envs=256, dataset="hopper-random",
                             vectorization_mode="vector_entry_point")           # one tensor batch
    sb3 = make_vec_env("p3bench/ModelScalar-v0", n_envs=8,                       # Stable-Baselines3
                       env_kwargs={"dataset": "hopper-random", "uncertainty_penalty": 1.0})

The first call for a dataset builds it (1M transitions for ``hopper-random``) and trains the model unless they
are cached; see :mod:`p3bench.envs.registration`.
"""

from __future__ import annotations

import gymnasium

ENVIRONMENT_ID = "p3bench/Model-v0"
SCALAR_ENVIRONMENT_ID = "p3bench/ModelScalar-v0"

if ENVIRONMENT_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENVIRONMENT_ID,
        entry_point="p3bench.envs.registration:make_model_env",
        vector_entry_point="p3bench.envs.registration:make_model_vector_env",
        disable_env_checker=True,  # its reward is a vector (MO-Gymnasium); the checker wants a float
    )
if SCALAR_ENVIRONMENT_ID not in gymnasium.registry:
    gymnasium.register(
        id=SCALAR_ENVIRONMENT_ID,
        entry_point="p3bench.envs.registration:make_scalar_model_env",
        vector_entry_point="p3bench.envs.registration:make_scalar_model_vector_env",
    )

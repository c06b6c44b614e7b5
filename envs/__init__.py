"""Learned-model environments as Gymnasium environments, in the ``p3bench/`` namespace.

``import p3bench`` (or ``import p3bench.envs``) registers ``p3bench/Model-v0``::

    env = gymnasium.make("p3bench/Model-v0", dataset="hopper-random")          # reward: [r_hat, exp(-u/kappa)]
    vec = gymnasium.make_vec("p3bench/Model-v0", num_envs=256, dataset="hopper-random",
                             vectorization_mode="vector_entry_point")           # one tensor batch
"""

from __future__ import annotations

import gymnasium

ENVIRONMENT_ID = "p3bench/Model-v0"

if ENVIRONMENT_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENVIRONMENT_ID,
        entry_point="p3bench.envs.registration:make_model_env",
        vector_entry_point="p3bench.envs.registration:make_model_vector_env",
        disable_env_checker=False,
    )

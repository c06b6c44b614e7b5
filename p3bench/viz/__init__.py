"""Rerun recordings of rollouts: a pool policy in the real MuJoCo environment as 3D geometry, beside its
dynamics model's uncertainty and predicted trajectory, and the pool in objective space (paper Figs. 1, 4).

:func:`p3bench.viz.recording.record_rollout` writes one ``.rrd`` file; ``p3bench viz`` and
``p3bench run --record`` call it.
"""

"""p3bench: a benchmark and evaluation suite for model-based offline RL around Pareto Policy Pool (P3)."""

__version__ = "0.1.0"

# registers the learned-model environments (p3bench/Model-v0) with Gymnasium; light: no torch import
from p3bench import envs  # noqa: E402, F401

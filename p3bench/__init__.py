"""p3bench: a benchmark and evaluation suite for model-based offline RL around Pareto Policy Pool (P3)."""

__version__ = "0.1.0"

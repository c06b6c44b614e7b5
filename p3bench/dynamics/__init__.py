"""The dynamics ensemble of paper Section 4.1 / Appendix A.5: model, training and termination functions."""

from p3bench.dynamics.config import PRESETS, EnsembleConfig, get_preset
from p3bench.dynamics.ensemble import PREDICTION_BOUND, ProbabilisticEnsemble, StepResult, live_rows
from p3bench.dynamics.termination import clip_function, termination_function
from p3bench.dynamics.training import TrainedModel, list_models, load_model, load_or_train, train_ensemble

__all__ = [
    "PREDICTION_BOUND",
    "PRESETS",
    "EnsembleConfig",
    "ProbabilisticEnsemble",
    "StepResult",
    "TrainedModel",
    "get_preset",
    "list_models",
    "live_rows",
    "load_model",
    "load_or_train",
    "clip_function",
    "termination_function",
    "train_ensemble",
]

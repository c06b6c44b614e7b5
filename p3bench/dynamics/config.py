"""Hyperparameters of the dynamics ensemble and its training (paper Appendix A.5, Table 3).

Table 3 fixes the architecture and optimizer; the rest (logvar bounds, bootstrap, early stopping) follows the
MBPO / MOPO lineage the paper builds on (Section 4.1 cites Janner et al. 2019 and Yu et al. 2020). Choices the
paper leaves open are stated on the fields below.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from p3bench.errors import P3BenchError
from p3bench.tasks import unknown_name_error

#: Per-layer weight decay of the MBPO / MOPO lineage (input layer to output layer), an alternative to Table 3's
#: single 1e-5.
LINEAGE_WEIGHT_DECAY: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)


#: dtypes a training step may compute its products in (:attr:`EnsembleConfig.training_precision`)
TRAINING_PRECISIONS = ("float32", "bfloat16")


@dataclass(frozen=True)
class EnsembleConfig:
    """A bootstrap ensemble of Gaussian MLPs predicting ``[delta observation, reward]``.

    :param members: number of trained models N (Table 3: 7).
    :param elites: number K of best models by holdout MSE used in rollouts (Table 3: 5).
    :param hidden_sizes: widths of the hidden layers (Table 3: MLP(200, 200) x 4).
    :param activation: the nonlinearity; only ``"swish"`` (SiLU, Table 3) is implemented.
    :param learning_rate: Adam step size (Table 3: 1e-4).
    :param weight_decay: L2 weight decay on the weight matrices (not biases, not the logvar bounds): one value
        for every layer (Table 3: 1e-5) or one per layer, input to output (:data:`LINEAGE_WEIGHT_DECAY`).
    :param batch_size: minibatch size per member (Table 3: 256).
    :param holdout_ratio: fraction of transitions held out for elite selection and early stopping
        (Table 3: 0.1).
    :param max_holdout: at most this many transitions are held out (MBPO's and MOPO's ``max_logging``: the
        holdout is ``min(holdout_ratio * n, 5000)`` in the code the paper's Table 3 comes from; OfflineRL-Kit
        uses 1000). ``None`` holds out the full ratio. It decides when early stopping fires: on 100k held-out
        1M-dataset transitions the mean MSE is smooth enough that a steady 0.2%/epoch gain keeps resetting the
        5-epoch patience for hundreds of epochs (``reports/model_convergence/``); on 5000 the rule stops
        once the gain is within the holdout's own epoch-to-epoch noise, as in the lineage.
    :param patience: stop after this many epochs in which no member improved its holdout MSE
        (not in the paper; MBPO / MOPO use 5).
    :param improvement_threshold: a relative holdout improvement larger than this counts (MBPO / MOPO: 1%).
    :param max_epochs: hard cap on epochs; ``None`` leaves only early stopping (the paper gives no cap).
    :param max_minutes: hard cap on wall-clock training minutes; ``None`` for none.
    :param logvar_bound_coefficient: weight of ``sum(max_logvar) - sum(min_logvar)`` in the loss (0.01).
    :param bootstrap: resample each member's training set with replacement (Section 4.1: "bootstrap ensemble").
    :param standardize_targets: fit the network to standardized targets; predictions are still returned in raw
        units (not in the paper; keeps the reward and the velocities on one scale for the NLL and the MSE).
    :param training_precision: the dtype of the training step's matrix products and hidden activations:
        ``float32`` (the reference), or ``bfloat16`` (mixed precision: parameters, gradients, Adam and the loss
        stay float32; on CPUs with AMX or AVX-512 BF16 the products run several times faster). Not in the
        paper; see the README ("Dynamics models") for what it changes, measured.
    """

    members: int = 7
    elites: int = 5
    hidden_sizes: tuple[int, ...] = (200, 200, 200, 200)
    activation: str = "swish"
    learning_rate: float = 1e-4
    weight_decay: float | tuple[float, ...] = 1e-5
    batch_size: int = 256
    holdout_ratio: float = 0.1
    max_holdout: int | None = 5000
    patience: int = 5
    improvement_threshold: float = 0.01
    max_epochs: int | None = None
    max_minutes: float | None = None
    logvar_bound_coefficient: float = 0.01
    bootstrap: bool = True
    standardize_targets: bool = True
    training_precision: str = "float32"

    def __post_init__(self) -> None:
        if not 1 <= self.elites <= self.members:
            raise P3BenchError(
                f"elites={self.elites} must lie between 1 and members={self.members}.",
                "use fewer elites or more members.",
            )
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise P3BenchError(
                f"hidden_sizes={self.hidden_sizes} must be positive widths.", "e.g. (200, 200)."
            )
        if self.activation != "swish":
            raise P3BenchError(f"Unknown activation '{self.activation}'.", "use 'swish'.")
        if isinstance(self.weight_decay, tuple) and len(self.weight_decay) != len(self.hidden_sizes) + 1:
            raise P3BenchError(
                f"weight_decay has {len(self.weight_decay)} entries for {len(self.hidden_sizes) + 1} layers.",
                "give one value, or one per layer (hidden layers plus the output layer).",
            )
        if not 0.0 < self.holdout_ratio < 1.0:
            raise P3BenchError(f"holdout_ratio={self.holdout_ratio} must lie in (0, 1).", "use e.g. 0.1.")
        if self.training_precision not in TRAINING_PRECISIONS:
            raise P3BenchError(
                f"training_precision={self.training_precision!r} is not one of {', '.join(TRAINING_PRECISIONS)}.",
                "use float32 (the reference) or bfloat16.",
            )
        if self.max_holdout is not None and self.max_holdout < 1:
            raise P3BenchError(
                f"max_holdout={self.max_holdout} must be a positive number of transitions.",
                "use e.g. 5000 (MBPO / MOPO), or None for the full holdout_ratio.",
            )

    def layer_weight_decay(self) -> tuple[float, ...]:
        """The weight decay of every layer, input to output."""
        if isinstance(self.weight_decay, tuple):
            return self.weight_decay
        return (float(self.weight_decay),) * (len(self.hidden_sizes) + 1)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, payload: dict[str, Any]) -> EnsembleConfig:
        """Inverse of :meth:`to_dict`."""
        values = dict(payload)
        values["hidden_sizes"] = tuple(values["hidden_sizes"])
        if isinstance(values.get("weight_decay"), list):
            values["weight_decay"] = tuple(values["weight_decay"])
        return cls(**values)


#: Named configurations: ``paper`` is Table 3; ``quick`` trains on ~20k transitions in about a minute on 2 cores
#: (for smoke runs, not for results); ``lineage`` is Table 3 with the MBPO / MOPO per-layer weight decay.
PRESETS: dict[str, EnsembleConfig] = {
    "paper": EnsembleConfig(),
    "quick": EnsembleConfig(hidden_sizes=(128, 128, 128), learning_rate=1e-3, max_epochs=40, max_minutes=1.0),
    "lineage": EnsembleConfig(weight_decay=LINEAGE_WEIGHT_DECAY),
}


def get_preset(name: str, **overrides: Any) -> EnsembleConfig:
    """Return the preset called ``name`` with ``overrides`` applied (``get_preset("paper", max_epochs=50)``)."""
    try:
        config = PRESETS[name]
    except KeyError:
        raise unknown_name_error("ensemble preset", name, sorted(PRESETS)) from None
    return replace(config, **overrides) if overrides else config

"""BICNet perception (Bayesian ICNet with MC dropout)."""

from perception.bicnet import (
    BICNet,
    MCDropout2d,
    PrefixState,
    cascade_loss,
    fold_batchnorm,
    mc_dropout,
)
from perception.default import DEFAULT_CHECKPOINT, export_checkpoint, load_default
from perception.mc import MCResult, mc_predict, mc_predict_plain, screen

__all__ = [
    "DEFAULT_CHECKPOINT",
    "export_checkpoint",
    "load_default",
    "BICNet",
    "MCDropout2d",
    "MCResult",
    "PrefixState",
    "cascade_loss",
    "fold_batchnorm",
    "mc_dropout",
    "mc_predict",
    "mc_predict_plain",
    "screen",
]

"""BICNet perception (Bayesian ICNet with MC dropout).

The public names load their modules on first use, so importing a submodule that needs no
torch (``perception.cli`` for the ``bennu-hd`` parser, ``perception.metrics``) stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "BICNet": "perception.bicnet",
    "MCDropout2d": "perception.bicnet",
    "PrefixState": "perception.bicnet",
    "cascade_loss": "perception.bicnet",
    "fold_batchnorm": "perception.bicnet",
    "mc_dropout": "perception.bicnet",
    "DEFAULT_CHECKPOINT": "perception.default",
    "export_checkpoint": "perception.default",
    "load_default": "perception.default",
    "MCResult": "perception.mc",
    "mc_predict": "perception.mc",
    "mc_predict_plain": "perception.mc",
    "mc_predict_tiled": "perception.mc",
    "screen": "perception.mc",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'perception' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

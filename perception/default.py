"""The BICNet checkpoint shipped with the package, and how a training run becomes one.

``load_default()`` reads ``perception/weights/bicnet_default.pt``: a checkpoint produced by
``bennu-hd train`` on the project's own synthetic sites and slimmed by :func:`export_checkpoint`
(no optimiser state; weights stored as float16 and returned as float32). The file's
``provenance`` entry records the command that trained it. No download is ever made.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from hd_gym.files import write_atomic
from perception.bicnet import BICNet
from perception.train import load_checkpoint

__all__ = ["DEFAULT_CHECKPOINT", "export_checkpoint", "load_default"]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "bicnet_default.pt"


def export_checkpoint(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    provenance: str,
    half: bool = True,
) -> Path:
    """Write a slim copy of the training checkpoint ``src`` to ``dst``; returns ``dst``.

    Drops the optimiser and scheduler state, stores floating-point tensors as float16 when
    ``half`` (about 13 MB instead of 27 MB; :func:`perception.train.load_checkpoint` restores
    float32) and records ``provenance`` (the command that made the run). ValueError when
    ``src`` is not a finished bennu-hd checkpoint (no entropy threshold yet).
    """
    model, meta = load_checkpoint(src)
    if meta.get("entropy_threshold") is None:
        raise ValueError(
            f"{src} has no entropy threshold: the training run did not finish; train to the "
            "last epoch (or resume it) before exporting"
        )
    state = {
        k: (v.half() if half and v.is_floating_point() else v).clone()
        for k, v in model.state_dict().items()
    }
    payload: dict[str, Any] = {**meta, "model": state, "provenance": provenance}
    payload.pop("history", None)
    buf = io.BytesIO()
    torch.save(payload, buf)
    out = Path(dst)
    write_atomic(out, buf.getvalue())
    return out


def load_default(device: str | torch.device = "cpu") -> tuple[BICNet, dict[str, Any]]:
    """The shipped BICNet (eval mode, float32, on ``device``) and its metadata.

    ``meta["entropy_threshold"]`` is the paper's uncertainty threshold for
    :func:`perception.screen`; ``meta["provenance"]`` the command that trained it.
    """
    if not DEFAULT_CHECKPOINT.is_file():
        raise FileNotFoundError(
            f"the shipped checkpoint {DEFAULT_CHECKPOINT} is missing: the installation is "
            "incomplete (reinstall bennu-hd, or pass a checkpoint path explicitly)"
        )
    return load_checkpoint(DEFAULT_CHECKPOINT, device=device)

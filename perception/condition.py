"""Per-frame scalars fed to BICNet as constant input planes (beyond the paper).

A monocular frame does not say its own scale: the boulder population is close to a power law,
so a field of clasts looks much the same at 5 and at 16 cm a pixel, while the hazard (a 35 cm
lander's footprint, a height above its plane) is fixed in metres. A lander knows its altitude
and hence the ground sample distance (GSD) of its frame. ``condition=("gsd",)`` gives the
network that number: the image is followed by one channel holding the encoded GSD in every
pixel, so BICNet's input has ``1 + len(condition)`` channels and nothing else changes.

Encoding: ``gsd``: the log GSD mapped linearly from [5 mm, 50 cm] to [0, 1] (clipped), so the
planes stay in the [0, 1] range that :func:`perception.mc_predict` checks for float inputs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["CONDITIONS", "GSD_RANGE_M", "check_condition", "condition_values", "conditioned",
           "encode_gsd", "model_input"]  # fmt: skip

CONDITIONS: tuple[str, ...] = ("gsd",)
GSD_RANGE_M: tuple[float, float] = (0.005, 0.5)


def check_condition(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` as a tuple, each a known condition and none twice (ValueError otherwise)."""
    out = tuple(str(n) for n in names)
    bad = [n for n in out if n not in CONDITIONS]
    if bad:
        raise ValueError(f"unknown condition(s) {', '.join(map(repr, bad))}; "
                         f"choose from {', '.join(CONDITIONS)}")  # fmt: skip
    if len(set(out)) != len(out):
        raise ValueError(f"a condition is named twice in {out!r}")
    return out


def encode_gsd(gsd_m: float) -> float:
    """The GSD (m/px) as the plane value in [0, 1]: log-linear over :data:`GSD_RANGE_M`."""
    g = float(gsd_m)
    if not (math.isfinite(g) and g > 0):
        raise ValueError(f"the GSD must be a positive number of metres per pixel, got {gsd_m!r}")
    lo, hi = (math.log(v) for v in GSD_RANGE_M)
    return min(1.0, max(0.0, (math.log(g) - lo) / (hi - lo)))


def condition_values(names: Sequence[str], frame: Mapping[str, Any]) -> np.ndarray:
    """The encoded plane values of one frame, from its metadata (``gsd_m`` for ``gsd``).

    ``frame``: a dataset manifest's frame entry, a frame's JSON or any mapping with the keys.
    """
    out = []
    for name in check_condition(names):
        if name == "gsd":
            if "gsd_m" not in frame:
                raise ValueError("conditioning on the GSD needs the frame's 'gsd_m' (metres per "
                                 "pixel); pass it with the image")  # fmt: skip
            out.append(encode_gsd(frame["gsd_m"]))
    return np.asarray(out, np.float32)


def conditioned(image: Any, values: Any) -> Any:
    """The image with one constant plane per value appended as channels.

    numpy: a uint8 (H, W) image (scaled by 1/255) or a float one in [0, 1] -> float32
    (H, W, 1 + k), the channel-last layout :func:`perception.mc_predict` reads. torch:
    (N, 1, H, W) images with (N, k) values -> (N, 1 + k, H, W).
    With no values the image is returned unchanged.
    """
    import torch

    if isinstance(image, torch.Tensor):
        v = torch.as_tensor(values, dtype=image.dtype, device=image.device)
        if v.numel() == 0:
            return image
        if image.dim() != 4 or v.dim() != 2 or v.shape[0] != image.shape[0]:
            raise ValueError(f"expected (N, C, H, W) images and (N, k) values, got "
                             f"{tuple(image.shape)} and {tuple(v.shape)}")  # fmt: skip
        n, _, h, w = image.shape
        return torch.cat([image, v[:, :, None, None].expand(n, v.shape[1], h, w)], dim=1)
    v = np.asarray(values, np.float32).reshape(-1)
    img = np.asarray(image)
    if v.size == 0:
        return img
    if img.ndim != 2:
        raise ValueError(f"expected a 2-D grey image, got shape {img.shape}")
    base = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    planes = np.broadcast_to(v, (*base.shape, v.size))
    return np.concatenate([base[..., None], planes], axis=-1)


def model_input(model: Any, image: np.ndarray, frame: Mapping[str, Any] | None = None) -> Any:
    """What ``model`` reads for a grey ``image``: the image itself, or for a conditioned model
    (``model.condition``) the image with its planes, from the frame's metadata ``frame``.

    ValueError when the model is conditioned and ``frame`` is missing or lacks a value.
    """
    names = tuple(getattr(model, "condition", ()) or ())
    if not names:
        return image
    if frame is None:
        raise ValueError(f"this BICNet is conditioned on {', '.join(names)}: pass the frame's "
                         f"metadata (e.g. {{'gsd_m': 0.08}}) with the image")  # fmt: skip
    return conditioned(image, condition_values(names, frame))

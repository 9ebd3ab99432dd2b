"""The rendered geometry as an auxiliary training target (``TrainConfig.aux_depth``).

A lander's camera sees shading; the hazard label is a function of the terrain's geometry
(ALHAT on the DEM). With the frame's true geometry as a second input channel the hires BICNet
validates far above the image-only one (docs/training.md, "What the image lacks"), so the
image-only model is short of geometry. Every render stores its depth, so training may ask the
network to predict that geometry from the image beside the labels (an auxiliary head used in
training only); inference needs the image alone, as before.

Two targets (:data:`TARGETS`), both in units of ground pixels (the same at every GSD) and
squashed by tanh into (-1, 1), NaN (no surface) kept NaN and left out of the loss
(:func:`depth_loss`):

- ``"plane"`` (:func:`depth_target`): the rendered depth minus its least-squares plane in image
  coordinates (the camera's tilt), over ``SCALE_PX`` ground pixels: crater walls and boulders;
  what the diagnostic run fed as an input channel.
- ``"relief"`` (:func:`relief_target`): the depth minus its Gaussian mean over
  ``RELIEF_SIGMA_PX`` pixels, over ``RELIEF_SCALE_PX`` ground pixels: the local relief of
  clasts and rims, which is what most unsafe cells are (boulders), without the crater-scale
  shape that shading hardly shows.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

SCALE_PX = 16.0
"""One unit of the plane target before tanh: the depth of this many ground pixels."""
RELIEF_SIGMA_PX = 8.0
"""The Gaussian that the relief target subtracts, in pixels."""
RELIEF_SCALE_PX = 4.0
"""One unit of the relief target before tanh: the depth of this many ground pixels."""
TARGETS = ("plane", "relief")


def depth_target(depth: np.ndarray, gsd_m: float, scale_px: float = SCALE_PX) -> np.ndarray:
    """(H, W) float32 in (-1, 1): ``tanh((depth - plane) / (scale_px * gsd_m))``, where
    ``plane`` is the least-squares plane of ``depth`` in (row, column) over its finite pixels;
    NaN where ``depth`` is NaN (everywhere, if fewer than 3 pixels are finite)."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D (H, W) map, got shape {depth.shape}")
    if not (np.isfinite(gsd_m) and gsd_m > 0 and np.isfinite(scale_px) and scale_px > 0):
        raise ValueError(f"gsd_m and scale_px must be positive, got {gsd_m} and {scale_px}")
    h, w = depth.shape
    ok = np.isfinite(depth)
    out = np.full((h, w), np.nan, np.float32)
    if ok.sum() < 3:
        return out
    v, u = np.nonzero(ok)
    a = np.stack([np.ones(v.size), u, v], 1).astype(np.float64)
    d = depth[ok].astype(np.float64)
    coef, *_ = np.linalg.lstsq(a, d, rcond=None)
    out[ok] = np.tanh((d - a @ coef) / (scale_px * gsd_m))
    return out


def relief_target(
    depth: np.ndarray,
    gsd_m: float,
    sigma_px: float = RELIEF_SIGMA_PX,
    scale_px: float = RELIEF_SCALE_PX,
) -> np.ndarray:
    """(H, W) float32 in (-1, 1): ``tanh((depth - mean) / (scale_px * gsd_m))``, where ``mean``
    is the Gaussian (``sigma_px``) mean of the finite depth around each pixel (normalised
    convolution, so holes do not pull it); NaN where ``depth`` is NaN."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D (H, W) map, got shape {depth.shape}")
    for name, v in (("gsd_m", gsd_m), ("sigma_px", sigma_px), ("scale_px", scale_px)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive, got {v}")
    ok = np.isfinite(depth)
    out = np.full(depth.shape, np.nan, np.float32)
    if not ok.any():
        return out
    ref = float(np.median(depth[ok]))  # subtracted first: float32 keeps the relief
    d = np.where(ok, depth - ref, 0.0).astype(np.float32)
    w = ok.astype(np.float32)
    blur = lambda a: cv2.GaussianBlur(a, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)  # noqa: E731
    mean = blur(d) / np.maximum(blur(w), 1e-6)
    out[ok] = np.tanh((d - mean)[ok] / (scale_px * gsd_m))
    return out


def frame_target(kind: str, depth: np.ndarray, gsd_m: float) -> np.ndarray:
    """The target ``kind`` (one of :data:`TARGETS`) of a frame's depth map."""
    if kind == "plane":
        return depth_target(depth, gsd_m)
    if kind == "relief":
        return relief_target(depth, gsd_m)
    raise ValueError(f"unknown geometry target {kind!r}; choose one of {', '.join(TARGETS)}")


def depth_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Mean smooth-L1 (beta 0.1) of ``pred`` (N, 1, h, w) logits-grid predictions, upsampled
    bilinearly to ``target``'s (N, H, W) or (N, 1, H, W) size, over the finite target pixels
    (0 when there are none)."""
    if target.dim() == 3:
        target = target[:, None]
    if pred.dim() != 4 or pred.shape[1] != 1 or target.shape[1] != 1:
        raise ValueError(f"expected (N, 1, h, w) predictions and (N, [1,] H, W) targets, got "
                         f"{tuple(pred.shape)} and {tuple(target.shape)}")  # fmt: skip
    if pred.shape[-2:] != target.shape[-2:]:
        pred = F.interpolate(pred, size=target.shape[-2:], mode="bilinear", align_corners=False)
    ok = torch.isfinite(target)
    if not bool(ok.any()):
        return pred.sum() * 0.0
    return F.smooth_l1_loss(pred[ok], target[ok], beta=0.1)

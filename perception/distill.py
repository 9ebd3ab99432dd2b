"""Distillation: a BICNet trained to match another network's predictions as well as the labels.

The paper's topology reads its logits off the 1/8 grid. The nearest 1/8-grid field to the hires
head's predictions (least squares in the logit difference; ``scripts/project_bound.py``) scores
higher on validation than the paper's topology trained on the labels, so part of what the hires
head knows fits on that grid. :func:`distill_loss` asks a student for it: the cross entropy of
the student's full-resolution P(safe) against the teacher's (Hinton et al. 2015's soft targets
at temperature 1), over the labelled pixels. Its minimiser over the student's own output space
is the teacher's prediction where the student can express it and the nearest (in KL) where it
cannot.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from perception.bicnet import BICNet, _resize

__all__ = ["distill_loss", "teacher_probabilities"]


def teacher_probabilities(teacher: BICNet, images: Tensor) -> Tensor:
    """The teacher's class probabilities (N, C, H, W) at input resolution, one deterministic
    pass (eval mode: no dropout, batch-norm statistics frozen; no gradient)."""
    was_training = teacher.training
    teacher.eval()
    try:
        with torch.no_grad():
            return torch.softmax(teacher(images).float(), dim=1)
    finally:
        teacher.train(was_training)


def distill_loss(out: Tensor, target: Tensor, labels: Tensor, ignore_index: int = 255) -> Tensor:
    """Mean cross entropy of the student's probabilities against ``target`` over the labelled
    pixels of ``labels`` (N, H, W); ``out`` (N, C, h, w) is upsampled to the labels' size as
    inference does. Equals the hard-label cross entropy when ``target`` is one-hot of the labels.
    """
    if target.shape[0] != out.shape[0] or target.shape[1] != out.shape[1]:
        raise ValueError(
            f"target {tuple(target.shape)} does not match the student's logits "
            f"{tuple(out.shape)} in batch and classes"
        )
    if target.shape[-2:] != labels.shape[-2:]:
        raise ValueError(
            f"target {tuple(target.shape[-2:])} and labels {tuple(labels.shape[-2:])} differ "
            "in size: give the teacher's probabilities at the labels' resolution"
        )
    logp = F.log_softmax(_resize(out.contiguous(), labels.shape[-2:]).float(), dim=1)
    valid = (labels != ignore_index).to(logp.dtype)
    ce = -(target.to(logp.dtype) * logp).sum(1)
    return (ce * valid).sum() / valid.sum().clamp(min=1)

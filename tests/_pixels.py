"""The slow references' pixel loop: every labelled pixel of a label batch, one at a time."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from perception.metrics import IGNORE_LABEL


def labelled_pixels(
    labels: torch.Tensor, ignore: int = IGNORE_LABEL
) -> Iterator[tuple[int, int, int, int]]:
    """``(image, row, column, code)`` of every pixel of ``labels`` (N, H, W) not ``ignore``."""
    for i, y, x in np.ndindex(*labels.shape):
        c = int(labels[i, y, x])
        if c != ignore:
            yield i, y, x, c

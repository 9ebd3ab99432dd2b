"""The slow references' pixel loop: every labelled pixel of a label batch, one at a time."""

from __future__ import annotations

from collections.abc import Iterator

import torch


def labelled_pixels(labels: torch.Tensor, ignore: int = 255) -> Iterator[tuple[int, int, int, int]]:
    """``(image, row, column, code)`` of every pixel of ``labels`` (N, H, W) not ``ignore``."""
    n, hh, ww = labels.shape
    for i in range(n):
        for y in range(hh):
            for x in range(ww):
                c = int(labels[i, y, x])
                if c != ignore:
                    yield i, y, x, c

"""Small BICNets and images for the tests of MC-dropout inference (views, grid phases)."""

from __future__ import annotations

import numpy as np
import torch

from perception.bicnet import BICNet


def net(dropout: float, seed: int = 0, head: str = "hires", **kw: object) -> BICNet:
    """A seeded BICNet in eval mode with random batch-norm statistics, so that it is far from
    symmetric under flips, turns and shifts."""
    torch.manual_seed(seed)
    model = BICNet(head=head, dropout=dropout, **kw).eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
    return model


def image(h: int = 64, w: int = 64, seed: int = 0) -> np.ndarray:
    """A seeded uint8 noise image."""
    return (np.random.default_rng(seed).random((h, w)) * 255).astype(np.uint8)


def eval_prob(model: BICNet, img: np.ndarray) -> np.ndarray:
    """P(safe) of one deterministic eval-mode forward pass (no dropout: p = 0)."""
    x = torch.from_numpy(np.ascontiguousarray(img)).float().div(255.0)[None, None]
    with torch.no_grad():
        out = model(x)
    return torch.softmax(out, 1)[0, 1].numpy()

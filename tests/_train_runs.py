"""Helpers for the training tests: a run straight through against the same run resumed."""

from __future__ import annotations

from pathlib import Path

import torch

from perception.train import TrainConfig, train


def straight_and_resumed(cfg: TrainConfig, tmp: Path) -> tuple[dict, dict]:
    """The last checkpoints of a run straight through and of the same run stopped after one
    epoch and resumed, after checking that their weights are equal bit for bit."""
    train(cfg, tmp / "straight", progress=False)
    train(cfg, tmp / "resumed", progress=False, stop_after=1)
    train(cfg, tmp / "resumed", resume=True, progress=False)
    a = torch.load(tmp / "straight" / "last.pt", weights_only=True)
    b = torch.load(tmp / "resumed" / "last.pt", weights_only=True)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    return a, b

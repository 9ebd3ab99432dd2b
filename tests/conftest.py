"""Fixtures shared by the test modules."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op thread: two xdist workers with a thread pool each oversubscribe the CPU."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_train_val(tmp_path_factory) -> dict[str, Path]:
    """Two tiny raycast datasets read by training tests: 4 Nightingale frames (seed 1) to train
    on and 2 Osprey frames (seed 2) to validate on, 64 px over 12.8 m."""
    from hd_gym.dataset import generate_dataset

    small = dict(size=64, extent_m=12.8, progress=False, renderer="raycast")
    root = tmp_path_factory.mktemp("tiny_train_val")
    return {
        "train": generate_dataset(
            root / "nightingale", site="nightingale", frames=4, seed=1, **small
        ),
        "val": generate_dataset(root / "osprey", site="osprey", frames=2, seed=2, **small),
    }

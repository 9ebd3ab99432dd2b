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


@pytest.fixture(scope="session")
def finished_hires_run(tiny_train_val, tmp_path_factory) -> Path:
    """A one-epoch hires run on ``tiny_train_val`` (T = 4, 3 threshold images, seed 3), for the
    tests of checkpoints rewritten with another inference."""
    from perception.train import TrainConfig, train

    cfg = TrainConfig(train_dirs=(str(tiny_train_val["train"]),),
                      val_dirs=(str(tiny_train_val["val"]),), epochs=1, batch_size=2,
                      crop_size=32, mc_samples=4, threshold_images=3, seed=3, head="hires",
                      dropout=0.2)  # fmt: skip
    run = tmp_path_factory.mktemp("hires_run")
    train(cfg, run, progress=False)
    return run

"""The shipped BICNet has skill on frames it never saw; a randomly initialised one does not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from hd_gym.dataset import Dataset, generate_dataset
from perception.bicnet import BICNet
from perception.default import load_default
from perception.metrics import auroc
from perception.train import load_checkpoint

# Fresh terrain seeds (no training or validation dataset uses seed 41), 256 px as in training.
SITES = ("sandpiper", "nightingale")
# The shipped default (the higher-resolution head's NKO run): 0.839 on these 6 frames; four
# random initialisations of that topology 0.49-0.53. The bar sits above the paper topology's
# 0.777, so the test also fails if the default file held the official model.
SKILL_AUROC = 0.80
# The paper's topology (perception/weights/bicnet_official.pt, the default until the hires head
# won on validation): 0.777; the one before it (1,350 iterations) 0.711; eight random
# initialisations 0.46-0.50 (docs/training.md).
OFFICIAL = Path(__file__).resolve().parents[1] / "perception" / "weights" / "bicnet_official.pt"
OFFICIAL_SKILL_AUROC = 0.74


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> list[tuple[np.ndarray, np.ndarray]]:
    root = tmp_path_factory.mktemp("skill")
    out = []
    for site in SITES:
        d = generate_dataset(root / site, site=site, frames=3, seed=41, size=256, progress=False)
        ds = Dataset(d)
        out += [ds.image_and_label(k) for k in range(len(ds))]
    return out


def _auroc(model: BICNet, frames: list[tuple[np.ndarray, np.ndarray]]) -> float:
    model.eval()
    scores, labels = [], []
    with torch.no_grad():
        for img, lab in frames:
            x = torch.from_numpy(img.astype(np.float32) / 255.0)[None, None]
            p = torch.softmax(model(x), 1)[0, 1].numpy()
            scores.append(p.ravel())
            labels.append(lab.ravel())
    return auroc(np.concatenate(scores), np.concatenate(labels))


def test_shipped_checkpoint_ranks_safe_pixels_above_unsafe(frames) -> None:
    model, meta = load_default()
    assert model.head == "hires"
    got = _auroc(model, frames)
    assert got >= SKILL_AUROC, (got, meta.get("provenance"))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_random_bicnet_fails_the_same_bar(frames, seed: int) -> None:
    torch.manual_seed(seed)
    got = _auroc(BICNet(dropout=0.1, head="hires"), frames)
    assert got < SKILL_AUROC, got


def test_official_topology_checkpoint_has_skill(frames) -> None:
    model, meta = load_checkpoint(OFFICIAL)
    assert model.head == "official"
    got = _auroc(model, frames)
    assert got >= OFFICIAL_SKILL_AUROC, (got, meta.get("provenance"))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_random_official_bicnet_fails_its_bar(frames, seed: int) -> None:
    torch.manual_seed(seed)
    got = _auroc(BICNet(dropout=0.1), frames)
    assert got < OFFICIAL_SKILL_AUROC, got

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


def _render(root: Path, look: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """(image, label) of 3 fresh frames a site of SITES in ``look``."""
    return [(img, lab["slope_roughness"]) for img, lab in _render_modes(root, look)]


def _render_modes(root: Path, look: str) -> list[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """(image, label of each hazard mode) of 3 fresh frames a site of SITES in ``look``."""
    out = []
    for site in SITES:
        d = generate_dataset(root / site, site=site, frames=3, seed=41, size=256, look=look,
                             progress=False)  # fmt: skip
        ds = Dataset(d)
        for k in range(len(ds)):
            labels = {m: ds.image_and_label(k, m)[1] for m in ("slope_roughness", "roughness_only")}
            out.append((ds.image_and_label(k)[0], labels))
    return out


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> list[tuple[np.ndarray, np.ndarray]]:
    return _render(tmp_path_factory.mktemp("skill"), "legacy")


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


# The candidate trained on `ocams`-look renders (scripts/look_perception.sh,
# docs/training.md "The renders' look"): 0.864 on these 6 frames rendered in its own look, 0.52
# on their legacy renders (0.41 on the legacy validation frames), so it is held to the
# default's bar on frames of its look. It is not meant for legacy frames, and says so: it records
# its look, and predicts with the 8 dihedral views chosen on validation.
# The same regime on four times the frames for twice the schedule (scripts/data_perception.sh,
# bicnet_ocams_x4_len2.pt, 0.890 on these frames) is held to the same bar; it predicts with 4
# views at 2 phases of its logit grid, chosen so on validation.
WEIGHTS = Path(__file__).resolve().parents[1] / "perception" / "weights"
OCAMS = WEIGHTS / "bicnet_ocams_lr3e-3.pt"
OCAMS_CANDIDATES = [OCAMS, WEIGHTS / "bicnet_ocams_x4_len2.pt"]
INFERENCE = {OCAMS.name: (8, 1), "bicnet_ocams_x4_len2.pt": (4, 2)}  # (views, shifts)


@pytest.fixture(scope="module")
def ocams_modes(tmp_path_factory) -> list[tuple[np.ndarray, dict[str, np.ndarray]]]:
    return _render_modes(tmp_path_factory.mktemp("skill_ocams"), "ocams")


@pytest.fixture(scope="module")
def ocams_frames(ocams_modes) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(img, lab["slope_roughness"]) for img, lab in ocams_modes]


@pytest.mark.parametrize("path", OCAMS_CANDIDATES, ids=lambda p: p.stem)
def test_ocams_candidate_has_skill_on_its_look(ocams_frames, frames, path: Path) -> None:
    model, meta = load_checkpoint(path)
    assert model.head == "hires" and meta["looks"] == ["ocams"]
    assert (model.views, model.shifts) == INFERENCE[path.name]
    got = _auroc(model, ocams_frames)
    assert got >= SKILL_AUROC, (got, meta.get("provenance"))
    # the same poses and labels: the look changes the image only
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(ocams_frames, frames, strict=True))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_random_bicnet_fails_the_bar_on_ocams_frames(ocams_frames, seed: int) -> None:
    torch.manual_seed(seed)
    got = _auroc(BICNet(dropout=0.1, head="hires"), ocams_frames)
    assert got < SKILL_AUROC, got


# Experiment 1's roughness-only model of the same regime (MODE=roughness_only of
# scripts/data_perception.sh, bicnet_ocams_x4_len2_rough.pt): on the roughness-only labels of
# these frames 0.898 (four random initialisations 0.47-0.62); held to the default's bar there,
# and a random initialisation fails it on the same labels.
ROUGH = WEIGHTS / "bicnet_ocams_x4_len2_rough.pt"


def test_roughness_only_model_has_skill_on_its_labels(ocams_modes) -> None:
    model, meta = load_checkpoint(ROUGH)
    assert model.head == "hires" and meta["looks"] == ["ocams"]
    assert (model.views, model.shifts) == (4, 2)
    assert (meta["config"] or {}).get("label_mode") == "roughness_only"
    got = _auroc(model, [(img, lab["roughness_only"]) for img, lab in ocams_modes])
    assert got >= SKILL_AUROC, (got, meta.get("provenance"))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_random_bicnet_fails_the_bar_on_roughness_only_labels(ocams_modes, seed: int) -> None:
    torch.manual_seed(seed)
    got = _auroc(BICNet(dropout=0.1, head="hires"),
                 [(img, lab["roughness_only"]) for img, lab in ocams_modes])  # fmt: skip
    assert got < SKILL_AUROC, got

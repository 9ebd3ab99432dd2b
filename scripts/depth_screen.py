"""How much of BICNet's shortfall is information the image lacks? (docs/training.md)

A diagnostic, not a feature: the hires head trained as the regime screen trains it
(``scripts/regime_screen.sh``: the NKO frames, validation on their held-out seeds, never
Sandpiper), once on the image alone and once with the frame's true geometry as a second input
channel: the rendered depth with its best plane in image coordinates removed, in units of
16 ground pixels, squashed by tanh into [0, 1]. The label is a function of that geometry (ALHAT
on the DEM), so the second run is told what a monocular camera has to infer.

- If the depth-fed run fits and validates far better, the image-only model is limited by what
  the image encodes, not by the network's capacity or the regime.
- If it does no better, the network or the regime cannot use even perfect geometry: capacity.

The same seed draws the same shuffles, flips, rotations and jitter for both runs: the depth
plane rides through the geometric transforms beside the label and skips the photometric
jitter. Usage (each run alone on the CPU; resumable like ``bennu-hd train``)::

    python scripts/depth_screen.py --input image --out runs/screen_depth/image
    python scripts/depth_screen.py --input image+depth --out runs/screen_depth/depth
"""

from __future__ import annotations

import argparse
import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

import perception.train as T
from hd_gym.dataset import Dataset
from perception.bicnet import BICNet
from perception.depth_target import depth_target
from perception.metrics import auroc_from_histograms


def depth_plane(depth: np.ndarray, gsd_m: float) -> np.ndarray:
    """(H, W) float32 in [0, 1]: the geometry target of :mod:`perception.depth_target` mapped
    to [0, 1], 0.5 where there is no surface."""
    return (0.5 + 0.5 * np.nan_to_num(depth_target(depth, gsd_m), nan=0.0)).astype(np.float32)


class _WithDepth(torch.utils.data.Dataset):
    """(image and depth plane as 2 x H x W, label) of every frame of a dataset."""

    def __init__(self, ds: Dataset, mode: str | None) -> None:
        self.ds, self.mode = ds, mode
        self._planes: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        img, lab = self.ds.image_and_label(index, self.mode)
        plane = self._planes.get(index)
        if plane is None:
            plane = self._planes[index] = depth_plane(*self.ds.depth_and_gsd(index))
        x = np.stack([img.astype(np.float32) / 255.0, plane])
        return torch.from_numpy(x), torch.from_numpy(lab.astype(np.int64))


def _augment_with_depth(images: torch.Tensor, labels: torch.Tensor, targets: Any, gen: Any,
                        **kw: Any) -> Any:  # fmt: skip
    """The regime's augmentation of channel 0; channel 1 rides with the label."""
    img, lab, plane = _AUGMENT(images[:, :1], labels, images[:, 1:], gen, **kw)
    return torch.cat([img, plane], 1), lab, None


_AUGMENT = T.augment_with_targets


def _patch_for_depth() -> None:
    T._torch_data = lambda ds, cfg, **kw: _WithDepth(ds, cfg.label_mode)  # type: ignore[assignment]
    T.augment_with_targets = _augment_with_depth  # type: ignore[assignment]
    T.BICNet = functools.partial(_bicnet2, BICNet)  # type: ignore[assignment]
    T._finish = lambda *a, **k: None  # no entropy threshold or temperature: not shipped


def _bicnet2(cls: type, **kw: Any) -> BICNet:
    return cls(**{**kw, "in_channels": 2})


@torch.no_grad()
def histograms(model: BICNet, ds: Dataset, with_depth: bool,
               frames: Sequence[int] | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """(2, bins) histograms of eval-mode P(safe) of the safe and the unsafe labelled pixels of
    ``ds`` (or of its ``frames`` only): overall (``"all"``) and by each frame's sun incidence
    and GSD."""
    model.eval()
    bins = 1024
    edges = {"incidence_deg": (20, 35, 50, 70), "gsd_m": (0.05, 0.075, 0.11, 0.16)}
    hists: dict[str, np.ndarray] = {}
    data = _WithDepth(ds, None) if with_depth else ds.as_torch()
    for k in range(len(ds)) if frames is None else (int(f) for f in frames):
        x, lab = data[k]
        p = torch.softmax(model(x[None]).float(), 1)[0, 1].numpy()
        lab = lab.numpy()
        idx = np.minimum((p * bins).astype(np.int64), bins - 1)
        h = np.stack([np.bincount(idx[lab == c], minlength=bins) for c in (1, 0)])
        keys = ["all"]
        for name, e in edges.items():
            v = ds.listed(k)["sun_incidence_deg" if name == "incidence_deg" else name]
            j = int(np.clip(np.searchsorted(e, v) - 1, 0, len(e) - 2))
            keys.append(f"{name} {e[j]}-{e[j + 1]}")
        for key in keys:
            hists[key] = hists.get(key, 0) + h
    return hists


def aurocs(hists: dict[str, np.ndarray]) -> dict[str, tuple[float, int]]:
    """Pooled AUROC and pixel count of each histogram pair."""
    return {
        key: (auroc_from_histograms(h[0], h[1]), int(h.sum())) for key, h in sorted(hists.items())
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--input", choices=("image", "image+depth"), required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--data", type=Path, default=Path("runs/data"))
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--evaluate",
        type=Path,
        nargs="*",
        default=(),
        help="after training, score best.pt on these datasets (pooled AUROC, bins)",
    )
    a = p.parse_args()
    sites = ("nightingale", "kingfisher", "osprey")
    cfg = T.TrainConfig(
        train_dirs=tuple(str(a.data / s) for s in sites),
        val_dirs=tuple(str(a.data / f"{s}_val") for s in sites),
        epochs=a.epochs, lr=a.lr, dropout=0.1, seed=a.seed, loss_resolution="full",
        channels_last=True, head="hires", select="auroc", device="cpu",
    )  # fmt: skip
    if a.input == "image+depth":
        _patch_for_depth()
    log = a.out / "log.csv"
    done = log.is_file() and len(log.read_text().splitlines()) > a.epochs
    if not done:
        T.train(cfg, a.out, resume=(a.out / "last.pt").is_file())
    print(log.read_text())
    if a.evaluate:
        model, _ = T.load_checkpoint(a.out / "best.pt")
        pooled: dict[str, np.ndarray] = {}
        for root in a.evaluate:
            hists = histograms(model, Dataset(root), a.input == "image+depth")
            for key, (auc, n) in aurocs(hists).items():
                print(f"{root.name}\t{key}\tAUROC {auc:.4f}\t{n} px")
            for key, h in hists.items():
                pooled[key] = pooled.get(key, 0) + h
        for key, (auc, n) in aurocs(pooled).items():
            print(f"pooled\t{key}\tAUROC {auc:.4f}\t{n} px")


if __name__ == "__main__":
    main()

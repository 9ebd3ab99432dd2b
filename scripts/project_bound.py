"""What the paper's topology could read out of a model's predictions: the 1/8-grid projection.

The paper's BICNet reads its logits off a grid 8 times coarser than the image and upsamples
them bilinearly (x2, then to the image), so its predictions span a fixed linear space of
fields. For each frame this script takes a checkpoint's logit difference (safe minus unsafe,
one deterministic pass, eval mode, as training's validation scores) and finds the nearest field
of that space in least squares (:func:`project_to_grid`), then scores both by the AUROC of
their P(safe) for the safe label, over all labelled pixels. A model of the paper's topology
projects to itself; the hires head's projection says how much of what it predicts fits on the
paper's grid. A diagnostic: nothing is chosen on it::

    python scripts/project_bound.py --data runs/data_ocams/{nightingale,kingfisher,osprey}_val \\
        --checkpoints runs/hires/nko_ocams_lr3e-3_x4_len2/best.pt \\
            runs/hires/nko_ocams_lr3e-3_x4_official/best.pt --out docs/results/project_bound.json

About 20 s per checkpoint and 96 frames at 256 px on 2 cores.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hd_gym.dataset import Dataset
from hd_gym.files import write_atomic
from perception.bicnet import _resize
from perception.metrics import ScoreHistogram
from perception.train import load_checkpoint


def upsample_grid(z: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A 1/8-grid field (N, C, h/8, w/8) as the paper's head turns it into an image-size map:
    bilinear to the 1/4 grid, then to ``size``."""
    h, w = size
    return _resize(_resize(z, (h // 4, w // 4)), (h, w))


def project_to_grid(d: torch.Tensor, iterations: int = 60) -> torch.Tensor:
    """The least-squares nearest :func:`upsample_grid` field to ``d`` (N, C, H, W), at ``d``'s
    size (L-BFGS from the 8x8 block means; the problem is a convex quadratic)."""
    h, w = d.shape[-2:]
    if h % 8 or w % 8:
        raise ValueError(f"the frame's sides must be multiples of 8, got {(h, w)}")
    z = torch.nn.functional.avg_pool2d(d, 8).clone().requires_grad_(True)
    opt = torch.optim.LBFGS([z], max_iter=iterations, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = (upsample_grid(z, (h, w)) - d).pow(2).mean()
        loss.backward()
        return loss

    opt.step(closure)
    return upsample_grid(z.detach(), (h, w))


def project_bound(data: list[str], checkpoints: list[str]) -> dict[str, dict[str, float]]:
    """{checkpoint: {"auroc": own, "projected_auroc": of its 1/8 projection}} over ``data``."""
    models = [load_checkpoint(c)[0].eval() for c in checkpoints]
    hists = {c: (ScoreHistogram(), ScoreHistogram()) for c in checkpoints}
    sets = [Dataset(d) for d in data]
    frames = [(ds, k) for ds in sets for k in range(len(ds))]
    for ds, k in tqdm(frames, desc="frames", unit="frame"):
        img, lab = ds.image_and_label(k, ds.mode)
        x = torch.from_numpy(img.astype(np.float32) / 255.0)[None, None]
        for c, m in zip(checkpoints, models, strict=True):
            with torch.no_grad():
                logits = m(x)
            diff = logits[:, 1:2] - logits[:, 0:1]
            own, proj = hists[c]
            own.add(torch.sigmoid(diff)[0, 0].numpy(), lab)
            proj.add(torch.sigmoid(project_to_grid(diff))[0, 0].numpy(), lab)
    return {c: {"auroc": own.auroc(), "projected_auroc": proj.auroc()}
            for c, (own, proj) in hists.items()}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, metavar="DIR", help="labelled datasets")
    ap.add_argument("--checkpoints", nargs="+", required=True, metavar="CKPT")
    ap.add_argument("--out", default=None, help="JSON of the figures (also printed)")
    args = ap.parse_args()
    res = project_bound(args.data, args.checkpoints)
    for c, r in res.items():
        print(f"{c}: AUROC {r['auroc']:.4f}, projected to the 1/8 grid {r['projected_auroc']:.4f}")
    if args.out:
        doc = {"data": args.data, "results": res}
        write_atomic(Path(args.out), (json.dumps(doc, indent=2) + "\n").encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

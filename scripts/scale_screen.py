"""Does a checkpoint rank pixels better when its input is resampled to another scale?

Multi-scale inference, a common trick of segmentation networks: each frame of the ``--val``
datasets is resized by each factor of ``--scales`` (bilinear; antialiased when shrinking; the
side rounded to a multiple of 32), run through MC dropout, and its P(safe) map brought back to
the frame's own pixels (area mean when the input was enlarged, bilinear when shrunk). Every
scale is scored on the same labelled pixels (seeded, rng 0) with the same MC masks (frame ``k``
seeded with ``k``). Reported: the AUROC of P(safe) for the safe label, pooled, for each scale
and for the mean of each scale's P with the native one's, each with its gain over the native
scale and a 95 % bootstrap interval over scenes (paired)::

    python scripts/scale_screen.py --checkpoint perception/weights/bicnet_ocams_x4_len2.pt \\
        --val runs/data_ocams/{nightingale,kingfisher,osprey}_val --scales 0.75 1.25 1.5 2 \\
        --out docs/results/scale_val.md

A diagnostic on validation renders: nothing is chosen with it, and the test site is not read.
Scale ``s`` costs about ``s**2`` times the native pass. About 3 min for 96 frames on 2 cores
at one view and the default scales.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from hd_gym.files import write_atomic
from perception.mc import mc_predict
from perception.metrics import auroc, auroc_difference_interval
from perception.train import load_checkpoint

sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkpoint_pairs import _sample, screen_args  # noqa: E402  (its seeded pixels)


def scaled_side(side: int, scale: float) -> int:
    """``side * scale`` rounded to the nearest positive multiple of 32."""
    return max(32, int(round(side * scale / 32)) * 32)


def rescale(image: np.ndarray, scale: float) -> torch.Tensor:
    """A (H, W) uint8 frame as a (1, h, w) float tensor in [0, 1] resized by ``scale``
    (:func:`scaled_side` of each side; bilinear, antialiased when shrinking)."""
    x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32) / 255.0)[None, None]
    h, w = (scaled_side(n, scale) for n in image.shape)
    if (h, w) != tuple(image.shape):
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False,
                          antialias=h < image.shape[0]).clamp(0.0, 1.0)  # fmt: skip
    return x[0]


def back(prob: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A P(safe) map brought back to ``shape``: area mean from a larger map, bilinear from a
    smaller one, unchanged at the same size."""
    p = np.squeeze(prob)
    if p.shape == shape:
        return p
    t = torch.from_numpy(np.ascontiguousarray(p, dtype=np.float32))[None, None]
    if p.shape[0] > shape[0]:
        t = F.interpolate(t, size=shape, mode="area")
    else:
        t = F.interpolate(t, size=shape, mode="bilinear", align_corners=False)
    return t[0, 0].numpy()


def predict_scaled(model, frames: list, scale: float, samples: int, views: int,
                   shifts: int) -> np.ndarray:  # fmt: skip
    """MC-mean P(safe) at the sampled pixels of ``frames`` with the input resized by
    ``scale`` (frame ``j``'s masks seeded with j)."""
    out = []
    for j, (f, idx) in enumerate(tqdm(frames, desc=f"scale {scale:g}")):
        r = mc_predict(model, rescale(f.image, scale), samples, seed=j, views=views,
                       shifts=shifts)  # fmt: skip
        out.append(back(r.prob_safe, f.image.shape).ravel()[idx])
    return np.concatenate(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    screen_args(ap)
    ap.add_argument("--scales", nargs="+", type=float, default=[0.75, 1.25, 1.5, 2.0],
                    help="input scales besides the native 1")  # fmt: skip
    ap.add_argument("--samples", type=int, default=8, help="MC passes")
    ap.add_argument("--views", type=int, default=1, help="dihedral views (perception.mc)")
    ap.add_argument("--shifts", type=int, default=1, help="grid phases (perception.mc)")
    args = ap.parse_args()
    bad = [s for s in args.scales if not 0.1 <= s <= 4.0]
    if bad:
        raise SystemExit(f"--scales must lie in [0.1, 4], got {bad}")
    model, _ = load_checkpoint(args.checkpoint)
    if model.condition:
        raise SystemExit(f"{args.checkpoint} is conditioned on {model.condition}: this screen "
                         "resizes the image alone; use an unconditioned checkpoint")  # fmt: skip
    frames, lab, _, sc = _sample(args.val, args.pixels)
    scales = [1.0, *dict.fromkeys(s for s in args.scales if s != 1.0)]
    p = {s: predict_scaled(model, frames, s, args.samples, args.views, args.shifts)
         for s in scales}  # fmt: skip
    base = auroc(p[1.0], lab)
    rows = [{"row": "1", "scale": 1.0, "auroc": base, "gain": 0.0, "lo": 0.0, "hi": 0.0}]
    for s in scales[1:]:
        for name, q in ((f"{s:g}", p[s]), (f"mean of {s:g} and 1", (p[s] + p[1.0]) / 2)):
            lo, hi = auroc_difference_interval(q, p[1.0], lab, sc, n_boot=args.boot)
            a = auroc(q, lab)
            rows.append({"row": name, "scale": s, "auroc": a, "gain": a - base, "lo": lo,
                         "hi": hi})  # fmt: skip
    k, n_scenes = len(frames), int(sc.max()) + 1
    lines = [
        f"# Input scales: `{args.checkpoint}`",
        "",
        f"`python scripts/scale_screen.py --checkpoint {args.checkpoint} --val "
        f"{' '.join(args.val)} --scales {' '.join(f'{s:g}' for s in scales[1:])} "
        f"--views {args.views} --shifts {args.shifts} --samples {args.samples}`",
        "",
        f"{k} frames ({n_scenes} scenes), T = {args.samples} MC passes, {args.views} view(s) x "
        f"{args.shifts} phase(s), {args.pixels} labelled pixels a frame, pooled; gain against the "
        f"native scale with a 95 % bootstrap interval over scenes ({args.boot} resamples, "
        "paired).",
        "",
        "| input scale | AUROC of P(safe) | gain over the native scale |",
        "|---|---:|---|",
    ]
    for r in rows:
        gain = "" if r["row"] == "1" else f"{r['gain']:+.4f} [{r['lo']:+.4f}, {r['hi']:+.4f}]"
        lines.append(f"| {r['row']} | {r['auroc']:.4f} | {gain} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, ("\n".join(lines) + "\n").encode())
    write_atomic(out.with_suffix(".json"), json.dumps(
        {"checkpoint": args.checkpoint, "val": args.val, "frames": k, "scenes": n_scenes,
         "samples": args.samples, "views": args.views, "shifts": args.shifts, "rows": rows},
        indent=2).encode())  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

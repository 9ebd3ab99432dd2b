"""Does a checkpoint rank the same pixels better when it sees more of the ground around them?

Each frame of the ``--val`` datasets (rendered at twice the training frames' size, at the same
GSDs: four times the ground) is read twice: whole, and as its centre crop (half the side, the
training frames' size, aligned with the logit grid). Both are scored on the same labelled
pixels of the centre (seeded, rng 0) with the same MC masks (frame ``k`` seeded with ``k``),
so the difference is the context alone. Reported: the AUROC of P(safe) for the safe label,
pooled, and per hazard cause (:func:`perception.metrics.label_causes`: unsafe by roughness,
unsafe by slope alone, each against the safe pixels), with the whole frame's gain over the
crop and a 95 % bootstrap interval over scenes (paired)::

    bennu-hd generate --site nightingale --frames 32 --seed 1 --size 512 --look ocams \\
        --out runs/data_ocams512/nightingale_val        # and kingfisher, osprey
    python scripts/context_screen.py --checkpoint perception/weights/bicnet_ocams_x4_len2.pt \\
        --val runs/data_ocams512/{nightingale,kingfisher,osprey}_val \\
        --out docs/results/context_val.md

A diagnostic on validation renders: nothing is chosen with it, and the test site is not read.
About 3 min for 96 frames of 512 px on 2 cores at 4 views x 2 phases.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hd_gym.dataset import Dataset
from hd_gym.files import write_atomic
from perception.condition import model_input
from perception.mc import mc_predict
from perception.metrics import (
    CAUSES,
    IGNORE_LABEL,
    SAFE,
    auroc,
    auroc_difference_interval,
    label_causes,
)
from perception.train import load_checkpoint

sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkpoint_pairs import screen_args  # noqa: E402  (the options it shares)


def centre(side: int, stride: int) -> slice:
    """The centre half of a ``side``-pixel axis, its start a multiple of ``stride``."""
    start = (side // 4) // stride * stride
    return slice(start, start + side // 2)


def screen(model, roots: list[str], samples: int, views: int, shifts: int,
           pixels: int) -> dict[str, np.ndarray]:  # fmt: skip
    """Per sampled centre pixel: ``crop`` and ``whole`` P(safe), ``label``, ``cause``,
    ``scene``."""
    rng = np.random.default_rng(0)
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("crop", "whole", "label", "cause",
                                                        "scene")}  # fmt: skip
    scenes: dict[tuple[str, int], int] = {}
    stride = int(getattr(model, "grid_stride", 8))
    j = 0
    for root in roots:
        ds = Dataset(root)
        for i in tqdm(range(len(ds)), desc=Path(root).name):
            f = ds[i]
            h, w = f.image.shape
            rows, cols = centre(h, stride), centre(w, stride)
            lab = f.labels["slope_roughness"][rows, cols]
            rough = f.labels["roughness_only"][rows, cols]
            idx = np.flatnonzero(lab.ravel() != IGNORE_LABEL)
            idx = rng.choice(idx, size=min(pixels, idx.size), replace=False)
            kw = dict(samples=samples, seed=j, views=views, shifts=shifts)
            whole = mc_predict(model, model_input(model, f.image, f.metadata), **kw).prob_safe
            crop_img = np.ascontiguousarray(f.image[rows, cols])
            crop = mc_predict(model, model_input(model, crop_img, f.metadata), **kw).prob_safe
            out["whole"].append(whole[rows, cols].ravel()[idx])
            out["crop"].append(crop.ravel()[idx])
            out["label"].append(lab.ravel()[idx])
            out["cause"].append(label_causes(lab, rough).ravel()[idx])
            key = (root, int(ds.listed(i)["scene_seed"]))
            out["scene"].append(np.full(idx.size, scenes.setdefault(key, len(scenes))))
            j += 1
    return {k: np.concatenate(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    screen_args(ap)  # --checkpoint, --val (both label modes), --out, --pixels, --boot
    ap.add_argument("--samples", type=int, default=8, help="MC passes")
    ap.add_argument("--views", type=int, default=4, help="dihedral views (perception.mc)")
    ap.add_argument("--shifts", type=int, default=2, help="grid phases (perception.mc)")
    args = ap.parse_args()
    model = load_checkpoint(args.checkpoint)[0]
    d = screen(model, args.val, args.samples, args.views, args.shifts, args.pixels)
    rows = []
    for name, sel in [("all", d["cause"] >= SAFE)] + [
        (n, (d["cause"] == SAFE) | (d["cause"] == code)) for n, code in CAUSES
    ]:
        lab = d["label"][sel]
        a_crop, a_whole = auroc(d["crop"][sel], lab), auroc(d["whole"][sel], lab)
        lo, hi = auroc_difference_interval(d["whole"][sel], d["crop"][sel], lab, d["scene"][sel],
                                           n_boot=args.boot)  # fmt: skip
        rows.append({"pixels": name, "crop": a_crop, "whole": a_whole,
                     "diff": a_whole - a_crop, "lo": lo, "hi": hi})  # fmt: skip
    n_frames = sum(len(Dataset(r)) for r in args.val)
    lines = [
        "# More ground around the same pixels",
        "",
        f"`python scripts/context_screen.py --checkpoint {args.checkpoint} --val "
        + " ".join(args.val)
        + f" --views {args.views} --shifts {args.shifts} --samples "
        f"{args.samples}`",
        "",
        f"{n_frames} frames, {args.pixels} labelled pixels of each frame's centre half, T = "
        f"{args.samples}, {args.views} view(s) x {args.shifts} grid phase(s). The centre crop "
        "alone against the whole frame (four times the ground); the difference with a 95 % "
        f"bootstrap interval over scenes ({args.boot} resamples, paired).",
        "",
        "| pixels | AUROC, centre crop | AUROC, whole frame | whole minus crop |",
        "|---|---:|---:|---|",
    ]
    names = {"all": "all labelled", "roughness": "unsafe by roughness against safe",
             "slope_only": "unsafe by slope alone against safe"}  # fmt: skip
    for r in rows:
        lines.append(f"| {names[r['pixels']]} | {r['crop']:.4f} | {r['whole']:.4f} | "
                     f"{r['diff']:+.4f} [{r['lo']:+.4f}, {r['hi']:+.4f}] |")  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, ("\n".join(lines) + "\n").encode())
    write_atomic(out.with_suffix(".json"), json.dumps(
        {"checkpoint": args.checkpoint, "val": args.val, "views": args.views,
         "shifts": args.shifts, "samples": args.samples, "rows": rows}, indent=2,
    ).encode())  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

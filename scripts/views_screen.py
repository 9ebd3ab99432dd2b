"""Validation AUROC of P(safe) against the number of dihedral views the MC passes are spread over.

For each checkpoint and each ``views`` in 1, 2, 4, 8 (``perception.mc.DIHEDRAL``), T = 8 MC passes
on every frame of the validation datasets (frame ``k``'s masks seeded with ``k``), the same 4,000
labelled pixels a frame (seeded), pooled: AUROC of the MC-mean P(safe) for the safe label, its
gain over one view with a 95 % bootstrap interval over frames (paired: the same frames and
pixels). The views are chosen here, on validation; the test site is never read. Their cost is
``python bench/bench_mc.py --head hires --views 1 2 4 8``.

    python scripts/views_screen.py --checkpoint perception/weights/bicnet_ocams_lr3e-3.pt \\
        --val runs/data_ocams/{nightingale,kingfisher,osprey}_val --out docs/results/views_ocams.md

About 1.5 min per checkpoint for 96 frames on 2 cores.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hd_gym.dataset import Dataset
from hd_gym.files import write_atomic
from perception.condition import model_input
from perception.mc import mc_predict
from perception.metrics import IGNORE_LABEL, auroc, auroc_difference_interval
from perception.train import load_checkpoint

VIEWS = (1, 2, 4, 8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--val", nargs="+", required=True, metavar="DIR")
    ap.add_argument("--out", required=True, help="markdown table (a .json beside it)")
    ap.add_argument("--pixels", type=int, default=4000, help="labelled pixels sampled a frame")
    ap.add_argument("--boot", type=int, default=1000, help="bootstrap resamples of the frames")
    args = ap.parse_args()

    model, meta = load_checkpoint(args.checkpoint)
    rng = np.random.default_rng(0)
    probs: dict[int, list[np.ndarray]] = {v: [] for v in VIEWS}
    labels, frame_of = [], []
    k = 0
    for root in args.val:
        ds = Dataset(root)
        for i in tqdm(range(len(ds)), desc=Path(root).name, unit="frame"):
            f = ds[i]
            lab = f.labels[ds.mode].ravel()
            idx = np.flatnonzero(lab != IGNORE_LABEL)
            idx = rng.choice(idx, size=min(args.pixels, idx.size), replace=False)
            labels.append(lab[idx])
            frame_of.append(np.full(idx.size, k))
            x = model_input(model, f.image, f.metadata)
            for v in VIEWS:
                probs[v].append(mc_predict(model, x, 8, seed=k, views=v).prob_safe.ravel()[idx])
            k += 1
    lab = np.concatenate(labels)
    fr = np.concatenate(frame_of)
    p = {v: np.concatenate(x) for v, x in probs.items()}
    base = auroc(p[1], lab)
    rows = []
    for v in VIEWS:
        a = auroc(p[v], lab)
        lo, hi = (
            auroc_difference_interval(p[v], p[1], lab, fr, n_boot=args.boot)
            if v > 1
            else (0.0, 0.0)
        )
        rows.append({
            "views": v, "auroc": a, "gain": a - base,
            "gain_lo": lo,
            "gain_hi": hi,
        })  # fmt: skip
    lines = [
        f"# Dihedral views on validation: `{args.checkpoint}`",
        "",
        f"`python scripts/views_screen.py --checkpoint {args.checkpoint} "
        f"--val {' '.join(args.val)}`",
        "",
        f"{k} validation frames, T = 8 MC passes, {args.pixels} labelled pixels a frame, pooled; "
        f"gain against 1 view with a 95 % bootstrap interval over frames ({args.boot} resamples, "
        "paired).",
        "",
        "| views | AUROC of P(safe) | gain over 1 view |",
        "|---:|---:|---|",
    ]
    for r in rows:
        gain = f"{r['gain']:+.4f} [{r['gain_lo']:+.4f}, {r['gain_hi']:+.4f}]"
        gain = "" if r["views"] == 1 else gain
        lines.append(f"| {r['views']} | {r['auroc']:.4f} | {gain} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, ("\n".join(lines) + "\n").encode())
    write_atomic(out.with_suffix(".json"), json.dumps(
        {"checkpoint": args.checkpoint, "val": args.val, "frames": k, "rows": rows}, indent=2
    ).encode())  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

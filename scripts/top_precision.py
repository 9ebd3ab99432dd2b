"""How safe are the pixels a selector would aim at? Precision of each frame's most confident
pixels, beside the pooled AUROC, for checkpoints on their own renders of one test set.

A selector aims at the top of P(safe) within a view, so what decides a landing is the
precision at the top of each frame's ranking, not the ranking of every pixel (AUROC). For each
``CHECKPOINT=DATASET`` pair: T = 8 MC passes on every frame (frame ``k`` seeded ``k``; the
checkpoint's views), then over the frame's labelled pixels the share truly safe among its top
1, 2, 5, 10 and 20 % by P(safe), averaged over frames, with a 95 % bootstrap over frames; and
the pooled AUROC on 4,000 seeded pixels a frame.

    python scripts/top_precision.py perception/weights/bicnet_default.pt=runs/data/sandpiper \\
        perception/weights/bicnet_ocams_lr3e-3.pt=runs/data_ocams/sandpiper --out top.md

About 1-2 min per pair of 240 frames on 2 cores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hd_gym.dataset import Dataset
from hd_gym.files import write_atomic
from perception.condition import model_input
from perception.mc import mc_predict
from perception.metrics import IGNORE_LABEL, auroc
from perception.train import load_checkpoint

TOPS = (0.01, 0.02, 0.05, 0.10, 0.20)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs", nargs="+", metavar="CHECKPOINT=DATASET")
    ap.add_argument("--out", type=Path, required=True, help="Markdown table")
    ap.add_argument("--gsd", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help="only frames whose gsd_m lies in [LO, HI) (metres per pixel)")  # fmt: skip
    args = ap.parse_args()
    lines = [
        "# Precision of each frame's most confident pixels",
        "",
        f"`python scripts/top_precision.py {' '.join(args.pairs)}"
        + (f" --gsd {args.gsd[0]} {args.gsd[1]}`" if args.gsd else "`"),
        "",
        "Share truly safe among a frame's top q of labelled pixels by MC-mean P(safe), mean over "
        "frames [95 % bootstrap over frames]; AUROC pooled over 4,000 seeded pixels a frame.",
        "",
        "| checkpoint | dataset | views | frames | safe prior | AUROC | "
        + " | ".join(f"top {100 * q:g} %" for q in TOPS) + " |",
        "|---|---|---:|---:|---:|---:|" + "---|" * len(TOPS),
    ]  # fmt: skip
    for pair in args.pairs:
        ck, _, data = pair.partition("=")
        model, _ = load_checkpoint(ck)
        ds = Dataset(data)
        rng = np.random.default_rng(0)
        prec, ps, ls, prior = [], [], [], []
        for k in tqdm(range(len(ds)), desc=Path(data).name, unit="frame"):
            if args.gsd and not args.gsd[0] <= ds.metadata(k)["gsd_m"] < args.gsd[1]:
                continue
            f = ds[k]
            lab = f.labels[ds.mode].ravel()
            p = mc_predict(model, model_input(model, f.image, f.metadata), 8, seed=k)
            p = p.prob_safe.ravel()
            keep = lab != IGNORE_LABEL
            pl, ll = p[keep], lab[keep]
            if ll.size == 0:
                continue
            order = np.argsort(-pl, kind="stable")
            prec.append([float(ll[order[: max(1, int(q * ll.size))]].mean()) for q in TOPS])
            take = rng.choice(ll.size, size=min(4000, ll.size), replace=False)
            ps.append(pl[take])
            ls.append(ll[take])
            prior.append(float(ll.mean()))
        prec_a = np.array(prec)
        boot = np.random.default_rng(1).integers(0, len(prec_a), (2000, len(prec_a)))
        cells = []
        for j in range(len(TOPS)):
            m = prec_a[boot, j].mean(1)
            cells.append(f"{100 * prec_a[:, j].mean():.1f} [{100 * np.percentile(m, 2.5):.1f}, "
                         f"{100 * np.percentile(m, 97.5):.1f}]")  # fmt: skip
        a = auroc(np.concatenate(ps), np.concatenate(ls))
        lines.append(f"| `{ck}` | `{data}` | {model.views} | {len(prec_a)} | "
                     f"{np.mean(prior):.3f} | {a:.3f} | " + " | ".join(cells) + " |")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


if __name__ == "__main__":
    main()

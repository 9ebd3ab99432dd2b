"""Two or more BICNet checkpoints on the same frames: AUROC of P(safe), paired by frame.

Each ``--set NAME=DIR[,DIR...]`` is a group of labelled datasets (validation renders; the test
site is never meant to be read here). Every checkpoint sees the same frames, the same 4,000
labelled pixels a frame (seeded) and the same MC masks (frame ``k`` seeded with ``k``); for each
set and checkpoint it reports the pooled AUROC of the MC-mean P(safe) for the safe label and,
for every checkpoint after the first, its difference from the first with a 95 % bootstrap
interval over frames, or with ``--by scene`` over scenes (the frames of one terrain resampled
together, since they are not independent; paired: the same resample for both)::

    python scripts/checkpoint_pairs.py \\
        --checkpoints perception/weights/bicnet_hires_lr3e-3.pt \\
            runs/hires/nko_sun80_lr3e-3/best.pt \\
        --set "20-70=runs/data/nightingale_val,runs/data/kingfisher_val,runs/data/osprey_val" \\
        --set "70-80=runs/data_sun80/nightingale_hisun,runs/data_sun80/kingfisher_hisun" \\
        --out docs/results/sun80_pairs.md

With ``--ensemble`` one more row pools the checkpoints as one model at the same cost: each
checkpoint draws ``T / n`` of the MC passes (frame ``j``'s masks seeded with ``j``, as for one
checkpoint) and their P(safe) is averaged, the MC mean of a dropout ensemble spread over the
members.

``--views`` and ``--shifts`` set the inference of every checkpoint (default one view at one
phase, whatever the checkpoints record).

``--swap-condition`` adds, for every checkpoint conditioned on per-frame values
(``perception.condition``), a row where frame ``j`` is given the values of another frame of
its set (``(j + k // 2) mod k`` of its ``k``: in general another scene, pose and sun) with its
own image: how much the network reads its planes. Equal to its own row if it ignores them.

About 20 s per checkpoint and 32 frames on 2 cores at 256 px (T = 8, one view).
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


def _parse_set(text: str) -> tuple[str, list[str]]:
    name, sep, dirs = text.partition("=")
    if not sep or not name or not dirs:
        raise SystemExit(f"--set {text!r}: expected NAME=DIR[,DIR...]")
    return name, [d for d in dirs.split(",") if d]


def _sample(
    roots: list[str], pixels: int, mode: str | None = None
) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """The frames of ``roots`` with the labelled pixels drawn from each (seeded, rng 0), each
    pixel's label, its frame index and its scene index (one per dataset and terrain seed).
    ``mode``: the hazard mode whose labels are read (default each dataset's own)."""
    rng = np.random.default_rng(0)
    frames, labels, frame_of, scene_of = [], [], [], []
    scenes: dict[tuple[str, int], int] = {}
    for root in roots:
        ds = Dataset(root)
        for i in range(len(ds)):
            f = ds[i]
            lab = f.labels[mode or ds.mode].ravel()
            idx = np.flatnonzero(lab != IGNORE_LABEL)
            idx = rng.choice(idx, size=min(pixels, idx.size), replace=False)
            frames.append((f, idx))
            labels.append(lab[idx])
            frame_of.append(np.full(idx.size, len(frames) - 1))
            scene = scenes.setdefault((root, int(ds.listed(i)["scene_seed"])), len(scenes))
            scene_of.append(np.full(idx.size, scene))
    return frames, np.concatenate(labels), np.concatenate(frame_of), np.concatenate(scene_of)


def common_args(ap: argparse.ArgumentParser, pixels: int) -> None:
    """The options shared with scripts/site_difficulty.py: checkpoints, sets, out, samples,
    pixels (default ``pixels``)."""
    ap.add_argument("--checkpoints", nargs="+", required=True, metavar="PT")
    ap.add_argument("--set", action="append", required=True, metavar="NAME=DIRS", dest="sets")
    ap.add_argument("--out", required=True, help="markdown table (a .json beside it)")
    ap.add_argument("--samples", type=int, default=8, help="MC passes")
    ap.add_argument("--pixels", type=int, default=pixels, help="labelled pixels sampled a frame")


def screen_args(ap: argparse.ArgumentParser) -> None:
    """The options of a one-checkpoint validation screen (scripts/views_screen.py,
    scripts/context_screen.py): checkpoint, validation datasets, out, pixels, bootstrap."""
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--val", nargs="+", required=True, metavar="DIR", help="labelled datasets")
    ap.add_argument("--out", required=True, help="markdown table (a .json beside it)")
    ap.add_argument("--pixels", type=int, default=4000, help="labelled pixels sampled a frame")
    ap.add_argument("--boot", type=int, default=1000, help="bootstrap resamples")


def predict(model, frames: list, samples: int, views: int, desc: str,
            shifts: int = 1, swap: bool = False) -> np.ndarray:  # fmt: skip
    """MC-mean P(safe) at the sampled pixels of ``frames``, frame ``j``'s masks seeded with j,
    with ``views`` and ``shifts`` as given (not the checkpoint's own). ``swap``: frame ``j``'s
    condition planes are those of frame ``(j + k // 2) mod k``."""
    k = len(frames)
    return np.concatenate([
        mc_predict(model, model_input(model, f.image, frames[(j + k // 2) % k][0].metadata
                                      if swap else f.metadata),
                   samples, seed=j, views=views, shifts=shifts).prob_safe.ravel()[idx]
        for j, (f, idx) in enumerate(tqdm(frames, desc=desc))
    ])  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_args(ap, pixels=4000)
    ap.add_argument("--views", type=int, default=1, help="dihedral views (perception.mc)")
    ap.add_argument("--shifts", type=int, default=1, help="grid phases (perception.mc)")
    ap.add_argument("--boot", type=int, default=1000, help="bootstrap resamples")
    ap.add_argument("--by", choices=("frame", "scene"), default="frame",
                    help="resample frames, or scenes (a terrain's frames together)")  # fmt: skip
    ap.add_argument("--ensemble", action="store_true",
                    help="add the checkpoints pooled, T / n passes each")  # fmt: skip
    ap.add_argument(
        "--swap-condition",
        action="store_true",
        help="add a row per conditioned checkpoint with another frame's planes",
    )
    args = ap.parse_args()
    if len(args.checkpoints) < 2:
        raise SystemExit("--checkpoints: give at least two (the first is the reference)")
    n = len(args.checkpoints)
    if args.ensemble and args.samples % n:
        raise SystemExit(
            f"--ensemble: --samples {args.samples} must be a multiple of the {n} checkpoints, "
            "so that each draws the same number of MC passes"
        )
    sets = [_parse_set(s) for s in args.sets]
    models = [load_checkpoint(c)[0] for c in args.checkpoints]

    rows = []
    for name, roots in sets:
        frames, lab, fr, sc = _sample(roots, args.pixels)
        k = len(frames)
        probs = []
        for c, model in zip(args.checkpoints, models, strict=True):
            desc = f"{name}: {Path(c).name}"
            probs.append(predict(model, frames, args.samples, args.views, desc, args.shifts))
        names = list(args.checkpoints)
        if args.swap_condition:
            for c, model in zip(args.checkpoints, models, strict=True):
                if getattr(model, "condition", ()):
                    names.append(f"{c}, another frame's {', '.join(model.condition)}")
                    probs.append(predict(model, frames, args.samples, args.views,
                                         f"{name}: {Path(c).name} swapped", args.shifts,
                                         swap=True))  # fmt: skip
        if args.ensemble:
            names.append(f"ensemble of the {n}, T = {args.samples // n} each")
            probs.append(np.mean([
                predict(model, frames, args.samples // n, args.views, f"{name}: member {i + 1}",
                        shifts=args.shifts)
                for i, model in enumerate(models)
            ], axis=0))  # fmt: skip
        base = auroc(probs[0], lab)
        for c, p in zip(names, probs, strict=True):
            a = auroc(p, lab)
            row = {"set": name, "checkpoint": c, "frames": k, "scenes": int(sc.max()) + 1,
                   "auroc": a}  # fmt: skip
            if p is not probs[0]:
                unit = fr if args.by == "frame" else sc
                lo, hi = auroc_difference_interval(p, probs[0], lab, unit, n_boot=args.boot)
                row |= {"diff": a - base, "lo": lo, "hi": hi}
            rows.append(row)

    lines = [
        "# Checkpoints on the same frames",
        "",
        "`python scripts/checkpoint_pairs.py --checkpoints "
        + " ".join(args.checkpoints)
        + "".join(f' --set "{n}={",".join(r)}"' for n, r in sets)
        + f" --views {args.views}"
        + "".join(
            f" --{k} {getattr(args, k)}"
            for k in ("shifts", "samples", "pixels", "boot", "by")
            if getattr(args, k) != ap.get_default(k)
        )  # the settings that were changed
        + (" --ensemble" if args.ensemble else "")
        + (" --swap-condition" if args.swap_condition else "")
        + "`",
        "",
        f"T = {args.samples} MC passes, {args.views} view(s) x {args.shifts} grid phase(s), "
        f"{args.pixels} labelled pixels a "
        f"frame, pooled; differences against the first checkpoint with a 95 % bootstrap "
        f"interval over {args.by}s ({args.boot} resamples, paired).",
        "",
        "| frames | checkpoint | AUROC of P(safe) | minus the first |",
        "|---|---|---:|---|",
    ]
    for r in rows:
        diff = f"{r['diff']:+.4f} [{r['lo']:+.4f}, {r['hi']:+.4f}]" if "diff" in r else ""
        lines.append(
            f"| {r['set']} ({r['frames']}) | `{r['checkpoint']}` | {r['auroc']:.4f} | {diff} |"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, ("\n".join(lines) + "\n").encode())
    write_atomic(out.with_suffix(".json"), json.dumps(
        {"checkpoints": args.checkpoints, "sets": dict(sets), "views": args.views,
         "shifts": args.shifts, "ensemble": args.ensemble,
         "swap_condition": args.swap_condition, "rows": rows},
        indent=2,
    ).encode())  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

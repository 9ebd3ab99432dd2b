"""What makes a site hard for BICNet: its labels' grid ceilings beside the models' AUROC.

    python scripts/site_difficulty.py --checkpoints A.pt B.pt \\
        --set "nightingale=runs/val_wide/ocams/nightingale_val" \\
        --set "osprey=runs/val_wide/ocams/osprey_val3" --out docs/results/site_difficulty.md

For every set (validation renders; the test site is not meant to be read here), on the
labelled pixels that scripts/checkpoint_pairs.py draws (the same seeded sample, ``--pixels`` a
frame): the safe prior, the median GSD, the AUROC of the 1/8- and 1/4-grid ceilings
(``perception.metrics.grid_ceiling``: the labels' block means upsampled as BICNet upsamples,
what an oracle on that output grid scores) and, for each checkpoint, the AUROC of its MC-mean
P(safe) (T = ``--samples``, frame k's masks seeded with k) and its share of the way from 0.5
to the 1/4 ceiling; with ``--boot N``, 95 % intervals of both from N resamples of the scenes
(a terrain's frames together). A site whose ceilings are as high as another's but whose
models score lower is hard for the image, not for the output grid.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkpoint_pairs import _parse_set, _sample, common_args, predict  # noqa: E402

from hd_gym.files import write_atomic  # noqa: E402
from perception.metrics import auroc, grid_ceiling  # noqa: E402
from perception.train import load_checkpoint  # noqa: E402


def _intervals(p: np.ndarray, c4: np.ndarray, lab: np.ndarray, scenes: np.ndarray,
               n_boot: int) -> dict[str, list[float]]:  # fmt: skip
    """95 % intervals of the AUROC and the share over resampled scenes (seeded)."""
    rows_of = [np.flatnonzero(scenes == s) for s in range(int(scenes.max()) + 1)]
    rng = np.random.default_rng(1)
    a_b, s_b = [], []
    for _ in range(n_boot):
        idx = np.concatenate([rows_of[s] for s in rng.integers(0, len(rows_of), len(rows_of))])
        a = auroc(p[idx], lab[idx])
        a_b.append(a)
        s_b.append((a - 0.5) / (auroc(c4[idx], lab[idx]) - 0.5))
    return {"auroc_ci": [float(v) for v in np.percentile(a_b, [2.5, 97.5])],
            "share_ci": [float(v) for v in np.percentile(s_b, [2.5, 97.5])]}  # fmt: skip


def _cell(m: dict) -> str:
    """A model's table cell: AUROC (share), with their intervals where measured."""
    if "auroc_ci" not in m:
        return f"{m['auroc']:.4f} ({m['share']:.2f})"
    (a0, a1), (s0, s1) = m["auroc_ci"], m["share_ci"]
    return f"{m['auroc']:.4f} [{a0:.4f}, {a1:.4f}] ({m['share']:.2f} [{s0:.2f}, {s1:.2f}])"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_args(ap, pixels=1500)
    ap.add_argument("--boot", type=int, default=0, help="scene resamples for intervals (0: none)")
    args = ap.parse_args()
    sets = [_parse_set(s) for s in args.sets]
    models = [load_checkpoint(c)[0] for c in args.checkpoints]

    rows = []
    for name, roots in sets:
        frames, lab, _, scenes = _sample(roots, args.pixels)
        c8, c4 = (
            np.concatenate([grid_ceiling(f.labels[f.metadata["mode"]], k).ravel()[i]
                            for f, i in frames])
            for k in (8, 4)
        )  # fmt: skip
        row = {"set": name, "frames": len(frames), "scenes": int(scenes.max()) + 1,
               "safe_prior": float(np.mean(lab == 1)),
               "gsd_median_m": float(np.median([f.metadata["gsd_m"] for f, _ in frames])),
               "ceiling_8": auroc(c8, lab), "ceiling_4": auroc(c4, lab), "models": {}}  # fmt: skip
        for c, model in zip(args.checkpoints, models, strict=True):
            p = predict(model, frames, args.samples, 1, f"{name}: {Path(c).parent.name}")
            a = auroc(p, lab)
            row["models"][c] = {"auroc": a, "share": (a - 0.5) / (row["ceiling_4"] - 0.5)}
            if args.boot:
                row["models"][c] |= _intervals(p, c4, lab, scenes, args.boot)
        rows.append(row)
    cols = " | ".join(f"`{c}` AUROC (share of 1/4)" for c in args.checkpoints)
    lines = [
        "# Site difficulty: grid ceilings and models on the same pixels",
        "",
        "`python scripts/site_difficulty.py --checkpoints " + " ".join(args.checkpoints)
        + "".join(f' --set "{n}={",".join(r)}"' for n, r in sets)
        + f" --samples {args.samples} --pixels {args.pixels}"
        + (f" --boot {args.boot}" if args.boot else "")
        + "`",
        "",
        f"{args.pixels} labelled pixels a frame (the seeded sample of checkpoint_pairs.py), "
        f"T = {args.samples}, one view; share: (AUROC - 0.5) / (1/4 ceiling - 0.5)"
        + (f"; 95 % intervals over {args.boot} resamples of the scenes." if args.boot else "."),
        "",
        "| set (frames, scenes) | safe prior | median GSD (m) | 1/8 ceiling | 1/4 ceiling | "
        + cols + " |",
        "|---|---:|---:|---:|---:|" + "---:|" * len(args.checkpoints),
    ]  # fmt: skip
    for r in rows:
        ms = " | ".join(_cell(m) for m in r["models"].values())
        lines.append(f"| {r['set']} ({r['frames']}, {r['scenes']}) | {r['safe_prior']:.3f} | "
                     f"{r['gsd_median_m']:.3f} | {r['ceiling_8']:.4f} | {r['ceiling_4']:.4f} | "
                     f"{ms} |")  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, ("\n".join(lines) + "\n").encode())
    write_atomic(out.with_suffix(".json"), json.dumps(
        {"checkpoints": args.checkpoints, "sets": dict(sets), "samples": args.samples,
         "pixels": args.pixels, "rows": rows}, indent=2).encode())  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

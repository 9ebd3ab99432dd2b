"""Validation AUROC of P(safe) against the dihedral views and grid phases the MC passes use.

For each checkpoint and each combination ``V:P`` of ``--combos`` (default ``views`` 1, 2, 4, 8
of ``perception.mc.DIHEDRAL`` at one phase; ``P`` half-cell ``shifts`` of the logit grid, 1, 2
or 4), T = 8 MC passes
on every frame of the validation datasets (frame ``k``'s masks seeded with ``k``), the same 4,000
labelled pixels a frame (seeded), pooled: AUROC of the MC-mean P(safe) for the safe label, its
gain over one view with a 95 % bootstrap interval over frames (paired: the same frames and
pixels). The views are chosen here, on validation; the test site is never read. Their cost is
``python bench/bench_mc.py --head hires --views 1 2 4 8 [--shifts 1 2 4]``.

    python scripts/views_screen.py --checkpoint perception/weights/bicnet_ocams_lr3e-3.pt \\
        --val runs/data_ocams/{nightingale,kingfisher,osprey}_val --out docs/results/views_ocams.md
    python scripts/views_screen.py ... --combos 1:1 8:1 1:2 1:4 2:4 4:2   # with grid phases

With ``--by scene`` the interval resamples scenes (a terrain's frames together, since they are
not independent) instead of frames. About 1.5 min per checkpoint for 96 frames on 2 cores
at the default four rows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hd_gym.files import write_atomic
from perception.metrics import auroc, auroc_difference_interval
from perception.train import load_checkpoint

sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkpoint_pairs import _sample, predict  # noqa: E402  (its seeded pixels and MC masks)

DEFAULT_COMBOS = ("1:1", "2:1", "4:1", "8:1")


def _combo(text: str) -> tuple[int, int]:
    """``"V:P"`` (or ``"V"``) as (views, shifts), checked."""
    from perception.bicnet import check_shifts, check_views

    v, _, p = text.partition(":")
    try:
        return check_views(int(v)), check_shifts(int(p or 1))
    except ValueError as exc:
        msg = f"{text!r}: want VIEWS:SHIFTS, e.g. 8:1 or 2:4 ({exc})"
        raise argparse.ArgumentTypeError(msg) from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--val", nargs="+", required=True, metavar="DIR")
    ap.add_argument("--out", required=True, help="markdown table (a .json beside it)")
    ap.add_argument("--pixels", type=int, default=4000, help="labelled pixels sampled a frame")
    ap.add_argument("--boot", type=int, default=1000, help="bootstrap resamples of the frames")
    ap.add_argument("--combos", nargs="+", type=_combo,
                    default=[_combo(c) for c in DEFAULT_COMBOS], metavar="V:P",
                    help="views:shifts to score (default: views 1, 2, 4, 8 at one phase); 1:1, "
                    "the paper's inference, is always scored")  # fmt: skip
    ap.add_argument("--against", type=_combo, default=(1, 1), metavar="V:P",
                    help="the row the gains are measured from (default 1:1)")  # fmt: skip
    ap.add_argument("--by", choices=("frame", "scene"), default="frame",
                    help="resample frames, or scenes (a terrain's frames together)")  # fmt: skip
    args = ap.parse_args()
    combos = list(dict.fromkeys([(1, 1), args.against, *args.combos]))
    ref = args.against

    model, meta = load_checkpoint(args.checkpoint)
    frames, lab, fr, sc = _sample(args.val, args.pixels)
    if args.by == "scene":
        fr = sc
    p = {(v, sh): predict(model, frames, 8, v, f"{v} views x {sh} phases", shifts=sh)
         for v, sh in combos}  # fmt: skip
    k, n_scenes = len(frames), int(sc.max()) + 1
    base = auroc(p[ref], lab)
    rows = []
    for v, sh in combos:
        a = auroc(p[v, sh], lab)
        lo, hi = (
            auroc_difference_interval(p[v, sh], p[ref], lab, fr, n_boot=args.boot)
            if (v, sh) != ref
            else (0.0, 0.0)
        )
        rows.append({
            "views": v, "shifts": sh, "auroc": a, "gain": a - base,
            "gain_lo": lo,
            "gain_hi": hi,
        })  # fmt: skip
    lines = [
        f"# Dihedral views and grid phases: `{args.checkpoint}`",
        "",
        f"`python scripts/views_screen.py --checkpoint {args.checkpoint} "
        f"--val {' '.join(args.val)} --combos {' '.join(f'{v}:{sh}' for v, sh in combos)} "
        f"--against {ref[0]}:{ref[1]} --by {args.by}`",
        "",
        f"{k} frames ({n_scenes} scenes), T = 8 MC passes, {args.pixels} labelled pixels a "
        f"frame, pooled; gain against {ref[0]} view(s) at {ref[1]} phase(s) with a 95 % "
        f"bootstrap interval over {args.by}s "
        f"({args.boot} resamples, paired). Shifts: phases of the logit grid, half a cell "
        f"({model.grid_stride // 2} px) apart.",
        "",
        f"| views | shifts | AUROC of P(safe) | gain over {ref[0]}:{ref[1]} |",
        "|---:|---:|---:|---|",
    ]
    for r in rows:
        gain = f"{r['gain']:+.4f} [{r['gain_lo']:+.4f}, {r['gain_hi']:+.4f}]"
        gain = "" if (r["views"], r["shifts"]) == ref else gain
        lines.append(f"| {r['views']} | {r['shifts']} | {r['auroc']:.4f} | {gain} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, ("\n".join(lines) + "\n").encode())
    write_atomic(out.with_suffix(".json"), json.dumps(
        {"checkpoint": args.checkpoint, "val": args.val, "frames": k, "scenes": n_scenes,
         "by": args.by, "against": list(ref), "rows": rows}, indent=2
    ).encode())  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

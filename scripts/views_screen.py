"""Validation AUROC of P(safe) against the dihedral views and grid phases the MC passes use.

For each checkpoint and each combination ``V:P`` of ``--combos`` (default ``views`` 1, 2, 4, 8
of ``perception.mc.DIHEDRAL`` at one phase; ``P`` half-cell ``shifts`` of the logit grid, 1, 2
or 4), T = 8 MC passes (``V:P@T`` for another T)
on every frame of the validation datasets (frame ``k``'s masks seeded with ``k``), the same 4,000
labelled pixels a frame (seeded), pooled: AUROC of the MC-mean P(safe) for the safe label, its
gain over one view with a 95 % bootstrap interval over frames (paired: the same frames and
pixels). The views are chosen here, on validation; the test site is never read. Their cost is
``python bench/bench_mc.py --head hires --views 1 2 4 8 [--shifts 1 2 4]``.

    python scripts/views_screen.py --checkpoint perception/weights/bicnet_ocams_lr3e-3.pt \\
        --val runs/data_ocams/{nightingale,kingfisher,osprey}_val --out docs/results/views_ocams.md
    python scripts/views_screen.py ... --combos 1:1 8:1 1:2 1:4 2:4 4:2   # with grid phases
    python scripts/views_screen.py ... --combos 4:2 8:2@16 --against 4:2  # 16 passes

With ``--by scene`` the interval resamples scenes (a terrain's frames together, since they are
not independent) instead of frames. About 1.5 min per checkpoint for 96 frames on 2 cores
at the default four rows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hd_gym.dataset import MODES
from hd_gym.files import write_atomic
from perception.metrics import auroc, auroc_difference_interval
from perception.train import load_checkpoint

sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkpoint_pairs import _sample, predict, screen_args  # noqa: E402  (its seeded pixels and MC masks)

DEFAULT_COMBOS = ("1:1", "2:1", "4:1", "8:1")


def _combo(text: str) -> tuple[int, int, int]:
    """``"V:P"``, ``"V:P@T"`` (or ``"V"``) as (views, shifts, MC passes; T default 8), checked."""
    from perception.bicnet import check_shifts, check_views

    head, _, t = text.partition("@")
    v, _, p = head.partition(":")
    try:
        samples = int(t or 8)
        if samples < 1:
            raise ValueError(f"the MC passes must be at least 1, got {samples}")
        return check_views(int(v)), check_shifts(int(p or 1)), samples
    except ValueError as exc:
        msg = f"{text!r}: want VIEWS:SHIFTS[@PASSES], e.g. 8:1, 2:4 or 8:2@16 ({exc})"
        raise argparse.ArgumentTypeError(msg) from None


def _name(c: tuple[int, int, int]) -> str:
    """The ``V:P`` spelling of a combination, ``@T`` added when T is not 8."""
    v, sh, t = c
    return f"{v}:{sh}" + ("" if t == 8 else f"@{t}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    screen_args(ap)
    ap.add_argument("--combos", nargs="+", type=_combo,
                    default=[_combo(c) for c in DEFAULT_COMBOS], metavar="V:P",
                    help="views:shifts[@passes] to score (default: views 1, 2, 4, 8 at one phase, "
                    "8 passes); 1:1, the paper's inference, is always scored")  # fmt: skip
    ap.add_argument("--against", type=_combo, default=(1, 1, 8), metavar="V:P",
                    help="the row the gains are measured from (default 1:1)")  # fmt: skip
    ap.add_argument("--mode", choices=MODES, default=None,
                    help="the labels scored (default: the datasets' own mode)")  # fmt: skip
    ap.add_argument("--by", choices=("frame", "scene"), default="frame",
                    help="resample frames, or scenes (a terrain's frames together)")  # fmt: skip
    args = ap.parse_args()
    combos = list(dict.fromkeys([(1, 1, 8), args.against, *args.combos]))
    ref = args.against

    model, meta = load_checkpoint(args.checkpoint)
    frames, lab, fr, sc = _sample(args.val, args.pixels, args.mode)
    if args.by == "scene":
        fr = sc
    p = {(v, sh, t): predict(model, frames, t, v, f"{v} views x {sh} phases, T = {t}", shifts=sh)
         for v, sh, t in combos}  # fmt: skip
    k, n_scenes = len(frames), int(sc.max()) + 1
    base = auroc(p[ref], lab)
    rows = []
    for c in combos:
        a = auroc(p[c], lab)
        lo, hi = (
            auroc_difference_interval(p[c], p[ref], lab, fr, n_boot=args.boot)
            if c != ref
            else (0.0, 0.0)
        )
        rows.append({
            "views": c[0], "shifts": c[1], "samples": c[2], "auroc": a, "gain": a - base,
            "gain_lo": lo,
            "gain_hi": hi,
        })  # fmt: skip
    mode_arg = f" --mode {args.mode}" if args.mode else ""
    lines = [
        f"# Dihedral views and grid phases: `{args.checkpoint}`",
        "",
        f"`python scripts/views_screen.py --checkpoint {args.checkpoint} "
        f"--val {' '.join(args.val)} --combos {' '.join(_name(c) for c in combos)} "
        f"--against {_name(ref)} --by {args.by}{mode_arg}`",
        "",
        f"{k} frames ({n_scenes} scenes), T = 8 MC passes unless a row says otherwise, "
        f"{args.pixels} labelled pixels a frame, pooled; gain against {ref[0]} view(s) at "
        f"{ref[1]} phase(s), T = {ref[2]}, with a 95 % "
        f"bootstrap interval over {args.by}s "
        f"({args.boot} resamples, paired). Shifts: phases of the logit grid, half a cell "
        f"({model.grid_stride // 2} px) apart.",
        "",
        f"| views | shifts | MC passes | AUROC of P(safe) | gain over {_name(ref)} |",
        "|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        gain = f"{r['gain']:+.4f} [{r['gain_lo']:+.4f}, {r['gain_hi']:+.4f}]"
        gain = "" if (r["views"], r["shifts"], r["samples"]) == ref else gain
        lines.append(
            f"| {r['views']} | {r['shifts']} | {r['samples']} | {r['auroc']:.4f} | {gain} |"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, ("\n".join(lines) + "\n").encode())
    write_atomic(out.with_suffix(".json"), json.dumps(
        {"checkpoint": args.checkpoint, "val": args.val, "frames": k, "scenes": n_scenes,
         "by": args.by, "mode": args.mode, "against": list(ref), "rows": rows}, indent=2
    ).encode())  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

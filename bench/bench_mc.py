"""Benchmark MC-dropout inference: prefix reuse + batched samples against T full passes.

    python bench/bench_mc.py [--samples 8] [--repeats 3] [--sizes 256 512 1024]
                             [--head official|hires] [--high-depth N] [--views 1 8]
                             [--shifts 1 4] [--condition sun,up]

For each square image size it prints the median wall time (ms) of :func:`mc_predict` (the
deterministic prefix once, the T stochastic remainders stacked along the batch, channels_last
where it pays, batch norm folded into the convs) and of :func:`mc_predict_plain` (T full
forward passes of the model as trained), and their ratio. The two
are timed alternately so that machine load affects both alike. With ``--views``, one row per
size and number of dihedral views the T passes are spread over (``perception.mc.DIHEDRAL``);
``plain`` is then always the paper's T full passes of one view, the cost to beat. With
``--shifts``, likewise for every number of logit-grid phases (a row per views x shifts where
``views * shifts <= T``). ``--condition`` times a model conditioned on those per-frame values
(``perception.condition``: constant planes after the image; the views turn the sun's and
gravity's planes with the image), to set beside the same rows without it.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from perception import BICNet, mc_predict, mc_predict_plain
from perception.condition import check_condition, conditioned, plane_count


def main() -> None:
    """Run the benchmark and print a table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    ap.add_argument("--head", choices=("official", "hires"), default="official")
    ap.add_argument("--high-depth", type=int, default=0, help="extra 1/4 high-branch convs")
    ap.add_argument("--views", type=int, nargs="+", default=[1], choices=(1, 2, 4, 8),
                    help="dihedral views of mc_predict, one row each")  # fmt: skip
    ap.add_argument("--shifts", type=int, nargs="+", default=[1], choices=(1, 2, 4),
                    help="logit-grid phases of mc_predict, one row each")  # fmt: skip
    ap.add_argument("--condition", default="", help="comma-separated condition names")
    args = ap.parse_args()
    names = check_condition([c for c in args.condition.split(",") if c])
    combos = [(v, p) for v in args.views for p in args.shifts if v * p <= args.samples]

    torch.manual_seed(0)
    model = BICNet(num_classes=2, in_channels=1 + plane_count(names), head=args.head,
                   high_depth=args.high_depth, condition=names)  # fmt: skip
    model = model.eval()
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, T = {args.samples}, "
          f"head {args.head}, high_depth {args.high_depth}, "
          f"condition {','.join(names) or 'none'}")  # fmt: skip
    print(f"{'size':>6} {'views':>6} {'shifts':>6} {'fast ms':>10} {'plain ms':>10} "
          f"{'speed-up':>9}")  # fmt: skip
    for size in args.sizes:
        img = rng.integers(0, 256, size=(size, size), dtype=np.uint8)
        if names:
            img = conditioned(img, rng.random(plane_count(names)))
        fns = {f"fast{v}:{p}": (mc_predict, v, p) for v, p in combos}
        fns["plain"] = (mc_predict_plain, 1, 1)
        for fn, v, p in fns.values():  # warm-up
            fn(model, img, args.samples, seed=0, views=v, shifts=p)
        times: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(args.repeats):
            for name, (fn, v, p) in fns.items():
                t0 = time.perf_counter()
                fn(model, img, args.samples, seed=0, views=v, shifts=p)
                times[name].append(time.perf_counter() - t0)
        plain = statistics.median(times["plain"]) * 1e3
        for v, p in combos:
            fast = statistics.median(times[f"fast{v}:{p}"]) * 1e3
            print(f"{size:>6} {v:>6} {p:>6} {fast:>10.1f} {plain:>10.1f} {plain / fast:>8.2f}x",
                  flush=True)  # fmt: skip


if __name__ == "__main__":
    main()

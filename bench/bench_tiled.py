"""Benchmark the replay store's perception: tiled MC dropout against one pass over a level view.

    python bench/bench_tiled.py [--samples 8] [--repeats 3] [--sizes 544 672 896] [--threads 1]

For each square level-view side it prints the number of 256 px tiles
(:func:`perception.mc.tile_origins`, every 128 px, one tile centred), the median wall time (ms)
of :func:`perception.mc.mc_predict_tiled` and of one :func:`perception.mc_predict` pass over
the whole image, and their ratio: what format 4 of the replay store pays for a view's context.
Timed alternately on ``--threads`` torch threads (the store's workers use 1).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from perception import BICNet, mc_predict
from perception.mc import mc_predict_tiled, tile_origins

WINDOW = 256


def main() -> None:
    """Run the benchmark and print a table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[544, 672, 896])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = BICNet(num_classes=2, in_channels=1).eval()
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, T = {args.samples}")
    print(f"{'size':>6} {'tiles':>6} {'tiled ms':>10} {'one pass ms':>12} {'ratio':>7}")
    for size in args.sizes:
        img = rng.integers(0, 256, size=(size, size), dtype=np.uint8)
        n = len(tile_origins(size, WINDOW, WINDOW // 2, True)) ** 2
        fns = {
            "tiled": lambda im=img: mc_predict_tiled(
                model, im, WINDOW, samples=args.samples, seed=0
            ),
            "one": lambda im=img: mc_predict(model, im, samples=args.samples, seed=0),
        }
        for fn in fns.values():  # warm-up
            fn()
        times: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(args.repeats):
            for k, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                times[k].append(1e3 * (time.perf_counter() - t0))
        tiled, one = statistics.median(times["tiled"]), statistics.median(times["one"])
        print(f"{size:>6} {n:>6} {tiled:>10.0f} {one:>12.0f} {tiled / one:>7.2f}")


if __name__ == "__main__":
    main()

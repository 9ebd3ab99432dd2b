"""Benchmark hd_gym.terrain.generate: every site at 512 x 512 and 1024 x 1024 cells of 5 cm.

Prints the median wall time of a few repeats (after one warm-up call per size, which
absorbs numba compilation or cache loading and the gravity model's first evaluation).
``--cobbles RELIEF`` adds a column timing the same calls with the cobble pavement on
(``cobble_relief_m`` RELIEF, its other settings the defaults), so its cost is read beside the
presets'. Run: ``python bench/bench_terrain.py [--repeats N] [--cobbles 0.05]``. No assertions.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from hd_gym.terrain import SITES, generate

RESOLUTION_M = 0.05
SIZES = (512, 1024)


def time_generate(site: str, cells: int, repeats: int, **overrides: float) -> tuple[float, int]:
    """Median seconds of ``repeats`` calls and the boulder count of the last one."""
    times = []
    n_boulders = 0
    for seed in range(repeats):
        t0 = time.perf_counter()
        dem = generate(
            site, seed, extent_m=cells * RESOLUTION_M, resolution_m=RESOLUTION_M, **overrides
        )
        times.append(time.perf_counter() - t0)
        n_boulders = int(dem.meta["n_boulders"])
    return statistics.median(times), n_boulders


def main() -> None:
    """Run the benchmark and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per case")
    parser.add_argument(
        "--cobbles",
        type=float,
        default=0.0,
        metavar="RELIEF",
        help="also time the calls with cobble_relief_m RELIEF (metres; default 0: not timed)",
    )
    args = parser.parse_args()
    t0 = time.perf_counter()
    for cells in SIZES:  # warm-up
        generate("osprey", 999, extent_m=cells * RESOLUTION_M, resolution_m=RESOLUTION_M)
    print(f"warm-up (compile/cache load + gravity): {time.perf_counter() - t0:.2f} s")
    print(f"cpus: {os.cpu_count()}, repeats: {args.repeats}, resolution: {RESOLUTION_M} m")
    header = f"{'site':<12} {'grid':>10} {'extent m':>9} {'median s':>9} {'boulders':>9}"
    if args.cobbles > 0:
        header += f" {'cobbles s':>10} {'ratio':>6}"
    print(header)
    print("-" * len(header))
    for cells in SIZES:
        for site in SITES:
            med, nb = time_generate(site, cells, args.repeats)
            grid = f"{cells}x{cells}"
            row = f"{site:<12} {grid:>10} {cells * RESOLUTION_M:>9.1f} {med:>9.3f} {nb:>9d}"
            if args.cobbles > 0:
                cob, _ = time_generate(site, cells, args.repeats, cobble_relief_m=args.cobbles)
                row += f" {cob:>10.3f} {cob / med:>6.2f}"
            print(row)


if __name__ == "__main__":
    main()

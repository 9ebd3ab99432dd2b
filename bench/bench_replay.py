"""Benchmark the replay path: ReplaySource.view() calls/s, full env episodes/s and RSS.

    python bench/bench_replay.py [--store DIR] [--seconds 3] [--repeats 5]

Without ``--store`` a store of the env defaults (51.2 m at 5 cm, 256 px views, 3 levels,
T = 8) with one scene per site is precomputed into ``bench/.replay_store/<format>``
first (minutes, once).
Full episodes run through ``gym.make("BennuHD-v0")`` with ``source="replay"`` and random
actions, every descent step included; the figure is env steps per second, median of the
repeats. RSS is read from /proc/self/status after the runs (VmRSS now, VmHWM peak).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

STORE_DIR = Path(__file__).resolve().parent / ".replay_store"  # one store per format


def rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process in MiB."""
    now = peak = float("nan")
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            now = int(line.split()[1]) / 1024
        elif line.startswith("VmHWM:"):
            peak = int(line.split()[1]) / 1024
    return now, peak


def bench_views(store: Path, config: dict, seconds: float, repeats: int) -> tuple[float, float]:
    """Median view() calls per wall second and per CPU second (random scenes, levels, centres)."""
    from hd_gym.envs.replay import ReplaySource

    src = ReplaySource(store, config=config)
    rng = np.random.default_rng(0)
    d = int(config["descent_steps"])
    reach = float(config["divert_budget_m"])
    rates, cpu_rates = [], []
    for _ in range(repeats):
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - t0 < seconds:
            ep = src.new_scene(rng)
            c = ep.start_xy
            for level in range(d):
                src.view(level, c, rng)
                c = ep.start_xy + rng.uniform(-reach, reach, 2) / np.sqrt(2)
                n += 1
        rates.append(n / (time.perf_counter() - t0))
        cpu_rates.append(n / (time.process_time() - c0))
    src.close()
    return statistics.median(rates), statistics.median(cpu_rates)


def bench_env(
    store: Path, config: dict, seconds: float, repeats: int
) -> tuple[float, float, float]:
    """Median env steps per wall second, per CPU second, and episodes per wall second."""
    import gymnasium as gym

    import hd_gym  # noqa: F401 - registers BennuHD-v0

    cfg = {**config, "source": "replay", "replay_dir": str(store)}
    env = gym.make("BennuHD-v0", config=cfg)
    env.reset(seed=0)
    env.action_space.seed(0)
    steps_rates, cpu_rates, ep_rates = [], [], []
    for _ in range(repeats):
        steps = episodes = 0
        t0, c0 = time.perf_counter(), time.process_time()
        while time.perf_counter() - t0 < seconds:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            steps += 1
            if term or trunc:
                episodes += 1
                env.reset()
        dt = time.perf_counter() - t0
        steps_rates.append(steps / dt)
        cpu_rates.append(steps / (time.process_time() - c0))
        ep_rates.append(episodes / dt)
    env.close()
    return statistics.median(steps_rates), statistics.median(cpu_rates), statistics.median(ep_rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--seconds", type=float, default=3.0, help="per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from hd_gym.envs.config import make_config

    store = args.store
    if store is None:
        from hd_gym.envs.precompute import FORMAT, precompute

        store = STORE_DIR / FORMAT
        # in another process, so that torch and the renderer do not count in this one's RSS
        ctx = multiprocessing.get_context("spawn")
        job = ctx.Process(target=precompute, args=(store,),
                          kwargs=dict(sites=["nightingale", "kingfisher", "osprey", "sandpiper"],
                                      scenes_per_site=1, seed=0, config=make_config()))  # fmt: skip
        job.start()
        job.join()
        if job.exitcode != 0:
            sys.exit(f"precomputing the benchmark store {store} failed (exit {job.exitcode})")
    import json

    manifest = json.loads((store / "manifest.json").read_text())
    c = manifest["config"]
    config = make_config(image_size=c["image_size"], obs_size=c["obs_size"],
                         grid_size=c["grid_size"], descent_steps=c["descent_steps"],
                         gsd_schedule=tuple(c["gsd_schedule"]), hazard_mode=c["hazard_mode"],
                         camera=c["camera"], renderer=c["renderer"], extent_m=c["extent_m"],
                         resolution_m=c["resolution_m"], start_jitter_m=c["start_jitter_m"],
                         divert_budget_m=c["divert_budget_m"], mc_samples=c["mc_samples"],
                         sun_incidence_deg=tuple(c["sun_incidence_deg"]),
                         sites=tuple(manifest["arguments"]["sites"]))  # fmt: skip
    size_mb = sum(p.stat().st_size for p in (store / "scenes").rglob("*") if p.is_file()) / 2**20
    print(
        f"store {store}: {manifest['scene_count']} scenes, {size_mb:.0f} MiB, "
        f"S = {c['image_size']}, D = {c['descent_steps']}"
    )
    v, v_cpu = bench_views(store, config, args.seconds, args.repeats)
    print(
        f"ReplaySource.view(): {v:,.0f} calls/s wall, {v_cpu:,.0f} per CPU second "
        f"(median of {args.repeats}; load average {os.getloadavg()[0]:.1f})"
    )
    now, peak = rss_mb()
    print(f"RSS after views: {now:.0f} MiB (peak {peak:.0f} MiB)")
    steps, steps_cpu, eps = bench_env(store, config, args.seconds, args.repeats)
    print(
        f"gym.make('BennuHD-v0', source='replay'): {steps:,.0f} env steps/s wall, "
        f"{steps_cpu:,.0f} per CPU second, {eps:,.0f} full episodes/s (median of "
        f"{args.repeats}; load average {os.getloadavg()[0]:.1f})"
    )
    now, peak = rss_mb()
    print(
        f"RSS after episodes: {now:.0f} MiB (peak {peak:.0f} MiB); torch imported: "
        f"{'torch' in sys.modules}"
    )


if __name__ == "__main__":
    main()

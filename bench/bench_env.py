"""Benchmark BennuHD-v0 on the live path: per-step seconds with a breakdown, and memory.

    python bench/bench_env.py [--episodes 3] [--image-size 256] [--mc-samples 8]
                              [--torch-threads N] [--device cpu]

Prints the median reset (scene + ALHAT, then the first view) and the median step (render +
perception of the next view; the touchdown step renders nothing and is reported apart), the
steps per second and the process's peak resident memory (resource.getrusage).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--mc-samples", type=int, default=8)
    ap.add_argument("--torch-threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import gymnasium as gym

    import hd_gym  # noqa: F401 - registers the envs

    env = gym.make("BennuHD-v0", image_size=args.image_size, mc_samples=args.mc_samples,
                   torch_threads=args.torch_threads, device=args.device)  # fmt: skip
    base = env.unwrapped
    t0 = time.perf_counter()
    env.reset(seed=args.seed)  # warm-up: imports, model load, GL context, numba caches
    warm = time.perf_counter() - t0
    resets, scenes, steps, renders, percs, touchdowns = [], [], [], [], [], []
    for ep in range(args.episodes):
        t0 = time.perf_counter()
        env.reset(seed=args.seed + 1 + ep)
        resets.append(time.perf_counter() - t0)
        scenes.append(base.source.timings.scene_s)
        done = False
        while not done:
            mask = base.action_masks()
            a = int(np.flatnonzero(mask)[len(np.flatnonzero(mask)) // 2])
            t0 = time.perf_counter()
            _, _, term, trunc, _ = env.step(a)
            dt = time.perf_counter() - t0
            done = term or trunc
            if done:
                touchdowns.append(dt)
            else:
                steps.append(dt)
                renders.append(base.source.timings.render_s)
                percs.append(base.source.timings.perception_s)
    env.close()
    med = statistics.median
    decisions = steps + touchdowns
    per_decision = (sum(resets) + sum(decisions)) / len(decisions)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    import torch

    print(f"BennuHD-v0 live path: image {args.image_size}, {args.mc_samples} MC samples, "
          f"device {args.device}, torch threads {torch.get_num_threads()}, "
          f"{args.episodes} episodes")  # fmt: skip
    print(f"  first reset (warm-up, incl. model load)  {warm:8.3f} s")
    print(f"  reset                       median {med(resets):8.3f} s")
    print(f"    scene + ALHAT             median {med(scenes):8.3f} s")
    print(f"  step (divert + next view)   median {med(steps):8.3f} s")
    print(f"    render                    median {med(renders):8.3f} s")
    print(f"    perception (MC dropout)   median {med(percs):8.3f} s")
    print(f"  touchdown step              median {med(touchdowns):8.3f} s")
    print(f"  steps/s (view steps)               {1.0 / med(steps):8.3f}")
    print(f"  s per decision incl. resets        {per_decision:8.3f}")
    print(f"  peak resident memory               {rss_mb:8.1f} MB")


if __name__ == "__main__":
    main()

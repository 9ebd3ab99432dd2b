"""Benchmark the agents' hot paths: one selector decision and one policy forward pass.

    python bench/bench_agents.py [--obs-size 64] [--grid-size 16] [--image-size 256] [--repeats 200]

Prints the median time per decision (ms) of each selector on a synthetic observation of the
default env's shape (the oracle including the expected safety of all 256 actions on a
1024 x 1024 truth map), of a batch of 8, and of the
PPO features extractor + policy forward pass (CPU) for batches of 1 and 64.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from agents.selectors import (
    GreedySelector,
    NadirSelector,
    OracleSelector,
    RandomSelector,
    batch_observations,
    state_fields,
)


class _TruthEnv:
    """Just enough env for the oracle: a config and every action's expected safety, computed
    like the env's (a 1024 x 1024 truth map, the default 0.3 m dispersion)."""

    def __init__(self, grid_size: int, image_size: int) -> None:
        from hd_gym.envs.truth import TruthMap

        rng = np.random.default_rng(1)
        self.truth = TruthMap(rng.random((1024, 1024)) < 0.5, np.ones((1024, 1024), bool),
                              -25.6, -25.6, 0.05)  # fmt: skip
        self.targets = rng.uniform(-10, 10, (grid_size * grid_size, 2))
        self.config = {"grid_size": grid_size, "image_size": image_size, "nav_sigma_m": 0.3}

    def action_expected_safety(self) -> np.ndarray:
        return self.truth.expected_safety(self.targets, self.config["nav_sigma_m"])

    def action_masks(self) -> np.ndarray:
        g = self.config["grid_size"]
        return np.ones(g * g, bool)


def _obs(rng: np.random.Generator, size: int) -> dict[str, np.ndarray]:
    values = {"altitude_m": 20.0, "gsd_m": 0.07, "steps_left": 2, "divert_budget_left_m": 10.0,
              "sun_incidence_deg": 45.0, "viewing_angle_deg": 0.0, "visibility_ratio": 0.9,
              "entropy_threshold": 0.3}  # fmt: skip
    return {
        "image": rng.integers(0, 256, (1, size, size), dtype=np.uint8),
        "safety": rng.integers(0, 256, (1, size, size), dtype=np.uint8),
        "entropy": rng.integers(0, 256, (1, size, size), dtype=np.uint8),
        "state": np.array([values[f] for f in state_fields()], np.float32),
    }


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    """Run the benchmark and print a table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obs-size", type=int, default=64)
    ap.add_argument("--grid-size", type=int, default=16)
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    g, s, img = args.grid_size, args.obs_size, args.image_size
    obs = _obs(rng, s)
    batch = batch_observations([_obs(rng, s) for _ in range(8)])
    kw = {"grid_size": g, "image_size": img, "nav_sigma_m": 0.3}
    selectors = {
        "random": RandomSelector(seed=0, **kw),
        "nadir": NadirSelector(**kw),
        "greedy": GreedySelector(use_uncertainty=False, **kw),
        "greedy-uncertainty": GreedySelector(use_uncertainty=True, **kw),
        "greedy-mean": GreedySelector(use_uncertainty=True, footprint="mean", **kw),
        "oracle": OracleSelector(env=_TruthEnv(g, img), **kw),
    }
    print(f"obs {s} x {s}, grid {g} x {g}, image {img} px; median of {args.repeats}")
    print(f"{'agent':>20} {'1 obs ms':>10} {'8 obs ms':>10}")
    for name, sel in selectors.items():
        one = _median_ms(lambda sel=sel: sel.predict(obs), args.repeats)
        if name == "oracle":
            eight = math.nan  # one env: one set of expected safeties per decision
        else:
            eight = _median_ms(lambda sel=sel: sel.predict(batch), max(args.repeats // 4, 5))
        print(f"{name:>20} {one:>10.3f} {eight:>10.3f}")
    try:
        import gymnasium as gym
        import torch
        from stable_baselines3 import PPO
    except ImportError:
        print("stable-baselines3 not installed: policy forward pass not timed")
        return
    from agents.policy import policy_kwargs

    box = gym.spaces.Box(0, 255, (1, s, s), np.uint8)
    space = gym.spaces.Dict({"image": box, "safety": box, "entropy": box,
                             "state": gym.spaces.Box(0, 1e4, (len(state_fields()),),
                                                     np.float32)})  # fmt: skip

    class _Spaces(gym.Env):
        observation_space = space
        action_space = gym.spaces.Discrete(g * g)

    torch.set_num_threads(max(torch.get_num_threads(), 1))
    for kind in ("cells", "cnn"):  # the default per-cell scorer, then the dense-head CNN
        kw = policy_kwargs(cnn_size=min(s, 64), kind=kind, grid_size=g)
        model = PPO("MultiInputPolicy", _Spaces(), policy_kwargs=kw, n_steps=8, batch_size=8,
                    device="cpu")  # fmt: skip
        print(
            f"\nPPO policy '{kind}' ({sum(p.numel() for p in model.policy.parameters()):,} "
            f"parameters, {torch.get_num_threads()} threads)"
        )
        for n in (1, 64):
            b = batch_observations([_obs(rng, s) for _ in range(n)])
            ms = _median_ms(lambda b=b, m=model: m.predict(b, deterministic=True),
                            max(args.repeats // 4, 5))  # fmt: skip
            print(f"{'predict, batch ' + str(n):>20} {ms:>10.3f} ms")


if __name__ == "__main__":
    main()

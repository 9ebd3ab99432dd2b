"""Quick start: one BennuHD-v0 descent flown by the uncertainty-screened greedy selector.

    python examples/quickstart.py --out quickstart.png          # default env (256 px views)
    python examples/quickstart.py --quick --out quickstart.png  # a tiny env, seconds

Prints the touchdown outcome and writes the rendered frames of the episode (one per
decision, then the touchdown with the ground truth) side by side as a PNG.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

import hd_gym  # noqa: F401 - registers BennuHD-v0
from agents import make_agent
from hd_gym import viz
from hd_gym.envs.config import QUICK_CONFIG


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("quickstart.png"))
    ap.add_argument("--site", default="sandpiper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--agent", default="greedy-uncertainty")
    ap.add_argument("--quick", action="store_true", help="tiny env config (for tests)")
    args = ap.parse_args()

    config = dict(QUICK_CONFIG) if args.quick else {}
    env = gym.make("BennuHD-v0", render_mode="rgb_array", sites=(args.site,), **config)
    agent = make_agent(args.agent, env=env)

    obs, info = env.reset(seed=args.seed)
    frames = [env.render()]
    total, done = 0.0, False
    while not done:
        action, _ = agent.predict(obs, deterministic=True,
                                  action_masks=env.unwrapped.action_masks())  # fmt: skip
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        frames.append(env.render())
        done = terminated or truncated
    env.close()

    outcome = "safe" if info.get("landed_safe") else "UNSAFE"
    print(
        f"{args.agent} on {info['site']} (scene {info['scene_seed']}): landed {outcome} at "
        f"{np.round(info['touchdown_xy'], 2).tolist()} m, return {total:.3f}, "
        f"called safe {info.get('called_safe')}, false safe {info.get('false_safe')}"
    )
    gap = np.zeros((frames[0].shape[0], 6, 3), np.uint8)
    strip = np.hstack([x for f in frames for x in (f, gap)][:-1])
    print(f"wrote {viz.save_png(args.out, strip)}")


if __name__ == "__main__":
    main()

"""Evaluate target selectors (and trained policies) on the held-out site: the benchmark.

    python examples/evaluate_agents.py --episodes 200 --out runs/eval \
        --agents random,nadir,greedy,greedy-uncertainty,oracle,ppo:runs/ppo/best_model.zip
    python examples/evaluate_agents.py --quick --out /tmp/eval    # tiny env, seconds

Writes ``benchmark.json``, ``benchmark.md`` and ``examples.png`` into ``--out`` and prints
the Markdown table. The same as ``bennu-hd benchmark``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.benchmark import (
    markdown,
    run_benchmark,
    write_examples_png,
    write_json,
    write_markdown,
)
from agents.registry import parse_agent_list
from hd_gym.envs.config import QUICK_CONFIG


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/eval"))
    ap.add_argument("--agents", default="random,nadir,greedy,greedy-uncertainty,oracle")
    ap.add_argument("--split", default="test", choices=("train", "validation", "test"))
    ap.add_argument("--scenes", type=int, default=None, help="scenes per site")
    ap.add_argument("--episodes-per-scene", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--replay-dir", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="tiny env, 1 episode (for tests)")
    args = ap.parse_args()

    env_kwargs: dict = {}
    if args.replay_dir is not None:
        env_kwargs.update(source="replay", replay_dir=str(args.replay_dir))
    agents = parse_agent_list(args.agents)
    if args.quick:
        env_kwargs.update(QUICK_CONFIG)
        args.scenes, args.episodes_per_scene = 1, 1
        agents = [a for a in agents if a in ("nadir", "greedy-uncertainty", "oracle")] or agents
    res = run_benchmark(agents, split=args.split, scenes=args.scenes,
                        episodes_per_scene=args.episodes_per_scene, seed=args.seed,
                        env_kwargs=env_kwargs, examples=1)  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(res, args.out / "benchmark.json")
    write_markdown(res, args.out / "benchmark.md")
    write_examples_png(res, args.out / "examples.png")
    print(markdown(res), end="")
    print(f"wrote {args.out}/benchmark.json, benchmark.md, examples.png")


if __name__ == "__main__":
    main()

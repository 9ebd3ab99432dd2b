"""The agents' ``bennu-hd`` subcommands: ``train-policy`` and ``benchmark``.

``hd_gym.cli`` calls :func:`add_parsers` on its subparsers. Both commands accept
``--replay-dir DIR`` (the fast replay source from ``bennu-hd precompute``) and any env config
key as ``--env KEY=VALUE`` (repeatable; VALUE a Python literal, e.g. ``--env grid_size=8``
``--env "gsd_schedule=(0.1, 0.05)"``). Heavy imports happen inside the commands.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from hd_gym.cliutil import env_kv, site_choice
from hd_gym.protocol import DEFAULT_SPLITS, SPLIT_NAMES

__all__ = ["add_parsers", "cmd_benchmark", "cmd_train_policy", "env_overrides"]


def _sites(text: str) -> tuple[str, ...]:
    return tuple(site_choice(s) for s in text.split(",") if s.strip())


def env_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The env config from ``--env KEY=VALUE`` pairs and ``--replay-dir``."""
    cfg: dict[str, Any] = dict(args.env or [])
    if getattr(args, "replay_dir", None):
        cfg["source"] = "replay"
        cfg["replay_dir"] = str(args.replay_dir)
    return cfg


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--replay-dir", type=Path, default=None,
                   help="replay store from `bennu-hd precompute` (source='replay')")  # fmt: skip
    p.add_argument("--env", type=env_kv, action="append", metavar="KEY=VALUE",
                   help="env config override (repeatable), e.g. --env grid_size=8")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def cmd_train_policy(args: argparse.Namespace) -> int:
    """``bennu-hd train-policy``: train PPO / MaskablePPO, print where the models are."""
    from agents.train import train_policy

    cfg = env_overrides(args)
    if cfg.get("source", "render") != "replay":
        print("train-policy: no --replay-dir: the live source renders every view (slow); "
              "precompute a store with `bennu-hd precompute`", file=sys.stderr)  # fmt: skip
    train_kw = {**cfg, "sites": args.train_sites}
    eval_kw = {**cfg, "sites": (args.eval_site,)}
    if args.eval_replay_dir is not None:  # the validation split's own store
        eval_kw.update(source="replay", replay_dir=str(args.eval_replay_dir))
    if args.algo == "rllib-ppo":
        from agents.rllib import train_rllib

        if (args.policy != "cells" or args.warm_start is not None or args.separate_value
                or args.prior is not None or args.perception_shift is not None
                or args.residual_bound is not None):  # fmt: skip
            raise ValueError("rllib-ppo trains the cells policy (shared value features) without "
                             "a warm start, a prior or a perception shift")  # fmt: skip
        rl = train_rllib(
            steps=args.steps,
            out=args.out,
            seed=args.seed,
            env_kwargs=train_kw,
            eval_env_kwargs=eval_kw,
            ray_address=args.ray,
            env_runners=args.envs,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            net_kwargs={"state_conditioning": True} if args.state_conditioning else None,
            progress=not args.no_progress,
        )
        print(json.dumps(asdict(rl), indent=2))
        return 0
    if args.ray is not None:
        raise ValueError("--ray trains with RLlib: use it with --algo rllib-ppo")
    res = train_policy(
        algo=args.algo,
        steps=args.steps,
        envs=args.envs,
        out=args.out,
        seed=args.seed,
        env_kwargs=train_kw,
        eval_env_kwargs=eval_kw,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        checkpoint_freq=args.checkpoint_freq,
        device=args.device,
        progress=not args.no_progress,
        cnn_size=args.cnn_size,
        policy=args.policy,
        warm_start=args.warm_start,
        warm_start_steps=args.warm_start_steps,
        extractor_kwargs={"state_conditioning": True} if args.state_conditioning else None,
        separate_value=args.separate_value,
        prior=args.prior,
        residual_bound=args.residual_bound,
        perception_shift=args.perception_shift,
    )
    print(json.dumps(asdict(res), indent=2))
    return 0


def cmd_benchmark(args: argparse.Namespace) -> int:
    """``bennu-hd benchmark``: run the agents on one site, print and write the reports."""
    from agents.benchmark import (
        markdown,
        run_benchmark,
        write_examples_png,
        write_forest_png,
        write_json,
        write_markdown,
    )
    from agents.registry import parse_agent_list

    names = parse_agent_list(args.agents)
    res = run_benchmark(
        names,
        split=args.split,
        scenes=args.scenes,
        episodes_per_scene=args.episodes_per_scene,
        seed=args.seed,
        env_kwargs=env_overrides(args),
        reference=args.reference,
        examples=args.examples if args.png else 0,
        progress=not args.no_progress,
    )
    if args.json:
        write_json(res, args.json)
    if args.md:
        write_markdown(res, args.md)
    if args.png:
        write_examples_png(res, args.png)
    if args.forest:
        write_forest_png(res, args.forest)
    print(markdown(res), end="")
    return 0


def demo_episodes(
    out: Path,
    *,
    agents: str = "nadir,greedy,greedy-uncertainty",
    site: str = "sandpiper",
    episodes: int = 4,
    seed: int = 0,
    env: dict[str, Any] | None = None,
    progress: bool = True,
) -> Path:
    """The demo's main part: ``episodes`` live BennuHD-v0 descents per agent on the defaults.

    One episode on each of the first ``episodes`` scene draws of ``site`` (the test split's
    seed), the same for every agent; writes ``episodes.md`` / ``episodes.json`` (the benchmark's
    summary table) and ``episodes.png`` (the first episode of every agent) into ``out``;
    returns the PNG's path.
    """
    from agents.benchmark import markdown, run_benchmark, write_examples_png, write_json
    from agents.registry import parse_agent_list
    from hd_gym.protocol import Split

    demo = Split("demo", (site,), DEFAULT_SPLITS["test"].seed)
    res = run_benchmark(parse_agent_list(agents), split=demo, scenes=episodes,
                        episodes_per_scene=1, seed=seed, env_kwargs=env or {}, examples=1,
                        progress=progress)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(res)
    (out / "episodes.md").write_text(text)
    write_json(res, out / "episodes.json")
    png = write_examples_png(res, out / "episodes.png")
    print(text, end="")
    return png if png is not None else out / "episodes.png"


def add_parsers(subparsers: Any) -> None:
    """Add ``train-policy`` and ``benchmark`` to a ``bennu-hd`` subparsers object."""
    p = subparsers.add_parser("train-policy", help="train a PPO landing policy on BennuHD-v0",
                              description="Train PPO (or MaskablePPO, needs sb3-contrib) on "
                              "the training sites, evaluating on a held-out site.")  # fmt: skip
    p.add_argument(
        "--algo",
        choices=("ppo", "maskable-ppo", "rllib-ppo"),
        default="maskable-ppo",
        help="MaskablePPO (sb3-contrib, uses action_masks()), plain PPO, or RLlib's PPO with "
        "the same masking (the [ray] extra)",
    )
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="rllib-ppo: roll out on a Ray cluster at ADDRESS (a local Ray without "
                   "it); --envs is then the number of env runners")  # fmt: skip
    p.add_argument("--steps", type=int, default=200_000, help="total env steps")
    p.add_argument("--envs", type=int, default=4, help="parallel env processes")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument(
        "--train-sites",
        type=_sites,
        default=("nightingale", "kingfisher"),
        help="comma-separated training sites (the protocol's train split)",
    )
    p.add_argument("--eval-site", type=site_choice,
                   default=DEFAULT_SPLITS["validation"].sites[0],
                   help="validation site that checkpoints are chosen on (never the test "
                   "site, sandpiper)")  # fmt: skip
    p.add_argument("--eval-replay-dir", type=Path, default=None,
                   help="replay store of the evaluation site (default: --replay-dir), e.g. "
                   "one from `bennu-hd precompute --split validation`")  # fmt: skip
    p.add_argument("--eval-freq", type=int, default=10_000, help="env steps between evals")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--checkpoint-freq", type=int, default=50_000, help="env steps, 0 = off")
    p.add_argument("--device", default="auto", help="torch device: auto, cpu, cuda")
    p.add_argument("--cnn-size", type=int, default=64, help="map side fed to the CNN")
    p.add_argument(
        "--policy",
        choices=("cells", "cnn"),
        default="cells",
        help="cells: fully convolutional cell scores; cnn: CNN + dense head",
    )
    p.add_argument(
        "--state-conditioning",
        action="store_true",
        help="cells policy: modulate the cell features by the state (FiLM)",
    )
    p.add_argument(
        "--separate-value",
        action="store_true",
        help="the value function gets its own features extractor (not shared with the policy)",
    )
    p.add_argument(
        "--prior",
        default=None,
        metavar="AGENT",
        help="cells policy: a residual on this heuristic's cell scores (e.g. greedy-mean), "
        "which it starts as",
    )
    p.add_argument(
        "--residual-bound",
        type=float,
        default=None,
        metavar="B",
        help="with --prior: bound the learnt residual to B logits (B tanh(r / B)), gain and "
        "action head fixed, so the policy only re-ranks the heuristic's near-ties",
    )
    p.add_argument(
        "--perception-shift",
        type=float,
        nargs=2,
        default=None,
        metavar=("T", "D"),
        help="training envs re-draw P(safe)'s calibration every episode: "
        "sigmoid(a logit P + b), log a ~ U(-T, T), b ~ U(-D, D)",
    )
    p.add_argument(
        "--warm-start",
        default=None,
        metavar="AGENT",
        help="imitate this agent first (e.g. greedy-uncertainty), then PPO",
    )
    p.add_argument(
        "--warm-start-steps",
        type=int,
        default=15_000,
        help="teacher decisions collected for the warm start",
    )
    _common(p)
    p.set_defaults(func=cmd_train_policy)

    p = subparsers.add_parser("benchmark", help="landing benchmark of target selectors",
                              description="Run agents on the same episodes of every scene of a "
                              "protocol split and report safe-landing rates with scene-bootstrap "
                              "intervals and paired differences (docs/benchmark.md).")  # fmt: skip
    p.add_argument("--agents", default="random,nadir,greedy,greedy-uncertainty,oracle",
                   help="comma-separated: random, nadir, greedy, greedy-uncertainty, "
                   "greedy-mean, expected-safety, lcb, oracle, ppo:PATH, "
                   "maskable-ppo:PATH, rllib-ppo:PATH, fitted:PATH")  # fmt: skip
    p.add_argument(
        "--split",
        default="test",
        choices=SPLIT_NAMES,
        help="protocol split (test = sandpiper: report only, never tune on it)",
    )
    p.add_argument("--scenes", type=int, default=None,
                   help="at most this many scenes per site (default: every stored scene; "
                   "50 per site live)")  # fmt: skip
    p.add_argument("--episodes-per-scene", type=int, default=3)
    p.add_argument(
        "--reference", default="greedy", help="agent the paired differences are taken against"
    )
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    p.add_argument(
        "--forest",
        type=Path,
        default=None,
        help="write the forest plot of the paired differences as PNG",
    )
    p.add_argument("--md", type=Path, default=None, help="write a Markdown report")
    p.add_argument("--png", type=Path, default=None, help="write example episodes as PNG")
    p.add_argument("--examples", type=int, default=2, help="example episodes per agent (PNG)")
    _common(p)
    p.set_defaults(func=cmd_benchmark)

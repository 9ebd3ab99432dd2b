"""Check the replay store against the live source on the same test episodes.

    python scripts/live_vs_replay.py --replay-dir runs/bench/test --scenes 50 \
        --replay-json docs/results/benchmark.json --out docs/results/live_vs_replay

Runs the benchmark on the first ``--scenes`` scenes of the test split, one episode per scene,
twice with the same episode seeds: live (render + BICNet every view) and on the replay store.
The two runs share scenes, start points and navigation errors, so they differ only by what the
agents see; per agent it reports the live and replay rates, the paired live - replay
difference with a scene-bootstrap interval, and the share of episodes whose outcome agrees.
Nadir never looks, so its outcomes must agree exactly. The full replay run (``--replay-json``,
written by ``bennu-hd benchmark --json``) gives the context: its rate and interval over all
scenes. Writes ``OUT.json`` and ``OUT.md``; ``--live-json`` reuses a live run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.benchmark import agreement, load_json, run_benchmark, write_json
from agents.registry import parse_agent_list


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replay-dir", type=Path, required=True)
    ap.add_argument(
        "--replay-json",
        type=Path,
        required=True,
        help="the full replay benchmark of the test split (bennu-hd benchmark --json)",
    )
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--agents", default="random,nadir,greedy,greedy-uncertainty,greedy-mean,oracle")
    ap.add_argument("--live-json", type=Path, default=None, help="reuse this live run")
    ap.add_argument("--out", type=Path, required=True, help="output path without suffix")
    args = ap.parse_args()
    names = parse_agent_list(args.agents)
    full = load_json(args.replay_json)
    if args.live_json is not None and args.live_json.exists():
        live = load_json(args.live_json)
    else:
        live = run_benchmark(names, split="test", scenes=args.scenes, episodes_per_scene=1,
                             env_kwargs={"torch_threads": 2}, examples=0)  # fmt: skip
        write_json(live, args.out.with_name(args.out.name + "_live.json"))
    replay = run_benchmark(list(live.summary), split="test", scenes=len(live.scenes),
                           episodes_per_scene=1, seed=live.seed,
                           env_kwargs={"source": "replay", "replay_dir": str(args.replay_dir)},
                           examples=0, progress=False)  # fmt: skip
    same = agreement(live, replay)
    context = agreement(live, full)
    rows = {}
    for name, a in same.items():
        lv = [r["landed_safe"] for r in live.records[name]]
        rp = [r["landed_safe"] for r in replay.records[name]]
        assert [r["seed"] for r in live.records[name]] == [r["seed"] for r in replay.records[name]]
        rows[name] = {**a, "outcome_agreement": float(np.mean(np.equal(lv, rp))),
                      "full_replay_rate": context[name]["b_rate"],
                      "full_replay_ci95": context[name]["b_rate_ci95"],
                      "live_inside_full_ci95": context[name]["a_inside_b_ci95"]}  # fmt: skip
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=2, sort_keys=True) + "\n")
    lines = [
        "# Live against replay on the same test episodes",
        "",
        f"{len(live.scenes)} Sandpiper test scenes, one episode each, the same episode seeds "
        "(scene, start point and navigation error) on both sources: live renders and runs "
        "BICNet (T = 8) for every view, replay cuts the views from the lean store. "
        "Differences are live - replay with a 95 % scene-bootstrap interval; the last columns "
        f"give the full replay benchmark ({len(full.scenes)} scenes x "
        f"{full.episodes_per_scene} episodes) for context.",
        "",
        "| agent | live % | replay % | live - replay (pp) | 95% CI | same outcome | full replay % "
        "| 95% CI | live inside? |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for name, a in rows.items():
        lo, hi = a["diff_ci95"]
        blo, bhi = a["full_replay_ci95"]
        lines.append(
            f"| {name} | {100 * a['a_rate']:.1f} | {100 * a['b_rate_same_scenes']:.1f} | "
            f"{100 * a['diff']:+.1f} | {100 * lo:+.1f} to {100 * hi:+.1f} | "
            f"{100 * a['outcome_agreement']:.0f} % | {100 * a['full_replay_rate']:.1f} | "
            f"{100 * blo:.1f}-{100 * bhi:.1f} | {'yes' if a['live_inside_full_ci95'] else 'NO'} |"
        )
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

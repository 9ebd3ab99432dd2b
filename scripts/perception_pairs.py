"""What a change of perception does to the landings: the same agents on the same scenes and
episodes, perceived by two checkpoints, paired by scene.

Reads two ``bennu-hd benchmark --json`` files of one split, with the same scenes and episode
seeds (stores rebuilt from the same split seeds, perceived by different checkpoints or looks).
For every agent in both: the safe-landing rate under each, and the paired difference B - A
with a 95 % bootstrap interval over scenes (the scene's mean difference over its episodes,
resampled by scene, as `bennu-hd benchmark` does within one run). Also the share of landings
aimed at targets that BICNet called safe with uncertainty (P > 0.5 and entropy under the
checkpoint's threshold), and how many of those landed safe. ``--sun-bins`` adds each agent's
safe-landing rate by the scene's sun incidence.

    python scripts/perception_pairs.py A.json B.json --names default,ocams --out pairs.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hd_gym.files import write_atomic


def _episodes(run: dict, agent: str) -> dict[tuple[str, int], dict[str, bool]]:
    rec = run["episode_records"][agent]
    keys = list(zip(rec["scene"], rec["seed"], strict=True))
    return {
        k: {"safe": bool(rec["landed_safe"][i]), "called": bool(rec["called_safe"][i])}
        for i, k in enumerate(keys)
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="benchmark JSON under perception A")
    ap.add_argument("b", type=Path, help="benchmark JSON under perception B")
    ap.add_argument("--names", default="A,B", help="labels of the two, comma-separated")
    ap.add_argument("--out", type=Path, required=True, help="Markdown table (a .json beside it)")
    ap.add_argument("--boot", type=int, default=10000, help="bootstrap replicates over scenes")
    ap.add_argument("--sun-bins", type=float, nargs="*", default=(), metavar="DEG",
                    help="inner sun-bin edges (deg), e.g. 50 70")  # fmt: skip
    args = ap.parse_args()
    na, nb = args.names.split(",")
    runs = [json.loads(p.read_text()) for p in (args.a, args.b)]
    if runs[0]["split"] != runs[1]["split"]:
        raise SystemExit(f"different splits: {runs[0]['split']} and {runs[1]['split']}")
    agents = [a for a in runs[0]["agent_order"] if a in runs[1]["episode_records"]]
    rng = np.random.default_rng(0)
    rows = []
    for agent in agents:
        ea, eb = _episodes(runs[0], agent), _episodes(runs[1], agent)
        if set(ea) != set(eb):
            raise SystemExit(f"{agent}: the two runs do not fly the same episodes")
        scenes = sorted({s for s, _ in ea})
        diff = np.array([np.mean([eb[k]["safe"] - ea[k]["safe"] for k in ea if k[0] == s])
                         for s in scenes])  # fmt: skip
        boot = diff[rng.integers(0, len(diff), (args.boot, len(diff)))].mean(1)
        called = [np.mean([e["called"] for e in x.values()]) for x in (ea, eb)]
        called_safe = [
            np.mean([e["safe"] for e in x.values() if e["called"]]) if any(
                e["called"] for e in x.values()) else float("nan")
            for x in (ea, eb)
        ]  # fmt: skip
        rows.append({
            "agent": agent, "episodes": len(ea), "scenes": len(scenes),
            na: 100 * np.mean([e["safe"] for e in ea.values()]),
            nb: 100 * np.mean([e["safe"] for e in eb.values()]),
            "diff": 100 * diff.mean(), "lo": 100 * np.percentile(boot, 2.5),
            "hi": 100 * np.percentile(boot, 97.5),
            "scenes_better": int((diff > 0).sum()), "scenes_worse": int((diff < 0).sum()),
            "called": [100 * c for c in called], "called_safe": [100 * c for c in called_safe],
        })  # fmt: skip
    split = runs[0]["split"]["name"]
    lines = [
        f"# Perception {nb} against {na}: the same agents, scenes and episodes ({split} split)",
        "",
        f"`python scripts/perception_pairs.py {args.a} {args.b} --names {args.names}"
        + (f" --sun-bins {' '.join(f'{v:g}' for v in args.sun_bins)}`" if args.sun_bins else "`"),
        "",
        f"{rows[0]['scenes']} scenes x {rows[0]['episodes'] // rows[0]['scenes']} episodes; "
        f"difference {nb} - {na} in points, 95 % bootstrap over scenes ({args.boot} replicates). "
        "Called: share of landings aimed at a target BICNet called safe with uncertainty "
        "(P > 0.5, entropy under the threshold); "
        "called, safe: how many of those landed safe.",
        "",
        f"| agent | {na} safe % | {nb} safe % | {nb} - {na} (pp) | 95 % CI | scenes better / "
        f"worse | called % {na} / {nb} | called, safe % {na} / {nb} |",
        "|---|---:|---:|---:|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['agent']} | {r[na]:.1f} | {r[nb]:.1f} | {r['diff']:+.1f} | "
            f"{r['lo']:+.1f} to {r['hi']:+.1f} | {r['scenes_better']} / {r['scenes_worse']} | "
            f"{r['called'][0]:.1f} / {r['called'][1]:.1f} | "
            f"{r['called_safe'][0]:.1f} / {r['called_safe'][1]:.1f} |"
        )
    if args.sun_bins:
        edges = [0.0, *args.sun_bins, 90.0]
        bins = list(zip(edges[:-1], edges[1:], strict=True))
        lines += ["", f"Safe landing % by the scene's sun incidence, {na} / {nb}:", "",
                  "| agent | " + " | ".join(f"sun {lo:g}-{hi:g} deg" for lo, hi in bins) + " |",
                  "|---|" + "---|" * len(bins)]  # fmt: skip
        for agent in agents:
            recs = [run["episode_records"][agent] for run in runs]
            sun = np.array(recs[0]["sun_incidence_deg"], dtype=float)  # same episodes in both
            safe = [np.array(r["landed_safe"], dtype=float) for r in recs]
            cells = []
            for lo, hi in bins:
                m = (sun >= lo) & (sun < hi)
                rates = [f"{100 * x[m].mean():.1f}" if m.any() else "-" for x in safe]
                cells.append(f"{rates[0]} / {rates[1]} (n={int(m.sum())})")
            lines.append(f"| {agent} | " + " | ".join(cells) + " |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, ("\n".join(lines) + "\n").encode())
    write_atomic(args.out.with_suffix(".json"), json.dumps(
        {"a": str(args.a), "b": str(args.b), "names": [na, nb], "rows": rows}, indent=2
    ).encode())  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

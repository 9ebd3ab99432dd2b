"""Where each agent's landings come from: the screened call at its target, split by split.

    python scripts/policy_evidence.py runs/validation_benchmark.json runs/policy_benchmark.json \
        --reference greedy-mean --md docs/results/policy_evidence.md

For every agent of every benchmark JSON (``bennu-hd benchmark --json``), over its episodes:
the safe-landing rate; the share of final targets that the paper's screened prediction calls
safe (``called_safe``: P > 0.5 and entropy under the threshold); the landing rate on called and
on uncalled targets; and against ``--reference``, the discordant episodes (the same episode
seed, one lands safe and the other not) and the per-scene differences, with a scene-bootstrap
interval. It reads only recorded outcomes: nothing is flown again.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.stats import paired_difference
from hd_gym.files import write_atomic


def _rate(x: np.ndarray) -> str:
    return f"{100 * x.mean():.1f}" if x.size else "-"


def rows_of(path: Path, reference: str) -> list[str]:
    """Markdown rows for one benchmark JSON."""
    d = json.loads(path.read_text())
    split = d.get("split", {}).get("name", "?")
    recs = d["episode_records"]
    ref = recs.get(reference)
    out = []
    for agent in d.get("agent_order", list(recs)):
        r = recs[agent]
        landed = np.asarray(r["landed_safe"], bool)
        called = np.asarray(r["called_safe"], bool)
        cells = [split, f"`{agent}`", str(landed.size), _rate(landed), _rate(called),
                 _rate(landed[called]), _rate(landed[~called])]  # fmt: skip
        if ref is not None and agent != reference:
            if r["seed"] != ref["seed"]:
                raise ValueError(f"{path}: {agent} and {reference} flew different episodes; "
                                 "rerun them in one `bennu-hd benchmark`")  # fmt: skip
            other = np.asarray(ref["landed_safe"], bool)
            win, loss = int(np.sum(landed & ~other)), int(np.sum(~landed & other))
            pd = paired_difference(r["scene"], landed.astype(float), other.astype(float),
                                   n_boot=10_000, seed=0)  # fmt: skip
            per_scene = {}
            for s, a, b in zip(r["scene"], landed, other, strict=True):
                per_scene.setdefault(s, []).append(float(a) - float(b))
            means = np.array([np.mean(v) for v in per_scene.values()])
            cells += [f"{win} / {loss}", f"{100 * pd.estimate:+.1f} [{100 * pd.lo:+.1f}, "
                      f"{100 * pd.hi:+.1f}]", f"{np.mean(means > 0):.2f} / "
                      f"{np.mean(means < 0):.2f}"]  # fmt: skip
        else:
            cells += ["(reference)" if agent == reference else "", "", ""]
        out.append("| " + " | ".join(cells) + " |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json", nargs="+", type=Path, help="benchmark JSON files")
    ap.add_argument("--reference", default="greedy-mean")
    ap.add_argument("--md", type=Path, default=None)
    args = ap.parse_args()
    lines = [
        "# Where the landings come from: the screened call at the target",
        "",
        "Called: the paper's screened prediction calls the final target safe (P > 0.5 and "
        "entropy under the checkpoint's threshold). Discordant: episodes (same seed) that this "
        f"agent lands safely and `{args.reference}` does not / the reverse. Scenes better / "
        "worse: the share of scenes where this agent's mean over the scene's episodes is above "
        "/ below the reference's. Interval: 95 %, bootstrap over scenes.",
        "",
        "| split | agent | episodes | safe % | called % | safe % if called | safe % if not "
        f"| discordant vs `{args.reference}` | minus `{args.reference}` (pp) "
        "| scenes better / worse |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for p in args.json:
        lines += rows_of(p, args.reference)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.md is not None:
        write_atomic(args.md, text.encode())


if __name__ == "__main__":
    main()

"""BICNet's skill on the env's own views, per descent level, read from replay stores.

A store keeps, for every scene and level, P(safe) and the ALHAT label at its lattice pixels
(docs/replay.md): what the env's views see, at the env's GSDs and camera. For each store:
per level, the pooled AUROC of P(safe) for the safe label over every labelled lattice pixel,
the safe prior, and the share truly safe among each level view's top 5 % of pixels by P (mean
over scenes, 95 % bootstrap over scenes). Stores of the same split pair scene by scene.

    python scripts/store_skill.py runs/bench/test runs/bench_ocams/test --names default,ocams-v8 \\
        --out docs/results/store_skill_test.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hd_gym.files import write_atomic
from perception.metrics import IGNORE_LABEL, auroc

TOP = 0.05


def _levels(store: Path) -> tuple[list[str], list[dict[str, list]]]:
    man = json.loads((store / "manifest.json").read_text())
    names = [s["name"] for s in man["scenes"] if s.get("complete")]
    levels: list[dict[str, list]] = []
    for name in names:
        z = np.load(store / "scenes" / name / "arrays.npz")
        for li in range(int(man["config"]["descent_steps"])):
            if len(levels) <= li:
                levels.append({"p": [], "label": [], "top": []})
            p = z[f"level{li}/prob_safe"].ravel()
            lab = z[f"level{li}/label"].ravel()
            keep = lab != IGNORE_LABEL
            p, lab = p[keep], lab[keep]
            levels[li]["p"].append(p)
            levels[li]["label"].append(lab)
            order = np.argsort(-p, kind="stable")
            levels[li]["top"].append(float(lab[order[: max(1, int(TOP * lab.size))]].mean()))
    return names, levels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--names", default=None, help="labels, comma-separated")
    ap.add_argument("--out", type=Path, required=True, help="Markdown table")
    args = ap.parse_args()
    names = args.names.split(",") if args.names else [s.name for s in args.stores]
    gsd = json.loads((args.stores[0] / "manifest.json").read_text())["config"]["gsd_schedule"]
    lines = [
        "# BICNet on the env's own views, per descent level",
        "",
        f"`python scripts/store_skill.py {' '.join(map(str, args.stores))} --names "
        f"{','.join(names)}`",
        "",
        "Every labelled lattice pixel of every complete scene; top 5 %: share truly safe among "
        "a level view's top 5 % of pixels by P(safe), mean over scenes [95 % bootstrap over "
        "scenes].",
        "",
        "| store | level (nominal GSD) | scenes | safe prior | AUROC | top 5 % safe |",
        "|---|---|---:|---:|---:|---|",
    ]
    rng = np.random.default_rng(0)
    for store, label in zip(args.stores, names, strict=True):
        scenes, levels = _levels(store)
        for li, lv in enumerate(levels):
            lab = np.concatenate(lv["label"])
            top = np.array(lv["top"])
            boot = top[rng.integers(0, len(top), (5000, len(top)))].mean(1)
            lines.append(
                f"| {label} | {li} ({100 * gsd[li]:.1f} cm) | {len(scenes)} | {lab.mean():.3f} | "
                f"{auroc(np.concatenate(lv['p']), lab):.3f} | {100 * top.mean():.1f} "
                f"[{100 * np.percentile(boot, 2.5):.1f}, {100 * np.percentile(boot, 97.5):.1f}] |"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""BICNet's skill on the env's own views, per descent level, read from replay stores.

A store keeps, for every scene and level, P(safe) and the ALHAT label at its lattice pixels
(docs/replay.md): what the env's views see, at the env's GSDs and camera. For each store:
per level, the pooled AUROC of P(safe) for the safe label over every labelled lattice pixel,
the safe prior, and the share truly safe among each level view's top 5 % of pixels by P (mean
over scenes, 95 % bootstrap over scenes). Stores of the same split pair scene by scene. With
``--sun-bins``, the last level again, split by the scene's sun incidence.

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


def _levels(store: Path) -> tuple[list[str], list[dict[str, list]], np.ndarray]:
    man = json.loads((store / "manifest.json").read_text())
    names = [s["name"] for s in man["scenes"] if s.get("complete")]
    levels: list[dict[str, list]] = []
    sun = []
    for name in names:
        sun.append(json.loads((store / "scenes" / name / "scene.json").read_text())[
            "sun_incidence_deg"])  # fmt: skip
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
    return names, levels, np.array(sun)


def _row(label: str, level: str, lv: dict[str, list], pick: np.ndarray, rng) -> str:
    lab = np.concatenate([lv["label"][i] for i in pick])
    p = np.concatenate([lv["p"][i] for i in pick])
    top = np.array(lv["top"])[pick]
    boot = top[rng.integers(0, len(top), (5000, len(top)))].mean(1)
    return (
        f"| {label} | {level} | {len(pick)} | {lab.mean():.3f} | {auroc(p, lab):.3f} | "
        f"{100 * top.mean():.1f} [{100 * np.percentile(boot, 2.5):.1f}, "
        f"{100 * np.percentile(boot, 97.5):.1f}] |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--names", default=None, help="labels, comma-separated")
    ap.add_argument("--out", type=Path, required=True, help="Markdown table")
    ap.add_argument("--sun-bins", type=float, nargs="*", default=(), metavar="DEG",
                    help="inner sun-bin edges (deg) for the last level, e.g. 50 70")  # fmt: skip
    args = ap.parse_args()
    names = args.names.split(",") if args.names else [s.name for s in args.stores]
    gsd = json.loads((args.stores[0] / "manifest.json").read_text())["config"]["gsd_schedule"]
    lines = [
        "# BICNet on the env's own views, per descent level",
        "",
        f"`python scripts/store_skill.py {' '.join(map(str, args.stores))} --names "
        f"{','.join(names)}"
        + (f" --sun-bins {' '.join(f'{v:g}' for v in args.sun_bins)}`" if args.sun_bins else "`"),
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
        scenes, levels, sun = _levels(store)
        for li, lv in enumerate(levels):
            lines.append(_row(label, f"{li} ({100 * gsd[li]:.1f} cm)", lv,
                              np.arange(len(scenes)), rng))  # fmt: skip
        edges = [0.0, *args.sun_bins, 90.0]
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            pick = np.flatnonzero((sun >= lo) & (sun < hi))
            if len(pick):
                lines.append(_row(label, f"{len(levels) - 1}, sun {lo:g}-{hi:g} deg", levels[-1],
                                  pick, rng))  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


if __name__ == "__main__":
    main()

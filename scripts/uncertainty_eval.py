"""Calibration and selective prediction of the shipped BICNet on the protocol's sites.

    python scripts/uncertainty_eval.py --val runs/data/unc_osprey --test runs/data/unc_sandpiper \
        --tag runs/data/unc_tag --out docs/results

The datasets come from ``bennu-hd generate`` (``--seed 11 --size 256``; 24 survey frames of
Osprey and Sandpiper, the 42-frame TAG descent). MC dropout (T = 8) on every frame; the
temperature is fitted on Osprey (validation) only and applied to Sandpiper (test) and TAG.
Writes ``calibration.md``, ``calibration.json``, ``reliability.png`` and
``precision_coverage.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.registry import LCB_KW
from agents.selectors import mc_spread
from hd_gym.dataset import Dataset
from perception import load_default, mc_predict
from perception.calibration import (
    apply_temperature,
    fit_temperature,
    precision_coverage,
    precision_coverage_png,
    reliability_curve,
    reliability_png,
    safe_class_ece,
)
from perception.metrics import expected_calibration_error

LCB_K = LCB_KW["lower_bound"]  # the lcb selector's bound, chosen on validation


def maps(model, root: Path) -> dict[str, np.ndarray]:
    """P, H, MI and labels of every pixel of a dataset, flattened."""
    ds = Dataset(root)
    out: dict[str, list] = {"p": [], "h": [], "mi": [], "y": []}
    for k in range(len(ds)):
        image, label = ds.image_and_label(k)
        res = mc_predict(model, image, samples=8, seed=k)
        for key, a in (("p", res.prob_safe), ("h", res.entropy), ("mi", res.mutual_info),
                       ("y", label)):  # fmt: skip
            out[key].append(np.asarray(a).ravel())
    return {k: np.concatenate(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--val", type=Path, required=True)
    ap.add_argument("--test", type=Path, required=True)
    ap.add_argument("--tag", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    model, _ = load_default()
    data = {"osprey (validation)": maps(model, args.val),
            "sandpiper (test)": maps(model, args.test),
            "TAG descent": maps(model, args.tag)}  # fmt: skip
    v = data["osprey (validation)"]
    t = fit_temperature(v["p"], v["y"])
    report: dict = {"temperature": t, "fitted_on": str(args.val), "sets": {}}
    rel = {}
    pcs = {}
    for name, d in data.items():
        lab = d["y"] != 255
        pc = apply_temperature(d["p"], t)
        row = {"pixels": int(lab.sum()), "safe_prior": float(np.mean(d["y"][lab] == 1)),
               "ece_before": expected_calibration_error(d["p"][lab], d["y"][lab]),
               "ece_after": expected_calibration_error(pc[lab], d["y"][lab]),
               "safe_ece_before": safe_class_ece(d["p"], d["y"]),
               "safe_ece_after": safe_class_ece(pc, d["y"])}  # fmt: skip
        plain = d["p"] > 0.5
        scores = {
            "P(safe)": (d["p"], None),
            "-entropy, P > 0.5": (-d["h"], plain),
            "-mutual info, P > 0.5": (-d["mi"], plain),
            f"P - {LCB_K} sd": (d["p"] - LCB_K * mc_spread(d["p"], d["mi"]), None),
        }
        curves = {k: precision_coverage(s, d["y"], c) for k, (s, c) in scores.items()}
        row["precision_coverage"] = {
            k: {"area": c.area, "max_coverage": c.max_coverage,
                "precision_at_10pct": c.precision_at(0.1),
                "precision_at_20pct": c.precision_at(0.2)} for k, c in curves.items()
        }  # fmt: skip
        report["sets"][name] = row
        if name != "osprey (validation)":
            rel[f"{name.split()[0]} raw"] = reliability_curve(d["p"], d["y"])
            rel[f"{name.split()[0]} T={t:.2f}"] = reliability_curve(pc, d["y"])
        if name == "sandpiper (test)":
            pcs = curves
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "calibration.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    reliability_png(rel, args.out / "reliability.png",
                    title=f"reliability, temperature {t:.2f} fitted on Osprey")  # fmt: skip
    precision_coverage_png(
        pcs,
        args.out / "precision_coverage.png",
        title="Sandpiper (test): precision of the called-safe pixels",
    )
    lines = ["# Calibration and selective prediction of the shipped BICNet", "",
             f"Temperature scaling on the logit of the MC-mean P(safe), fitted on Osprey "
             f"(validation): **T = {t:.3f}**. ECE (15 bins; top-label, as the paper's "
             "evaluation, and of P(safe) itself, the reliability diagram's gap) before and "
             "after, and the area under "
             "each precision-coverage curve (precision of the called-safe pixels integrated "
             "over the fraction of labelled pixels called safe; the entropy and mutual-information "
             "curves only call the P > 0.5 pixels, so they stop at that coverage):", "",
             "| set | pixels | safe prior | ECE before / after | ECE of P(safe) before / after | "
             + " | ".join(
                 f"area {k}" for k in next(iter(report["sets"].values()))["precision_coverage"])
             + " |", "|---|---:|---:|---:|---:|" + "---:|" * 4]  # fmt: skip
    for name, row in report["sets"].items():
        pc = row["precision_coverage"]
        lines.append(
            f"| {name} | {row['pixels']:,} | {row['safe_prior']:.3f} | {row['ece_before']:.4f} / "
            f"{row['ece_after']:.4f} | {row['safe_ece_before']:.4f} / "
            f"{row['safe_ece_after']:.4f} | "
            + " | ".join(f"{c['area']:.3f} (to {c['max_coverage']:.2f})" for c in pc.values())
            + " |"
        )
    lines += ["", "Precision at 10 % / 20 % coverage:", "",
              "| set | " + " | ".join(next(iter(report["sets"].values()))["precision_coverage"])
              + " |", "|---|" + "---:|" * 4]  # fmt: skip
    for name, row in report["sets"].items():
        cells = [f"{c['precision_at_10pct']:.3f} / {c['precision_at_20pct']:.3f}"
                 for c in row["precision_coverage"].values()]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    (args.out / "calibration.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

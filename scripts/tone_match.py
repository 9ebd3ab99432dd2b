"""The most a per-pixel sensor response can do: a tone curve matched to real A's histogram.

    python scripts/tone_match.py --out docs/results/tone_match [--only presets ...]

scripts/realism_frontier.py chooses the sensor from a power-law tone curve (gamma x exposure
percentile) and finds that, on its densest rung, the grey-level histogram is the one feature
group that still separates renders from real frames. This script asks whether any monotone
response could close that gap, and what is left when it does. For each geometry of the
frontier's ladder (the same renders: sites, frames, seed, sun band, the `ocams` relief):

1. expose each frame linearly (``photometry.expose_linear``: the exposure percentile, PSF,
   dark floor and the detector's shot and read noise of ``OCAMS_PHOTOMETRY``, gamma 1);
2. fit one monotone curve on **one real frame** (``--fit-on A B``, one fit each): the
   quantile map that carries the pooled surface pixels of the rendered frames onto that
   frame's grey levels (``photometry.matched_response``, 2,001 quantiles), applied to every
   frame, then quantised. It stands for a ground processing stretch of unknown form, and it
   is the most any fixed per-pixel response can do to the histogram. With ``--per-frame``
   every frame gets its own curve instead (the most a per-frame stretch can do);
3. report the classifier of ``bennu-hd realism`` over rendered splits 0-4 in the
   **held-out direction**: fitted on A, A->B (the classifier fitted on real A, scored on
   real B, which the curve never saw); fitted on B, B->A. The other direction scores on the
   curve's own target, so it is reported but contaminated.

Writes ``OUT/rows/fitF[-perframe]-seedS-NAME@LO-HI.json`` per fit, seed and geometry
(resumed when its specification is unchanged), ``OUT/tone_match.json``,
``OUT/tone_match.md`` (with a table over the seeds measured in OUT) and
``OUT/tone_match.png``. Sandpiper is not rendered.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fit_look  # noqa: E402
import realism_frontier as rf  # noqa: E402

from hd_gym import photometry as ph  # noqa: E402
from hd_gym import realism  # noqa: E402
from hd_gym.files import write_atomic  # noqa: E402
from hd_gym.looks import OCAMS_PHOTOMETRY  # noqa: E402

LEVELS = 2001  # quantiles of the matched curve
DEFAULT_ROWS = [*rf.GEOMETRY, "sfd2.9-emb0.2-x2"]


def measure_rows(name: str, args, real: dict, fits: dict[str, str]) -> dict[str, dict]:  # noqa: ANN001
    """Render one geometry once; for each fit (``"A"``/``"B"`` -> real frame name) match the
    curve on that frame and report the classifier by direction, the held-out direction
    scoring on the other frame."""
    t0 = time.time()
    ov = rf.LADDER[name]
    with tempfile.TemporaryDirectory() as tmp:
        kept, safe = rf._render(ov, args.sites, args.frames, args.seed, tuple(args.sun), Path(tmp))
    phot = ph.Photometry(**{**OCAMS_PHOTOMETRY, "gamma": 1.0})
    lin = {k: ph.expose_linear(iof, lit, phot, np.random.default_rng(i))
           for i, (k, (iof, lit)) in enumerate(kept.items())}  # fmt: skip
    t_render = time.time() - t0
    out = {}
    for fit_on, fit_name in fits.items():
        t1 = time.time()
        # the pooled curve is recorded (``curve_at_33_points``) in both modes
        curve = ph.matched_response(list(lin.values()), real[fit_name], LEVELS)
        if args.per_frame:  # each frame stretched onto the real frame's histogram alone
            frames = {k: ph.matched_response([v], real[fit_name], LEVELS)(v)
                      for k, v in lin.items()}  # fmt: skip
        else:
            frames = {k: curve(v) for k, v in lin.items()}
        rep, table, _ = realism.measure(frames, real, seed=rf.SPLITS[0])
        splits = []
        for seed in rf.SPLITS:  # the table does not depend on the split: refit only
            ab, ba = (r.summary()["balanced_accuracy"]
                      for r in realism.real_vs_rendered(table, seed))  # fmt: skip
            splits.append({"A->B": ab, "B->A": ba})
        held, other = ("A->B", "B->A") if fit_on == "A" else ("B->A", "A->B")
        out[fit_on] = {
            "name": name, "overrides": ov, "sites": args.sites, "frames_per_site": args.frames,
            "seed": args.seed, "sun_incidence_deg": list(args.sun), "levels": LEVELS,
            "linear_sensor": phot.to_dict(), "fit_on": fit_on, "fit_frame": fit_name,
            **({"per_frame": True} if args.per_frame else {}),
            "held_out": held, "held_out_mean": float(np.mean([s[held] for s in splits])),
            "held_out_range": [min(s[held] for s in splits), max(s[held] for s in splits)],
            "contaminated_mean": float(np.mean([s[other] for s in splits])),
            "classifier_splits": splits, "safe_fraction": safe,
            "curve_at_33_points": [round(float(c), 2) for c in
                                   np.interp(np.linspace(0, curve.x[-1], 33), curve.x, curve.y)],
            "gaps": [dataclasses.asdict(g) for g in rep.gaps], "feature_groups": rep.groups,
            "seconds": round(t_render / len(fits) + time.time() - t1, 1),
        }  # fmt: skip
    return out


def _spec(name: str, args, fit_on: str) -> dict:  # noqa: ANN001
    return {"overrides": rf.LADDER[name], "sites": args.sites, "frames_per_site": args.frames,
            "seed": args.seed, "sun_incidence_deg": list(args.sun), "levels": LEVELS,
            "fit_on": fit_on} | ({"per_frame": True} if args.per_frame else {})  # fmt: skip


def main() -> None:
    """Measure each row (resuming) and write the report."""
    ap = fit_look.protocol_parser(__doc__)
    ap.add_argument("--only", nargs="+", choices=list(rf.LADDER), default=DEFAULT_ROWS,
                    help="geometries of the frontier's ladder to measure")  # fmt: skip
    ap.add_argument("--sun", nargs=2, type=float, default=[20.0, 80.0], metavar=("LO", "HI"),
                    help="sun incidence band, degrees (default 20 80)")  # fmt: skip
    ap.add_argument(
        "--frontier",
        default="docs/results/realism_frontier",
        help="the frontier's results, quoted beside each row (power-law sensor)",
    )
    ap.add_argument(
        "--fit-on",
        nargs="+",
        choices=["A", "B"],
        default=["A", "B"],
        help="the real frames the curve is fitted on, one fit each; each fit's "
        "held-out figure scores on the other frame (default both)",
    )
    ap.add_argument(
        "--per-frame",
        action="store_true",
        help="match every rendered frame on its own to the real frame's histogram "
        "(a per-frame stretch; its own OUT) instead of one curve for all",
    )
    args = ap.parse_args()
    if "sandpiper" in args.sites:
        raise SystemExit("Sandpiper is the test site: this is measured on training sites")
    out = Path(args.out)
    (out / "rows").mkdir(parents=True, exist_ok=True)
    real, names, *_ = fit_look.real_reference()
    for name in tqdm(args.only, desc="geometries", unit="geometry"):
        tag = "-perframe" if args.per_frame else ""
        paths = {f: out / "rows" / f"fit{f}{tag}-seed{args.seed}-{rf._file(name, args.sun)}"
                 for f in args.fit_on}  # fmt: skip
        todo = {f: names["AB".index(f)] for f, p in paths.items()
                if not (p.exists() and rf._matches(json.loads(p.read_text()),
                                                   _spec(name, args, f)))}  # fmt: skip
        if not todo:
            continue
        for f, res in measure_rows(name, args, real, todo).items():
            write_atomic(paths[f], json.dumps(res, indent=1).encode())
            tqdm.write(f"{name} @ {args.sun}, curve on {f}: {res['held_out']} "
                       f"{res['held_out_mean']:.3f} (contaminated "
                       f"{res['contaminated_mean']:.3f}) safe {res['safe_fraction']}")  # fmt: skip
    report(out, args)


def report(out: Path, args) -> None:  # noqa: ANN001
    """Every row measured in OUT (both fits) for ``args.seed``, beside the frontier's
    power-law row, and the rows measured at several render seeds side by side."""
    every: dict[tuple, dict[int, dict[str, dict]]] = {}
    for f in sorted((out / "rows").glob("*.json")):
        r = json.loads(f.read_text())
        spec = {**_spec(r["name"], args, r.get("fit_on")),
                "sun_incidence_deg": r["sun_incidence_deg"], "seed": r.get("seed")}  # fmt: skip
        if (r["name"] in rf.LADDER and rf._matches(r, spec)
                and r.get("per_frame", False) == args.per_frame):  # fmt: skip
            key = (tuple(r["sun_incidence_deg"]), r["name"])
            every.setdefault(key, {}).setdefault(r["seed"], {})[r["fit_on"]] = r
    rows = {k: v[args.seed] for k, v in every.items() if args.seed in v}
    keys = sorted(rows, key=lambda k: (k[0], list(rf.LADDER).index(k[1])))
    lines = [
        "# A tone curve matched to one real frame (scripts/tone_match.py)",
        "",
        *(
            [
                "**Per frame** (`--per-frame`): every rendered frame is matched on its own to the "
                "real frame's histogram, instead of one curve for all the frames.",
                "",
            ]
            if args.per_frame
            else []
        ),
        f"{', '.join(args.sites)}, {args.frames} frames each, seed {args.seed}, 512 px, the "
        "renders of scripts/realism_frontier.py. Linear exposure with the `ocams` sensor's "
        "PSF, dark floor and noise, then one monotone curve fitted on one real frame's grey "
        "levels (quantile matching). The held-out figure scores the classifier on the other "
        "frame: fitted on A, A->B; fitted on B, B->A (mean over rendered splits "
        f"{rf.SPLITS.start}-{rf.SPLITS.stop - 1}, range in brackets). The other direction "
        "scores on the curve's own target and is contaminated. Power law: the frontier's row "
        "of the same renders (sensor chosen on A by `clf_A`; A->B / B->A).",
        "",
        "| geometry | sun (deg) | curve on A: A->B held out (B->A) | curve on B: B->A held out "
        "(A->B) | mean held out | power law: A->B / B->A | safe fraction |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]

    def cell(r: dict | None) -> str:
        if r is None:
            return "not measured"
        lo, hi = r["held_out_range"]
        return f"**{r['held_out_mean']:.3f}** ({lo:.3f}-{hi:.3f}; {r['contaminated_mean']:.3f})"

    for key in keys:
        by = rows[key]
        r = next(iter(by.values()))
        band = "-".join(f"{x:g}" for x in key[0])
        power = _power_law(Path(args.frontier), r)
        pl = "not measured" if power is None else "{:.3f} / {:.3f}".format(*_directions(power))
        both = [by[k]["held_out_mean"] for k in ("A", "B") if k in by]
        mean = f"{np.mean(both):.3f}" if len(both) == 2 else ""
        safe = " / ".join(f"{v:.2f}" for v in r["safe_fraction"].values())
        lines.append(f"| {r['name']} | {band} | {cell(by.get('A'))} | {cell(by.get('B'))} | "
                     f"{mean} | {pl} | {safe} |")  # fmt: skip
    multi = sorted((k for k, v in every.items() if len(v) > 1),
                   key=lambda k: (k[0], list(rf.LADDER).index(k[1])))  # fmt: skip
    if multi:
        lines += ["", "**Render seeds** (each seed draws other scenes and suns; mean held out "
                  "of the two fits per seed, then over seeds):", "",
                  "| geometry | sun (deg) | seed: curve on A / curve on B -> mean | mean over "
                  "seeds (min-max) |", "|---|---|---|---:|"]  # fmt: skip
        for k in multi:
            per = []
            for seed, by in sorted(every[k].items()):
                if {"A", "B"} <= set(by):
                    m = (by["A"]["held_out_mean"] + by["B"]["held_out_mean"]) / 2
                    per.append((seed, by["A"]["held_out_mean"], by["B"]["held_out_mean"], m))
            cells = "; ".join(f"{s}: {a:.3f} / {b:.3f} -> {m:.3f}" for s, a, b, m in per)
            ms = [p[3] for p in per]
            band = "-".join(f"{x:g}" for x in k[0])
            lines.append(f"| {k[1]} | {band} | {cells} | {np.mean(ms):.3f} "
                         f"({min(ms):.3f}-{max(ms):.3f}) |")  # fmt: skip
    lines += [
        "",
        "Largest feature gaps (real sd outside the real range) and the feature "
        "groups (classifier on the group alone / without it, both directions):",
        "",
    ]
    for key in keys:
        for fit, r in sorted(rows[key].items()):
            top = [g for g in r["gaps"] if g["gap"] > 0][:5]
            gl = ", ".join(f"`{g['feature']}` {g['gap']:.2f} {g['position']}" for g in top)
            grp = ", ".join(f"{k} {v['alone']:.2f} / {v['without']:.2f}"
                            for k, v in r["feature_groups"].items())  # fmt: skip
            lines.append(f"* {r['name']}, curve on {fit}: "
                         f"{gl or 'every feature inside the real range'}; {grp}")  # fmt: skip
    n = sum(len(v) for v in rows.values())
    secs = sum(r["seconds"] for v in rows.values() for r in v.values())
    lines += ["", f"{n} rows, {secs:.0f} s.", ""]
    summary = [{k: r[k] for k in ("name", "sun_incidence_deg", "fit_on", "held_out",
                                  "held_out_mean", "held_out_range", "contaminated_mean",
                                  "safe_fraction", "feature_groups")}
               for key in keys for r in rows[key].values()]  # fmt: skip
    write_atomic(out / "tone_match.json", json.dumps(summary, indent=1).encode())
    _figure(rows, keys, Path(args.frontier), out / "tone_match.png", args.seed)
    write_atomic(out / "tone_match.md", "\n".join(lines).encode())


def _power_law(frontier: Path, r: dict) -> dict | None:
    """The frontier's row of the same renders as row ``r`` (power-law sensor), or None where
    the frontier has none for these sites, frames and seed."""
    path = frontier / "geometries" / rf._file(r["name"], r["sun_incidence_deg"])
    if not path.exists():
        return None
    row = json.loads(path.read_text())
    if not all(row.get(k) == r[k] for k in ("sites", "frames_per_site", "seed")):
        return None
    if row["safe_fraction"] != r["safe_fraction"]:  # the same renders, or a bug
        raise SystemExit(f"{path} was rendered from other frames than {r['name']}")
    return row


def _directions(row: dict) -> tuple[float, float]:
    """Mean A->B and B->A classifier of a row over its rendered splits."""
    s = row["classifier_splits"]
    return float(np.mean([x["A->B"] for x in s])), float(np.mean([x["B->A"] for x in s]))


def _xy(pts: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    return np.array([p[0] for p in pts]), np.array([p[1] for p in pts])


def _figure(rows: dict, keys: list, frontier: Path, path: Path, seed: int) -> None:
    """Held-out classifier against the mean safe fraction along the frontier's geometry
    rungs at sun 20-80 deg: the matched curve fitted on A and on B, and the power law."""
    from perception.calibration import _plot

    band = (20.0, 80.0)
    ks = [k for k in keys if k[0] == band and k[1] in rf.GEOMETRY]
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for fit, direction in (("A", "A->B"), ("B", "B->A")):
        pts = [(np.mean(list(rows[k][fit]["safe_fraction"].values())),
                rows[k][fit]["held_out_mean"]) for k in ks if fit in rows[k]]  # fmt: skip
        if pts:
            curves[f"matched on {fit}, {direction}"] = _xy(pts)
    pts = []
    for k in ks:
        power = _power_law(frontier, next(iter(rows[k].values())))
        if power is not None:
            pts.append((np.mean(list(power["safe_fraction"].values())), _directions(power)[0]))
    if pts:
        curves["power law, A->B"] = _xy(pts)
    curves["target 0.65"] = (np.array([0.0, 0.6]), np.array([0.65, 0.65]))
    _plot(curves, path, title=f"held-out realism classifier, sun 20-80 deg, render seed {seed}",
          xlabel="safe fraction of the labelled pixels (NG + KF)",
          ylabel="balanced accuracy, real vs rendered")  # fmt: skip


if __name__ == "__main__":
    main()

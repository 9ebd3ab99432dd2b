"""The realism-safety frontier: the classifier and the ALHAT safe fraction, geometry by geometry.

    python scripts/realism_frontier.py --out docs/results/realism_frontier [--frames 8]

docs/realism.md found that the `ocams` look's sensor and sub-cell relief stop near 0.92, and
that denser decimetre clasts in the DEM move the classifier further, taking the safe
fraction down with them. This script measures that trade-off under one protocol, so that a
change of the site presets can be judged by both numbers at once.

For every geometry of a ladder (``LADDER``: terrain-preset overrides applied to every site;
a key ending in ``*`` multiplies the preset's value), on the training sites
(Nightingale + Kingfisher, ``--frames`` frames each, seed 7, 512 px, one scene and sun per
frame, sun ``--sun``, default 20-80 deg, the `ocams` relief):

1. render once and keep each frame's I/F (the sensor is the last step);
2. expose it under every setting of ``SENSOR_GRID`` and choose the sensor on **real A
   alone** (``clf_A`` of scripts/fit_look.py, ties within its TIE broken by ``fit_A``): the
   earlier exploratory sweeps found that the best tone curve moves once the clasts are in
   the DEM, so a geometry judged under a sensor fitted to another would be judged unfairly;
3. report, for the chosen sensor, the classifier of ``bennu-hd realism`` (mean of A->B and
   B->A, over rendered splits 0-4; real B enters only there) and the ALHAT safe fraction of
   each site's labelled pixels (slope & roughness, the 35 cm lander).

Beside the geometry rungs, a few rows change the albedo alone (``albedo-*``), which moves
no label, so their safe fraction is the presets', one (``sfd2.9-emb0.2-x2``) takes the
densest boulders with the ponds kept, and two (``*-stack``) let every clast rest on the
boulders beneath it (``boulder_stack_fraction`` 1). ``--sun LO HI`` renders another sun band;
the report lists every band measured in OUT, and the figure draws the geometry rungs of each
band as a line (classifier against the mean safe fraction).

Each geometry's result is written to ``OUT/geometries/NAME.json`` as soon as it is measured
and reused on the next call when its specification is unchanged, so an interrupted run
resumes. Writes ``OUT/realism_frontier.json`` and ``OUT/realism_frontier.md``. Sandpiper is
not rendered.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fit_look  # noqa: E402  (the look fit's capture, exposure and real-A classifier)

from hd_gym import dataset, realism, terrain  # noqa: E402
from hd_gym import photometry as ph  # noqa: E402
from hd_gym.dataset import Dataset  # noqa: E402
from hd_gym.files import write_atomic  # noqa: E402
from hd_gym.looks import OCAMS_MICRO, OCAMS_PHOTOMETRY  # noqa: E402
from hd_gym.microrelief import MicroRelief  # noqa: E402

# each rung adds to the one before it, in the order docs/realism.md explored them
LADDER: dict[str, dict[str, float]] = {
    "presets": {},
    "sfd2.9": {"boulder_sfd_index_small": 2.9},
    "sfd2.9-emb0.4": {"boulder_sfd_index_small": 2.9, "embedding_d_m": 0.4},
    "sfd2.9-emb0.2": {"boulder_sfd_index_small": 2.9, "embedding_d_m": 0.2},
    "sfd2.9-emb0.2-noponds": {
        "boulder_sfd_index_small": 2.9,
        "embedding_d_m": 0.2,
        "smooth_patch_fraction": 0.0,
    },  # fmt: skip
    "sfd2.9-emb0.2-noponds-x2": {
        "boulder_sfd_index_small": 2.9,
        "embedding_d_m": 0.2,
        "smooth_patch_fraction": 0.0,
        "boulder_density_gt1m*": 2.0,
    },  # fmt: skip
    "sfd2.9-emb0.2-noponds-x2-knobs": {
        "boulder_sfd_index_small": 2.9,
        "embedding_d_m": 0.2,
        "smooth_patch_fraction": 0.0,
        "boulder_density_gt1m*": 2.0,
        "boulder_knob_amp": 0.2,
    },  # fmt: skip
}
GEOMETRY = tuple(LADDER)  # the rungs drawn as the frontier's line
# the albedo alone, at the presets' geometry: drawn from its own random stream, it moves
# neither a height nor a label (tests/test_terrain.py), so its safe fraction is the presets'
DARK_FINES = {"albedo_fines": 0.5}
FAMILIES = {
    "albedo_boulder_sigma": 0.6,
    "albedo_bright_fraction": 0.15,
    "albedo_bright_factor": 2.0,
}
LADDER |= {
    "albedo-dark-fines": DARK_FINES,
    "albedo-families": FAMILIES,
    "albedo-both": DARK_FINES | FAMILIES,
    "sfd2.9-emb0.2-noponds-x2-albedo": LADDER["sfd2.9-emb0.2-noponds-x2"] | DARK_FINES | FAMILIES,
    # clasts resting on the boulders beneath them instead of hiding inside them
    "presets-stack": {"boulder_stack_fraction": 1.0},
    "sfd2.9-emb0.2-noponds-x2-stack": LADDER["sfd2.9-emb0.2-noponds-x2"]
    | {"boulder_stack_fraction": 1.0},
    # a smooth albedo field of metre scale: patch-to-patch brightness spread, no label moved
    **{
        f"{name}field{sig}": ov | {"albedo_field_sigma": sig, "albedo_field_scale_m": 1.0}
        for name, ov in (
            ("albedo-", {}),
            ("sfd2.9-emb0.2-noponds-x2-", LADDER["sfd2.9-emb0.2-noponds-x2"]),
        )  # fmt: skip
        for sig in (0.3, 0.6)
    },
    # a pavement of touching domed cobbles outside the ponds (crevices that shadow), at the
    # presets' boulders: relief in cm, spacing in cm
    **{
        f"cobbles{int(round(rel * 100))}-{int(round(size * 100))}": {
            "cobble_relief_m": rel,
            "cobble_size_m": size,
        }
        for rel in (0.03, 0.05)
        for size in (0.25, 0.4)
    },
    # the densest boulders with the ponds kept: how much of the safe ground the ponds hold
    "sfd2.9-emb0.2-x2": {
        "boulder_sfd_index_small": 2.9,
        "embedding_d_m": 0.2,
        "boulder_density_gt1m*": 2.0,
    },  # fmt: skip
}
SENSOR_GRID = {
    "gamma": [0.45, 0.55, 0.65, 0.8, 1.0],
    "psf_sigma_px": [0.6],
    "bias_dn": [0.5],
    "exposure_percentile": [95.0, 96.0, 97.0, 98.0, 99.0],
}
# the same grid reaching further at its dark end (a chosen sensor on the standard grid's
# edge, gamma 0.45 or the 95th percentile, may have a better one beyond it)
WIDE_SENSOR_GRID = SENSOR_GRID | {
    "gamma": [0.35, *SENSOR_GRID["gamma"]],
    "exposure_percentile": [90.0, 92.5, *SENSOR_GRID["exposure_percentile"]],
}
SENSOR_GRIDS = {"standard": SENSOR_GRID, "wide": WIDE_SENSOR_GRID}
SPLITS = range(5)
DEFAULT_EXTENT_M, DEFAULT_RESOLUTION_M = 51.2, 0.05  # bennu-hd generate's DEM


def apply_overrides(preset: terrain.SitePreset, ov: dict[str, float]) -> terrain.SitePreset:
    """``preset`` with ``ov`` applied: ``key`` sets the field, ``key*`` multiplies it."""
    changes = {}
    for key, v in ov.items():
        name = key.rstrip("*")
        if not hasattr(preset, name):
            raise ValueError(f"unknown terrain preset field {name!r} in the override {key!r}")
        changes[name] = getattr(preset, name) * v if key.endswith("*") else v
    return dataclasses.replace(preset, **changes)


@contextlib.contextmanager
def overridden_sites(sites: list[str], ov: dict[str, float]) -> Iterator[None]:
    """``terrain.SITES`` with ``ov`` applied to ``sites`` inside the block, restored after."""
    saved = {s: terrain.SITES[s] for s in sites}
    try:
        terrain.SITES.update({s: apply_overrides(saved[s], ov) for s in sites})
        yield
    finally:
        terrain.SITES.update(saved)


def safe_fraction(ds: Dataset) -> float:
    """ALHAT safe share of the labelled pixels of every frame of ``ds``, pooled."""
    lab = np.concatenate([ds.image_and_label(k)[1].ravel() for k in range(len(ds))])
    return float((lab == 1).sum() / max((lab != 255).sum(), 1))


def _render(ov: dict[str, float], sites: list[str], frames: int, seed: int,
            sun: tuple[float, float], tmp: Path, extent_m: float = DEFAULT_EXTENT_M,
            resolution_m: float = DEFAULT_RESOLUTION_M):  # fmt: skip
    """Kept (I/F, lit) of every frame, each site's pooled safe fraction and the GSD range."""
    r = fit_look._Capture(MicroRelief(**OCAMS_MICRO))
    dataset._RENDERERS["pyrender", "ocams"] = r
    ids, safe, gsd = [], {}, []
    try:
        with overridden_sites(sites, ov):
            for s in sites:
                n0 = len(r.kept)
                d = dataset.generate_dataset(tmp / s, site=s, frames=frames, seed=seed, size=512,
                                             look="ocams", sun_incidence_deg=sun,
                                             frames_per_scene=1, progress=False,
                                             extent_m=extent_m,
                                             resolution_m=resolution_m)  # fmt: skip
                ids += [f"{s}:{k}" for k in range(len(r.kept) - n0)]
                ds = Dataset(d)
                safe[s] = safe_fraction(ds)
                gsd += [float(ds.metadata(k)["gsd_m"]) for k in range(len(ds))]
    finally:
        dataset._RENDERERS.pop(("pyrender", "ocams"), None)
    return dict(zip(ids, r.kept, strict=True)), safe, gsd


def _expose(kept: dict, phot: ph.Photometry) -> dict[str, np.ndarray]:
    return {k: ph.expose(iof, lit, phot, np.random.default_rng(i))[0]
            for i, (k, (iof, lit)) in enumerate(kept.items())}  # fmt: skip


def measure_geometry(name: str, ov: dict[str, float], args: argparse.Namespace,
                     real: dict, ta, med_a, med_b, sd) -> dict:  # fmt: skip
    """Render one geometry, choose its sensor on real A, report the classifier."""
    t0 = time.time()
    grid = SENSOR_GRIDS[args.sensor_grid]
    base = {k: v for k, v in OCAMS_PHOTOMETRY.items() if k not in grid}
    with tempfile.TemporaryDirectory() as tmp:
        kept, safe, gsd = _render(ov, args.sites, args.frames, args.seed, tuple(args.sun),
                                  Path(tmp), args.extent, args.resolution)  # fmt: skip
    rows = []
    for vals in itertools.product(*grid.values()):
        sensor = dict(zip(grid, vals, strict=True))
        tr = realism.patch_table(_expose(kept, ph.Photometry(**base, **sensor)), real=False)
        med = np.median(tr.features, axis=0)
        rows.append({"sensor": sensor, "clf_A": fit_look._clf_a(ta, tr),
                     "fit_A": float(np.mean(((med - med_a) / sd) ** 2)),
                     "fit_B": float(np.mean(((med - med_b) / sd) ** 2))})  # fmt: skip
    best = fit_look._choose(rows)
    frames = _expose(kept, ph.Photometry(**base, **best["sensor"]))
    rep, table, _ = realism.measure(frames, real, seed=SPLITS[0])
    splits = []
    for seed in SPLITS:  # the table does not depend on the split: refit the classifier only
        ab, ba = (r.summary()["balanced_accuracy"] for r in realism.real_vs_rendered(table, seed))
        splits.append({"A->B": ab, "B->A": ba})
    gaps, groups = [dataclasses.asdict(g) for g in rep.gaps], rep.groups
    per = [float(np.mean(list(s.values()))) for s in splits]
    return {
        "name": name, "overrides": ov, "sites": args.sites, "frames_per_site": args.frames,
        "seed": args.seed, "sun_incidence_deg": list(args.sun), "sensor_grid": grid,
        "extent_m": args.extent, "resolution_m": args.resolution,
        "gsd_m": {"min": min(gsd), "median": float(np.median(gsd)), "max": max(gsd)},
        "best": best,
        "classifier_mean": float(np.mean(per)), "classifier_range": [min(per), max(per)],
        "classifier_splits": splits, "safe_fraction": safe, "gaps": gaps,
        "feature_groups": groups, "candidates": rows, "seconds": round(time.time() - t0, 1),
    }  # fmt: skip


def _spec(name: str, args: argparse.Namespace) -> dict:
    return {"overrides": LADDER[name], "sites": args.sites, "frames_per_site": args.frames,
            "seed": args.seed, "sun_incidence_deg": list(args.sun),
            "sensor_grid": SENSOR_GRIDS[args.sensor_grid], "extent_m": args.extent,
            "resolution_m": args.resolution}  # fmt: skip


def main() -> None:
    """Measure every rung of the ladder (resuming) and write the report."""
    ap = fit_look.protocol_parser(__doc__)
    ap.add_argument(
        "--only",
        nargs="+",
        choices=[*LADDER, "geometry"],
        default=list(LADDER),
        help="rows to measure; 'geometry' stands for every geometry rung",
    )
    ap.add_argument(
        "--sun",
        nargs=2,
        type=float,
        default=[20.0, 80.0],
        metavar=("LO", "HI"),
        help="sun incidence band of the renders, degrees (default 20 80, as "
        "the ocams datasets; the report lists every band measured in OUT)",
    )
    ap.add_argument(
        "--sensor-grid",
        choices=list(SENSOR_GRIDS),
        default="standard",
        help="the sensor settings the fit on real A chooses from (wide: gamma from 0.35, "
        "exposure from the 90th percentile); results of another grid are not reused",
    )
    ap.add_argument(
        "--extent",
        type=float,
        default=DEFAULT_EXTENT_M,
        help=f"DEM side in metres (default {DEFAULT_EXTENT_M:g}); with --resolution it sets "
        "the pixel scale: the GSD range scales with the extent",
    )
    ap.add_argument(
        "--resolution",
        type=float,
        default=DEFAULT_RESOLUTION_M,
        help=f"metres per DEM cell (default {DEFAULT_RESOLUTION_M:g})",
    )
    args = ap.parse_args()
    args.only = list(dict.fromkeys(n for o in args.only
                                   for n in (GEOMETRY if o == "geometry" else [o])))  # fmt: skip
    if "sandpiper" in args.sites:
        raise SystemExit("Sandpiper is the test site: the frontier is measured on training sites")
    out = Path(args.out)
    (out / "geometries").mkdir(parents=True, exist_ok=True)
    real, _, ta, med_a, med_b, sd = fit_look.real_reference()

    for name in tqdm(args.only, desc="geometries", unit="geometry"):
        path = out / "geometries" / _file(name, args.sun, args.extent, args.resolution)
        if path.exists() and _matches(json.loads(path.read_text()), _spec(name, args)):
            continue
        res = measure_geometry(name, LADDER[name], args, real, ta, med_a, med_b, sd)
        write_atomic(path, json.dumps(res, indent=1).encode())
        tqdm.write(f"{name} @ sun {args.sun}: classifier {res['classifier_mean']:.3f} safe "
                   f"{res['safe_fraction']} sensor {res['best']['sensor']}")  # fmt: skip
    report(out, args)


def _file(name: str, sun: list[float], extent_m: float = DEFAULT_EXTENT_M,
          resolution_m: float = DEFAULT_RESOLUTION_M) -> str:  # fmt: skip
    scale = ("" if (extent_m, resolution_m) == (DEFAULT_EXTENT_M, DEFAULT_RESOLUTION_M)
             else f"@{extent_m:g}m-{resolution_m:g}m")  # fmt: skip
    return f"{name}@{sun[0]:g}-{sun[1]:g}{scale}.json"


# results written before the DEM's scale was an option were all at the default scale
_SPEC_DEFAULTS = {"extent_m": DEFAULT_EXTENT_M, "resolution_m": DEFAULT_RESOLUTION_M}


# the report lists the rows of every sun band and DEM scale measured in OUT
_ANY_OF = ("sun_incidence_deg", "extent_m", "resolution_m")


def _matches(old: dict, spec: dict) -> bool:
    return {k: old.get(k, _SPEC_DEFAULTS.get(k)) for k in spec} == json.loads(json.dumps(spec))


def report(out: Path, args: argparse.Namespace) -> None:
    """Every rung measured in OUT for these sites, frames and seed, at every sun band."""
    results = []
    for f in sorted((out / "geometries").glob("*.json")):
        r = json.loads(f.read_text())
        for k, v in _SPEC_DEFAULTS.items():
            r.setdefault(k, v)
        if r["name"] in LADDER and _matches(
            r, {**_spec(r["name"], args), **{k: r[k] for k in _ANY_OF}}
        ):
            results.append(r)
    results.sort(key=lambda r: (-r["extent_m"], r["sun_incidence_deg"],
                                list(LADDER).index(r["name"])))  # fmt: skip
    summary = {"geometries": [{k: r.get(k) for k in ("name", "overrides", "sun_incidence_deg",
                                                       "extent_m", "resolution_m", "gsd_m",
                                                       "best", "classifier_mean",
                                                       "classifier_range", "safe_fraction")}
                              for r in results]}  # fmt: skip
    write_atomic(out / "realism_frontier.json", json.dumps(summary, indent=1).encode())
    write_atomic(out / "realism_frontier.md", _markdown(results, args).encode())
    _figure(results, out / "realism_frontier.png")


def _band(r: dict) -> tuple[tuple[float, ...], float]:
    return tuple(r["sun_incidence_deg"]), r["resolution_m"]


def _figure(results: list[dict], path: Path) -> None:
    """Classifier against the mean safe fraction, one line a sun band, with the target."""
    from perception.calibration import _plot

    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for key in sorted({_band(r) for r in results}):
        rs = [r for r in results if _band(r) == key and r["name"] in GEOMETRY]
        (lo, hi), cell = key
        scale = "" if cell == DEFAULT_RESOLUTION_M else f", {100 * cell:g} cm DEM cells"
        curves[f"sun {lo:g}-{hi:g} deg{scale}"] = (
            np.array([np.mean(list(r["safe_fraction"].values())) for r in rs]),
            np.array([r["classifier_mean"] for r in rs]))  # fmt: skip
    curves["target 0.65"] = (np.array([0.0, 1.0]), np.array([0.65, 0.65]))
    curves["chance 0.5"] = (np.array([0.0, 1.0]), np.array([0.5, 0.5]))
    _plot(curves, path, title="realism classifier against ALHAT safe fraction (NG + KF)",
          xlabel="safe fraction of the labelled pixels",
          ylabel="balanced accuracy, real vs rendered")  # fmt: skip


def _markdown(results: list[dict], args: argparse.Namespace) -> str:
    sites = " / ".join(s[:2].upper() for s in args.sites)
    lines = [
        "# The realism-safety frontier (scripts/realism_frontier.py)",
        "",
        f"{', '.join(args.sites)}, {args.frames} frames each, seed {args.seed}, 512 px, one "
        "scene and sun per frame (sun band per row), the `ocams` relief. For each geometry and "
        "band the sensor is chosen on real A alone (`clf_A`, ties within "
        f"{fit_look.TIE} broken by `fit_A`); the classifier is `bennu-hd realism`'s, the mean "
        f"of A->B and B->A over rendered splits {SPLITS.start}-{SPLITS.stop - 1}. Safe "
        "fraction: ALHAT (slope & roughness, 35 cm lander) over the labelled pixels of the "
        "rendered frames.",
        "",
        "DEM: side / cell in metres (the GSD range scales with the side); GSD: the rendered "
        "frames' median and range, m/px (blank for rows measured before it was recorded).",
        "",
        f"| geometry (overrides of every site's preset) | sun (deg) | DEM | GSD | sensor: gamma / "
        f"exposure pct | clf_A | classifier mean (range) | safe fraction {sites} |",
        "|---|---|---|---|---|---:|---:|---:|",
    ]
    for r in results:
        s = r["best"]["sensor"]
        ov = ", ".join(f"`{k}` {v:g}" for k, v in r["overrides"].items()) or "none (presets)"
        lo, hi = r["classifier_range"]
        band = "-".join(f"{x:g}" for x in r["sun_incidence_deg"])
        safe = " / ".join(f"{r['safe_fraction'][x]:.2f}" for x in args.sites)
        g = r.get("gsd_m")
        gsd = f"{g['median']:.3f} ({g['min']:.3f}-{g['max']:.3f})" if g else ""
        dem = f"{r['extent_m']:g} / {r['resolution_m']:g}"
        lines.append(f"| {r['name']}: {ov} | {band} | {dem} | {gsd} | {s['gamma']} / "
                     f"{s['exposure_percentile']:g} | {r['best']['clf_A']:.3f} | "
                     f"{r['classifier_mean']:.3f} ({lo:.3f}-{hi:.3f}) | {safe} |")  # fmt: skip
    lines += ["", "Largest feature gaps (real sd outside the real range) and the feature "
              "groups (classifier on the group alone / without it):", ""]  # fmt: skip
    for r in results:
        top = [g for g in r["gaps"] if g["gap"] > 0][:4]
        gl = ", ".join(f"`{g['feature']}` {g['gap']:.2f} {g['position']}" for g in top)
        grp = ", ".join(f"{k} {v['alone']:.2f} / {v['without']:.2f}"
                        for k, v in r["feature_groups"].items())  # fmt: skip
        band = "-".join(f"{x:g}" for x in r["sun_incidence_deg"])
        cell = "" if r["resolution_m"] == DEFAULT_RESOLUTION_M else f", {r['resolution_m']:g} m"
        lines.append(
            f"* {r['name']} @ {band}{cell}: {gl or 'every feature inside the real range'}; {grp}"
        )
    total = sum(r["seconds"] for r in results)
    lines += ["", f"{len(results)} rows, {total:.0f} s of measurement.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()

"""The ``bennu-hd`` command line.

bennu-hd sites                                   list the TAG-site presets
bennu-hd terrain --site S --seed N --out dem.npz [--mesh site.ply]
bennu-hd hazard  --site S --seed N --out hazard.png [--npz hazard.npz]
bennu-hd generate --site S --frames N --seed N --out DIR [--trajectory tag] [--workers K]
bennu-hd export-astrovision DATASET --out DIR    the AstroVision (COLMAP) layout
bennu-hd distributions DIR [DIR ...] --out fig.png  GSD, depth, viewing angle, visibility
bennu-hd realism DIR [DIR ...] --out DIR         rendered vs real OCAMS patches (docs/realism.md)
bennu-hd train --train DIR [DIR ...] --val DIR --out runs/NAME   BICNet training
bennu-hd evaluate --checkpoint PATH|default --data DIR --out DIR  the paper's metrics
bennu-hd experiments --data-root DIR --runs DIR --out docs/results  experiments 1 and 2
bennu-hd real-images --out FIG.png               BICNet on the real OSIRIS-REx images
bennu-hd ship-checkpoint RUN/last.pt --provenance CMD   the packaged default checkpoint
bennu-hd precompute OUT --sites S,S --scenes N --seed N  replay store for BennuHD-v0
bennu-hd train-policy --out runs/ppo [--algo ppo] [--steps N] [--envs K] [--replay-dir DIR]
bennu-hd benchmark --agents random,nadir,greedy,greedy-uncertainty,oracle,ppo:PATH --site S
                   --episodes N --seed N [--json F] [--md F] [--png F] [--replay-dir DIR]
bennu-hd demo    --out DIR                       the main job on the built-in defaults
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hd_gym import hazard as hz
from hd_gym import reference, terrain, viz
from hd_gym.cliutil import env_kv, site_choice  # also importable from here
from hd_gym.dataset import SUN_INCIDENCE_DEG
from hd_gym.render import LOOKS


def _positive(text: str) -> float:
    value = float(text)
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _add_scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--site", type=site_choice, default="sandpiper",
                   help=f"TAG-site preset: {', '.join(terrain.SITES)}")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="terrain seed")
    p.add_argument("--extent", type=_positive, default=51.2, help="DEM side in metres")
    p.add_argument("--resolution", type=_positive, default=0.05, help="metres per DEM cell")


def _add_hazard_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", choices=hz.MODES, default="slope_roughness")
    p.add_argument("--lander-diameter", type=_positive, default=0.35, help="metres")
    p.add_argument("--slope-max", type=float, default=30.0, help="degrees")
    p.add_argument("--roughness-max", type=float, default=0.035, help="metres")


def _hazard_kwargs(args: argparse.Namespace) -> dict:
    return dict(
        mode=args.mode,
        lander_diameter=args.lander_diameter,
        slope_max_deg=args.slope_max,
        roughness_max=args.roughness_max,
    )


def _summary(site: str, seed: int, dem: terrain.DEM, h: hz.HazardMap, seconds: float) -> dict:
    v = h.valid
    return {
        "site": site,
        "seed": seed,
        "shape": list(dem.elevation.shape),
        "resolution_m": dem.resolution,
        "regional_tilt_deg": round(float(dem.regional_tilt_deg), 2),
        "mode": h.params.mode,
        "safe_percent": round(100 * h.safe_fraction, 2),
        "median_slope_deg": round(float(np.median(h.slope[v])), 2),
        "median_roughness_cm": round(float(100 * np.median(h.roughness[v])), 2),
        "valid_percent": round(100 * float(v.mean()), 2),
        "seconds": round(seconds, 2),
    }


def _site_hazard_png(site: str, seed: int, args: argparse.Namespace, out: Path,
                     npz: Path | None = None) -> tuple[dict, np.ndarray]:  # fmt: skip
    steps = tqdm(total=3, desc=f"{site}", unit="step", leave=False)
    t0 = time.perf_counter()
    steps.set_postfix_str("terrain")
    layers = terrain.generate_layers(site, seed, extent_m=args.extent,
                                     resolution_m=args.resolution)  # fmt: skip
    dem = layers.dem
    steps.update()
    steps.set_postfix_str("ALHAT")
    h = hz.alhat(dem.elevation, dem.resolution, **_hazard_kwargs(args))
    elapsed = time.perf_counter() - t0
    steps.update()
    steps.set_postfix_str("figure")
    title = f"{site} seed {seed}"
    shade = terrain.hillshade(dem, albedo=layers.albedo)
    viz.save_png(out, viz.hazard_panels(shade, h, title=title))
    if npz is not None:
        npz.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(npz, slope=h.slope, roughness=h.roughness, safe=h.safe,
                            valid=h.valid, elevation=dem.elevation,
                            resolution=dem.resolution)  # fmt: skip
    steps.update()
    steps.close()
    return _summary(site, seed, dem, h, elapsed), shade


def _print_table(rows: list[dict]) -> None:
    cols = ["site", "seed", "regional_tilt_deg", "safe_percent", "median_slope_deg",
            "median_roughness_cm", "seconds"]  # fmt: skip
    print(" | ".join(f"{c:>19}" for c in cols))
    for r in rows:
        print(" | ".join(f"{r[c]!s:>19}" for c in cols))


# ---------------------------------------------------------------------------- commands


def cmd_sites(args: argparse.Namespace) -> int:
    """Print the site presets."""
    for name, s in terrain.SITES.items():
        print(f"{name:12s} {s.lat_deg:6.1f} N {s.lon_deg:6.1f} E  {s.description}")
    return 0


def cmd_terrain(args: argparse.Namespace) -> int:
    """Generate a DEM, save it, optionally export a mesh."""
    dem = terrain.generate(args.site, args.seed, extent_m=args.extent,
                           resolution_m=args.resolution)  # fmt: skip
    dem.save(args.out)
    print(f"wrote {args.out} ({dem.elevation.shape[0]}x{dem.elevation.shape[1]} cells)")
    if args.mesh:
        terrain.export_mesh(dem, args.mesh, stride=args.mesh_stride)
        print(f"wrote {args.mesh}")
    return 0


def cmd_hazard(args: argparse.Namespace) -> int:
    """ALHAT maps of one generated site, as a PNG (and optionally an npz)."""
    row, _ = _site_hazard_png(args.site, args.seed, args, Path(args.out),
                              Path(args.npz) if args.npz else None)  # fmt: skip
    _print_table([row])
    print(f"wrote {args.out}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job on the defaults: BennuHD-v0 episodes, then every site's ground truth."""
    out = Path(args.out)
    if args.episodes > 0:
        from agents.cli import demo_episodes  # downstream of hd_gym: imported only here

        env_cfg = dict(args.env or [])
        png = demo_episodes(out, agents=args.agents, site=args.site, episodes=args.episodes,
                            seed=args.seed, env=env_cfg)  # fmt: skip
        print(f"wrote {png.name}, episodes.md and episodes.json to {out}/")
    rows, shades = [], {}
    for site in tqdm(list(terrain.SITES), desc="sites", unit="site"):
        row, shades[site] = _site_hazard_png(site, args.seed, args, out / f"hazard_{site}.png")
        rows.append(row)
    _print_table(rows)
    (out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    gallery = out / "sites_vs_real.png"
    viz.save_png(gallery, site_gallery(shades, reference.real_images()))
    print(f"wrote {len(rows)} hazard figures, {gallery.name} and summary.json to {out}/")
    return 0


DISTRIBUTIONS = (
    ("imaging_depth_m", "imaging depth", "m"),
    ("gsd_m", "ground sample distance", "m/px"),
    ("viewing_angle_deg", "viewing angle", "deg"),
    ("visibility_ratio", "visibility ratio", ""),
    ("sun_incidence_deg", "sun incidence", "deg"),
    ("safe_fraction", "safe fraction of labelled pixels", ""),
)


def cmd_distributions(args: argparse.Namespace) -> int:
    """Histograms of the per-frame statistics of datasets (the paper's data figure)."""
    from hd_gym.dataset import Dataset, rebuild_frame_list

    rows_by_name = {}
    for root in args.datasets:
        ds = Dataset(root)  # a clear error for a directory that is not a dataset
        name = Path(root).name
        rows_by_name[name if ds.site in name else f"{name} ({ds.site})"] = rebuild_frame_list(root)
    panels = []
    for key, title, unit in DISTRIBUTIONS:
        series = {name: np.array([np.nan if r.get(key) is None else r[key] for r in rows])
                  for name, rows in rows_by_name.items()}  # fmt: skip
        panels.append(viz.histogram_panel(series, title=title, unit=unit))
    viz.save_png(args.out, viz.grid(panels, 3))
    print(f"wrote {args.out} ({sum(map(len, rows_by_name.values()))} frames)")
    return 0


def cmd_export_astrovision(args: argparse.Namespace) -> int:
    """Write a rendered dataset in the AstroVision (COLMAP) layout."""
    from hd_gym.astrovision import export_astrovision, read_astrovision

    out = export_astrovision(args.dataset, args.out)
    print(f"wrote {len(read_astrovision(out))} frames in the AstroVision layout to {out}/")
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    """Render a dataset (survey or TAG descent) of one site; resumes a partial one."""
    from hd_gym.dataset import generate_dataset, require_ray

    use_ray = args.ray is not None
    ray_address = None if args.ray in (None, "local") else args.ray
    if use_ray and args.workers > 1:
        raise ValueError("--ray and --workers > 1 are mutually exclusive: Ray schedules the "
                         "scenes over its own workers (drop --workers)")  # fmt: skip
    if use_ray:
        try:
            require_ray()
        except RuntimeError as exc:
            print(f"bennu-hd generate: error: {exc}", file=sys.stderr)
            return 2
    out = generate_dataset(args.out, site=args.site, frames=args.frames, seed=args.seed,
                           size=args.size, mode=args.mode, trajectory=args.trajectory,
                           camera=args.camera, renderer=args.renderer,
                           frames_per_scene=args.frames_per_scene, workers=args.workers,
                           extent_m=args.extent, resolution_m=args.resolution,
                           use_ray=use_ray, ray_address=ray_address, look=args.look,
                           sun_incidence_deg=tuple(args.sun_incidence),
                           terrain_jitter=args.terrain_jitter)  # fmt: skip
    print(f"wrote {args.frames} frames of {args.site} to {out}/ (manifest.json, frames/)")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Train BICNet on rendered datasets (leave-one-site-out: separate train/val datasets)."""
    from perception.train import TrainConfig, train

    root = Path(args.data_root) if args.data_root else None
    if (args.train_sites or args.val_site) and root is None:
        raise ValueError("--train-sites/--val-site need --data-root DIR (datasets DIR/<site>)")
    train_dirs = list(args.train or [])
    if args.train_sites:
        train_dirs += [str(root / site_choice(s)) for s in args.train_sites.split(",") if s]
    val_dirs = list(args.val or [])
    if args.val_site:
        val_dirs.append(str(root / site_choice(args.val_site)))
    if not train_dirs or not val_dirs:
        raise ValueError("give training data (--train or --train-sites) and validation data "
                         "(--val or --val-site)")  # fmt: skip
    condition = tuple(c.strip() for c in (args.condition or "").split(",") if c.strip())
    cfg = TrainConfig(train_dirs=tuple(train_dirs), val_dirs=tuple(val_dirs), epochs=args.epochs,
                      batch_size=args.batch_size, lr=args.lr, optimizer=args.optimizer,
                      seed=args.seed, augment=not args.no_augment, device=args.device,
                      num_workers=args.num_workers, crop_size=args.crop_size,
                      mc_samples=args.mc_samples, label_mode=args.label_mode,
                      loss_resolution=args.loss_resolution, dropout=args.dropout,
                      channels_last=args.channels_last, head=args.head,
                      select=args.select, condition=condition,
                      aux_depth=args.aux_depth, aux_target=args.aux_target,
                      high_depth=args.high_depth, init=args.init,
                      distill=args.distill, distill_weight=args.distill_weight,
                      slope_weight=args.slope_weight, aux_slope=args.aux_slope,
                      factored=args.factored)  # fmt: skip
    best = train(cfg, args.out, resume=args.resume, stop_after=args.stop_after)
    print(f"wrote {args.out}/log.csv, last.pt and {best.name}")
    return 0


def site_gallery(shades: dict[str, np.ndarray], real: dict[str, np.ndarray],
                 size: int = 384) -> np.ndarray:  # fmt: skip
    """Shaded sites beside the real OCAMS images, each titled with its grey statistics."""
    panels = []
    for name, img in [*shades.items(), *((f"real {k}", v) for k, v in real.items())]:
        s = reference.grey_statistics(img)
        title = (f"{name}: mean {s['mean']:.0f} med {s['median']:.0f} "
                 f"p99 {s['p99']:.0f} <5 {s['frac_below_5']:.2f}")  # fmt: skip
        panels.append(viz.titled(viz.fit(viz.to_rgb(img), size), title))
    return viz.grid(panels, 3)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``bennu-hd``."""
    ap = argparse.ArgumentParser(prog="bennu-hd", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sites", help="list the TAG-site presets")
    p.set_defaults(func=cmd_sites)

    p = sub.add_parser("terrain", help="generate a procedural DEM")
    _add_scene_args(p)
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--mesh", help="also export a mesh (.ply, .glb or .obj)")
    p.add_argument("--mesh-stride", type=int, default=1, help="keep every n-th DEM vertex")
    p.set_defaults(func=cmd_terrain)

    p = sub.add_parser("hazard", help="ALHAT slope/roughness/safety picture of a site")
    _add_scene_args(p)
    _add_hazard_args(p)
    p.add_argument("--out", default="hazard.png", help="output PNG")
    p.add_argument("--npz", help="also save the maps as .npz")
    p.set_defaults(func=cmd_hazard)

    p = sub.add_parser("demo", help="the main job on the built-in defaults")
    _add_scene_args(p)  # --site: the site of the episodes too
    _add_hazard_args(p)
    p.add_argument("--out", default="demo_out", help="output directory")
    p.add_argument(
        "--episodes",
        type=int,
        default=8,
        help="BennuHD-v0 episodes per agent (0: only the ground-truth figures)",
    )
    p.add_argument(
        "--agents",
        default="nadir,greedy,greedy-uncertainty",
        help="comma-separated agents flown on the same scenes",
    )
    p.add_argument(
        "--env",
        type=env_kv,
        action="append",
        metavar="KEY=VALUE",
        help="BennuHD-v0 config override (repeatable), e.g. --env image_size=128",
    )
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("generate", help="render a dataset of frames, labels and metadata")
    p.add_argument("--site", required=True, help=f"TAG-site preset: {', '.join(terrain.SITES)}")
    p.add_argument("--frames", type=int, required=True, help="number of frames")
    p.add_argument("--seed", type=int, required=True, help="dataset seed")
    p.add_argument("--out", required=True, help="output directory (resumed if it exists)")
    p.add_argument("--size", type=int, default=256, help="image side in pixels")
    p.add_argument("--mode", choices=hz.MODES, default="slope_roughness")
    p.add_argument("--trajectory", choices=("survey", "tag"), default="survey")
    p.add_argument("--camera", choices=("polycam", "mapcam", "samcam"), default=None,
                   help="default: mapcam for survey, samcam for tag")  # fmt: skip
    p.add_argument("--renderer", choices=("pyrender", "raycast"), default="pyrender")
    p.add_argument(
        "--look",
        choices=LOOKS,
        default="legacy",
        help="photometry and sub-cell relief (docs/rendering.md); default legacy",
    )
    p.add_argument(
        "--sun-incidence",
        type=float,
        nargs=2,
        default=list(SUN_INCIDENCE_DEG),
        metavar=("LO", "HI"),
        help="sun incidence range in degrees, drawn "
        f"uniformly (default {SUN_INCIDENCE_DEG[0]:g} {SUN_INCIDENCE_DEG[1]:g})",
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="render the scenes as Ray tasks: a local Ray without ADDRESS, else "
                        "ray.init(address=ADDRESS); excludes --workers > 1")  # fmt: skip
    p.add_argument("--frames-per-scene", type=int, default=8, help="frames per terrain")
    p.add_argument("--extent", type=_positive, default=51.2, help="DEM side in metres")
    p.add_argument("--resolution", type=_positive, default=0.05, help="metres per DEM cell")
    p.add_argument("--terrain-jitter", type=float, default=0.0, metavar="SIGMA",
                   help="scale the site's regolith, clast, crater, pond, texture and slope "
                        "statistics per scene by lognormal factors of this log-sd (default 0: "
                        "the preset)")  # fmt: skip
    p.set_defaults(func=cmd_generate)
    p = sub.add_parser("distributions", help="histograms of datasets' per-frame statistics")
    p.add_argument("datasets", nargs="+", help="directories made by bennu-hd generate")
    p.add_argument("--out", default="distributions.png", help="output PNG")
    p.set_defaults(func=cmd_distributions)

    p = sub.add_parser("export-astrovision", help="write a dataset as an AstroVision sequence")
    p.add_argument("dataset", help="a directory made by bennu-hd generate")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_export_astrovision)

    p = sub.add_parser("train", help="train BICNet on rendered datasets")
    p.add_argument("--train", nargs="+", metavar="DIR", help="training dataset directories")
    p.add_argument("--val", nargs="+", metavar="DIR", help="validation dataset directory")
    p.add_argument("--train-sites", help="comma-separated sites, read from --data-root/<site>")
    p.add_argument("--val-site", help="validation site, read from --data-root/<site>")
    p.add_argument("--data-root", help="directory holding one dataset per site")
    p.add_argument("--out", required=True, help="run directory (log.csv, last.pt, best.pt)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=_positive, default=1e-3, help="base learning rate (poly decay)")
    p.add_argument("--optimizer", choices=("adamw", "sgd"), default="adamw")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--no-augment", action="store_true", help="no flips/rotations/jitter")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--crop-size", type=int, default=None, help="random square training crops")
    p.add_argument("--mc-samples", type=int, default=8, help="MC passes for the threshold")
    p.add_argument("--loss-resolution", choices=("nearest", "full", "soft"), default="nearest",
                   help="labels shrunk to each head (nearest), logits upsampled to the labels "
                   "(full) or block label histograms at each head (soft); full and soft "
                   "supervise every label pixel")  # fmt: skip
    p.add_argument("--dropout", type=float, default=0.5, help="MC-dropout rate of the 7 sites")
    p.add_argument("--channels-last", action="store_true", help="channels_last memory format")
    p.add_argument(
        "--head",
        choices=("official", "hires"),
        default="official",
        help="BICNet topology: the paper's (1/8 logits) or the 1/4-resolution head",
    )
    p.add_argument(
        "--high-depth",
        type=int,
        default=0,
        metavar="N",
        help="N extra 3x3 convs on BICNet's 1/4-resolution high branch (0: the paper's)",
    )
    p.add_argument(
        "--init",
        default=None,
        metavar="CKPT",
        help="start from this bennu-hd checkpoint's tensors wherever name and shape match "
        "(e.g. the hires head's backbone for the paper's topology); the rest is seeded as usual",
    )
    p.add_argument(
        "--distill",
        default=None,
        metavar="CKPT",
        help="also learn this bennu-hd checkpoint's predictions (training only; "
        "perception.distill)",
    )
    p.add_argument(
        "--distill-weight",
        type=float,
        default=0.5,
        metavar="W",
        help="share of the main head's loss given to the teacher's predictions, in (0, 1]",
    )
    p.add_argument(
        "--aux-slope",
        type=float,
        default=0.0,
        metavar="WEIGHT",
        help="weight of a training-only head that scores the safe pixels against those unsafe "
        "by slope alone (the rough ones left out); the main head and inference are unchanged; "
        "0: off",
    )
    p.add_argument(
        "--factored",
        action="store_true",
        help="the main head predicts P(not rough) and P(not steep | not rough), P(safe) their "
        "product, trained on each pixel's hazard cause (needs the full loss and slope & "
        "roughness labels); inference reads P(safe) as before",
    )
    p.add_argument(
        "--slope-weight",
        type=float,
        default=1.0,
        metavar="W",
        help="count each pixel unsafe by slope alone (unsafe in the slope & roughness labels, "
        "safe in the roughness-only ones) W times in the loss; 1: every pixel alike",
    )
    p.add_argument(
        "--condition",
        default=None,
        metavar="NAMES",
        help="comma-separated per-frame scalars fed as input planes after the image "
        "(gsd: the frame's metres per pixel; sun, up: the sun and gravity directions in the "
        "camera frame, three planes each; perception.condition)",
    )
    p.add_argument(
        "--aux-depth",
        type=float,
        default=0.0,
        metavar="WEIGHT",
        help="weight of an auxiliary loss predicting each frame's rendered geometry from the "
        "image (training only; perception.depth_target); 0: off",
    )
    p.add_argument(
        "--aux-target",
        choices=("plane", "relief"),
        default="plane",
        help="the geometry --aux-depth predicts: depth minus its plane, or the local relief",
    )
    p.add_argument(
        "--select",
        choices=("miou", "auroc", "loss"),
        default="miou",
        help="validation score that picks best.pt",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        metavar="EPOCHS",
        help="end this sitting after that many epochs (--resume continues)",
    )
    p.add_argument(
        "--label-mode",
        choices=hz.MODES,
        default=None,
        help="train on this hazard mode's labels (default: the datasets' mode)",
    )
    p.set_defaults(func=cmd_train)

    # Later stages of the data flow add their own commands (imported lazily: no torch here).
    from agents.cli import add_parsers as agent_parsers
    from hd_gym import realism
    from hd_gym.envs import precompute as replay_precompute
    from perception.cli import add_parsers as perception_parsers

    perception_parsers(sub)
    replay_precompute.add_parser(sub)
    realism.add_parser(sub)
    agent_parsers(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bennu-hd`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, FileNotFoundError, ImportError) as exc:  # one clear line, no traceback
        print(f"bennu-hd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

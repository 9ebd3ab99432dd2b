"""``bennu-hd`` perception subcommands: evaluate, experiments, curves, real-images, ship.

bennu-hd evaluate --checkpoint PATH|default --data DIR [--mode M] --out DIR [--name N]
bennu-hd experiments --data-root runs/data --runs runs --out docs/results [--epochs N]
bennu-hd real-images --out docs/real_images.jpg [--checkpoint PATH|default]
bennu-hd ship-checkpoint RUN/last.pt --provenance "COMMAND"   writes the packaged default
bennu-hd curves RUN [RUN ...] --out docs/training_curves.png [--names a,b] [--title T]
    [--epoch-images N,N]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_parsers", "real_image_panels"]


def _load(checkpoint: str) -> tuple[Any, dict[str, Any]]:
    from perception.default import load_default
    from perception.train import load_checkpoint

    return load_default() if checkpoint == "default" else load_checkpoint(checkpoint)


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Evaluate a checkpoint on one labelled dataset; JSON/Markdown/plots into --out."""
    from hd_gym.dataset import Dataset
    from perception.default import check_look
    from perception.evaluate import evaluate, write_report

    model, meta = _load(args.checkpoint)
    for key in ("views", "shifts"):  # inference settings: no weight changes
        if getattr(args, key, None) is not None:
            setattr(model, key, getattr(args, key))
    ds = Dataset(args.data)
    check_look(meta, ds.manifest.get("look", "legacy"), f"the dataset {args.data}",
               origin=f"checkpoint {args.checkpoint}")  # fmt: skip
    threshold = args.threshold if args.threshold is not None else meta.get("entropy_threshold")
    if threshold is None:
        raise ValueError(
            f"{args.checkpoint} has no entropy threshold (unfinished training run): pass "
            "--threshold or finish the run"
        )
    ev = evaluate(model, args.data, threshold=float(threshold), mode=args.mode,
                  samples=args.samples, seed=args.seed)  # fmt: skip
    name = args.name or Path(args.data).name
    paths = write_report({f"{name}/{ev.mode}": ev}, args.out, name=name)
    for unc in ("without", "with"):
        m = ev.pooled[unc]
        print(f"{unc:>7} uncertainty: precision {100 * m['precision']:.2f}  sensitivity "
              f"{100 * m['sensitivity']:.2f}  accuracy {100 * m['accuracy']:.2f}  mIoU "
              f"{100 * m['miou']:.2f}")  # fmt: skip
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def cmd_experiments(args: argparse.Namespace) -> int:
    """Train what is missing and write both experiments' reports."""
    from perception.experiments import run_experiments

    which = tuple(int(w) for w in args.which.split(","))
    results = tuple(r for r in args.results.split(",") if r) if args.results else None
    written = run_experiments(args.data_root, args.runs, args.out, epochs=args.epochs,
                              samples=args.samples, seed=args.seed, which=which,
                              results=results)  # fmt: skip
    for name, paths in written.items():
        print(f"{name}: {paths['md']}")
    return 0


def real_image_panels(model: Any, threshold: float, images: dict[str, np.ndarray], *,
                      size: int = 512, samples: int = 8, seed: int = 0,
                      gsd_m: float | None = None) -> np.ndarray:  # fmt: skip
    """Per real image: image, P(safe), entropy and the screened safety map (green/red).

    ``gsd_m``: the metres per pixel of the resized images, which a model conditioned on the
    GSD needs (the real frames do not record theirs; ValueError without it).
    """
    import cv2

    from hd_gym import viz
    from perception.condition import model_input
    from perception.mc import LN2, mc_predict, screen

    if getattr(model, "condition", ()) and gsd_m is None:
        raise ValueError("this checkpoint is conditioned on the GSD and the real frames do not "
                         "record theirs: give --gsd METRES (of the resized image)")  # fmt: skip
    frame = None if gsd_m is None else {"gsd_m": float(gsd_m)}

    rows = []
    for name, img in images.items():
        small = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
        res = mc_predict(model, model_input(model, small, frame), samples=samples, seed=seed)
        pred, screened = screen(res.prob_safe, res.entropy, threshold)
        cells = [
            viz.titled(viz.to_rgb(small), f"{name} (real OCAMS, {img.shape[1]} px -> {size})"),
            viz.titled(viz.colorize(res.prob_safe, 0.0, 1.0), "P(safe)"),
            viz.titled(viz.colorize(res.entropy, 0.0, LN2), f"entropy (threshold {threshold:.3f})"),
            viz.titled(
                viz.blend(viz.to_rgb(small), viz.safety_rgb(pred), 0.5),
                f"safe with uncertainty ({100 * pred.mean():.0f} %; screened "
                f"{100 * screened.mean():.0f} %)",
            ),
        ]
        rows.append(viz.grid(cells, 4))
    return viz.grid(rows, 1)


def cmd_real_images(args: argparse.Namespace) -> int:
    """Run the model on the real Bennu images in ../shared/data/astrovision."""
    from hd_gym import viz
    from hd_gym.reference import real_images

    images = real_images()
    if not images:
        raise ValueError("no real images found (expected ../shared/data/astrovision/*.png)")
    model, meta = _load(args.checkpoint)
    fig = real_image_panels(model, float(meta["entropy_threshold"]), images, size=args.size,
                            samples=args.samples, seed=args.seed, gsd_m=args.gsd)  # fmt: skip
    print(f"wrote {viz.save_png(args.out, fig)}")
    return 0


def cmd_ship(args: argparse.Namespace) -> int:
    """Slim a finished training checkpoint into the packaged default."""
    from perception.default import DEFAULT_CHECKPOINT, export_checkpoint

    out = export_checkpoint(args.checkpoint, args.out or DEFAULT_CHECKPOINT,
                            provenance=args.provenance)  # fmt: skip
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


def cmd_views(args: argparse.Namespace) -> int:
    """Write a checkpoint that predicts with a dihedral test-time ensemble."""
    from perception.default import with_views

    out = with_views(args.checkpoint, args.out, args.views, shifts=args.shifts,
                     train_dirs=args.train, val_dirs=args.val)  # fmt: skip
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB, views {args.views}, "
          f"shifts {args.shifts})")  # fmt: skip
    return 0


def cmd_curves(args: argparse.Namespace) -> int:
    """Draw the training curves of runs (directories or log.csv files) and summarise each."""
    from perception import curves

    names = [n.strip() for n in args.names.split(",")] if args.names else None
    names = names or curves.run_names(args.runs)
    if len(names) != len(args.runs) or len(set(names)) != len(names):
        raise ValueError(f"need {len(args.runs)} distinct legend names, one a run: got {names}")
    runs = dict(zip(names, args.runs, strict=True))
    logs = {name: curves.read_log(run) for name, run in runs.items()}  # clear errors before drawing
    kw: dict[str, Any] = {"title": args.title} if args.title else {}  # else the default title
    if args.epoch_images:
        counts = [c.strip() for c in args.epoch_images.split(",")]
        if len(counts) != len(names) or not all(c.isdigit() for c in counts):
            raise ValueError(f"--epoch-images needs {len(names)} comma-separated positive "
                             f"integers, one a run: got {args.epoch_images!r}")  # fmt: skip
        kw["epoch_images"] = dict(zip(names, map(int, counts), strict=True))
    out = curves.training_curves_png(runs, args.out, **kw)
    for name, log in logs.items():
        print(curves.format_summary(name, curves.summarize(log)))
    print(f"wrote {out}")
    return 0


def add_parsers(sub: Any) -> None:
    """Add the perception subcommands to the ``bennu-hd`` subparsers ``sub``."""
    from hd_gym.hazard import MODES

    p = sub.add_parser("evaluate", help="the paper's metrics of a checkpoint on a dataset")
    p.add_argument("--checkpoint", default="default", help="a .pt file, or 'default'")
    p.add_argument("--data", required=True, help="a labelled dataset (bennu-hd generate)")
    p.add_argument("--mode", choices=MODES, default=None, help="label mode (default: dataset's)")
    p.add_argument("--out", required=True, help="report directory")
    p.add_argument("--name", default=None, help="report name (default: the dataset's name)")
    p.add_argument("--samples", type=int, default=8, help="MC-dropout passes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threshold", type=float, default=None,
                   help="entropy threshold (default: the checkpoint's)")  # fmt: skip
    p.add_argument("--views", type=int, default=None, choices=(1, 2, 4, 8),
                   help="dihedral views of the MC passes (default: the checkpoint's); the "
                   "entropy threshold stays the checkpoint's (`bennu-hd views` recomputes it)",
                   )  # fmt: skip
    p.add_argument("--shifts", type=int, default=None, choices=(1, 2, 4),
                   help="logit-grid phases of the MC passes (default: the checkpoint's); as "
                   "--views, the threshold stays the checkpoint's")  # fmt: skip
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("experiments", help="the paper's experiments 1 and 2 (trains if needed)")
    p.add_argument("--data-root", required=True, help="datasets: <site>/ and tag/")
    p.add_argument("--runs", required=True, help="training runs directory")
    p.add_argument("--out", required=True, help="report directory, e.g. docs/results")
    p.add_argument(
        "--epochs",
        type=int,
        default=None,
        help="epochs of every run (default: each run's own, perception.experiments.RUNS)",
    )
    p.add_argument("--results", default=None,
                   help="comma-separated rows to compute, e.g. sandpiper/slope_roughness,tag/nko "
                   "(default: every row of the chosen experiments)")  # fmt: skip
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--which", default="1,2", help="experiments to run: 1, 2 or 1,2")
    p.set_defaults(func=cmd_experiments)

    p = sub.add_parser("real-images", help="BICNet on the real OSIRIS-REx images")
    p.add_argument("--out", required=True, help="PNG path")
    p.add_argument("--checkpoint", default="default")
    p.add_argument("--size", type=int, default=512, help="resize the 1024 px images to this")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gsd", type=float, default=None, metavar="METRES",
                   help="metres per pixel of the resized image, for a checkpoint conditioned "
                   "on the GSD (the real frames do not record it)")  # fmt: skip
    p.set_defaults(func=cmd_real_images)

    p = sub.add_parser("ship-checkpoint", help="write a finished run as the packaged default")
    p.add_argument("checkpoint", help="RUN/last.pt of a finished training run")
    p.add_argument("--provenance", required=True, help="the command that trained it")
    p.add_argument("--out", default=None, help="default: perception/weights/bicnet_default.pt")
    p.set_defaults(func=cmd_ship)

    p = sub.add_parser(
        "views", help="a checkpoint that pools its MC passes over image symmetries and grid phases"
    )
    p.add_argument("checkpoint", help="a finished or shipped checkpoint (.pt)")
    p.add_argument("--views", type=int, required=True, choices=(1, 2, 4, 8),
                   help="dihedral views the MC passes are spread over (1: the paper's)",
                   )  # fmt: skip
    p.add_argument("--shifts", type=int, default=1, choices=(1, 2, 4),
                   help="phases of the logit grid (half-cell shifts) the passes are also spread "
                   "over (1: none, the paper's)")  # fmt: skip
    p.add_argument("--out", required=True, help="the new checkpoint (.pt)")
    p.add_argument("--train", nargs="+", default=None, metavar="DIR",
                   help="the run's training datasets (default: the recorded ones), for the "
                   "entropy threshold")  # fmt: skip
    p.add_argument("--val", nargs="+", default=None, metavar="DIR",
                   help="its validation datasets (default: the recorded ones), for the "
                   "temperature")  # fmt: skip
    p.set_defaults(func=cmd_views)

    p = sub.add_parser("curves", help="training curves of runs as one PNG/JPEG figure")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories or log.csv files")
    p.add_argument("--out", required=True, help="figure path, .png or .jpg")
    p.add_argument("--names", default=None, help="comma-separated legend names, one a run")
    p.add_argument("--title", default=None, help="figure title")
    p.add_argument("--epoch-images", default=None, metavar="N,N,...",
                   help="training images per epoch, one a run: the x axis becomes images seen, "
                   "so runs over datasets of different sizes compare at equal cost")  # fmt: skip
    p.set_defaults(func=cmd_curves)

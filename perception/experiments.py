"""The paper's two experiments, reproduced on the project's synthetic sites by one call.

Experiment 1 (Sandpiper): a model trained on Nightingale, Kingfisher and Osprey (NKO) is
tested on Sandpiper, once with slope-and-roughness labels and once with a model trained and
tested on roughness-only labels. Experiment 2 (TAG): the NKO model and a model trained on
Kingfisher, Osprey and Sandpiper (KOS) are tested on the TAG descent sequence over
Nightingale. :func:`run_experiments` trains whatever run is missing (resuming interrupted
ones), evaluates the final (last-epoch) checkpoints -- no model selection on a test set -- and
writes ``experiment1.*`` and ``experiment2.*`` with the paper's figures beside ours.

The datasets are those of ``scripts/experiments.sh`` (``bennu-hd generate``): one directory per
survey site under ``data_root`` and the TAG sequence in ``data_root/tag``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from perception.default import DEFAULT_CHECKPOINT
from perception.evaluate import Evaluation, evaluate, write_report
from perception.train import (
    TrainConfig,
    checkpoint_meta,
    load_checkpoint,
    manifest_sha256,
    train,
)

__all__ = ["RUNS", "RunSpec", "run_experiments", "trained_checkpoint"]


@dataclass(frozen=True)
class RunSpec:
    """One training run of the experiments: training sites, validation site, label mode."""

    name: str
    train_sites: tuple[str, ...]
    val_site: str
    label_mode: str | None = None  # None: the datasets' own mode (slope & roughness)
    epochs: int = 15


# NKO is the shipped default (15 epochs); the two comparison runs train 8 epochs to fit a
# 2-core CPU budget (NKO's validation mIoU moved by under 0.02 between epochs 8 and 15).
RUNS: dict[str, RunSpec] = {
    "nko": RunSpec("nko", ("nightingale", "kingfisher", "osprey"), "sandpiper", epochs=15),
    "nko_roughness": RunSpec(
        "nko_roughness",
        ("nightingale", "kingfisher", "osprey"),
        "sandpiper",
        "roughness_only",
        epochs=8,
    ),
    "kos": RunSpec("kos", ("kingfisher", "osprey", "sandpiper"), "nightingale", epochs=8),
}


def trained_checkpoint(
    spec: RunSpec,
    data_root: str | os.PathLike[str],
    runs_root: str | os.PathLike[str],
    *,
    epochs: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> Path:
    """``runs_root/<name>/last.pt``, training (or resuming) the run when it is not finished.

    ``epochs`` overrides the run's own number of epochs. When the run has not been trained
    here but the shipped default checkpoint is this very run -- same sites, label mode, epochs
    and seed, and the sha256 of every training and validation manifest equal to the ones it
    recorded (the datasets are deterministic in their seed) -- the shipped file is used.
    """
    epochs = spec.epochs if epochs is None else epochs
    root = Path(data_root)
    out = Path(runs_root) / spec.name
    last = out / "last.pt"
    if last.is_file():
        meta = checkpoint_meta(last)
        if meta.get("entropy_threshold") is not None and meta.get("epoch", 0) >= epochs:
            return last
    elif _is_shipped_run(spec, root, epochs, seed):
        return DEFAULT_CHECKPOINT
    cfg = TrainConfig(
        train_dirs=tuple(str(root / s) for s in spec.train_sites),
        val_dirs=(str(root / spec.val_site),),
        epochs=epochs,
        seed=seed,
        label_mode=spec.label_mode,
    )
    train(cfg, out, resume=last.is_file(), progress=progress)
    return last


def _is_shipped_run(spec: RunSpec, root: Path, epochs: int, seed: int) -> bool:
    """Whether the shipped checkpoint was trained by ``spec`` on the datasets under ``root``."""
    if not DEFAULT_CHECKPOINT.is_file():
        return False
    meta = checkpoint_meta(DEFAULT_CHECKPOINT)
    cfg = meta.get("config", {})
    want = [*spec.train_sites, spec.val_site]
    have = [Path(d).name for d in [*cfg.get("train_dirs", []), *cfg.get("val_dirs", [])]]
    if (
        have != want
        or cfg.get("label_mode") != spec.label_mode
        or cfg.get("epochs") != epochs
        or cfg.get("seed") != seed
        or meta.get("entropy_threshold") is None
    ):
        return False
    recorded = {Path(k).name: v for k, v in meta.get("manifests", {}).items()}
    for site in want:
        manifest = root / site / "manifest.json"
        if not manifest.is_file() or recorded.get(site) != manifest_sha256(root / site):
            return False
    return True


def _eval(loaded: tuple, data: Path, mode: str, samples: int, seed: int,
          progress: bool) -> Evaluation:  # fmt: skip
    model, meta = loaded
    return evaluate(
        model,
        data,
        threshold=float(meta["entropy_threshold"]),
        mode=mode,
        samples=samples,
        seed=seed,
        progress=progress,
    )


def run_experiments(
    data_root: str | os.PathLike[str],
    runs_root: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    epochs: int | None = None,
    samples: int = 8,
    seed: int = 0,
    which: tuple[int, ...] = (1, 2),
    progress: bool = True,
) -> dict[str, dict[str, Path]]:
    """Train what is missing, evaluate, and write both experiments' reports into ``out_dir``."""
    root = Path(data_root)
    names = ["nko", *(["nko_roughness"] if 1 in which else []), *(["kos"] if 2 in which else [])]
    for name in names:
        if not (root / RUNS[name].val_site).is_dir():
            raise ValueError(
                f"{root / RUNS[name].val_site} is missing: generate the datasets first "
                "(scripts/experiments.sh)"
            )
    tag = root / "tag"
    if 2 in which and not tag.is_dir():  # before any training, not after it
        raise ValueError(f"{tag} is missing: generate the TAG sequence first")
    paths = {n: trained_checkpoint(RUNS[n], root, runs_root, epochs=epochs, seed=seed,
                                   progress=progress) for n in names}  # fmt: skip
    ckpts = {n: load_checkpoint(p) for n, p in paths.items()}  # each model built once
    written: dict[str, dict[str, Path]] = {}
    if 1 in which:
        res = {
            "sandpiper/slope_roughness": _eval(
                ckpts["nko"], root / "sandpiper", "slope_roughness", samples, seed, progress
            ),
            "sandpiper/roughness_only": _eval(
                ckpts["nko_roughness"],
                root / "sandpiper",
                "roughness_only",
                samples,
                seed,
                progress,
            ),
        }
        written["experiment1"] = write_report(
            res,
            out_dir,
            name="experiment1",
            notes="Models: NKO (slope & roughness labels) and NKO trained on roughness-only "
            "labels, last epoch; test: the Sandpiper survey set.",
        )
    if 2 in which:
        res = {
            "tag/nko": _eval(ckpts["nko"], tag, "slope_roughness", samples, seed, progress),
            "tag/kos": _eval(ckpts["kos"], tag, "slope_roughness", samples, seed, progress),
        }
        written["experiment2"] = write_report(
            res,
            out_dir,
            name="experiment2",
            notes="Models: NKO and KOS, last epoch; test: the TAG descent over Nightingale.",
        )
    return written

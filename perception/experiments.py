"""The paper's two experiments, reproduced on the project's synthetic sites by one call.

Experiment 1 (Sandpiper): a model trained on Nightingale, Kingfisher and Osprey (NKO) is
tested on Sandpiper, once with slope-and-roughness labels and once with a model trained and
tested on roughness-only labels. Experiment 2 (TAG): the NKO model and a model trained on
Kingfisher, Osprey and Sandpiper (KOS) are tested on the TAG descent sequence over
Nightingale. :func:`run_experiments` trains whatever run is missing (resuming interrupted
ones), evaluates each run's ``best.pt`` -- chosen by validation AUROC on held-out terrain seeds
of the run's own training sites (``<site>_val``), never on a test set -- and writes
``experiment1.*`` and ``experiment2.*`` with the paper's figures beside ours.

The datasets are those of ``scripts/experiments.sh`` (``bennu-hd generate``): one directory per
survey site under ``data_root`` (seed 0), a validation set per training site in
``data_root/<site>_val`` (seed 1, other terrain) and the TAG sequence in ``data_root/tag``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from hd_gym.dataset import manifest_digests
from perception.default import DEFAULT_CHECKPOINT
from perception.evaluate import Evaluation, evaluate, write_report
from perception.train import (
    TrainConfig,
    checkpoint_meta,
    load_checkpoint,
    train,
)

__all__ = ["RUNS", "RunSpec", "run_experiments", "trained_checkpoint"]


# The training regime of every run (TrainConfig fields), chosen on validation: every label
# pixel supervised, channels_last, best.pt by validation AUROC, the higher-resolution head
# (it beat the paper's topology on validation: AUROC 0.868 against 0.817); docs/training.md.
REGIME: dict[str, object] = {
    "loss_resolution": "full",
    "channels_last": True,
    "select": "auroc",
    "dropout": 0.1,
    "head": "hires",
}
# epochs of every run: the hires NKO run's validation AUROC gains 0.003 over its last 20
EPOCHS = 60
NKO = ("nightingale", "kingfisher", "osprey")


@dataclass(frozen=True)
class RunSpec:
    """One training run: training sites, validation datasets, label mode and length.

    ``val_sets`` name dataset directories under the data root; by default the held-out seeds
    of the training sites, ``<site>_val``.
    """

    name: str
    train_sites: tuple[str, ...]
    val_sets: tuple[str, ...] = ()
    label_mode: str | None = None  # None: the datasets' own mode (slope & roughness)
    epochs: int = EPOCHS

    def __post_init__(self) -> None:
        if not self.val_sets:
            object.__setattr__(self, "val_sets", tuple(f"{s}_val" for s in self.train_sites))


RUNS: dict[str, RunSpec] = {
    "nko": RunSpec("nko", NKO),
    "nko_roughness": RunSpec("nko_roughness", NKO, label_mode="roughness_only"),
    "kos": RunSpec("kos", ("kingfisher", "osprey", "sandpiper")),
}
# which run each result needs
RESULTS: dict[str, str] = {
    "sandpiper/slope_roughness": "nko",
    "sandpiper/roughness_only": "nko_roughness",
    "tag/nko": "nko",
    "tag/kos": "kos",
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
    """``runs_root/<name>/best.pt``, training (or resuming) the run when it is not finished.

    ``epochs`` overrides the run's own number of epochs. When the run has not been trained
    here but the shipped default checkpoint is this very run -- same sites, validation sets,
    label mode, epochs and seed, and the sha256 of every training and validation manifest
    equal to the ones it recorded (the datasets are deterministic in their seed) -- the shipped
    file is used.
    """
    epochs = spec.epochs if epochs is None else epochs
    root = Path(data_root)
    out = Path(runs_root) / spec.name
    last, best = out / "last.pt", out / "best.pt"
    if last.is_file():
        meta = checkpoint_meta(last)
        _check_run_regime(spec, last, meta.get("config", {}), seed)
        if meta.get("entropy_threshold") is not None and meta.get("epoch", 0) >= epochs:
            return best
    elif _is_shipped_run(spec, root, epochs, seed):
        return DEFAULT_CHECKPOINT
    cfg = TrainConfig(
        train_dirs=tuple(str(root / s) for s in spec.train_sites),
        val_dirs=tuple(str(root / v) for v in spec.val_sets),
        epochs=epochs,
        seed=seed,
        label_mode=spec.label_mode,
        **REGIME,  # type: ignore[arg-type]
    )
    train(cfg, out, resume=last.is_file(), progress=progress)
    return best


def _regime_differences(spec: RunSpec, cfg: dict, seed: int,
                        epochs: int | None = None) -> list[str]:  # fmt: skip
    """The settings in which a run's recorded TrainConfig ``cfg`` differs from ``spec``.

    A config from before the ``head`` setting reads as the paper's topology; ``epochs`` is
    compared only when given (a finished run may be resumed to a longer schedule).
    """
    want = {**REGIME, "label_mode": spec.label_mode, "seed": seed}
    if epochs is not None:
        want["epochs"] = epochs
    have_cfg = {"head": "official", **cfg}  # runs from before the setting: the paper's topology
    diffs = [f"{k}={have_cfg.get(k)!r} (want {v!r})" for k, v in want.items()
             if have_cfg.get(k) != v]  # fmt: skip
    have = [Path(d).name for d in [*cfg.get("train_dirs", []), *cfg.get("val_dirs", [])]]
    if have != [*spec.train_sites, *spec.val_sets]:
        diffs.append(f"datasets {have} (want {[*spec.train_sites, *spec.val_sets]})")
    return diffs


def _check_run_regime(spec: RunSpec, last: Path, cfg: dict, seed: int) -> None:
    """ValueError when the run in ``last``'s directory was trained under another regime."""
    diffs = _regime_differences(spec, cfg, seed)
    if diffs:
        raise ValueError(
            f"{last} was trained with {'; '.join(diffs)}: it is a run of another regime "
            "(perception.experiments.REGIME). Pass another runs directory (--runs) or move "
            "that run away; it is never resumed or reused under different settings"
        )


def _is_shipped_run(spec: RunSpec, root: Path, epochs: int, seed: int) -> bool:
    """Whether the shipped checkpoint was trained by ``spec`` on the datasets under ``root``."""
    if not DEFAULT_CHECKPOINT.is_file():
        return False
    meta = checkpoint_meta(DEFAULT_CHECKPOINT)
    if meta.get("entropy_threshold") is None or _regime_differences(
        spec, meta.get("config", {}), seed, epochs
    ):
        return False
    want = [*spec.train_sites, *spec.val_sets]
    recorded = {Path(k).name: v for k, v in meta.get("manifests", {}).items()}
    for site in want:
        manifest = root / site / "manifest.json"
        if not manifest.is_file() or recorded.get(site) not in manifest_digests(root / site):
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
    results: tuple[str, ...] | None = None,
    progress: bool = True,
) -> dict[str, dict[str, Path]]:
    """Train what is missing, evaluate, and write the experiments' reports into ``out_dir``.

    ``results`` restricts the rows to some keys of :data:`RESULTS` (and so the runs trained:
    e.g. ``("sandpiper/slope_roughness", "tag/nko")`` needs only NKO); default all rows of the
    experiments in ``which``.
    """
    root = Path(data_root)
    keys = [k for k in RESULTS if (1 in which and k.startswith("sandpiper/"))
            or (2 in which and k.startswith("tag/"))]  # fmt: skip
    if results is not None:
        unknown = sorted(set(results) - set(RESULTS))
        if unknown:
            raise ValueError(f"unknown result(s) {', '.join(unknown)}; choose from "
                             f"{', '.join(RESULTS)}")  # fmt: skip
        keys = [k for k in keys if k in results]
    names = list(dict.fromkeys(RESULTS[k] for k in keys))
    for name in names:
        for d in (*RUNS[name].train_sites, *RUNS[name].val_sets):
            if not (root / d).is_dir():
                raise ValueError(
                    f"{root / d} is missing: generate the datasets first (scripts/experiments.sh)"
                )
    tag = root / "tag"
    if any(k.startswith("tag/") for k in keys) and not tag.is_dir():  # before any training
        raise ValueError(f"{tag} is missing: generate the TAG sequence first")
    paths = {n: trained_checkpoint(RUNS[n], root, runs_root, epochs=epochs, seed=seed,
                                   progress=progress) for n in names}  # fmt: skip
    ckpts = {n: load_checkpoint(p) for n, p in paths.items()}  # each model built once
    data = {
        "sandpiper/slope_roughness": (root / "sandpiper", "slope_roughness"),
        "sandpiper/roughness_only": (root / "sandpiper", "roughness_only"),
        "tag/nko": (tag, "slope_roughness"),
        "tag/kos": (tag, "slope_roughness"),
    }
    res = {k: _eval(ckpts[RESULTS[k]], data[k][0], data[k][1], samples, seed, progress)
           for k in keys}  # fmt: skip
    written: dict[str, dict[str, Path]] = {}
    lengths = sorted({RUNS[n].epochs if epochs is None else epochs for n in names})
    chosen = ("best.pt by validation AUROC on held-out seeds of the training sites, BICNet "
              f"head {REGIME.get('head', 'official')!r}, "
              f"{' / '.join(map(str, lengths))} epochs")  # fmt: skip
    one = {k: v for k, v in res.items() if k.startswith("sandpiper/")}
    if one:
        written["experiment1"] = write_report(
            one,
            out_dir,
            name="experiment1",
            notes=(
                "Models: NKO (slope & roughness labels)"
                + (" and NKO trained on roughness-only labels" if len(one) > 1 else "")
                + f", {chosen}; test: the Sandpiper survey set."
            ),
        )
    two = {k: v for k, v in res.items() if k.startswith("tag/")}
    if two:
        written["experiment2"] = write_report(
            two,
            out_dir,
            name="experiment2",
            notes=f"Models: {' and '.join(k.split('/')[1].upper() for k in two)}, {chosen}; "
            "test: the TAG descent over Nightingale (scene 0 of the Nightingale survey set).",
        )
    return written

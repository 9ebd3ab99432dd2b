"""The BICNet checkpoint shipped with the package, and how a training run becomes one.

``load_default()`` reads ``perception/weights/bicnet_default.pt``: a checkpoint produced by
``bennu-hd train`` on the project's own synthetic sites and slimmed by :func:`export_checkpoint`
(no optimiser state; weights stored as float16 and returned as float32). The file's
``provenance`` entry records the command that trained it. No download is ever made.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from hd_gym.files import write_atomic
from perception.bicnet import BICNet, check_shifts, check_views
from perception.train import (
    _sha256,
    dataset_looks,
    entropy_threshold,
    load_checkpoint,
    manifest_sha256,
    validation_temperature,
)

__all__ = ["DEFAULT_CHECKPOINT", "check_look", "export_checkpoint", "load_default", "with_views"]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "bicnet_default.pt"


def export_checkpoint(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    provenance: str,
    half: bool = True,
) -> Path:
    """Write a slim copy of the training checkpoint ``src`` to ``dst``; returns ``dst``.

    Drops the optimiser and scheduler state, stores floating-point tensors as float16 when
    ``half`` (about 13 MB instead of 27 MB; :func:`perception.train.load_checkpoint` restores
    float32) and records ``provenance`` (the command that made the run). ValueError when
    ``src`` is not a finished bennu-hd checkpoint (no entropy threshold yet).
    """
    model, meta = load_checkpoint(src)
    if meta.get("entropy_threshold") is None:
        raise ValueError(
            f"{src} has no entropy threshold: the training run did not finish; train to the "
            "last epoch (or resume it) before exporting"
        )
    state = {
        k: (v.half() if half and v.is_floating_point() else v).clone()
        for k, v in model.state_dict().items()
    }
    payload: dict[str, Any] = {**meta, "model": state, "provenance": provenance}
    payload.pop("history", None)
    buf = io.BytesIO()
    torch.save(payload, buf)
    out = Path(dst)
    write_atomic(out, buf.getvalue())
    return out


def load_default(device: str | torch.device = "cpu") -> tuple[BICNet, dict[str, Any]]:
    """The shipped BICNet (eval mode, float32, on ``device``) and its metadata.

    ``meta["entropy_threshold"]`` is the paper's uncertainty threshold for
    :func:`perception.screen`; ``meta["provenance"]`` the command that trained it.
    """
    if not DEFAULT_CHECKPOINT.is_file():
        raise FileNotFoundError(
            f"the shipped checkpoint {DEFAULT_CHECKPOINT} is missing: the installation is "
            "incomplete (reinstall bennu-hd, or pass a checkpoint path explicitly)"
        )
    return load_checkpoint(DEFAULT_CHECKPOINT, device=device)


def check_look(meta: dict[str, Any], look: str, what: str, origin: str = "the checkpoint") -> None:
    """ValueError when the checkpoint of ``meta`` records the looks it was trained on
    (``looks``) and ``look``, the look of the frames it is about to read (``what``), is not one of
    them: a model reads the look it learnt (an ``ocams`` model scores 0.41 AUROC on legacy frames).
    Checkpoints that record no looks (written before they did) are not checked."""
    looks = meta.get("looks")
    if looks and str(look) not in looks:
        raise ValueError(
            f"{origin} was trained on {'/'.join(looks)} renders but {what} is rendered in the "
            f"{look!r} look; pass a checkpoint trained on {look!r} renders, or render in the "
            f"{looks[0]!r} look (look={looks[0]!r}, `--look {looks[0]}`)"
        )


def _recorded_datasets(meta: dict[str, Any], dirs: Any, key: str, src: Any) -> list[Any]:
    """The datasets of ``dirs`` (default the run's ``config[key]``), each checked to be one the
    run recorded under ``key`` (its manifest's sha256; the directory may have moved)."""
    from hd_gym.dataset import Dataset

    recorded_dirs = list((meta.get("config") or {}).get(key) or [])
    dirs = list(dirs if dirs is not None else recorded_dirs)
    if not dirs:
        raise ValueError(f"{src} records no {key}: pass the run's datasets explicitly")
    manifests = {str(Path(k).resolve()): v for k, v in (meta.get("manifests") or {}).items()}
    allowed = {manifests[str(Path(d).resolve())] for d in recorded_dirs
               if str(Path(d).resolve()) in manifests}  # fmt: skip
    out = []
    for d in dirs:
        if not (Path(d) / "manifest.json").is_file():
            raise ValueError(
                f"{d} is not a dataset: {src} was made on its {key}; regenerate them from "
                "their seeds (the run's command is in the checkpoint's provenance)"
            )
        if allowed and manifest_sha256(d) not in allowed:
            raise ValueError(
                f"{d} is not one of the {key} {src} was made on (no recorded manifest has its "
                "sha256): pass those datasets, regenerated with the run's command if need be"
            )
        out.append(Dataset(d))
    return out


def with_views(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    views: int,
    *,
    shifts: int = 1,
    train_dirs: Any = None,
    val_dirs: Any = None,
) -> Path:
    """Write ``src`` as a checkpoint that predicts with a ``views``-symmetry dihedral ensemble
    over ``shifts`` phases of the logit grid (:func:`perception.mc.mc_predict`).

    The weights are unchanged. What depends on how the model predicts is recomputed with the
    new inference as training computes it: the entropy threshold (mean MC predictive entropy
    over the run's ``threshold_images`` training images, same seed) and the temperature
    (fitted on the validation datasets). ``train_dirs`` / ``val_dirs`` default to the run's
    recorded ones and must match the manifests it recorded. ``provenance`` gains a line;
    ``looks`` is filled from the training datasets where the checkpoint lacks it.
    """
    views, shifts = check_views(views), check_shifts(shifts)
    model, meta = load_checkpoint(src)
    raw = torch.load(src, map_location="cpu", weights_only=True)
    cfg = meta.get("config") or {}
    train = _recorded_datasets(meta, train_dirs, "train_dirs", src)
    val = _recorded_datasets(meta, val_dirs, "val_dirs", src)
    model.views, model.shifts = views, shifts
    seed, samples = int(cfg.get("seed", 0)), int(cfg.get("mc_samples", 8))
    condition = tuple(cfg.get("condition") or ())
    threshold = entropy_threshold(model, train, samples=samples,
                                  max_images=int(cfg.get("threshold_images", 64)), seed=seed,
                                  condition=condition)  # fmt: skip
    temperature = validation_temperature(
        model, val, samples=samples, seed=seed, mode=cfg.get("label_mode"), condition=condition
    )
    src_sha = _sha256(Path(src))
    arch = dict(meta["arch"])
    for key, value in (("views", views), ("shifts", shifts)):
        arch.pop(key, None)
        if value != 1:
            arch[key] = value
    how = f"{views}, shifts={shifts}" if shifts != 1 else f"{views}"
    note = (f"with_views({how}) of {Path(src).name} (sha256 {src_sha[:12]}): weights unchanged, "
            "entropy threshold and temperature recomputed under that inference")  # fmt: skip
    old = meta.get("provenance")
    payload: dict[str, Any] = {
        **raw,  # the weights as stored, bit for bit
        "looks": meta.get("looks") or dataset_looks(train),
        "arch": arch,
        "entropy_threshold": threshold,
        "temperature": temperature,
        "provenance": f"{old}\n{note}" if old else note,
    }
    for k in ("optimizer", "scheduler", "history"):
        payload.pop(k, None)
    buf = io.BytesIO()
    torch.save(payload, buf)
    out = Path(dst)
    write_atomic(out, buf.getvalue())
    return out

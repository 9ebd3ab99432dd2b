"""Training BICNet on rendered bennu-hd datasets (leave-one-site-out friendly).

:func:`train` fits a :class:`perception.bicnet.BICNet` with the cascade loss on one or more
training datasets and validates on separate datasets every epoch (argmax predictions, no MC),
writing ``log.csv``, ``last.pt`` and ``best.pt`` (best validation mIoU) into the run directory.
Optimisers: AdamW or SGD (momentum 0.9), both with ICNet's poly learning-rate schedule
``lr * (1 - iteration / total) ** 0.9`` stepped every iteration.

Determinism: the model initialisation, every epoch's shuffling, augmentation (flips,
90-degree rotations, crops, brightness/gamma jitter) and training dropout masks are drawn from
generators seeded by ``(seed, epoch)``, so the same configuration gives the same run and a run
resumed from ``last.pt`` continues exactly like an uninterrupted one (bit-identical on CPU).
Torch's global RNG state of the caller is restored afterwards.

After the last epoch, the paper's uncertainty threshold is computed for each checkpoint: the
mean predictive entropy of MC-dropout predictions (``mc_samples`` passes) over at most
``threshold_images`` training images, stored as ``entropy_threshold``; and the temperature of
the MC-mean P(safe) fitted on the validation datasets (:func:`validation_temperature`), stored
as ``temperature``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import ConcatDataset, DataLoader
from tqdm import tqdm

from hd_gym.dataset import MODES as HAZARD_MODES
from hd_gym.dataset import Dataset
from hd_gym.files import write_atomic
from perception.bicnet import (
    CASCADE_WEIGHTS,
    HEADS,
    LOSS_RESOLUTIONS,
    BICNet,
    cascade_loss,
    check_high_depth,
    factored_loss,
    slope_alone_loss,
)
from perception.condition import (
    check_condition,
    condition_values,
    conditioned,
    direction_pairs,
    plane_count,
    spatial_matrix,
    turned,
)
from perception.curves import LOG_COLUMNS
from perception.depth_target import TARGETS, depth_loss, frame_target
from perception.distill import distill_loss, teacher_probabilities
from perception.mc import mc_predict
from perception.metrics import IGNORE_LABEL, SafetyCounts, ScoreHistogram, slope_alone_coded

__all__ = [
    "CHECKPOINT_FORMAT",
    "InitReport",
    "TrainConfig",
    "augment_batch",
    "augment_conditioned",
    "augment_with_targets",
    "checkpoint_meta",
    "dataset_looks",
    "init_from",
    "load_checkpoint",
    "manifest_sha256",
    "train",
]

CHECKPOINT_FORMAT = "bennu-hd-bicnet-1"
OPTIMIZERS = ("adamw", "sgd")
# Validation scores that can pick best.pt (higher is better; val_loss is negated).
SELECT_METRICS = ("miou", "auroc", "loss")
DEVICES = ("auto", "cpu", "cuda")
# Config fields that may change when resuming (they do not change the result on one device).
RESUMABLE_CHANGES = frozenset({"epochs", "device", "num_workers"})
_STREAM_INIT, _STREAM_SHUFFLE, _STREAM_AUGMENT, _STREAM_DROPOUT, _STREAM_THRESHOLD = range(5)


def _paths(value: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> tuple[str, ...]:
    if isinstance(value, (str, os.PathLike)):
        return (os.fspath(value),)
    return tuple(os.fspath(v) for v in value)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (stored in every checkpoint).

    ``train_dirs``/``val_dirs``: dataset directories (a single path is accepted too); all must
    share one hazard mode. ``crop_size`` (a multiple of 32) trains on random square crops,
    otherwise on the full images (whose sides must then be multiples of 32 and equal across
    the training datasets). ``brightness`` is the half-width of the multiplicative brightness
    jitter and ``gamma`` of the log-gamma jitter (image only). ``device="auto"`` uses CUDA when
    available. ``mc_samples``/``threshold_images`` set the MC-dropout entropy threshold.
    ``label_mode`` trains on another hazard mode's labels than the datasets' own (every
    dataset stores the labels of both modes); ``None`` keeps the datasets' mode.
    ``loss_resolution``: ``"nearest"`` (labels shrunk to each head, the recipe of the shipped
    checkpoint) or ``"full"`` (logits upsampled to the labels: every label pixel counts;
    :func:`perception.bicnet.cascade_loss`). ``channels_last`` trains in that memory format
    (faster convolutions on CPU; ``bench/bench_train.py``). ``head``: the BICNet topology
    (``"official"`` or the higher-resolution ``"hires"``; :class:`perception.bicnet.BICNet`).
    ``select``: the validation score that picks ``best.pt`` (``"miou"`` of argmax, ``"auroc"``
    of P(safe), or ``"loss"``, the validation cross entropy). ``condition``: per-frame scalars
    given to the network as constant input planes after the image (``("gsd",)``: the frame's
    ground sample distance; :mod:`perception.condition`), applied after the augmentation.
    ``aux_depth``: the weight of an auxiliary loss asking the network to predict each frame's
    rendered geometry from the image (:mod:`perception.depth_target`; a training-only head,
    inference unchanged); 0 turns it off. ``aux_target``: which geometry (``"plane"`` or
    ``"relief"``; :data:`perception.depth_target.TARGETS`). ``high_depth``: extra 3x3 convs on
    BICNet's 1/4-resolution high branch (:class:`perception.bicnet.BICNet`; 0: the paper's).
    ``init``: a bennu-hd checkpoint whose tensors start the run instead of the seeded
    initialisation, wherever a tensor of the same name and shape exists (another head's
    backbone, say); the rest keeps the seeded initialisation (:func:`init_from`). Its sha256
    is recorded in every checkpoint of the run. ``distill``: a bennu-hd checkpoint whose
    predictions the main head also learns (:mod:`perception.distill`; training only):
    ``distill_weight`` of the main head's hard-label cross entropy is replaced by the cross
    entropy against the teacher's P(safe); the auxiliary heads keep the labels.
    ``slope_weight``: how many times each pixel unsafe by slope alone (unsafe in the slope &
    roughness labels, safe in the roughness-only ones, which every frame holds) counts in
    every head's loss (:func:`perception.bicnet.cascade_loss`); 1 (the default) weights every
    label pixel alike. Other than 1 it needs slope & roughness labels and the ``"full"`` or
    ``"nearest"`` loss; validation is unweighted either way. ``aux_slope``: the weight of a
    training-only head on the last features that scores the safe pixels against those unsafe
    by slope alone, the rough ones left out (:func:`perception.bicnet.slope_alone_loss`); the
    main head's loss and inference are unchanged; 0 turns it off. It needs slope & roughness
    labels too. ``factored``: the main head predicts P(not rough) and P(not steep | not rough)
    and is trained on the likelihood of each pixel's cause (:func:`perception.bicnet.
    factored_loss`); P(safe) is their product and inference is unchanged otherwise
    (:class:`perception.bicnet.BICNet`). It needs slope & roughness labels and the ``"full"``
    loss, and combines with neither ``slope_weight`` nor ``distill``.
    """

    train_dirs: tuple[str, ...]
    val_dirs: tuple[str, ...]
    epochs: int = 30
    batch_size: int = 8
    lr: float = 1e-3
    optimizer: str = "adamw"
    momentum: float = 0.9
    weight_decay: float = 1e-4
    poly_power: float = 0.9
    augment: bool = True
    brightness: float = 0.2
    gamma: float = 0.25
    crop_size: int | None = None
    dropout: float = 0.5
    seed: int = 0
    device: str = "auto"
    num_workers: int = 0
    mc_samples: int = 8
    threshold_images: int = 64
    label_mode: str | None = None
    loss_resolution: str = "nearest"
    channels_last: bool = False
    head: str = "official"
    select: str = "miou"
    condition: tuple[str, ...] = ()
    aux_depth: float = 0.0
    aux_target: str = "plane"
    high_depth: int = 0
    init: str | None = None
    distill: str | None = None
    distill_weight: float = 0.5
    slope_weight: float = 1.0
    aux_slope: float = 0.0
    factored: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "condition", check_condition(self.condition))
        if self.head not in HEADS:
            raise ValueError(f"unknown head {self.head!r}; choose one of {', '.join(HEADS)}")
        if self.select not in SELECT_METRICS:
            raise ValueError(
                f"unknown select {self.select!r}; choose one of {', '.join(SELECT_METRICS)}"
            )
        if self.aux_target not in TARGETS:
            raise ValueError(f"unknown aux_target {self.aux_target!r}; choose one of "
                             f"{', '.join(TARGETS)}")  # fmt: skip
        if self.loss_resolution not in LOSS_RESOLUTIONS:
            raise ValueError(f"loss_resolution must be one of {', '.join(LOSS_RESOLUTIONS)}, "
                             f"got {self.loss_resolution!r}")  # fmt: skip
        object.__setattr__(self, "train_dirs", _paths(self.train_dirs))
        object.__setattr__(self, "val_dirs", _paths(self.val_dirs))
        if not self.train_dirs:
            raise ValueError("train_dirs must name at least one dataset directory")
        if not self.val_dirs:
            raise ValueError("val_dirs must name at least one dataset directory")
        object.__setattr__(self, "high_depth", check_high_depth(self.high_depth))
        for name in ("init", "distill"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, str(getattr(self, name)))
        sw = self.slope_weight
        if isinstance(sw, bool) or not math.isfinite(sw) or sw <= 0:
            raise ValueError(f"slope_weight must be a positive number, got {sw!r}")
        if sw != 1.0 and self.loss_resolution == "soft":
            raise ValueError("slope_weight needs loss_resolution 'full' or 'nearest', not 'soft'")
        if self.factored:
            if self.loss_resolution != "full":
                raise ValueError(f"factored needs loss_resolution 'full', not "
                                 f"{self.loss_resolution!r}")  # fmt: skip
            if sw != 1.0 or self.distill is not None:
                raise ValueError("factored combines with neither slope_weight nor distill")
        if self.uses_causes and self.label_mode not in (None, "slope_roughness"):
            raise ValueError(
                f"slope_weight, aux_slope and factored need the slope & roughness labels; "
                f"label_mode {self.label_mode!r} has no pixels unsafe by slope alone"
            )
        w = self.distill_weight
        if isinstance(w, bool) or not math.isfinite(w) or not 0.0 < w <= 1.0:
            raise ValueError(f"distill_weight must be in (0, 1], got {w!r}")
        for name in ("epochs", "batch_size", "mc_samples", "threshold_images"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if int(self.num_workers) != self.num_workers or self.num_workers < 0:
            raise ValueError(f"num_workers must be a non-negative integer, got {self.num_workers}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(
                f"unknown optimizer {self.optimizer!r}; choose one of {', '.join(OPTIMIZERS)}"
            )
        if self.label_mode is not None and self.label_mode not in HAZARD_MODES:
            raise ValueError(
                f"unknown label_mode {self.label_mode!r}; choose one of {', '.join(HAZARD_MODES)}"
            )
        if self.device not in DEVICES:
            raise ValueError(f"unknown device {self.device!r}; choose one of {', '.join(DEVICES)}")
        for name in ("lr", "poly_power"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be positive, got {v}")
        for name in ("momentum", "weight_decay", "brightness", "gamma", "aux_depth", "aux_slope"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be non-negative, got {v}")
        if self.brightness >= 1:
            raise ValueError(f"brightness must be below 1, got {self.brightness}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.crop_size is not None and (
            int(self.crop_size) != self.crop_size or self.crop_size < 32 or self.crop_size % 32
        ):
            raise ValueError(f"crop_size must be a positive multiple of 32, got {self.crop_size}")

    @property
    def uses_causes(self) -> bool:
        """Whether training reads each pixel's hazard cause (:attr:`slope_weight`,
        :attr:`aux_slope`, :attr:`factored`)."""
        return self.slope_weight != 1.0 or self.aux_slope > 0 or self.factored

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form (lists for the directories), as stored in checkpoints."""
        d = asdict(self)
        d["train_dirs"] = list(self.train_dirs)
        d["val_dirs"] = list(self.val_dirs)
        d["condition"] = list(self.condition)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict` (unknown keys raise ValueError)."""
        names = {f.name for f in fields(cls)}
        extra = sorted(set(d) - names)
        if extra:
            raise ValueError(f"unknown TrainConfig field(s): {', '.join(extra)}")
        return cls(**d)


_DEFAULTS = {f.name: f.default for f in fields(TrainConfig)}


# --------------------------------------------------------------------------- seeding


def _seed(seed: int, epoch: int, stream: int) -> int:
    """A 63-bit seed for one (run seed, epoch, purpose) triple."""
    state = np.random.SeedSequence([seed, epoch, stream]).generate_state(2, dtype=np.uint32)
    return (int(state[0]) << 31) ^ int(state[1])


def _generator(seed: int, epoch: int, stream: int) -> torch.Generator:
    return torch.Generator(device="cpu").manual_seed(_seed(seed, epoch, stream))


def _uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=gen))


# --------------------------------------------------------------------------- augmentation


def augment_batch(
    images: Tensor,
    labels: Tensor,
    gen: torch.Generator,
    *,
    crop_size: int | None = None,
    brightness: float = 0.2,
    gamma: float = 0.25,
    geometric: bool = True,
) -> tuple[Tensor, Tensor]:
    """Augment a batch sample by sample, drawing everything from ``gen``.

    ``images`` (N, C, H, W) float in [0, 1], ``labels`` (N, H, W). Geometric transforms
    (a random ``crop_size`` crop, horizontal/vertical flips and a 90-degree rotation, the
    latter by multiples of 180 degrees for non-square images) are applied identically to image
    and label; a brightness factor uniform in ``[1 - b, 1 + b]`` and a gamma
    ``exp(U(-g, g))`` act on the image only (clamped to [0, 1]). With ``geometric=False`` only
    the crop is applied (and no photometric jitter), which is what training without
    augmentation uses.
    """
    img, lab, _ = augment_with_targets(
        images, labels, None, gen, crop_size=crop_size, brightness=brightness, gamma=gamma,
        geometric=geometric,
    )  # fmt: skip
    return img, lab


def augment_with_targets(
    images: Tensor,
    labels: Tensor,
    targets: Tensor | None,
    gen: torch.Generator,
    *,
    crop_size: int | None = None,
    brightness: float = 0.2,
    gamma: float = 0.25,
    geometric: bool = True,
    matrices: list[np.ndarray] | None = None,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """:func:`augment_batch` with per-pixel ``targets`` (N, ..., H, W) beside the labels.

    The targets follow the label through the crop, flips and rotation and skip the photometric
    jitter; the draws from ``gen`` are the same with and without them, so adding a target
    changes nothing else in a run. Returns ``(images, labels, targets or None)``. A list
    ``matrices`` receives each image's 2 x 2 direction matrix (its flips and turn,
    :func:`perception.condition.spatial_matrix`).
    """
    out_i, out_l, out_t, mats = [], [], [], ([] if matrices is None else matrices)
    for n, (img, lab) in enumerate(zip(images, labels, strict=True)):
        parts = [img, lab] if targets is None else [img, lab, targets[n]]  # moved together
        h, w = img.shape[-2:]
        mat = np.eye(2)
        if crop_size is not None:
            if crop_size > h or crop_size > w:
                raise ValueError(f"crop_size {crop_size} exceeds the image size {h}x{w}")
            y0 = int(torch.randint(0, h - crop_size + 1, (), generator=gen))
            x0 = int(torch.randint(0, w - crop_size + 1, (), generator=gen))
            parts = [p[..., y0 : y0 + crop_size, x0 : x0 + crop_size] for p in parts]
        if geometric:
            flips = torch.rand(2, generator=gen) < 0.5
            dims = [d for d, f in zip((-1, -2), flips.tolist(), strict=True) if f]
            if dims:
                parts = [p.flip(dims) for p in parts]
            square = parts[0].shape[-1] == parts[0].shape[-2]
            k = int(torch.randint(0, 4, (), generator=gen))
            k = k if square else 2 * (k % 2)
            if k:
                parts = [torch.rot90(p, k, (-2, -1)) for p in parts]
            if matrices is not None and (dims or k):
                mat = spatial_matrix(lambda x, d=dims, q=k: torch.rot90(x.flip(d), q, (-2, -1)))
            factor = _uniform(gen, 1.0 - brightness, 1.0 + brightness)
            g = math.exp(_uniform(gen, -gamma, gamma))
            parts[0] = (parts[0].clamp(0.0, 1.0) ** g * factor).clamp(0.0, 1.0)
        for out, part in zip((out_i, out_l, out_t), parts, strict=False):
            out.append(part.contiguous())
        mats.append(mat)
    return torch.stack(out_i), torch.stack(out_l), (torch.stack(out_t) if out_t else None)


def augment_conditioned(
    images: Tensor,
    labels: Tensor,
    targets: Tensor | None,
    values: Tensor,
    names: Sequence[str],
    gen: torch.Generator,
    **kwargs: Any,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
    """:func:`augment_with_targets` (the same draws from ``gen``) that also turns the in-image
    components of the direction conditions among ``names`` in the encoded (N, k) ``values`` by
    each image's flips and turn (:func:`perception.condition.turned`). Returns ``(images,
    labels, targets or None, values)``."""
    mats: list[np.ndarray] = []
    i, lab, t = augment_with_targets(images, labels, targets, gen, matrices=mats, **kwargs)
    return i, lab, t, turned(values, names, np.stack(mats))


# --------------------------------------------------------------------------- datasets


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _open_dataset(root: str) -> Dataset:
    path = Path(root)
    if not path.is_dir():
        raise ValueError(f"dataset directory {path} does not exist")
    ds = Dataset(path)  # ValueError naming the directory when there is no manifest
    if not ds.manifest.get("complete", False):
        raise ValueError(f"dataset {path} is incomplete: re-run bennu-hd generate to finish it")
    missing = [k for k in range(len(ds)) if not ds.path(k, "_label.png").is_file()]
    if missing:
        raise ValueError(
            f"dataset {path} has no labels: {ds.path(missing[0], '_label.png')} is missing"
        )
    rows = ds.manifest.get("frames", [])
    if rows and all(r.get("safe_fraction") is None for r in rows):
        raise ValueError(f"dataset {path} has no labels: no frame has a labelled pixel")
    return ds


def _open_datasets(cfg: TrainConfig) -> tuple[list[Dataset], list[Dataset]]:
    train_ds = [_open_dataset(d) for d in cfg.train_dirs]
    val_ds = [_open_dataset(d) for d in cfg.val_dirs]
    ref = train_ds[0]
    for ds in [*train_ds[1:], *val_ds]:
        if cfg.label_mode is None and ds.mode != ref.mode:
            raise ValueError(
                f"dataset {ds.root} has hazard mode {ds.mode!r} but {ref.root} has "
                f"{ref.mode!r}: train and validate on datasets of one mode"
            )
    for ds in train_ds + val_ds:
        size = int(ds.manifest.get("size", 0))
        if cfg.crop_size is not None and ds in train_ds:
            if cfg.crop_size > size:
                raise ValueError(f"crop_size {cfg.crop_size} exceeds {ds.root}'s {size} px")
        elif size % 32 or size == 0:
            raise ValueError(
                f"dataset {ds.root} has {size} px images; BICNet needs multiples of 32"
                + ("" if ds in val_ds else " (or set crop_size)")
            )
    if cfg.uses_causes and cfg.label_mode is None:
        for ds in train_ds:
            if ds.mode != "slope_roughness":
                raise ValueError(
                    f"slope_weight, aux_slope and factored need slope & roughness labels, but "
                    f"{ds.root} is a {ds.mode!r} dataset (or set label_mode)"
                )
    if cfg.crop_size is None and len({int(d.manifest["size"]) for d in train_ds}) > 1:
        raise ValueError("the training datasets differ in image size: set crop_size")
    return train_ds, val_ds


def manifest_sha256(dataset_dir: str | os.PathLike[str]) -> str:
    """The sha256 of a dataset's ``manifest.json``, as recorded in checkpoints."""
    return _sha256(Path(dataset_dir) / "manifest.json")


def dataset_looks(datasets: Sequence[Dataset]) -> list[str]:
    """The sorted looks the datasets were rendered in (``legacy`` where a manifest has none),
    recorded in checkpoints as ``looks``: a model reads the look it was trained on."""
    return sorted({str(d.manifest.get("look", "legacy")) for d in datasets})


def _manifest_hashes(datasets: Sequence[Dataset]) -> dict[str, str]:
    return {str(d.root): manifest_sha256(d.root) for d in datasets}


# --------------------------------------------------------------------------- checkpoints


def frame_conditions(ds: Dataset, names: Sequence[str]) -> np.ndarray:
    """(len(ds), plane_count(names)) encoded condition values of every frame of ``ds``, read
    from its manifest's frame list (or each frame's JSON where the manifest lacks one)."""
    names = check_condition(names)
    rows = np.zeros((len(ds), plane_count(names)), np.float32)
    if not names:
        return rows
    for k in range(len(ds)):
        try:
            rows[k] = condition_values(names, ds.listed(k))
        except ValueError:  # not in the manifest's list: the frame's own JSON
            rows[k] = condition_values(names, ds.metadata(k))
    return rows


class _Frames(torch.utils.data.Dataset):
    """A dataset's image and label tensors, with each frame's condition values (``names``) and
    its geometry target of kind ``depth`` (None: none) as asked; items are dicts with the keys
    ``image``, ``label`` and, as asked, ``condition`` and ``depth``. Geometry targets are
    computed once per process and kept (float16, 128 KiB a 256 px frame). With ``causes`` the
    label is the slope & roughness label with its pixels unsafe by slope alone coded
    (:func:`perception.metrics.slope_alone_coded`)."""

    def __init__(
        self,
        ds: Dataset,
        names: Sequence[str],
        mode: str | None,
        depth: str | None,
        causes: bool = False,
    ) -> None:
        self.ds = ds
        self.frames = ds.as_torch(mode=mode)
        self.causes = causes
        self.values = torch.from_numpy(frame_conditions(ds, names)) if names else None
        self.depth = depth
        self._targets: dict[int, Tensor] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        if self.causes:
            image, label = self.ds.image_and_label(index, "slope_roughness")
            rough = self.ds.label(index, "roughness_only")
            img = torch.from_numpy(image.astype(np.float32) / 255.0)[None]
            lab = torch.from_numpy(slope_alone_coded(label, rough).astype(np.int64))
        else:
            img, lab = self.frames[index]
        item = {"image": img, "label": lab}
        if self.values is not None:
            item["condition"] = self.values[index]
        if self.depth:
            item["depth"] = self._target(index).float()
        return item

    def _target(self, index: int) -> Tensor:
        t = self._targets.get(index)
        if t is None:
            depth, gsd = self.ds.depth_and_gsd(index)
            t = torch.from_numpy(frame_target(str(self.depth), depth, gsd)).half()
            self._targets[index] = t
        return t


def _torch_data(ds: Dataset, cfg: TrainConfig, *, training: bool = False) -> Any:
    """The torch dataset training (``training``) and validation read: (image, label) pairs, or
    :class:`_Frames`' dicts when the run has conditions or (in training) a geometry target."""
    depth = cfg.aux_target if training and cfg.aux_depth > 0 else None
    causes = training and cfg.uses_causes
    if cfg.condition or depth or causes:
        return _Frames(ds, cfg.condition, cfg.label_mode, depth, causes)
    return ds.as_torch(mode=cfg.label_mode)


def _split(batch: Any) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """(images, labels, conditions or None, geometry targets or None) of a loaded batch."""
    if isinstance(batch, dict):
        return batch["image"], batch["label"], batch.get("condition"), batch.get("depth")
    return batch[0], batch[1], None, None


def _arch(model: BICNet) -> dict[str, Any]:
    return {
        "num_classes": model.num_classes,
        "in_channels": model.in_channels,
        "dropout": model.dropout_p,
        "head": model.head,
        **({"condition": list(model.condition)} if model.condition else {}),
        **({"aux_depth": True} if model.aux_depth else {}),
        **({"aux_slope": True} if model.aux_slope else {}),
        **({"factored": True} if model.factored else {}),
        **({"high_depth": model.high_depth} if model.high_depth else {}),
        **({"views": model.views} if model.views != 1 else {}),
        **({"shifts": model.shifts} if model.shifts != 1 else {}),
    }


def _save(path: Path, payload: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save(payload, buf)
    write_atomic(path, buf.getvalue())


def _read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"checkpoint {p} does not exist")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - pickle/zip errors come in many types
        raise ValueError(f"{p} is not a bennu-hd checkpoint (unreadable: {exc})") from exc
    if not isinstance(ckpt, dict) or "format" not in ckpt:
        raise ValueError(f"{p} is not a bennu-hd checkpoint (no 'format' entry)")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{p} has checkpoint format {ckpt['format']!r}; this version reads "
            f"{CHECKPOINT_FORMAT!r}"
        )
    for key in ("model", "arch", "config"):
        if key not in ckpt:
            raise ValueError(f"{p} is not a complete bennu-hd checkpoint (no {key!r} entry)")
    return ckpt


def checkpoint_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint's metadata (everything but the weights), without building the model."""
    return {k: v for k, v in _read_checkpoint(path).items() if k not in ("model", "optimizer")}


def _check_state(model: BICNet, state: dict[str, Tensor], path: Path) -> None:
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in state and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing {', '.join(missing[:3])}" + (" ..." if len(missing) > 3 else ""))
    if unexpected:
        extra = ", ".join(unexpected[:3]) + (" ..." if len(unexpected) > 3 else "")
        problems.append(f"unexpected {extra}")
    if shapes:
        problems.append("shape mismatch " + "; ".join(shapes[:3]))
    if problems:
        raise ValueError(
            f"{path}: state dict does not match BICNet{model_args(model)}: " + " | ".join(problems)
        )


def model_args(model: BICNet) -> str:
    """``(num_classes=.., in_channels=.., dropout=..)`` of a model, for messages."""
    return "(" + ", ".join(f"{k}={v}" for k, v in _arch(model).items()) + ")"


def load_checkpoint(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[BICNet, dict[str, Any]]:
    """Load a checkpoint written by :func:`train`: (model in eval mode on ``device``, meta).

    ``meta`` holds everything but the tensors of the model and optimiser: ``format``,
    ``arch``, ``config`` (a dict), ``epoch``, ``best_epoch``, ``best_miou``, ``history``,
    ``manifests`` (sha256 per dataset) and ``entropy_threshold`` (None until training finished).
    ValueError for a file that is not a bennu-hd checkpoint, another format version, or a
    state dict that does not match the recorded architecture.
    """
    p = Path(path)
    ckpt = _read_checkpoint(p)
    arch = dict(ckpt["arch"])
    condition = (ckpt.get("config") or {}).get("condition")
    if "condition" not in arch and condition:  # written before the arch recorded it
        arch["condition"] = list(condition)
    try:
        model = BICNet(**arch)
    except TypeError as exc:
        raise ValueError(f"{p}: bad architecture arguments {arch!r} ({exc})") from exc
    _check_state(model, ckpt["model"], p)
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    model.load_state_dict(state)
    model.to(device).eval()
    meta = {k: v for k, v in ckpt.items() if k not in ("model", "optimizer", "scheduler")}
    return model, meta


@dataclass(frozen=True)
class InitReport:
    """What :func:`init_from` took from a checkpoint: tensor names copied (``loaded``), the
    model's own left at their initialisation (``fresh``) and the checkpoint's with no place in
    the model (``unused``); ``sha256`` of the file."""

    path: str
    sha256: str
    loaded: tuple[str, ...]
    fresh: tuple[str, ...]
    unused: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form, as stored in checkpoints."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def init_from(model: BICNet, path: str | os.PathLike[str]) -> InitReport:
    """Copy into ``model`` every tensor of the bennu-hd checkpoint ``path`` whose name and
    shape it has (weights and batch-norm statistics); the rest of ``model`` is left as it was.

    ValueError when ``path`` is not a bennu-hd checkpoint, when a tensor of the same name has
    another shape (another input or a wider layer: nothing is copied then), or when no tensor
    matches at all.
    """
    p = Path(path)
    src = _read_checkpoint(p)["model"]
    own = model.state_dict()
    shapes = [f"{k}: checkpoint {tuple(src[k].shape)} vs model {tuple(v.shape)}"
              for k, v in own.items() if k in src and src[k].shape != v.shape]  # fmt: skip
    if shapes:
        raise ValueError(
            f"cannot start from {p}: tensors of the same name differ in shape ("
            + "; ".join(shapes[:3])
            + (" ..." if len(shapes) > 3 else "")
            + f") for BICNet{model_args(model)}; start from a checkpoint of the same input "
            "channels and layer widths"
        )
    loaded = tuple(k for k in own if k in src)
    if not loaded:
        raise ValueError(f"cannot start from {p}: none of its tensors is a tensor of "
                         f"BICNet{model_args(model)}")  # fmt: skip
    with torch.no_grad():
        for k in loaded:
            own[k].copy_(src[k].to(own[k].dtype))
    return InitReport(
        path=str(p),
        sha256=_sha256(p),
        loaded=loaded,
        fresh=tuple(k for k in own if k not in src),
        unused=tuple(k for k in src if k not in own),
    )


def _teacher(
    cfg: TrainConfig, model: BICNet, ckpt: dict[str, Any] | None, dev: torch.device
) -> tuple[BICNet | None, dict[str, str] | None]:
    """The distillation teacher of ``cfg`` (eval mode on ``dev``) and its record, or Nones.
    On resume the teacher must be the file the run started with (its sha256)."""
    if cfg.distill is None:
        return None, None
    p = Path(cfg.distill)  # train() has checked that it exists
    record = {"path": str(p), "sha256": _sha256(p)}
    before = (ckpt or {}).get("distill")
    if before is not None and before.get("sha256") != record["sha256"]:
        raise ValueError(f"cannot resume: the distillation teacher {p} changed since the run "
                         "started (sha256 differs); restore it or start a new run")  # fmt: skip
    teacher, _ = load_checkpoint(p, device=dev)
    if teacher.in_channels != model.in_channels:
        raise ValueError(f"the distillation teacher {p} reads {teacher.in_channels} input "
                         f"plane(s), the student {model.in_channels}: give both the same "
                         "conditioning")  # fmt: skip
    if cfg.channels_last:
        teacher = teacher.to(memory_format=torch.channels_last)
    for q in teacher.parameters():
        q.requires_grad_(False)
    return teacher.eval(), record


# --------------------------------------------------------------------------- training


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but CUDA is not available")
    return torch.device(name)


def _optimizer(cfg: TrainConfig, model: BICNet) -> torch.optim.Optimizer:
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.SGD(
        model.parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay
    )


def _poly(total: int, power: float) -> Callable[[int], float]:
    """ICNet's poly factor ``(1 - it / total) ** power`` (0 from ``total`` on)."""

    def factor(it: int) -> float:
        return max(0.0, 1.0 - it / total) ** power

    return factor


def _batches(
    data: ConcatDataset, order: list[int], batch: int, workers: int
) -> Iterator[list[Tensor]]:
    loader = DataLoader(data, batch_size=batch, sampler=order, num_workers=workers, drop_last=True)
    yield from loader


@torch.no_grad()
def _validate(
    model: BICNet,
    val_ds: Sequence[Dataset],
    batch: int,
    dev: torch.device,
    cfg: TrainConfig,
) -> dict[str, float]:
    model.eval()
    counts = SafetyCounts()
    loss_sum, n_pix = 0.0, 0
    hist = ScoreHistogram(2048)
    for ds in val_ds:
        loader = DataLoader(_torch_data(ds, cfg), batch_size=batch, num_workers=cfg.num_workers)
        for parts in loader:
            img, lab, cond, _ = _split(parts)
            if cond is not None:
                img = conditioned(img, cond)
            img, lab = img.to(dev), lab.to(dev)
            logits = model(img)
            valid = int((lab != IGNORE_LABEL).sum())
            ce = F.cross_entropy(logits, lab, ignore_index=IGNORE_LABEL, reduction="sum")
            loss_sum += float(ce)
            n_pix += valid
            pred = (logits.argmax(1) == 1).cpu().numpy()
            lab_np = lab.cpu().numpy().astype(np.uint8)
            counts = counts + SafetyCounts.from_arrays(pred, lab_np)
            hist.add(torch.softmax(logits.float(), 1)[:, 1].cpu().numpy(), lab_np)
    m = counts.metrics()
    return {
        "val_loss": loss_sum / n_pix if n_pix else math.nan,
        "val_miou": float(m["miou"]),
        "val_precision": float(m["precision"]),
        "val_sensitivity": float(m["sensitivity"]),
        "val_accuracy": float(m["accuracy"]),
        "val_auroc": hist.auroc(),
    }


def entropy_threshold(
    model: BICNet,
    datasets: Sequence[Dataset],
    *,
    samples: int,
    max_images: int,
    seed: int,
    condition: Sequence[str] = (),
) -> float:
    """Mean MC-dropout predictive entropy over (a seeded subsample of) the datasets' images.

    At most ``max_images`` images are drawn without replacement (all when there are fewer);
    the mean is taken over all their pixels, each image weighted by its pixel count.
    """
    index = [(d, k) for d in datasets for k in range(len(d))]
    if len(index) > max_images:
        gen = _generator(seed, 0, _STREAM_THRESHOLD)
        pick = sorted(torch.randperm(len(index), generator=gen)[:max_images].tolist())
        index = [index[i] for i in pick]
    dev = next(model.parameters()).device
    total, n = 0.0, 0
    for i, (ds, k) in enumerate(index):
        frame = ds[k]
        image = conditioned(frame.image, condition_values(condition, frame.metadata))
        res = mc_predict(model, image, samples=samples, seed=_seed(seed, i, 99), device=dev)
        total += float(np.asarray(res.entropy, dtype=np.float64).sum())
        n += res.entropy.size
    return total / n


def _score(row: dict[str, float], select: str) -> float:
    """The validation score that picks best.pt (higher is better; -inf when undefined)."""
    value = -row["val_loss"] if select == "loss" else row[f"val_{select}"]
    return value if math.isfinite(value) else -math.inf


def _fmt(v: float | int) -> str:
    if isinstance(v, int):
        return str(v)
    return "nan" if not math.isfinite(v) else f"{v:.6g}"


def _write_log(out: Path, history: list[dict[str, float]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LOG_COLUMNS)
    for row in history:
        w.writerow([_fmt(row.get(c, math.nan)) for c in LOG_COLUMNS])
    write_atomic(out / "log.csv", buf.getvalue().encode())


def _summary_writer(out: Path) -> Any | None:
    try:
        import tensorboard  # noqa: F401
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(out / "tb"))


def _check_resume(cfg: TrainConfig, ckpt: dict[str, Any], hashes: dict[str, str], p: Path) -> None:
    old = ckpt["config"]
    new = cfg.to_dict()
    for key, value in new.items():
        if key in RESUMABLE_CHANGES:
            continue
        default = _DEFAULTS.get(key, object())
        stored = list(default) if isinstance(default, tuple) else default  # as to_dict writes
        if key not in old and value in (default, stored):
            continue  # a field added after the checkpoint was written, at its default
        before = old.get(key)
        if key in ("train_dirs", "val_dirs"):
            same = [str(Path(v).resolve()) for v in before or []] == [
                str(Path(v).resolve()) for v in value
            ]
        else:
            same = before == value
        if not same:
            raise ValueError(
                f"cannot resume {p}: it was trained with {key}={before!r}, this config has "
                f"{key}={value!r} (use the same configuration or a new run directory)"
            )
    old_hashes = {str(Path(k).resolve()): v for k, v in ckpt.get("manifests", {}).items()}
    for root, sha in hashes.items():
        if old_hashes.get(str(Path(root).resolve()), sha) != sha:
            raise ValueError(f"cannot resume {p}: dataset {root} changed since the checkpoint")


def train(
    config: TrainConfig,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> Path:
    """Train BICNet per ``config`` into ``out_dir``; returns the path of ``best.pt``.

    Every epoch appends a row (train cascade loss, validation cross entropy at full resolution
    and argmax safety metrics, learning rate, time) to ``log.csv`` (rewritten atomically from
    the history kept in the checkpoint) and to TensorBoard when the ``tensorboard`` package is
    installed, then writes ``last.pt`` and, when the validation mIoU improved, ``best.pt``.
    ``resume=True`` continues from ``out_dir/last.pt``; the configuration must equal the
    stored one except for ``epochs``, ``device`` and ``num_workers`` (ValueError naming the
    field). Raising ``epochs`` on resume extends the run, with the poly schedule re-spread over
    the new total (so it is not the same as a run trained that long from the start).
    ``stop_after`` ends this call after that many epochs (resume later to finish).
    Without ``resume``, an ``out_dir`` holding a ``last.pt`` is refused.
    """
    cfg = config
    out = Path(out_dir)
    if stop_after is not None and stop_after < 1:
        raise ValueError(f"stop_after must be a positive integer, got {stop_after}")
    train_ds, val_ds = _open_datasets(cfg)
    hashes = _manifest_hashes(train_ds + val_ds)
    last_path = out / "last.pt"
    ckpt: dict[str, Any] | None = None
    if resume:
        if not last_path.is_file():
            raise ValueError(f"cannot resume: {last_path} does not exist")
        ckpt = _read_checkpoint(last_path)
        _check_resume(cfg, ckpt, hashes, last_path)
    elif last_path.exists():
        raise ValueError(f"{out} already holds a run (last.pt): pass resume=True or a new dir")
    sources = (("starting checkpoint (init)", cfg.init, ckpt is None),  # a start only
               ("distillation teacher (distill)", cfg.distill, True))  # fmt: skip
    for what, src, needed in sources:
        if src is not None and needed and not Path(src).is_file():
            raise ValueError(f"the {what} {src} does not exist: pass a bennu-hd checkpoint "
                             "(RUN/best.pt)")  # fmt: skip
    dev = _device(cfg.device)
    out.mkdir(parents=True, exist_ok=True)
    cuda = [dev.index or 0] if dev.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        return _train(cfg, out, train_ds, val_ds, hashes, ckpt, dev, progress, stop_after)


def _train(
    cfg: TrainConfig,
    out: Path,
    train_ds: list[Dataset],
    val_ds: list[Dataset],
    hashes: dict[str, str],
    ckpt: dict[str, Any] | None,
    dev: torch.device,
    progress: bool,
    stop_after: int | None,
) -> Path:
    last_path, best_path = out / "last.pt", out / "best.pt"
    data = ConcatDataset([_torch_data(d, cfg, training=True) for d in train_ds])
    n_train = len(data)
    batch = min(cfg.batch_size, n_train)
    steps = n_train // batch
    torch.manual_seed(_seed(cfg.seed, 0, _STREAM_INIT))
    channels = 1 + plane_count(cfg.condition)
    model = BICNet(num_classes=2, in_channels=channels, dropout=cfg.dropout, head=cfg.head,
                   condition=cfg.condition, aux_depth=cfg.aux_depth > 0,
                   aux_slope=cfg.aux_slope > 0, factored=cfg.factored,
                   high_depth=cfg.high_depth)  # fmt: skip
    init = None
    if cfg.init is not None and ckpt is None:
        init = init_from(model, cfg.init).to_dict()
    teacher, distill = _teacher(cfg, model, ckpt, dev)
    model = model.to(dev)
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = _optimizer(cfg, model)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, _poly(cfg.epochs * steps, cfg.poly_power)
    )
    history: list[dict[str, float]] = []
    start, best_epoch, best_score = 0, 0, -math.inf
    if ckpt is not None:
        _check_state(model, ckpt["model"], last_path)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start = int(ckpt["epoch"])
        best_epoch = int(ckpt["best_epoch"])
        best_score = float(ckpt["best_score"])
        history = [dict(r) for r in ckpt["history"]]
        init = ckpt.get("init")
    writer = _summary_writer(out)

    def payload(epoch: int, threshold: float | None) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "arch": _arch(model),
            "config": cfg.to_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "epoch": epoch,
            "best_epoch": best_epoch,
            "best_score": best_score,
            "best_miou": history[best_epoch - 1]["val_miou"] if best_epoch else math.nan,
            "history": history,
            "manifests": hashes,
            "mode": train_ds[0].mode,
            "looks": dataset_looks(train_ds),
            "entropy_threshold": threshold,
            "torch_version": str(torch.__version__),
            **({"init": init} if init is not None else {}),
            **({"distill": distill} if distill is not None else {}),
        }

    end = cfg.epochs if stop_after is None else min(cfg.epochs, start + stop_after)
    try:
        turns = bool(direction_pairs(cfg.condition))
        for epoch in range(start, end):
            t0 = time.perf_counter()
            model.train()
            shuffle = _generator(cfg.seed, epoch, _STREAM_SHUFFLE)
            order = torch.randperm(n_train, generator=shuffle).tolist()
            aug = _generator(cfg.seed, epoch, _STREAM_AUGMENT)
            torch.manual_seed(_seed(cfg.seed, epoch, _STREAM_DROPOUT))
            loss_sum, depth_sum, distill_sum, slope_sum, seen = 0.0, 0.0, 0.0, 0.0, 0
            bar = tqdm(
                _batches(data, order, batch, cfg.num_workers),
                total=steps,
                desc=f"epoch {epoch + 1}/{cfg.epochs}",
                unit="batch",
                disable=not progress,
                leave=False,
            )
            for parts in bar:
                img, lab, cond, tgt = _split(parts)
                jitter = dict(crop_size=cfg.crop_size, brightness=cfg.brightness,
                              gamma=cfg.gamma, geometric=cfg.augment)  # fmt: skip
                if cond is not None and turns:  # the directions turn with the image
                    img, lab, tgt, cond = augment_conditioned(
                        img, lab, tgt, cond, cfg.condition, aug, **jitter
                    )
                else:
                    img, lab, tgt = augment_with_targets(img, lab, tgt, aug, **jitter)
                if cond is not None:  # constant planes: after the photometric jitter
                    img = conditioned(img, cond)
                img, lab = img.to(dev, non_blocking=True), lab.to(dev, non_blocking=True)
                if cfg.channels_last:
                    img = img.contiguous(memory_format=torch.channels_last)
                outputs = model(img)
                res, sw = cfg.loss_resolution, cfg.slope_weight
                if cfg.factored:  # the main head's likelihood of each pixel's cause
                    w_main, *w_aux = CASCADE_WEIGHTS
                    loss = w_main * factored_loss(outputs[0], lab) + cascade_loss(
                        outputs[1:3], lab, weights=w_aux, resolution=res
                    )
                    total = loss
                elif teacher is None:
                    loss = cascade_loss(outputs[:3], lab, resolution=res, slope_weight=sw)
                    total = loss
                else:  # the logged loss stays the hard-label cascade loss
                    w_main, *w_aux = CASCADE_WEIGHTS
                    main_ce = cascade_loss(outputs[:1], lab, weights=(1.0,), resolution=res,
                                           slope_weight=sw)  # fmt: skip
                    aux = cascade_loss(outputs[1:3], lab, weights=w_aux, resolution=res,
                                       slope_weight=sw)  # fmt: skip
                    kd = distill_loss(outputs[0], teacher_probabilities(teacher, img), lab)
                    loss = w_main * main_ce + aux
                    total = loss + w_main * cfg.distill_weight * (kd - main_ce)
                    distill_sum += float(kd.detach()) * img.shape[0]
                if tgt is not None:
                    d_loss = depth_loss(outputs[3], tgt.to(dev, non_blocking=True))
                    total = total + cfg.aux_depth * d_loss
                    depth_sum += float(d_loss.detach()) * img.shape[0]
                if cfg.aux_slope > 0:
                    s_loss = slope_alone_loss(outputs[-1], lab)
                    total = total + cfg.aux_slope * s_loss
                    slope_sum += float(s_loss.detach()) * img.shape[0]
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                optimizer.step()
                scheduler.step()
                loss_sum += float(loss.detach()) * img.shape[0]
                seen += img.shape[0]
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
            bar.close()
            train_time = time.perf_counter() - t0
            row: dict[str, float] = {"epoch": epoch + 1, "train_loss": loss_sum / max(seen, 1)}
            if cfg.aux_depth > 0:
                row["train_depth_loss"] = depth_sum / max(seen, 1)
            if teacher is not None:
                row["train_distill_loss"] = distill_sum / max(seen, 1)
            if cfg.aux_slope > 0:
                row["train_slope_loss"] = slope_sum / max(seen, 1)
            row.update(_validate(model, val_ds, batch, dev, cfg))
            row["lr"] = float(optimizer.param_groups[0]["lr"])
            row["seconds"] = time.perf_counter() - t0
            row["images_per_s"] = seen / train_time if train_time > 0 else math.nan
            history.append(row)
            score = _score(row, cfg.select)
            if best_epoch == 0 or score > best_score:
                best_epoch, best_score = epoch + 1, score
                _save(best_path, payload(epoch + 1, None))
            _save(last_path, payload(epoch + 1, None))
            _write_log(out, history)
            if writer is not None:
                for key, value in row.items():
                    if key != "epoch":
                        writer.add_scalar(key, value, epoch + 1)
                writer.flush()
            if progress:
                tqdm.write(
                    f"epoch {epoch + 1}: train {row['train_loss']:.4f} val {row['val_loss']:.4f}"
                    f" mIoU {row['val_miou']:.4f}"
                )
    finally:
        if writer is not None:
            writer.close()
    final = int(history[-1]["epoch"]) if history else 0
    if final >= cfg.epochs:
        _finish(cfg, model, train_ds, last_path, best_path, val_ds)
    return best_path


def validation_temperature(
    model: BICNet,
    datasets: Sequence[Dataset],
    *,
    samples: int,
    seed: int,
    mode: str | None = None,
    pixels_per_frame: int = 4096,
    condition: Sequence[str] = (),
) -> float:
    """Temperature of the MC-mean P(safe) fitted on the validation datasets
    (:func:`perception.calibration.fit_temperature`; a seeded subsample of each frame's
    labelled pixels). Fitted on validation, it may be applied on any test set."""
    from perception.calibration import fit_temperature

    dev = next(model.parameters()).device
    rng = np.random.default_rng(_seed(seed, 0, _STREAM_THRESHOLD + 1))
    probs, labels = [], []
    for j, ds in enumerate(datasets):
        values = frame_conditions(ds, condition)
        for k in range(len(ds)):
            img, lab = ds.image_and_label(k, mode)
            img = conditioned(img, values[k])
            res = mc_predict(model, img, samples=samples, seed=_seed(seed, 1000 * j + k, 98),
                             device=dev)  # fmt: skip
            idx = np.flatnonzero(lab.ravel() != IGNORE_LABEL)
            if idx.size:
                take = rng.choice(idx, size=min(pixels_per_frame, idx.size), replace=False)
                probs.append(np.asarray(res.prob_safe).ravel()[take])
                labels.append(lab.ravel()[take])
    if not probs:
        return math.nan
    return fit_temperature(np.concatenate(probs), np.concatenate(labels))


def _finish(
    cfg: TrainConfig,
    model: BICNet,
    train_ds: list[Dataset],
    last_path: Path,
    best_path: Path,
    val_ds: list[Dataset],
) -> None:
    """Store the entropy threshold (training images) and the validation temperature in
    last.pt and best.pt (computed with each one's weights; best.pt copies last.pt's when they
    are the same epoch)."""
    last = torch.load(last_path, map_location="cpu", weights_only=True)
    best = torch.load(best_path, map_location="cpu", weights_only=True)
    for ckpt, path in ((last, last_path), (best, best_path)):
        todo = [k for k in ("entropy_threshold", "temperature") if ckpt.get(k) is None]
        if not todo:
            continue
        if ckpt is best and best["epoch"] == last["epoch"]:
            ckpt.update({k: last[k] for k in todo})
        else:
            model.load_state_dict(ckpt["model"])
            if "entropy_threshold" in todo:
                ckpt["entropy_threshold"] = entropy_threshold(
                    model, train_ds, samples=cfg.mc_samples, max_images=cfg.threshold_images,
                    seed=cfg.seed, condition=cfg.condition,
                )  # fmt: skip
            if "temperature" in todo:
                ckpt["temperature"] = validation_temperature(
                    model,
                    val_ds,
                    samples=cfg.mc_samples,
                    seed=cfg.seed,
                    mode=cfg.label_mode,
                    condition=cfg.condition,
                )
        _save(path, ckpt)

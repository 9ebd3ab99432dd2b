"""Evaluation metrics for per-pixel safety maps (Driver et al., "Metric Definitions").

Label convention: ``1`` = safe, ``0`` = unsafe, ``255`` = ignored (no valid safety label).
Predictions are boolean "predicted safe" maps. An optional boolean ``screened`` map marks the
pixels whose uncertainty is above the threshold; those are *marked unsafe* and removed from the
set of valid pixels.

Definitions (all counts are over labelled pixels, i.e. label != 255)::

    TS  true safe      predicted safe,   labelled safe    (never screened)
    FS  false safe     predicted safe,   labelled unsafe  (never screened)
    TU  true unsafe    predicted unsafe, labelled unsafe  (includes screened unsafe pixels)
    FU  false unsafe   predicted unsafe, labelled safe    (includes screened safe pixels)

    labelled = TS + FS + TU + FU
    screened = screened safe + screened unsafe       (labelled pixels with screened == True)
    valid    = labelled - screened
    TU_v     = TU - screened unsafe                  (true unsafe among the valid pixels)
    FU_v     = FU - screened safe                    (false unsafe among the valid pixels)

    precision      = TS / (TS + FS)
    sensitivity    = TS / (TS + FU)                  (screened safe pixels count as FU)
    accuracy       = (TS + TU_v) / valid
    mIoU           = 1/2 (TS / (valid - TU_v) + TU_v / (valid - TS))
    screening_rate = screened / labelled

Decisions where the paper is silent or ambiguous:

* A screened, truly unsafe pixel is "marked as unsafe" and therefore counted as *true unsafe*
  (``true_unsafe`` in the returned counts), mirroring the paper's statement that screened safe
  pixels are false unsafe. Because it is not a valid pixel it is excluded from accuracy and mIoU,
  which use ``TU_v``; otherwise accuracy could exceed 1. It does not enter precision or
  sensitivity at all, so this choice only affects the reported count.
* The paper calls the screening rate the ratio of screened pixels "to valid pixels", which read
  literally (valid = unscreened) is not a fraction. We use screened / labelled pixels, which
  equals the paper's ratio when "valid" means "has a valid safety label".
* 0/0 cases return ``NaN``: precision with no pixel predicted safe; sensitivity with no safe
  pixel; accuracy and mIoU with no valid pixel; screening rate with no labelled pixel.
* mIoU: a class term whose denominator is zero (that class appears in neither the labels nor
  the predictions of the valid pixels) is dropped and the other term is returned alone, as in
  the usual "mean over present classes" convention; this keeps per-image mIoU of a perfectly
  predicted single-class image at 1 instead of NaN. Aggregated over a data set with both
  classes present this is exactly the paper's formula.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "IGNORE_LABEL",
    "SafetyCounts",
    "ScoreHistogram",
    "auroc",
    "auroc_difference_interval",
    "auroc_from_histograms",
    "error_detection_auroc",
    "expected_calibration_error",
    "grid_ceiling",
    "label_causes",
    "pavpu",
    "per_image_counts",
    "per_image_metrics",
    "safety_metrics",
    "slope_alone_coded",
    "total_counts",
]

IGNORE_LABEL = 255
SAFE_LABEL = 1
UNSAFE_LABEL = 0

# a training-only label value: unsafe by slope alone (:func:`slope_alone_coded`), which the
# loss counts as unsafe with its own weight (:func:`perception.bicnet.cascade_loss`)
SLOPE_ALONE_LABEL = 2


# the cause of a sampled pixel's label, where the slope & roughness labels are scored and the
# frame also holds its roughness-only labels: safe, unsafe by roughness, unsafe by slope alone
SAFE, ROUGH, SLOPE_ONLY, UNKNOWN = 0, 1, 2, -1
CAUSES: tuple[tuple[str, int], ...] = (("roughness", ROUGH), ("slope_only", SLOPE_ONLY))


def label_causes(label: np.ndarray, rough: np.ndarray) -> np.ndarray:
    """Each pixel's cause (:data:`SAFE`, :data:`ROUGH`, :data:`SLOPE_ONLY`, or :data:`UNKNOWN`
    where either label is ignored) from its slope & roughness ``label`` and its roughness-only
    label ``rough``: unsafe by roughness where the roughness-only label is unsafe, unsafe by
    slope alone where only the slope & roughness label is."""
    cause = np.full(label.shape, UNKNOWN, np.int8)
    known = (label != IGNORE_LABEL) & (rough != IGNORE_LABEL)
    cause[known & (label == 1)] = SAFE
    cause[known & (label == 0) & (rough == 0)] = ROUGH
    cause[known & (label == 0) & (rough == 1)] = SLOPE_ONLY
    return cause


def slope_alone_coded(label: np.ndarray, rough: np.ndarray) -> np.ndarray:
    """The slope & roughness ``label`` (uint8) with its pixels unsafe by slope alone (where the
    roughness-only label ``rough`` is safe) set to :data:`SLOPE_ALONE_LABEL`: what a loss that
    weights those pixels trains on. Everything else is ``label`` unchanged."""
    if label.shape != rough.shape:
        raise ValueError(f"label {label.shape} and roughness-only label {rough.shape} differ in "
                         "shape: both must be one frame's labels")  # fmt: skip
    out = np.asarray(label, np.uint8).copy()
    out[label_causes(label, rough) == SLOPE_ONLY] = SLOPE_ALONE_LABEL
    return out


# --------------------------------------------------------------------------- validation


def _as_label(label: ArrayLike) -> np.ndarray:
    arr = np.asarray(label)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(
            f"label must be an integer array with values in {{0, 1, 255}}, got dtype {arr.dtype}"
        )
    bad = (arr != SAFE_LABEL) & (arr != UNSAFE_LABEL) & (arr != IGNORE_LABEL)
    if bad.any():
        values = np.unique(arr[bad])[:5].tolist()
        raise ValueError(
            f"label values must be 0 (unsafe), 1 (safe) or 255 (ignored); got {values}"
        )
    return arr


def _as_bool(x: ArrayLike, name: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.dtype == bool:
        return arr
    if np.issubdtype(arr.dtype, np.integer):
        if ((arr != 0) & (arr != 1)).any():
            raise ValueError(f"{name} must be boolean or contain only 0/1")
        return arr.astype(bool)
    raise ValueError(
        f"{name} must be a boolean (or 0/1 integer) array, got dtype {arr.dtype}; "
        "threshold probabilities before computing safety metrics"
    )


def _as_float(x: ArrayLike, name: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.dtype == bool or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise ValueError(f"{name} must be a real-valued array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def _check_shapes(**arrays: np.ndarray) -> None:
    shapes = {name: a.shape for name, a in arrays.items()}
    if len(set(shapes.values())) > 1:
        desc = ", ".join(f"{name}{shape}" for name, shape in shapes.items())
        raise ValueError(f"shape mismatch: {desc}")


def _div(num: float, den: float) -> float:
    return float(num) / float(den) if den else math.nan


# --------------------------------------------------------------------------- safety counts


@dataclass(frozen=True)
class SafetyCounts:
    """Confusion counts of a safety map; add instances (``+`` or ``sum``) to accumulate images.

    ``true_unsafe`` and ``false_unsafe`` include the screened pixels (which are marked unsafe);
    ``screened_unsafe`` and ``screened_safe`` say how many of them were screened.
    """

    true_safe: int = 0
    false_safe: int = 0
    true_unsafe: int = 0
    false_unsafe: int = 0
    screened_safe: int = 0
    screened_unsafe: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value < 0:
                raise ValueError(f"{f.name} must be non-negative, got {value}")
        if self.screened_safe > self.false_unsafe or self.screened_unsafe > self.true_unsafe:
            raise ValueError("screened counts cannot exceed false_unsafe / true_unsafe")

    @classmethod
    def from_arrays(
        cls, pred_safe: ArrayLike, label: ArrayLike, screened: ArrayLike | None = None
    ) -> SafetyCounts:
        """Count one image or a batch (any shape, all inputs the same shape).

        ``pred_safe``: bool (or 0/1) predicted-safe map. ``label``: integer labels in
        {0, 1, 255}. ``screened``: optional bool map of pixels above the uncertainty threshold;
        screened pixels are treated as predicted unsafe regardless of ``pred_safe``.
        """
        pred = _as_bool(pred_safe, "pred_safe")
        lab = _as_label(label)
        if screened is None:
            scr = np.zeros(pred.shape, dtype=bool)
            _check_shapes(pred_safe=pred, label=lab)
        else:
            scr = _as_bool(screened, "screened")
            _check_shapes(pred_safe=pred, label=lab, screened=scr)
        safe = lab == SAFE_LABEL
        unsafe = lab == UNSAFE_LABEL
        pred_eff = pred & ~scr
        return cls(
            true_safe=int(np.count_nonzero(pred_eff & safe)),
            false_safe=int(np.count_nonzero(pred_eff & unsafe)),
            true_unsafe=int(np.count_nonzero(~pred_eff & unsafe)),
            false_unsafe=int(np.count_nonzero(~pred_eff & safe)),
            screened_safe=int(np.count_nonzero(scr & safe)),
            screened_unsafe=int(np.count_nonzero(scr & unsafe)),
        )

    def __add__(self, other: object) -> SafetyCounts:
        if not isinstance(other, SafetyCounts):
            return NotImplemented
        return SafetyCounts(
            **{f.name: getattr(self, f.name) + getattr(other, f.name) for f in fields(self)}
        )

    def __radd__(self, other: object) -> SafetyCounts:
        # Lets the builtin ``sum(counts)`` start from 0.
        if isinstance(other, int) and other == 0:
            return self
        return NotImplemented

    @property
    def labelled(self) -> int:
        """Pixels with a safety label (label != 255)."""
        return self.true_safe + self.false_safe + self.true_unsafe + self.false_unsafe

    @property
    def screened(self) -> int:
        """Labelled pixels above the uncertainty threshold."""
        return self.screened_safe + self.screened_unsafe

    @property
    def valid(self) -> int:
        """Labelled pixels that were not screened (the paper's "valid pixels")."""
        return self.labelled - self.screened

    def metrics(self) -> dict[str, float | int]:
        """Precision, sensitivity, accuracy, mIoU, screening rate (fractions) plus the counts.

        See the module docstring for the definitions and the NaN (0/0) conventions.
        """
        ts, fs = self.true_safe, self.false_safe
        tu_v = self.true_unsafe - self.screened_unsafe
        valid = self.valid
        iou_terms = [
            _div(ts, valid - tu_v),  # TS / (TS + FS + FU_v)
            _div(tu_v, valid - ts),  # TU_v / (TU_v + FS + FU_v)
        ]
        defined = [t for t in iou_terms if not math.isnan(t)]
        miou = sum(defined) / len(defined) if defined else math.nan
        out: dict[str, float | int] = {
            "precision": _div(ts, ts + fs),
            "sensitivity": _div(ts, ts + self.false_unsafe),
            "accuracy": _div(ts + tu_v, valid),
            "miou": miou,
            "screening_rate": _div(self.screened, self.labelled),
        }
        out.update(asdict(self))
        out["valid"] = valid
        out["labelled"] = self.labelled
        out["screened"] = self.screened
        return out


def safety_metrics(
    pred_safe: ArrayLike, label: ArrayLike, screened: ArrayLike | None = None
) -> dict[str, float | int]:
    """Paper metrics of a safety map or batch; thin wrapper over :class:`SafetyCounts`.

    Returns ``precision``, ``sensitivity``, ``accuracy``, ``miou``, ``screening_rate`` as
    fractions in [0, 1] (NaN for 0/0) and the counts ``true_safe``, ``false_safe``,
    ``true_unsafe``, ``false_unsafe``, ``screened_safe``, ``screened_unsafe``, ``valid``,
    ``labelled``, ``screened``. Metrics of a batch pool all pixels (micro average).
    """
    return SafetyCounts.from_arrays(pred_safe, label, screened).metrics()


def per_image_counts(
    pred_safe: ArrayLike, label: ArrayLike, screened: ArrayLike | None = None
) -> list[SafetyCounts]:
    """One :class:`SafetyCounts` per image along the first axis of a batch."""
    pred = np.asarray(pred_safe)
    lab = np.asarray(label)
    if pred.ndim < 1:
        raise ValueError("per-image counts need a batch axis (ndim >= 1)")
    scr = None if screened is None else np.asarray(screened)
    _check_shapes(pred_safe=pred, label=lab, **({} if scr is None else {"screened": scr}))
    return [
        SafetyCounts.from_arrays(pred[i], lab[i], None if scr is None else scr[i])
        for i in range(pred.shape[0])
    ]


def per_image_metrics(
    pred_safe: ArrayLike, label: ArrayLike, screened: ArrayLike | None = None
) -> list[dict[str, float | int]]:
    """:func:`safety_metrics` of each image along the first axis (for per-image plots)."""
    return [c.metrics() for c in per_image_counts(pred_safe, label, screened)]


def total_counts(counts: Iterable[SafetyCounts]) -> SafetyCounts:
    """Sum of counts (the empty sum is all zeros)."""
    total = SafetyCounts()
    for c in counts:
        total = total + c
    return total


# --------------------------------------------------------------------------- beyond the paper


def expected_calibration_error(prob_safe: ArrayLike, label: ArrayLike, bins: int = 15) -> float:
    """Expected calibration error of safe-probabilities over labelled pixels.

    The predicted class is the argmax (safe iff ``prob_safe >= 0.5``), its confidence is
    ``max(p, 1 - p)`` and it is correct when it equals the label. Confidences are put in
    ``bins`` equal-width bins over [0, 1] (bin ``k`` is ``(k/bins, (k+1)/bins]``, confidence 0
    falls in the first bin); ECE = sum over bins of ``n_bin / n * |accuracy - mean confidence|``.
    Since confidences are >= 0.5 the lower half of the bins stays empty. Pixels labelled 255
    are ignored; returns NaN when no pixel is labelled.
    """
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or bins < 1:
        raise ValueError(f"bins must be a positive integer, got {bins!r}")
    p = _as_float(prob_safe, "prob_safe")
    lab = _as_label(label)
    _check_shapes(prob_safe=p, label=lab)
    if ((p < 0) | (p > 1)).any():
        raise ValueError("prob_safe must lie in [0, 1]")
    keep = lab != IGNORE_LABEL
    p, lab = p[keep], lab[keep]
    n = p.size
    if n == 0:
        return math.nan
    pred = p >= 0.5
    conf = np.maximum(p, 1.0 - p)
    correct = (pred == (lab == SAFE_LABEL)).astype(np.float64)
    idx = np.clip(np.ceil(conf * bins).astype(np.int64) - 1, 0, bins - 1)
    acc_sum = np.bincount(idx, weights=correct, minlength=bins)
    conf_sum = np.bincount(idx, weights=conf, minlength=bins)
    return float(np.abs(acc_sum - conf_sum).sum() / n)


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks with ties given their average rank."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    upper = np.cumsum(counts)
    avg = upper - (counts - 1) / 2.0
    return avg[inverse.ravel()]


def auroc(score: ArrayLike, label: ArrayLike) -> float:
    """AUROC of ``score`` as a score for the *safe* label (higher = more likely safe).

    The Mann-Whitney statistic with average ranks: the fraction of (safe, unsafe) pixel pairs
    in which the safe pixel scores higher, a tie counting 1/2; so 1 = perfect ranking, 0 =
    reversed, 0.5 = uninformative (e.g. a constant score). Pixels labelled 255 are ignored;
    returns NaN when no labelled pixel is safe or none is unsafe.
    """
    s = _as_float(score, "score")
    lab = _as_label(label)
    _check_shapes(score=s, label=lab)
    keep = lab != IGNORE_LABEL
    s = s[keep]
    safe = lab[keep] == SAFE_LABEL
    n_pos = int(np.count_nonzero(safe))
    n_neg = s.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return math.nan
    rank_sum = float(_average_ranks(s)[safe].sum())
    return (rank_sum - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg)


def auroc_from_histograms(pos: np.ndarray, neg: np.ndarray) -> float:
    """AUROC from score histograms of the positives and negatives (ties within a bin: 1/2)."""
    n_pos, n_neg = float(pos.sum()), float(neg.sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    below = np.concatenate([[0.0], np.cumsum(neg)[:-1]])
    return float((pos * (below + 0.5 * neg)).sum() / (n_pos * n_neg))


class ScoreHistogram:
    """P(safe) counted in ``bins`` equal bins over [0, 1], safe and unsafe pixels apart: the
    pooled AUROC of any number of frames without keeping their pixels (label 255 ignored)."""

    def __init__(self, bins: int = 2048) -> None:
        self.bins = int(bins)
        self.pos = np.zeros(self.bins)
        self.neg = np.zeros(self.bins)

    def add(self, p_safe: np.ndarray, label: np.ndarray) -> None:
        """Count the pixels of one frame (or batch): ``p_safe`` and ``label`` of one shape."""
        idx = np.minimum((p_safe * self.bins).astype(np.int64), self.bins - 1)
        self.pos += np.bincount(idx[label == SAFE_LABEL], minlength=self.bins)
        self.neg += np.bincount(idx[label == UNSAFE_LABEL], minlength=self.bins)

    def auroc(self) -> float:
        """The AUROC of the counts so far (ties within a bin count 1/2; NaN without both)."""
        return auroc_from_histograms(self.pos, self.neg)


def auroc_difference_interval(
    score_a: ArrayLike, score_b: ArrayLike, label: ArrayLike, frame: ArrayLike,
    *, n_boot: int = 1000, seed: int = 1,
) -> tuple[float, float]:  # fmt: skip
    """95 % bootstrap interval of ``auroc(score_a) - auroc(score_b)`` over frames, paired.

    ``frame`` gives each pixel's frame index (0 .. k-1); every resample draws k frames with
    replacement (``numpy.random.default_rng(seed).integers(0, k, k)`` per resample) and pools
    their pixels for both scores, so the two AUROCs always see the same pixels.
    """
    a, b = _as_float(score_a, "score_a"), _as_float(score_b, "score_b")
    lab = _as_label(label)
    fr = np.asarray(frame).ravel()
    _check_shapes(score_a=a, score_b=b, label=lab, frame=fr)
    k = int(fr.max()) + 1
    rows_of = [np.flatnonzero(fr == j) for j in range(k)]
    rng = np.random.default_rng(seed)
    diffs = []
    for _ in range(n_boot):
        pick = np.concatenate([rows_of[j] for j in rng.integers(0, k, k)])
        diffs.append(auroc(a[pick], lab[pick]) - auroc(b[pick], lab[pick]))
    return float(np.percentile(diffs, 2.5)), float(np.percentile(diffs, 97.5))


def error_detection_auroc(entropy: ArrayLike, pred_safe: ArrayLike, label: ArrayLike) -> float:
    """AUROC of ``entropy`` as a score for detecting misclassified labelled pixels.

    Positives are labelled pixels where ``pred_safe`` disagrees with the label; higher entropy
    should mean "more likely wrong". Computed by the Mann-Whitney rank statistic with average
    ranks for ties (a tie between a positive and a negative counts 1/2), so 1 = perfect
    detector, 0.5 = uninformative. Pixels labelled 255 are ignored; returns NaN when there are
    no errors or no correct pixels.
    """
    u = _as_float(entropy, "entropy")
    pred = _as_bool(pred_safe, "pred_safe")
    lab = _as_label(label)
    _check_shapes(entropy=u, pred_safe=pred, label=lab)
    keep = lab != IGNORE_LABEL
    u = u[keep]
    wrong = pred[keep] != (lab[keep] == SAFE_LABEL)
    n_pos = int(np.count_nonzero(wrong))
    n_neg = u.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = _average_ranks(u)
    rank_sum = float(ranks[wrong].sum())
    return (rank_sum - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg)


def pavpu(
    pred_safe: ArrayLike,
    entropy: ArrayLike,
    label: ArrayLike,
    threshold: float,
    patch_size: int = 1,
    accuracy_threshold: float = 0.5,
) -> float:
    """Patch accuracy vs patch uncertainty (Mukhoti & Gal, 2018).

    PAvPU = (n_ac + n_iu) / (n_ac + n_au + n_ic + n_iu): the fraction of patches that are
    accurate and certain or inaccurate and uncertain. With ``patch_size=1`` (default) every
    labelled pixel is a patch: accurate = prediction matches the label, certain =
    ``entropy <= threshold`` (the complement of the paper's screening, "above the threshold").
    With ``patch_size=k > 1`` the last two axes are tiled into non-overlapping k x k patches
    (edge patches may be smaller); a patch is accurate when the accuracy over its labelled
    pixels is ``>= accuracy_threshold`` and certain when the mean entropy over its labelled
    pixels is ``<= threshold``. Pixels labelled 255 are ignored and patches without labelled
    pixels are skipped; returns NaN when no patch remains.
    """
    if isinstance(patch_size, bool) or not isinstance(patch_size, (int, np.integer)):
        raise ValueError(f"patch_size must be a positive integer, got {patch_size!r}")
    if patch_size < 1:
        raise ValueError(f"patch_size must be a positive integer, got {patch_size!r}")
    if not math.isfinite(threshold):
        raise ValueError("threshold must be finite")
    if not 0.0 <= accuracy_threshold <= 1.0:
        raise ValueError("accuracy_threshold must lie in [0, 1]")
    pred = _as_bool(pred_safe, "pred_safe")
    u = _as_float(entropy, "entropy")
    lab = _as_label(label)
    _check_shapes(pred_safe=pred, entropy=u, label=lab)
    labelled = lab != IGNORE_LABEL
    correct = (pred == (lab == SAFE_LABEL)) & labelled

    if patch_size == 1:
        n = int(np.count_nonzero(labelled))
        if n == 0:
            return math.nan
        certain = u <= threshold
        wrong = labelled & ~correct
        good = np.count_nonzero(correct & certain) + np.count_nonzero(wrong & ~certain)
        return good / n

    if pred.ndim < 2:
        raise ValueError("patch_size > 1 needs arrays with at least 2 dimensions (..., H, W)")
    k = int(patch_size)
    h, w = pred.shape[-2:]
    ph, pw = -(-h // k), -(-w // k)
    pad = [(0, 0)] * (pred.ndim - 2) + [(0, ph * k - h), (0, pw * k - w)]

    def patch_sum(a: np.ndarray) -> np.ndarray:
        a = np.pad(a.astype(np.float64), pad)
        a = a.reshape(*a.shape[:-2], ph, k, pw, k)
        return a.sum(axis=(-3, -1))

    n_lab = patch_sum(labelled)
    n_cor = patch_sum(correct)
    u_sum = patch_sum(np.where(labelled, u, 0.0))
    has = n_lab > 0
    if not has.any():
        return math.nan
    acc = n_cor[has] / n_lab[has]
    unc = u_sum[has] / n_lab[has]
    accurate = acc >= accuracy_threshold
    certain = unc <= threshold
    good = np.count_nonzero(accurate & certain) + np.count_nonzero(~accurate & ~certain)
    return good / accurate.size


def grid_ceiling(label: ArrayLike, factor: int) -> np.ndarray:
    """The P(safe) map of an oracle whose logits live on a grid ``1/factor`` of the image.

    Each ``factor`` x ``factor`` block gets the safe fraction of its labelled pixels (label
    255 ignored); a block without a labelled pixel gets the safe fraction of the labelled
    pixels in its 3 x 3 block neighbourhood, or 0.5 if that has none either. The block means
    are then upsampled to the image size exactly as BICNet upsamples its logits
    (:func:`perception.bicnet._resize`: bilinear, ``align_corners=True``): ``factor=8``
    (BICNet's classifier grid) goes 1/8 -> 1/4 -> full, ``factor=4`` (the grid of its
    upsampled logits) 1/4 -> full.

    This score is one that BICNet's head can realise (node logits affine in the block means
    give the same ranking and the same ``> 0.5`` call), so it is a reference for what the
    output grid allows, not a proven upper bound. ``label``: integer (..., H, W) in
    {0, 1, 255}, H and W multiples of ``factor``. Returns float32 of the same shape.
    """
    if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)):
        raise ValueError(f"factor must be 4 or 8, got {factor!r}")
    if factor not in (4, 8):
        raise ValueError(f"factor must be 4 or 8 (BICNet's output grids), got {factor!r}")
    lab = _as_label(label)
    if lab.ndim < 2:
        raise ValueError(f"label must have at least 2 dimensions (..., H, W), got {lab.shape}")
    f = int(factor)
    h, w = lab.shape[-2:]
    if h == 0 or w == 0 or h % f or w % f:
        raise ValueError(
            f"label height and width must be positive multiples of factor {f}, got {lab.shape}"
        )
    import torch
    import torch.nn.functional as F

    lead = lab.shape[:-2]
    lab3 = lab.reshape(-1, h // f, f, w // f, f)
    n_lab = (lab3 != IGNORE_LABEL).sum(axis=(2, 4), dtype=np.float64)  # (B, h/f, w/f)
    n_safe = (lab3 == SAFE_LABEL).sum(axis=(2, 4), dtype=np.float64)
    # 3 x 3 neighbourhood sums for blocks without labels
    pad = ((0, 0), (1, 1), (1, 1))
    gh, gw = h // f, w // f
    lab_p, safe_p = np.pad(n_lab, pad), np.pad(n_safe, pad)
    nb_lab = sum(lab_p[:, i : i + gh, j : j + gw] for i in range(3) for j in range(3))
    nb_safe = sum(safe_p[:, i : i + gh, j : j + gw] for i in range(3) for j in range(3))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n_lab > 0, n_safe / n_lab, np.where(nb_lab > 0, nb_safe / nb_lab, 0.5))
    # float64 so that a constant neighbourhood stays exactly constant after the cast to float32
    x = torch.from_numpy(mean)[:, None]
    steps = [(h // 4, w // 4), (h, w)] if f == 8 else [(h, w)]
    with torch.no_grad():
        for size in steps:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    return x[:, 0].numpy().astype(np.float32).reshape(*lead, h, w)

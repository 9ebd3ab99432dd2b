"""Statistics for a landing benchmark whose episodes are clustered by scene.

Several episodes of one scene share terrain, sun and perception, so they are not independent:
a binomial interval over episodes is too narrow. The honest intervals here come from a
*scene bootstrap*: resample the scenes with replacement, keep every episode of a drawn scene,
and recompute the rate as ``sum(y over drawn episodes) / count(drawn episodes)`` (a ratio
estimator); the interval is the percentile interval of those replicates.

Agents are compared by paired differences on the same episodes. :func:`scene_bootstrap_draws`
depends only on the number of distinct scenes and the seed, so every function given the same
``scenes`` and ``seed`` uses the same resampled scenes: the replicates of several agents (see
:func:`bootstrap_replicates`) line up replicate by replicate, and the replicates of a
difference are the differences of the replicates.

- :func:`wilson_interval`: the Wilson score interval for ``successes`` out of ``n`` (iid).
- :func:`scene_bootstrap_rate`: mean of ``y`` with its scene-bootstrap interval.
- :func:`paired_difference`: mean of ``y_a - y_b`` with its scene-bootstrap interval.
- :func:`intraclass_correlation`, :func:`effective_sample_size`: how much the clustering
  costs (one-way ANOVA ICC for unequal scene sizes; ``N / design effect``).
- :func:`forest_plot`: a PNG forest plot of several intervals (OpenCV, no matplotlib).

Scenes may be any hashable labels (ints, strings, tuples, ...). Bootstrap draws index the
distinct labels in sorted order (order of first appearance when the labels cannot be sorted).
"""

from __future__ import annotations

import math
import os
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist

import cv2
import numpy as np
from numpy.typing import ArrayLike

from hd_gym.files import write_atomic

__all__ = [
    "Interval",
    "bootstrap_replicates",
    "effective_sample_size",
    "forest_plot",
    "intraclass_correlation",
    "paired_difference",
    "scene_bootstrap_draws",
    "scene_bootstrap_rate",
    "scene_codes",
    "wilson_interval",
]

# Elements gathered per chunk when summing bootstrap replicates (bounds temporary memory).
_CHUNK_ELEMENTS = 1 << 22


@dataclass(frozen=True)
class Interval:
    """A point estimate with a confidence interval ``[lo, hi]``."""

    estimate: float
    lo: float
    hi: float

    def to_dict(self) -> dict[str, float]:
        """``{"estimate": ..., "lo": ..., "hi": ...}`` as plain floats."""
        return {"estimate": float(self.estimate), "lo": float(self.lo), "hi": float(self.hi)}


# --------------------------------------------------------------------------- validation


def _check_conf(conf: float) -> float:
    conf = float(conf)
    if not 0.0 < conf < 1.0:
        raise ValueError(f"conf must be in (0, 1), got {conf}")
    return conf


def _check_n_boot(n_boot: int) -> int:
    if isinstance(n_boot, bool) or int(n_boot) != n_boot or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer, got {n_boot!r}")
    return int(n_boot)


def _as_int(value: int, name: str) -> int:
    if isinstance(value, bool) or not float(value).is_integer():
        raise ValueError(f"{name} must be an integer, got {value!r}")
    return int(value)


def _outcomes(y: ArrayLike, n: int, name: str = "y") -> np.ndarray:
    arr = np.asarray(y, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if arr.size != n:
        raise ValueError(f"{name} has {arr.size} values but scenes has {n} episodes")
    if np.isnan(arr).any():
        raise ValueError(f"{name} contains NaN")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains infinite values")
    return arr


def scene_codes(scenes: Sequence[Hashable] | np.ndarray) -> tuple[np.ndarray, list]:
    """``(codes, labels)``: each episode's index into the distinct scene ``labels``.

    ``labels`` are sorted (order of first appearance when they cannot be sorted); bootstrap
    draws index this list. Raises ``ValueError`` on empty input or NaN labels.
    """
    if isinstance(scenes, (str, bytes)):
        raise ValueError("scenes must be a sequence of scene labels, not a string")
    if isinstance(scenes, np.ndarray):
        if scenes.ndim != 1:
            raise ValueError(f"scenes must be one-dimensional, got shape {scenes.shape}")
        if scenes.dtype.kind in "biufUSmM":
            if scenes.size == 0:
                raise ValueError("scenes is empty: need at least one episode")
            if scenes.dtype.kind in "fmM" and np.isnan(scenes).any():
                raise ValueError("scenes contains NaN labels")
            labels, codes = np.unique(scenes, return_inverse=True)
            return codes.reshape(-1).astype(np.intp), labels.tolist()
    items = list(scenes)
    if not items:
        raise ValueError("scenes is empty: need at least one episode")
    if any(s != s for s in items):  # NaN is the only label unequal to itself
        raise ValueError("scenes contains NaN labels")
    try:
        distinct = set(items)
    except TypeError as exc:
        raise TypeError(f"scene labels must be hashable: {exc}") from None
    try:
        labels = sorted(distinct)
    except TypeError:
        labels = list(dict.fromkeys(items))
    index = {label: i for i, label in enumerate(labels)}
    return np.fromiter((index[s] for s in items), dtype=np.intp, count=len(items)), labels


def _scene_sums(codes: np.ndarray, k: int, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sums = np.bincount(codes, weights=y, minlength=k)
    counts = np.bincount(codes, minlength=k).astype(np.float64)
    return sums, counts


# --------------------------------------------------------------------------- intervals


def _z(conf: float) -> float:
    return NormalDist().inv_cdf(0.5 + conf / 2.0)


def wilson_interval(successes: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval for a binomial proportion; ``(nan, nan)`` when ``n == 0``."""
    k = _as_int(successes, "successes")
    n = _as_int(n, "n")
    conf = _check_conf(conf)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"successes must be in [0, n] = [0, {n}], got {k}")
    if n == 0:
        return (math.nan, math.nan)
    z = _z(conf)
    p = k / n
    z2n = z * z / n
    centre = (p + z2n / 2.0) / (1.0 + z2n)
    half = z / (1.0 + z2n) * math.sqrt(p * (1.0 - p) / n + z2n / (4.0 * n))
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return (lo, hi)


def _draws(k: int, n_boot: int, seed: int) -> np.ndarray:
    dtype = np.int32 if k < 2**31 else np.int64
    return np.random.default_rng(seed).integers(0, k, size=(n_boot, k), dtype=dtype)


def _replicates(codes: np.ndarray, k: int, values: np.ndarray, draws: np.ndarray) -> np.ndarray:
    sums, counts = _scene_sums(codes, k, values)
    out = np.empty(draws.shape[0], dtype=np.float64)
    step = max(1, _CHUNK_ELEMENTS // k)
    for start in range(0, draws.shape[0], step):
        block = draws[start : start + step]
        out[start : start + step] = sums[block].sum(axis=1) / counts[block].sum(axis=1)
    return out


def _percentile_interval(estimate: float, reps: np.ndarray, conf: float) -> Interval:
    alpha = 1.0 - conf
    lo, hi = np.quantile(reps, [alpha / 2.0, 1.0 - alpha / 2.0])
    return Interval(float(estimate), float(lo), float(hi))


def scene_bootstrap_draws(
    scenes: Sequence[Hashable] | np.ndarray, n_boot: int = 10000, seed: int = 0
) -> np.ndarray:
    """Scene indices drawn with replacement, shape ``(n_boot, n_scenes)``.

    Row ``r`` lists the scenes (indices into :func:`scene_codes`' sorted labels) of bootstrap
    replicate ``r``. Depends only on the number of distinct scenes, ``n_boot`` and ``seed``;
    :func:`scene_bootstrap_rate` and :func:`paired_difference` use exactly these draws.
    """
    n_boot = _check_n_boot(n_boot)
    _, labels = scene_codes(scenes)
    return _draws(len(labels), n_boot, seed)


def bootstrap_replicates(
    scenes: Sequence[Hashable] | np.ndarray, y: ArrayLike, draws: np.ndarray
) -> np.ndarray:
    """The ratio estimate ``sum(y) / count`` over each replicate's drawn scenes, ``(n_boot,)``.

    ``draws`` comes from :func:`scene_bootstrap_draws` for the same ``scenes``; reuse it to put
    several agents on the same bootstrap replicates.
    """
    codes, labels = scene_codes(scenes)
    k = len(labels)
    values = _outcomes(y, codes.size)
    draws = np.asarray(draws)
    if draws.ndim != 2 or draws.shape[1] != k:
        raise ValueError(f"draws must have shape (n_boot, {k}), got {draws.shape}")
    if draws.dtype.kind not in "iu" or (draws.size and (draws.min() < 0 or draws.max() >= k)):
        raise ValueError(f"draws must be integer scene indices in [0, {k})")
    return _replicates(codes, k, values, draws)


def _rate(
    codes: np.ndarray, k: int, values: np.ndarray, n_boot: int, conf: float, seed: int
) -> Interval:
    conf = _check_conf(conf)
    n_boot = _check_n_boot(n_boot)
    estimate = float(values.mean())
    if k == 1:
        return Interval(estimate, estimate, estimate)
    reps = _replicates(codes, k, values, _draws(k, n_boot, seed))
    return _percentile_interval(estimate, reps, conf)


def scene_bootstrap_rate(
    scenes: Sequence[Hashable] | np.ndarray,
    y: ArrayLike,
    *,
    n_boot: int = 10000,
    conf: float = 0.95,
    seed: int = 0,
) -> Interval:
    """Mean of ``y`` over episodes with a percentile scene-bootstrap interval.

    Each replicate draws the scenes with replacement and takes ``sum(y) / count`` over all
    episodes of the drawn scenes. With a single scene the interval collapses to the estimate.
    """
    codes, labels = scene_codes(scenes)
    values = _outcomes(y, codes.size)
    return _rate(codes, len(labels), values, n_boot, conf, seed)


def paired_difference(
    scenes: Sequence[Hashable] | np.ndarray,
    y_a: ArrayLike,
    y_b: ArrayLike,
    *,
    n_boot: int = 10000,
    conf: float = 0.95,
    seed: int = 0,
) -> Interval:
    """Mean of ``y_a - y_b`` over paired episodes with its scene-bootstrap interval.

    Both agents see the same resampled scenes (the bootstrap runs on per-episode differences),
    so scene-level difficulty shared by the two agents cancels.
    """
    codes, labels = scene_codes(scenes)
    a = _outcomes(y_a, codes.size, "y_a")
    b = _outcomes(y_b, codes.size, "y_b")
    return _rate(codes, len(labels), a - b, n_boot, conf, seed)


# --------------------------------------------------------------------------- clustering


def intraclass_correlation(scenes: Sequence[Hashable] | np.ndarray, y: ArrayLike) -> float:
    """One-way ANOVA ICC with unequal scene sizes: ``(MSB - MSW) / (MSB + (m0 - 1) MSW)``.

    ``m0 = (N - sum(m_i^2) / N) / (k - 1)``. ``nan`` with fewer than two scenes, no
    within-scene degrees of freedom (every scene has one episode) or zero total variance.
    """
    codes, labels = scene_codes(scenes)
    values = _outcomes(y, codes.size)
    k, n = len(labels), values.size
    if k < 2 or n - k < 1:
        return math.nan
    sums, counts = _scene_sums(codes, k, values)
    means = sums / counts
    grand = values.mean()
    ssb = float(np.sum(counts * (means - grand) ** 2))
    ssw = float(np.sum((values - means[codes]) ** 2))
    if ssb + ssw <= 0.0:
        return math.nan
    msb = ssb / (k - 1)
    msw = ssw / (n - k)
    m0 = (n - float(np.sum(counts**2)) / n) / (k - 1)
    denom = msb + (m0 - 1.0) * msw
    if denom <= 0.0:
        return math.nan
    return float((msb - msw) / denom)


def effective_sample_size(scenes: Sequence[Hashable] | np.ndarray, y: ArrayLike) -> float:
    """``N / (1 + (m_bar - 1) * max(ICC, 0))`` with ``m_bar = sum(m_i^2) / N``; ``N`` if ICC nan."""
    codes, labels = scene_codes(scenes)
    _outcomes(y, codes.size)
    n = codes.size
    icc = intraclass_correlation(scenes, y)
    if math.isnan(icc):
        return float(n)
    counts = np.bincount(codes, minlength=len(labels)).astype(np.float64)
    m_bar = float(np.sum(counts**2)) / n
    return float(n / (1.0 + (m_bar - 1.0) * max(icc, 0.0)))


# --------------------------------------------------------------------------- forest plot

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BLACK = (0, 0, 0)
_AXIS_GREY = (90, 90, 90)
_GREEN = (40, 150, 40)  # BGR
_RED = (40, 40, 200)
_GREY = (140, 140, 140)


def _nice_ticks(lo: float, hi: float, target: int = 9) -> np.ndarray:
    """Round tick positions (1, 2, 2.5, 5 x 10^k steps) covering ``[lo, hi]``."""
    span = hi - lo
    raw = span / max(target - 1, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(first, hi + step * 1e-6, step)
    return np.round(ticks / step) * step


def _fmt_tick(value: float) -> str:
    text = f"{value:.6g}"
    return "0" if text in ("-0", "0") else text


def _fit(text: str, width: int, scale: float) -> str:
    """``text``, cut and ended with "..." where it is wider than ``width`` pixels."""
    if cv2.getTextSize(text, _FONT, scale, 1)[0][0] <= width:
        return text
    while text and cv2.getTextSize(text + "...", _FONT, scale, 1)[0][0] > width:
        text = text[:-1]
    return text + "..."


def _text(img: np.ndarray, text: str, x: int, y: int, scale: float, align: str = "left") -> None:
    """Draw ``text`` with its baseline at ``y``; ``x`` is its left edge, centre or vertical mid.

    ``align``: "left" (x = left edge), "centre" (x = horizontal centre) or "middle" (x = left
    edge, y = vertical centre of the text).
    """
    (w, h), _ = cv2.getTextSize(text, _FONT, scale, 1)
    if align == "centre":
        x -= w // 2
    elif align == "middle":
        y += h // 2
    cv2.putText(img, text, (x, y), _FONT, scale, _BLACK, 1, cv2.LINE_AA)


def forest_plot(
    rows: Sequence[tuple[str, Interval]],
    path: str | os.PathLike[str],
    *,
    title: str,
    xlabel: str = "paired difference in safe-landing rate (percentage points)",
) -> Path:
    """Write a forest plot PNG (one row per label; values are fractions, drawn in points).

    Each row has a dot at the estimate and a bar from ``lo`` to ``hi``: green when the whole
    interval is above 0, red when below, grey otherwise; a dashed line marks 0, and the numbers
    are written on the right. The image is 900 px wide and ``100 + 36 * len(rows)`` px high.
    Written atomically; returns ``path``.
    """
    width, row_h, top, bottom = 900, 36, 44, 56
    height = top + row_h * len(rows) + bottom
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    scale, small = 0.5, 0.42

    labels = [_fit(str(label), int(width * 0.35), scale) for label, _ in rows]
    label_w = max([cv2.getTextSize(s, _FONT, scale, 1)[0][0] for s in labels] + [40])
    x0 = 12 + label_w + 14
    x1 = width - 190  # right column: "estimate [lo, hi]"

    values = [100.0 * float(v) for _, iv in rows for v in (iv.estimate, iv.lo, iv.hi)]
    finite = [v for v in values if math.isfinite(v)] + [0.0]
    vmin, vmax = min(finite), max(finite)
    if vmax - vmin < 1e-9:
        vmin, vmax = vmin - 1.0, vmax + 1.0
    pad = 0.05 * (vmax - vmin)
    ticks = _nice_ticks(vmin - pad, vmax + pad)
    vmin, vmax = min(vmin - pad, float(ticks[0])), max(vmax + pad, float(ticks[-1]))

    def px(fraction: float) -> int:
        return int(round(x0 + (100.0 * fraction - vmin) / (vmax - vmin) * (x1 - x0)))

    _text(img, _fit(title, width - 20, 0.6), width // 2, 26, 0.6, "centre")

    axis_y = top + row_h * len(rows) + 4
    cv2.line(img, (x0, axis_y), (x1, axis_y), _AXIS_GREY, 1, cv2.LINE_AA)
    for t in ticks:
        x = px(float(t) / 100.0)
        cv2.line(img, (x, axis_y), (x, axis_y + 5), _AXIS_GREY, 1, cv2.LINE_AA)
        _text(img, _fmt_tick(float(t)), x, axis_y + 22, small, "centre")
    _text(img, _fit(xlabel, width - 20, small), (x0 + x1) // 2, height - 10, small, "centre")

    zero = px(0.0)
    for y in range(top - 6, axis_y, 8):
        cv2.line(img, (zero, y), (zero, min(y + 4, axis_y)), _AXIS_GREY, 1, cv2.LINE_AA)

    for i, ((_, iv), label) in enumerate(zip(rows, labels, strict=True)):
        cy = top + row_h * i + row_h // 2
        _text(img, label, 12, cy, scale, "middle")
        est, lo, hi = float(iv.estimate), float(iv.lo), float(iv.hi)
        color = _GREY
        if math.isfinite(lo) and math.isfinite(hi):
            color = _GREEN if lo > 0 else _RED if hi < 0 else _GREY
            cv2.line(img, (px(lo), cy), (px(hi), cy), color, 3, cv2.LINE_AA)
            for end in (px(lo), px(hi)):
                cv2.line(img, (end, cy - 6), (end, cy + 6), color, 2, cv2.LINE_AA)
        if math.isfinite(est):
            cv2.circle(img, (px(est), cy), 6, color, -1, cv2.LINE_AA)
            cv2.circle(img, (px(est), cy), 6, _BLACK, 1, cv2.LINE_AA)
        if all(math.isfinite(v) for v in (est, lo, hi)):
            nums = f"{100 * est:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
        else:
            nums = "n/a"
        _text(img, nums, x1 + 14, cy, small, "middle")

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("cv2.imencode failed to encode the forest plot")
    return write_atomic(Path(path), buf.tobytes())

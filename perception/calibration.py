"""Calibration and selective prediction of BICNet's P(safe).

- :func:`fit_temperature` fits one temperature T on the logit of the MC-mean P(safe) by
  minimising the negative log-likelihood of the labels (temperature scaling on the predictive
  mean); :func:`apply_temperature` applies it. Fit it on the validation split, never on test.
- :func:`reliability_curve` bins P(safe) by confidence for a reliability diagram
  (:func:`reliability_png`); :func:`perception.metrics.expected_calibration_error` is the ECE.
- :func:`precision_coverage` is the selective-prediction curve of the "safe" call: pixels
  called safe in order of a score (most trusted first), the precision of the called-safe
  pixels against the fraction of labelled pixels called safe (coverage), and the area under it.

Labels are uint8 1 safe / 0 unsafe / 255 none (ignored everywhere).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "PrecisionCoverage",
    "apply_temperature",
    "fit_temperature",
    "precision_coverage",
    "precision_coverage_png",
    "reliability_curve",
    "reliability_png",
    "safe_class_ece",
]

_EPS = 1e-6


def _labelled(prob: ArrayLike, label: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(prob, np.float64).ravel()
    y = np.asarray(label).ravel()
    if p.shape != y.shape:
        raise ValueError(f"prob {p.shape} and label {y.shape} differ in size")
    keep = (y != 255) & np.isfinite(p)
    if not keep.any():
        raise ValueError("no labelled pixel (labels are all 255 or probabilities not finite)")
    return p[keep], (y[keep] == 1).astype(np.float64)


def _logit(p: np.ndarray) -> np.ndarray:
    q = np.clip(p, _EPS, 1 - _EPS)
    return np.log(q) - np.log1p(-q)


def apply_temperature(prob: ArrayLike, temperature: float) -> np.ndarray:
    """``sigmoid(logit(P) / T)``: P(safe) recalibrated by temperature ``T`` (> 0)."""
    t = float(temperature)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"temperature must be a positive number, got {temperature}")
    p = np.asarray(prob, np.float64)
    return (1.0 / (1.0 + np.exp(-_logit(p) / t))).astype(np.float32)


def fit_temperature(prob: ArrayLike, label: ArrayLike) -> float:
    """The temperature minimising the labels' negative log-likelihood (bounded 0.05..20)."""
    from scipy.optimize import minimize_scalar

    p, y = _labelled(prob, label)
    z = _logit(p)

    def nll(log_t: float) -> float:
        s = z / math.exp(log_t)
        # -[y log sigma(s) + (1 - y) log(1 - sigma(s))] = softplus(s) - y s
        return float(np.mean(np.logaddexp(0.0, s) - y * s))

    res = minimize_scalar(nll, bounds=(math.log(0.05), math.log(20.0)), method="bounded",
                          options={"xatol": 1e-6})  # fmt: skip
    return float(math.exp(res.x))


def reliability_curve(prob: ArrayLike, label: ArrayLike, bins: int = 15) -> dict[str, list]:
    """Equal-width bins of P(safe): mean predicted P, observed safe fraction and count."""
    p, y = _labelled(prob, label)
    idx = np.minimum((p * bins).astype(int), bins - 1)
    n = np.bincount(idx, minlength=bins)
    conf = np.bincount(idx, weights=p, minlength=bins)
    acc = np.bincount(idx, weights=y, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        return {"confidence": list(np.where(n > 0, conf / n, np.nan)),
                "safe_fraction": list(np.where(n > 0, acc / n, np.nan)),
                "count": [int(c) for c in n]}  # fmt: skip


def safe_class_ece(prob: ArrayLike, label: ArrayLike, bins: int = 15) -> float:
    """ECE of P(safe) itself (the reliability diagram's weighted gap): sum over equal-width
    bins of P of ``n_bin / n * |safe fraction - mean P|``. Unlike the top-label ECE
    (:func:`perception.metrics.expected_calibration_error`) over- and under-confidence in the
    two classes do not cancel."""
    c = reliability_curve(prob, label, bins)
    n = np.asarray(c["count"], float)
    gap = np.abs(np.asarray(c["safe_fraction"]) - np.asarray(c["confidence"]))
    return float(np.nansum(n * gap) / n.sum())


@dataclass(frozen=True)
class PrecisionCoverage:
    """The selective-prediction curve of the safe call (``coverage``, ``precision``: (n,))."""

    coverage: np.ndarray
    precision: np.ndarray
    area: float  # integral of precision over coverage, 0..max coverage
    max_coverage: float

    def precision_at(self, coverage: float) -> float:
        """Precision of the most trusted ``coverage`` fraction (nan beyond the curve)."""
        if coverage > self.max_coverage + 1e-12:
            return math.nan
        return float(np.interp(coverage, self.coverage, self.precision))


def precision_coverage(score: ArrayLike, label: ArrayLike, called: ArrayLike | None = None,
                       points: int = 200) -> PrecisionCoverage:  # fmt: skip
    """Pixels ``called`` safe (default all), taken in decreasing ``score``: after the first k,
    coverage k / N (N labelled pixels) and precision (safe among the k). ``points`` samples."""
    s = np.asarray(score, np.float64).ravel()
    y = np.asarray(label).ravel()
    c = np.ones(s.shape, bool) if called is None else np.asarray(called, bool).ravel()
    if not s.shape == y.shape == c.shape:
        raise ValueError(f"score {s.shape}, label {y.shape} and called {c.shape} differ")
    lab = y != 255
    n = int(lab.sum())
    if n == 0:
        raise ValueError("no labelled pixel")
    keep = lab & c & np.isfinite(s)
    order = np.argsort(-s[keep], kind="stable")
    safe = (y[keep][order] == 1).astype(np.float64)
    k = np.arange(1, safe.size + 1)
    prec = np.cumsum(safe) / k if safe.size else np.zeros(0)
    cov = k / n
    area = float(np.sum(prec) / n)  # the sum over pixels of precision * (1 / N)
    if safe.size > points:
        pick = np.unique(np.linspace(0, safe.size - 1, points).round().astype(int))
        cov, prec = cov[pick], prec[pick]
    return PrecisionCoverage(cov, prec, area, float(safe.size / n))


def _canvas(w: int, h: int) -> np.ndarray:
    return np.full((h, w, 3), 255, np.uint8)


def _plot(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | Path, *, title: str,
          xlabel: str, ylabel: str, diagonal: bool = False) -> Path:  # fmt: skip
    """A line plot on [0, 1] x [0, 1] drawn with OpenCV (atomic PNG)."""
    import cv2

    from hd_gym.files import write_atomic

    w, h, left, right, top, bottom = 640, 490, 70, 180, 55, 60
    img = _canvas(w, h)
    pw, ph = w - left - right, h - top - bottom

    def xy(x: float, y: float) -> tuple[int, int]:
        return int(left + x * pw), int(top + (1 - y) * ph)

    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, xy(0, 1), xy(1, 0), (0, 0, 0), 1)
    for t in np.linspace(0, 1, 6):
        cv2.putText(img, f"{t:.1f}", (xy(t, 0)[0] - 12, h - bottom + 20), font, 0.4, (0, 0, 0))
        cv2.putText(img, f"{t:.1f}", (left - 35, xy(0, t)[1] + 4), font, 0.4, (0, 0, 0))
    if diagonal:
        cv2.line(img, xy(0, 0), xy(1, 1), (160, 160, 160), 1, cv2.LINE_AA)
    cv2.putText(img, title, (left, 22), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (left + pw // 3, h - 15), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (5, top - 8), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    colours = [(200, 80, 20), (30, 140, 30), (20, 20, 200), (150, 40, 150), (20, 160, 200),
               (90, 90, 90)]  # fmt: skip
    for i, (name, (xs, ys)) in enumerate(curves.items()):
        col = colours[i % len(colours)]
        pts = [xy(float(a), float(b)) for a, b in zip(xs, ys, strict=True)
               if math.isfinite(a) and math.isfinite(b)]  # fmt: skip
        for a, b in zip(pts, pts[1:], strict=False):
            cv2.line(img, a, b, col, 2, cv2.LINE_AA)
        ly = top + 20 + 20 * i
        cv2.line(img, (w - right + 10, ly - 4), (w - right + 30, ly - 4), col, 2)
        cv2.putText(img, name[:24], (w - right + 35, ly), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img[..., ::-1])
    if not ok:
        raise ValueError("could not encode the plot")
    return write_atomic(Path(path), buf.tobytes())


def reliability_png(curves: Mapping[str, Mapping[str, list]], path: str | Path, *,
                    title: str) -> Path:  # fmt: skip
    """Reliability diagram: observed safe fraction against mean P(safe), one line a curve."""
    data = {k: (np.asarray(v["confidence"], float), np.asarray(v["safe_fraction"], float))
            for k, v in curves.items()}  # fmt: skip
    return _plot(data, path, title=title, xlabel="mean predicted P(safe)",
                 ylabel="observed safe fraction", diagonal=True)  # fmt: skip


def precision_coverage_png(curves: Mapping[str, PrecisionCoverage], path: str | Path, *,
                           title: str) -> Path:  # fmt: skip
    """Precision of the called-safe pixels against coverage, one line a score."""
    data = {k: (v.coverage, v.precision) for k, v in curves.items()}
    return _plot(data, path, title=title, xlabel="coverage (fraction of pixels called safe)",
                 ylabel="precision")  # fmt: skip

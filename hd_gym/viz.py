"""Pictures of DEMs and hazard maps (OpenCV only: no plotting stack needed).

Colours follow the paper: ground-truth safety maps are green (safe) and red (unsafe); a
prediction scored against ground truth is green true safe, yellow true unsafe, blue false
unsafe and red false safe. Invalid cells are drawn mid grey.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from hd_gym.files import write_atomic

# RGB
SAFE_RGB = (0, 200, 0)
UNSAFE_RGB = (220, 30, 30)
INVALID_RGB = (110, 110, 110)
PAPER_COLOURS: dict[str, tuple[int, int, int]] = {
    "true_safe": (0, 200, 0),
    "true_unsafe": (255, 225, 0),
    "false_unsafe": (30, 90, 255),
    "false_safe": (230, 20, 20),
}


def to_rgb(gray: np.ndarray) -> np.ndarray:
    """A 2-D uint8 image as H x W x 3 RGB."""
    return np.repeat(np.asarray(gray, np.uint8)[..., None], 3, axis=2)


def colorize(
    values: np.ndarray, vmin: float, vmax: float, *, colormap: int = cv2.COLORMAP_INFERNO
) -> np.ndarray:
    """Map a float array to RGB with an OpenCV colormap; NaN cells become grey."""
    v = np.asarray(values, np.float64)
    scaled = np.clip((v - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    idx = np.nan_to_num(scaled * 255.0, nan=0.0).astype(np.uint8)
    rgb = cv2.applyColorMap(idx, colormap)[..., ::-1].copy()
    rgb[~np.isfinite(v)] = INVALID_RGB
    return rgb


def safety_rgb(safe: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Ground-truth safety map in the paper's colours (green safe, red unsafe, grey invalid)."""
    out = np.empty((*safe.shape, 3), np.uint8)
    out[:] = UNSAFE_RGB
    out[safe] = SAFE_RGB
    if valid is not None:
        out[~valid] = INVALID_RGB
    return out


def confusion_rgb(pred_safe: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Prediction vs label (1 safe, 0 unsafe, 255 ignored) in the paper's four colours."""
    out = np.empty((*label.shape, 3), np.uint8)
    out[:] = INVALID_RGB
    truth_safe, truth_unsafe = label == 1, label == 0
    out[pred_safe & truth_safe] = PAPER_COLOURS["true_safe"]
    out[~pred_safe & truth_unsafe] = PAPER_COLOURS["true_unsafe"]
    out[~pred_safe & truth_safe] = PAPER_COLOURS["false_unsafe"]
    out[pred_safe & truth_unsafe] = PAPER_COLOURS["false_safe"]
    return out


def blend(base_rgb: np.ndarray, overlay_rgb: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """Alpha-blend an overlay onto an image of the same size."""
    return cv2.addWeighted(overlay_rgb, alpha, base_rgb, 1.0 - alpha, 0.0)


def fit(img: np.ndarray, size: int) -> np.ndarray:
    """Resize to ``size`` x ``size`` (area averaging when shrinking, nearest when growing)."""
    interp = cv2.INTER_AREA if img.shape[0] > size else cv2.INTER_NEAREST
    return cv2.resize(img, (size, size), interpolation=interp)


def titled(img: np.ndarray, title: str, *, bar: int = 28) -> np.ndarray:
    """Put a black title bar with white text above an RGB panel."""
    head = np.zeros((bar, img.shape[1], 3), np.uint8)
    cv2.putText(head, title, (6, bar - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)  # fmt: skip
    return np.vstack([head, img])


def colorbar(width: int, vmin: float, vmax: float, unit: str, *,
             colormap: int = cv2.COLORMAP_INFERNO, height: int = 26) -> np.ndarray:  # fmt: skip
    """A horizontal colour bar with its end values."""
    ramp = np.tile(np.linspace(vmin, vmax, width)[None, :], (10, 1))
    bar = colorize(ramp, vmin, vmax, colormap=colormap)
    text = np.zeros((height - 10, width, 3), np.uint8)
    for x, label in ((4, f"{vmin:g} {unit}"), (width - 80, f"{vmax:g} {unit}")):
        cv2.putText(text, label, (max(x, 0), height - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
    return np.vstack([bar, text])


def grid(panels: list[np.ndarray], cols: int, *, gap: int = 4) -> np.ndarray:
    """Tile equally wide RGB panels into rows of ``cols`` (panels padded to equal height)."""
    h = max(p.shape[0] for p in panels)
    w = panels[0].shape[1]
    padded = [np.vstack([p, np.zeros((h - p.shape[0], w, 3), np.uint8)]) for p in panels]
    while len(padded) % cols:
        padded.append(np.zeros((h, w, 3), np.uint8))
    rows = []
    for r in range(0, len(padded), cols):
        row = padded[r]
        for p in padded[r + 1 : r + cols]:
            row = np.hstack([row, np.zeros((h, gap, 3), np.uint8), p])
        rows.append(row)
    out = rows[0]
    for row in rows[1:]:
        out = np.vstack([out, np.zeros((gap, out.shape[1], 3), np.uint8), row])
    return out


def save_png(path: str | os.PathLike[str], rgb: np.ndarray) -> Path:
    """Write an RGB (or grey) image atomically (temp file + rename): PNG, or JPEG (quality
    70, so that figures stay under ~500 KB) when ``path`` ends in ``.jpg`` / ``.jpeg``."""
    path = Path(path)
    img = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    jpeg = path.suffix.lower() in (".jpg", ".jpeg")
    params = [cv2.IMWRITE_JPEG_QUALITY, 70] if jpeg else []
    ok, buf = cv2.imencode(".jpg" if jpeg else ".png", np.ascontiguousarray(img), params)
    if not ok:
        raise ValueError(f"could not encode an image of shape {rgb.shape} as "
                         f"{'JPEG' if jpeg else 'PNG'}")  # fmt: skip
    write_atomic(path, buf.tobytes())
    return path


def hazard_panels(shade: np.ndarray, hazard, *, size: int = 512, title: str = "") -> np.ndarray:
    """Four panels: shaded DEM, slope, roughness and the safe map over the shading.

    ``shade`` is a uint8 shaded relief of the DEM; ``hazard`` a :class:`hd_gym.hazard.HazardMap`.
    """
    p = hazard.params
    shade_rgb = fit(to_rgb(shade), size)
    slope = fit(colorize(hazard.slope, 0.0, 45.0), size)
    rough = fit(colorize(hazard.roughness, 0.0, 0.10, colormap=cv2.COLORMAP_VIRIDIS), size)
    safe = fit(safety_rgb(hazard.safe, hazard.valid), size)
    panels = [
        titled(shade_rgb, f"{title} shaded DEM".strip()),
        titled(np.vstack([slope, colorbar(size, 0, 45, "deg")]),
               f"slope (limit {p.slope_max_deg:g} deg)"),
        titled(np.vstack([rough, colorbar(size, 0, 0.10, "m",
                                          colormap=cv2.COLORMAP_VIRIDIS)]),
               f"roughness (limit {100 * p.roughness_max:g} cm)"),
        titled(blend(shade_rgb, safe, 0.5),
               f"{p.mode}: safe {100 * hazard.safe_fraction:.1f}% (green)"),
    ]  # fmt: skip
    return grid(panels, 2)


SERIES_RGB = [(0, 200, 0), (255, 170, 0), (30, 144, 255), (230, 40, 40), (200, 80, 255),
              (0, 220, 220), (240, 240, 240)]  # fmt: skip


def histogram_panel(series: dict[str, np.ndarray], *, title: str, unit: str,
                    bins: int = 24, size: tuple[int, int] = (420, 260)) -> np.ndarray:  # fmt: skip
    """Overlaid step histograms (normalised per series) with axis ticks and a legend."""
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    left, right, top, bottom = 44, 10, 26, 34
    finite = [np.asarray(v, float)[np.isfinite(v)] for v in series.values()]
    allv = np.concatenate([f for f in finite if f.size] or [np.zeros(1)])
    lo, hi = float(allv.min()), float(allv.max())
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    edges = np.linspace(lo, hi, bins + 1)
    hists = [np.histogram(f, edges)[0] / max(f.size, 1) for f in finite]
    peak = max((float(hh.max()) for hh in hists), default=1.0) or 1.0
    pw, ph = w - left - right, h - top - bottom
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (90, 90, 90), 1)
    for k, (name, hh) in enumerate(zip(series, hists, strict=True)):
        colour = SERIES_RGB[k % len(SERIES_RGB)]
        pts = []
        for b in range(bins):
            x0 = left + int(round(pw * b / bins))
            x1 = left + int(round(pw * (b + 1) / bins))
            y = top + ph - int(round(ph * hh[b] / peak))
            pts += [(x0, y), (x1, y)]
        cv2.polylines(img, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
        cv2.putText(img, f"{name} (n={finite[k].size})", (left + 6, top + 14 + 14 * k),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, 1, cv2.LINE_AA)  # fmt: skip
    for frac in (0.0, 0.5, 1.0):
        x = left + int(round(pw * frac))
        cv2.putText(img, f"{lo + frac * (hi - lo):.3g}", (max(x - 14, 0), h - 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.38, (220, 220, 220), 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, unit, (left + pw // 2 - 10, h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (220, 220, 220), 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, "fraction", (2, top - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                (220, 220, 220), 1, cv2.LINE_AA)  # fmt: skip
    return titled(img, title)


def scatter_panel(series: dict[str, tuple[np.ndarray, np.ndarray]], *, title: str, xlabel: str,
                  ylim: tuple[float, float] = (0.0, 1.0),
                  size: tuple[int, int] = (420, 260)) -> np.ndarray:  # fmt: skip
    """Scatter of ``(x, y)`` series (colours as :func:`histogram_panel`) with ticks and a legend.

    Non-finite points are left out; ``ylim`` fixes the y range (metrics: 0..1).
    """
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    left, right, top, bottom = 44, 10, 26, 34
    pw, ph = w - left - right, h - top - bottom
    xs = [np.asarray(x, float) for x, _ in series.values()]
    allx = np.concatenate([x[np.isfinite(x)] for x in xs] or [np.zeros(1)])
    lo, hi = (float(allx.min()), float(allx.max())) if allx.size else (0.0, 1.0)
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    y0, y1 = ylim
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (90, 90, 90), 1)
    for frac in (0.25, 0.5, 0.75):
        y = top + int(round(ph * (1 - frac)))
        cv2.line(img, (left, y), (left + pw, y), (45, 45, 45), 1)
    for k, (name, (x, y)) in enumerate(series.items()):
        colour = SERIES_RGB[k % len(SERIES_RGB)]
        x, y = np.asarray(x, float), np.asarray(y, float)
        ok = np.isfinite(x) & np.isfinite(y)
        px = left + np.round(pw * (x[ok] - lo) / (hi - lo)).astype(int)
        py = top + np.round(ph * (1 - np.clip((y[ok] - y0) / (y1 - y0), 0, 1))).astype(int)
        for u, v in zip(px.tolist(), py.tolist(), strict=True):
            cv2.circle(img, (u, v), 2, colour, -1, cv2.LINE_AA)
        cv2.putText(img, f"{name} (n={int(ok.sum())})", (left + 6, top + 14 + 14 * k),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, 1, cv2.LINE_AA)  # fmt: skip
    for frac in (0.0, 0.5, 1.0):
        x = left + int(round(pw * frac))
        cv2.putText(img, f"{lo + frac * (hi - lo):.3g}", (max(x - 14, 0), h - 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.38, (220, 220, 220), 1, cv2.LINE_AA)  # fmt: skip
        y = top + int(round(ph * (1 - frac)))
        cv2.putText(img, f"{y0 + frac * (y1 - y0):.2g}", (4, y + 4), cv2.FONT_HERSHEY_SIMPLEX,
                    0.38, (220, 220, 220), 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, xlabel, (left + pw // 2 - 4 * len(xlabel), h - 4), cv2.FONT_HERSHEY_SIMPLEX,
                0.4, (220, 220, 220), 1, cv2.LINE_AA)  # fmt: skip
    return titled(img, title)

"""Training curves of ``bennu-hd train`` runs as one picture (OpenCV only, no matplotlib).

- :func:`read_log` reads a run's ``log.csv`` into float columns (blanks, ``nan`` and known
  columns the file lacks are NaN, so logs written before a column existed still load).
- :func:`summarize` is the per-run summary ``bennu-hd curves`` prints: epochs, final training
  loss, best validation AUROC and its epoch, final validation accuracy, median images/s.
- :func:`training_curves_png` draws a 2 x 2 figure: (a) training loss (solid) and validation
  loss (dashed), (b) validation AUROC with each run's best epoch as a dot, (c) validation
  accuracy and (d) learning rate, all against epoch (or against training images seen, for
  runs over datasets of different sizes), one colour a run, a legend of run names.

Every panel is linear in y with numeric ticks from the data range; NaN values leave gaps.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FIGURE_SIZE",
    "LOG_COLUMNS",
    "format_summary",
    "read_log",
    "resolve_log",
    "run_names",
    "summarize",
    "training_curves_png",
]

# The columns of log.csv, written by perception.train (defined here: reading logs needs no torch).
LOG_COLUMNS = (
    "epoch",
    "train_loss",
    "val_loss",
    "val_miou",
    "val_precision",
    "val_sensitivity",
    "val_accuracy",
    "val_auroc",
    "lr",
    "seconds",
    "images_per_s",
    "train_depth_loss",
    "train_distill_loss",
    "train_slope_loss",
)

# Figure layout (pixels): a title bar, 2 x 2 panels and a legend column on the right.
_PANEL_W, _PANEL_H, _HEADER, _LEGEND_W = 560, 400, 40, 210
FIGURE_SIZE = (2 * _PANEL_W + _LEGEND_W, _HEADER + 2 * _PANEL_H)  # (width, height)

# RGB, as perception.calibration's plots.
_COLOURS = [(200, 80, 20), (30, 140, 30), (20, 20, 200), (150, 40, 150), (20, 160, 200),
            (90, 90, 90), (200, 160, 0), (120, 60, 20)]  # fmt: skip
_BLACK, _GRID = (0, 0, 0), (225, 225, 225)


def resolve_log(run: str | Path) -> Path:
    """The ``log.csv`` of ``run``: a run directory containing it, or the CSV path itself."""
    p = Path(run)
    return p / "log.csv" if p.is_dir() else p


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of a training ``log.csv`` (or of ``RUN/log.csv``) as float64 arrays.

    Every column of the file is returned; the known :data:`LOG_COLUMNS` the file lacks are
    all-NaN arrays. Blank cells and ``nan`` read as NaN. Raises ``ValueError`` (naming the
    file) when it does not exist, has no ``epoch`` column, or holds a non-numeric value.
    """
    p = resolve_log(path)
    if not p.is_file():
        raise ValueError(
            f"no training log {p} (expected a run directory containing log.csv, or a log.csv)"
        )
    with open(p, newline="") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        rows = [r for r in reader if any(c.strip() for c in r)]
    if "epoch" not in header:
        raise ValueError(f"{p} is not a training log: it has no 'epoch' column")
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        if not name:
            continue
        vals = np.full(len(rows), np.nan)
        for i, row in enumerate(rows):
            cell = row[j].strip() if j < len(row) else ""
            if cell:
                try:
                    vals[i] = float(cell)
                except ValueError:
                    raise ValueError(
                        f"{p}, line {i + 2}: column {name!r} holds {cell!r}, not a number"
                    ) from None
        out[name] = vals
    for name in LOG_COLUMNS:
        out.setdefault(name, np.full(len(rows), np.nan))
    return out


def _last_finite(v: np.ndarray) -> float:
    ok = np.flatnonzero(np.isfinite(v))
    return float(v[ok[-1]]) if ok.size else math.nan


def summarize(log: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Per-run summary of a :func:`read_log` result.

    ``epochs`` is the number of logged epochs; ``final_*`` are the last finite values of their
    column; ``best_val_auroc`` is the largest finite validation AUROC and ``best_epoch`` the
    ``epoch`` of its first occurrence (NaN and ``None`` when there is none);
    ``median_images_per_s`` is the median of the finite throughputs.
    """
    epoch = np.asarray(log["epoch"], float)
    auroc = np.asarray(log.get("val_auroc", np.full(epoch.size, np.nan)), float)
    ips = np.asarray(log.get("images_per_s", np.full(epoch.size, np.nan)), float)
    finite = np.isfinite(auroc)
    if finite.any():
        i = int(np.argmax(np.where(finite, auroc, -np.inf)))
        best, best_epoch = float(auroc[i]), (int(epoch[i]) if np.isfinite(epoch[i]) else None)
    else:
        best, best_epoch = math.nan, None
    ips = ips[np.isfinite(ips)]
    return {
        "epochs": int(epoch.size),
        "final_train_loss": _last_finite(np.asarray(log.get("train_loss", epoch * np.nan))),
        "best_val_auroc": best,
        "best_epoch": best_epoch,
        "final_val_accuracy": _last_finite(np.asarray(log.get("val_accuracy", epoch * np.nan))),
        "median_images_per_s": float(np.median(ips)) if ips.size else math.nan,
    }


def format_summary(name: str, s: Mapping[str, Any]) -> str:
    """One line of :func:`summarize` for ``bennu-hd curves``."""
    epoch = "-" if s["best_epoch"] is None else str(s["best_epoch"])
    return (f"{name}: {s['epochs']} epochs, final train loss {s['final_train_loss']:.4f}, "
            f"best val AUROC {s['best_val_auroc']:.4f} (epoch {epoch}), final val accuracy "
            f"{s['final_val_accuracy']:.4f}, median {s['median_images_per_s']:.1f} "
            "images/s")  # fmt: skip


def run_names(runs: Sequence[str | Path]) -> list[str]:
    """Default legend names: each run directory's name (a log.csv's parent's), made unique.

    Runs sharing a directory name are called ``parent/name``; a run given twice gets ``#k``.
    """
    dirs = [Path(r) if Path(r).is_dir() or Path(r).suffix.lower() != ".csv" else Path(r).parent
            for r in runs]  # fmt: skip
    names = [d.name or str(d) for d in dirs]
    names = [f"{d.parent.name}/{d.name}" if names.count(n) > 1 else n
             for d, n in zip(dirs, names, strict=True)]  # fmt: skip
    return [f"{n} #{names[:i].count(n) + 1}" if names.count(n) > 1 else n
            for i, n in enumerate(names)]  # fmt: skip


# --- drawing ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Series:
    x: np.ndarray
    y: np.ndarray
    colour: tuple[int, int, int]
    dashed: bool = False
    dot: int | None = None  # index of a point to mark with a large dot


def _ticks(lo: float, hi: float, *, integer: bool = False) -> tuple[float, float, np.ndarray]:
    """A "nice" axis range covering [lo, hi] and its ticks (4 to about 8 of them)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        lo, hi = 0.0, 1.0
    if hi - lo <= 1e-12 * max(abs(lo), abs(hi), 1e-300):
        pad = 0.5 if integer or lo == 0 else 0.05 * abs(lo)
        lo, hi = lo - pad, hi + pad
    raw = (hi - lo) / 4
    mag = 10.0 ** math.floor(math.log10(raw))
    steps = (1, 2, 5, 10) if integer else (1, 2, 2.5, 5, 10)
    step = next(m * mag for m in steps if m * mag >= raw * (1 - 1e-9))
    if integer:
        step = max(1.0, float(round(step)))
    a = math.floor(lo / step + 1e-9) * step
    b = math.ceil(hi / step - 1e-9) * step
    n = round((b - a) / step)
    return a, b, a + step * np.arange(n + 1)


def _tick_label(t: float, step: float) -> str:
    if abs(t) < 1e-12 * max(step, 1e-300):
        return "0"
    d = max(0, math.ceil(-math.log10(step) - 1e-9))
    if abs(step / 10.0 ** math.floor(math.log10(step)) - 2.5) < 1e-6:
        d += 1
    return f"{t:.3g}" if d > 4 else f"{t + 0.0:.{d}f}"


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.42,
          colour: tuple[int, int, int] = _BLACK) -> None:  # fmt: skip
    import cv2

    cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _text_width(s: str, scale: float = 0.42) -> int:
    import cv2

    return cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]


def _vertical_text(img: np.ndarray, s: str, x: int, y_centre: int, scale: float = 0.45) -> None:
    """``s`` written bottom-to-top with its baseline at column ``x``, centred on ``y_centre``."""
    import cv2

    (tw, th), base = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    strip = np.full((th + base + 2, tw + 2, 3), 255, np.uint8)
    _text(strip, s, (1, th + 1), scale)
    strip = np.rot90(strip)  # counter-clockwise: reads upwards
    h, w = strip.shape[:2]
    top = max(0, y_centre - h // 2)
    left = max(0, x - w)
    region = img[top : top + h, left : left + w]
    np.minimum(region, strip[: region.shape[0], : region.shape[1]], out=region)


def _dashed(img: np.ndarray, pts: list[tuple[int, int]], colour: tuple[int, int, int],
            thickness: int, on: float = 9.0, off: float = 6.0) -> None:  # fmt: skip
    """A dashed polyline; the dash pattern runs on across the vertices."""
    import cv2

    phase = 0.0  # distance into the current on+off period
    for (x0, y0), (x1, y1) in zip(pts, pts[1:], strict=False):
        seg = math.hypot(x1 - x0, y1 - y0)
        s = 0.0
        while s < seg:
            if phase < on:
                e = min(seg, s + on - phase)
                p0 = (round(x0 + (x1 - x0) * s / seg), round(y0 + (y1 - y0) * s / seg))
                p1 = (round(x0 + (x1 - x0) * e / seg), round(y0 + (y1 - y0) * e / seg))
                cv2.line(img, p0, p1, colour, thickness, cv2.LINE_AA)
            else:
                e = min(seg, s + on + off - phase)
            phase = (phase + e - s) % (on + off)
            s = e


def _line_panel(img: np.ndarray, box: tuple[int, int, int, int], series: Sequence[_Series], *,
                title: str, xlabel: str, ylabel: str,
                xlim: tuple[float, float] | None = None
                ) -> Callable[[float, float], tuple[int, int]]:  # fmt: skip
    """Draw an axis-scaled line plot of ``series`` into ``img`` within ``box`` (x, y, w, h).

    The y range (and the x range unless ``xlim`` is given) come from the finite data; NaN
    values break a line. Dashed series are drawn dashed; a series' ``dot`` gets a large dot.
    Returns the mapping of data (x, y) to pixel (column, row) in ``img``.
    """
    import cv2

    bx, by, bw, bh = box
    left, right, top, bottom = 78, 18, 34, 46
    px0, py0, pw, ph = bx + left, by + top, bw - left - right, bh - top - bottom

    def finite_range(vals: list[np.ndarray]) -> tuple[float, float]:
        v = np.concatenate([np.asarray(a, float).ravel() for a in vals] or [np.zeros(0)])
        v = v[np.isfinite(v)]
        return (float(v.min()), float(v.max())) if v.size else (math.nan, math.nan)

    xlo, xhi = xlim if xlim is not None else finite_range([s.x for s in series])
    xa, xb, xt = _ticks(xlo, xhi, integer=True)
    ya, yb, yt = _ticks(*finite_range([s.y for s in series]))

    def xy(x: float, y: float) -> tuple[int, int]:
        return (
            round(px0 + (x - xa) / (xb - xa) * pw),
            round(py0 + (1 - (y - ya) / (yb - ya)) * ph),
        )

    _text(img, title, (bx + left, by + 22), 0.5)
    ystep = float(yt[1] - yt[0]) if yt.size > 1 else 1.0
    for t in yt:
        _, ty = xy(xa, t)
        cv2.line(img, (px0, ty), (px0 + pw, ty), _GRID, 1)
        cv2.line(img, (px0 - 4, ty), (px0, ty), _BLACK, 1)
        lab = _tick_label(float(t), ystep)
        _text(img, lab, (px0 - 7 - _text_width(lab, 0.4), ty + 4), 0.4)
    for t in xt:
        tx, _ = xy(t, ya)
        cv2.line(img, (tx, py0 + ph), (tx, py0 + ph + 4), _BLACK, 1)
        lab = f"{t:.0f}"
        _text(img, lab, (tx - _text_width(lab, 0.4) // 2, py0 + ph + 18), 0.4)
    cv2.rectangle(img, (px0, py0), (px0 + pw, py0 + ph), _BLACK, 1)
    _text(img, xlabel, (px0 + pw // 2 - _text_width(xlabel, 0.45) // 2, by + bh - 8), 0.45)
    _vertical_text(img, ylabel, bx + 18, py0 + ph // 2)

    has_data = False
    for s in series:
        x, y = np.asarray(s.x, float), np.asarray(s.y, float)
        ok = np.isfinite(x) & np.isfinite(y)
        has_data |= bool(ok.any())
        pts = [xy(float(a), float(b)) if k else None for a, b, k in zip(x, y, ok, strict=True)]
        runs: list[list[tuple[int, int]]] = [[]]
        for p in pts:  # split the polyline at NaNs
            if p is None:
                runs.append([])
            else:
                runs[-1].append(p)
        for r in runs:
            if len(r) == 1 or (len(r) > 1 and len(pts) <= 40):
                for p in r:  # markers: isolated points, and every point of short logs
                    cv2.circle(img, p, 2, s.colour, -1, cv2.LINE_AA)
            if len(r) > 1:
                if s.dashed:
                    _dashed(img, r, s.colour, 2)
                else:
                    cv2.polylines(img, [np.array(r, np.int32)], False, s.colour, 2, cv2.LINE_AA)
        if s.dot is not None and ok[s.dot]:
            p = pts[s.dot]
            assert p is not None
            cv2.circle(img, p, 7, _BLACK, -1, cv2.LINE_AA)
            cv2.circle(img, p, 5, s.colour, -1, cv2.LINE_AA)
    if not has_data:
        msg = "no data"
        _text(img, msg, (px0 + pw // 2 - _text_width(msg, 0.6) // 2, py0 + ph // 2), 0.6,
              (150, 150, 150))  # fmt: skip
    return xy


def _encode(img_rgb: np.ndarray, path: Path) -> bytes:
    import cv2

    suffix = path.suffix.lower()
    if suffix == ".png":
        ok, buf = cv2.imencode(".png", img_rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    elif suffix in (".jpg", ".jpeg"):
        ok, buf = cv2.imencode(".jpg", img_rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    else:
        raise ValueError(f"{path}: the figure is written as .png or .jpg, not {suffix!r}")
    if not ok:
        raise ValueError(f"could not encode {path}")
    return buf.tobytes()


def training_curves_png(runs: Mapping[str, str | Path], path: str | Path, *,
                        title: str = "BICNet training curves",
                        epoch_images: Mapping[str, int] | None = None) -> Path:  # fmt: skip
    """Draw the training curves of ``runs`` (legend name -> run directory or log.csv).

    A :data:`FIGURE_SIZE` figure of 2 x 2 panels against epoch: (a) training loss (solid) and
    validation loss (dashed), (b) validation AUROC, each run's best epoch marked by a dot,
    (c) validation accuracy, (d) learning rate. One colour a run. With ``epoch_images`` (run
    name -> training images per epoch, one for every run) the x axis is the number of training
    images seen instead, so that runs over datasets of different sizes compare at equal cost.
    ``path`` ends in .png or .jpg (JPEG quality 90); written atomically, and returned.
    """
    from hd_gym.files import write_atomic

    path = Path(path)
    if not runs:
        raise ValueError("no runs to draw")
    logs = {name: read_log(run) for name, run in runs.items()}
    xlabel = "epoch"
    if epoch_images is not None:
        if set(epoch_images) != set(logs):
            raise ValueError(f"epoch_images needs one count for each run {sorted(logs)}, got "
                             f"{sorted(epoch_images)}")  # fmt: skip
        bad = {n: v for n, v in epoch_images.items() if isinstance(v, bool) or not
               isinstance(v, (int, np.integer)) or v < 1}  # fmt: skip
        if bad:
            raise ValueError(f"images per epoch must be positive integers, got {bad}")
        logs = {n: {**lg, "epoch": lg["epoch"] * int(epoch_images[n])} for n, lg in logs.items()}
        xlabel = "training images seen"
    _encode(np.zeros((1, 1, 3), np.uint8), path)  # refuse a bad suffix before drawing

    w, h = FIGURE_SIZE
    img = np.full((h, w, 3), 255, np.uint8)
    _text(img, title, (12, 27), 0.7)
    colours = {name: _COLOURS[i % len(_COLOURS)] for i, name in enumerate(logs)}
    epochs = np.concatenate([lg["epoch"] for lg in logs.values()])
    epochs = epochs[np.isfinite(epochs)]
    xlim = (float(epochs.min()), float(epochs.max())) if epochs.size else None

    def series(col: str, **kw: Any) -> list[_Series]:
        return [_Series(lg["epoch"], lg[col], colours[n], **kw) for n, lg in logs.items()]

    best = {n: summarize(lg) for n, lg in logs.items()}
    auroc = []
    for n, lg in logs.items():
        dot = None
        if best[n]["best_epoch"] is not None:
            a = np.where(np.isfinite(lg["val_auroc"]), lg["val_auroc"], -np.inf)
            dot = int(np.argmax(a))
        auroc.append(_Series(lg["epoch"], lg["val_auroc"], colours[n], dot=dot))
    panels = [
        (series("train_loss") + series("val_loss", dashed=True),
         "(a) loss: training (solid), validation (dashed)", "loss"),
        (auroc, "(b) validation AUROC (dot: best epoch)", "AUROC"),
        (series("val_accuracy"), "(c) validation accuracy", "accuracy"),
        (series("lr"), "(d) learning rate", "learning rate"),
    ]  # fmt: skip
    for k, (ser, ptitle, ylabel) in enumerate(panels):
        box = ((k % 2) * _PANEL_W, _HEADER + (k // 2) * _PANEL_H, _PANEL_W, _PANEL_H)
        _line_panel(img, box, ser, title=ptitle, xlabel=xlabel, ylabel=ylabel, xlim=xlim)

    import cv2

    lx, ly = 2 * _PANEL_W + 8, _HEADER + 40
    _text(img, "runs", (lx, ly - 14), 0.5)
    for i, name in enumerate(logs):
        y = ly + 10 + 22 * i
        cv2.line(img, (lx, y - 4), (lx + 26, y - 4), colours[name], 2, cv2.LINE_AA)
        _text(img, name[:24], (lx + 32, y), 0.42)
    y = ly + 10 + 22 * len(logs) + 24
    cv2.line(img, (lx, y - 4), (lx + 26, y - 4), (90, 90, 90), 2, cv2.LINE_AA)
    _text(img, "training", (lx + 32, y), 0.42)
    _dashed(img, [(lx, y + 18), (lx + 26, y + 18)], (90, 90, 90), 2, on=7, off=4)
    _text(img, "validation", (lx + 32, y + 22), 0.42)
    cv2.circle(img, (lx + 13, y + 40), 7, _BLACK, -1, cv2.LINE_AA)
    cv2.circle(img, (lx + 13, y + 40), 5, (90, 90, 90), -1, cv2.LINE_AA)
    _text(img, "best val AUROC", (lx + 32, y + 44), 0.42)
    return write_atomic(path, _encode(img, path))

"""The paper's evaluation of a BICNet checkpoint on a labelled dataset.

:func:`evaluate` runs MC dropout over every frame of a dataset and scores the predictions with
the paper's metrics (Section "Metric Definitions"), each in four variants:

* ``without``: predicted safe where the MC mean P(safe) > 0.5;
* ``with``: the same, with pixels whose predictive entropy exceeds the checkpoint's threshold
  screened (predicted unsafe, left out of accuracy and mIoU);
* ``without_noshadow`` / ``with_noshadow``: the same with shadowed pixels ignored (the values
  in parentheses in the paper's tables).

Beyond the paper it reports expected calibration error, the AUROC of entropy as a detector of
errors and PAvPU, and per-image metrics with each frame's GSD, viewing angle and visibility
ratio; and segmentation skill: the AUROC of P(safe) for the safe label, the area under its
precision-coverage curve, the same for the grid ceilings (:func:`perception.metrics.grid_ceiling`:
the best a map with BICNet's 1/8 and 1/4 output grids can do on the labels) and all of it in
bins of GSD. :func:`write_report` writes JSON, Markdown, per-image plots, precision-coverage
plots and qualitative panels (image, without uncertainty, with uncertainty, entropy) in the
paper's colours.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from hd_gym import viz
from hd_gym.dataset import MODES, Dataset
from hd_gym.files import write_atomic
from perception.bicnet import BICNet
from perception.calibration import PrecisionCoverage, precision_coverage, precision_coverage_png
from perception.condition import model_input
from perception.mc import LN2, mc_predict, screen
from perception.metrics import (
    CAUSES,
    IGNORE_LABEL,
    SAFE,
    SafetyCounts,
    auroc,
    error_detection_auroc,
    expected_calibration_error,
    grid_ceiling,
    label_causes,
    pavpu,
)

__all__ = [
    "PAPER",
    "VARIANTS",
    "Evaluation",
    "evaluate",
    "markdown_table",
    "skill_markdown",
    "write_report",
]

VARIANTS = ("without", "with", "without_noshadow", "with_noshadow")
METRICS = ("precision", "sensitivity", "accuracy", "miou")
# BICNet's output grids: its classifier runs at 1/8 and the logits are upsampled via 1/4
CEILINGS = (("1/8", 8), ("1/4", 4))
PER_IMAGE_AXES = (
    ("gsd_m", "GSD (m/px)"),
    ("viewing_angle_deg", "viewing angle (deg)"),
    ("visibility_ratio", "visibility ratio"),
)

# The paper's tables (percent): (without, with) uncertainty, shadowed pixels kept.
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "sandpiper/slope_roughness": {
        "without": {"precision": 60.66, "sensitivity": 67.21, "accuracy": 69.53, "miou": 52.05},
        "with": {"precision": 76.98, "sensitivity": 20.09, "accuracy": 82.29, "miou": 65.76},
        "without_noshadow": {
            "precision": 62.91, "sensitivity": 70.05, "accuracy": 69.41, "miou": 52.27
        },
        "with_noshadow": {
            "precision": 77.67, "sensitivity": 21.86, "accuracy": 82.01, "miou": 65.93
        },
    },
    "sandpiper/roughness_only": {
        "without": {"precision": 77.24, "sensitivity": 61.61, "accuracy": 63.53, "miou": 44.87},
        "with": {"precision": 85.71, "sensitivity": 28.78, "accuracy": 73.77, "miou": 55.11},
        "without_noshadow": {
            "precision": 78.92, "sensitivity": 63.66, "accuracy": 64.41, "miou": 45.31
        },
        "with_noshadow": {
            "precision": 86.32, "sensitivity": 31.63, "accuracy": 73.93, "miou": 54.98
        },
    },
    "tag/nko": {
        "without": {"precision": 49.02, "sensitivity": 61.16, "accuracy": 67.44, "miou": 48.65},
        "with": {"precision": 61.38, "sensitivity": 26.60, "accuracy": 78.62, "miou": 60.04},
        "without_noshadow": {
            "precision": 50.21, "sensitivity": 66.53, "accuracy": 67.09, "miou": 48.66
        },
        "with_noshadow": {
            "precision": 61.66, "sensitivity": 30.80, "accuracy": 77.09, "miou": 59.23
        },
    },
    "tag/kos": {
        "without": {"precision": 50.08, "sensitivity": 42.18, "accuracy": 67.24, "miou": 45.48},
        "with": {"precision": 65.05, "sensitivity": 2.87, "accuracy": 83.11, "miou": 52.58},
        "without_noshadow": {
            "precision": 50.42, "sensitivity": 50.37, "accuracy": 65.32, "miou": 45.11
        },
        "with_noshadow": {
            "precision": 64.89, "sensitivity": 4.05, "accuracy": 82.65, "miou": 55.87
        },
    },
}  # fmt: skip


@dataclass
class Evaluation:
    """Everything :func:`evaluate` measured on one dataset.

    ``pooled[variant]`` holds the paper's metrics over all pixels of all frames (fractions);
    ``per_image`` one row per frame (metadata, ``<variant>/<metric>`` and ``auroc``); ``extra``
    the beyond-the-paper scores (see :func:`evaluate`); ``by_gsd`` the segmentation-skill
    scores in bins of GSD; ``examples`` the maps of a few frames for qualitative panels;
    ``curves`` the precision-coverage curves of P(safe) and the ceilings (for plots).
    """

    dataset: str
    mode: str
    samples: int
    threshold: float
    pooled: dict[str, dict[str, float]]
    per_image: list[dict[str, Any]]
    extra: dict[str, Any]
    examples: list[dict[str, Any]] = field(default_factory=list, repr=False)
    by_gsd: list[dict[str, Any]] = field(default_factory=list)
    curves: dict[str, PrecisionCoverage] = field(default_factory=dict, repr=False)
    views: int = 1  # the inference the passes used (perception.mc.mc_predict)
    shifts: int = 1

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (without the example maps and the curves)."""
        return {
            "dataset": self.dataset,
            "mode": self.mode,
            "samples": self.samples,
            "views": self.views,
            "shifts": self.shifts,
            "entropy_threshold": self.threshold,
            "frames": len(self.per_image),
            "pooled": self.pooled,
            "extra": self.extra,
            "by_gsd": self.by_gsd,
            "per_image": self.per_image,
        }


def _open(dataset: str | os.PathLike[str], mode: str | None) -> tuple[Dataset, str]:
    path = Path(dataset)
    if not path.is_dir():
        raise ValueError(f"dataset directory {path} does not exist")
    ds = Dataset(path)
    if len(ds) == 0:
        raise ValueError(f"dataset {path} has no frames")
    mode = ds.mode if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"unknown hazard mode {mode!r}; choose one of {', '.join(MODES)}")
    name = "_label.png" if mode == ds.mode else f"_label_{mode}.png"
    missing = ds.path(0, name)
    if not missing.is_file():
        raise ValueError(
            f"dataset {path} has no labels of mode {mode!r} ({missing} is missing): evaluation "
            "needs a labelled dataset made by bennu-hd generate"
        )
    return ds, mode


def _row_metrics(counts: dict[str, SafetyCounts]) -> dict[str, float]:
    row: dict[str, float] = {}
    for v, c in counts.items():
        m = c.metrics()
        for k in (*METRICS, "screening_rate"):
            row[f"{v}/{k}"] = float(m[k])
    return row


def _fraction(mask: np.ndarray) -> float:
    return float(np.mean(mask)) if mask.size else math.nan


def _gsd_bins(gsd: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Bin edges (frame GSDs at the quantiles) and each frame's bin (-1 where GSD is NaN).

    Edges are the ``inverted_cdf`` quantiles ``0, 1/bins, ..., 1`` of the finite GSDs, repeated
    ones merged, so they are frames' own GSDs and no bin is empty; bin ``b`` is
    ``[edges[b], edges[b + 1])``, the last one closed.
    """
    idx = np.full(gsd.shape, -1, np.int64)
    finite = np.isfinite(gsd)
    if not finite.any():
        return np.zeros(0), idx
    q = np.linspace(0.0, 1.0, bins + 1)
    edges = np.unique(np.quantile(gsd[finite], q, method="inverted_cdf"))
    if edges.size == 1:
        edges = np.repeat(edges, 2)
    idx[finite] = np.searchsorted(edges[1:-1], gsd[finite], side="right")
    return edges, idx


def _by_gsd(
    gsd: np.ndarray,
    bins: int,
    frame: np.ndarray,
    p: np.ndarray,
    lab: np.ndarray,
    ceil: dict[str, np.ndarray],
) -> list[dict[str, Any]]:
    """Per-GSD-bin scores on the sampled pixels (``frame``: each pixel's frame index)."""
    edges, idx = _gsd_bins(gsd, bins)
    rows: list[dict[str, Any]] = []
    for b in range(edges.size - 1):
        members = np.flatnonzero(idx == b)
        sel = np.isin(frame, members)
        y, pb = lab[sel], p[sel]
        safe = y == 1
        row: dict[str, Any] = {
            "gsd_lo": float(edges[b]),
            "gsd_hi": float(edges[b + 1]),
            "frames": int(members.size),
            "pixels": int(sel.sum()),
            "safe_prior": _fraction(safe),
            "accuracy": _fraction((pb > 0.5) == safe),
            "auroc": auroc(pb, y),
        }
        for key, f in CEILINGS:
            c = ceil[key][sel]
            row[f"ceiling_1_{f}_auroc"] = auroc(c, y)
            row[f"ceiling_1_{f}_accuracy"] = _fraction((c > 0.5) == safe)
        rows.append(row)
    return rows


def _by_cause(
    p: np.ndarray, cause: np.ndarray, ceilings: dict[str, np.ndarray] | None = None
) -> dict[str, dict[str, float]]:
    """Per cause of the label, on the sampled pixels: its ``share`` of the pixels, ``mean_p``
    (mean P(safe)) and, for the two unsafe causes, ``auroc`` of P against the safe pixels and
    the same for each grid ceiling's score in ``ceilings`` (``{"1/8": ..., "1/4": ...}``, the
    sampled pixels' :func:`perception.metrics.grid_ceiling`) as ``ceiling_1_8_auroc`` etc."""
    n = max(int(cause.size), 1)
    safe = cause == SAFE
    out = {"safe": {"share": float(safe.sum() / n), "mean_p": _mean(p[safe])}}
    for name, code in CAUSES:
        m = cause == code
        sel = safe | m
        y = safe[sel].astype(np.uint8)
        out[name] = {
            "share": float(m.sum() / n),
            "mean_p": _mean(p[m]),
            "auroc": auroc(p[sel], y),
        }
        for key, c in (ceilings or {}).items():
            out[name][f"ceiling_{key.replace('/', '_')}_auroc"] = auroc(c[sel], y)
    return out


def _mean(x: np.ndarray) -> float:
    return float(x.mean(dtype=np.float64)) if x.size else math.nan


def evaluate(
    model: BICNet,
    dataset: str | os.PathLike[str],
    *,
    threshold: float,
    mode: str | None = None,
    samples: int = 8,
    seed: int = 0,
    examples: int = 4,
    progress: bool = True,
    max_pixels_extra: int = 4_000_000,
    gsd_bins: int = 4,
) -> Evaluation:
    """Score ``model`` (MC dropout, ``samples`` passes) on every frame of ``dataset``.

    ``threshold`` is the entropy threshold (nats) for screening, normally the checkpoint's
    ``entropy_threshold``; ``mode`` the hazard mode of the labels (default the dataset's). The
    MC masks of frame ``k`` are seeded with ``seed + k``, so results are reproducible.
    ``examples`` frames, evenly spaced, keep their maps for qualitative panels.

    ``extra`` holds scores on a seeded subsample of at most ``max_pixels_extra`` labelled
    pixels (the same number from each frame, as far as it has them): ``ece``,
    ``auroc_entropy_error``, ``pavpu``; ``auroc`` (of the MC-mean P(safe) for the safe label)
    and ``precision_coverage_area`` (the area under the precision-coverage curve of P with
    every pixel called in decreasing P, :func:`perception.calibration.precision_coverage`; a
    constant score gets the safe prior); ``safe_prior`` (safe fraction of the sampled
    pixels); ``pixels`` (the sample size); and ``ceiling`` = ``{"1/8": ..., "1/4": ...}``, the
    :func:`perception.metrics.grid_ceiling` of each frame's labels on BICNet's two output
    grids, each with ``auroc`` and ``precision_coverage_area`` on the sampled pixels and
    ``accuracy`` (ceiling > 0.5 against the label) over all labelled pixels. The accuracy of
    P > 0.5 itself is ``pooled["without"]["accuracy"]``.

    ``by_gsd`` splits the sampled pixels by their frame's GSD into at most ``gsd_bins``
    quantile bins of frames (see :func:`_gsd_bins`; frames without a GSD are left out): per
    bin ``gsd_lo``, ``gsd_hi``, ``frames``, ``pixels``, ``safe_prior``, ``accuracy`` (P > 0.5),
    ``auroc`` and ``ceiling_1_8_auroc``, ``ceiling_1_8_accuracy``, ``ceiling_1_4_auroc``,
    ``ceiling_1_4_accuracy``, all on the sampled pixels. Each per-image row has ``auroc``
    over all its labelled pixels (NaN unless it has both classes).

    Where the slope & roughness labels are scored and every frame holds its roughness-only
    labels too, ``extra["by_cause"]`` splits the sampled pixels by what made them unsafe
    (:func:`perception.metrics.label_causes`, :func:`_by_cause`): ``safe``, ``roughness`` and
    ``slope_only``.
    """
    if not math.isfinite(threshold) or not 0.0 <= threshold <= LN2 + 1e-6:
        raise ValueError(f"threshold must be an entropy in [0, ln 2] nats, got {threshold}")
    if isinstance(gsd_bins, bool) or not isinstance(gsd_bins, (int, np.integer)) or gsd_bins < 1:
        raise ValueError(f"gsd_bins must be a positive integer, got {gsd_bins!r}")
    ds, mode = _open(dataset, mode)
    n = len(ds)
    keep = set(np.linspace(0, n - 1, examples).round().astype(int).tolist()) if examples else set()
    totals = {v: SafetyCounts() for v in VARIANTS}
    rows: list[dict[str, Any]] = []
    picks: list[dict[str, Any]] = []
    rng = np.random.default_rng(seed)
    per_frame_budget = max(1, max_pixels_extra // n)
    samp_p, samp_e, samp_l, samp_k = [], [], [], []
    samp_cause: list[np.ndarray] | None = [] if mode == "slope_roughness" else None
    samp_c: dict[str, list[np.ndarray]] = {key: [] for key, _ in CEILINGS}
    ceil_totals = {key: SafetyCounts() for key, _ in CEILINGS}
    for k in tqdm(range(n), desc=f"evaluate {ds.root.name}", unit="frame", disable=not progress):
        f = ds[k]
        label = f.labels[mode]
        res = mc_predict(model, model_input(model, f.image, f.metadata), samples=samples,
                         seed=seed + k)  # fmt: skip
        pred, screened = screen(res.prob_safe, res.entropy, threshold)
        plain = res.prob_safe > 0.5
        no_shadow = np.where(f.shadow, np.uint8(IGNORE_LABEL), label)
        counts = {
            "without": SafetyCounts.from_arrays(plain, label),
            "with": SafetyCounts.from_arrays(pred, label, screened),
            "without_noshadow": SafetyCounts.from_arrays(plain, no_shadow),
            "with_noshadow": SafetyCounts.from_arrays(pred, no_shadow, screened),
        }
        for v in VARIANTS:
            totals[v] = totals[v] + counts[v]
        ceil = {key: grid_ceiling(label, f) for key, f in CEILINGS}
        for key, c in ceil.items():
            ceil_totals[key] = ceil_totals[key] + SafetyCounts.from_arrays(c > 0.5, label)
        meta = f.metadata
        row: dict[str, Any] = {
            "index": k,
            "gsd_m": float(meta.get("gsd_m", math.nan)),
            "viewing_angle_deg": float(meta.get("viewing_angle_deg", math.nan)),
            "visibility_ratio": float(meta.get("visibility_ratio", math.nan)),
            "sun_incidence_deg": float(meta.get("sun", {}).get("incidence_deg", math.nan))
            if isinstance(meta.get("sun"), dict)
            else math.nan,
        }
        row.update(_row_metrics(counts))
        row["auroc"] = auroc(res.prob_safe, label)
        rows.append(row)
        lab_idx = np.flatnonzero(label.ravel() != IGNORE_LABEL)
        if lab_idx.size:
            take = rng.choice(lab_idx, size=min(per_frame_budget, lab_idx.size), replace=False)
            samp_p.append(res.prob_safe.ravel()[take])
            samp_e.append(res.entropy.ravel()[take])
            samp_l.append(label.ravel()[take])
            samp_k.append(np.full(take.size, k, np.int64))
            if samp_cause is not None:
                rough = f.labels.get("roughness_only")
                if rough is None:  # a frame without them: no split for this dataset
                    samp_cause = None
                else:
                    samp_cause.append(label_causes(label, rough).ravel()[take])
            for key, c in ceil.items():
                samp_c[key].append(c.ravel()[take])
        if k in keep:
            picks.append(
                {
                    "index": k,
                    "image": f.image,
                    "label": label,
                    "prob_safe": res.prob_safe,
                    "entropy": res.entropy,
                    "pred_without": plain,
                    "pred_with": pred,
                    "screened": screened,
                    "gsd_m": row["gsd_m"],
                }
            )
    pooled = {v: {k: float(x) for k, x in totals[v].metrics().items()} for v in VARIANTS}
    extra: dict[str, Any] = {}
    by_gsd: list[dict[str, Any]] = []
    curves: dict[str, PrecisionCoverage] = {}
    if samp_p:
        p, e, lab, frame = (np.concatenate(a) for a in (samp_p, samp_e, samp_l, samp_k))
        ceil_s = {key: np.concatenate(samp_c[key]) for key, _ in CEILINGS}
        called_safe = p > 0.5
        curves["MC-mean P(safe)"] = precision_coverage(p, lab)
        ceiling: dict[str, dict[str, float]] = {}
        for key, c in ceil_s.items():
            curves[f"ceiling {key}"] = precision_coverage(c, lab)
            ceiling[key] = {
                "auroc": auroc(c, lab),
                "accuracy": float(ceil_totals[key].metrics()["accuracy"]),
                "precision_coverage_area": curves[f"ceiling {key}"].area,
            }
        prior = _fraction(lab == 1)
        curves["constant (safe prior)"] = PrecisionCoverage(
            np.array([0.0, 1.0]), np.array([prior, prior]), prior, 1.0
        )
        extra = {
            "ece": expected_calibration_error(p, lab),
            "auroc_entropy_error": error_detection_auroc(e, called_safe, lab),
            "pavpu": pavpu(called_safe, e, lab, threshold),
            "auroc": auroc(p, lab),
            "precision_coverage_area": curves["MC-mean P(safe)"].area,
            "safe_prior": prior,
            "pixels": int(p.size),
            "ceiling": ceiling,
        }
        if samp_cause:
            extra["by_cause"] = _by_cause(p, np.concatenate(samp_cause), ceil_s)
        gsd = np.array([r["gsd_m"] for r in rows], float)
        by_gsd = _by_gsd(gsd, int(gsd_bins), frame, p, lab, ceil_s)
    return Evaluation(
        dataset=str(ds.root),
        mode=mode,
        samples=samples,
        threshold=float(threshold),
        pooled=pooled,
        per_image=rows,
        extra=extra,
        examples=picks,
        by_gsd=by_gsd,
        curves=curves,
        views=int(model.views),
        shifts=int(model.shifts),
    )


# --------------------------------------------------------------------------- reports


def _inference(ev: Evaluation) -> str:
    """`` over V views x P grid phases`` where the passes used more than the paper's one."""
    if (ev.views, ev.shifts) == (1, 1):
        return ""
    phases = f" x {ev.shifts} grid phases" if ev.shifts != 1 else ""
    return f" over {ev.views} view{'s' if ev.views != 1 else ''}{phases}"


def _pct(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{100 * x:.2f}"


def _div0(a: float, b: float) -> float:
    return a / b if b else math.nan


def _num(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.3f}"


def markdown_table(
    results: dict[str, Evaluation], paper: dict[str, dict[str, dict[str, float]]] | None = None
) -> str:
    """A Markdown table like the paper's: without / with uncertainty, (shadows ignored).

    ``results`` maps a row-group name (e.g. ``"sandpiper/slope_roughness"``) to its evaluation;
    where ``paper`` has the same key, the paper's figures are listed beside ours.
    """
    paper = PAPER if paper is None else paper
    lines = [
        "| experiment | method | source | precision | sensitivity | accuracy | mIoU | screened |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, ev in results.items():
        for unc in ("without", "with"):
            ours = ev.pooled[unc]
            ns = ev.pooled[f"{unc}_noshadow"]
            cells = [f"{_pct(ours[m])} ({_pct(ns[m])})" for m in METRICS]
            scr = _pct(ours["screening_rate"])
            lines.append(
                f"| {name} | {unc} uncertainty | bennu-hd | " + " | ".join(cells) + f" | {scr} |"
            )
            ref = paper.get(name)
            if ref:
                pc = [f"{ref[unc][m]:.2f} ({ref[unc + '_noshadow'][m]:.2f})" for m in METRICS]
                lines.append(f"| {name} | {unc} uncertainty | paper | " + " | ".join(pc) + " | |")
    return "\n".join(lines) + "\n"


def skill_markdown(results: dict[str, Evaluation]) -> str:
    """Markdown of the segmentation skill: AUROC of P(safe), accuracy, area under the
    precision-coverage curve beside the grid ceilings and a constant score, then per GSD bin.

    Results without sampled pixels (``extra`` empty) are left out.
    """
    done = {k: ev for k, ev in results.items() if ev.extra}
    if not done:
        return ""
    lines = [
        "## Segmentation skill",
        "",
        "AUROC of the score for the safe label (ties count 1/2) and the area under its "
        "precision-coverage curve (every pixel called safe in decreasing score) on the sampled "
        "pixels; accuracy (score > 0.5) over all labelled pixels. The ceilings are the labels' "
        "block means on BICNet's 1/8 and 1/4 output grids, upsampled as BICNet upsamples its "
        "logits.",
        "",
        "| experiment | score | AUROC | accuracy % | area under precision-coverage |",
        "|---|---|---|---|---|",
    ]
    for name, ev in done.items():
        x = ev.extra
        prior = x["safe_prior"]
        scores = [("MC-mean P(safe)", x["auroc"], ev.pooled["without"]["accuracy"],
                   x["precision_coverage_area"])]  # fmt: skip
        for key, _ in CEILINGS:
            c = x["ceiling"][key]
            scores.append(
                (f"ceiling, {key} grid", c["auroc"], c["accuracy"], c["precision_coverage_area"])
            )
        w = ev.pooled["without"]  # the constant's accuracy over all labelled pixels, like P's
        safe_all = _div0(w["true_safe"] + w["false_unsafe"], w["labelled"])
        const_acc = max(safe_all, 1.0 - safe_all) if math.isfinite(safe_all) else math.nan
        scores.append((f"constant (safe prior {_num(prior)})", 0.5, const_acc, prior))
        for label, a, acc, area in scores:
            lines.append(f"| {name} | {label} | {_num(a)} | {_pct(acc)} | {_num(area)} |")
    caused = {k: ev.extra["by_cause"] for k, ev in done.items() if "by_cause" in ev.extra}
    if caused:
        lines += [
            "",
            "By what made a pixel unsafe (sampled pixels; roughness: the roughness-only label is "
            "unsafe too; slope alone: only the slope & roughness label is), with the AUROC of "
            "P(safe) between those pixels and the safe ones, and that of the grid ceilings "
            "(the labels' block means on the 1/8 and 1/4 grids):",
            "",
            "| experiment | label | share of pixels % | mean P(safe) | AUROC against the safe "
            "pixels | ceiling 1/8 AUROC | ceiling 1/4 AUROC |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, c in caused.items():
            for key, label in (("safe", "safe"), ("roughness", "unsafe by roughness"),
                               ("slope_only", "unsafe by slope alone")):  # fmt: skip
                a, c8, c4 = (_num(c[key][f]) if f in c[key] else "" for f in
                             ("auroc", "ceiling_1_8_auroc", "ceiling_1_4_auroc"))  # fmt: skip
                lines.append(f"| {name} | {label} | {_pct(c[key]['share'])} | "
                             f"{_num(c[key]['mean_p'])} | {a} | {c8} | {c4} |")  # fmt: skip
    lines += [
        "",
        "Per GSD bin (quantile bins of the frames' GSD, sampled pixels; bins are "
        "[low, high), the last closed):",
        "",
        "| experiment | GSD (m/px) | frames | pixels | safe prior | accuracy % | AUROC | "
        "ceiling 1/8 AUROC | ceiling 1/8 accuracy % | ceiling 1/4 AUROC | ceiling 1/4 accuracy % |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, ev in done.items():
        for r in ev.by_gsd:
            lines.append(
                f"| {name} | {r['gsd_lo']:.4f}-{r['gsd_hi']:.4f} | {r['frames']} | "
                f"{r['pixels']} | {_num(r['safe_prior'])} | {_pct(r['accuracy'])} | "
                f"{_num(r['auroc'])} | {_num(r['ceiling_1_8_auroc'])} | "
                f"{_pct(r['ceiling_1_8_accuracy'])} | {_num(r['ceiling_1_4_auroc'])} | "
                f"{_pct(r['ceiling_1_4_accuracy'])} |"
            )
    return "\n".join(lines) + "\n"


def _per_image_figure(ev: Evaluation, title: str) -> np.ndarray:
    panels = []
    for key, axis in PER_IMAGE_AXES:
        x = np.array([r[key] for r in ev.per_image], float)
        for metric in ("precision", "sensitivity", "accuracy"):
            series = {
                unc: (x, np.array([r[f"{unc}/{metric}"] for r in ev.per_image], float))
                for unc in ("without", "with")
            }
            panels.append(viz.scatter_panel(series, title=f"{metric} vs {axis}", xlabel=axis))
    fig = viz.grid(panels, 3)
    return viz.titled(fig, title)


def _example_panel(ex: dict[str, Any], threshold: float, size: int = 256) -> np.ndarray:
    base = viz.to_rgb(ex["image"])
    img = viz.fit(base, size)
    without = viz.blend(base, viz.confusion_rgb(ex["pred_without"], ex["label"]), 0.6)
    with_u = viz.blend(base, viz.confusion_rgb(ex["pred_with"], ex["label"]), 0.6)
    ent = viz.colorize(ex["entropy"], 0.0, LN2)
    cells = [
        viz.titled(img, f"frame {ex['index']} (GSD {ex['gsd_m']:.3f} m)"),
        viz.titled(viz.fit(without, size), "without uncertainty"),
        viz.titled(viz.fit(with_u, size), "with uncertainty"),
        viz.titled(viz.fit(ent, size), f"entropy (threshold {threshold:.3f})"),
    ]
    return viz.grid(cells, 4)


def _legend(width: int) -> np.ndarray:
    bar = np.full((26, width, 3), 20, np.uint8)
    x = 8
    for name, colour in viz.PAPER_COLOURS.items():
        cv2.rectangle(bar, (x, 7), (x + 14, 21), colour, -1)
        label = name.replace("_", " ")
        cv2.putText(bar, label, (x + 20, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (230, 230, 230), 1,
                    cv2.LINE_AA)  # fmt: skip
        x += 28 + 9 * len(label)
    return bar


def write_report(
    results: dict[str, Evaluation],
    out_dir: str | os.PathLike[str],
    *,
    name: str,
    notes: str = "",
) -> dict[str, Path]:
    """Write ``<name>.json``, ``<name>.md``, per-image plots, precision-coverage plots and
    qualitative panels.

    Returns the paths written, keyed by kind. ``notes`` (Markdown) goes under the bullets
    that follow the paper's table; the segmentation-skill section (:func:`skill_markdown`)
    ends the file.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    payload = {
        "results": {k: ev.to_dict() for k, ev in results.items()},
        "paper": {k: PAPER[k] for k in results if k in PAPER},
    }
    paths["json"] = out / f"{name}.json"
    write_atomic(paths["json"], json.dumps(payload, indent=1, allow_nan=True).encode())
    md = [f"# {name}\n", markdown_table(results), ""]
    for key, ev in results.items():
        slug = key.replace("/", "_")
        fig = _per_image_figure(ev, f"{key}: per-image metrics (orange with, green without)")
        paths[f"per_image/{key}"] = viz.save_png(out / f"{slug}_per_image.png", fig)
        if ev.examples:
            rows = [_example_panel(ex, ev.threshold) for ex in ev.examples]
            width = max(r.shape[1] for r in rows)
            panel = viz.grid([*rows, _legend(width)], 1)
            paths[f"examples/{key}"] = viz.save_png(
                out / f"{slug}_examples.jpg", panel
            )  # JPEG: photographic
        plots = [f"`{slug}_per_image.png`", f"`{slug}_examples.jpg`"]
        if ev.curves:
            paths[f"precision_coverage/{key}"] = precision_coverage_png(
                ev.curves, out / f"{slug}_precision_coverage.png",
                title=f"{key}: precision of the pixels called safe",
            )  # fmt: skip
            plots.append(f"`{slug}_precision_coverage.png`")
        extra = ", ".join(
            f"{k} {v:.4g}" for k, v in ev.extra.items() if isinstance(v, float) and k != "pixels"
        )
        md.append(
            f"- **{key}**: {len(ev.per_image)} frames of `{ev.dataset}`, {ev.samples} MC "
            f"samples{_inference(ev)}, entropy threshold {ev.threshold:.4f} nats; {extra}. "
            f"Plots: {', '.join(plots)}."
        )
    if notes:
        md += ["", notes]
    skill = skill_markdown(results)
    if skill:
        md += ["", skill]
    paths["md"] = out / f"{name}.md"
    write_atomic(paths["md"], ("\n".join(md) + "\n").encode())
    return paths

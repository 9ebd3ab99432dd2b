"""The rgb_array render of BennuHD: image, safety map and entropy map side by side.

Each panel carries the G x G action grid, the aim point (the image centre, a white cross)
and, after touchdown, the chosen target (a cyan circle) and the touchdown point (a magenta
dot). After touchdown the image panel is overlaid with the ground truth scored against the
called-safe map in the paper's colours (:data:`hd_gym.viz.PAPER_COLOURS`: green true safe,
yellow true unsafe, blue false unsafe, red false safe).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from hd_gym import viz
from hd_gym.envs.source import View

__all__ = ["PANEL_SIZE", "render_panel"]

PANEL_SIZE = 256  # pixels per panel side (the maps are resized to it)
GRID_RGB = (90, 90, 90)
AIM_RGB = (255, 255, 255)
TARGET_RGB = (0, 230, 230)
TOUCHDOWN_RGB = (255, 0, 255)


def _draw_grid(img: np.ndarray, g: int) -> None:
    s = img.shape[0]
    for k in range(1, g):
        p = int(round(k * s / g))
        cv2.line(img, (p, 0), (p, s - 1), GRID_RGB, 1)
        cv2.line(img, (0, p), (s - 1, p), GRID_RGB, 1)


def _marks(img: np.ndarray, scale: float, target_px: tuple[int, int] | None,
           touchdown_px: tuple[int, int] | None) -> None:  # fmt: skip
    s = img.shape[0]
    c = s // 2
    cv2.drawMarker(img, (c, c), AIM_RGB, cv2.MARKER_CROSS, max(8, s // 16), 1)
    if target_px is not None:
        tc = (int((target_px[1] + 0.5) * scale), int((target_px[0] + 0.5) * scale))
        cv2.circle(img, tc, max(4, s // 40), TARGET_RGB, 2)
    if touchdown_px is not None:
        tc = (int((touchdown_px[1] + 0.5) * scale), int((touchdown_px[0] + 0.5) * scale))
        cv2.circle(img, tc, 3, TOUCHDOWN_RGB, -1)


def render_panel(
    view: View,
    *,
    grid_size: int,
    entropy_threshold: float,
    target_px: tuple[int, int] | None = None,
    touchdown_px: tuple[int, int] | None = None,
    done: bool = False,
    title: str = "",
) -> np.ndarray:
    """The H x W x 3 uint8 panel of ``view`` (ground-truth overlay when ``done``)."""
    size = PANEL_SIZE
    # target and touchdown are image pixels; the maps may be on a lattice (the replay store)
    scale = size / (view.stride * view.valid.shape[0])
    image = viz.to_rgb(viz.fit(view.image, size))
    if done:
        called = (view.prob_safe > 0.5) & (view.entropy <= entropy_threshold)
        overlay = viz.fit(viz.confusion_rgb(called, view.label), size)
        image = viz.blend(image, overlay, 0.45)
    safety = viz.fit(viz.colorize(view.prob_safe, 0.0, 1.0, colormap=cv2.COLORMAP_VIRIDIS), size)
    entropy = viz.fit(viz.colorize(view.entropy, 0.0, math.log(2.0)), size)
    panels = []
    for img, name in ((image, "image" + (" + truth" if done else "")),
                      (safety, "P(safe)"), (entropy, "entropy (0..ln2)")):  # fmt: skip
        img = np.ascontiguousarray(img)
        _draw_grid(img, grid_size)
        _marks(img, scale, target_px, touchdown_px)
        panels.append(viz.titled(img, name))
    out = viz.grid(panels, 3)
    return viz.titled(out, title) if title else out

"""What the environment sees: one descent view, and the sources that produce views.

A *view* is one nadir image of the surface at one descent level with BICNet's MC-dropout maps
over it and the geometry to turn a pixel into a site-frame point. A *view source* makes the
scenes of episodes and the views inside them; :class:`BennuHDEnv` only talks to this protocol,
so the live path (render + perceive every step) and the replay path (crops of precomputed
per-level views) are interchangeable.

Conventions: site frame as in ``docs/architecture.md`` (+z opposite gravity, metres); image
row 0 is the top of the image; a view's pixel ``(r, c)`` has ``points[r, c]`` the surface point
it sees (NaN where it sees no surface, ``valid`` False there).

Per-pixel arrays may be kept on a *lattice* of the image pixels: with ``stride`` k and
``offset`` o, array entry ``[a, b]`` belongs to pixel ``(k a + o, k b + o)``. The live source
keeps every pixel (k = 1, o = 0); the lean replay store keeps one pixel in k x k, those on
which the grid cells' centres lie (:meth:`View.index` maps a pixel to its entry).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from hd_gym.envs.truth import TruthMap

__all__ = ["EpisodeScene", "View", "ViewSource"]


@dataclass
class View:
    """One descent image and everything derived from it.

    ``image`` is (S, S) live and the (O, O) observation image on the lean replay store; the
    other per-pixel maps are on the view's lattice (``stride``, ``offset``; (S, S) live).
    """

    image: np.ndarray  # uint8 grey image
    prob_safe: np.ndarray  # float32 MC mean P(safe)
    entropy: np.ndarray  # float32 predictive entropy, nats (0..ln 2)
    mutual_info: np.ndarray  # float32 BALD mutual information, nats
    label: np.ndarray  # uint8 ground truth of the env's hazard mode: 1 safe, 0 unsafe, 255 none
    points: np.ndarray  # float32 (n, n, 2 or 3) site-frame surface point per entry, NaN = none
    valid: np.ndarray  # bool: the pixel sees the surface
    center_xy: np.ndarray  # float64 (2,) site-frame x, y the camera is centred on
    level: int  # descent level, 0 = first image
    gsd_m: float  # ground sample distance at the image centre
    altitude_m: float  # camera height above the surface at the image centre
    viewing_angle_deg: float
    visibility_ratio: float  # fraction of pixels that are lit surface
    meta: dict = field(default_factory=dict)
    # (O, O, 3 or 4) uint8 observation maps (image, safety, entropy[, epistemic]) as
    # hd_gym.envs.observation.observation_maps makes them, when the source has them ready
    # (the replay store's tables); None: the env computes them from the maps above
    obs: np.ndarray | None = None
    stride: int = 1  # lattice step of the per-pixel maps (1: every pixel)
    offset: int = 0  # image pixel of lattice entry 0 along each axis

    def index(self, px: tuple[int, int]) -> tuple[int, int]:
        """The map entry of image pixel ``px`` (the nearest lattice pixel, clipped)."""
        if self.stride == 1 and self.offset == 0:
            return int(px[0]), int(px[1])
        n = self.valid.shape[0]
        k, o = self.stride, self.offset
        a = min(max(int(np.floor((px[0] - o) / k + 0.5)), 0), n - 1)
        b = min(max(int(np.floor((px[1] - o) / k + 0.5)), 0), n - 1)
        return a, b

    def pixel(self, entry: tuple[int, int]) -> tuple[int, int]:
        """The image pixel of map entry ``entry``."""
        return self.stride * int(entry[0]) + self.offset, self.stride * int(entry[1]) + self.offset


@dataclass
class EpisodeScene:
    """The scene of one episode: where it is and how to score a touchdown."""

    site: str
    scene_seed: int
    sun_incidence_deg: float
    sun_azimuth_deg: float
    start_xy: np.ndarray  # float64 (2,) the first aim point
    meta: dict = field(default_factory=dict)


class ViewSource(Protocol):
    """Produces scenes and views; implemented by the live and the replay sources."""

    def new_scene(self, rng: np.random.Generator, scene: Any = None) -> EpisodeScene:
        """Draw the next episode's scene (site, terrain, sun, start point) from ``rng``;
        ``scene`` forces site, terrain and sun (see ``BennuHDEnv.reset``)."""
        ...

    def view(self, level: int, center_xy: np.ndarray, rng: np.random.Generator) -> View:
        """The view at descent ``level`` centred on ``center_xy`` of the current scene.

        ``rng`` seeds everything stochastic in it (render noise, MC-dropout masks).
        """
        ...

    def safe_at(self, xy: np.ndarray) -> bool | None:
        """ALHAT ground truth at site-frame ``xy`` of the current scene (None: off the map)."""
        ...

    @property
    def truth(self) -> TruthMap:
        """The current scene's ALHAT truth at DEM resolution."""
        ...

    def close(self) -> None:
        """Release renderers, files and processes."""
        ...

"""Procedural centimetre-scale terrain (DEMs) for the four OSIRIS-REx TAG sites on Bennu.

A DEM is built in the local-surface frame from three components, in this order, and then
tilted:

1. **fractal regolith** -- fractional Brownian motion by spectral synthesis (white noise
   filtered to a power spectrum ``~ k^-(2H+2)``), scaled so that its RMS height deviation
   at a 1 m lag equals ``regolith_rms_m``, plus an unresolved-gravel band (H = 0.4,
   wavelengths below ~0.3 m) scaled to ``gravel_rms_m`` at a 5 cm lag; inside smooth
   "ponds" of fines the sub-metre part is damped;
2. **craters** -- the host crater the site sits in plus a power-law population; each is a
   parabolic bowl with a raised, rounded rim and ``(r/R)^-3`` ejecta
   (:func:`crater_profile`) with a slightly irregular planform, added to the regolith;
3. **boulders** -- a truncated power-law size-frequency distribution
   (:func:`sample_boulder_diameters`), uniform positions thinned inside ponds, irregular
   angular shapes (random axis ratios and rotation, a random convex-polygon planform with
   low harmonics, a super-ellipse vertical profile cut by random facet planes, a fine
   surface texture), partly buried (particles smaller than ``embedding_d_m`` deeper), each
   sitting on the pre-boulder ground height at its centre and combined with ``max``;
   stamped by a numba kernel;

then the **tilt plane**: the regional slope of the global shape relative to local gravity
(:func:`hd_gym.gravity.regional_tilt`) plus the preset's mesoscale slope, composed as
gradient vectors. Boulders tilt with the surface (a vertical shear, exact to first order).

Coordinates: cell ``(i, j)`` of ``DEM.elevation`` has site-frame coordinates
``x = x0 + j * resolution`` (east) and ``y = y0 + i * resolution`` (north); ``+z`` is
opposite local gravity. ``x0, y0`` put the DEM centre at the site-frame origin.

All randomness comes from one ``np.random.default_rng([seed, site_index])``: it first draws
one sub-seed per component (regolith, ponds, craters, boulders, boulder texture, albedo) in
that fixed order, so changing e.g. the crater density leaves the boulders unchanged.
See docs/terrain.md for the site statistics and their sources.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numba import njit
from scipy import ndimage

__all__ = [
    "DEM",
    "SITES",
    "SitePreset",
    "TerrainLayers",
    "cobble_field",
    "cobble_heights",
    "crater_profile",
    "dem_to_mesh",
    "export_mesh",
    "generate",
    "generate_layers",
    "hillshade",
    "sample_boulder_diameters",
]

TERRAIN_VERSION = "terrain-1"
"""Stored in ``DEM.meta['version']``; bumped whenever the same seed would give another DEM."""

MAX_RESOLUTION_M = 0.1
"""Coarsest allowed cell size: coarser grids cannot represent the boulders that matter."""
MAX_CELLS_PER_SIDE = 16384

_N_EDGES = 8  # max planform polygon edges of a detailed boulder
_N_HARM = 5  # harmonics k = 2..6
_N_FACETS = 6  # facet planes cutting the top
_N_KNOBS = 8  # plane waves of the knobbly surface relief of a detailed boulder
_DETAIL_COLS = 3 * _N_EDGES + 2 * _N_HARM + 4 * _N_FACETS + 4 * _N_KNOBS
_BASIC_COLS = 9
_DETAIL_RMAX = 1.45  # outline of a detailed boulder stays within this many semi-axes
_CRATER_CUTOFF = 3.0  # ejecta term is tapered to zero at this many radii
_RIM_BLEND = 0.05  # half-width (in radii) of the rounded rim crest
_POND_HIGH_DAMP = 0.75  # fraction of the sub-metre regolith band removed inside ponds
_GRAVEL_HURST = 0.4  # Hurst exponent of the unresolved-gravel band
_EMBED_POWER = 1.0  # visible height of a particle below embedding_d_m ~ (D / embedding_d_m)^this


# --------------------------------------------------------------------------------------
# Site presets
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SitePreset:
    """Surface statistics of one site (units: metres, degrees, counts per 100 m^2).

    * regolith: ``regolith_rms_m`` is the RMS height difference at a 1 m lag of the fBm
      with Hurst exponent ``hurst``; ``gravel_rms_m`` the same at a 5 cm lag for the
      unresolved-gravel band.
    * boulders: cumulative ``N(>D) = boulder_density_gt1m * D^-boulder_sfd_index`` per
      100 m^2 (D in m) above ``boulder_sfd_break_m``, continuing below it with the
      shallower ``boulder_sfd_index_small`` (a broken power law), truncated to
      ``[boulder_d_min_m, boulder_d_max_m]``;
      ``burial_range`` is the fraction of a boulder's height below the ground; particles
      smaller than ``embedding_d_m`` show only ``D / embedding_d_m`` of their visible
      height (0 disables); ``boulder_texture_m`` is the RMS height difference at one-cell
      lag of the texture on boulder surfaces; ``boulder_knob_amp`` (0 = off) the amplitude,
      as a fraction of the boulder's vertical semi-axis, of a knobbly relief of 8 plane waves
      of 0.5-2.5 cycles per semi-axis on boulders spanning >= 3 cells (less faceted faces);
      ``boulder_stack_fraction`` (0 = off) the share of boulders that rest on the surface
      already stamped beneath their centre (larger boulders) instead of on the fines.
    * cobbles (0 = off, in every preset): ``cobble_relief_m`` turns the ground outside the
      ponds into a pavement of touching cobbles, the cells of a Voronoi tessellation of
      Poisson centres ``cobble_size_m`` apart on average, each a dome rising from 0 on its
      cell's edges to its own height (``cobble_relief_m`` times a lognormal of log-sd
      ``cobble_relief_sigma``) at ``cobble_size_m / 2`` from them: crevices between rounded
      clasts, under the boulders.
    * albedo (relative normal albedo, mean ~1; the shading only, drawn from its own random
      stream, so no value changes the elevation or a label): each boulder lognormal with
      ``albedo_boulder_sigma``, a share ``albedo_bright_fraction`` of them brighter by
      ``albedo_bright_factor`` (Bennu's bright boulder family); the fines
      ``albedo_fines`` with a per-cell lognormal speckle ``albedo_fines_sigma``; over both,
      a smooth lognormal field (0 = off) of log-sd ``albedo_field_sigma`` and correlation
      length ``albedo_field_scale_m`` (a Gaussian-filtered white field: metre-scale
      patches of darker and brighter ground, as in Bennu's albedo maps).
    * craters: ``N(>D) ~ D^-crater_sfd_index`` with ``crater_density`` craters per 100 m^2
      above ``crater_d_min_m`` (up to ``crater_d_max_m``); depth (floor below the far
      field) and rim height as fractions of the diameter, drawn from the ranges.
      ``host_crater_*`` is the crater the site sits in, centred near the origin (0 for
      none).
    * ``local_slope_*``: mesoscale slope the ~20 m global shape model does not resolve
      (azimuth: downhill direction, degrees from +x east towards +y north).
    * ponds: fine regolith covering ``smooth_patch_fraction`` of the area in patches of
      scale ``smooth_patch_scale_m``, where only ``smooth_patch_boulder_factor`` of the
      boulders survive; ``host_floor_pond`` biases ponds towards the host crater floor.
    * ``landmark_boulder_*``: an optional large boulder of that diameter at that
      site-frame offset (0 diameter for none).
    """

    name: str
    lat_deg: float
    lon_deg: float
    description: str = ""
    regolith_rms_m: float = 0.03
    hurst: float = 0.8
    gravel_rms_m: float = 0.004
    boulder_density_gt1m: float = 12.0
    boulder_sfd_index: float = 2.9
    boulder_sfd_break_m: float = 1.0
    boulder_sfd_index_small: float = 2.0
    boulder_d_min_m: float = 0.04
    boulder_d_max_m: float = 6.0
    burial_range: tuple[float, float] = (0.2, 0.6)
    crater_density: float = 0.1
    crater_sfd_index: float = 2.0
    crater_d_min_m: float = 1.0
    crater_d_max_m: float = 15.0
    crater_depth_ratio_range: tuple[float, float] = (0.08, 0.13)
    crater_rim_height_ratio_range: tuple[float, float] = (0.04, 0.05)
    host_crater_diameter_m: float = 0.0
    host_crater_depth_ratio: float = 0.09
    host_crater_rim_height_ratio: float = 0.035
    local_slope_deg: float = 0.0
    local_slope_azimuth_deg: float = 0.0
    smooth_patch_fraction: float = 0.1
    smooth_patch_scale_m: float = 4.0
    smooth_patch_boulder_factor: float = 0.15
    host_floor_pond: float = 0.0
    landmark_boulder_d_m: float = 0.0
    landmark_boulder_x_m: float = 0.0
    landmark_boulder_y_m: float = 0.0
    boulder_texture_m: float = 0.005
    embedding_d_m: float = 0.6
    boulder_knob_amp: float = 0.0
    boulder_stack_fraction: float = 0.0
    cobble_relief_m: float = 0.0
    cobble_size_m: float = 0.25
    cobble_relief_sigma: float = 0.3
    albedo_boulder_sigma: float = 0.3
    albedo_bright_fraction: float = 0.06
    albedo_bright_factor: float = 1.6
    albedo_fines: float = 0.9
    albedo_fines_sigma: float = 0.45
    albedo_field_sigma: float = 0.0
    albedo_field_scale_m: float = 2.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of every field (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = [float(x) for x in v] if isinstance(v, tuple) else v
        return out


SITES: dict[str, SitePreset] = {
    "nightingale": SitePreset(
        name="nightingale",
        lat_deg=56.0,
        lon_deg=43.0,
        description=(
            "Floor of the ~20 m Hokioi crater at high northern latitude: the finest regolith "
            "of the four, fewer boulders, extensive fine-grained ponds on the crater floor."
        ),
        regolith_rms_m=0.020,
        hurst=0.85,
        gravel_rms_m=0.003,
        boulder_density_gt1m=11.0,
        boulder_sfd_index=2.9,
        boulder_sfd_index_small=2.1,
        boulder_d_min_m=0.04,
        boulder_d_max_m=5.0,
        burial_range=(0.3, 0.65),
        crater_density=0.12,
        crater_sfd_index=2.0,
        crater_d_min_m=1.0,
        crater_d_max_m=12.0,
        crater_depth_ratio_range=(0.08, 0.13),
        crater_rim_height_ratio_range=(0.04, 0.05),
        host_crater_diameter_m=20.0,
        host_crater_depth_ratio=0.08,
        host_crater_rim_height_ratio=0.03,
        local_slope_deg=3.0,
        local_slope_azimuth_deg=100.0,
        smooth_patch_fraction=0.25,
        smooth_patch_scale_m=5.0,
        smooth_patch_boulder_factor=0.15,
        host_floor_pond=1.0,
        boulder_texture_m=0.004,
        embedding_d_m=0.6,
    ),
    "kingfisher": SitePreset(
        name="kingfisher",
        lat_deg=11.0,
        lon_deg=56.0,
        description=(
            "A small (~8 m), young crater near the equator: moderate boulder cover, "
            "moderately coarse regolith, a sharp fresh rim."
        ),
        regolith_rms_m=0.028,
        hurst=0.8,
        gravel_rms_m=0.004,
        boulder_density_gt1m=15.0,
        boulder_sfd_index=2.9,
        boulder_sfd_index_small=2.0,
        boulder_d_min_m=0.04,
        boulder_d_max_m=5.0,
        burial_range=(0.2, 0.6),
        crater_density=0.10,
        crater_sfd_index=2.0,
        crater_d_min_m=1.0,
        crater_d_max_m=12.0,
        crater_depth_ratio_range=(0.09, 0.14),
        crater_rim_height_ratio_range=(0.045, 0.06),
        host_crater_diameter_m=8.0,
        host_crater_depth_ratio=0.14,
        host_crater_rim_height_ratio=0.05,
        local_slope_deg=5.0,
        local_slope_azimuth_deg=200.0,
        smooth_patch_fraction=0.12,
        smooth_patch_scale_m=3.0,
        smooth_patch_boulder_factor=0.2,
        host_floor_pond=0.5,
        boulder_texture_m=0.005,
        embedding_d_m=0.6,
    ),
    "osprey": SitePreset(
        name="osprey",
        lat_deg=11.0,
        lon_deg=88.0,
        description=(
            "A ~20 m crater near the equator with a dark, boulder-rich floor and a large "
            "boulder on its rim."
        ),
        regolith_rms_m=0.030,
        hurst=0.78,
        gravel_rms_m=0.004,
        boulder_density_gt1m=19.0,
        boulder_sfd_index=2.9,
        boulder_sfd_index_small=1.9,
        boulder_d_min_m=0.04,
        boulder_d_max_m=6.0,
        burial_range=(0.2, 0.55),
        crater_density=0.10,
        crater_sfd_index=2.0,
        crater_d_min_m=1.0,
        crater_d_max_m=12.0,
        crater_depth_ratio_range=(0.08, 0.13),
        crater_rim_height_ratio_range=(0.04, 0.06),
        host_crater_diameter_m=20.0,
        host_crater_depth_ratio=0.09,
        host_crater_rim_height_ratio=0.035,
        local_slope_deg=4.0,
        local_slope_azimuth_deg=330.0,
        smooth_patch_fraction=0.08,
        smooth_patch_scale_m=3.0,
        smooth_patch_boulder_factor=0.25,
        host_floor_pond=0.0,
        landmark_boulder_d_m=8.0,
        landmark_boulder_x_m=8.5,
        landmark_boulder_y_m=6.0,
        boulder_texture_m=0.005,
        embedding_d_m=0.6,
    ),
    "sandpiper": SitePreset(
        name="sandpiper",
        lat_deg=-47.0,
        lon_deg=322.0,
        description=(
            "A small crater on a steeper mass-wasting slope in the southern hemisphere: "
            "the roughest regolith and the most boulders of the four."
        ),
        regolith_rms_m=0.040,
        hurst=0.75,
        gravel_rms_m=0.005,
        boulder_density_gt1m=17.0,
        boulder_sfd_index=2.9,
        boulder_sfd_index_small=2.05,
        boulder_d_min_m=0.04,
        boulder_d_max_m=6.0,
        burial_range=(0.15, 0.5),
        crater_density=0.08,
        crater_sfd_index=2.0,
        crater_d_min_m=1.0,
        crater_d_max_m=12.0,
        crater_depth_ratio_range=(0.07, 0.12),
        crater_rim_height_ratio_range=(0.04, 0.05),
        host_crater_diameter_m=14.0,
        host_crater_depth_ratio=0.08,
        host_crater_rim_height_ratio=0.03,
        local_slope_deg=4.0,
        local_slope_azimuth_deg=70.0,
        smooth_patch_fraction=0.06,
        smooth_patch_scale_m=2.5,
        smooth_patch_boulder_factor=0.3,
        host_floor_pond=0.3,
        boulder_texture_m=0.006,
        embedding_d_m=0.5,
    ),
}
"""The four OSIRIS-REx candidate TAG sites (see docs/terrain.md for the reasoning)."""

_SITE_ORDER = tuple(SITES)


def _preset_field_names() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(SitePreset))


def _finite(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _pair(name: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (low, high) pair, got {value!r}") from None
    lo, hi = _finite(f"{name}[0]", lo), _finite(f"{name}[1]", hi)
    if lo > hi:
        raise ValueError(f"{name} must satisfy low <= high, got ({lo}, {hi})")
    return lo, hi


def _validated(p: SitePreset) -> SitePreset:
    """Check every statistic; return a normalised copy (floats, tuple pairs)."""
    vals: dict[str, Any] = {"name": str(p.name), "description": str(p.description)}
    for f in dataclasses.fields(p):
        if f.name in ("name", "description"):
            continue
        v = getattr(p, f.name)
        vals[f.name] = _pair(f.name, v) if f.name.endswith("_range") else _finite(f.name, v)
    q = SitePreset(**vals)

    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise ValueError(f"site preset {q.name!r}: {msg}")

    need(-90.0 <= q.lat_deg <= 90.0, f"lat_deg must be in [-90, 90], got {q.lat_deg}")
    need(q.regolith_rms_m >= 0, f"regolith_rms_m must be >= 0, got {q.regolith_rms_m}")
    need(0.0 < q.hurst < 1.0, f"hurst must be in (0, 1) (typ. 0.7-0.9), got {q.hurst}")
    need(q.gravel_rms_m >= 0, f"gravel_rms_m must be >= 0, got {q.gravel_rms_m}")
    need(q.boulder_density_gt1m >= 0, "boulder_density_gt1m must be >= 0")
    need(q.boulder_sfd_index > 0, f"boulder_sfd_index must be > 0, got {q.boulder_sfd_index}")
    need(
        q.boulder_sfd_index_small > 0,
        f"boulder_sfd_index_small must be > 0, got {q.boulder_sfd_index_small}",
    )
    need(q.boulder_sfd_break_m > 0, f"boulder_sfd_break_m must be > 0, got {q.boulder_sfd_break_m}")
    need(
        0.0 < q.boulder_d_min_m < q.boulder_d_max_m,
        f"need 0 < boulder_d_min_m < boulder_d_max_m, got {q.boulder_d_min_m}, {q.boulder_d_max_m}",
    )
    lo, hi = q.burial_range
    need(0.0 <= lo and hi < 1.0, f"burial_range must lie in [0, 1), got {q.burial_range}")
    need(q.crater_density >= 0, "crater_density must be >= 0")
    need(q.crater_sfd_index > 0, "crater_sfd_index must be > 0")
    need(
        0.0 < q.crater_d_min_m <= q.crater_d_max_m,
        f"need 0 < crater_d_min_m <= crater_d_max_m, got {q.crater_d_min_m}, {q.crater_d_max_m}",
    )
    for name in ("crater_depth_ratio_range", "crater_rim_height_ratio_range"):
        a, b = getattr(q, name)
        need(0.0 <= a and b <= 0.5, f"{name} must lie in [0, 0.5], got ({a}, {b})")
    need(q.host_crater_diameter_m >= 0, "host_crater_diameter_m must be >= 0 (0 for none)")
    need(0.0 <= q.host_crater_depth_ratio <= 0.5, "host_crater_depth_ratio must be in [0, 0.5]")
    need(
        0.0 <= q.host_crater_rim_height_ratio <= 0.5,
        "host_crater_rim_height_ratio must be in [0, 0.5]",
    )
    need(0.0 <= q.local_slope_deg < 60.0, "local_slope_deg must be in [0, 60)")
    need(0.0 <= q.smooth_patch_fraction < 1.0, "smooth_patch_fraction must be in [0, 1)")
    need(q.smooth_patch_scale_m > 0, "smooth_patch_scale_m must be > 0")
    need(0.0 <= q.smooth_patch_boulder_factor <= 1.0, "smooth_patch_boulder_factor in [0, 1]")
    need(0.0 <= q.host_floor_pond <= 10.0, "host_floor_pond must be in [0, 10]")
    need(q.landmark_boulder_d_m >= 0, "landmark_boulder_d_m must be >= 0 (0 for none)")
    need(q.boulder_texture_m >= 0, "boulder_texture_m must be >= 0")
    need(0 <= q.boulder_knob_amp <= 0.5, "boulder_knob_amp must be in [0, 0.5]")
    need(0.0 <= q.boulder_stack_fraction <= 1.0, "boulder_stack_fraction must be in [0, 1]")
    need(q.embedding_d_m >= 0, "embedding_d_m must be >= 0 (0 disables embedding)")
    need(0.0 <= q.cobble_relief_m <= 1.0, "cobble_relief_m must be in [0, 1] metres (0 = off)")
    need(q.cobble_size_m > 0, "cobble_size_m must be > 0 (a spacing in metres)")
    need(q.cobble_relief_sigma >= 0, "cobble_relief_sigma must be >= 0")
    need(q.albedo_boulder_sigma >= 0, "albedo_boulder_sigma must be >= 0")
    need(0.0 <= q.albedo_bright_fraction <= 1.0, "albedo_bright_fraction must be in [0, 1]")
    need(q.albedo_bright_factor > 0, "albedo_bright_factor must be > 0")
    need(q.albedo_fines > 0, "albedo_fines must be > 0")
    need(q.albedo_fines_sigma >= 0, "albedo_fines_sigma must be >= 0")
    need(q.albedo_field_sigma >= 0, "albedo_field_sigma must be >= 0 (0 disables the field)")
    need(q.albedo_field_scale_m > 0, "albedo_field_scale_m must be > 0 (a length in metres)")
    return q


def _resolve_site(site: str | SitePreset, overrides: dict[str, Any]) -> tuple[SitePreset, int]:
    """Preset with overrides applied, and the integer that seeds the site's stream."""
    if isinstance(site, SitePreset):
        preset = site
    elif isinstance(site, str):
        key = site.strip().lower()
        if key not in SITES:
            raise ValueError(
                f"unknown site {site!r}; valid sites are: {', '.join(_SITE_ORDER)} "
                "(or pass a SitePreset)"
            )
        preset = SITES[key]
    else:
        raise ValueError(f"site must be a site name or a SitePreset, got {type(site).__name__}")
    names = _preset_field_names()
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise ValueError(
            f"unknown override(s) {', '.join(map(repr, unknown))}; valid names are the "
            f"SitePreset fields: {', '.join(names)}"
        )
    if overrides:
        preset = dataclasses.replace(preset, **overrides)
    preset = _validated(preset)
    if preset.name in SITES:
        index = _SITE_ORDER.index(preset.name)
    else:
        index = 1000 + zlib.crc32(preset.name.encode("utf-8"))
    return preset, index


# --------------------------------------------------------------------------------------
# DEM container
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DEM:
    """A gridded elevation model in a site frame.

    ``elevation`` is (H, W) float32 metres with ``+z`` opposite local gravity. Cell
    ``(i, j)`` has site-frame coordinates ``x = x0 + j * resolution`` (east) and
    ``y = y0 + i * resolution`` (north): the row index grows with +y, the column index with
    +x (so the array printed or shown with row 0 at the top is south-up; ``np.flipud`` for
    north-up). ``regional_tilt_deg`` / ``tilt_azimuth_deg`` describe the total tilt plane
    applied (azimuth = downhill direction, degrees from +x towards +y). ``meta`` holds the
    generation parameters (JSON-serialisable).
    """

    elevation: np.ndarray
    resolution: float
    site: str = ""
    seed: int = 0
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    x0: float = 0.0
    y0: float = 0.0
    regional_tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        z = np.asarray(self.elevation)
        if z.ndim != 2 or z.shape[0] < 1 or z.shape[1] < 1:
            raise ValueError(f"DEM elevation must be a non-empty 2-D array, got shape {z.shape}")
        if not np.issubdtype(z.dtype, np.number):
            raise ValueError(f"DEM elevation must be numeric, got dtype {z.dtype}")
        object.__setattr__(self, "elevation", np.ascontiguousarray(z, dtype=np.float32))
        res = _finite("resolution", self.resolution)
        if res <= 0:
            raise ValueError(f"DEM resolution must be > 0 (metres per cell), got {res}")
        object.__setattr__(self, "resolution", res)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows H, columns W)."""
        return (int(self.elevation.shape[0]), int(self.elevation.shape[1]))

    @property
    def extent_m(self) -> tuple[float, float]:
        """(W * resolution, H * resolution): size along x and y in metres."""
        h, w = self.shape
        return (w * self.resolution, h * self.resolution)

    def xy(self) -> tuple[np.ndarray, np.ndarray]:
        """Site-frame coordinate grids ``(X, Y)``, each (H, W) float64."""
        h, w = self.shape
        x = self.x0 + np.arange(w) * self.resolution
        y = self.y0 + np.arange(h) * self.resolution
        return np.meshgrid(x, y)

    def save(self, path: str | Path) -> Path:
        """Write a compressed ``.npz`` (suffix added if missing); returns the path written."""
        p = Path(path)
        if p.suffix != ".npz":
            p = p.with_name(p.name + ".npz")
        header = {
            "resolution": self.resolution,
            "site": self.site,
            "seed": int(self.seed),
            "lat_deg": float(self.lat_deg),
            "lon_deg": float(self.lon_deg),
            "x0": float(self.x0),
            "y0": float(self.y0),
            "regional_tilt_deg": float(self.regional_tilt_deg),
            "tilt_azimuth_deg": float(self.tilt_azimuth_deg),
            "meta": self.meta,
        }
        try:
            text = json.dumps(header)
        except TypeError as exc:
            raise ValueError(f"DEM.meta must be JSON-serialisable to save: {exc}") from exc
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(p, elevation=self.elevation, header=np.array(text))
        return p

    @classmethod
    def load(cls, path: str | Path) -> DEM:
        """Read a DEM written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            if "elevation" not in data or "header" not in data:
                raise ValueError(f"{path} is not a DEM file written by DEM.save")
            elevation = np.array(data["elevation"])
            header = json.loads(str(data["header"]))
        return cls(elevation=elevation, **header)


# --------------------------------------------------------------------------------------
# Components
# --------------------------------------------------------------------------------------


def sample_boulder_diameters(
    rng: np.random.Generator,
    area_m2: float,
    density_gt1m: float,
    index: float,
    d_min: float,
    d_max: float,
    *,
    break_d: float | None = None,
    index_small: float | None = None,
) -> np.ndarray:
    """Diameters (m) of the boulders on ``area_m2`` for a (broken) cumulative power law.

    ``N(>D) = density * D^-index`` per 100 m^2 (D in metres). With ``break_d`` and
    ``index_small``, sizes below ``break_d`` follow ``N(>D) = N(>break_d) *
    (D / break_d)^-index_small`` instead (continuous at the break). The count in
    ``[d_min, d_max]`` is Poisson with mean ``N(>d_min) - N(>d_max)`` over the area; sizes
    come from inverting the cumulative law. Returned unsorted, in draw order.
    """
    area = _finite("area_m2", area_m2)
    dens = _finite("density_gt1m", density_gt1m)
    alpha = _finite("index", index)
    lo, hi = _finite("d_min", d_min), _finite("d_max", d_max)
    if area < 0 or dens < 0:
        raise ValueError("area_m2 and density_gt1m must be >= 0")
    if alpha <= 0 or not 0 < lo < hi:
        raise ValueError(f"need index > 0 and 0 < d_min < d_max, got {alpha}, {lo}, {hi}")
    if (break_d is None) != (index_small is None):
        raise ValueError("give both break_d and index_small for a broken power law, or neither")
    brk = _finite("break_d", break_d) if break_d is not None else lo
    beta = _finite("index_small", index_small) if index_small is not None else alpha
    if brk <= 0 or beta <= 0:
        raise ValueError(f"need break_d > 0 and index_small > 0, got {brk}, {beta}")
    scale = dens / 100.0 * area

    def cum(d: float) -> float:
        if d >= brk:
            return scale * d**-alpha
        return scale * brk**-alpha * (d / brk) ** -beta

    n_lo, n_hi = cum(lo), cum(hi)
    lam = n_lo - n_hi
    if lam > 5e7:
        raise ValueError(
            f"{lam:.3g} boulders expected: too many; raise d_min or lower the density/area"
        )
    n = int(rng.poisson(lam))
    target = n_hi + rng.random(n) * lam  # uniform in N(>D) between the truncations
    n_brk = scale * brk**-alpha
    with np.errstate(divide="ignore"):
        large = (target / scale) ** (-1.0 / alpha)
        small = brk * (target / n_brk) ** (-1.0 / beta)
    return np.where(target <= n_brk, large, small)


def crater_profile(
    r: np.ndarray | float,
    diameter: float,
    depth_ratio: float,
    rim_height_ratio: float,
) -> np.ndarray:
    """Height (m) of a crater relative to the far field at radial distance ``r`` (m).

    Inside (``r <= R``): a parabolic bowl from ``-depth_ratio * D`` at the centre up to the
    rim crest ``+rim_height_ratio * D`` at ``r = R``; outside: the rim decays as
    ``(r/R)^-3`` (ejecta), tapered linearly in that term so that it reaches 0 at
    ``3 R``. The crest where the branches meet is rounded by a smooth minimum over about
    ``0.95 R .. 1.05 R`` (lowering it by ~0.005 D). Continuous everywhere; rim-to-floor
    depth is ``(depth + rim) * D``.
    """
    rr = np.abs(np.asarray(r, dtype=np.float64))
    radius = 0.5 * float(diameter)
    if radius <= 0:
        return np.zeros_like(rr)
    d = float(depth_ratio) * float(diameter)
    h = float(rim_height_ratio) * float(diameter)
    t = rr / radius
    inner = -d + (d + h) * t**2
    tail = _CRATER_CUTOFF**-3
    outer = h * (np.maximum(t, 0.5) ** -3 - tail) / (1.0 - tail)
    outer = np.where(t >= _CRATER_CUTOFF, 0.0, outer)
    # the sharp profile is min(inner, outer); a polynomial smooth-min rounds the crest over
    # |t - 1| < ~_RIM_BLEND without ever exceeding the rim height
    k = _RIM_BLEND * (2.0 * (d + h) + 3.0 * h / (1.0 - tail))
    if k <= 0:
        return np.minimum(inner, outer)
    gap = np.maximum(k - np.abs(inner - outer), 0.0) / k
    return np.minimum(inner, outer) - 0.25 * k * gap * gap


def smooth_field(
    rng: np.random.Generator, shape: tuple[int, int], scale_cells: float
) -> np.ndarray:
    """Periodic Gaussian random field of zero mean and unit sd over the grid: white noise
    filtered by a Gaussian kernel of sd ``scale_cells`` (its correlation length), then
    standardised. A scale far below a cell returns the (standardised) white noise."""
    if scale_cells <= 0:
        raise ValueError(f"scale_cells must be > 0, got {scale_cells}")
    return _gaussian_filtered(rng.standard_normal(shape), 1.0, 2.0 * scale_cells)


def _gaussian_filtered(white: np.ndarray, res: float, ell: float) -> np.ndarray:
    """``white`` through the periodic filter exp(-(pi k ell)^2 / 2) (k in cycles per metre
    at ``res`` m a cell: a Gaussian kernel of sd ell / 2), mean removed, standardised."""
    h, w = white.shape
    spec = np.fft.rfft2(white)
    ky = np.fft.fftfreq(h, d=res)[:, None]
    kx = np.fft.rfftfreq(w, d=res)[None, :]
    spec *= np.exp(-((np.hypot(kx, ky) * ell * math.pi) ** 2) / 2.0)
    spec[0, 0] = 0.0
    f = np.fft.irfft2(spec, s=white.shape)
    sd = f.std()
    return f / sd if sd > 0 else f


def _fbm(
    rng: np.random.Generator,
    shape: tuple[int, int],
    res: float,
    hurst: float,
    split_m: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Unscaled fBm surface and its band of wavelengths below ~``split_m`` (periodic)."""
    h, w = shape
    spec = np.fft.rfft2(rng.standard_normal(shape))
    ky = np.fft.fftfreq(h, d=res)[:, None]
    kx = np.fft.rfftfreq(w, d=res)[None, :]
    k = np.hypot(kx, ky)
    k[0, 0] = 1.0
    amp = k ** (-(hurst + 1.0))
    amp[0, 0] = 0.0
    spec *= amp
    full = np.fft.irfft2(spec, s=shape)
    high_pass = 1.0 - np.exp(-((k * split_m) ** 2))
    high_pass[0, 0] = 0.0
    high = np.fft.irfft2(spec * high_pass, s=shape)
    return full, high


def _rms_deviation(z: np.ndarray, lag: int) -> float:
    """RMS height difference at a lag of ``lag`` cells (mean of the x and y directions)."""
    dx = z[:, lag:] - z[:, :-lag]
    dy = z[lag:, :] - z[:-lag, :]
    return float(np.sqrt(0.5 * (np.mean(dx * dx) + np.mean(dy * dy))))


def _scale_to(z: np.ndarray, res: float, hurst: float, target: float, at_m: float) -> float:
    """Factor that makes the RMS deviation of ``z`` at lag ``at_m`` equal ``target``."""
    if target == 0:
        return 0.0
    lag = max(1, int(round(at_m / res)))
    lag = min(lag, max(1, min(z.shape) // 2))
    nu = _rms_deviation(z, lag)
    nu_at = nu * (at_m / (lag * res)) ** hurst  # self-affine: nu(L) ~ L^H
    return target / nu_at if nu_at > 0 else 0.0


def _regolith(
    rng: np.random.Generator, shape: tuple[int, int], res: float, p: SitePreset
) -> tuple[np.ndarray, np.ndarray]:
    """(regolith surface, its part damped inside ponds).

    The surface is fBm scaled to ``regolith_rms_m`` at a 1 m lag plus a gravel band
    (H = 0.4, wavelengths below ~0.3 m) scaled to ``gravel_rms_m`` at a 5 cm lag.
    """
    full, high = _fbm(rng, shape, res, p.hurst, split_m=1.0)
    _, gravel = _fbm(rng, shape, res, _GRAVEL_HURST, split_m=0.3)
    s1 = _scale_to(full, res, p.hurst, p.regolith_rms_m, 1.0)
    s2 = _scale_to(gravel, res, _GRAVEL_HURST, p.gravel_rms_m, 0.05)
    fine = high * s1 + gravel * s2
    return full * s1 + gravel * s2, fine


_COBBLE_NEIGHBOURS = 8  # centres searched for a cell's nearest Voronoi edge


def cobble_field(
    rng: np.random.Generator,
    shape: tuple[int, int],
    res: float,
    x0: float,
    y0: float,
    size_m: float,
    relief_m: float,
    relief_sigma: float,
) -> tuple[np.ndarray, int]:
    """A pavement of touching domed cobbles over the grid, and the number of cobbles.

    Centres are Poisson, one per ``size_m``^2 on average, over the grid and a margin of two
    spacings; each cobble's height ``H_i = relief_m * lognormal(0, relief_sigma)``. The
    heights are :func:`cobble_heights`."""
    h, w = shape
    margin = 2.0 * size_m
    lo_x, hi_x = x0 - margin, x0 + (w - 1) * res + margin
    lo_y, hi_y = y0 - margin, y0 + (h - 1) * res + margin
    n = max(int(rng.poisson((hi_x - lo_x) * (hi_y - lo_y) / size_m**2)), _COBBLE_NEIGHBOURS)
    centres = np.column_stack([rng.uniform(lo_x, hi_x, n), rng.uniform(lo_y, hi_y, n)])
    tops = relief_m * np.exp(rng.normal(0.0, relief_sigma, n))
    xs = x0 + np.arange(w) * res
    ys = y0 + np.arange(h) * res
    return cobble_heights(centres, tops, xs, ys, size_m), n


def cobble_heights(
    centres: np.ndarray, tops: np.ndarray, xs: np.ndarray, ys: np.ndarray, size_m: float
) -> np.ndarray:
    """Domes over the Voronoi cells of ``centres`` (N, 2), sampled at the grid ``xs`` x ``ys``.

    A point of centre ``i``'s cell at distance ``e`` from the cell's edge (the nearest
    bisector with another centre, among the nearest ``_COBBLE_NEIGHBOURS``) is at height
    ``tops[i] * s (2 - s)``, ``s = min(e / (size_m / 2), 1)``: 0 on every edge, rising with
    slope ``4 tops[i] / size_m`` and flat from ``size_m / 2`` inwards. Returns (len(ys),
    len(xs))."""
    from scipy.spatial import cKDTree

    pts = np.column_stack([np.tile(xs, ys.size), np.repeat(ys, xs.size)])
    k = min(_COBBLE_NEIGHBOURS, centres.shape[0])
    _, idx = cKDTree(centres).query(pts, k=k, workers=-1)  # each point alone: deterministic
    own = centres[idx[:, 0]]
    d_own = np.sum((pts - own) ** 2, axis=1)
    edge = np.full(pts.shape[0], np.inf)
    for j in range(1, k):
        other = centres[idx[:, j]]
        sep = np.sqrt(np.sum((other - own) ** 2, axis=1))
        d_other = np.sum((pts - other) ** 2, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.where(sep > 0, (d_other - d_own) / (2.0 * sep), np.inf)
        edge = np.minimum(edge, e)
    s = np.minimum(edge / (0.5 * size_m), 1.0)
    return (tops[idx[:, 0]] * s * (2.0 - s)).reshape(ys.size, xs.size)


def _pond_mask(
    rng: np.random.Generator,
    shape: tuple[int, int],
    res: float,
    x: np.ndarray,
    y: np.ndarray,
    p: SitePreset,
    host: tuple[float, float, float],
) -> np.ndarray:
    """Soft (0..1) mask of fine-regolith ponds covering ``smooth_patch_fraction``."""
    white = rng.standard_normal(shape)
    if p.smooth_patch_fraction <= 0:
        return np.zeros(shape)
    f = _gaussian_filtered(white, res, p.smooth_patch_scale_m)
    hx, hy, hd = host
    if hd > 0 and p.host_floor_pond > 0:
        rr = np.hypot(x - hx, y - hy) / (0.5 * hd)
        f = f + p.host_floor_pond * np.exp(-((rr / 0.6) ** 4))
    thr = np.quantile(f, 1.0 - p.smooth_patch_fraction)
    t = np.clip((f - thr) / 0.3 + 0.5, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _craters(
    rng: np.random.Generator,
    ground: np.ndarray,
    res: float,
    x0: float,
    y0: float,
    extent: float,
    p: SitePreset,
) -> tuple[np.ndarray, list[list[float]], tuple[float, float, float]]:
    """Add craters to ``ground`` in place; return the crater layer, the list and host."""
    h, w = ground.shape
    layer = np.zeros_like(ground)
    craters: list[list[float]] = []
    hx, hy = rng.uniform(-1.0, 1.0, size=2) * 0.05 * p.host_crater_diameter_m
    host = (float(hx), float(hy), float(p.host_crater_diameter_m))
    if p.host_crater_diameter_m > 0:
        craters.append(
            [
                host[0],
                host[1],
                p.host_crater_diameter_m,
                p.host_crater_depth_ratio,
                p.host_crater_rim_height_ratio,
            ]
        )
    d_max = min(p.crater_d_max_m, 0.5 * extent)
    if p.crater_density > 0 and d_max > p.crater_d_min_m:
        a = p.crater_sfd_index
        lo, hi = p.crater_d_min_m**-a, d_max**-a
        lam = p.crater_density / 100.0 * extent * extent * (1.0 - (d_max / p.crater_d_min_m) ** -a)
        n = int(rng.poisson(lam))
        diam = (lo - rng.random(n) * (lo - hi)) ** (-1.0 / a)
        cx = rng.uniform(-0.5, 0.5, n) * extent
        cy = rng.uniform(-0.5, 0.5, n) * extent
        dr = rng.uniform(*p.crater_depth_ratio_range, size=n)
        rh = rng.uniform(*p.crater_rim_height_ratio_range, size=n)
        for k in np.argsort(-diam, kind="stable"):
            craters.append([float(cx[k]), float(cy[k]), float(diam[k]), float(dr[k]), float(rh[k])])
    # irregular planforms: radius modulated by harmonics k = 2..5
    amp = rng.uniform(0.0, 1.0, (len(craters), 4)) * (0.06 / np.arange(2, 6))
    phase = rng.uniform(0.0, 2.0 * math.pi, (len(craters), 4))
    for n_c, (cx_, cy_, d_, dr_, rh_) in enumerate(craters):
        reach = _CRATER_CUTOFF * 0.5 * d_ * 1.15
        j0 = max(0, int(math.floor((cx_ - reach - x0) / res)))
        j1 = min(w, int(math.ceil((cx_ + reach - x0) / res)) + 1)
        i0 = max(0, int(math.floor((cy_ - reach - y0) / res)))
        i1 = min(h, int(math.ceil((cy_ + reach - y0) / res)) + 1)
        if j0 >= j1 or i0 >= i1:
            continue
        xs = x0 + np.arange(j0, j1) * res - cx_
        ys = y0 + np.arange(i0, i1) * res - cy_
        r = np.hypot(xs[None, :], ys[:, None])
        phi = np.arctan2(ys[:, None], xs[None, :])
        mod = np.ones_like(r)
        for k in range(4):
            mod += amp[n_c, k] * np.cos((k + 2) * phi + phase[n_c, k])
        layer[i0:i1, j0:j1] += crater_profile(r / mod, d_, dr_, rh_)
    ground += layer
    return layer, craters, host


def _boulder_params(
    rng: np.random.Generator,
    p: SitePreset,
    extent: float,
    res: float,
    pond_at: Any,
) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """(basic (N, 9), number M of detailed boulders, detail (M, _DETAIL_COLS), stack (N,)),
    largest first.

    The detailed boulders (spanning >= 3 cells) are the first M rows of ``basic``; ``stack``
    is 1 for a boulder resting on the surface stamped before it, else 0.
    """
    keep_mean = 1.0 - p.smooth_patch_fraction * (1.0 - p.smooth_patch_boulder_factor)
    area = extent * extent / max(keep_mean, 1e-6)
    if p.boulder_density_gt1m > 0:
        diam = sample_boulder_diameters(
            rng,
            area,
            p.boulder_density_gt1m,
            p.boulder_sfd_index,
            p.boulder_d_min_m,
            p.boulder_d_max_m,
            break_d=p.boulder_sfd_break_m,
            index_small=p.boulder_sfd_index_small,
        )
    else:
        diam = np.zeros(0)
    n = diam.size
    cx = rng.uniform(-0.5, 0.5, n) * extent
    cy = rng.uniform(-0.5, 0.5, n) * extent
    u_keep = rng.random(n)
    b_ratio = rng.uniform(0.5, 1.0, n)
    c_ratio = rng.uniform(0.4, 0.8, n)
    theta = rng.uniform(0.0, math.pi, n)
    burial = rng.uniform(*p.burial_range, size=n)
    pexp = rng.uniform(2.2, 4.0, n)
    keep = u_keep >= (1.0 - p.smooth_patch_boulder_factor) * pond_at(cx, cy)
    if p.landmark_boulder_d_m > 0:
        lm = rng.random(4)
        diam = np.concatenate([[p.landmark_boulder_d_m], diam])
        cx = np.concatenate([[p.landmark_boulder_x_m], cx])
        cy = np.concatenate([[p.landmark_boulder_y_m], cy])
        b_ratio = np.concatenate([[0.7 + 0.2 * lm[0]], b_ratio])
        c_ratio = np.concatenate([[0.55 + 0.15 * lm[1]], c_ratio])
        theta = np.concatenate([[math.pi * lm[2]], theta])
        burial = np.concatenate([[float(np.mean(p.burial_range))], burial])
        pexp = np.concatenate([[2.5 + lm[3]], pexp])
        keep = np.concatenate([[True], keep])
    order = np.flatnonzero(keep)
    order = order[np.argsort(-diam[order], kind="stable")]
    a = 0.5 * diam[order]
    basic = np.empty((order.size, _BASIC_COLS))
    basic[:, 0] = cx[order]
    basic[:, 1] = cy[order]
    basic[:, 2] = a
    basic[:, 3] = a * b_ratio[order]
    basic[:, 4] = a * c_ratio[order]
    basic[:, 5] = np.cos(theta[order])
    basic[:, 6] = np.sin(theta[order])
    d_kept = diam[order]
    if p.embedding_d_m > 0:
        # small particles sit deeper in the fines: visible height shrinks ~ D / embedding_d
        vis = (1.0 - burial[order]) * np.minimum(1.0, d_kept / p.embedding_d_m) ** _EMBED_POWER
    else:
        vis = 1.0 - burial[order]
    basic[:, 7] = 2.0 * vis - 1.0
    basic[:, 8] = pexp[order]

    # detailed shapes for boulders spanning >= 3 cells (sorted first, so a prefix)
    m = int(np.sum(diam[order] >= 3.0 * res))
    detail = np.zeros((m, _DETAIL_COLS))
    n_edge = rng.integers(5, _N_EDGES + 1, size=m)
    rot = rng.uniform(0.0, 2.0 * math.pi, m)
    jit = rng.uniform(-0.25, 0.25, (m, _N_EDGES))
    dist = rng.uniform(0.80, 0.95, (m, _N_EDGES))
    h_amp = rng.uniform(0.0, 1.0, (m, _N_HARM)) * (0.16 / np.arange(2, 2 + _N_HARM) ** 0.7)
    h_phase = rng.uniform(0.0, 2.0 * math.pi, (m, _N_HARM))
    f_dir = rng.uniform(0.0, 2.0 * math.pi, (m, _N_FACETS))
    f_slope = rng.uniform(0.15, 1.1, (m, _N_FACETS))
    f_top = rng.uniform(0.7, 1.05, (m, _N_FACETS))
    for k in range(_N_EDGES):
        ang = rot + (k + jit[:, k]) * 2.0 * math.pi / n_edge
        on = k < n_edge
        detail[:, 3 * k] = np.where(on, np.cos(ang), 0.0)
        detail[:, 3 * k + 1] = np.where(on, np.sin(ang), 0.0)
        detail[:, 3 * k + 2] = np.where(on, 1.0 / dist[:, k], 0.0)
    o = 3 * _N_EDGES
    detail[:, o : o + _N_HARM] = h_amp * np.cos(h_phase)
    detail[:, o + _N_HARM : o + 2 * _N_HARM] = h_amp * np.sin(h_phase)
    o += 2 * _N_HARM
    for k in range(_N_FACETS):
        detail[:, o + 4 * k] = np.cos(f_dir[:, k])
        detail[:, o + 4 * k + 1] = np.sin(f_dir[:, k])
        detail[:, o + 4 * k + 2] = f_slope[:, k]
        detail[:, o + 4 * k + 3] = f_top[:, k]
    if p.boulder_knob_amp > 0:  # drawn last: every earlier draw is unchanged without it
        o += 4 * _N_FACETS
        k_dir = rng.uniform(0.0, 2.0 * math.pi, (m, _N_KNOBS))
        k_mag = rng.uniform(0.5, 2.5, (m, _N_KNOBS))
        k_phase = rng.uniform(0.0, 2.0 * math.pi, (m, _N_KNOBS))
        amp = p.boulder_knob_amp / k_mag / math.sqrt(0.5 * _N_KNOBS)  # red spectrum
        for k in range(_N_KNOBS):
            detail[:, o + 4 * k] = 2.0 * math.pi * k_mag[:, k] * np.cos(k_dir[:, k])
            detail[:, o + 4 * k + 1] = 2.0 * math.pi * k_mag[:, k] * np.sin(k_dir[:, k])
            detail[:, o + 4 * k + 2] = k_phase[:, k]
            detail[:, o + 4 * k + 3] = amp[:, k]
    stack = np.zeros(order.size)
    if p.boulder_stack_fraction > 0:  # drawn after the knobs: off, no draw changes
        stack = (rng.random(order.size) < p.boulder_stack_fraction).astype(np.float64)
    return basic, m, detail, stack


@njit(cache=True)
def _stamp_boulders(ground, surf, label, res, x0, y0, basic, n_detail, detail, stack):
    """Stamp boulders onto ``surf`` (max-combine); ``label`` gets the winning index.

    Boulder ``n`` rests on ``ground`` at its centre, or on ``surf`` as stamped so far (the
    larger boulders) where ``stack[n]`` is nonzero."""
    h, w = ground.shape
    n_edge = _N_EDGES
    n_harm = _N_HARM
    n_fac = _N_FACETS
    for n in range(basic.shape[0]):
        cx = basic[n, 0]
        cy = basic[n, 1]
        a = basic[n, 2]
        b = basic[n, 3]
        c = basic[n, 4]
        ct = basic[n, 5]
        st = basic[n, 6]
        off = basic[n, 7]
        pe = basic[n, 8]
        inv_pe = 1.0 / pe
        det = n < n_detail
        reach = a * (_DETAIL_RMAX if det else 1.0)
        # height of the bed at the centre (bilinear, clamped to the grid)
        bed = surf if stack[n] != 0.0 else ground
        fx = min(max((cx - x0) / res, 0.0), w - 1.0)
        fy = min(max((cy - y0) / res, 0.0), h - 1.0)
        jx = min(int(fx), w - 2) if w > 1 else 0
        iy = min(int(fy), h - 2) if h > 1 else 0
        tx = fx - jx
        ty = fy - iy
        jx1 = min(jx + 1, w - 1)
        iy1 = min(iy + 1, h - 1)
        g0 = (
            bed[iy, jx] * (1.0 - tx) * (1.0 - ty)
            + bed[iy, jx1] * tx * (1.0 - ty)
            + bed[iy1, jx] * (1.0 - tx) * ty
            + bed[iy1, jx1] * tx * ty
        )
        j0 = max(0, int(math.ceil((cx - reach - x0) / res)))
        j1 = min(w - 1, int(math.floor((cx + reach - x0) / res)))
        i0 = max(0, int(math.ceil((cy - reach - y0) / res)))
        i1 = min(h - 1, int(math.floor((cy + reach - y0) / res)))
        for i in range(i0, i1 + 1):
            dy = y0 + i * res - cy
            for j in range(j0, j1 + 1):
                dx = x0 + j * res - cx
                u = (dx * ct + dy * st) / a
                v = (-dx * st + dy * ct) / b
                rho2 = u * u + v * v
                if not det:
                    if rho2 >= 1.0:
                        continue
                    s = math.sqrt(rho2)
                else:
                    if rho2 >= _DETAIL_RMAX * _DETAIL_RMAX:
                        continue
                    # convex-polygon gauge: max over edges of (P . n_k) / h_k
                    s = 0.0
                    for k in range(n_edge):
                        g = (u * detail[n, 3 * k] + v * detail[n, 3 * k + 1]) * detail[n, 3 * k + 2]
                        if g > s:
                            s = g
                    rho = math.sqrt(rho2)
                    if rho > 0.0:
                        c1 = u / rho
                        s1 = v / rho
                        ck = c1 * c1 - s1 * s1  # cos 2phi
                        sk = 2.0 * s1 * c1  # sin 2phi
                        mod = 1.0
                        o = 3 * n_edge
                        for k in range(n_harm):
                            mod += detail[n, o + k] * ck - detail[n, o + n_harm + k] * sk
                            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
                        s = s / mod
                    # bound the outline by a disc (the stamp's reach) instead of its box
                    s = max(s, rho / _DETAIL_RMAX)
                    if s >= 1.0:
                        continue
                prof = (1.0 - s**pe) ** inv_pe
                if det:
                    o = 3 * n_edge + 2 * n_harm
                    for k in range(n_fac):
                        q = detail[n, o + 4 * k + 3] - detail[n, o + 4 * k + 2] * (
                            u * detail[n, o + 4 * k] + v * detail[n, o + 4 * k + 1]
                        )
                        if q < prof:
                            prof = q
                    o += 4 * n_fac
                    for k in range(_N_KNOBS):
                        amp = detail[n, o + 4 * k + 3]
                        if amp != 0.0:
                            prof += amp * math.cos(detail[n, o + 4 * k] * u
                                                   + detail[n, o + 4 * k + 1] * v
                                                   + detail[n, o + 4 * k + 2])  # fmt: skip
                hb = c * (prof + off)
                if hb <= 0.0:
                    continue
                z = g0 + hb
                if z > surf[i, j]:
                    surf[i, j] = z
                    label[i, j] = n


def _tilt_gradient(tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """Surface gradient (dz/dx, dz/dy) of a plane descending towards ``azimuth_deg``."""
    t = math.tan(math.radians(tilt_deg))
    az = math.radians(azimuth_deg)
    return np.array([-t * math.cos(az), -t * math.sin(az)])


@dataclass(frozen=True, eq=False)
class TerrainLayers:
    """The DEM and its components, all (H, W) in metres unless noted.

    ``regolith`` (fBm + gravel, pond-damped), ``craters`` (crater relief), ``cobbles`` (the
    cobble pavement outside the ponds, 0 where off), ``ground = regolith + craters +
    cobbles``, ``boulders`` (height of the boulder surface above ``ground``, 0
    where none), ``label`` (int32 row of ``boulder_params`` of the boulder that forms the
    surface, -1 for regolith), ``pond`` (0..1 pond mask), ``tilt`` (the plane added),
    ``albedo`` (float32 relative normal albedo, ~1, for renderers and hillshades),
    ``boulder_params`` ((N, 9): x, y, a, b, c semi-axes, cos/sin of the rotation, centre
    offset, profile exponent; largest first) and ``dem`` (the result).
    """

    dem: DEM
    regolith: np.ndarray
    craters: np.ndarray
    ground: np.ndarray
    boulders: np.ndarray
    label: np.ndarray
    pond: np.ndarray
    tilt: np.ndarray
    albedo: np.ndarray
    boulder_params: np.ndarray
    cobbles: np.ndarray


def _check_grid(extent_m: Any, resolution_m: Any) -> tuple[int, float]:
    res = _finite("resolution_m", resolution_m)
    ext = _finite("extent_m", extent_m)
    if res <= 0:
        raise ValueError(f"resolution_m must be > 0 (metres per cell), got {res}")
    if res > MAX_RESOLUTION_M:
        raise ValueError(
            f"resolution_m={res} m is coarser than {MAX_RESOLUTION_M} m: such a grid cannot "
            "represent the decimetre boulders that are hazards to a 35 cm lander; use "
            "resolution_m <= 0.1 (0.05 is the default)"
        )
    if ext < 10 * res:
        raise ValueError(
            f"extent_m={ext} m is less than 10 cells of {res} m; use extent_m >= {10 * res:g}"
        )
    n = int(round(ext / res))
    if n > MAX_CELLS_PER_SIDE:
        raise ValueError(
            f"extent_m / resolution_m = {n} cells per side exceeds {MAX_CELLS_PER_SIDE}; "
            "use a smaller extent or a coarser resolution"
        )
    return n, res


def generate_layers(
    site: str | SitePreset,
    seed: int,
    *,
    extent_m: float = 51.2,
    resolution_m: float = 0.05,
    include_tilt: bool = True,
    **overrides: Any,
) -> TerrainLayers:
    """Like :func:`generate` but also return every component layer."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    preset, site_index = _resolve_site(site, overrides)
    n, res = _check_grid(extent_m, resolution_m)
    shape = (n, n)
    extent = n * res
    x0 = y0 = -0.5 * (n - 1) * res
    xs = x0 + np.arange(n) * res
    ys = y0 + np.arange(n) * res
    xg, yg = np.meshgrid(xs, ys)

    master = np.random.default_rng([seed, site_index])
    sub = master.integers(0, 2**63 - 1, size=6)
    rng_reg, rng_pond, rng_crater, rng_boulder, rng_tex, rng_albedo = (
        np.random.default_rng(int(s)) for s in sub
    )

    # 1. regolith, 2. craters (the pond mask needs the host crater position), ponds
    regolith, fine = _regolith(rng_reg, shape, res, preset)
    ground = regolith.copy()
    crater_layer, craters, host = _craters(rng_crater, ground, res, x0, y0, extent, preset)
    pond = _pond_mask(rng_pond, shape, res, xg, yg, preset, host)
    if preset.smooth_patch_fraction > 0:
        damp = _POND_HIGH_DAMP * pond * fine
        regolith -= damp
        ground -= damp
    n_cobbles, cobbles = 0, np.zeros(shape)
    if preset.cobble_relief_m > 0:  # its own stream, drawn last: off, nothing else changes
        rng_cobble = np.random.default_rng(int(master.integers(0, 2**63 - 1)))
        cob, n_cobbles = cobble_field(
            rng_cobble,
            shape,
            res,
            x0,
            y0,
            preset.cobble_size_m,
            preset.cobble_relief_m,
            preset.cobble_relief_sigma,
        )
        cobbles = cob * (1.0 - pond)  # the ponds' fines fill the crevices
        ground += cobbles

    # 3. boulders (+ surface texture)
    def pond_at(px: np.ndarray, py: np.ndarray) -> np.ndarray:
        jj = np.clip(np.rint((px - x0) / res).astype(np.int64), 0, n - 1)
        ii = np.clip(np.rint((py - y0) / res).astype(np.int64), 0, n - 1)
        return pond[ii, jj]

    basic, n_detail, detail, stack = _boulder_params(rng_boulder, preset, extent, res, pond_at)
    surf = ground.copy()
    label = np.full(shape, -1, dtype=np.int32)
    if basic.shape[0]:
        _stamp_boulders(ground, surf, label, res, x0, y0, basic, int(n_detail), detail, stack)
    if preset.boulder_texture_m > 0 and basic.shape[0]:
        _, tex = _fbm(rng_tex, shape, res, 0.6, split_m=0.5)
        nu = _rms_deviation(tex, 1)
        if nu > 0:
            tex *= preset.boulder_texture_m / nu
            on = label >= 0
            surf[on] = np.maximum(surf[on] + tex[on], ground[on])
    boulders = surf - ground

    # 4. tilt plane
    reg_tilt = reg_az = 0.0
    grad = np.zeros(2)
    if include_tilt:
        try:
            from hd_gym.gravity import regional_tilt
        except Exception as exc:  # pragma: no cover - depends on the gravity module
            raise RuntimeError(
                f"cannot import hd_gym.gravity.regional_tilt ({exc}); fix the gravity module "
                "or call generate(..., include_tilt=False)"
            ) from exc
        reg_tilt, reg_az = (float(v) for v in regional_tilt(preset.lat_deg, preset.lon_deg))
        grad = _tilt_gradient(reg_tilt, reg_az) + _tilt_gradient(
            preset.local_slope_deg, preset.local_slope_azimuth_deg
        )
    gnorm = float(np.hypot(grad[0], grad[1]))
    total_tilt = math.degrees(math.atan(gnorm))
    total_az = math.degrees(math.atan2(-grad[1], -grad[0])) % 360.0 if gnorm > 0 else 0.0
    tilt = grad[0] * xg + grad[1] * yg
    elevation = (surf + tilt).astype(np.float32)

    # albedo (does not touch the elevation stream)
    nb = basic.shape[0]
    b_alb = np.exp(rng_albedo.normal(0.0, preset.albedo_boulder_sigma, nb))
    bright = rng_albedo.random(nb) < preset.albedo_bright_fraction
    b_alb = np.where(bright, b_alb * preset.albedo_bright_factor, b_alb).astype(np.float32)
    # unresolved pebbles: per-cell albedo speckle of the fines
    speckle = rng_albedo.normal(0.0, preset.albedo_fines_sigma, shape)
    reg_alb = (preset.albedo_fines * np.exp(speckle)).astype(np.float32)
    albedo = np.where(label >= 0, b_alb[np.maximum(label, 0)], reg_alb) if nb else reg_alb
    if preset.albedo_field_sigma > 0:  # drawn last: off, the albedo above is unchanged
        field = smooth_field(rng_albedo, shape, preset.albedo_field_scale_m / res)
        sig = preset.albedo_field_sigma
        albedo = albedo * np.exp(sig * field - 0.5 * sig * sig)  # mean factor 1

    meta = {
        "version": TERRAIN_VERSION,
        "preset": preset.to_dict(),
        "overrides": sorted(overrides),
        "extent_m": extent,
        "shape": [n, n],
        "include_tilt": bool(include_tilt),
        "gravity_tilt_deg": reg_tilt,
        "gravity_tilt_azimuth_deg": reg_az,
        "local_slope_deg": preset.local_slope_deg if include_tilt else 0.0,
        "local_slope_azimuth_deg": preset.local_slope_azimuth_deg,
        "tilt_gradient": [float(grad[0]), float(grad[1])],
        "n_boulders": int(nb),
        "n_detailed_boulders": int(n_detail),
        "n_craters": len(craters),
        "craters": craters,
        "host_crater_center": [host[0], host[1]],
        "site_index": int(site_index),
    }
    if n_cobbles:
        meta["n_cobbles"] = int(n_cobbles)
    dem = DEM(
        elevation=elevation,
        resolution=res,
        site=preset.name,
        seed=seed,
        lat_deg=preset.lat_deg,
        lon_deg=preset.lon_deg,
        x0=x0,
        y0=y0,
        regional_tilt_deg=total_tilt,
        tilt_azimuth_deg=total_az,
        meta=meta,
    )
    return TerrainLayers(
        dem=dem,
        regolith=regolith,
        craters=crater_layer,
        ground=ground,
        boulders=boulders,
        label=label,
        pond=pond,
        tilt=tilt,
        albedo=albedo.astype(np.float32),
        boulder_params=basic,
        cobbles=cobbles,
    )


def generate(
    site: str | SitePreset,
    seed: int,
    *,
    extent_m: float = 51.2,
    resolution_m: float = 0.05,
    include_tilt: bool = True,
    **overrides: Any,
) -> DEM:
    """Procedural DEM of ``site`` (a name in :data:`SITES` or a :class:`SitePreset`).

    ``extent_m`` is the side of the square DEM (rounded to whole cells of
    ``resolution_m``); ``overrides`` replace preset fields (e.g. ``boulder_sfd_index=2.5``).
    ``include_tilt`` adds the tilt plane (gravity regional tilt + preset local slope);
    without it the surface is flat on average. Same (site, seed, arguments) gives a
    bit-identical elevation. Raises ``ValueError`` for unknown sites, unknown overrides,
    bad preset values and bad grid sizes; ``RuntimeError`` when ``include_tilt`` is set and
    :mod:`hd_gym.gravity` cannot be imported.
    """
    return generate_layers(
        site,
        seed,
        extent_m=extent_m,
        resolution_m=resolution_m,
        include_tilt=include_tilt,
        **overrides,
    ).dem


# --------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------


def dem_to_mesh(dem: DEM, *, stride: int = 1) -> trimesh.Trimesh:
    """Triangle mesh of the DEM: a vertex per (strided) cell at site-frame (x, y, z).

    Two triangles per cell, wound counter-clockwise seen from +z (normals point up);
    triangles touching a NaN cell are dropped and NaN vertices removed. ``process=False``.
    """
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    z = dem.elevation[::stride, ::stride].astype(np.float64)
    h, w = z.shape
    if h < 2 or w < 2:
        raise ValueError(f"stride {stride} leaves a {h}x{w} grid; a mesh needs at least 2x2")
    step = dem.resolution * stride
    xs = dem.x0 + np.arange(w) * step
    ys = dem.y0 + np.arange(h) * step
    xg, yg = np.meshgrid(xs, ys)
    verts = np.column_stack([xg.ravel(), yg.ravel(), z.ravel()])
    idx = np.arange(h * w).reshape(h, w)
    v00 = idx[:-1, :-1].ravel()
    v01 = idx[:-1, 1:].ravel()  # +x
    v10 = idx[1:, :-1].ravel()  # +y
    v11 = idx[1:, 1:].ravel()
    faces = np.concatenate([np.column_stack([v00, v01, v11]), np.column_stack([v00, v11, v10])])
    good = np.isfinite(verts[:, 2])
    if not good.all():
        faces = faces[good[faces].all(axis=1)]
        remap = np.cumsum(good) - 1
        faces = remap[faces]
        verts = verts[good]
    return trimesh.Trimesh(vertices=verts, faces=faces.astype(np.int64), process=False)


def export_mesh(dem: DEM, path: str | Path, *, stride: int = 1) -> Path:
    """Write :func:`dem_to_mesh` to ``path`` (.ply, .glb or .obj by suffix)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".ply", ".glb", ".obj"):
        raise ValueError(f"unsupported mesh suffix {p.suffix!r}; use .ply, .glb or .obj")
    p.parent.mkdir(parents=True, exist_ok=True)
    dem_to_mesh(dem, stride=stride).export(p)
    return p


# --------------------------------------------------------------------------------------
# Hillshade
# --------------------------------------------------------------------------------------


def _cast_shadows(z: np.ndarray, res: float, az: float, el: float) -> np.ndarray:
    """Boolean cast-shadow mask for a sun at azimuth ``az`` / elevation ``el`` (radians).

    The grid is resampled onto axes aligned with the sun direction, where a point is in
    shadow iff ``z - u tan(el)`` is below its running maximum towards the sun.
    """
    h, w = z.shape
    ca, sa = math.cos(az), math.sin(az)
    cx = np.array([0.0, w - 1.0, 0.0, w - 1.0])
    cy = np.array([0.0, 0.0, h - 1.0, h - 1.0])
    cu = cx * ca + cy * sa
    cv = -cx * sa + cy * ca
    u = np.arange(math.floor(cu.min()), math.ceil(cu.max()) + 1.0)
    v = np.arange(math.floor(cv.min()), math.ceil(cv.max()) + 1.0)
    uu, vv = np.meshgrid(u, v)
    xs = uu * ca - vv * sa
    ys = uu * sa + vv * ca
    # edge extension cannot shadow the grid: beyond it z is constant while u grows
    zr = ndimage.map_coordinates(z, [ys, xs], order=1, mode="nearest")
    wv = zr - uu * res * math.tan(el)
    ahead = np.maximum.accumulate(wv[:, ::-1], axis=1)[:, ::-1]
    horizon = np.full_like(wv, -np.inf)
    horizon[:, :-1] = ahead[:, 1:]
    shadow_r = (wv < horizon - 1e-4).astype(np.float32)
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pu = jj * ca + ii * sa - u[0]
    pv = -jj * sa + ii * ca - v[0]
    back = ndimage.map_coordinates(shadow_r, [pv, pu], order=1, mode="nearest")
    return back > 0.5


def hillshade(
    dem: DEM,
    *,
    sun_azimuth_deg: float = 135.0,
    sun_elevation_deg: float = 25.0,
    albedo: float | np.ndarray = 1.0,
    gamma: float = 1.8,
    exposure: float | None = None,
    shadows: bool = True,
    north_up: bool = False,
) -> np.ndarray:
    """Shaded relief (uint8, the DEM's shape) for looking at terrain.

    Lommel-Seeliger-like reflectance ``albedo * mu0 / (mu0 + mu)`` with ``mu = 1`` (nadir
    view), cast shadows traced along the sun direction (azimuth: degrees from +x towards
    +y, direction *towards* the sun), then ``255 * (I / I_ref)^gamma``; ``I_ref`` is the
    99.5th percentile of lit pixels unless ``exposure`` gives it. Rows follow the DEM (row
    0 = southmost) unless ``north_up``. Used by figures, not by the renderer.
    """
    el_deg = _finite("sun_elevation_deg", sun_elevation_deg)
    if not 0.0 < el_deg <= 90.0:
        raise ValueError(f"sun_elevation_deg must be in (0, 90], got {el_deg}")
    az = math.radians(_finite("sun_azimuth_deg", sun_azimuth_deg))
    el = math.radians(el_deg)
    g = _finite("gamma", gamma)
    if g <= 0:
        raise ValueError(f"gamma must be > 0, got {g}")
    z = dem.elevation.astype(np.float64)
    nan = ~np.isfinite(z)
    if nan.all():
        return np.zeros(z.shape, np.uint8)
    if nan.any():
        z = np.where(nan, np.nanmin(z), z)
    res = dem.resolution
    dzdy, dzdx = np.gradient(z, res)
    inv = 1.0 / np.sqrt(dzdx**2 + dzdy**2 + 1.0)
    sx, sy, sz = math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)
    mu0 = np.clip((-dzdx * sx - dzdy * sy + sz) * inv, 0.0, None)
    refl = mu0 / (mu0 + 1.0)  # mu = 1: nadir view, no limb brightening of cliff cells
    alb = np.asarray(albedo, dtype=np.float64)
    if alb.ndim and alb.shape != z.shape:
        raise ValueError(f"albedo must be a scalar or of shape {z.shape}, got {alb.shape}")
    img = alb * refl
    if shadows and el_deg < 90.0:
        img = np.where(_cast_shadows(z, res, az, el), 0.0, img)
    img = np.where(nan, 0.0, img)
    if exposure is None:
        lit = img[img > 0]
        ref = float(np.percentile(lit, 99.5)) if lit.size else 1.0
    else:
        ref = _finite("exposure", exposure)
    ref = ref if ref > 0 else 1.0
    out = 255.0 * np.clip(img / ref, 0.0, 1.0) ** g
    out = np.rint(out).astype(np.uint8)
    return np.flipud(out) if north_up else out

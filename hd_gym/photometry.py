"""Photometry of a dark asteroid: planetary reflectance, exposure, quantisation, noise.

Radiance factor (I/F) of a surface element with unit normal ``n``, direction to the sun
``s`` and to the camera ``v`` (``mu0 = n.s``, ``mu = n.v``):

* Lommel-Seeliger: ``I/F = A * mu0 / (mu0 + mu)`` (single scattering, the classic law
  for dark, low-albedo regolith);
* lunar-Lambert (McEwen 1991): ``I/F = A * (2 L mu0 / (mu0 + mu) + (1 - L) mu0)``.

``A`` is the geometric albedo (Bennu ~0.044) times the scene's per-cell relative albedo.
Pixels facing away from the sun or in cast shadow receive nothing (no atmosphere; light
scattered from neighbouring terrain is neglected at this albedo).

The sensor: ``DN = clip(gain * I/F)`` with an automatic exposure that maps the
``exposure_percentile`` of the lit pixels to ``exposure_target`` DN (like OCAMS'
auto-exposed images), a tone curve ``DN = target * (DN_lin / target)^(1 / gamma)`` that
keeps the target fixed, photon (shot) noise for a ``full_well_e`` detector (Gaussian
limit) with Gaussian read noise, and 8-bit quantisation. ``gamma = 0.5`` was tuned so
that rendered frames match the grey-level statistics of the real OCAMS images in
``docs/realism.jpg`` (mean ~33-38 vs 33-43, median ~23-27 vs 16-22); with a linear
response (``gamma = 1``) the fines between boulders come out about three times too
bright, because the DEM does not resolve the sub-centimetre roughness whose shadows
darken the real regolith. The noise draws come from the caller's generator, so a seed
gives the same image.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit, prange
from scipy import ndimage

REFLECTANCE_MODELS = ("lommel_seeliger", "lunar_lambert")
BENNU_GEOMETRIC_ALBEDO = 0.044


@dataclass(frozen=True)
class Photometry:
    """Reflectance law and sensor settings (defaults tuned against real OCAMS frames)."""

    model: str = "lommel_seeliger"
    albedo: float = BENNU_GEOMETRIC_ALBEDO
    lunar_lambert_l: float = 0.8
    exposure_target: float = 200.0
    exposure_percentile: float = 99.0
    gain: float | None = None  # DN per unit I/F; None = automatic exposure
    gamma: float = 0.5  # tone curve: DN = target (linear / target)^(1 / gamma); see below
    full_well_e: float = 20_000.0
    read_noise_e: float = 25.0
    noise: bool = True
    psf_sigma_px: float = 0.0  # Gaussian PSF (optics + detector), standard deviation in px
    bias_dn: float = 0.0  # dark floor (offset and scattered light) added before the noise

    def __post_init__(self) -> None:
        if self.model not in REFLECTANCE_MODELS:
            raise ValueError(
                f"unknown reflectance model {self.model!r}; choose {', '.join(REFLECTANCE_MODELS)}"
            )
        for name in ("albedo", "exposure_target", "gamma", "full_well_e"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        if not 0.0 <= self.lunar_lambert_l <= 1.0:
            raise ValueError(f"lunar_lambert_l must be in [0, 1], got {self.lunar_lambert_l}")
        if not 50.0 <= self.exposure_percentile <= 100.0:
            raise ValueError(
                f"exposure_percentile must be in [50, 100], got {self.exposure_percentile}"
            )
        if self.gain is not None and not (math.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"gain must be positive (DN per unit I/F) or None, got {self.gain}")
        for name in ("psf_sigma_px", "bias_dn"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0 and finite, got {v}")
        if self.read_noise_e < 0:
            raise ValueError(f"read_noise_e must be >= 0, got {self.read_noise_e}")

    def to_dict(self) -> dict:
        """JSON-friendly form."""
        return asdict(self)


def radiance_factor(
    normals: np.ndarray,
    to_sun: np.ndarray,
    to_camera: np.ndarray,
    albedo: np.ndarray,
    phot: Photometry,
) -> np.ndarray:
    """I/F per pixel from unit normals (..., 3), unit directions and relative albedo (...).

    ``to_sun`` is a (3,) vector; ``to_camera`` (..., 3) or (3,). Zero where ``mu0 <= 0``.
    """
    mu0 = np.einsum("...k,k->...", normals, to_sun)
    mu = np.clip(np.sum(normals * to_camera, axis=-1), 0.0, 1.0)
    mu0 = np.clip(mu0, 0.0, 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ls = np.where(mu0 + mu > 0, mu0 / (mu0 + mu), 0.0)
    if phot.model == "lunar_lambert":
        ls = 2.0 * phot.lunar_lambert_l * ls + (1.0 - phot.lunar_lambert_l) * mu0
    return (phot.albedo * albedo * ls).astype(np.float32)


@njit(fastmath=True, cache=True, inline="always")
def _law(mu0, mu, lunar, ll):  # pragma: no cover - compiled
    """The reflectance law of :func:`radiance_factor` for one lit facet (mu0 > 0)."""
    ls = mu0 / (mu0 + mu)
    if lunar:
        ls = 2.0 * ll * ls + (1.0 - ll) * mu0
    return ls


@njit(parallel=True, fastmath=True, cache=True)
def _shade(normals, points, cam_pos, s, albedo_map, x0, y0, res, lit, lunar, ll, a_geo,
           out):  # pragma: no cover - compiled  # fmt: skip
    rows, cols = lit.shape
    h, w = albedo_map.shape
    for v in prange(rows):
        for u in range(cols):
            if not lit[v, u]:
                out[v, u] = 0.0
                continue
            nx, ny, nz = normals[v, u, 0], normals[v, u, 1], normals[v, u, 2]
            mu0 = nx * s[0] + ny * s[1] + nz * s[2]
            if mu0 <= 0.0:
                out[v, u] = 0.0
                continue
            mu0 = min(mu0, 1.0)
            dx = cam_pos[0] - points[v, u, 0]
            dy = cam_pos[1] - points[v, u, 1]
            dz = cam_pos[2] - points[v, u, 2]
            mu = (nx * dx + ny * dy + nz * dz) / np.sqrt(dx * dx + dy * dy + dz * dz)
            mu = min(max(mu, 0.0), 1.0)
            ls = _law(mu0, mu, lunar, ll)
            j = int(np.rint((points[v, u, 0] - x0) / res))
            i = int(np.rint((points[v, u, 1] - y0) / res))
            alb = albedo_map[i, j] if (0 <= i < h and 0 <= j < w) else 1.0
            out[v, u] = a_geo * alb * ls


def shade(
    normals: np.ndarray,
    points: np.ndarray,
    camera_position: np.ndarray,
    to_sun: np.ndarray,
    albedo_map: np.ndarray,
    grid: tuple[float, float, float],
    lit: np.ndarray,
    phot: Photometry,
) -> np.ndarray:
    """I/F of lit pixels (0 elsewhere) in one compiled pass; same law as :func:`radiance_factor`.

    ``albedo_map`` is sampled at each point's nearest cell of ``grid = (x0, y0, resolution)``
    (1 off the grid).
    """
    out = np.empty(lit.shape, np.float32)
    x0, y0, res = grid
    _shade(np.ascontiguousarray(normals, np.float64), np.ascontiguousarray(points, np.float64),
           np.asarray(camera_position, np.float64), np.asarray(to_sun, np.float64),
           np.ascontiguousarray(albedo_map, np.float32), float(x0), float(y0), float(res),
           np.ascontiguousarray(lit), phot.model == "lunar_lambert",
           float(phot.lunar_lambert_l), float(phot.albedo), out)  # fmt: skip
    return out


def exposure_gain(iof: np.ndarray, lit: np.ndarray, phot: Photometry) -> float:
    """DN per unit I/F: ``phot.gain``, or the automatic exposure that maps the
    ``exposure_percentile`` of the lit pixels to ``exposure_target``."""
    if phot.gain is not None:
        return phot.gain
    lit_values = iof[lit & np.isfinite(iof) & (iof > 0)]
    if not lit_values.size:
        return 1.0
    # a fixed stride subsample keeps the percentile exact enough and deterministic
    sample = lit_values[:: max(1, lit_values.size // 65_536)]
    return phot.exposure_target / float(np.percentile(sample, phot.exposure_percentile))


def expose(
    iof: np.ndarray, lit: np.ndarray, phot: Photometry, rng: np.random.Generator | None
) -> tuple[np.ndarray, float]:
    """8-bit image from I/F (NaN/0 for sky and shadow); returns (image, gain used)."""
    gain = exposure_gain(iof, lit, phot)
    dn = np.nan_to_num(iof, nan=0.0) * gain
    if phot.psf_sigma_px > 0:  # the optics blur radiance, before the detector's response
        dn = ndimage.gaussian_filter(dn.astype(np.float32), phot.psf_sigma_px, mode="nearest")
    if phot.gamma != 1.0:  # tone curve about the exposure target (which stays fixed)
        ref = phot.exposure_target
        dn = ref * (np.clip(dn, 0, None) / ref) ** (1.0 / phot.gamma)
    if phot.bias_dn > 0:
        dn = dn + np.float32(phot.bias_dn)
    dn = _detector_noise(dn, phot, rng, ceiling=255.0)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8), float(gain)


def _detector_noise(dn: np.ndarray, phot: Photometry, rng: np.random.Generator | None,
                    ceiling: float | None) -> np.ndarray:  # fmt: skip
    """``dn`` with shot noise (Gaussian limit of the Poisson law: hundreds of electrons per DN
    step) and read noise, drawn together (variance = electrons + read_noise^2), the signal
    clipped to [0, ``ceiling``] first; unchanged without ``phot.noise`` or ``rng``."""
    if not (phot.noise and rng is not None):
        return dn
    e_per_dn = phot.full_well_e / 255.0
    electrons = np.clip(dn, 0, ceiling) * e_per_dn
    sigma = np.sqrt(electrons + phot.read_noise_e**2)
    return (electrons + sigma * rng.standard_normal(dn.shape, dtype=np.float32)) / e_per_dn


def expose_linear(
    iof: np.ndarray, lit: np.ndarray, phot: Photometry, rng: np.random.Generator | None
) -> np.ndarray:
    """Float DN of a linear detector, before any tone curve and quantisation.

    The gain, PSF and dark floor of :func:`expose`, then shot and read noise on the linear
    signal (unclipped above 255: a later :class:`ResponseCurve` decides the range);
    ``phot.gamma`` is not applied. NaN where ``iof`` is NaN (no surface in the pixel)."""
    dn = np.nan_to_num(iof, nan=0.0).astype(np.float32) * np.float32(exposure_gain(iof, lit, phot))
    if phot.psf_sigma_px > 0:
        dn = ndimage.gaussian_filter(dn, phot.psf_sigma_px, mode="nearest")
    dn = _detector_noise(dn + np.float32(phot.bias_dn), phot, rng, ceiling=None)
    return np.where(np.isfinite(iof), dn, np.float32(np.nan))


@dataclass(frozen=True)
class ResponseCurve:
    """A monotone tone curve, piecewise linear between knots: linear DN -> output DN."""

    x: tuple[float, ...]
    y: tuple[float, ...]

    def __post_init__(self) -> None:
        x, y = np.asarray(self.x, float), np.asarray(self.y, float)
        if x.ndim != 1 or x.shape != y.shape or len(x) < 2:
            raise ValueError("a response curve needs two or more (x, y) knots of equal count")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError("response curve knots must be finite")
        if np.any(np.diff(x) <= 0) or np.any(np.diff(y) < 0):
            raise ValueError("a response curve must have increasing x and non-decreasing y")

    def __call__(self, dn: np.ndarray) -> np.ndarray:
        """8-bit image: ``dn`` through the curve (flat beyond the end knots), 0 where NaN."""
        finite = np.isfinite(dn)
        out = np.interp(np.where(finite, dn, 0.0), self.x, self.y)
        return np.clip(np.rint(np.where(finite, out, 0.0)), 0, 255).astype(np.uint8)


def matched_response(rendered: list[np.ndarray], target: np.ndarray,
                     levels: int = 2001) -> ResponseCurve:  # fmt: skip
    """The curve that carries the pooled finite values of ``rendered`` onto the grey levels
    of ``target`` (histogram matching): the q-quantile of one maps to the q-quantile of the
    other at ``levels`` equally spaced q, linear between them."""
    if levels < 2:
        raise ValueError(f"levels must be >= 2, got {levels}")
    pool = np.concatenate([np.asarray(r, np.float64)[np.isfinite(r)].ravel() for r in rendered])
    if pool.size < 2 or np.ptp(pool) == 0:
        raise ValueError("the rendered values must hold two or more distinct finite values")
    u = np.linspace(0.0, 1.0, levels)
    x = np.quantile(pool, u)
    y = np.quantile(np.asarray(target, np.float64).ravel(), u)
    keep = np.concatenate([[True], np.diff(x) > 0])  # tied quantiles: keep the first knot
    return ResponseCurve(tuple(x[keep].tolist()), tuple(y[keep].tolist()))


@njit(fastmath=True, cache=True, inline="always")
def _bilinear_wrap(row, off, n, u, v):  # pragma: no cover - compiled
    """Bilinear sample of one packed periodic level (a 1-D ``row``) at cell coords (u, v)."""
    fu = math.floor(u)
    fv = math.floor(v)
    tu = u - fu
    tv = v - fv
    j0 = int(fu) % n
    i0 = int(fv) % n
    j1 = (j0 + 1) % n
    i1 = (i0 + 1) % n
    a = row[off + i0 * n + j0]
    b = row[off + i0 * n + j1]
    e = row[off + i1 * n + j0]
    f = row[off + i1 * n + j1]
    return (a * (1 - tu) + b * tu) * (1 - tv) + (e * (1 - tu) + f * tu) * tv


@njit(fastmath=True, cache=True, inline="always")
def _micro_sample(data, lit, offsets, sizes, cell, px, py, footprint, out4):  # pragma: no cover
    """Trilinear (two mip levels, bilinear in each) sample of the three sun-independent
    channels in ``data`` and the lit fraction ``lit``."""
    nlev = sizes.size
    level = math.log2(max(footprint / cell, 1.0))
    l0 = min(int(level), nlev - 1)
    l1 = min(l0 + 1, nlev - 1)
    t = min(max(level - l0, 0.0), 1.0) if l1 != l0 else 0.0
    for c in range(4):
        out4[c] = 0.0
    for lv, wgt in ((l0, 1.0 - t), (l1, t)):
        if wgt <= 0.0:
            continue
        scale = cell * (1 << lv)
        u = px / scale - 0.5
        v = py / scale - 0.5
        n = sizes[lv]
        off = offsets[lv]
        for c in range(3):
            out4[c] += wgt * _bilinear_wrap(data[c], off, n, u, v)
        out4[3] += wgt * _bilinear_wrap(lit, off, n, u, v)


@njit(parallel=True, fastmath=True, cache=True)
def _shade_micro(normals, points, cam_pos, s, albedo_map, rock, x0, y0, res, lit, lunar, ll,
                 a_geo, fd, fl, fo, fs, fcell, rd, rl, ro, rs, rcell, ox, oy, focal_px,
                 out):  # pragma: no cover - compiled  # fmt: skip
    rows, cols = lit.shape
    h, w = albedo_map.shape
    for v in prange(rows):
        smp = np.empty(4)
        for u in range(cols):
            if not lit[v, u]:
                out[v, u] = 0.0
                continue
            px, py, pz = points[v, u, 0], points[v, u, 1], points[v, u, 2]
            dx, dy, dz = cam_pos[0] - px, cam_pos[1] - py, cam_pos[2] - pz
            dist = np.sqrt(dx * dx + dy * dy + dz * dz)
            gu = (px - x0) / res
            gv = (py - y0) / res
            j = int(np.rint(gu))
            i = int(np.rint(gv))
            on_grid = 0 <= i < h and 0 <= j < w
            is_rock = on_grid and rock[i, j]
            if is_rock:
                _micro_sample(rd, rl, ro, rs, rcell, px + ox, py + oy, dist / focal_px, smp)
            else:
                _micro_sample(fd, fl, fo, fs, fcell, px + ox, py + oy, dist / focal_px, smp)
            nx, ny, nz = normals[v, u, 0], normals[v, u, 1], normals[v, u, 2]
            nzc = max(nz, 0.2)
            tx = nx / nzc - smp[0]
            ty = ny / nzc - smp[1]
            inv = 1.0 / np.sqrt(tx * tx + ty * ty + 1.0)
            mx, my, mz = tx * inv, ty * inv, inv
            mu0 = mx * s[0] + my * s[1] + mz * s[2]
            if mu0 <= 0.0:
                out[v, u] = 0.0
                continue
            mu0 = min(mu0, 1.0)
            mu = (mx * dx + my * dy + mz * dz) / dist
            mu = min(max(mu, 0.0), 1.0)
            ls = _law(mu0, mu, lunar, ll)
            # macro albedo: bilinear between the four cells around the point
            alb = 1.0
            if on_grid:
                jb = min(max(int(math.floor(gu)), 0), w - 2)
                ib = min(max(int(math.floor(gv)), 0), h - 2)
                tu = min(max(gu - jb, 0.0), 1.0)
                tv = min(max(gv - ib, 0.0), 1.0)
                alb = ((albedo_map[ib, jb] * (1 - tu) + albedo_map[ib, jb + 1] * tu) * (1 - tv)
                       + (albedo_map[ib + 1, jb] * (1 - tu) + albedo_map[ib + 1, jb + 1] * tu)
                       * tv)  # fmt: skip
            out[v, u] = a_geo * alb * smp[2] * smp[3] * ls


def _split(pyr) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001 - a microrelief.Pyramid
    """(slope x, slope y, albedo) rows and the lit-fraction row of a pyramid."""
    lit = pyr.lit if pyr.lit is not None else pyr.data[3]
    return np.ascontiguousarray(pyr.data[:3]), np.ascontiguousarray(lit)


def shade_micro(
    normals: np.ndarray,
    points: np.ndarray,
    camera_position: np.ndarray,
    to_sun: np.ndarray,
    albedo_map: np.ndarray,
    rock_map: np.ndarray,
    grid: tuple[float, float, float],
    lit: np.ndarray,
    phot: Photometry,
    pyramids: tuple,
    offset: tuple[float, float],
    focal_px: float,
) -> np.ndarray:
    """I/F with the sub-cell relief of :mod:`hd_gym.microrelief` in the shading.

    ``rock_map`` (bool per DEM cell) picks the rock tile over the fines tile; ``pyramids``
    is ``(fines, rock)`` from :meth:`hd_gym.microrelief.MicroShading.pyramids`; each pixel
    averages the tile over its footprint (distance / ``focal_px``). The macro albedo is
    interpolated bilinearly between DEM cells.
    """
    out = np.empty(lit.shape, np.float32)
    x0, y0, res = grid
    f, r = pyramids
    _shade_micro(np.ascontiguousarray(normals, np.float64),
                 np.ascontiguousarray(points, np.float64),
                 np.asarray(camera_position, np.float64), np.asarray(to_sun, np.float64),
                 np.ascontiguousarray(albedo_map, np.float32),
                 np.ascontiguousarray(rock_map, np.bool_), float(x0), float(y0), float(res),
                 np.ascontiguousarray(lit), phot.model == "lunar_lambert",
                 float(phot.lunar_lambert_l), float(phot.albedo), *_split(f), f.offsets,
                 f.sizes, float(f.cell_m), *_split(r), r.offsets, r.sizes, float(r.cell_m),
                 float(offset[0]), float(offset[1]), float(focal_px), out)  # fmt: skip
    return out

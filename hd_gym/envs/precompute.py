"""Precompute the lean replay store that the replay source serves: ``bennu-hd precompute``.

For every scene (site, terrain seed, sun) and every descent level ``k`` one wide nadir *level
view* is rendered from the altitude of that level (GSD ``gsd_schedule[k]`` at the DEM centre,
the focal length in pixels of the env's camera at ``image_size``), wide enough that every view
centre the env can reach at that level (start jitter + divert budget) plus half a view fits in
it, and clipped to the DEM. BICNet MC dropout sees the level view as the env's views see it:
in view-sized tiles (``image_size``, every ``image_size / 2`` px, one tile the centred view),
blended (:func:`perception.mc.mc_predict_tiled`). Its pyramid pooling makes a pixel's output
depend on the extent of the image around it, so one pass over the whole level view would give
maps that no view of the env gives (mean ``|dP|`` 0.10-0.25 against a view's own pass, 0.06-0.09
tiled; a view shifted by 4 px differs from itself by ~0.09). Then only
what an env step reads is kept, on the *lattice* of one pixel in ``f x f``
(``f = image_size / obs_size``, offset ``o = (image_size // 2) mod f``): the replay source cuts
every view at a crop origin that is a multiple of ``f``, so the observation is a slice of the
level view's block means and every grid-cell centre is a lattice pixel.

Layout of a store directory::

    manifest.json                       format, config, arguments, split, scene list,
                                        completeness
    scenes/<site>-<NNNN>/scene.json     the scene's draw, DEM geometry and level cameras;
                                        written last (the directory is renamed into place)
    scenes/<site>-<NNNN>/arrays.npz     every array of the scene, uncompressed and aligned
                                        so that one memory map serves them all:
        safe_bits, valid_bits           (H, ceil(W / 8)) uint8: the ALHAT truth of the hazard
                                        mode at DEM resolution, bit-packed along rows
                                        (:mod:`hd_gym.envs.truth`)
        coarse_z                        (H / c, W / c) float32 block-mean DEM heights (c =
                                        COARSE_CELLS): where to look for a view centre
        level<k>/obs                    (Q, Q, 4) uint8 observation blocks (image, safety,
                                        entropy, epistemic) of the M x M level view, Q = M / f
        level<k>/points                 (Q, Q, 2) float32 site-frame x, y seen by the lattice
                                        pixels, NaN where none
        level<k>/prob_safe, entropy     (Q, Q) float32 BICNet MC maps at the lattice pixels
        level<k>/mutual_info            (Q, Q) float16 at the lattice pixels
        level<k>/label                  (Q, Q) uint8 per-pixel ALHAT label (1/0/255)
        level<k>/counts                 (Q+1, Q+1, 2) int32 summed-area tables over f x f
                                        blocks of the lit and of the surface-seeing pixels
        level<k>/depth_sum              (Q+1, Q+1) float64 summed-area table of the z-depth
                                        of the surface-seeing pixels (mean depth of a crop:
                                        the live definition of altitude and GSD)

At the env defaults this is about 3.7 MB a scene (the full-resolution store of format 2 held
~52 MB). ``np.load(".../arrays.npz")`` reads a scene for inspection. A scene is written into
``scenes/.tmp-<name>`` and renamed into place, so a scene directory is complete or absent; an
interrupted run resumes with the scenes it lacks. Scene ``i`` of ``site`` draws everything
from ``SeedSequence([seed, crc32(site), i])``, so the same arguments give bit-identical files
with one process, ``--workers N`` or Ray (tested).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import math
import multiprocessing
import os
import shutil
import zlib
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hd_gym.envs import truth
from hd_gym.envs.observation import lattice_observation
from hd_gym.files import json_bytes, npz_aligned_bytes, write_atomic
from hd_gym.looks import look_version_entry

__all__ = [
    "ARRAYS_FILE",
    "FORMAT",
    "LevelCamera",
    "ReplayConfig",
    "SceneDraw",
    "add_parser",
    "checkpoint_sha256",
    "default_checkpoint_path",
    "default_gsd_schedule",
    "draw_scene",
    "level_size",
    "main",
    "precompute",
    "scene_name",
]

FORMAT = "bennu-hd-replay-4"
# settings added after stores of this format were first written, with the value every such
# store was made with: an older manifest that lacks one reads as this
ADDED_SETTINGS: dict[str, Any] = {"look": "legacy"}
# format 3 ran BICNet once over each whole level view, whose context differs from a view's
OLD_FORMATS = ("bennu-hd-replay-1", "bennu-hd-replay-2", "bennu-hd-replay-3")
ARRAYS_FILE = "arrays.npz"
LEVEL_ARRAYS = ("obs", "points", "prob_safe", "entropy", "mutual_info", "label", "counts",
                "depth_sum")  # fmt: skip
EDGE_MARGIN_PX = 4  # extra pixels around the reachable views (rounding)
COARSE_CELLS = 8  # DEM cells per side of a coarse_z block
# torch's CPU results change (in the last bits) with its thread count, so BICNet always runs on
# this many threads: one process, --workers N and Ray then write the same bytes
PERCEPTION_THREADS = 1


def default_gsd_schedule(steps: int) -> tuple[float, ...]:
    """The env's default schedule: ``steps`` GSDs (m/px) geometric from 0.10 down to 0.05."""
    from hd_gym.envs.config import default_gsd_schedule as env_default

    if int(steps) != steps or steps < 1:
        raise ValueError(f"descent_steps must be a positive integer, got {steps}")
    return env_default(int(steps))


def default_checkpoint_path() -> Path:
    """Path of the shipped BICNet checkpoint, found without importing torch."""
    spec = importlib.util.find_spec("perception")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("the perception package is not installed")
    return Path(next(iter(spec.submodule_search_locations))) / "weights" / "bicnet_default.pt"


def checkpoint_sha256(checkpoint: str | os.PathLike[str] | None) -> str:
    """sha256 (hex) of a checkpoint file (None: the shipped default)."""
    p = default_checkpoint_path() if checkpoint is None else Path(checkpoint).expanduser()
    if not p.is_file():
        raise FileNotFoundError(
            f"checkpoint {p}: no such file; pass the path of a checkpoint written by "
            "`bennu-hd train` (or none for the shipped default)"
        )
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _get(config: Any, key: str, default: Any) -> Any:
    if config is None:
        return default
    if isinstance(config, Mapping):
        value = config.get(key, default)
    else:
        value = getattr(config, key, default)
    return default if value is None and default is not None else value


@dataclass(frozen=True)
class ReplayConfig:
    """The env settings that decide a replay store's content (and must match the env's)."""

    image_size: int = 256
    obs_size: int = 64
    grid_size: int = 16
    gsd_schedule: tuple[float, ...] = field(default_factory=lambda: default_gsd_schedule(3))
    hazard_mode: str = "slope_roughness"
    camera: str = "samcam"
    renderer: str = "pyrender"
    look: str = "legacy"
    extent_m: float = 51.2
    resolution_m: float = 0.05
    start_jitter_m: float = 2.0
    divert_budget_m: float = 10.0
    sun_incidence_deg: tuple[float, float] = (30.0, 75.0)
    mc_samples: int = 8
    checkpoint: str | None = None

    def __post_init__(self) -> None:
        if int(self.image_size) != self.image_size or self.image_size < 8:
            raise ValueError(f"image_size must be an integer >= 8, got {self.image_size}")
        if not self.gsd_schedule or not all(math.isfinite(g) and g > 0
                                            for g in self.gsd_schedule):  # fmt: skip
            raise ValueError(f"gsd_schedule must be positive GSDs, got {self.gsd_schedule}")
        if int(self.obs_size) != self.obs_size or not 1 <= self.obs_size <= self.image_size:
            raise ValueError(f"obs_size must be an integer in 1..image_size={self.image_size}, "
                             f"got {self.obs_size}")  # fmt: skip
        if int(self.grid_size) != self.grid_size or not 1 <= self.grid_size <= self.obs_size:
            raise ValueError(f"grid_size must be an integer in 1..obs_size={self.obs_size}, "
                             f"got {self.grid_size}")  # fmt: skip
        if int(self.mc_samples) != self.mc_samples or self.mc_samples < 1:
            raise ValueError(f"mc_samples must be a positive integer, got {self.mc_samples}")
        for name in ("extent_m", "resolution_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("start_jitter_m", "divert_budget_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def from_config(cls, config: Any = None, **overrides: Any) -> ReplayConfig:
        """The replay settings of an env config (a dict or an object with attributes).

        Missing keys take the env defaults; without ``gsd_schedule`` the schedule is the
        default geometric 0.10 -> 0.05 m/px over ``descent_steps`` levels.
        """
        d = cls()
        sched = overrides.pop("gsd_schedule", None) or _get(config, "gsd_schedule", None)
        steps = overrides.pop("descent_steps", None) or _get(config, "descent_steps", None)
        if sched is None:
            sched = default_gsd_schedule(int(steps) if steps else 3)
        elif steps is not None and int(steps) != len(sched):
            raise ValueError(f"gsd_schedule has {len(sched)} levels but descent_steps={steps}")
        vals: dict[str, Any] = {}
        for f in ("image_size", "obs_size", "grid_size", "hazard_mode", "camera", "renderer",
                  "look", "extent_m", "resolution_m", "start_jitter_m", "divert_budget_m",
                  "sun_incidence_deg", "mc_samples", "checkpoint"):  # fmt: skip
            vals[f] = overrides.pop(f) if f in overrides else _get(config, f, getattr(d, f))
        if overrides:
            raise TypeError(f"unknown replay settings {sorted(overrides)}")
        ckpt = vals["checkpoint"]
        return cls(
            image_size=int(vals["image_size"]),
            obs_size=int(vals["obs_size"]),
            grid_size=int(vals["grid_size"]),
            gsd_schedule=tuple(float(g) for g in sched),
            hazard_mode=str(vals["hazard_mode"]),
            camera=str(vals["camera"]).strip().lower(),
            renderer=str(vals["renderer"]),
            look=str(vals["look"]),
            extent_m=float(vals["extent_m"]),
            resolution_m=float(vals["resolution_m"]),
            start_jitter_m=float(vals["start_jitter_m"]),
            divert_budget_m=float(vals["divert_budget_m"]),
            sun_incidence_deg=tuple(float(v) for v in vals["sun_incidence_deg"]),
            mc_samples=int(vals["mc_samples"]),
            checkpoint=None if ckpt is None else str(ckpt),
        )

    @property
    def descent_steps(self) -> int:
        """Number of descent levels D."""
        return len(self.gsd_schedule)

    @property
    def obs_factor(self) -> int | None:
        """``image_size / obs_size`` when it is an integer (else no lean store can be made)."""
        return self.image_size // self.obs_size if self.image_size % self.obs_size == 0 else None

    @property
    def lattice(self) -> tuple[int, int]:
        """(stride f, offset o) of the stored pixels; ValueError when this config has none.

        The view's centre pixel ``image_size // 2`` and every grid-cell centre
        ``(S // G) j + (S // G) // 2`` must be lattice pixels, and ``f`` must divide a cell.
        """
        f = self.obs_factor
        s, g = self.image_size, self.grid_size
        if f is None:
            raise ValueError(f"obs_size={self.obs_size} does not divide image_size={s}: a replay "
                             "store keeps f x f blocks; choose obs_size with image_size / "
                             "obs_size an integer")  # fmt: skip
        o = (s // 2) % f
        cell = s // g if s % g == 0 else 0
        if cell == 0 or cell % f or (cell // 2) % f != o:
            raise ValueError(f"grid_size={g}: the cell centres of a {g} x {g} grid on {s} px "
                             f"are not on the {f}-pixel lattice of the store (offset {o}); "
                             "choose grid_size with image_size / grid_size a multiple of "
                             f"{2 * f}")  # fmt: skip
        return f, o

    @property
    def reach_m(self) -> float:
        """Largest offset of a view centre from the DEM centre along x or y."""
        return self.start_jitter_m + self.divert_budget_m

    def hazard_params(self) -> dict[str, Any]:
        """The ALHAT parameters the store's truth is computed with (for the env's check)."""
        from hd_gym.hazard import HazardParams

        return asdict(HazardParams(resolution=self.resolution_m, mode=self.hazard_mode))

    def store_dict(self, sha256: str, entropy_threshold: float) -> dict[str, Any]:
        """What the manifest records: every setting but the checkpoint path, plus its hash,
        the terrain generator's version and the ALHAT parameters."""
        d = asdict(self)
        d.pop("checkpoint")
        d["gsd_schedule"] = list(self.gsd_schedule)
        d["sun_incidence_deg"] = list(self.sun_incidence_deg)
        d["descent_steps"] = self.descent_steps
        d["checkpoint_sha256"] = sha256
        d["entropy_threshold"] = float(entropy_threshold)
        d["terrain_version"] = _terrain_version()
        d["hazard_params"] = self.hazard_params()
        d.update(look_version_entry(self.look))  # legacy stores keep the settings they had
        return d


def _ceil_to(x: float, step: int) -> int:
    return int(step * math.ceil(x / step - 1e-9))


def level_size(
    cfg: ReplayConfig,
    level: int,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    center_z: float,
    focal_px: float,
) -> int:
    """Side M (px, a multiple of 32 and of the observation factor) of the level view.

    The camera looks straight down from ``gsd * focal_px`` above ``(0, 0, center_z)``; a
    surface point ``(x, y, z)`` appears ``focal_px * x / depth`` px off the image centre, so
    relief nearer the camera spreads outwards. M covers the image of every view centre
    within ``reach_m`` of the DEM centre per axis plus half a view and a margin, but no more
    than the image of the whole DEM; never less than one view. ``x``, ``y``, ``z`` are the
    DEM's cell coordinates and heights (any shape).
    """
    gsd = cfg.gsd_schedule[level]
    height = gsd * focal_px + center_z  # camera z
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = height - z
        off = focal_px * np.maximum(np.abs(x), np.abs(y)) / depth
        ok = np.isfinite(off) & (depth > 0)
        reach = ok & (np.abs(x) <= cfg.reach_m) & (np.abs(y) <= cfg.reach_m)
    dem_half = float(off[ok].max()) if ok.any() else 0.0
    centre_half = float(off[reach].max()) if reach.any() else 0.0
    need = centre_half + cfg.image_size / 2 + EDGE_MARGIN_PX
    half = min(need, dem_half + EDGE_MARGIN_PX)
    step = math.lcm(32, cfg.obs_factor or 1)  # BICNet's stride and whole f x f blocks
    return max(_ceil_to(2 * half, step), _ceil_to(cfg.image_size, step))


def scene_name(site: str, index: int) -> str:
    """Directory name of scene ``index`` of ``site``."""
    return f"{site}-{index:04d}"


@dataclass(frozen=True)
class SceneDraw:
    """Everything drawn for one stored scene."""

    site: str
    index: int
    scene_seed: int
    sun_incidence_deg: float
    sun_azimuth_deg: float
    level_seeds: tuple[int, ...]

    @property
    def name(self) -> str:
        """The scene's directory name."""
        return scene_name(self.site, self.index)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (manifest row)."""
        d = asdict(self)
        d["level_seeds"] = list(self.level_seeds)
        d["name"] = self.name
        return d


def draw_scene(cfg: ReplayConfig, site: str, index: int, seed: int) -> SceneDraw:
    """Scene ``index`` of ``site``: terrain seed, sun and per-level seeds (render + MC)."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(site.encode()), int(index)])
    rng = np.random.default_rng(ss)
    scene_seed = int(rng.integers(0, 2**31 - 1))
    lo, hi = cfg.sun_incidence_deg
    inc = float(rng.uniform(lo, hi))
    az = float(rng.uniform(0.0, 360.0))
    seeds = tuple(int(s) for s in rng.integers(0, 2**31 - 1, cfg.descent_steps))
    return SceneDraw(site, int(index), scene_seed, inc, az, seeds)


@dataclass(frozen=True)
class LevelCamera:
    """The nadir camera of one level view: (M, M) pixels with the env camera's focal length."""

    level: int
    gsd_m: float
    size: int
    focal_px: float
    position: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]  # site-from-camera, rows

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {"level": self.level, "gsd_m": self.gsd_m, "size": self.size,
                "focal_px": self.focal_px, "position": list(self.position),
                "rotation": [list(r) for r in self.rotation]}  # fmt: skip


def coarse_heights(elevation: np.ndarray, cells: int) -> np.ndarray:
    """(ceil(H / c), ceil(W / c)) float32 block means of the finite DEM heights (NaN: none)."""
    z = np.asarray(elevation, np.float64)
    h, w = z.shape
    hc, wc = -(-h // cells), -(-w // cells)
    pad = np.full((hc * cells, wc * cells), np.nan)
    pad[:h, :w] = z
    blocks = pad.reshape(hc, cells, wc, cells)
    ok = np.isfinite(blocks)
    n = ok.sum(axis=(1, 3))
    total = np.where(ok, blocks, 0.0).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan).astype(np.float32)


def _sat(a: np.ndarray, dtype: Any) -> np.ndarray:
    """Summed-area table with a zero first row and column: ``out[i, j] = a[:i, :j].sum()``."""
    out = np.zeros((a.shape[0] + 1, a.shape[1] + 1) + a.shape[2:], dtype)
    out[1:, 1:] = np.cumsum(np.cumsum(a, axis=0, dtype=dtype), axis=1, dtype=dtype)
    return out


def lattice_arrays(
    cfg: ReplayConfig,
    image: np.ndarray,
    prob_safe: np.ndarray,
    entropy: np.ndarray,
    mutual_info: np.ndarray,
    label: np.ndarray,
    points: np.ndarray,
    depth: np.ndarray,
    shadow: np.ndarray,
) -> dict[str, np.ndarray]:
    """The stored arrays of one M x M level view (see the module docstring for each)."""
    f, o = cfg.lattice
    m = image.shape[0]
    if m % f:
        raise ValueError(f"level view side {m} is not a multiple of the lattice stride {f}")
    q = m // f
    pts = np.asarray(points, np.float32)
    seen = np.all(np.isfinite(pts), axis=-1)
    lit = seen & ~np.asarray(shadow, bool)
    zdepth = np.where(seen & np.isfinite(depth), np.asarray(depth, np.float64), 0.0)

    def blocks(a: np.ndarray) -> np.ndarray:
        return a.reshape(q, f, q, f).sum(axis=(1, 3))

    counts = np.stack([blocks(lit.astype(np.int64)), blocks(seen.astype(np.int64))], axis=-1)
    sub = (slice(o, None, f), slice(o, None, f))
    xy = np.where(seen[sub][..., None], pts[sub][..., :2], np.float32(np.nan))
    return {
        "obs": lattice_observation(image, prob_safe, entropy, mutual_info, q),
        "points": np.ascontiguousarray(xy, np.float32),
        "prob_safe": np.ascontiguousarray(np.asarray(prob_safe, np.float32)[sub]),
        "entropy": np.ascontiguousarray(np.asarray(entropy, np.float32)[sub]),
        "mutual_info": np.ascontiguousarray(np.asarray(mutual_info)[sub], np.float16),
        "label": np.ascontiguousarray(np.asarray(label, np.uint8)[sub]),
        "counts": _sat(counts, np.int32),
        "depth_sum": _sat(blocks(zdepth), np.float64),
    }


# ------------------------------------------------------------------------------ rendering

_WORKER: dict[str, Any] = {}  # per process: renderer (a GL context) and model


def _resources(cfg: ReplayConfig) -> tuple[Any, Any]:
    from hd_gym.envs.live import load_model
    from hd_gym.render import make_renderer

    key = f"{cfg.renderer}|{cfg.look}|{cfg.checkpoint}"
    if _WORKER.get("key") != key:
        _WORKER["renderer"] = make_renderer(cfg.renderer, look=cfg.look)
        _WORKER["model"] = load_model(cfg.checkpoint, "cpu")[0]
        _WORKER["key"] = key
    return _WORKER["renderer"], _WORKER["model"]


def _perceive(model: Any, image: np.ndarray, samples: int, seed: int, window: int,
              gsd_m: float, pose: Any = None, sun: Any = None) -> Any:  # fmt: skip
    """BICNet MC dropout in view-sized tiles on PERCEPTION_THREADS torch threads (the caller's
    count restored); ``gsd_m``, ``pose`` and ``sun`` are the image's, for a model conditioned
    on them (every tile shares the frame's camera attitude and sun)."""
    import torch

    from perception.condition import model_input, view_metadata
    from perception.mc import mc_predict_tiled

    image = model_input(model, image, view_metadata(gsd_m, pose, sun))

    threads = torch.get_num_threads()
    torch.set_num_threads(PERCEPTION_THREADS)
    try:
        return mc_predict_tiled(model, image, window, samples=samples, seed=seed, device="cpu")
    finally:
        torch.set_num_threads(threads)


def scene_bytes(cfg: ReplayConfig, draw: SceneDraw) -> tuple[str, bytes, bytes]:
    """Render and perceive one scene: its name, ``arrays.npz`` and ``scene.json`` bytes.

    A worker's unit of work (a process of ``--workers`` or a Ray task); the caller writes.
    """
    from dataclasses import replace

    from hd_gym.camera import get_camera, place_camera
    from hd_gym.scene import Scene, Sun

    renderer, model = _resources(cfg)
    scene = Scene.from_site(draw.site, draw.scene_seed, extent_m=cfg.extent_m,
                            resolution_m=cfg.resolution_m)  # fmt: skip
    hz = scene.hazard(cfg.hazard_mode)
    sun = Sun(draw.sun_incidence_deg, draw.sun_azimuth_deg)
    z0 = float(scene.surface_at(np.zeros(1), np.zeros(1))[0][0])
    base = get_camera(cfg.camera, cfg.image_size)
    dx, dy = scene.dem.xy()
    h, w = hz.safe.shape
    packed: dict[str, np.ndarray] = {
        "safe_bits": truth.pack(hz.safe & hz.valid),
        "valid_bits": truth.pack(hz.valid),
        "coarse_z": coarse_heights(scene.dem.elevation, COARSE_CELLS),
    }
    levels = []
    for k, gsd in enumerate(cfg.gsd_schedule):
        m = level_size(cfg, k, dx, dy, scene.dem.elevation, z0, base.focal_px)
        # same focal length in pixels as the env camera at image_size: the same altitude
        cam_m = replace(base, width=m, height=m,
                        focal_length_mm=base.focal_length_mm * cfg.image_size / m)  # fmt: skip
        pose = place_camera(cam_m, np.array([0.0, 0.0, z0]), gsd_m=float(gsd))
        frame = renderer.render(scene, cam_m, pose, sun, seed=draw.level_seeds[k],
                                modes=(cfg.hazard_mode,))  # fmt: skip
        mc = _perceive(model, frame.image, cfg.mc_samples, draw.level_seeds[k], cfg.image_size,
                       float(gsd), pose, sun)  # fmt: skip
        arrays = lattice_arrays(cfg, frame.image, mc.prob_safe, mc.entropy, mc.mutual_info,
                                frame.label(cfg.hazard_mode), frame.points, frame.depth,
                                frame.shadow)  # fmt: skip
        packed.update({f"level{k}/{name}": a for name, a in arrays.items()})
        lc = LevelCamera(k, float(gsd), m, float(cam_m.focal_px),
                         tuple(float(v) for v in pose.position),
                         tuple(tuple(float(v) for v in row) for row in pose.rotation))  # fmt: skip
        levels.append({**lc.to_dict(), "frame_gsd_m": frame.gsd_m,
                       "imaging_depth_m": frame.imaging_depth_m,
                       "visibility_ratio": frame.visibility_ratio, "gain": frame.gain})  # fmt: skip
    d = scene.dem
    meta = {
        "format": FORMAT,
        **draw.to_dict(),
        "dem": {"x0": d.x0, "y0": d.y0, "resolution": d.resolution, "shape": [h, w]},
        "lattice": {"stride": cfg.lattice[0], "offset": cfg.lattice[1]},
        "coarse_cells": COARSE_CELLS,
        "center_z": z0,
        "safe_fraction": hz.safe_fraction,
        "levels": levels,
    }
    return draw.name, npz_aligned_bytes(packed), json_bytes(meta)


def write_scene(scenes_dir: Path, name: str, arrays: bytes, meta: bytes) -> str:
    """Write one scene into ``scenes/.tmp-<name>`` and rename it into place; returns ``name``."""
    final = Path(scenes_dir) / name
    tmp = Path(scenes_dir) / f".tmp-{name}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write_atomic(tmp / ARRAYS_FILE, arrays)
    write_atomic(tmp / "scene.json", meta)
    if final.exists():  # an incomplete leftover (complete scenes are never redone)
        shutil.rmtree(final)
    os.rename(tmp, final)
    return name


# ------------------------------------------------------------------------------- manifest


def scene_complete(scenes_dir: Path, name: str) -> bool:
    """Whether a scene directory was renamed into place (its scene.json exists)."""
    return (scenes_dir / name / "scene.json").is_file()


def _manifest(arguments: dict, config: dict, draws: list[SceneDraw], done: set[str]) -> dict:
    return {
        "format": FORMAT,
        "terrain_version": _terrain_version(),
        "arguments": arguments,
        "config": config,
        "scene_count": len(draws),
        "complete": all(s.name in done for s in draws),
        "scenes": [{**s.to_dict(), "complete": s.name in done} for s in draws],
    }


def _terrain_version() -> str:
    from hd_gym.terrain import TERRAIN_VERSION

    return TERRAIN_VERSION


def _check_existing(out: Path, arguments: dict, config: dict) -> None:
    path = out / "manifest.json"
    if not path.exists():
        if out.exists() and any(out.iterdir()):
            raise ValueError(f"{out} exists, is not empty and is not a replay store (no "
                             "manifest.json): choose another directory")  # fmt: skip
        return
    try:
        old = json.loads(path.read_text())
        old_args, old_cfg = old["arguments"], old["config"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"unreadable replay manifest {path}: {exc}") from exc
    if old.get("format") != FORMAT:
        raise ValueError(f"{out} holds format {old.get('format')!r}, not {FORMAT!r}: choose "
                         "another directory")  # fmt: skip
    grown = int(arguments.get("scenes_per_site", 0)) - int(old_args.get("scenes_per_site", 0))
    if grown < 0:
        raise ValueError(
            f"{out} holds {old_args.get('scenes_per_site')} scenes per site; this call asks for "
            f"{arguments.get('scenes_per_site')}: a store only grows (use the env's "
            "replay_scenes key to fly fewer of its scenes)"
        )
    for label, new, prev in (("argument", arguments, old_args), ("setting", config, old_cfg)):
        for key in sorted(set(new) | set(prev)):
            if label == "argument" and key == "scenes_per_site":
                continue  # growing: scene i draws from its index alone, so 0..n-1 are unchanged
            # sort_keys: the manifest's dicts (hazard_params) are written with sorted keys
            a, b = (json.dumps(d.get(key, ADDED_SETTINGS.get(key)), sort_keys=True)
                    for d in (new, prev))  # fmt: skip
            if a != b:
                raise ValueError(
                    f"{out} was precomputed with {label} {key}={prev.get(key)!r}; this call has "
                    f"{key}={new.get(key)!r}: use the same arguments to resume, or another "
                    "directory"
                )


def precompute(
    out_dir: str | os.PathLike[str],
    *,
    sites: list[str] | tuple[str, ...] | str | None = None,
    scenes_per_site: int,
    seed: int | None = None,
    split: str | None = None,
    config: Any = None,
    workers: int = 1,
    ray_address: str | None = None,
    progress: bool = True,
) -> Path:
    """Write (or complete) a replay store of ``scenes_per_site`` scenes per site; returns it.

    ``split`` (``train`` / ``validation`` / ``test`` of :mod:`hd_gym.protocol`) gives the sites
    and the seed of a protocol split; ``sites`` and ``seed`` given as well must agree with it.
    ``config`` is the env config (dict or attribute object; missing keys take the env
    defaults, see :class:`ReplayConfig`). Re-running with the same arguments completes a
    partial store and skips complete scenes; a larger ``scenes_per_site`` grows it (its scenes
    are unchanged, since each draws from its index alone); fewer scenes, or other arguments or
    settings, on an existing store raise ValueError. ``workers > 1`` renders whole scenes in
    spawned processes; ``ray_address`` (``"local"`` for a local Ray, or a cluster address)
    runs them as Ray tasks. Either way the files are byte-identical to a single process's.
    """
    from hd_gym import terrain
    from hd_gym.envs.live import load_model

    if split is not None:
        from hd_gym.protocol import get_split

        sp = get_split(split)
        if sites is not None and [
            str(x).strip().lower() for x in (sites.split(",") if isinstance(sites, str) else sites)
        ] != list(sp.sites):
            raise ValueError(f"split {sp.name!r} is the sites {list(sp.sites)}; got sites={sites}"
                             " (leave sites out with a split)")  # fmt: skip
        if seed is not None and int(seed) != sp.seed:
            raise ValueError(f"split {sp.name!r} has seed {sp.seed}; got seed={seed} (leave "
                             "seed out with a split)")  # fmt: skip
        sites, seed = list(sp.sites), sp.seed
    if sites is None or seed is None:
        raise ValueError("give a split, or both sites and seed")
    if isinstance(sites, str):
        sites = [s for s in sites.split(",") if s.strip()]
    site_list = [str(s).strip().lower() for s in sites]
    if not site_list:
        raise ValueError("no sites given")
    for s in site_list:
        if s not in terrain.SITES:
            raise ValueError(f"unknown site {s!r}; choose from {', '.join(terrain.SITES)}")
    if len(set(site_list)) != len(site_list):
        raise ValueError(f"sites repeat: {site_list}")
    if int(scenes_per_site) != scenes_per_site or scenes_per_site < 1:
        raise ValueError(f"scenes_per_site must be a positive integer, got {scenes_per_site}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers}")
    cfg = ReplayConfig.from_config(config)
    cfg.lattice  # noqa: B018 - raises ValueError for a config without a store lattice
    sha = checkpoint_sha256(cfg.checkpoint)
    _, threshold = load_model(cfg.checkpoint, "cpu", look=cfg.look)
    arguments = {"sites": site_list, "scenes_per_site": int(scenes_per_site), "seed": int(seed),
                 "split": None if split is None else str(split).strip().lower()}  # fmt: skip
    stored = cfg.store_dict(sha, threshold)
    out = Path(out_dir)
    _check_existing(out, arguments, stored)
    scenes_dir = out / "scenes"
    scenes_dir.mkdir(parents=True, exist_ok=True)
    for leftover in scenes_dir.glob(".tmp-*"):  # an interrupted scene: redo it
        shutil.rmtree(leftover, ignore_errors=True)
    draws = [draw_scene(cfg, s, i, seed) for s in site_list for i in range(scenes_per_site)]
    done = {d.name for d in draws if scene_complete(scenes_dir, d.name)}
    manifest_path = out / "manifest.json"
    write_atomic(manifest_path, json_bytes(_manifest(arguments, stored, draws, done)))
    todo = [d for d in draws if d.name not in done]
    bar = tqdm(total=len(draws), initial=len(draws) - len(todo), desc="replay scenes",
               unit="scene", disable=not progress)  # fmt: skip

    def finish(result: tuple[str, bytes, bytes]) -> None:
        done.add(write_scene(scenes_dir, *result))
        bar.update()
        if len(done) % 16 == 0:  # the manifest follows the progress (resume needs only files)
            write_atomic(manifest_path, json_bytes(_manifest(arguments, stored, draws, done)))

    try:
        if ray_address is not None and todo:
            _run_ray(cfg, todo, ray_address, finish)
        elif workers == 1 or len(todo) <= 1:
            for d in todo:
                finish(scene_bytes(cfg, d))
        else:
            ctx = multiprocessing.get_context("spawn")
            n = min(workers, len(todo))
            threads = max(1, (os.cpu_count() or 1) // n)  # no oversubscription: it costs 3-14x
            with ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_worker,
                                     initargs=(threads,)) as ex:  # fmt: skip
                futures = [ex.submit(scene_bytes, cfg, d) for d in todo]
                for fut in as_completed(futures):
                    finish(fut.result())
    finally:
        bar.close()
        write_atomic(manifest_path, json_bytes(_manifest(arguments, stored, draws, done)))
    return out


def _init_worker(threads: int) -> None:
    """A worker process's thread counts: torch, numba and OpenMP share the cores evenly."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["NUMBA_NUM_THREADS"] = str(threads)
    import torch

    torch.set_num_threads(threads)
    try:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    except (ImportError, ValueError):
        pass


def _run_ray(cfg: ReplayConfig, todo: list[SceneDraw], address: str, finish: Any) -> None:
    """Render ``todo`` as Ray tasks (``address``: "local" or a cluster); the driver writes."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError(
            "--ray needs Ray, which is not installed: pip install "
            "'bennu-hd[ray]' (or pip install ray)"
        ) from exc
    started = not ray.is_initialized()
    if started:
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 log_to_driver=False)  # fmt: skip
    try:
        task = ray.remote(scene_bytes)
        pending = [task.remote(cfg, d) for d in todo]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            finish(ray.get(ready[0]))
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------------------------ CLI


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``bennu-hd precompute`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "precompute", help="precompute the per-level views of the replay env source",
        description="Render and perceive the level views that BennuHD-v0 with "
        "source='replay' crops; resumes an interrupted store.",
    )  # fmt: skip
    p.add_argument("out", type=Path, help="store directory")
    p.add_argument("--split", default=None, choices=("train", "validation", "test"),
                   help="a split of the benchmark protocol (its sites and seed; "
                   "docs/benchmark.md)")  # fmt: skip
    p.add_argument(
        "--sites",
        default=None,
        help="comma-separated TAG-site presets (default: all four, or the split's)",
    )
    p.add_argument("--scenes", type=int, default=8, help="scenes per site")
    p.add_argument("--seed", type=int, default=None, help="base seed (default 0, or the split's)")
    p.add_argument("--image-size", type=int, default=256, help="env view side S in px")
    p.add_argument("--grid-size", type=int, default=16, help="env action grid G")
    p.add_argument(
        "--obs-size",
        type=int,
        default=64,
        help="env observation side O (observation tables need S / O integer)",
    )
    p.add_argument("--descent-steps", type=int, default=3, help="descent levels D")
    p.add_argument(
        "--hazard-mode", default="slope_roughness", choices=("slope_roughness", "roughness_only")
    )
    p.add_argument("--checkpoint", default=None, help="BICNet checkpoint (default: shipped)")
    p.add_argument("--mc-samples", type=int, default=8, help="MC-dropout passes T")
    p.add_argument("--extent", type=float, default=51.2, help="DEM side in metres")
    p.add_argument("--resolution", type=float, default=0.05, help="metres per DEM cell")
    p.add_argument(
        "--gsd-schedule",
        default=None,
        help="comma-separated GSDs in m/px (default: geometric 0.10 -> 0.05)",
    )
    p.add_argument("--camera", default="samcam", choices=("polycam", "mapcam", "samcam"))
    p.add_argument("--renderer", default="pyrender", choices=("pyrender", "raycast"))
    p.add_argument("--look", default="legacy", choices=("legacy", "ocams"),
                   help="photometry and sub-cell relief (env look)")  # fmt: skip
    p.add_argument("--start-jitter", type=float, default=2.0, help="metres (env start_jitter_m)")
    p.add_argument("--divert-budget", type=float, default=10.0, help="metres (env divert_budget_m)")
    p.add_argument("--sun-incidence", default="30,75", help="low,high degrees")
    p.add_argument("--workers", type=int, default=1, help="local worker processes")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the scenes as Ray tasks: a local Ray, or the cluster at ADDRESS "
                   "(needs the optional extra bennu-hd[ray])")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    """Run ``bennu-hd precompute`` from parsed arguments; prints the store and returns 0."""
    from hd_gym.envs.config import make_config

    config = make_config(
        image_size=args.image_size,
        obs_size=args.obs_size,
        grid_size=args.grid_size,
        descent_steps=args.descent_steps,
        hazard_mode=args.hazard_mode,
        checkpoint=args.checkpoint,
        mc_samples=args.mc_samples,
        extent_m=args.extent,
        resolution_m=args.resolution,
        gsd_schedule=None
        if args.gsd_schedule is None
        else tuple(float(g) for g in args.gsd_schedule.split(",")),
        camera=args.camera,
        renderer=args.renderer,
        look=args.look,
        start_jitter_m=args.start_jitter,
        divert_budget_m=args.divert_budget,
        sun_incidence_deg=tuple(float(v) for v in args.sun_incidence.split(",")),
    )
    import time

    sites, seed = args.sites, args.seed
    if args.split is None:
        sites = "nightingale,kingfisher,osprey,sandpiper" if sites is None else sites
        seed = 0 if seed is None else seed
    t0 = time.perf_counter()
    out = precompute(args.out, sites=sites, scenes_per_site=args.scenes, seed=seed,
                     split=args.split, config=config, workers=args.workers,
                     ray_address=args.ray, progress=not args.no_progress)  # fmt: skip
    took = time.perf_counter() - t0
    m = json.loads((out / "manifest.json").read_text())
    first = json.loads((out / "scenes" / m["scenes"][0]["name"] / "scene.json").read_text())
    sizes = [lv["size"] for lv in first["levels"]]
    size = sum(f.stat().st_size for f in (out / "scenes").glob("*/arrays.npz"))
    print(f"{out}: {m['scene_count']} scenes, complete={m['complete']}, level views of "
          f"{first['name']}: {sizes} px; {size / 2**20 / max(m['scene_count'], 1):.2f} MiB a "
          f"scene; this run {took:.0f} s")  # fmt: skip
    return 0

"""The replay view source: views cut from precomputed per-level views, no perception at run time.

A store written by :func:`hd_gym.envs.precompute.precompute` holds, per scene and descent
level, one wide nadir *level view* (image, BICNet maps, labels, surface points) rendered from
that level's altitude above the DEM centre. :class:`ReplaySource` serves the view at level
``k`` centred on ``center_xy`` as the ``S x S`` crop of the level view around the pixel where
the surface point below ``center_xy`` appears, padded with invalid pixels where the crop leaves
the level view. A scene is one file mapped once; a view's arrays are read-only slices of it
(no copy unless padded), and its observation maps come from the stored phase tables
(:mod:`hd_gym.envs.observation`), so a step reads a few kilobytes.

The approximation (see ``docs/replay.md``): an off-centre crop sees the ground slightly
obliquely, from a camera above the DEM centre rather than above ``center_xy``, and BICNet saw
a larger context than the live view; ``tests/test_replay.py`` measures the agreement.
"""

from __future__ import annotations

import json
import math
import mmap
import os
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hd_gym.envs.observation import (
    LN2,
    OBS_PAD,
    crop_observation,
    crop_window,
    pad_observation,
    table_shape,
)
from hd_gym.envs.precompute import (
    ARRAYS_FILE,
    FORMAT,
    LEVEL_ARRAYS,
    ReplayConfig,
    checkpoint_sha256,
)
from hd_gym.envs.source import EpisodeScene, View
from hd_gym.files import npz_layout

__all__ = ["LN2", "ReplaySource", "ReplayWarning", "crop_window"]

# what a pixel outside the level view holds
PAD = {"image": OBS_PAD[0], "prob_safe": OBS_PAD[1], "entropy": OBS_PAD[2], "mutual_info": 0.0,
       "label": 255, "points": np.nan, "valid": False}  # fmt: skip
CACHE_MB = 256.0  # scenes kept mapped (by file size): switching to one costs nothing
_VIEW_ARRAYS = ("image", "prob_safe", "entropy", "mutual_info", "label", "points", "valid")
# the settings that must equal the store's (the reach may be smaller than the store's)
_MATCH = ("image_size", "descent_steps", "hazard_mode", "camera", "renderer", "extent_m",
          "resolution_m", "mc_samples", "sun_incidence_deg")  # fmt: skip
_CLI_FLAG = {"image_size": "--image-size", "obs_size": "--obs-size",
             "descent_steps": "--descent-steps", "hazard_mode": "--hazard-mode",
             "mc_samples": "--mc-samples",
             "extent_m": "--extent", "resolution_m": "--resolution", "camera": "--camera",
             "renderer": "--renderer", "start_jitter_m": "--start-jitter",
             "divert_budget_m": "--divert-budget"}  # fmt: skip


class ReplayWarning(UserWarning):
    """A stored scene could not be read and is skipped."""


def _dtypes(m: int, factor: int | None) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of each stored array of an M x M level view (``factor``: obs tables)."""
    f32, u8 = np.dtype(np.float32), np.dtype(np.uint8)
    out = {"image": ((m, m), u8), "prob_safe": ((m, m), f32), "entropy": ((m, m), f32),
           "mutual_info": ((m, m), f32), "label": ((m, m), u8), "points": ((m, m, 3), f32),
           "valid": ((m, m), np.dtype(bool)),
           "lit_sum": ((m + 1, m + 1), np.dtype(np.int32))}  # fmt: skip
    if factor is not None:
        out["obs"] = (table_shape(m, factor), u8)
    return out


def _crop(a: dict[str, np.ndarray], r0: int, c0: int, s: int) -> tuple[dict, bool]:
    """The ``s x s`` crop at (r0, c0) of every view array: slices, or padded copies."""
    m = a["image"].shape[0]
    if 0 <= r0 and r0 + s <= m and 0 <= c0 and c0 + s <= m:
        return {n: a[n][r0 : r0 + s, c0 : c0 + s] for n in _VIEW_ARRAYS}, False
    ra, rb, rc, rd = crop_window(r0, s, m)
    ca, cb, cc, cd = crop_window(c0, s, m)
    out = {}
    for n in _VIEW_ARRAYS:
        src = a[n]
        buf = np.full((s, s) + src.shape[2:], PAD[n], src.dtype)
        if ra < rb and ca < cb:
            buf[rc:rd, cc:cd] = src[ra:rb, ca:cb]
        buf.flags.writeable = False
        out[n] = buf
    return out, True


@dataclass(eq=False)
class _Level:
    arrays: dict[str, np.ndarray]
    obs: np.ndarray | None  # phase tables (f, f, Q, Q, 3) uint8, when served
    size: int
    gsd_m: float
    focal_px: float
    position: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]


@dataclass(eq=False)
class _Scene:
    name: str
    meta: dict
    levels: list[_Level]
    safe: np.ndarray
    elevation: np.ndarray
    x0: float
    y0: float
    resolution: float
    center_z: float


def _map(path: Path) -> mmap.mmap:
    """A read-only memory map of the whole file."""
    fd = os.open(path, os.O_RDONLY)
    try:
        return mmap.mmap(fd, 0, access=mmap.ACCESS_READ)
    finally:
        os.close(fd)


class ReplaySource:
    """:class:`~hd_gym.envs.source.ViewSource` over a precomputed store (``bennu-hd precompute``).

    ``config`` is the env config (:func:`hd_gym.envs.config.make_config` dict, or any mapping /
    object with the same keys). FileNotFoundError for a missing store or manifest, ValueError
    for another format, an incomplete store, or settings that differ from the store's. A scene
    whose files do not read is skipped with a :class:`ReplayWarning` and counted in
    :attr:`skipped_scenes` (reasons in :attr:`skipped`). ``view`` arrays are read-only.
    The most recently used scenes stay mapped up to ``cache_mb`` MiB of files (at least
    one), which bounds the resident memory the maps can add. ``rescale=True`` resamples
    (nearest neighbour) each view to the live GSD where the terrain under the view centre is
    higher or lower than under the level camera, instead of a pure crop (slower; copies).
    """

    def __init__(self, directory: str | os.PathLike[str], *, config: Any,
                 cache_mb: float = CACHE_MB, rescale: bool = False) -> None:  # fmt: skip
        self.root = Path(directory)
        self.rescale = bool(rescale)
        self.config = ReplayConfig.from_config(config)
        sites = _sites_of(config)
        self._hint = _precompute_hint(self.root, self.config, sites)
        if not self.root.is_dir():
            raise FileNotFoundError(
                f"replay store {self.root} does not exist: precompute it first with `{self._hint}`"
            )
        mpath = self.root / "manifest.json"
        if not mpath.is_file():
            raise FileNotFoundError(
                f"{self.root} is not a replay store (no manifest.json): precompute one with "
                f"`{self._hint}`"
            )
        try:
            self.manifest: dict = json.loads(mpath.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"unreadable replay manifest {mpath}: {exc}") from exc
        if self.manifest.get("format") != FORMAT:
            raise ValueError(
                f"{self.root} holds format {self.manifest.get('format')!r}, not {FORMAT!r}: "
                f"precompute a new store with `{self._hint}`"
            )
        rows = self.manifest.get("scenes", [])
        if not self.manifest.get("complete"):
            n_done = sum(bool(r.get("complete")) for r in rows)
            raise ValueError(
                f"replay store {self.root} is incomplete ({n_done} of {len(rows)} scenes): "
                "re-run the bennu-hd precompute command that made it (same arguments) to "
                "finish it"
            )
        stored = self.manifest["config"]
        self._check_config(stored, sites)
        self.entropy_threshold = float(stored["entropy_threshold"])
        stored_cfg = ReplayConfig.from_config(stored)
        self._factor = stored_cfg.obs_factor  # the store's observation tables, if any
        #: Whether views carry their observation maps from the store's tables (the env's
        #: obs_size is the store's and divides image_size); else the env area-averages the
        #: view's maps every step (same result, slower).
        self.precomputed_obs = (self._factor is not None and not self.rescale
                                and self.config.obs_size == stored_cfg.obs_size)  # fmt: skip
        self._obs_size = self.config.obs_size
        self._obs_pad = pad_observation(self._factor or 1, OBS_PAD)
        self.skipped: dict[str, str] = {}
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: OrderedDict[str, _Scene] = OrderedDict()
        self._layout: dict[str, tuple[dict, dict[str, tuple[int, tuple, np.dtype]]]] = {}
        self._bytes: dict[str, int] = {}
        self._rows: list[dict] = []
        for row in rows:
            if row["site"] not in sites:
                continue
            reason = self._check_scene(row)
            if reason is None:
                self._rows.append(row)
            else:
                self._skip(row["name"], reason)
        if not self._rows:
            raise ValueError(
                f"replay store {self.root} has no readable scene of the sites {list(sites)}"
                f" ({self.skipped_scenes} skipped): precompute them with `{self._hint}`"
            )
        self._scene: _Scene | None = None
        self._current: dict | None = None
        self.episode: EpisodeScene | None = None

    # ---------------------------------------------------------------- validation

    @property
    def skipped_scenes(self) -> int:
        """How many stored scenes could not be read (and are never served)."""
        return len(self.skipped)

    @property
    def scene_names(self) -> list[str]:
        """The scenes this source draws from."""
        return [r["name"] for r in self._rows]

    def _skip(self, name: str, reason: str) -> None:
        self.skipped[name] = reason
        warnings.warn(f"replay scene {name} in {self.root} skipped: {reason}", ReplayWarning,
                      stacklevel=3)  # fmt: skip

    def _check_config(self, stored: dict, sites: tuple[str, ...]) -> None:
        cfg = self.config
        ours = {k: getattr(cfg, k) for k in _MATCH}
        bad = []
        for key, value in ours.items():
            theirs = stored.get(key)
            if isinstance(value, (tuple, list)):
                same = theirs is not None and len(theirs) == len(value) and all(
                    math.isclose(float(a), float(b), rel_tol=1e-9)
                    for a, b in zip(value, theirs, strict=True))  # fmt: skip
            elif isinstance(value, float):
                same = theirs is not None and math.isclose(value, float(theirs), rel_tol=1e-9)
            else:
                same = value == theirs
            if not same:
                bad.append(f"{key}={theirs!r} in the store but {value!r} in the config")
        theirs = stored.get("gsd_schedule") or []
        if len(theirs) != cfg.descent_steps or not all(
            math.isclose(a, b, rel_tol=1e-9) for a, b in zip(cfg.gsd_schedule, theirs, strict=True)
        ):
            bad.append(f"gsd_schedule={theirs} in the store but {list(cfg.gsd_schedule)} in "
                       "the config")  # fmt: skip
        reach = float(stored["start_jitter_m"]) + float(stored["divert_budget_m"])
        if cfg.reach_m > reach + 1e-9:
            bad.append(f"start_jitter_m + divert_budget_m = {cfg.reach_m} m in the config but "
                       f"the store covers {reach} m")  # fmt: skip
        missing = [s for s in sites if s not in self.manifest["arguments"]["sites"]]
        if missing:
            bad.append(f"sites {missing} are not in the store "
                       f"({self.manifest['arguments']['sites']})")  # fmt: skip
        if not bad:  # hash only when the cheap checks pass
            sha = checkpoint_sha256(cfg.checkpoint)
            if sha != stored.get("checkpoint_sha256"):
                which = "the shipped default" if cfg.checkpoint is None else cfg.checkpoint
                bad.append(f"the store was perceived with another checkpoint than {which} "
                           f"(sha256 {str(stored.get('checkpoint_sha256'))[:12]}... vs "
                           f"{sha[:12]}...)")  # fmt: skip
        if bad:
            raise ValueError(
                f"replay store {self.root} does not match the env config: "
                + "; ".join(bad)
                + f". Precompute a store for this config (`{self._hint}`) or use the "
                "store's settings"
            )

    def _scene_dir(self, name: str) -> Path:
        return self.root / "scenes" / name

    def _check_scene(self, row: dict) -> str | None:
        """None if the scene's file holds every array with the right shape, else the reason.

        Records where each array lies, so mapping the scene later needs no header parsing.
        """
        d = self._scene_dir(row["name"])
        try:
            meta = json.loads((d / "scene.json").read_text())
            layout = npz_layout(d / ARRAYS_FILE)
            h, w = meta["dem"]["shape"]
            want = {"safe": ((h, w), np.dtype(np.uint8)),
                    "elevation": ((h, w), np.dtype(np.float32))}  # fmt: skip
            if len(meta["levels"]) != self.config.descent_steps:
                return f"{len(meta['levels'])} levels, expected {self.config.descent_steps}"
            for k, lv in enumerate(meta["levels"]):
                m = int(lv["size"])
                if m < self.config.image_size:
                    return f"level {k} is {m} px, smaller than a view"
                want.update({f"level{k}/{n}": v for n, v in _dtypes(m, self._factor).items()})
        except (OSError, ValueError, KeyError, TypeError) as exc:
            return f"{type(exc).__name__}: {exc}"
        for name, (shape, dtype) in want.items():
            if name not in layout:
                return f"{ARRAYS_FILE} lacks {name}"
            _, got_shape, got_dtype = layout[name]
            if got_shape != tuple(shape) or got_dtype != dtype:
                return f"{ARRAYS_FILE}: {name} is {got_dtype}{got_shape}, expected {dtype}{shape}"
        self._layout[row["name"]] = (meta, layout)
        self._bytes[row["name"]] = (d / ARRAYS_FILE).stat().st_size
        return None

    # ---------------------------------------------------------------- loading

    def _load(self, row: dict) -> _Scene:
        meta, layout = self._layout[row["name"]]
        mm = _map(self._scene_dir(row["name"]) / ARRAYS_FILE)

        def arr(name: str) -> np.ndarray:
            offset, shape, dtype = layout[name]
            return np.frombuffer(mm, dtype, math.prod(shape), offset).reshape(shape)

        levels = []
        for k, lv in enumerate(meta["levels"]):
            arrays = {n: arr(f"level{k}/{n}") for n in LEVEL_ARRAYS}
            obs = arr(f"level{k}/obs") if self.precomputed_obs else None
            levels.append(_Level(arrays, obs, int(lv["size"]), float(lv["gsd_m"]),
                                 float(lv["focal_px"]), tuple(lv["position"]),
                                 tuple(tuple(r) for r in lv["rotation"])))  # fmt: skip
        dem = meta["dem"]
        return _Scene(row["name"], meta, levels, arr("safe"), arr("elevation"),
                      float(dem["x0"]), float(dem["y0"]), float(dem["resolution"]),
                      float(meta["center_z"]))  # fmt: skip

    def _get(self, row: dict) -> _Scene:
        """The mapped scene of ``row``, from the cache of recently used scenes."""
        name = row["name"]
        sc = self._cache.get(name)
        if sc is not None:
            self._cache.move_to_end(name)
            return sc
        sc = self._load(row)
        self._cache[name] = sc
        total = sum(self._bytes[n] for n in self._cache)
        while len(self._cache) > 1 and total > self.cache_bytes:  # unmap the oldest
            old, _ = self._cache.popitem(last=False)
            total -= self._bytes[old]
        return sc

    @property
    def scene(self) -> _Scene:
        """The current scene's mapped arrays (re-mapped after unpickling)."""
        if self._scene is None:
            if self._current is None:
                raise RuntimeError("no scene yet: call new_scene() first")
            self._scene = self._get(self._current)
        return self._scene

    # ---------------------------------------------------------------- protocol

    def new_scene(self, rng: np.random.Generator) -> EpisodeScene:
        """A stored scene of the configured sites (uniform) and a jittered start point."""
        while True:
            row = self._rows[int(rng.integers(len(self._rows)))]
            try:
                self._scene = self._get(row)
                break
            except (OSError, ValueError, KeyError, TypeError) as exc:
                self._rows.remove(row)
                self._skip(row["name"], f"{type(exc).__name__}: {exc}")
                if not self._rows:
                    raise RuntimeError(
                        f"no readable scene left in replay store {self.root}"
                    ) from exc
        self._current = row
        j = self.config.start_jitter_m
        start = rng.uniform(-j, j, 2) if j > 0 else np.zeros(2)
        self.episode = EpisodeScene(
            site=row["site"], scene_seed=int(row["scene_seed"]),
            sun_incidence_deg=float(row["sun_incidence_deg"]),
            sun_azimuth_deg=float(row["sun_azimuth_deg"]),
            start_xy=np.asarray(start, np.float64), meta={"replay_scene": row["name"]},
        )  # fmt: skip
        return self.episode

    def _height(self, sc: _Scene, x: float, y: float) -> float:
        j = math.floor((x - sc.x0) / sc.resolution + 0.5)
        i = math.floor((y - sc.y0) / sc.resolution + 0.5)
        h, w = sc.elevation.shape
        if 0 <= i < h and 0 <= j < w:
            z = float(sc.elevation[i, j])
            if math.isfinite(z):
                return z
        return sc.center_z

    def view(self, level: int, center_xy: np.ndarray, rng: np.random.Generator) -> View:
        """The ``image_size`` crop of the level view around ``center_xy`` (``rng`` unused)."""
        sc = self.scene
        if not 0 <= level < len(sc.levels):
            raise ValueError(f"level {level} outside the store's 0..{len(sc.levels) - 1}")
        lv = sc.levels[level]
        x, y = float(center_xy[0]), float(center_xy[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"view centre {center_xy!r} is not finite")
        z = self._height(sc, x, y)
        px, py, pz = lv.position
        dx, dy, dz = x - px, y - py, z - pz
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = lv.rotation
        xc = r00 * dx + r10 * dy + r20 * dz  # camera coordinates: R^T (p - position)
        yc = r01 * dx + r11 * dy + r21 * dz
        zc = r02 * dx + r12 * dy + r22 * dz
        s, m = self.config.image_size, lv.size
        c = 0.5 * (m - 1)
        half = 0.5 * (s - 1)
        a = lv.arrays
        u, v = lv.focal_px * xc / zc + c, lv.focal_px * yc / zc + c
        obs = None
        meta = {"replay_scene": sc.name, "crop_off_nadir_deg":
                math.degrees(math.atan2(math.hypot(xc, yc), zc))}  # fmt: skip
        ratio = lv.gsd_m * lv.focal_px / zc  # live GSD over the level view's GSD at the centre
        if self.rescale and abs(ratio - 1.0) * s > 0.5:
            out, win = self._resampled(a, u, v, ratio, s)
            gsd, alt = lv.gsd_m, lv.gsd_m * lv.focal_px
            meta.update(scale=ratio, padded=True)
        else:
            c0 = math.floor(u - half + 0.5)
            r0 = math.floor(v - half + 0.5)
            out, padded = _crop(a, r0, c0, s)
            win, gsd, alt = (r0, c0, s), zc / lv.focal_px, zc
            meta.update(crop_origin_rc=(r0, c0), padded=padded)
            if lv.obs is not None:
                obs = crop_observation(lv.obs, r0, c0, self._obs_size, self._obs_pad)
        r0, c0, w = win
        ls = a["lit_sum"]
        ra, rb = min(max(r0, 0), m), min(max(r0 + w, 0), m)
        ca, cb = min(max(c0, 0), m), min(max(c0 + w, 0), m)
        lit = int(ls[rb, cb]) - int(ls[ra, cb]) - int(ls[rb, ca]) + int(ls[ra, ca])
        return View(
            image=out["image"], prob_safe=out["prob_safe"], entropy=out["entropy"],
            mutual_info=out["mutual_info"], label=out["label"], points=out["points"],
            valid=out["valid"], center_xy=np.array([x, y]), level=int(level),
            gsd_m=gsd, altitude_m=alt, viewing_angle_deg=0.0,
            visibility_ratio=min(lit / (w * w), 1.0), meta=meta, obs=obs,
        )  # fmt: skip

    @staticmethod
    def _resampled(a: dict[str, np.ndarray], u: float, v: float, ratio: float,
                   s: int) -> tuple[dict[str, np.ndarray], tuple[int, int, int]]:  # fmt: skip
        """Nearest-neighbour resampling of the level view to the live GSD around (u, v)."""
        import cv2

        half = 0.5 * (s - 1)
        warp = np.array([[ratio, 0.0, u - ratio * half], [0.0, ratio, v - ratio * half]])
        flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
        out = {}
        for n in _VIEW_ARRAYS:
            src = a[n].view(np.uint8) if n == "valid" else a[n]
            pad = float(PAD[n])
            got = cv2.warpAffine(src, warp, (s, s), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=(pad, pad, pad, pad))  # fmt: skip
            got = got.view(bool) if n == "valid" else got
            got.flags.writeable = False
            out[n] = got
        w = round(s * ratio)
        return out, (math.floor(v - 0.5 * (w - 1) + 0.5), math.floor(u - 0.5 * (w - 1) + 0.5), w)

    def safe_at(self, xy: np.ndarray) -> bool | None:
        """Stored ALHAT truth at the DEM cell nearest ``xy`` (None off the map / invalid)."""
        sc = self.scene
        x, y = float(xy[0]), float(xy[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        j = math.floor((x - sc.x0) / sc.resolution + 0.5)
        i = math.floor((y - sc.y0) / sc.resolution + 0.5)
        h, w = sc.safe.shape
        if not (0 <= i < h and 0 <= j < w):
            return None
        v = int(sc.safe[i, j])
        return None if v == 255 else bool(v)

    def close(self) -> None:
        """Unmap every mapped scene."""
        self._scene = None
        self._cache.clear()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_scene"] = None  # memory maps are re-opened in the new process
        state["_cache"] = OrderedDict()
        return state


def _sites_of(config: Any) -> tuple[str, ...]:
    from hd_gym.envs.config import SITES

    if config is None:
        return SITES
    v = config.get("sites") if isinstance(config, dict) else getattr(config, "sites", None)
    if v is None:
        return SITES
    return (v,) if isinstance(v, str) else tuple(str(s).strip().lower() for s in v)


def _precompute_hint(root: Path, cfg: ReplayConfig, sites: tuple[str, ...]) -> str:
    """The ``bennu-hd precompute`` command line that makes a store for this config."""
    parts = ["bennu-hd precompute", str(root), "--sites", ",".join(sites), "--scenes N"]
    default = ReplayConfig()
    for key, flag in _CLI_FLAG.items():
        if getattr(cfg, key) != getattr(default, key):
            parts += [flag, str(getattr(cfg, key))]
    if cfg.gsd_schedule != ReplayConfig.from_config(None, descent_steps=cfg.descent_steps
                                                    ).gsd_schedule:  # fmt: skip
        parts += ["--gsd-schedule", ",".join(f"{g:g}" for g in cfg.gsd_schedule)]
    if cfg.sun_incidence_deg != default.sun_incidence_deg:
        parts += ["--sun-incidence", ",".join(f"{v:g}" for v in cfg.sun_incidence_deg)]
    if cfg.checkpoint is not None:
        parts += ["--checkpoint", cfg.checkpoint]
    return " ".join(parts)

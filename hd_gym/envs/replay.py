"""The replay view source: views cut from precomputed per-level views, no perception at run time.

A store written by :func:`hd_gym.envs.precompute.precompute` holds, per scene and descent
level, one wide nadir *level view* (image, BICNet maps, labels, surface points) rendered from
that level's altitude above the DEM centre. :class:`ReplaySource` serves the view at level
``k`` centred on ``center_xy`` as the ``S x S`` crop of the level view around the pixel where
the surface point below ``center_xy`` appears, padded with invalid pixels where the crop leaves
the level view. Every array is a memory map; a view's arrays are read-only slices of them (no
copy unless padded), so a step costs microseconds. Only the current scene's files are mapped.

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

from hd_gym.envs.precompute import (
    FORMAT,
    LEVEL_FILES,
    ReplayConfig,
    checkpoint_sha256,
)
from hd_gym.envs.source import EpisodeScene, View

__all__ = ["LN2", "ReplaySource", "ReplayWarning", "crop_window"]

LN2 = math.log(2.0)
# what a pixel outside the level view holds
PAD = {"image": 0, "prob_safe": 0.0, "entropy": LN2, "mutual_info": 0.0, "label": 255,
       "points": np.nan, "valid": False}  # fmt: skip
CACHE_MB = 256.0  # scenes kept mapped (by file size): switching to one costs nothing
_VIEW_ARRAYS = ("image", "prob_safe", "entropy", "mutual_info", "label", "points", "valid")
# the settings that must equal the store's (the reach may be smaller than the store's)
_MATCH = ("image_size", "descent_steps", "hazard_mode", "camera", "renderer", "extent_m",
          "resolution_m", "mc_samples", "sun_incidence_deg")  # fmt: skip
_CLI_FLAG = {"image_size": "--image-size", "descent_steps": "--descent-steps",
             "hazard_mode": "--hazard-mode", "mc_samples": "--mc-samples",
             "extent_m": "--extent", "resolution_m": "--resolution", "camera": "--camera",
             "renderer": "--renderer", "start_jitter_m": "--start-jitter",
             "divert_budget_m": "--divert-budget"}  # fmt: skip


class ReplayWarning(UserWarning):
    """A stored scene could not be read and is skipped."""


def _dtypes(m: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    f32, u8 = np.dtype(np.float32), np.dtype(np.uint8)
    return {"image": ((m, m), u8), "prob_safe": ((m, m), f32), "entropy": ((m, m), f32),
            "mutual_info": ((m, m), f32), "label": ((m, m), u8), "points": ((m, m, 3), f32),
            "valid": ((m, m), np.dtype(bool)),
            "lit_sum": ((m + 1, m + 1), np.dtype(np.int32))}  # fmt: skip


def _check_npy(path: Path, shape: tuple[int, ...], dtype: np.dtype) -> int:
    """The data offset of ``path``; ValueError unless it is a whole C-order .npy of ``shape``
    and ``dtype``."""
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                got_shape, fortran, got_dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                got_shape, fortran, got_dtype = np.lib.format.read_array_header_2_0(fh)
            offset = fh.tell()
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path.name}: unreadable ({exc})") from exc
    if tuple(got_shape) != tuple(shape) or got_dtype != dtype or fortran:
        raise ValueError(f"{path.name}: {got_dtype}{tuple(got_shape)}, expected {dtype}{shape}")
    need = offset + int(np.prod(shape)) * dtype.itemsize
    if path.stat().st_size != need:
        raise ValueError(f"{path.name}: {path.stat().st_size} bytes, expected {need} (truncated)")
    return offset


def crop_window(start: int, size: int, total: int) -> tuple[int, int, int, int]:
    """Source ``[a, b)`` in ``[0, total)`` and destination ``[c, d)`` in ``[0, size)`` of a crop
    of ``size`` starting at ``start`` (possibly negative or past the end); empty if ``a >= b``."""
    a, b = max(start, 0), min(start + size, total)
    return a, b, a - start, b - start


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


@dataclass(frozen=True)
class _Npy:
    """Where an array lives: a .npy file, the data offset, shape and dtype (from its header)."""

    path: Path
    offset: int
    shape: tuple[int, ...]
    dtype: np.dtype

    def map(self) -> np.ndarray:
        """A read-only array over a memory map of the file (what np.load(mmap_mode="r") gives,
        without re-parsing the header)."""
        fd = os.open(self.path, os.O_RDONLY)
        try:
            mm = mmap.mmap(fd, 0, access=mmap.ACCESS_READ)
        finally:
            os.close(fd)
        count = int(np.prod(self.shape))
        return np.frombuffer(mm, self.dtype, count, self.offset).reshape(self.shape)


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
        self.skipped: dict[str, str] = {}
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: OrderedDict[str, _Scene] = OrderedDict()
        self._layout: dict[str, tuple[dict, dict[str, _Npy]]] = {}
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
        """None if every file of the scene is there with the right header, else the reason.

        Records the files' layout, so mapping the scene later needs no header parsing.
        """
        d = self._scene_dir(row["name"])
        try:
            meta = json.loads((d / "scene.json").read_text())
            h, w = meta["dem"]["shape"]
            layout: dict[str, _Npy] = {}
            for name, dt in (("safe", np.uint8), ("elevation", np.float32)):
                path = d / f"{name}.npy"
                layout[name] = _Npy(path, _check_npy(path, (h, w), np.dtype(dt)), (h, w),
                                    np.dtype(dt))  # fmt: skip
            if len(meta["levels"]) != self.config.descent_steps:
                return f"{len(meta['levels'])} levels, expected {self.config.descent_steps}"
            for k, lv in enumerate(meta["levels"]):
                m = int(lv["size"])
                if m < self.config.image_size:
                    return f"level {k} is {m} px, smaller than a view"
                for name, (shape, dt) in _dtypes(m).items():
                    path = d / f"level{k}" / f"{name}.npy"
                    layout[f"{k}/{name}"] = _Npy(path, _check_npy(path, shape, dt), shape, dt)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            return f"{type(exc).__name__}: {exc}"
        self._layout[row["name"]] = (meta, layout)
        self._bytes[row["name"]] = sum(int(np.prod(f.shape)) * f.dtype.itemsize
                                       for f in layout.values())  # fmt: skip
        return None

    # ---------------------------------------------------------------- loading

    def _load(self, row: dict) -> _Scene:
        meta, layout = self._layout[row["name"]]
        levels = []
        for k, lv in enumerate(meta["levels"]):
            arrays = {n: layout[f"{k}/{n}"].map() for n in LEVEL_FILES}
            levels.append(_Level(arrays, int(lv["size"]), float(lv["gsd_m"]),
                                 float(lv["focal_px"]), tuple(lv["position"]),
                                 tuple(tuple(r) for r in lv["rotation"])))  # fmt: skip
        dem = meta["dem"]
        return _Scene(row["name"], meta, levels, layout["safe"].map(),
                      layout["elevation"].map(), float(dem["x0"]), float(dem["y0"]),
                      float(dem["resolution"]), float(meta["center_z"]))  # fmt: skip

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
            visibility_ratio=min(lit / (w * w), 1.0), meta=meta,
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

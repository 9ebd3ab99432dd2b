"""The replay view source: views cut from a lean precomputed store, no perception at run time.

A store written by :func:`hd_gym.envs.precompute.precompute` holds, per scene and descent
level, what an env step reads of one wide nadir *level view* rendered from that level's
altitude above the DEM centre, on the lattice of one pixel in ``f x f``
(``f = image_size / obs_size``): the observation blocks, the surface points, BICNet's maps and
the labels at the lattice pixels, and summed-area tables for the visibility ratio and the mean
depth; per scene the ALHAT truth at DEM resolution, bit-packed. :class:`ReplaySource` serves
the view at level ``k`` centred on ``center_xy`` as the ``S x S`` crop of the level view whose
centre pixel is the lattice pixel that sees the ground nearest ``center_xy``; crop origins are
multiples of ``f``, so the observation is a slice of the stored blocks and every grid-cell
centre is a stored pixel. A scene is one file mapped once; a view's arrays are read-only
slices of it (no copy unless padded).

The approximation (see ``docs/replay.md``): an off-centre crop sees the ground slightly
obliquely, from a camera above the DEM centre rather than above ``center_xy``; BICNet saw a
larger context than the live view; and the view's centre is the lattice pixel nearest the aim
(at most ``f / 2`` px off per axis). ``tests/test_replay.py`` measures the agreement.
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

from hd_gym.envs import truth
from hd_gym.envs.observation import LN2, OBS_PAD, crop_lattice, pad_observation
from hd_gym.envs.precompute import (
    ADDED_SETTINGS,
    ARRAYS_FILE,
    FORMAT,
    LEVEL_ARRAYS,
    OLD_FORMATS,
    ReplayConfig,
    _get,
    checkpoint_sha256,
)
from hd_gym.envs.source import EpisodeScene, View
from hd_gym.files import npz_layout
from hd_gym.looks import LOOK_VERSIONS, stale_look_version

__all__ = ["LN2", "ReplaySource", "ReplayWarning"]

# what a lattice entry outside the level view holds
PAD = {"prob_safe": OBS_PAD[1], "entropy": OBS_PAD[2], "mutual_info": 0.0, "label": 255,
       "points": np.nan}  # fmt: skip
CACHE_MB = 256.0  # scenes kept mapped (by file size): switching to one costs nothing
_SEARCH = 4  # half-width (lattice entries) of the window searched for a view centre
# the settings that must equal the store's (the reach may be smaller than the store's)
_MATCH = ("image_size", "obs_size", "grid_size", "descent_steps", "hazard_mode", "camera",
          "renderer", "look", "extent_m", "resolution_m", "mc_samples",
          "sun_incidence_deg")  # fmt: skip
_CLI_FLAG = {"image_size": "--image-size", "obs_size": "--obs-size",
             "grid_size": "--grid-size",
             "descent_steps": "--descent-steps", "hazard_mode": "--hazard-mode",
             "mc_samples": "--mc-samples",
             "extent_m": "--extent", "resolution_m": "--resolution", "camera": "--camera",
             "renderer": "--renderer", "look": "--look", "start_jitter_m": "--start-jitter",
             "divert_budget_m": "--divert-budget"}  # fmt: skip


class ReplayWarning(UserWarning):
    """A stored scene could not be read and is skipped."""


def _dtypes(q: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of each stored array of a level view of Q x Q lattice entries."""
    f32, u8 = np.dtype(np.float32), np.dtype(np.uint8)
    return {"obs": ((q, q, 4), u8), "points": ((q, q, 2), f32), "prob_safe": ((q, q), f32),
            "entropy": ((q, q), f32), "mutual_info": ((q, q), np.dtype(np.float16)),
            "label": ((q, q), u8), "counts": ((q + 1, q + 1, 2), np.dtype(np.int32)),
            "depth_sum": ((q + 1, q + 1), np.dtype(np.float64))}  # fmt: skip


def _box(sat: np.ndarray, i0: int, j0: int, n: int) -> np.ndarray:
    """Sum over the entries [i0, i0 + n) x [j0, j0 + n) (clipped) of a summed-area table."""
    q = sat.shape[0] - 1
    ra, rb = min(max(i0, 0), q), min(max(i0 + n, 0), q)
    ca, cb = min(max(j0, 0), q), min(max(j0 + n, 0), q)
    return sat[rb, cb] - sat[ra, cb] - sat[rb, ca] + sat[ra, ca]


@dataclass(eq=False)
class _Level:
    arrays: dict[str, np.ndarray]
    size: int  # M, pixels of the level view
    gsd_m: float
    focal_px: float
    position: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]


@dataclass(eq=False)
class _Scene:
    name: str
    meta: dict
    levels: list[_Level]
    truth: truth.TruthMap
    coarse_z: np.ndarray
    coarse_cells: int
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
    for another format, an incomplete store, or settings that differ from the store's (the
    terrain version, the ALHAT parameters and the checkpoint included). A scene whose file
    does not read is skipped with a :class:`ReplayWarning` and counted in
    :attr:`skipped_scenes` (reasons in :attr:`skipped`). ``view`` arrays are read-only and on
    the store's lattice (``View.stride``, ``View.offset``). The most recently used scenes stay
    mapped up to ``cache_mb`` MiB of files (at least one), which bounds the resident memory the
    maps can add.
    """

    def __init__(self, directory: str | os.PathLike[str], *, config: Any,
                 cache_mb: float = CACHE_MB) -> None:  # fmt: skip
        self.root = Path(directory)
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
            old = self.manifest.get("format") in OLD_FORMATS
            raise ValueError(
                f"{self.root} holds format {self.manifest.get('format')!r}, not {FORMAT!r}"
                + (" (an older, full-resolution store)" if old else "")
                + f": precompute a new store with `{self._hint}`"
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
        self.stride, self.offset = self.config.lattice
        self._obs_pad = pad_observation(self.stride)
        self.skipped: dict[str, str] = {}
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: OrderedDict[str, _Scene] = OrderedDict()
        self._layout: dict[str, tuple[dict, dict[str, tuple[int, tuple, np.dtype]]]] = {}
        self._bytes: dict[str, int] = {}
        self._rows: list[dict] = []
        limit = _get(config, "replay_scenes", None)
        for row in rows:
            if row["site"] not in sites or (limit is not None and int(row["index"]) >= limit):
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
        """The scenes this source draws from, in store order."""
        return [r["name"] for r in self._rows]

    @property
    def scene_rows(self) -> list[dict]:
        """The manifest rows (site, index, terrain seed, sun, name) of :attr:`scene_names`."""
        return [dict(r) for r in self._rows]

    def _skip(self, name: str, reason: str) -> None:
        self.skipped[name] = reason
        warnings.warn(f"replay scene {name} in {self.root} skipped: {reason}", ReplayWarning,
                      stacklevel=3)  # fmt: skip

    def _check_config(self, stored: dict, sites: tuple[str, ...]) -> None:
        cfg = self.config
        ours = {k: getattr(cfg, k) for k in _MATCH}
        bad = []
        for key, value in ours.items():
            theirs = stored.get(key, ADDED_SETTINGS.get(key))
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
        from hd_gym.terrain import TERRAIN_VERSION

        was = stale_look_version(cfg.look, stored)
        if was is not None:
            bad.append(f"look_version={was!r} in the store but {LOOK_VERSIONS[cfg.look]!r} "
                       f"in this code (the {cfg.look!r} look changed)")  # fmt: skip
        if stored.get("terrain_version") != TERRAIN_VERSION:
            bad.append(
                f"terrain_version={stored.get('terrain_version')!r} in the store but "
                f"{TERRAIN_VERSION!r} in this code (the terrain generator changed)"
            )
        if stored.get("hazard_params") != cfg.hazard_params():
            theirs_hp, ours_hp = stored.get("hazard_params") or {}, cfg.hazard_params()
            diff = [f"{k}={theirs_hp.get(k)!r} vs {ours_hp.get(k)!r}"
                    for k in sorted(set(theirs_hp) | set(ours_hp))
                    if theirs_hp.get(k) != ours_hp.get(k)]  # fmt: skip
            bad.append("ALHAT parameters differ (store vs config): " + ", ".join(diff))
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
            cc = int(meta["coarse_cells"])
            wb = -(-w // 8)
            want = {"safe_bits": ((h, wb), np.dtype(np.uint8)),
                    "valid_bits": ((h, wb), np.dtype(np.uint8)),
                    "coarse_z": ((-(-h // cc), -(-w // cc)), np.dtype(np.float32))}  # fmt: skip
            if len(meta["levels"]) != self.config.descent_steps:
                return f"{len(meta['levels'])} levels, expected {self.config.descent_steps}"
            if (meta["lattice"]["stride"], meta["lattice"]["offset"]) != self.config.lattice:
                return f"lattice {meta['lattice']}, expected {self.config.lattice}"
            for k, lv in enumerate(meta["levels"]):
                m = int(lv["size"])
                if m < self.config.image_size or m % self.config.lattice[0]:
                    return f"level {k} is {m} px: smaller than a view or not whole blocks"
                want.update(
                    {f"level{k}/{n}": v for n, v in _dtypes(m // self.config.lattice[0]).items()}
                )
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
            levels.append(_Level(arrays, int(lv["size"]), float(lv["gsd_m"]),
                                 float(lv["focal_px"]), tuple(lv["position"]),
                                 tuple(tuple(r) for r in lv["rotation"])))  # fmt: skip
        dem = meta["dem"]
        w = int(dem["shape"][1])
        tm = truth.TruthMap.packed(
            arr("safe_bits"),
            arr("valid_bits"),
            w,
            float(dem["x0"]),
            float(dem["y0"]),
            float(dem["resolution"]),
        )
        return _Scene(row["name"], meta, levels, tm, arr("coarse_z"), int(meta["coarse_cells"]),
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

    @property
    def truth(self) -> truth.TruthMap:
        """The current scene's ALHAT truth at DEM resolution."""
        return self.scene.truth

    # ---------------------------------------------------------------- protocol

    def _row_of(self, scene: Any) -> dict:
        """The stored row a forced ``scene`` names: a name, an index, or a draw's dict."""
        if isinstance(scene, (int, np.integer)) and not isinstance(scene, bool):
            return self._rows[int(scene) % len(self._rows)]
        name = scene.get("name") if isinstance(scene, dict) else str(scene)
        for r in self._rows:
            if r["name"] == name:
                if isinstance(scene, dict) and "scene_seed" in scene and int(
                        scene["scene_seed"]) != int(r["scene_seed"]):  # fmt: skip
                    raise ValueError(
                        f"scene {name}: terrain seed {scene['scene_seed']} asked "
                        f"for, {r['scene_seed']} stored in {self.root}"
                    )
                return r
        raise ValueError(
            f"scene {name!r} is not in replay store {self.root} (sites "
            f"{sorted({r['site'] for r in self._rows})}); see scene_names"
        )

    def new_scene(self, rng: np.random.Generator, scene: Any = None) -> EpisodeScene:
        """A stored scene of the configured sites (uniform, or the one ``scene`` names: a
        scene name, an index into :attr:`scene_names` or a dict with a ``name``) and a
        jittered start point."""
        while True:
            row = self._row_of(scene) if scene is not None else self._rows[
                int(rng.integers(len(self._rows)))]  # fmt: skip
            try:
                self._scene = self._get(row)
                break
            except (OSError, ValueError, KeyError, TypeError) as exc:
                self._rows.remove(row)
                self._skip(row["name"], f"{type(exc).__name__}: {exc}")
                if not self._rows or scene is not None:
                    raise RuntimeError(
                        f"no readable scene left in replay store {self.root}"
                        if not self._rows
                        else f"replay scene {row['name']} does not read"
                    ) from exc
        self._current = row
        j = self.config.start_jitter_m
        start = rng.uniform(-j, j, 2) if j > 0 else np.zeros(2)
        self.episode = EpisodeScene(
            site=row["site"], scene_seed=int(row["scene_seed"]),
            sun_incidence_deg=float(row["sun_incidence_deg"]),
            sun_azimuth_deg=float(row["sun_azimuth_deg"]),
            start_xy=np.asarray(start, np.float64),
            meta={"replay_scene": row["name"], "scene_index": int(row["index"])},
        )  # fmt: skip
        return self.episode

    def _height(self, sc: _Scene, x: float, y: float) -> float:
        """Block-mean DEM height around (x, y) (the DEM centre's height off the map)."""
        t, c = sc.truth, sc.coarse_cells
        j = math.floor((x - t.x0) / t.resolution + 0.5) // c
        i = math.floor((y - t.y0) / t.resolution + 0.5) // c
        h, w = sc.coarse_z.shape
        if 0 <= i < h and 0 <= j < w:
            z = float(sc.coarse_z[i, j])
            if math.isfinite(z):
                return z
        return sc.center_z

    def _centre_entry(self, lv: _Level, x: float, y: float, guess: tuple[float, float]
                      ) -> tuple[int, int]:  # fmt: skip
        """The lattice entry whose surface point is nearest (x, y), searched around ``guess``
        (fractional entry coordinates) and widened while the best lies on the window's edge."""
        pts = lv.arrays["points"]
        q = pts.shape[0]
        half = _SEARCH
        while True:
            last = max(q - 2 * half - 1, 0)  # a guess off the view: the full window at its edge
            i0 = min(max(int(round(guess[0])) - half, 0), last)
            j0 = min(max(int(round(guess[1])) - half, 0), last)
            i1, j1 = min(i0 + 2 * half + 1, q), min(j0 + 2 * half + 1, q)
            win = pts[i0:i1, j0:j1]
            with np.errstate(invalid="ignore"):
                d = (win[..., 0] - np.float32(x)) ** 2 + (win[..., 1] - np.float32(y)) ** 2
            d = np.where(np.isfinite(d), d, np.inf)
            k = int(np.argmin(d))
            a, b = i0 + k // d.shape[1], j0 + k % d.shape[1]
            edge = (a in (i0, i1 - 1) and 0 < a < q - 1) or (b in (j0, j1 - 1) and 0 < b < q - 1)
            whole = i0 == 0 and j0 == 0 and i1 == q and j1 == q
            if whole or (np.isfinite(d.flat[k]) and not edge):
                return a, b
            half *= 4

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
        f, o = self.stride, self.offset
        s, n = self.config.image_size, self.config.obs_size
        c = 0.5 * (lv.size - 1)
        u, v = lv.focal_px * xc / zc + c, lv.focal_px * yc / zc + c
        a, b = self._centre_entry(lv, x, y, ((v - o) / f, (u - o) / f))
        # the crop whose centre pixel s // 2 is entry (a, b): entries [a - h, a - h + n)
        h = (s // 2 - o) // f
        i0, j0 = a - h, b - h
        arr = lv.arrays
        crop = {k: crop_lattice(arr[k], i0, j0, n, PAD[k]) for k in PAD}
        obs = crop_lattice(arr["obs"], i0, j0, n, self._obs_pad)
        lit, seen = (int(t) for t in _box(arr["counts"], i0, j0, n))
        depth = float(_box(arr["depth_sum"], i0, j0, n))
        mean_depth = depth / seen if seen else math.nan  # the live definition (mean z-depth)
        points = crop["points"]
        valid = np.isfinite(points[..., 0])
        meta = {"replay_scene": sc.name, "crop_origin_rc": (f * i0, f * j0),
                "crop_off_nadir_deg": math.degrees(math.atan2(math.hypot(xc, yc), zc)),
                "padded": not (0 <= i0 and i0 + n <= arr["obs"].shape[0] and 0 <= j0
                               and j0 + n <= arr["obs"].shape[1])}  # fmt: skip
        return View(
            image=obs[..., 0], prob_safe=crop["prob_safe"], entropy=crop["entropy"],
            mutual_info=crop["mutual_info"], label=crop["label"], points=points,
            valid=valid, center_xy=np.array([x, y]), level=int(level),
            gsd_m=mean_depth / lv.focal_px, altitude_m=mean_depth, viewing_angle_deg=0.0,
            visibility_ratio=min(lit / (s * s), 1.0), meta=meta, obs=obs, stride=f, offset=o,
        )  # fmt: skip

    def safe_at(self, xy: np.ndarray) -> bool | None:
        """Stored ALHAT truth at the DEM cell nearest ``xy`` (None off the map / invalid)."""
        return self.scene.truth.safe_at(np.asarray(xy, np.float64).reshape(2))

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

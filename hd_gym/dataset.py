"""Rendered datasets on disk: generation (survey or TAG descent), resume, reading back.

Layout of a dataset directory::

    manifest.json          dataset-level: generator arguments, terrain version, frame list
    frames/NNNNN.png       the rendered image (uint8 grey)
    frames/NNNNN_label.png the label of the dataset's hazard mode (1 safe, 0 unsafe, 255)
    frames/NNNNN_label_<mode>.png   the label of each other hazard mode
    frames/NNNNN.npz       compressed ``depth`` (float32, NaN = no surface) and ``shadow``
    frames/NNNNN.json      the frame's metadata; written last: a frame is complete only
                           when its json (and every other file) exists

Every frame is drawn from its own generator ``np.random.default_rng([seed, index,
attempt])``, so a frame does not depend on any other one: generation can resume after an
interruption, or spread whole scenes over worker processes, and still write byte-identical
files. Frame ``k`` of a survey renders the scene of seed ``seed * 1000 + k //
frames_per_scene``; a TAG descent renders all its frames over the scene ``seed * 1000``.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import warnings
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from hd_gym import camera as cam
from hd_gym import terrain, viz
from hd_gym.files import FileError, json_bytes, npz_bytes, write_atomic
from hd_gym.hazard import MODES
from hd_gym.looks import LOOK_VERSIONS, look_version_entry, stale_look_version
from hd_gym.render import LOOKS, RENDER_VERSION, RENDERERS, Renderer, make_renderer
from hd_gym.scene import Scene, Sun

FORMAT_VERSION = "bennu-hd-dataset-1"
TRAJECTORIES = ("survey", "tag")
TAG_FRAMES = 42
MAX_TRIES = 16
REFERENCE_SIZE = 256  # pixels the GSD ranges below refer to
REFERENCE_EXTENT_M = 51.2  # DEM side the GSD ranges below refer to
SURVEY_GSD_M = (0.05, 0.16)  # at 256 px over the 51.2 m DEM: footprints of 25 % - 80 %
SURVEY_MAX_VIEWING_DEG = 45.0
SURVEY_VIEWING_SIGMA_DEG = 12.0  # half-normal: ~96 % of the frames below 25 degrees
SUN_INCIDENCE_DEG = (20.0, 70.0)
TAG_GSD_M = (0.2, 0.05)  # first and last frame at 256 px over the 51.2 m DEM
TAG_VIEWING_DEG = 7.0
# Preset fields that ``terrain_jitter`` scales per scene (each by its own lognormal factor),
# with the bound each stays below: the amounts of regolith roughness, clasts, craters, ponds,
# boulder texture and mesoscale slope, the statistics in which the TAG sites differ.
JITTERED_FIELDS: tuple[tuple[str, float], ...] = (
    ("regolith_rms_m", math.inf),
    ("gravel_rms_m", math.inf),
    ("boulder_density_gt1m", math.inf),
    ("crater_density", math.inf),
    ("smooth_patch_fraction", 0.9),
    ("boulder_texture_m", math.inf),
    ("local_slope_deg", 45.0),
)


class DatasetFrameError(FileError):
    """A frame file of a dataset is missing or unreadable; ``path`` names it."""

    kind = "dataset frame file"


@dataclass(frozen=True)
class GeneratorConfig:
    """Everything that decides a dataset's files (what the manifest records and checks)."""

    site: str
    frames: int
    seed: int
    size: int = 256
    mode: str = "slope_roughness"
    trajectory: str = "survey"
    camera: str = "mapcam"
    renderer: str = "pyrender"
    frames_per_scene: int = 8
    extent_m: float = 51.2
    resolution_m: float = 0.05
    look: str = "legacy"
    sun_incidence_deg: tuple[float, float] = SUN_INCIDENCE_DEG
    terrain_jitter: float = 0.0

    def __post_init__(self) -> None:
        j = float(self.terrain_jitter)
        if not (math.isfinite(j) and 0.0 <= j <= 1.0):
            raise ValueError(f"terrain_jitter must be in [0, 1] (the sd of the log of each "
                             f"scene's factor; 0 renders the presets), "
                             f"got {self.terrain_jitter}")  # fmt: skip
        object.__setattr__(self, "terrain_jitter", j)
        if self.look not in LOOKS:
            raise ValueError(f"unknown look {self.look!r}; choose one of {', '.join(LOOKS)}")
        lo, hi = (float(v) for v in self.sun_incidence_deg)
        if not 0.0 <= lo <= hi < 90.0:
            raise ValueError(f"sun_incidence_deg must satisfy 0 <= lo <= hi < 90 (the sun above "
                             f"the horizon), got {self.sun_incidence_deg}")  # fmt: skip
        object.__setattr__(self, "sun_incidence_deg", (lo, hi))
        if self.site not in terrain.SITES:
            raise ValueError(
                f"unknown site {self.site!r}; choose one of {', '.join(terrain.SITES)}"
            )
        if self.mode not in MODES:
            raise ValueError(f"unknown hazard mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.trajectory not in TRAJECTORIES:
            raise ValueError(
                f"unknown trajectory {self.trajectory!r}; choose one of {', '.join(TRAJECTORIES)}"
            )
        if self.renderer not in RENDERERS:
            raise ValueError(
                f"unknown renderer {self.renderer!r}; choose one of {', '.join(RENDERERS)}"
            )
        cam.get_camera(self.camera, 8)  # raises for an unknown camera
        for name in ("frames", "frames_per_scene"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if int(self.size) != self.size or self.size < 8:
            raise ValueError(f"size must be an integer >= 8 pixels, got {self.size}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed}")
        for name in ("extent_m", "resolution_m"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be positive, got {v}")

    def to_dict(self, *, complete: bool = False) -> dict[str, Any]:
        """JSON-friendly form (stable key order; tuples as lists, as the manifest reads back).

        ``terrain_jitter`` appears only when it is not 0, so that a dataset of the presets has
        the manifest it had before the setting existed; ``complete`` keeps every setting (to
        compare with a manifest).
        """
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        if not complete and d["terrain_jitter"] == 0.0:
            del d["terrain_jitter"]
        return d

    def terrain_overrides(self, scene_seed: int) -> dict[str, float]:
        """The preset fields the scene of ``scene_seed`` is generated with (empty without
        jitter): each field of :data:`JITTERED_FIELDS` times ``exp(terrain_jitter * z)``,
        ``z`` standard normal, drawn from (seed, site, scene) alone and capped at its bound."""
        if self.terrain_jitter == 0.0:
            return {}
        preset = terrain.SITES[self.site]
        scene = scene_seed - self.seed * 1000
        z = np.random.default_rng([self.seed, _site_key(self.site), scene, 7_000_002]).normal(
            size=len(JITTERED_FIELDS)
        )
        return {name: float(min(getattr(preset, name) * math.exp(self.terrain_jitter * zi), cap))
                for (name, cap), zi in zip(JITTERED_FIELDS, z, strict=True)}  # fmt: skip

    def scene_seed(self, index: int) -> int:
        """Terrain seed of the scene frame ``index`` is rendered over."""
        if self.trajectory == "tag":
            return self.seed * 1000
        return self.seed * 1000 + index // self.frames_per_scene

    @property
    def gsd_scale(self) -> float:
        """Factor from the reference GSD ranges (256 px, 51.2 m DEM) to this dataset's."""
        return (REFERENCE_SIZE / self.size) * (self.extent_m / REFERENCE_EXTENT_M)

    @property
    def min_gsd_m(self) -> float:
        """The finest GSD drawn: half a DEM cell (the renderer refuses below a quarter)."""
        return 0.5 * self.resolution_m

    def sampling(self) -> dict[str, Any]:
        """The ranges the frames are drawn from (recorded in the manifest)."""
        if self.trajectory == "survey":
            lo, hi = (max(g * self.gsd_scale, self.min_gsd_m) for g in SURVEY_GSD_M)
            return {
                "gsd_m": [lo, max(hi, lo)],
                "gsd_distribution": "log-uniform",
                "viewing_angle_deg": [0.0, SURVEY_MAX_VIEWING_DEG],
                "viewing_angle_distribution": f"half-normal sigma {SURVEY_VIEWING_SIGMA_DEG}",
                "sun_incidence_deg": list(self.sun_incidence_deg),
                "target_offset_m": 0.1 * self.extent_m,
            }
        first, last = self._tag_gsd()
        return {"gsd_m": [last, first], "gsd_distribution": "geometric descent",
                "viewing_angle_deg": [TAG_VIEWING_DEG - 0.5, TAG_VIEWING_DEG + 0.5],
                "sun_incidence_deg": list(self.sun_incidence_deg)}  # fmt: skip

    def _tag_gsd(self) -> tuple[float, float]:
        last = max(TAG_GSD_M[1] * self.gsd_scale, self.min_gsd_m)
        first = max(TAG_GSD_M[0] * self.gsd_scale, 1.5 * last)
        return first, last


@dataclass(frozen=True)
class FrameDraw:
    """The sampled parameters of one frame."""

    gsd_m: float
    viewing_angle_deg: float
    azimuth_deg: float
    roll_deg: float
    sun_incidence_deg: float
    sun_azimuth_deg: float
    target_xy: tuple[float, float]
    attempt: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        d = asdict(self)
        d["target_xy"] = [float(v) for v in self.target_xy]
        return d


def _site_key(site: str) -> int:
    """A stable integer per site name, so that sites sharing a seed get different draws."""
    return zlib.crc32(site.encode())


def _frame_rng(cfg: GeneratorConfig, index: int, attempt: int) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, _site_key(cfg.site), index, attempt])


def draw_frame(
    cfg: GeneratorConfig, index: int, attempt: int = 0
) -> tuple[FrameDraw, np.random.Generator]:
    """Sample frame ``index`` (try ``attempt``); also returns the generator for its noise."""
    rng = _frame_rng(cfg, index, attempt)
    if cfg.trajectory == "survey":
        lo, hi = cfg.sampling()["gsd_m"]
        gsd = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        va = float(min(abs(rng.normal(0.0, SURVEY_VIEWING_SIGMA_DEG)), SURVEY_MAX_VIEWING_DEG))
        az, roll = (float(v) for v in rng.uniform(0.0, 360.0, 2))
        # One sun per scene (an imaging epoch of the site): frames of a scene share their
        # illumination, scenes vary it. Drawn from the scene index alone, so any frame can
        # still be re-rendered on its own (resume, workers).
        epoch = np.random.default_rng(
            [cfg.seed, _site_key(cfg.site), index // cfg.frames_per_scene, 7_000_001]
        )
        inc = float(epoch.uniform(*cfg.sun_incidence_deg))
        sun_az = float(epoch.uniform(0.0, 360.0))
        r = 0.1 * cfg.extent_m
        tx, ty = (float(v) for v in rng.uniform(-r, r, 2))
    else:  # one sun, one approach direction for the whole descent; jitter per frame
        traj = np.random.default_rng([cfg.seed, _site_key(cfg.site), 424242])
        inc = float(traj.uniform(*cfg.sun_incidence_deg))
        sun_az = float(traj.uniform(0.0, 360.0))
        az0 = float(traj.uniform(0.0, 360.0))
        r = 0.05 * cfg.extent_m
        tx, ty = (float(v) for v in traj.uniform(-r, r, 2))
        first, last = cfg._tag_gsd()
        t = index / max(cfg.frames - 1, 1)
        gsd = float(first * (last / first) ** t)
        va = float(TAG_VIEWING_DEG + rng.uniform(-0.5, 0.5))
        az = az0 + float(rng.uniform(-2.0, 2.0))
        roll = float(rng.uniform(-1.0, 1.0))
    draw = FrameDraw(gsd, va, az, roll, inc, sun_az, (tx, ty), attempt)
    return draw, rng


# ------------------------------------------------------------------------------ files


def frame_stem(index: int) -> str:
    """File name stem of frame ``index`` (``00042``)."""
    return f"{index:05d}"


def _frame_files(cfg_mode: str, index: int) -> list[str]:
    s = frame_stem(index)
    others = [f"{s}_label_{m}.png" for m in MODES if m != cfg_mode]
    return [f"{s}.png", f"{s}_label.png", *others, f"{s}.npz", f"{s}.json"]


def frame_complete(out_dir: Path, mode: str, index: int) -> bool:
    """Whether every file of frame ``index`` exists (its json last)."""
    d = Path(out_dir) / "frames"
    return all((d / f).is_file() for f in _frame_files(mode, index))


# --------------------------------------------------------------------------- rendering

_RENDERERS: dict[tuple[str, str], Renderer] = {}  # one per process: a GL context is costly


def _renderer(name: str, look: str = "legacy") -> Renderer:
    if (name, look) not in _RENDERERS:
        _RENDERERS[name, look] = make_renderer(name, look=look)
    return _RENDERERS[name, look]


def _render_frame(cfg: GeneratorConfig, scene: Scene, renderer: Renderer, index: int,
                  out_dir: Path) -> None:  # fmt: skip
    camera = cam.get_camera(cfg.camera, cfg.size)
    last_error: ValueError | None = None
    for attempt in range(MAX_TRIES):
        draw, rng = draw_frame(cfg, index, attempt)
        tx, ty = draw.target_xy
        tz = float(scene.height_at(np.array([tx]), np.array([ty]))[0])
        if not math.isfinite(tz):
            tz = float(np.nanmedian(scene.dem.elevation))
        try:
            pose = cam.place_camera(camera, np.array([tx, ty, tz]), gsd_m=draw.gsd_m,
                                    viewing_angle_deg=draw.viewing_angle_deg,
                                    azimuth_deg=draw.azimuth_deg,
                                    roll_deg=draw.roll_deg)  # fmt: skip
            sun = Sun(draw.sun_incidence_deg, draw.sun_azimuth_deg)
            frame = renderer.render(scene, camera, pose, sun, rng=rng)
        except ValueError as exc:  # impossible pose: redraw deterministically
            last_error = exc
            continue
        break
    else:
        raise RuntimeError(f"frame {index}: no renderable pose in {MAX_TRIES} tries: {last_error}")
    d = out_dir / "frames"
    s = frame_stem(index)
    json_path = d / f"{s}.json"
    json_path.unlink(missing_ok=True)  # incomplete until the json is written again
    viz.save_png(d / f"{s}.png", frame.image)
    viz.save_png(d / f"{s}_label.png", frame.label(cfg.mode))
    for m in MODES:
        if m != cfg.mode:
            viz.save_png(d / f"{s}_label_{m}.png", frame.label(m))
    write_atomic(d / f"{s}.npz", npz_bytes({"depth": frame.depth, "shadow": frame.shadow}))
    meta = frame.metadata()
    meta.update(frame_index=index, scene_seed=cfg.scene_seed(index), site=cfg.site,
                mode=cfg.mode, trajectory=cfg.trajectory, sample=draw.to_dict(),
                safe_fraction=_safe_fraction(frame.label(cfg.mode)))  # fmt: skip
    overrides = cfg.terrain_overrides(cfg.scene_seed(index))
    if overrides:
        meta["terrain_overrides"] = overrides
    write_atomic(json_path, json_bytes(meta))


def _safe_fraction(label: np.ndarray) -> float | None:
    valid = label != 255
    return float((label[valid] == 1).mean()) if valid.any() else None


def _render_scene(cfg: GeneratorConfig, scene_seed: int, indices: list[int], out_dir: str,
                  on_frame: Callable[[], None] | None = None) -> list[int]:  # fmt: skip
    """Build one scene and render the given frames of it (a worker's unit of work)."""
    scene = Scene.from_site(cfg.site, scene_seed, extent_m=cfg.extent_m,
                            resolution_m=cfg.resolution_m,
                            **cfg.terrain_overrides(scene_seed))  # fmt: skip
    renderer = _renderer(cfg.renderer, cfg.look)
    for k in indices:
        _render_frame(cfg, scene, renderer, k, Path(out_dir))
        if on_frame is not None:
            on_frame()
    return indices


RAY_MISSING = "--ray needs the optional extra: pip install 'bennu-hd[ray]'"


def require_ray() -> Any:
    """The ``ray`` module, imported lazily; RuntimeError naming the extra if it is missing."""
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError(RAY_MISSING) from exc
    return ray


def _render_scenes_ray(cfg: GeneratorConfig, todo: dict[int, list[int]], out_dir: str,
                       bar: tqdm, ray_address: str | None) -> None:  # fmt: skip
    """Run each scene of ``todo`` as a Ray task; ``bar`` advances as scenes complete.

    Connects with ``ray.init(address=ray_address)`` unless Ray is initialised already
    (``None`` starts a local Ray, shut down again at the end). The workers write into
    ``out_dir`` themselves: on a multi-node cluster it must be a shared filesystem path and
    ``bennu-hd`` must be installed on every node.
    """
    ray = require_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(address=ray_address)
    try:
        task = ray.remote(_render_scene)
        pending = [task.remote(cfg, s, ix, out_dir) for s, ix in todo.items()]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    bar.update(len(ray.get(ref)))
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            raise
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------- manifest


def _manifest(cfg: GeneratorConfig, frames: list[dict] | None) -> dict:
    return {
        "format": FORMAT_VERSION,
        "site": cfg.site,
        "seed": cfg.seed,
        "size": cfg.size,
        "mode": cfg.mode,
        "trajectory": cfg.trajectory,
        "camera": cfg.camera,
        "renderer": cfg.renderer,
        "frame_count": cfg.frames,
        "terrain_version": terrain.TERRAIN_VERSION,
        "render_version": RENDER_VERSION,
        "look": cfg.look,
        **look_version_entry(cfg.look),
        "generator": cfg.to_dict(),
        "sampling": cfg.sampling(),
        "complete": frames is not None and len(frames) == cfg.frames,
        "frames": frames or [],
    }


# Manifest entries added after datasets were first recorded in checkpoints, with the values
# the older manifests were made with. Legacy frames of render-2 are byte-identical to the
# frames rendered before these entries existed (checked by rendering seed 0 of Nightingale
# with the older code), so a manifest holding exactly these values names the same data as
# its older form.
# (section, key, value): section None is the manifest's top level.
_LATER_MANIFEST_ENTRIES: tuple[tuple[str | None, str, Any], ...] = (
    (None, "look", "legacy"),
    (None, "render_version", "render-2"),
    ("generator", "look", "legacy"),
    ("generator", "sun_incidence_deg", list(SUN_INCIDENCE_DEG)),
)


def manifest_digests(dataset_dir: str | os.PathLike[str]) -> tuple[str, ...]:
    """The sha256 of a dataset's ``manifest.json``, then of its older form where it has one.

    The older form drops the entries added since checkpoints began recording manifests, when
    they hold the values the older datasets were made with (the same frames); a checkpoint
    that recorded either digest was trained on this data.
    """
    path = Path(dataset_dir) / "manifest.json"
    raw = path.read_bytes()
    digests = [hashlib.sha256(raw).hexdigest()]
    try:
        older = json.loads(raw)
    except ValueError as exc:
        raise ValueError(f"unreadable dataset manifest {path}: {exc}") from exc
    for section, key, value in _LATER_MANIFEST_ENTRIES:
        entry = older if section is None else older.get(section)
        if not isinstance(entry, dict) or entry.get(key) != value:
            return tuple(digests)  # made with another setting: no older form
        del entry[key]
    digests.append(hashlib.sha256(json_bytes(older)).hexdigest())
    return tuple(digests)


def rebuild_frame_list(out_dir: str | os.PathLike[str]) -> list[dict]:
    """The manifest's per-frame list, from the frames' json files (complete frames only)."""
    d = Path(out_dir) / "frames"
    rows = []
    for path in sorted(d.glob("[0-9]" * 5 + ".json")):
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise DatasetFrameError(path, f"unreadable json ({exc})") from exc
        rows.append({
            "index": meta["frame_index"],
            "stem": path.stem,
            "scene_seed": meta["scene_seed"],
            "gsd_m": meta["gsd_m"],
            "imaging_depth_m": meta["imaging_depth_m"],
            "viewing_angle_deg": meta["viewing_angle_deg"],
            "sun_incidence_deg": meta["sun"]["incidence_deg"],
            "visibility_ratio": meta["visibility_ratio"],
            "safe_fraction": meta.get("safe_fraction"),
        })  # fmt: skip
    return rows


def _check_existing(out: Path, cfg: GeneratorConfig) -> None:
    path = out / "manifest.json"
    if not path.exists():
        if out.exists() and any(out.iterdir()):
            raise ValueError(f"{out} exists, is not empty and is not a bennu-hd dataset "
                             "(no manifest.json): choose another directory")  # fmt: skip
        return
    try:
        manifest = json.loads(path.read_text())
        old = manifest["generator"]
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"unreadable dataset manifest {path}: {exc}") from exc
    was = stale_look_version(cfg.look, manifest) if old.get("look") == cfg.look else None
    if was is not None:
        raise ValueError(
            f"{out} holds {cfg.look!r} frames of look version {was}; this version renders "
            f"{LOOK_VERSIONS[cfg.look]} (docs/rendering.md): resuming would mix the two, "
            "so generate into another directory"
        )
    new = cfg.to_dict(complete=True)
    # a manifest from before a setting existed was made with that setting's default
    defaults = {f.name: list(f.default) if isinstance(f.default, tuple) else f.default
                for f in fields(GeneratorConfig) if f.default is not MISSING}  # fmt: skip
    for key, now in new.items():
        was = old.get(key, defaults.get(key))
        if was is None or was != now:
            raise ValueError(
                f"{out} holds a dataset generated with {key}={was!r}; this call has "
                f"{key}={now!r}: use the same arguments to resume, or another directory"
            )


def generate_dataset(
    out_dir: str | os.PathLike[str],
    *,
    site: str,
    frames: int,
    seed: int,
    size: int = 256,
    mode: str = "slope_roughness",
    trajectory: str = "survey",
    camera: str | None = None,
    renderer: str = "pyrender",
    frames_per_scene: int = 8,
    workers: int = 1,
    progress: bool = True,
    extent_m: float = 51.2,
    resolution_m: float = 0.05,
    use_ray: bool = False,
    ray_address: str | None = None,
    look: str = "legacy",
    sun_incidence_deg: tuple[float, float] = SUN_INCIDENCE_DEG,
    terrain_jitter: float = 0.0,
) -> Path:
    """Render a dataset of ``frames`` frames of ``site`` into ``out_dir``; returns it.

    ``trajectory="survey"`` draws every frame's GSD, viewing angle, sun and camera
    azimuth/roll independently (MapCam by default), a new scene every ``frames_per_scene``
    frames; ``"tag"`` renders a near-nadir TAG descent (SamCam by default, 42 frames in the
    mission) over one scene, the GSD shrinking frame by frame. Re-running with the same
    arguments completes a partial dataset and skips complete frames; other arguments on an
    existing dataset raise ValueError. ``workers > 1`` renders whole scenes in spawned
    processes with identical output; ``use_ray`` runs the same per-scene tasks as Ray
    remote tasks instead (``ray.init(address=ray_address)`` unless Ray is initialised;
    ``None`` starts a local Ray), again with identical output. Ray is an optional extra
    (``bennu-hd[ray]``): RuntimeError if it is missing. The manifest does not record how
    the work was distributed, so a dataset can be resumed locally or on Ray alike.
    ``extent_m``/``resolution_m`` go to the terrain generator (the GSD ranges scale with
    ``extent_m`` and ``size``). ``look`` picks the renderer's photometry and sub-cell relief
    (:func:`hd_gym.render.look_settings`); ``sun_incidence_deg`` the range the sun's
    incidence is drawn from, uniformly. ``terrain_jitter`` > 0 generates each scene with the
    site's preset scaled per scene (:meth:`GeneratorConfig.terrain_overrides`, recorded in
    every frame's json): a training set that spans more terrain than the site's own.
    """
    if camera is None:
        camera = "samcam" if trajectory == "tag" else "mapcam"
    cfg = GeneratorConfig(site=str(site).strip().lower(), frames=frames, seed=seed, size=size,
                          mode=mode, trajectory=trajectory, camera=camera, renderer=renderer,
                          frames_per_scene=frames_per_scene, extent_m=float(extent_m),
                          resolution_m=float(resolution_m), look=look,
                          sun_incidence_deg=tuple(sun_incidence_deg),
                          terrain_jitter=terrain_jitter)  # fmt: skip
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers}")
    if use_ray:
        if workers > 1:
            raise ValueError("use_ray and workers > 1 are mutually exclusive: Ray schedules "
                             "the scenes over its own workers")  # fmt: skip
        require_ray()  # fail before anything is written
    elif ray_address is not None:
        raise ValueError("ray_address is only used with use_ray=True")
    out = Path(out_dir)
    _check_existing(out, cfg)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    if not manifest_path.exists():
        write_atomic(manifest_path, json_bytes(_manifest(cfg, None)))
    todo: dict[int, list[int]] = {}
    for k in range(cfg.frames):
        if not frame_complete(out, cfg.mode, k):
            todo.setdefault(cfg.scene_seed(k), []).append(k)
    n_todo = sum(len(v) for v in todo.values())
    bar = tqdm(total=cfg.frames, initial=cfg.frames - n_todo, desc=f"{cfg.site} frames",
               unit="frame", disable=not progress)  # fmt: skip
    try:
        if use_ray and todo:
            _render_scenes_ray(cfg, todo, str(out.resolve()), bar, ray_address)
        elif workers == 1 or len(todo) <= 1:
            for scene_seed, indices in todo.items():
                _render_scene(cfg, scene_seed, indices, str(out), on_frame=lambda: bar.update())
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as ex:
                futures = [ex.submit(_render_scene, cfg, s, ix, str(out)) for s, ix in todo.items()]
                for fut in as_completed(futures):
                    bar.update(len(fut.result()))
    finally:
        bar.close()
    write_atomic(manifest_path, json_bytes(_manifest(cfg, rebuild_frame_list(out))))
    return out


# ------------------------------------------------------------------------------ reader


@dataclass(eq=False)
class StoredFrame:
    """One frame read back from a dataset."""

    index: int
    image: np.ndarray  # (H, W) uint8
    label: np.ndarray  # (H, W) uint8 of the dataset's mode: 1 safe, 0 unsafe, 255 ignore
    depth: np.ndarray  # (H, W) float32, NaN = no surface
    shadow: np.ndarray  # (H, W) bool
    metadata: dict
    labels: dict[str, np.ndarray] = field(default_factory=dict)  # every hazard mode


def _read_png(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetFrameError(path, "missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint8 or img.ndim != 2:
        raise DatasetFrameError(path, "not a readable grey uint8 PNG")
    return img


class Dataset:
    """A generated dataset directory: ``len``, indexing and iteration over its frames."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        path = self.root / "manifest.json"
        if not path.is_file():
            raise ValueError(f"not a bennu-hd dataset: {self.root} has no manifest.json")
        try:
            self.manifest: dict = json.loads(path.read_text())
            self._n = int(self.manifest["frame_count"])
            self._rows: dict[int, dict] | None = None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"not a bennu-hd dataset: unreadable {path} ({exc})") from exc

    @property
    def site(self) -> str:
        """The site the dataset was rendered over."""
        return str(self.manifest["site"])

    @property
    def mode(self) -> str:
        """The hazard mode of ``StoredFrame.label``."""
        return str(self.manifest["mode"])

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, site={self.site!r}, frames={self._n})"

    def path(self, index: int, suffix: str = ".png") -> Path:
        """Path of one file of frame ``index`` (``suffix``: ``.png``, ``.json``, ...)."""
        return self.root / "frames" / f"{frame_stem(index)}{suffix}"

    def _frame(self, index: int) -> int:
        """``index`` as a frame number in [0, len) (negative counts from the end)."""
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"dataset indices are integers, got {type(index).__name__}")
        k = int(index) + (self._n if index < 0 else 0)
        if not 0 <= k < self._n:
            raise IndexError(f"frame {index} out of range for a dataset of {self._n} frames")
        return k

    def metadata(self, index: int) -> dict:
        """Frame ``index``'s JSON metadata, reading that file only (``self[index]`` reads every
        file of the frame)."""
        jp = self.path(self._frame(index), ".json")
        if not jp.is_file():
            raise DatasetFrameError(jp, "missing (frame not generated; re-run generate)")
        try:
            return json.loads(jp.read_text())
        except (OSError, ValueError) as exc:
            raise DatasetFrameError(jp, f"unreadable json ({exc})") from exc

    def __getitem__(self, index: int) -> StoredFrame:
        k = self._frame(index)
        meta = self.metadata(k)
        image = _read_png(self.path(k, ".png"))
        labels = {self.mode: _read_png(self.path(k, "_label.png"))}
        for m in MODES:
            if m != self.mode:
                labels[m] = _read_png(self.path(k, f"_label_{m}.png"))
        depth, shadow = self._npz(k, "depth", "shadow")
        return StoredFrame(index=k, image=image, label=labels[self.mode], depth=depth,
                           shadow=shadow, metadata=meta, labels=labels)  # fmt: skip

    def image_and_label(self, index: int, mode: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``index``'s image and the label of ``mode`` (default the dataset's), reading
        those two files only (what training needs; ``self[index]`` reads every file)."""
        k = self._frame(index)
        return _read_png(self.path(k, ".png")), _read_png(self._label_path(k, mode))

    def label(self, index: int, mode: str | None = None) -> np.ndarray:
        """Frame ``index``'s label of ``mode`` (default the dataset's), reading that file only."""
        return _read_png(self._label_path(self._frame(index), mode))

    def _label_path(self, k: int, mode: str | None) -> Path:
        """The label file of frame ``k`` for ``mode`` (default the dataset's; checked)."""
        m = mode or self.mode
        if m not in MODES:
            raise ValueError(f"unknown hazard mode {m!r}; choose one of {', '.join(MODES)}")
        return self.path(k, "_label.png" if m == self.mode else f"_label_{m}.png")

    def _npz(self, k: int, *keys: str) -> tuple[np.ndarray, ...]:
        """The arrays ``keys`` of frame ``k``'s npz (DatasetFrameError when missing or bad)."""
        npz = self.path(k, ".npz")
        if not npz.is_file():
            raise DatasetFrameError(npz, "missing")
        try:
            with np.load(npz, allow_pickle=False) as z:
                return tuple(z[key] for key in keys)
        except Exception as exc:  # noqa: BLE001 - zip/format errors come in many types
            raise DatasetFrameError(npz, f"unreadable npz ({exc})") from exc

    def listed(self, index: int) -> dict:
        """Frame ``index``'s row of the manifest's frame list (GSD, sun incidence, viewing
        angle, ...), read without opening a frame file; ``{}`` where the list lacks it."""
        k = self._frame(index)
        if self._rows is None:
            rows = self.manifest.get("frames") or []
            self._rows = {int(f["index"]): f for f in rows if isinstance(f, dict) and "index" in f}
        return self._rows.get(k, {})

    def depth_and_gsd(self, index: int) -> tuple[np.ndarray, float]:
        """Frame ``index``'s depth map (float32, NaN = no surface) and GSD in metres per pixel,
        reading the npz and the manifest's frame list (the frame's JSON where that lacks it)."""
        k = self._frame(index)
        (depth,) = self._npz(k, "depth")
        gsd = self.listed(k).get("gsd_m")
        return depth, float(gsd if gsd is not None else self.metadata(k)["gsd_m"])

    def __iter__(self) -> Iterator[StoredFrame]:
        return self.iter()

    def iter(self, *, skip_bad: bool = False) -> Iterator[StoredFrame]:
        """The frames in order; ``skip_bad`` warns about and skips unreadable ones."""
        for k in range(self._n):
            try:
                yield self[k]
            except DatasetFrameError as exc:
                if not skip_bad:
                    raise
                warnings.warn(f"skipping frame {k}: {exc}", RuntimeWarning, stacklevel=2)

    def as_torch(self, transform: Callable | None = None, mode: str | None = None) -> Any:
        """A ``torch.utils.data.Dataset`` of (image float 1xHxW in [0, 1], label int64 HxW).

        Labels keep 255 (ignore); ``mode`` picks the hazard mode's label (default: the
        dataset's). ``transform(image, label)`` -> (image, label), if given, is applied to the
        tensors.
        """
        if mode is not None and mode not in MODES:
            raise ValueError(f"unknown hazard mode {mode!r}; choose one of {', '.join(MODES)}")
        return _torch_frames_class()(self.root, transform, mode)


def _torch_frames_class() -> type:
    """Build (once) the torch Dataset class; torch is imported only here."""
    cls = globals().get("_TorchFramesCache")
    if cls is not None:
        return cls
    import torch
    from torch.utils.data import Dataset as TorchDataset

    class TorchFrames(TorchDataset):
        """Frames of a bennu-hd dataset as tensors (picklable for DataLoader workers)."""

        def __init__(
            self, root: str | os.PathLike[str], transform: Callable | None, mode: str | None
        ) -> None:
            self.root = Path(root)
            self.transform = transform
            self._ds = Dataset(root)
            self.mode = mode or self._ds.mode

        def __len__(self) -> int:
            return len(self._ds)

        def __getitem__(self, index: int) -> tuple[Any, Any]:
            img, lab = self._ds.image_and_label(index, self.mode)  # not depth, shadow, metadata
            image = torch.from_numpy(img.astype(np.float32) / 255.0)[None]
            label = torch.from_numpy(lab.astype(np.int64))
            if self.transform is not None:
                image, label = self.transform(image, label)
            return image, label

    TorchFrames.__module__ = __name__
    TorchFrames.__qualname__ = "TorchFrames"
    globals()["_TorchFramesCache"] = cls = TorchFrames
    return cls


def __getattr__(name: str) -> Any:  # PEP 562: ``hd_gym.dataset.TorchFrames`` for pickle
    if name == "TorchFrames":
        return _torch_frames_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def leave_one_site_out(
    datasets: list[Dataset], test_site: str
) -> tuple[list[Dataset], list[Dataset]]:
    """Split datasets by their manifest's site: (all other sites, ``test_site``)."""
    key = test_site.strip().lower()
    test = [d for d in datasets if d.site == key]
    if not test:
        raise ValueError(f"no dataset of site {test_site!r} among sites "
                         f"{sorted({d.site for d in datasets})}")  # fmt: skip
    return [d for d in datasets if d.site != key], test

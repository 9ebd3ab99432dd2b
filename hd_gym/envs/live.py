"""The live view source: generate terrain, render and run BICNet for every view.

:func:`make_view` is the pure building block (one scene, one descent level, one nadir view)
shared with the replay pipeline; :class:`LiveSource` implements
:class:`hd_gym.envs.source.ViewSource` on top of it and caches, per scene, what every view of
that scene reuses (the scene itself with its ALHAT maps and mesh, the renderer and its GL
scene, the camera model). torch and pyrender are imported lazily, on the first view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hd_gym.envs.source import EpisodeScene, View
from hd_gym.envs.truth import TruthMap
from hd_gym.scene import Scene, Sun

__all__ = ["LiveSource", "ViewTimings", "make_view", "load_model", "resolve_device"]


def make_view(
    scene: Scene,
    *,
    level: int,
    center_xy: np.ndarray,
    gsd_m: float,
    size: int,
    camera: str,
    sun: Sun,
    renderer: Any,
    model: Any,
    mc_samples: int,
    hazard_mode: str,
    seed: int,
    device: str = "cpu",
) -> View:
    """Render and perceive one nadir view of ``scene`` centred over ``center_xy``.

    The camera ``camera`` (a :func:`hd_gym.camera.get_camera` name) at ``size`` x ``size``
    pixels is placed by :func:`hd_gym.camera.place_camera` with viewing angle 0 over the DEM
    surface point below ``center_xy`` (site-frame x, y) at ground sample distance ``gsd_m``.
    ``renderer`` (a :class:`hd_gym.render.Renderer`) renders the frame with noise seeded by
    ``seed``; BICNet ``model`` runs :func:`perception.mc_predict` with ``mc_samples`` passes and
    the same ``seed`` on ``device``. The View's ``label`` is ``frame.label(hazard_mode)``,
    ``valid`` the pixels with finite points and ``altitude_m`` the frame's imaging depth.
    ``meta`` holds ``render_s`` and ``perception_s`` (wall seconds) and the frame's gain.
    """
    import time

    from hd_gym.camera import get_camera, place_camera
    from perception import mc_predict
    from perception.condition import model_input, view_metadata

    center = np.asarray(center_xy, np.float64).reshape(2)
    z, _ = scene.surface_at(center[:1], center[1:])
    if not np.isfinite(z[0]):
        raise ValueError(
            f"view centre {center.tolist()} lies off the DEM (bounds {scene.bounds_xy}); "
            "keep the aim point on the terrain"
        )
    cam_model = get_camera(camera, size)
    target = np.array([center[0], center[1], float(z[0])])
    pose = place_camera(cam_model, target, gsd_m=float(gsd_m), viewing_angle_deg=0.0)
    t0 = time.perf_counter()
    frame = renderer.render(scene, cam_model, pose, sun, seed=int(seed), modes=(hazard_mode,))
    t1 = time.perf_counter()
    image = model_input(model, frame.image, view_metadata(gsd_m, pose, sun))
    mc = mc_predict(model, image, samples=int(mc_samples), seed=int(seed), device=device)
    t2 = time.perf_counter()
    points = np.asarray(frame.points, np.float32)
    return View(
        image=np.asarray(frame.image, np.uint8),
        prob_safe=np.asarray(mc.prob_safe, np.float32),
        entropy=np.asarray(mc.entropy, np.float32),
        mutual_info=np.asarray(mc.mutual_info, np.float32),
        label=np.asarray(frame.label(hazard_mode), np.uint8),
        points=points,
        valid=np.all(np.isfinite(points), axis=-1),
        center_xy=center.copy(),
        level=int(level),
        gsd_m=float(frame.gsd_m),
        altitude_m=float(frame.imaging_depth_m),
        viewing_angle_deg=float(frame.viewing_angle_deg),
        visibility_ratio=float(frame.visibility_ratio),
        meta={"render_s": t1 - t0, "perception_s": t2 - t1, "gain": float(frame.gain)},
    )


def resolve_device(device: str) -> str:
    """``cpu`` / ``cuda`` / ``auto`` to a torch device name (ValueError if CUDA is missing)."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "device='cuda' was requested but torch sees no CUDA device; use device='cpu' or "
            "device='auto'"
        )
    return device


_MODELS: dict[tuple[str, float | None, str], tuple[Any, float, dict[str, Any], str]] = {}


def load_model(checkpoint: str | None, device: str, look: str | None = None) -> tuple[Any, float]:
    """BICNet and its entropy threshold: the shipped default (None) or a checkpoint path.

    ``look``: the look of the frames the model will read; ValueError when the checkpoint
    records the looks it was trained on and this is not one of them
    (:func:`perception.default.check_look`).

    Models are cached per process by (path, modification time, device): envs in one process
    share one read-only model (MC dropout never changes weights); every process loads its own.
    FileNotFoundError for a path that does not exist, ValueError for a file that does not load
    as a bennu-hd checkpoint (the loader's reason included).
    """
    import os

    path = checkpoint
    if path is None:
        from perception.default import DEFAULT_CHECKPOINT

        path = os.fspath(DEFAULT_CHECKPOINT)
    mtime = os.path.getmtime(path) if os.path.isfile(path) else None
    key = (os.path.abspath(path), mtime, device)
    if key not in _MODELS:
        _MODELS[key] = _load_model(checkpoint, device)
    model, thr, meta, origin = _MODELS[key]
    if look is not None:
        from perception.default import check_look

        check_look(meta, look, "this env's frames (config look)", origin=origin)
    return model, thr


def _load_model(checkpoint: str | None, device: str) -> tuple[Any, float, dict[str, Any], str]:
    from pathlib import Path

    if checkpoint is None:
        from perception import load_default

        model, meta = load_default(device=device)
        origin = "the shipped default checkpoint"
    else:
        from perception.train import load_checkpoint

        p = Path(checkpoint).expanduser()
        if not p.is_file():
            raise FileNotFoundError(
                f"checkpoint={str(checkpoint)!r}: no such file; pass the path of a checkpoint "
                "written by `bennu-hd train` (or checkpoint=None for the shipped default)"
            )
        try:
            model, meta = load_checkpoint(p, device=device)
        except ValueError as exc:
            raise ValueError(
                f"checkpoint={str(checkpoint)!r} does not load: {exc}; pass a checkpoint "
                "written by `bennu-hd train` (or checkpoint=None for the shipped default)"
            ) from exc
        origin = str(p)
    thr = meta.get("entropy_threshold")
    if thr is None or not math.isfinite(float(thr)):
        raise ValueError(
            f"{origin} has no entropy threshold (an unfinished training run); finish "
            "training or export a finished run"
        )
    model.eval()
    return model, float(thr), meta, origin


@dataclass
class ViewTimings:
    """Wall seconds of the last scene build and view (for the benchmark)."""

    scene_s: float = 0.0
    render_s: float = 0.0
    perception_s: float = 0.0


class LiveSource:
    """:class:`~hd_gym.envs.source.ViewSource` that renders and perceives every view.

    ``config`` is a validated env config (:func:`hd_gym.envs.config.make_config`). The model is
    loaded in the process that first asks for a view (never pickled: pickling a LiveSource
    keeps its config and current scene seed and rebuilds the rest on demand).
    """

    def __init__(self, config: dict, *, model: Any = None, entropy_threshold: float | None = None):
        self.config = dict(config)
        self._model = model
        self._threshold = entropy_threshold
        self._device: str | None = None
        self._renderer: Any = None
        self._scene: Scene | None = None
        self._key: tuple[str, int] | None = None
        self.episode: EpisodeScene | None = None
        self.sun: Sun | None = None
        self.timings = ViewTimings()
        self._truth: tuple[Scene, TruthMap] | None = None

    # ------------------------------------------------------------------ resources

    @property
    def device(self) -> str:
        """The torch device views are perceived on."""
        if self._device is None:
            self._device = resolve_device(self.config["device"])
        return self._device

    def _ensure_model(self) -> None:
        if self._model is None:
            if self.config.get("torch_threads") is not None:
                import torch

                torch.set_num_threads(int(self.config["torch_threads"]))
            self._model, thr = load_model(self.config["checkpoint"], self.device,
                                          look=self.config.get("look", "legacy"))  # fmt: skip
            if self._threshold is None:
                self._threshold = thr

    @property
    def model(self) -> Any:
        """The BICNet in use (loaded on first access)."""
        self._ensure_model()
        return self._model

    @property
    def entropy_threshold(self) -> float:
        """The checkpoint's entropy threshold (nats)."""
        self._ensure_model()
        assert self._threshold is not None
        return self._threshold

    @property
    def renderer(self) -> Any:
        """The renderer (created once per source)."""
        if self._renderer is None:
            from hd_gym.render import make_renderer

            self._renderer = make_renderer(self.config["renderer"],
                                           look=self.config.get("look", "legacy"))  # fmt: skip
        return self._renderer

    @property
    def scene(self) -> Scene:
        """The current scene (rebuilt from site and seed after unpickling)."""
        if self._scene is None:
            if self._key is None:
                raise RuntimeError("no scene yet: call new_scene() first")
            self._build(*self._key)
        assert self._scene is not None
        return self._scene

    def _build(self, site: str, seed: int) -> None:
        import time

        cfg = self.config
        t0 = time.perf_counter()
        scene = Scene.from_site(
            site, seed, extent_m=cfg["extent_m"], resolution_m=cfg["resolution_m"]
        )
        scene.hazard(cfg["hazard_mode"])  # ALHAT once per scene
        self._scene, self._key = scene, (site, int(seed))
        self.timings.scene_s = time.perf_counter() - t0

    # --------------------------------------------------------------------- protocol

    def new_scene(self, rng: np.random.Generator, scene: Any = None) -> EpisodeScene:
        """Draw site, terrain seed, sun and start point from ``rng`` and build the scene.

        ``scene``: a dict with ``site``, ``scene_seed``, ``sun_incidence_deg`` and
        ``sun_azimuth_deg`` forces those (only the start point is drawn then).
        """
        cfg = self.config
        if scene is None:
            site = str(cfg["sites"][int(rng.integers(len(cfg["sites"])))])
            seed = int(rng.integers(0, 2**31 - 1))
            lo, hi = cfg["sun_incidence_deg"]
            inc = float(rng.uniform(lo, hi))
            az = float(rng.uniform(0.0, 360.0))
        else:
            if not isinstance(scene, dict) or not {
                "site",
                "scene_seed",
                "sun_incidence_deg",
                "sun_azimuth_deg",
            } <= set(scene):
                raise ValueError(
                    f"options['scene']={scene!r}: the live source needs a dict with site, "
                    "scene_seed, sun_incidence_deg and sun_azimuth_deg (e.g. a replay "
                    "manifest row or SceneDraw.to_dict())"
                )  # fmt: skip
            site, seed = str(scene["site"]), int(scene["scene_seed"])
            inc, az = float(scene["sun_incidence_deg"]), float(scene["sun_azimuth_deg"])
        j = float(cfg["start_jitter_m"])
        start = rng.uniform(-j, j, 2) if j > 0 else np.zeros(2)
        if self._key != (site, seed) or self._scene is None:
            self._build(site, seed)
        else:
            self.timings.scene_s = 0.0
        self.sun = Sun(inc, az)
        self.episode = EpisodeScene(site, seed, inc, az, np.asarray(start, np.float64))
        return self.episode

    def view(self, level: int, center_xy: np.ndarray, rng: np.random.Generator) -> View:
        """Render and perceive the view at ``level`` centred on ``center_xy``."""
        if self.episode is None or self.sun is None:
            raise RuntimeError("no scene yet: call new_scene() first")
        cfg = self.config
        v = make_view(
            self.scene,
            level=level,
            center_xy=center_xy,
            gsd_m=float(cfg["gsd_schedule"][level]),
            size=int(cfg["image_size"]),
            camera=str(cfg["camera"]),
            sun=self.sun,
            renderer=self.renderer,
            model=self.model,
            mc_samples=int(cfg["mc_samples"]),
            hazard_mode=str(cfg["hazard_mode"]),
            seed=int(rng.integers(0, 2**31 - 1)),
            device=self.device,
        )
        self.timings.render_s = v.meta["render_s"]
        self.timings.perception_s = v.meta["perception_s"]
        return v

    @property
    def truth(self) -> TruthMap:
        """The current scene's ALHAT truth (the config's hazard mode) at DEM resolution."""
        scene = self.scene
        if self._truth is None or self._truth[0] is not scene:
            h = scene.hazard(self.config["hazard_mode"])
            d = scene.dem
            tm = TruthMap(h.safe & h.valid, h.valid, d.x0, d.y0, d.resolution)
            self._truth = (scene, tm)
        return self._truth[1]

    def safe_at(self, xy: np.ndarray) -> bool | None:
        """ALHAT ground truth (the config's hazard mode) at the DEM cell nearest ``xy``."""
        return self.truth.safe_at(np.asarray(xy, np.float64).reshape(2))

    def close(self) -> None:
        """Drop the renderer (its GL context) and the scene."""
        r, self._renderer = self._renderer, None
        if r is not None and hasattr(r, "close"):
            r.close()
        self._scene = None

    # --------------------------------------------------------------------- pickling

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_model"] = None
        state["_renderer"] = None
        state["_scene"] = None
        state["_device"] = None
        state["_truth"] = None
        return state

"""BennuHD: choose where a 35 cm lander touches down on Bennu from descent images.

An episode is one descent of ``descent_steps`` (D) decisions over one procedural site. At each
decision the agent sees a nadir image of the surface with BICNet's MC-dropout safety and
entropy maps and picks a target in the image: a cell of a G x G grid (:class:`BennuHDEnv`,
``Discrete(G*G)``) or an image-plane offset (:class:`BennuHDContinuousEnv`,
``Box(-1, 1, (2,))``). Before the last decision the lander diverts to the target (paying for
the lateral distance out of a finite budget), descends one level and images again, centred on
the target; at the last decision it touches down at the target plus Gaussian navigation error
and is scored against the ALHAT ground truth.

Everything stochastic comes from ``self.np_random``; see ``docs/env.md`` for the full spec.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hd_gym.envs.config import make_config
from hd_gym.envs.observation import LN2, OBS_CHANNELS, epistemic_u8, observation_maps
from hd_gym.envs.source import EpisodeScene, View, ViewSource

__all__ = ["STATE_FIELDS", "BennuHDContinuousEnv", "BennuHDEnv"]

#: The order of the ``state`` observation vector.
STATE_FIELDS: tuple[str, ...] = (
    "altitude_m",  # camera height above the surface at the image centre
    "gsd_m",  # ground sample distance of the current view, m/px
    "steps_left",  # decisions left including the current one (D at reset, 0 after touchdown)
    "divert_budget_left_m",  # lateral divert distance still available
    "sun_incidence_deg",  # solar zenith angle of the episode
    "viewing_angle_deg",  # camera off-nadir angle (0 for the live source)
    "visibility_ratio",  # fraction of lit surface pixels
    "entropy_threshold",  # the checkpoint's uncertainty threshold, nats
)
_STATE_HIGH_ALTITUDE_M = 1.0e4
_STATE_HIGH_GSD_M = 10.0


class BennuHDEnv(gym.Env):
    """Landing-site selection on Bennu with a discrete G x G target grid.

    Construct with a ``config`` dict and/or keyword overrides (see
    :data:`hd_gym.envs.config.DEFAULT_CONFIG`); ``render_mode`` may also be given directly.
    Construction is cheap: the model, the renderer and the first scene are made on the first
    :meth:`reset`, in the process that calls it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        config: dict | None = None,
        render_mode: str | None = None,
        *,
        view_source: ViewSource | None = None,
        **kwargs: Any,
    ) -> None:
        if render_mode is not None:
            kwargs["render_mode"] = render_mode
        self.config = make_config(config, **kwargs)
        self.render_mode = self.config["render_mode"]
        cfg = self.config
        self.grid_size = g = int(cfg["grid_size"])
        self.image_size = s = int(cfg["image_size"])
        self.obs_size = o = int(cfg["obs_size"])
        self.descent_steps = int(cfg["descent_steps"])
        self._cell_px = s // g
        self._source: ViewSource | None = view_source
        ck = cfg["checkpoint"]
        if ck is not None and view_source is None and not os.path.isfile(os.path.expanduser(ck)):
            raise FileNotFoundError(
                f"checkpoint={ck!r}: no such file; pass the path of a checkpoint written by "
                "`bennu-hd train` (or checkpoint=None for the shipped default)"
            )
        img = spaces.Box(0, 255, (1, o, o), np.uint8)
        self._maps = ("image", "safety", *cfg["uncertainty_maps"])
        low = np.zeros(len(STATE_FIELDS), np.float32)
        high = np.array(
            [_STATE_HIGH_ALTITUDE_M, _STATE_HIGH_GSD_M, self.descent_steps,
             max(cfg["divert_budget_m"], 1e-6), 90.0, 90.0, 1.0, LN2],
            np.float32,
        )  # fmt: skip
        self.observation_space = spaces.Dict(
            {**{k: img for k in self._maps},
             "state": spaces.Box(low, high, (len(STATE_FIELDS),), np.float32)}
        )  # fmt: skip
        self._state_low, self._state_high = low, high  # clip bounds of every observation
        self.action_space = self._make_action_space()
        centers = (np.arange(g) * self._cell_px + self._cell_px // 2).astype(np.int64)
        rr, cc = np.meshgrid(centers, centers, indexing="ij")
        self._centers = np.stack([rr.ravel(), cc.ravel()], axis=1)
        # the hold cell (G // 2, G // 2) targets the aim itself: its pixel is the view centre
        self._center_cell = (g // 2) * g + g // 2
        self._centers[self._center_cell] = (s // 2, s // 2)
        self._nav_error = np.zeros(2)
        self._episode: EpisodeScene | None = None
        self._view: View | None = None
        self._divert_view: View | None = None
        self._divert: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._level = 0
        self._budget_left = float(cfg["divert_budget_m"])
        self._done = False
        self._last: dict[str, Any] = {}
        self._threshold: float | None = None

    # ------------------------------------------------------------------ spaces

    def _make_action_space(self) -> spaces.Space:
        return spaces.Discrete(self.grid_size * self.grid_size)

    # ------------------------------------------------------------------ source

    @property
    def source(self) -> ViewSource:
        """The view source (live or replay), created on first use."""
        if self._source is None:
            if self.config["source"] == "replay":
                from hd_gym.envs.replay import ReplaySource

                self._source = ReplaySource(self.config["replay_dir"], config=self.config)
            else:
                from hd_gym.envs.live import LiveSource

                self._source = LiveSource(self.config)
        return self._source

    @property
    def entropy_threshold(self) -> float:
        """The uncertainty threshold (nats) of the perception in use."""
        if self._threshold is None:
            thr = getattr(self.source, "entropy_threshold", None)
            if thr is None:
                from hd_gym.envs.live import load_model, resolve_device

                _, thr = load_model(self.config["checkpoint"], resolve_device("cpu"))
            self._threshold = float(thr)
        return self._threshold

    # --------------------------------------------------------------- accessors

    @property
    def current_view(self) -> View:
        """The view the agent is deciding on (after touchdown: the last one)."""
        if self._view is None:
            raise RuntimeError("no view yet: call reset() first")
        return self._view

    def perception(self) -> dict[str, np.ndarray]:
        """Float maps of the current view: prob_safe, entropy, mutual_info (image resolution
        live; the store's lattice on replay, ``current_view.stride``)."""
        v = self.current_view
        return {"prob_safe": v.prob_safe.copy(), "entropy": v.entropy.copy(),
                "mutual_info": v.mutual_info.copy()}  # fmt: skip

    def ground_truth(self) -> np.ndarray:
        """The current view's label map (uint8: 1 safe, 0 unsafe, 255 none); privileged.

        Image resolution live, the store's lattice on replay (as :meth:`perception`)."""
        return np.array(self.current_view.label)

    def cell_centers(self) -> np.ndarray:
        """(G*G, 2) int (row, col) full-resolution pixels of the cell centres, action order.

        The hold cell ``(G // 2, G // 2)`` is the view centre ``(S // 2, S // 2)``: choosing
        it targets the current aim point (no divert)."""
        return self._centers.copy()

    @property
    def hold_action(self) -> int:
        """The action that keeps the current aim (cell ``(G // 2, G // 2)``); always allowed."""
        return int(self._center_cell)

    def expected_safety(self, xy: np.ndarray) -> np.ndarray:
        """Privileged: P(truly safe touchdown) when aiming at site-frame ``xy`` ((n, 2) or
        (2,)), under the env's Gaussian navigation error (``nav_sigma_m``), from the
        scene's ALHAT truth at DEM resolution (:class:`hd_gym.envs.truth.TruthMap`)."""
        pts = np.asarray(xy, np.float64)
        out = self.source.truth.expected_safety(pts.reshape(-1, 2), self.config["nav_sigma_m"])
        return out if pts.ndim == 2 else out.reshape(())

    def action_expected_safety(self) -> np.ndarray:
        """Privileged: (n_actions,) :meth:`expected_safety` of every action's
        :meth:`action_targets` (what the oracle maximises)."""
        return self.expected_safety(self.action_targets())

    def action_targets(self) -> np.ndarray:
        """(n_actions, 2) site-frame points each discrete action would aim at now, after the
        mask correction and the divert-budget clamp exactly as :meth:`step` applies them."""
        mask = self.action_masks()
        n = self.grid_size * self.grid_size
        used = np.array([a if mask[a] else self._nearest_allowed(a, mask) for a in range(n)])
        return self._targets(used)[0]

    @property
    def episode(self) -> EpisodeScene | None:
        """The current episode's scene (site, seed, sun, start)."""
        return self._episode

    # ----------------------------------------------------------------- geometry

    def _aim(self) -> np.ndarray:
        return np.asarray(self.current_view.center_xy, np.float64)

    def _cell_divert(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per cell: whether its centre pixel sees the surface, its divert distance and its
        aim point (the hold cell: the aim itself).

        Computed once per view (action_masks() and step() both ask).
        """
        v = self.current_view
        if self._divert_view is v and self._divert is not None:
            return self._divert
        k, o = v.stride, v.offset
        r, c = (self._centers[:, 0] - o) // k, (self._centers[:, 1] - o) // k
        seen = v.valid[r, c].copy()
        xy = v.points[r, c, :2].astype(np.float64)
        aim = self._aim()
        h = self._center_cell
        seen[h], xy[h] = True, aim  # the hold cell keeps the aim
        d = np.hypot(xy[:, 0] - aim[0], xy[:, 1] - aim[1])
        self._divert_view, self._divert = v, (seen, np.where(seen, d, np.inf), xy)
        return self._divert

    def _targets(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Aim points (n, 2) and diverts (n,) of allowed ``cells``: an allowed cell sees the
        surface within the budget left (the hold cell is the aim itself), so none is clamped."""
        _, d, xy = self._cell_divert()
        return xy[cells], d[cells]

    def action_masks(self) -> np.ndarray:
        """bool (G*G,): cells that see the surface within the divert budget left.

        The hold cell ``(G // 2, G // 2)`` targets the aim itself (divert 0), so it is always
        allowed.
        """
        seen, d, _ = self._cell_divert()
        return seen & (d <= self._budget_left + 1e-9)

    def _nearest_allowed(self, cell: int, mask: np.ndarray) -> int:
        g = self.grid_size
        allowed = np.flatnonzero(mask)
        dr = allowed // g - cell // g
        dc = allowed % g - cell % g
        return int(allowed[np.argmin(dr * dr + dc * dc)])  # ties: lowest index

    def _nearest_valid_pixel(self, px: tuple[int, int]) -> tuple[int, int]:
        """``px`` when its map entry sees the surface, else the nearest stored pixel that does."""
        v = self.current_view
        if v.valid[v.index(px)]:
            return px
        rr, cc = np.nonzero(v.valid)
        rr, cc = rr * v.stride + v.offset, cc * v.stride + v.offset
        k = int(np.argmin((rr - px[0]) ** 2 + (cc - px[1]) ** 2))
        return int(rr[k]), int(cc[k])

    def _pixel_of_xy(
        self, xy: np.ndarray, guess: tuple[float, float] | None = None, radius: int = 6
    ) -> tuple[int, int]:
        """The valid (stored) pixel whose surface point is nearest ``xy`` (site frame).

        With a ``guess`` (row, col) only a (2 * radius + 1)^2 window of map entries around it
        is searched, widened to the whole image when the best lies on the window's edge.
        """
        v = self.current_view
        h, w = v.valid.shape
        if guess is not None:
            k = v.stride
            guess = ((guess[0] - v.offset) / k, (guess[1] - v.offset) / k)
            r0 = int(np.clip(round(guess[0]) - radius, 0, h - 1))
            c0 = int(np.clip(round(guess[1]) - radius, 0, w - 1))
            r1, c1 = min(r0 + 2 * radius + 1, h), min(c0 + 2 * radius + 1, w)
            win = (slice(r0, r1), slice(c0, c1))
        else:
            r0 = c0 = 0
            r1, c1 = h, w
            win = (slice(None), slice(None))
        with np.errstate(invalid="ignore"):
            d = np.sum((v.points[win][..., :2] - xy.astype(np.float32)) ** 2, axis=-1)
        d = np.where(v.valid[win], d, np.inf)
        k = int(np.argmin(d))
        r, c = r0 + k // d.shape[1], c0 + k % d.shape[1]
        edge = (r in (r0, r1 - 1) and 0 < r < h - 1) or (c in (c0, c1 - 1) and 0 < c < w - 1)
        if guess is not None and (edge or not np.isfinite(d.flat[k])):
            return self._pixel_of_xy(xy)
        return v.pixel((r, c))

    def _resolve(self, action: Any) -> tuple[tuple[int, int], dict[str, Any]]:
        """The target pixel of ``action`` and the correction info."""
        a = _as_index(action, self.grid_size * self.grid_size)
        mask = self.action_masks()
        used = a if mask[a] else self._nearest_allowed(a, mask)
        r, c = self._centers[used]
        return (int(r), int(c)), {"action_corrected": used != a, "requested_cell": a,
                                  "_cell": int(used)}  # fmt: skip

    # ---------------------------------------------------------------------- API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a new scene and take the first view centred on the start point.

        ``options={"scene": ...}`` forces the scene instead of drawing it: on the replay
        source a stored scene's name, its index in the store, or a dict with its ``name``;
        live, a dict with ``site``, ``scene_seed``, ``sun_incidence_deg`` and
        ``sun_azimuth_deg`` (a replay store's manifest row or
        :meth:`hd_gym.envs.precompute.SceneDraw.to_dict` serves both). The start jitter and
        the navigation error are drawn from the seed either way, in the same order, so one
        seed gives every agent (and both sources) the same start and the same dispersion.
        """
        super().reset(seed=seed, options=options)
        scene = (options or {}).get("scene")
        self._episode = (self.source.new_scene(self.np_random) if scene is None
                         else self.source.new_scene(self.np_random, scene=scene))  # fmt: skip
        self._nav_error = self.np_random.normal(0.0, 1.0, 2)  # the touchdown dispersion
        self._level = 0
        self._budget_left = float(self.config["divert_budget_m"])
        self._done = False
        self._view = self.source.view(0, np.asarray(self._episode.start_xy), self.np_random)
        self._last = {}
        return self._obs(), self._info()

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Divert to the chosen target and descend, or touch down at the last step.

        The touchdown step returns ``terminated=True, truncated=False``.
        """
        if self._view is None:
            raise RuntimeError("step() before reset(): call reset() first")
        if self._done:
            raise RuntimeError("the episode is over (touchdown): call reset()")
        cfg = self.config
        px, extra = self._resolve(action)
        v = self.current_view
        aim = self._aim()
        cell = extra.pop("_cell", None)
        clamped = False
        if cell is not None:  # an allowed grid cell: its aim point, within the budget
            t, dist = self._targets(np.array([cell]))
            target, divert = t[0].copy(), float(dist[0])
        else:  # a pixel (continuous action), pulled back onto the budget circle if beyond it
            e = v.index(px)
            target = v.points[e][:2].astype(np.float64) if v.valid[e] else aim.copy()
            divert = wanted = float(np.linalg.norm(target - aim))
            clamped = divert > self._budget_left + 1e-9
            if clamped:  # wanted > budget >= 0
                frac = self._budget_left / wanted
                target = aim + (target - aim) * frac
                divert = self._budget_left
                mid = 0.5 * (self.image_size - 1)  # views are centred on the aim point
                guess = (mid + (px[0] - mid) * frac, mid + (px[1] - mid) * frac)
                px = self._pixel_of_xy(target, guess)
        self._budget_left = max(self._budget_left - divert, 0.0)
        reward = -cfg["divert_cost"] * divert - cfg["step_cost"]
        g, k = self.grid_size, self._cell_px
        cell_px = (px[0] // k) * g + px[1] // k
        e = v.index(px)
        ps, ent = float(v.prob_safe[e]), float(v.entropy[e])
        step_info: dict[str, Any] = {
            **extra,
            "target_cell": int(cell_px if cell is None else cell),
            "target_px": (int(px[0]), int(px[1])),
            "target_xy": target.copy(),
            "divert_m": divert,
            "budget_clamped": bool(clamped),
            "prob_safe_at_target": ps,
            "entropy_at_target": ent,
        }
        terminated = self._level == self.descent_steps - 1
        if terminated:
            sigma = float(cfg["nav_sigma_m"])
            touchdown = target + self._nav_error * sigma
            truly = self.source.safe_at(touchdown)
            target_truth = self.source.safe_at(target)
            weight = {True: cfg["reward_safe"], False: cfg["reward_unsafe"]}.get(
                truly, cfg["reward_invalid"]
            )
            if cfg["reward_mode"] == "expected":  # training signal: the outcome's expectation
                es = float(self.expected_safety(target))
                weight = es * cfg["reward_safe"] + (1.0 - es) * cfg["reward_unsafe"]
                step_info["expected_safety_at_target"] = es
            reward += weight
            predicted = ps > 0.5
            called = predicted and ent <= self.entropy_threshold
            step_info.update(
                touchdown_xy=touchdown,
                truly_safe=truly,
                # the three outcomes of an episode (None: no ALHAT answer, counted as unsafe)
                target_predicted_safe=bool(predicted),
                target_truly_safe=target_truth,
                touchdown_truly_safe=truly,
                called_safe=bool(called),
                false_safe=bool(predicted and target_truth is not True),
                nav_loss=bool(target_truth is True and truly is not True),
                landed_safe=truly is True,
            )
            self._done = True
        else:
            self._level += 1
            self._view = self.source.view(self._level, target, self.np_random)
        self._last = {"aim_xy": aim, **step_info}
        return self._obs(), float(reward), bool(terminated), False, self._info(step_info, aim)

    def render(self) -> np.ndarray | None:
        """The rgb_array panel (image, safety, entropy; ground truth after touchdown)."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        from hd_gym.envs.panel import render_panel

        v = self.current_view
        touchdown = self._last.get("touchdown_xy") if self._done else None
        return render_panel(
            v,
            grid_size=self.grid_size,
            entropy_threshold=self.entropy_threshold,
            target_px=self._last.get("target_px") if self._done else None,
            touchdown_px=None if touchdown is None else self._pixel_of_xy(touchdown),
            done=self._done,
            title=self._title(),
        )

    def close(self) -> None:
        """Release the source (renderer, files)."""
        if self._source is not None:
            self._source.close()
            self._source = None
        super().close()

    # ---------------------------------------------------------------- helpers

    def _title(self) -> str:
        e = self._episode
        if e is None:
            return ""
        s = f"{e.site} seed {e.scene_seed} level {self.current_view.level}"
        if self._done:
            t = self._last.get("truly_safe")
            s += " | " + {True: "landed safe", False: "landed UNSAFE"}.get(t, "off the map")
        return s

    def _steps_left(self) -> int:
        return 0 if self._done else self.descent_steps - self._level

    def _obs(self) -> dict[str, np.ndarray]:
        v = self.current_view
        o = self.obs_size
        out: dict[str, np.ndarray] = {}
        if v.obs is not None and v.obs.shape[0] == o and v.obs.shape[-1] >= len(OBS_CHANNELS):
            for k, name in enumerate(OBS_CHANNELS):
                if name in self._maps:
                    out[name] = np.ascontiguousarray(v.obs[None, :, :, k])
        else:
            image, safety, ent = observation_maps(v.image, v.prob_safe, v.entropy, o)
            out = {"image": image[None].copy(), "safety": safety[None], "entropy": ent[None]}
            if "epistemic" in self._maps:
                out["epistemic"] = epistemic_u8(v.mutual_info, o)[None]
            out = {k: a for k, a in out.items() if k in self._maps}
        state = np.array(
            [v.altitude_m, v.gsd_m, self._steps_left(), self._budget_left,
             self._episode.sun_incidence_deg if self._episode else 0.0,
             v.viewing_angle_deg, v.visibility_ratio, self.entropy_threshold],
            np.float64,
        )  # fmt: skip
        state[np.isnan(state)] = 0.0  # +-inf is clipped to the bounds below
        state = np.clip(state, self._state_low, self._state_high).astype(np.float32)
        out["state"] = state
        return out

    def _info(self, step_info: dict | None = None, aim: np.ndarray | None = None) -> dict:
        e = self._episode
        assert e is not None
        info: dict[str, Any] = {
            "site": e.site,
            "scene_seed": int(e.scene_seed),
            "level": int(self.current_view.level),
            "aim_xy": (self._aim() if aim is None else aim).copy(),
            "divert_budget_left_m": float(self._budget_left),
            # stored scenes that failed to read and were left out (replay; 0 when live)
            "skipped_scenes": int(getattr(self.source, "skipped_scenes", 0)),
        }
        if step_info:
            info.update(step_info)
        return info


class BennuHDContinuousEnv(BennuHDEnv):
    """BennuHD with a continuous target: ``Box(-1, 1, (2,))`` image-plane offset.

    ``action = (dx, dy)``: the target pixel is the image centre plus ``dx`` half image sides
    to the right and ``dy`` half image sides down. A pixel that sees no surface is moved to the
    nearest one that does (``info["action_corrected"]``); a target beyond the divert budget is
    pulled back onto the budget circle (``info["budget_clamped"]``).
    """

    def _make_action_space(self) -> spaces.Space:
        return spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _resolve(self, action: Any) -> tuple[tuple[int, int], dict[str, Any]]:
        a = np.asarray(action, np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
            raise ValueError(
                f"action {action!r} is outside the action space Box(-1, 1, (2,)): pass two "
                "finite image-plane offsets in [-1, 1] (units of half the image side)"
            )
        s = self.image_size
        half = 0.5 * (s - 1)
        col = int(np.clip(np.rint(half + a[0] * 0.5 * s), 0, s - 1))
        row = int(np.clip(np.rint(half + a[1] * 0.5 * s), 0, s - 1))
        px = self._nearest_valid_pixel((row, col))
        return px, {"action_corrected": px != (row, col), "requested_px": (row, col)}


def _as_index(action: Any, n: int) -> int:
    """A discrete action as an int in [0, n), or ValueError."""
    a = np.asarray(action)
    if a.ndim != 0 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(
            f"action {action!r} is not an integer cell index: pass an int in [0, {n}) "
            "(cell (r, c) = r * grid_size + c)"
        )
    i = int(a)
    if not 0 <= i < n:
        raise ValueError(
            f"action {i} is outside Discrete({n}): pass a cell index in [0, {n}) "
            "(cell (r, c) = r * grid_size + c)"
        )
    return i

"""Landing-target selectors for ``BennuHD-v0``: hand-written policies with SB3's interface.

Every selector scores the ``G x G`` grid cells of the current view and returns the best
allowed one as the action ``r * G + c``. They all expose Stable-Baselines3's
``predict(observation, state=None, episode_start=None, deterministic=True)`` and accept single
or batched (vector-env) observations, so ``stable_baselines3.common.evaluation.evaluate_policy``
and :func:`agents.benchmark.run_benchmark` treat them exactly like trained policies.

- :class:`GreedySelector`: BICNet's MC-dropout map, optionally screened by the entropy
  threshold (entropy above it counts as unsafe), made footprint-aware by a min (erosion) or
  mean filter of radius ``lander radius + k * nav_sigma``, minus a divert-distance penalty,
  ties broken towards the current aim (the image centre). Works from the observation alone.
- :class:`RandomSelector`: uniform over the allowed cells (seeded).
- :class:`NadirSelector`: the hold cell ``(G // 2, G // 2)``, which keeps the current aim: no
  divert at any level.
- :class:`OracleSelector`: the upper bound for the same action set: the allowed action whose
  aim point has the highest probability of a truly safe touchdown under the env's navigation
  dispersion, from the full-resolution ALHAT truth (``env.action_expected_safety()``).

Action masks: pass ``action_masks=`` to :meth:`Selector.predict` (one ``(G*G,)`` bool array or
a batch of them), or :meth:`Selector.bind` the selector to an env (a gymnasium env or an SB3
``VecEnv``) and it calls ``action_masks()`` itself. Without either, the cells the observation
shows to be within the remaining divert budget are allowed.

Scales: observation pixel size in metres = ``gsd_m * image_size / obs_size`` (``gsd_m`` from
the observation's ``state``; ``image_size`` from the bound env's config, else the
``image_size`` argument, else 256). The observation stores ``safety = round(255 P(safe))`` and
``entropy = round(255 H / ln 2)``; thresholds are in nats like the checkpoint's.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

__all__ = [
    "DEFAULT_STATE_FIELDS",
    "ExpectedSafetySelector",
    "binary_entropy",
    "mc_spread",
    "LANDER_RADIUS_M",
    "Selector",
    "GreedySelector",
    "batch_observations",
    "cell_centres_px",
    "RandomSelector",
    "NadirSelector",
    "OracleSelector",
    "footprint_filter",
    "footprint_radius_m",
    "state_fields",
    "state_value",
]

LANDER_RADIUS_M = 0.175  # the paper's 35 cm lander
DEFAULT_STATE_FIELDS: tuple[str, ...] = (
    "altitude_m",
    "gsd_m",
    "steps_left",
    "divert_budget_left_m",
    "sun_incidence_deg",
    "viewing_angle_deg",
    "visibility_ratio",
    "entropy_threshold",
)
SCREENED_WEIGHT = 0.01  # weight of the unscreened map in the screened greedy score
DEFAULTS = {"image_size": 256, "grid_size": 16, "nav_sigma_m": 0.3}

_STATE_FIELDS: tuple[str, ...] | None = None


def state_fields() -> tuple[str, ...]:
    """The order of the observation's ``state`` vector (the env's ``STATE_FIELDS``)."""
    global _STATE_FIELDS
    if _STATE_FIELDS is None:
        try:
            from hd_gym.envs.bennu_hd import STATE_FIELDS
        except ImportError:  # the env module is not importable: the documented order
            STATE_FIELDS = DEFAULT_STATE_FIELDS
        _STATE_FIELDS = tuple(STATE_FIELDS)
    return _STATE_FIELDS


def state_value(state: np.ndarray, name: str) -> np.ndarray:
    """Field ``name`` of one ``state`` vector (a scalar array) or of a batch ``(n, F)``."""
    return np.asarray(state, np.float64)[..., state_fields().index(name)]


def footprint_radius_m(nav_sigma_m: float, k: float = 2.0) -> float:
    """Radius of the area a touchdown aimed at a point may hit: lander radius + k sigma."""
    return LANDER_RADIUS_M + k * float(nav_sigma_m)


@functools.lru_cache(maxsize=64)
def _disc(radius_px: float) -> np.ndarray:
    """The footprint disc kernel (cached: one radius per env config; read-only)."""
    r = max(int(math.ceil(radius_px - 1e-9)), 0)
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    disc = ((yy * yy + xx * xx) <= max(radius_px, 0.0) ** 2 + 1e-9).astype(np.uint8)
    disc.flags.writeable = False
    return disc


def footprint_filter(score: np.ndarray, radius_px: float, mode: str = "min") -> np.ndarray:
    """Footprint-aware version of a per-pixel score map in [0, 1].

    ``mode="min"``: erosion by a disc of ``radius_px`` (the worst pixel the lander may touch);
    ``"mean"``: the disc's mean (the expected fraction of safe touchdown points). Outside the
    image counts as 0 (unsafe).
    """
    s = np.ascontiguousarray(score, np.float32)
    kernel = _disc(radius_px)
    if kernel.size == 1:
        return s.copy()
    if mode == "min":
        return cv2.erode(s, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
    if mode == "mean":
        k = kernel.astype(np.float32) / float(kernel.sum())
        return cv2.filter2D(s, -1, k, borderType=cv2.BORDER_CONSTANT)
    raise ValueError(f"footprint must be 'min' or 'mean', got {mode!r}")


def _sample(img: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at fractional pixel coordinates."""
    h, w = img.shape
    r = np.clip(rows, 0, h - 1)
    c = np.clip(cols, 0, w - 1)
    r0 = np.clip(np.floor(r).astype(int), 0, h - 2) if h > 1 else np.zeros_like(r, int)
    c0 = np.clip(np.floor(c).astype(int), 0, w - 2) if w > 1 else np.zeros_like(c, int)
    fr = r - r0 if h > 1 else np.zeros_like(r)
    fc = c - c0 if w > 1 else np.zeros_like(c)
    r1 = np.minimum(r0 + 1, h - 1)
    c1 = np.minimum(c0 + 1, w - 1)
    top = img[r0, c0] * (1 - fc) + img[r0, c1] * fc
    bot = img[r1, c0] * (1 - fc) + img[r1, c1] * fc
    return top * (1 - fr) + bot * fr


@functools.lru_cache(maxsize=64)
def cell_centres_px(
    grid_size: int, size: int, image_size: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Row and column coordinates (``(G*G,)`` each, action order ``r * G + c``) of the cell
    centres on a map of ``size`` pixels (pixel centres at integers).

    The env's cell centre is the full-resolution pixel ``r * (S // G) + (S // G) // 2`` of the
    ``image_size`` S image; on a map of another ``size`` (the INTER_AREA-downsampled
    observation) that pixel lies at ``(p + 0.5) * size / S - 0.5``. The hold cell
    ``(G // 2, G // 2)`` aims at the view centre, ``(size - 1) / 2``.
    """
    s = int(image_size) if image_size else int(size)
    cell = s // grid_size
    full = np.arange(grid_size, dtype=np.float64) * cell + cell // 2
    centre = (full + 0.5) * size / s - 0.5
    rows, cols = np.meshgrid(centre, centre, indexing="ij")
    rows, cols = rows.ravel(), cols.ravel()
    hold = (grid_size // 2) * grid_size + grid_size // 2
    rows[hold] = cols[hold] = (size - 1) / 2.0
    rows.flags.writeable = cols.flags.writeable = False  # cached: shared by every call
    return rows, cols


def _unwrap(env: Any) -> Any:
    return getattr(env, "unwrapped", env)


def _is_vec_env(env: Any) -> bool:
    return hasattr(env, "env_method") and hasattr(env, "num_envs")


def _env_call(env: Any, name: str) -> list[Any]:
    """Call ``name()`` on every sub-env of ``env`` (one-element list for a plain env)."""
    if _is_vec_env(env):
        return list(env.env_method(name))
    try:
        fn = env.get_wrapper_attr(name)
    except AttributeError:
        fn = getattr(_unwrap(env), name)
    return [fn()]


def _env_config(env: Any) -> Mapping[str, Any]:
    """The bound env's configuration as a mapping (empty when unknown)."""
    if env is None:
        return {}
    if _is_vec_env(env):
        try:
            cfg = env.get_attr("config", [0])[0]
        except (AttributeError, Exception):  # noqa: BLE001 - any vec-env failure: unknown
            return {}
    else:
        cfg = getattr(_unwrap(env), "config", None)
    if cfg is None:
        return {}
    if isinstance(cfg, Mapping):
        return cfg
    if hasattr(cfg, "__dataclass_fields__"):
        return {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}
    return vars(cfg) if hasattr(cfg, "__dict__") else {}


class Selector:
    """Base class: turns observations into grid-cell actions with SB3's ``predict``.

    Subclasses implement :meth:`scores` (one observation -> ``(G*G,)`` float scores, higher is
    better); :meth:`predict` masks them, breaks ties towards the image centre and returns the
    argmax per observation.
    """

    name = "selector"

    def __init__(
        self,
        *,
        grid_size: int | None = None,
        image_size: int | None = None,
        nav_sigma_m: float | None = None,
        k_sigma: float = 2.0,
        divert_weight: float = 0.005,
        env: Any = None,
    ) -> None:
        self._grid_size = grid_size
        self._image_size = image_size
        self._nav_sigma_m = nav_sigma_m
        self.k_sigma = float(k_sigma)
        self.divert_weight = float(divert_weight)
        self.env: Any = None
        if env is not None:
            self.bind(env)

    # -- configuration --------------------------------------------------------------------
    def bind(self, env: Any) -> Selector:
        """Use ``env`` (gymnasium env or SB3 VecEnv) for action masks and its config."""
        self.env = env
        return self

    def reset(self, seed: int | None = None) -> None:
        """Start of a new episode (stateless selectors ignore it)."""

    def _cfg(self, key: str) -> Any:
        explicit = {
            "grid_size": self._grid_size,
            "image_size": self._image_size,
            "nav_sigma_m": self._nav_sigma_m,
        }[key]
        if explicit is not None:
            return explicit
        value = _env_config(self.env).get(key)
        return DEFAULTS[key] if value is None else value

    @property
    def grid_size(self) -> int:
        if self._grid_size is None and self.env is not None:
            space = getattr(self.env, "action_space", None)
            n = getattr(space, "n", None)
            if n is not None:
                return int(round(math.sqrt(int(n))))
        return int(self._cfg("grid_size"))

    @property
    def image_size(self) -> int:
        return int(self._cfg("image_size"))

    @property
    def nav_sigma_m(self) -> float:
        return float(self._cfg("nav_sigma_m"))

    @property
    def footprint_m(self) -> float:
        """Footprint radius in metres: lander radius + k_sigma * nav_sigma."""
        return footprint_radius_m(self.nav_sigma_m, self.k_sigma)

    # -- geometry -------------------------------------------------------------------------
    def obs_pixel_m(self, obs: Mapping[str, np.ndarray]) -> float:
        """Metres per observation pixel of one observation."""
        size = int(np.shape(obs["safety"])[-1])
        gsd = float(state_value(obs["state"], "gsd_m"))
        return gsd * self.image_size / size

    def divert_m(self, obs: Mapping[str, np.ndarray], grid_size: int) -> np.ndarray:
        """Distance (m) from the current aim (image centre) to each cell centre, ``(G*G,)``."""
        size = int(np.shape(obs["safety"])[-1])
        rows, cols = cell_centres_px(grid_size, size, self.image_size)
        mid = (size - 1) / 2.0
        return np.hypot(rows - mid, cols - mid) * self.obs_pixel_m(obs)

    def observation_mask(self, obs: Mapping[str, np.ndarray], grid_size: int) -> np.ndarray:
        """Cells within the remaining divert budget, from the observation alone."""
        budget = float(state_value(obs["state"], "divert_budget_left_m"))
        d = self.divert_m(obs, grid_size)
        mask = d <= budget + 1e-6
        mask[(grid_size // 2) * grid_size + grid_size // 2] = True  # as the env: always allowed
        return mask

    # -- scoring --------------------------------------------------------------------------
    def scores(self, obs: Mapping[str, np.ndarray], index: int = 0) -> np.ndarray:
        """Scores ``(G*G,)`` of one observation (``index``: its position in the batch)."""
        raise NotImplementedError

    def select(
        self, obs: Mapping[str, np.ndarray], mask: np.ndarray | None = None, index: int = 0
    ) -> int:
        """The chosen cell for one (unbatched) observation."""
        g = self.grid_size
        if mask is None:
            mask = self.observation_mask(obs, g)
        mask = np.asarray(mask, bool).reshape(-1)
        if mask.size != g * g:
            raise ValueError(f"action mask has {mask.size} entries, expected {g * g}")
        score = np.asarray(self.scores(obs, index), np.float64).reshape(-1)
        divert = self.divert_m(obs, g)
        # tie-break towards the current aim
        score = score - 1e-9 * divert / max(self.obs_pixel_m(obs), 1e-12)
        if not mask.any():  # nothing allowed: stay on the aim
            return int(np.argmin(divert))
        score = np.where(mask, score, -np.inf)
        return int(np.argmax(score))

    # -- SB3 interface --------------------------------------------------------------------
    def _masks_from_env(self, n: int) -> list[np.ndarray] | None:
        if self.env is None:
            return None
        try:
            masks = _env_call(self.env, "action_masks")
        except AttributeError:
            return None
        if len(masks) != n:
            return None
        return [np.asarray(m, bool) for m in masks]

    def predict(
        self,
        observation: Mapping[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        action_masks: np.ndarray | None = None,
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``: actions for one observation (shape ``()``) or a batch
        (shape ``(n,)``), and the (unused) recurrent ``state``."""
        safety = np.asarray(observation["safety"])
        batched = safety.ndim == 4
        n = safety.shape[0] if batched else 1
        if episode_start is not None and batched:
            for i in np.flatnonzero(np.asarray(episode_start, bool)):
                self._episode_start(int(i))
        if action_masks is not None:
            am = np.asarray(action_masks, bool)
            masks: list[np.ndarray | None] = list(am.reshape(n, -1))
        else:
            from_env = self._masks_from_env(n)
            masks = list(from_env) if from_env is not None else [None] * n
        actions = np.empty(n, np.int64)
        for i in range(n):
            obs_i = (
                {k: np.asarray(v)[i] for k, v in observation.items()} if batched else observation
            )
            actions[i] = self.select(obs_i, masks[i], index=i)
        return (actions if batched else actions.reshape(())), state

    def _episode_start(self, index: int) -> None:
        """Hook: sub-env ``index`` starts a new episode."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def _decode_prob(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.asarray(obs["safety"], np.float32).reshape(np.shape(obs["safety"])[-2:]) / 255.0


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """h(p) = -p ln p - (1 - p) ln(1 - p) in nats (0 at p = 0 and 1)."""
    q = np.clip(np.asarray(p, np.float64), 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(q * np.log(q) + (1.0 - q) * np.log1p(-q))
    return np.nan_to_num(h, nan=0.0).astype(np.float32)


def _decode_entropy_nats(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """The predictive entropy map; without an ``entropy`` observation h(P(safe)), which is the
    same thing for two classes (docs/perception.md)."""
    if "entropy" not in obs:
        return binary_entropy(_decode_prob(obs))
    e = np.asarray(obs["entropy"], np.float32).reshape(np.shape(obs["entropy"])[-2:])
    return e / 255.0 * math.log(2.0)


def _decode_epistemic_nats(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """The mutual-information map (nats); ValueError when the observation has none."""
    if "epistemic" not in obs:
        raise ValueError(
            "this selector needs the observation's 'epistemic' map: make the env "
            "with uncertainty_maps including 'epistemic' (the default)"
        )
    e = np.asarray(obs["epistemic"], np.float32).reshape(np.shape(obs["epistemic"])[-2:])
    return e / 255.0 * math.log(2.0)


def mc_spread(p: np.ndarray, mutual_info: np.ndarray) -> np.ndarray:
    """The standard deviation of the per-sample P(safe) implied by the mean ``p`` and the
    mutual information: to second order in the spread, I = Var / (2 p (1 - p)) for two
    classes, so sigma = sqrt(2 p (1 - p) I)."""
    q = np.clip(np.asarray(p, np.float64), 0.0, 1.0)
    return np.sqrt(np.maximum(2.0 * q * (1.0 - q) * np.asarray(mutual_info, np.float64), 0.0))


class GreedySelector(Selector):
    """The best cell of BICNet's footprint-filtered (and optionally screened) safety map.

    Score of a cell: the footprint filter (``"min"`` erosion or ``"mean"``) of P(safe) at its
    centre (``min`` adds 0.1 x the mean, so cells whose worst pixel ties are ranked by their
    average) minus ``divert_weight`` per metre of divert. With ``use_uncertainty`` only pixels
    the screened prediction calls safe keep their P (P > 0.5 and predictive entropy at most the
    threshold: ``threshold`` in nats, default the observation's ``entropy_threshold``, else the
    bound env's); the rest count as unsafe (P = 0). 0.01 x the unscreened score is added so
    that a view screened everywhere is still ranked by P(safe).
    """

    def __init__(
        self,
        use_uncertainty: bool = True,
        footprint: str = "min",
        divert_weight: float = 0.005,
        threshold: float | None = None,
        *,
        k_sigma: float = 2.0,
        **kw: Any,
    ) -> None:
        if footprint not in ("min", "mean"):
            raise ValueError(f"footprint must be 'min' or 'mean', got {footprint!r}")
        super().__init__(divert_weight=divert_weight, k_sigma=k_sigma, **kw)
        self.use_uncertainty = bool(use_uncertainty)
        self.footprint = footprint
        self.threshold = threshold
        self.name = "greedy-uncertainty" if use_uncertainty else "greedy"

    def entropy_threshold(self, obs: Mapping[str, np.ndarray]) -> float:
        """The screening threshold (nats) for one observation."""
        if self.threshold is not None:
            return float(self.threshold)
        if "entropy_threshold" in state_fields():
            t = float(state_value(obs["state"], "entropy_threshold"))
            if math.isfinite(t) and t > 0:
                return t
        if self.env is not None and not _is_vec_env(self.env):
            t = getattr(_unwrap(self.env), "entropy_threshold", None)
            if t is not None:
                return float(t)
        return math.log(2.0)  # nothing to screen with: screen nothing

    def safety_map(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Per-pixel P(safe) at observation resolution, screened when ``use_uncertainty``."""
        p = _decode_prob(obs)
        if self.use_uncertainty:
            # the paper's screened prediction: safe only where P > 0.5 and the entropy is at
            # or below the threshold; everything else (uncertain or confidently unsafe) is 0
            unsafe = (_decode_entropy_nats(obs) > self.entropy_threshold(obs)) | (p <= 0.5)
            p = np.where(unsafe, 0.0, p)
        return p.astype(np.float32)

    def _footprint_score(self, p: np.ndarray, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        radius_px = self.footprint_m / max(self.obs_pixel_m(obs), 1e-9)
        rows, cols = cell_centres_px(self.grid_size, p.shape[0], self.image_size)
        mean = _sample(footprint_filter(p, radius_px, "mean"), rows, cols)
        if self.footprint == "min":
            return _sample(footprint_filter(p, radius_px, "min"), rows, cols) + 0.1 * mean
        return mean

    def scores(self, obs: Mapping[str, np.ndarray], index: int = 0) -> np.ndarray:
        score = self._footprint_score(self.safety_map(obs), obs)
        if self.use_uncertainty:
            # where everything is screened, rank by the unscreened map (a small weight keeps
            # any certain safe cell ahead of every uncertain one)
            score = score + SCREENED_WEIGHT * self._footprint_score(_decode_prob(obs), obs)
        return score - self.divert_weight * self.divert_m(obs, self.grid_size)

    def __repr__(self) -> str:
        return (
            f"GreedySelector(use_uncertainty={self.use_uncertainty}, "
            f"footprint={self.footprint!r}, divert_weight={self.divert_weight})"
        )


class ExpectedSafetySelector(Selector):
    """The cell whose aim has the highest expected safety under the navigation dispersion.

    BICNet's P(safe) per pixel is the probability that ALHAT calls a lander centred there safe
    (the footprint is in the label), so the probability of a safe touchdown aimed at a point is
    P blurred by the touchdown Gaussian: a Gaussian filter of ``sigma_scale * nav_sigma_m`` in
    observation pixels (outside the image counts as unsafe), sampled at the cell centres,
    minus ``divert_weight`` per metre of divert. ``lower_bound`` > 0 first lowers every pixel
    by that many MC standard deviations (:func:`mc_spread` of the observation's ``epistemic``
    map), which makes it a lower-confidence-bound selector.
    """

    def __init__(self, divert_weight: float = 0.005, *, sigma_scale: float = 1.0,
                 lower_bound: float = 0.0, **kw: Any) -> None:  # fmt: skip
        if not sigma_scale > 0 or not lower_bound >= 0:
            raise ValueError(f"sigma_scale must be > 0 and lower_bound >= 0, got {sigma_scale}, "
                             f"{lower_bound}")  # fmt: skip
        super().__init__(divert_weight=divert_weight, **kw)
        self.sigma_scale = float(sigma_scale)
        self.lower_bound = float(lower_bound)
        self.name = "lcb" if lower_bound > 0 else "expected-safety"

    def safety_map(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Per-pixel P(safe), lowered by ``lower_bound`` MC standard deviations."""
        p = _decode_prob(obs)
        if self.lower_bound > 0:
            p = np.clip(p - self.lower_bound * mc_spread(p, _decode_epistemic_nats(obs)), 0, 1)
        return np.asarray(p, np.float32)

    def scores(self, obs: Mapping[str, np.ndarray], index: int = 0) -> np.ndarray:
        p = self.safety_map(obs)
        sigma_px = self.sigma_scale * self.nav_sigma_m / max(self.obs_pixel_m(obs), 1e-9)
        blurred = cv2.GaussianBlur(p, (0, 0), sigmaX=max(sigma_px, 1e-3),
                                   borderType=cv2.BORDER_CONSTANT)  # fmt: skip
        rows, cols = cell_centres_px(self.grid_size, p.shape[0], self.image_size)
        return _sample(blurred, rows, cols) - self.divert_weight * self.divert_m(
            obs, self.grid_size
        )

    def __repr__(self) -> str:
        return (
            f"ExpectedSafetySelector(divert_weight={self.divert_weight}, "
            f"sigma_scale={self.sigma_scale}, lower_bound={self.lower_bound})"
        )


class RandomSelector(Selector):
    """Uniformly random among the allowed cells (seeded)."""

    name = "random"

    def __init__(self, seed: int | None = 0, **kw: Any) -> None:
        super().__init__(**kw)
        self._seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def scores(self, obs: Mapping[str, np.ndarray], index: int = 0) -> np.ndarray:
        g = self.grid_size
        return self.rng.random(g * g)


class NadirSelector(Selector):
    """The cell under the current aim (no divert): cell ``(G // 2, G // 2)`` when allowed."""

    name = "nadir"

    def scores(self, obs: Mapping[str, np.ndarray], index: int = 0) -> np.ndarray:
        g = self.grid_size
        score = np.zeros(g * g)
        score[(g // 2) * g + g // 2] = 1.0
        return score - 1e-3 * self.divert_m(obs, g)


class OracleSelector(Selector):
    """The upper bound for the same action set: it knows the truth and the dispersion.

    Scores every action by ``env.action_expected_safety()``: the probability that a touchdown
    aimed where that action aims (after the env's mask correction and budget clamp) lands on a
    truly safe DEM cell under the env's Gaussian navigation error, from the full-resolution
    ALHAT truth. At the last decision that is the best any policy with this action set can do
    in expectation; before it, the oracle is greedy in the same quantity (the view it diverts
    to is centred on its choice). Ties go to the smaller divert. Must be bound to an env.
    """

    name = "oracle"

    def __init__(self, divert_weight: float = 0.0, **kw: Any) -> None:
        super().__init__(divert_weight=divert_weight, **kw)
        self._truth: list[np.ndarray] | None = None

    def predict(self, observation, state=None, episode_start=None, deterministic=True,
                action_masks=None):  # fmt: skip
        if self.env is None:
            raise RuntimeError("OracleSelector needs an env: make_agent('oracle', env=env)")
        self._truth = [np.asarray(t, np.float64) for t in
                       _env_call(self.env, "action_expected_safety")]  # fmt: skip
        try:
            return super().predict(observation, state, episode_start, deterministic, action_masks)
        finally:
            self._truth = None

    def scores(self, obs: Mapping[str, np.ndarray], index: int = 0) -> np.ndarray:
        assert self._truth is not None
        score = self._truth[index]
        return score - self.divert_weight * self.divert_m(obs, self.grid_size)


def batch_observations(observations: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack single observations into one batched observation dict."""
    return {k: np.stack([np.asarray(o[k]) for o in observations]) for k in observations[0]}

"""Training-time augmentation of what perception reports: :class:`PerceptionShift`.

BICNet's P(safe) is calibrated on the sites it was trained on and shifted on an unseen one.
:class:`PerceptionShift` re-draws that calibration once per episode: every view's P(safe)
becomes ``sigmoid(a logit(P) + b)`` with ``log a ~ U(-t, t)`` and ``b ~ U(-d, d)``, and the
predictive entropy map follows (for two classes it is ``h(P)``). The ranking of the pixels
within a view is kept, their values are not, so a policy trained under it cannot lean on the
absolute values of P. The ``epistemic`` map (mutual information) is left as it is: it needs
the MC samples. For training only: every reported number comes from unshifted envs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from agents.selectors import binary_entropy
from hd_gym.envs.observation import LN2, to_u8

__all__ = ["PerceptionShift", "make_shifted_env", "shift_probability"]

_EPS = 1.0 / 512.0  # half a uint8 step: P of 0 or 255 stays finite in logit space


def shift_probability(p: np.ndarray, a: float, b: float) -> np.ndarray:
    """``sigmoid(a logit(p) + b)`` elementwise (``p`` clipped half a uint8 step off 0 and 1)."""
    q = np.clip(np.asarray(p, np.float64), _EPS, 1.0 - _EPS)
    z = a * (np.log(q) - np.log1p(-q)) + b
    return 1.0 / (1.0 + np.exp(-z))


class PerceptionShift(gym.Wrapper):
    """Per episode, a random monotone recalibration of the observed P(safe) (and entropy).

    ``temperature``: ``t`` in ``log a ~ U(-t, t)``; ``bias``: ``d`` in ``b ~ U(-d, d)`` (logit
    units). The draw comes from the wrapper's own generator, seeded by ``reset(seed=...)``,
    so the same seed gives the same shift; ``info["perception_shift"]`` holds ``(a, b)``.
    """

    def __init__(self, env: gym.Env, temperature: float = 0.5, bias: float = 1.0) -> None:
        super().__init__(env)
        if not (temperature >= 0 and bias >= 0):
            raise ValueError(f"temperature and bias must be >= 0, got {temperature}, {bias}")
        self.temperature = float(temperature)
        self.bias = float(bias)
        self._rng = np.random.default_rng()
        self.shift = (1.0, 0.0)

    def _apply(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        a, b = self.shift
        out = dict(obs)
        p = shift_probability(np.asarray(obs["safety"], np.float64) / 255.0, a, b)
        out["safety"] = to_u8(255.0 * p)
        if "entropy" in obs:  # encoded as the env encodes it: [0, ln 2] on 0..255
            out["entropy"] = to_u8(255.0 / LN2 * binary_entropy(out["safety"] / 255.0))
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        if seed is not None:
            self._rng = np.random.default_rng([seed, 0x5A1F])
        obs, info = self.env.reset(seed=seed, options=options)
        t, d = self.temperature, self.bias
        self.shift = (math.exp(self._rng.uniform(-t, t)), float(self._rng.uniform(-d, d)))
        return self._apply(obs), {**info, "perception_shift": self.shift}

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._apply(obs), reward, terminated, truncated, info

    def action_masks(self) -> np.ndarray:
        return np.asarray(self.env.unwrapped.action_masks(), bool)  # type: ignore[attr-defined]


def make_shifted_env(
    shift: tuple[float, float], env_id: str, make_env: Callable[..., Any] | None, **kwargs: Any
) -> gym.Env:
    """An env (``make_env(**kwargs)``, default ``gym.make(env_id)``) under
    ``PerceptionShift(temperature, bias) = shift``."""
    if make_env is None:
        from agents.registry import make_bennu_env

        env = make_bennu_env(env_id, **kwargs)
    else:
        env = make_env(**kwargs)
    return PerceptionShift(env, *shift)

"""Wrappers for analysing BennuHD episodes.

:class:`FullMapsInInfo` copies the current view's full-resolution float maps (and, when asked,
the privileged ground truth) into ``info`` after every reset and step, so evaluation code that
only sees ``info`` (e.g. a vector env's) can score the perception at full resolution.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["FullMapsInInfo"]


class FullMapsInInfo(gym.Wrapper):
    """Put ``prob_safe``, ``entropy``, ``mutual_info`` (S x S float32) into ``info["maps"]``.

    With ``ground_truth=True`` also ``info["maps"]["label"]`` (uint8 1/0/255), which is
    privileged: a policy must not see it. The maps belong to the view the *next* action
    decides on (after touchdown: the last view).
    """

    def __init__(self, env: gym.Env, *, ground_truth: bool = False) -> None:
        super().__init__(env)
        self.ground_truth = bool(ground_truth)

    def _maps(self) -> dict[str, np.ndarray]:
        base = self.env.unwrapped
        maps = base.perception()  # type: ignore[attr-defined]
        if self.ground_truth:
            maps["label"] = base.ground_truth()  # type: ignore[attr-defined]
        return maps

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset and add the maps."""
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "maps": self._maps()}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step and add the maps."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "maps": self._maps()}

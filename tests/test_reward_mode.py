"""reward_mode='expected': the touchdown reward's expectation under the dispersion."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import hd_gym  # noqa: F401 - registers the envs
from hd_gym.envs.config import QUICK_CONFIG, make_config


def _episode(mode: str, seed: int) -> tuple[float, dict, gym.Env]:
    env = gym.make("BennuHD-v0", config={**QUICK_CONFIG, "torch_threads": 1,
                                         "reward_mode": mode, "sites": ("osprey",)})  # fmt: skip
    env.reset(seed=seed)
    total, done, info = 0.0, False, {}
    while not done:
        _, r, done, _, info = env.step(env.unwrapped.hold_action)
        total += r
    return total, info, env


def test_expected_reward_is_the_outcome_weight_averaged_over_the_dispersion() -> None:
    for seed in (0, 1, 2):
        r_t, info_t, env_t = _episode("touchdown", seed)
        r_e, info_e, env_e = _episode("expected", seed)
        # the same episode: same target and touchdown, the same real outcome reported
        assert np.array_equal(info_t["touchdown_xy"], info_e["touchdown_xy"])
        assert info_t["landed_safe"] == info_e["landed_safe"]
        cfg = env_e.unwrapped.config
        es = info_e["expected_safety_at_target"]
        assert es == pytest.approx(float(env_e.unwrapped.expected_safety(info_e["target_xy"])))
        costs = -cfg["step_cost"] * cfg["descent_steps"]  # the hold action never diverts
        assert r_e == pytest.approx(costs + es * cfg["reward_safe"]
                                    + (1 - es) * cfg["reward_unsafe"])  # fmt: skip
        weight = {True: cfg["reward_safe"], False: cfg["reward_unsafe"]}.get(
            info_t["truly_safe"], cfg["reward_invalid"])  # fmt: skip
        assert r_t == pytest.approx(costs + weight)
        env_t.close()
        env_e.close()


def test_reward_mode_is_validated() -> None:
    assert make_config()["reward_mode"] == "touchdown"
    with pytest.raises(ValueError, match="reward_mode"):
        make_config(reward_mode="shaped")

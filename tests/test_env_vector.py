"""BennuHD-v0 in vector envs: Gymnasium sync/async and SB3 SubprocVecEnv."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import hd_gym  # noqa: F401 - registers the envs

SMALL = dict(
    extent_m=12.8,
    resolution_m=0.05,
    image_size=64,
    obs_size=32,
    grid_size=8,
    mc_samples=1,
    torch_threads=1,
)
# numba's OpenMP pool (used by the renderer) refuses to run in a child forked after it ran in
# the parent, so subprocess vector envs use "spawn" (or "forkserver"); a spawned child has not
# imported hd_gym, hence the "hd_gym:" namespace in the id.
ENV_ID = "hd_gym:BennuHD-v0"


def _rollout(envs: gym.vector.VectorEnv, seed: int) -> tuple[dict, np.ndarray]:
    obs, _ = envs.reset(seed=seed)
    rewards = []
    for _ in range(3):
        obs, r, *_ = envs.step(np.array([27, 36]))
        rewards.append(r)
    return obs, np.array(rewards)


def test_sync_vector_env() -> None:
    sync = gym.make_vec("BennuHD-v0", num_envs=2, vectorization_mode="sync", **SMALL)
    try:
        obs, r = _rollout(sync, seed=5)
        assert obs["image"].shape == (2, 1, 32, 32) and r.shape == (3, 2)
        assert np.all(r[:2] <= 0)  # costs only before touchdown
    finally:
        sync.close()


def test_sync_and_async_vector_envs_agree() -> None:
    sync = gym.make_vec("BennuHD-v0", num_envs=2, vectorization_mode="sync", **SMALL)
    asyn = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="async",
                        vector_kwargs={"context": "spawn"}, **SMALL)  # fmt: skip
    try:
        assert sync.single_action_space == gym.spaces.Discrete(64)
        o1, r1 = _rollout(sync, seed=5)
        o2, r2 = _rollout(asyn, seed=5)
        assert o1["image"].shape == (2, 1, 32, 32)
        assert all(np.array_equal(o1[k], o2[k]) for k in o1)
        assert np.allclose(r1, r2)
        assert r1.shape == (3, 2) and np.all(r1[:2] <= 0)  # costs only before touchdown
    finally:
        sync.close()
        asyn.close()


def test_sb3_subproc_vec_env() -> None:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = make_vec_env(ENV_ID, n_envs=2, seed=3, vec_env_cls=SubprocVecEnv,
                        vec_env_kwargs={"start_method": "spawn"}, env_kwargs=SMALL)  # fmt: skip
    try:
        obs = venv.reset()
        assert obs["safety"].shape == (2, 1, 32, 32) and obs["state"].dtype == np.float32
        masks = venv.env_method("action_masks")
        assert len(masks) == 2 and masks[0].shape == (64,)
        done = np.zeros(2, bool)
        for _ in range(3):
            obs, r, done, infos = venv.step(np.array([0, 63]))
        assert done.all() and all("truly_safe" in i for i in infos)
    finally:
        venv.close()

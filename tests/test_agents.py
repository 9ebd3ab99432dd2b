"""Tests of the agents package: selectors, the SB3 interface and training.

Selectors are tested on hand-made observations; training on a small fake env with the real
env's spaces and info keys (fast); the nadir and oracle selectors also on a tiny real
``BennuHD-v0`` (live source, ``QUICK_CONFIG``). The benchmark has its own tests
(``tests/test_benchmark.py``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from agents import (
    GreedySelector,
    NadirSelector,
    OracleSelector,
    RandomSelector,
    make_agent,
    parse_agent_list,
)
from agents.registry import make_bennu_env
from agents.selectors import (
    batch_observations,
    cell_centres_px,
    footprint_filter,
    state_fields,
)
from agents.stats import wilson_interval
from hd_gym.envs.config import QUICK_CONFIG

TINY = {**QUICK_CONFIG, "torch_threads": 1}
G, S, IMG = 8, 32, 64


def make_obs(
    safety: np.ndarray,
    entropy: np.ndarray | None = None,
    *,
    gsd_m: float = 0.05,
    budget_m: float = 10.0,
    threshold: float = 0.3,
) -> dict[str, np.ndarray]:
    """An observation dict in the env's layout from float P(safe) and entropy (nats) maps."""
    values = {
        "altitude_m": 10.0,
        "gsd_m": gsd_m,
        "steps_left": 1.0,
        "divert_budget_left_m": budget_m,
        "sun_incidence_deg": 45.0,
        "viewing_angle_deg": 0.0,
        "visibility_ratio": 1.0,
        "entropy_threshold": threshold,
    }
    if entropy is None:
        entropy = np.zeros_like(safety)
    return {
        "image": np.full((1, *safety.shape), 128, np.uint8),
        "safety": np.rint(255 * np.clip(safety, 0, 1)).astype(np.uint8)[None],
        "entropy": np.rint(255 * np.clip(entropy / math.log(2), 0, 1)).astype(np.uint8)[None],
        "state": np.array([values[f] for f in state_fields()], np.float32),
    }


def cell_rc(action: Any) -> tuple[int, int]:
    return divmod(int(action), G)


def obs_cell_slice(r: int, c: int) -> tuple[slice, slice]:
    k = S // G
    return slice(r * k, (r + 1) * k), slice(c * k, (c + 1) * k)


def greedy(**kw: Any) -> GreedySelector:
    kw.setdefault("grid_size", G)
    kw.setdefault("image_size", IMG)
    return GreedySelector(**kw)


# ----------------------------------------------------------------------------- Wilson


@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"),
    [
        (0, 10, 0.0, 0.2775),
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (1, 20, 0.0089, 0.2361),
        (50, 100, 0.4038, 0.5962),
    ],
)
def test_wilson_interval_known_values(k: int, n: int, lo: float, hi: float) -> None:
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-4)


def test_wilson_interval_edge_cases() -> None:
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    lo, hi = wilson_interval(7, 30)
    assert lo < 7 / 30 < hi


# -------------------------------------------------------------------------- selectors


def test_cell_centres_match_the_env_convention() -> None:
    rows, cols = cell_centres_px(G, IMG, IMG)
    k = IMG // G
    assert rows[0] == cols[0] == k // 2
    assert rows[G * G - 1] == (G - 1) * k + k // 2
    r_obs, c_obs = cell_centres_px(G, S, IMG)
    assert r_obs[0] == pytest.approx((k // 2 + 0.5) * S / IMG - 0.5)
    hold = (G // 2) * G + G // 2  # the hold cell aims at the view centre
    assert r_obs[hold] == c_obs[hold] == (S - 1) / 2 and rows[hold] == cols[hold] == (IMG - 1) / 2
    assert greedy().divert_m(make_obs(np.ones((S, S), np.float32)), G)[hold] == 0.0


def test_greedy_picks_the_safe_region() -> None:
    p = np.zeros((S, S), np.float32)
    p[20:32, 0:12] = 1.0  # bottom-left block, three cells wide
    a, _ = greedy(k_sigma=0.0).predict(make_obs(p))
    r, c = cell_rc(a)
    assert p[obs_cell_slice(r, c)].min() == 1.0


def test_screening_changes_the_pick_when_entropy_is_high() -> None:
    p = np.zeros((S, S), np.float32)
    h = np.zeros((S, S), np.float32)
    p[0:12, 0:12] = 1.0  # confident-looking but uncertain
    h[0:12, 0:12] = 0.69
    p[20:32, 20:32] = 0.8  # less safe but certain
    obs = make_obs(p, h, threshold=0.3)
    plain, _ = greedy(use_uncertainty=False, k_sigma=0.0).predict(obs)
    screened, _ = greedy(use_uncertainty=True, k_sigma=0.0).predict(obs)
    assert cell_rc(plain)[0] < 3 and cell_rc(plain)[1] < 3
    assert cell_rc(screened)[0] >= 5 and cell_rc(screened)[1] >= 5
    # the threshold comes from the observation unless given: a lax one screens nothing
    lax, _ = greedy(use_uncertainty=True, k_sigma=0.0, threshold=0.693).predict(obs)
    assert lax == plain


def test_footprint_erosion_avoids_a_thin_safe_strip() -> None:
    p = np.full((S, S), 0.0, np.float32)
    p[:, 0:16] = 0.7  # wide, moderately safe left half
    p[8:12, 16:] = 1.0  # a 0.4 m, perfectly safe strip through the cell centres of row 2
    obs = make_obs(p, gsd_m=0.05)  # 0.1 m per observation pixel
    no_footprint = greedy(nav_sigma_m=0.0, k_sigma=0.0, divert_weight=0.0)  # radius 0.175 m
    wide = greedy(nav_sigma_m=0.3, k_sigma=2.0, divert_weight=0.0)  # radius 0.775 m
    a0, _ = no_footprint.predict(obs)
    a1, _ = wide.predict(obs)
    assert cell_rc(a0)[0] == 2 and cell_rc(a0)[1] >= 4  # on the strip
    assert cell_rc(a1)[1] < 4  # in the wide region
    rows, cols = obs_cell_slice(*cell_rc(a1))
    assert p[rows, cols].min() == pytest.approx(0.7)


def test_footprint_filter_modes() -> None:
    img = np.ones((21, 21), np.float32)
    img[10, 10] = 0.0
    eroded = footprint_filter(img, 2.0, "min")
    assert eroded[10, 12] == 0.0 and eroded[10, 13] == 1.0
    assert eroded[0, 10] == 0.0  # outside the image counts as unsafe
    mean = footprint_filter(img, 2.0, "mean")
    assert 0.9 < mean[10, 10] < 1.0 and mean[10, 15] == pytest.approx(1.0)
    np.testing.assert_array_equal(footprint_filter(img, 0.4, "min"), img)
    with pytest.raises(ValueError):
        footprint_filter(img, 1.0, "max")


def test_divert_penalty_and_tie_break_prefer_the_aim() -> None:
    obs = make_obs(np.ones((S, S), np.float32))
    sel = greedy(k_sigma=0.0)
    a, _ = sel.predict(obs)
    assert int(a) == int(np.argmin(sel.divert_m(obs, G)))  # all equally safe: the nearest cell


@pytest.mark.parametrize("name", ["greedy", "greedy-uncertainty", "random", "nadir"])
def test_masks_are_respected(name: str) -> None:
    p = np.zeros((S, S), np.float32)
    p[0:8, 0:8] = 1.0
    obs = make_obs(p)
    mask = np.zeros(G * G, bool)
    allowed = [G * G - 1, G * G - 2, 3 * G + 7]
    mask[allowed] = True
    agent = make_agent(name, grid_size=G, image_size=IMG)
    for _ in range(5):
        a, _ = agent.predict(obs, action_masks=mask)
        assert int(a) in allowed


def test_observation_mask_uses_the_divert_budget() -> None:
    obs = make_obs(np.ones((S, S), np.float32), budget_m=0.5)
    sel = greedy()
    mask = sel.observation_mask(obs, G)
    d = sel.divert_m(obs, G)
    assert mask[(G // 2) * G + G // 2]
    assert not mask[d > 0.5 + 1e-6].any() and mask.sum() >= 1
    a, _ = sel.predict(obs)
    assert mask[int(a)]


def test_random_is_seeded_and_uniform_over_allowed() -> None:
    obs = make_obs(np.zeros((S, S), np.float32))
    a = [int(RandomSelector(seed=3, grid_size=G, image_size=IMG).predict(obs)[0])
         for _ in range(2)]  # fmt: skip
    assert a[0] == a[1]
    sel = RandomSelector(seed=0, grid_size=G, image_size=IMG)
    picks = {int(sel.predict(obs)[0]) for _ in range(200)}
    assert len(picks) > 20


def test_nadir_picks_the_centre_cell() -> None:
    p = np.zeros((S, S), np.float32)
    p[0:8, 0:8] = 1.0
    a, _ = NadirSelector(grid_size=G, image_size=IMG).predict(make_obs(p))
    assert int(a) == (G // 2) * G + G // 2


# ------------------------------------------------------------------------ a fake env


class FakeBennuEnv(gym.Env):
    """The real env's spaces, info keys and accessors over random blob scenes (fast)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, sites: tuple[str, ...] = ("sandpiper",), render_mode: str | None = None,
                 descent_steps: int = 2, **_: Any) -> None:  # fmt: skip
        self.config = {"grid_size": G, "image_size": IMG, "obs_size": S, "nav_sigma_m": 0.1,
                       "descent_steps": descent_steps}  # fmt: skip
        self.render_mode = render_mode
        self.sites = sites
        self.entropy_threshold = 0.3
        box = spaces.Box(0, 255, (1, S, S), np.uint8)
        n = len(state_fields())
        self.observation_space = spaces.Dict({
            "image": box, "safety": box, "entropy": box,
            "state": spaces.Box(0.0, 1e4, (n,), np.float32),
        })  # fmt: skip
        self.action_space = spaces.Discrete(G * G)
        self.descent_steps = descent_steps
        k = IMG // G
        c = np.arange(G) * k + k // 2
        rr, cc = np.meshgrid(c, c, indexing="ij")
        self._centers = np.stack([rr.ravel(), cc.ravel()], 1)
        self.hold_action = (G // 2) * G + G // 2
        self._centers[self.hold_action] = (IMG // 2, IMG // 2)  # the aim, as the real env

    def _new_view(self) -> None:
        rng = self.np_random
        label = np.zeros((IMG, IMG), np.uint8)
        for _ in range(3):
            r, c = rng.integers(8, IMG - 8, 2)
            label[max(r - 10, 0) : r + 10, max(c - 10, 0) : c + 10] = 1
        self.label = label
        noise = rng.normal(0.0, 0.15, label.shape)
        self.prob = np.clip(label * 0.8 + 0.1 + noise, 0, 1).astype(np.float32)
        p = np.clip(self.prob, 1e-6, 1 - 1e-6)
        self.ent = (-(p * np.log(p) + (1 - p) * np.log(1 - p))).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.scene_seed = int(self.np_random.integers(0, 2**31))
        self.level, self.budget, self.done = 0, 10.0, False
        self._new_view()
        return self._obs(), {"site": self.sites[0], "scene_seed": self.scene_seed}

    def _obs(self) -> dict[str, np.ndarray]:
        import cv2

        def down(a: np.ndarray) -> np.ndarray:
            return cv2.resize(a, (S, S), interpolation=cv2.INTER_AREA)

        values = {"altitude_m": 10.0, "gsd_m": 0.05, "steps_left": self.descent_steps - self.level,
                  "divert_budget_left_m": self.budget, "sun_incidence_deg": 45.0,
                  "viewing_angle_deg": 0.0, "visibility_ratio": 0.9 + 0.01 * self.level,
                  "entropy_threshold": self.entropy_threshold}  # fmt: skip
        return {
            "image": down((self.label * 200).astype(np.uint8))[None],
            "safety": np.rint(255 * down(self.prob)).astype(np.uint8)[None],
            "entropy": np.rint(255 * down(self.ent) / math.log(2)).astype(np.uint8)[None],
            "state": np.array([values[f] for f in state_fields()], np.float32),
        }

    def action_masks(self) -> np.ndarray:
        m = np.ones(G * G, bool)
        m[:G] = False  # the top row is never allowed
        return m

    def ground_truth(self) -> np.ndarray:
        return self.label.copy()

    def cell_centers(self) -> np.ndarray:
        return self._centers.copy()

    def action_expected_safety(self) -> np.ndarray:
        """The truth at each cell's centre (no dispersion in the fake env)."""
        r, c = self._centers[:, 0], self._centers[:, 1]
        return (self.label[r, c] == 1).astype(np.float64)

    def step(self, action: Any):
        a = int(action)
        r, c = self._centers[a]
        divert = 0.05 * float(np.hypot(r - (IMG - 1) / 2, c - (IMG - 1) / 2))
        self.budget -= divert
        reward = -0.01 * divert - 0.01
        info: dict[str, Any] = {"site": self.sites[0], "scene_seed": self.scene_seed,
                                "divert_m": divert, "target_cell": a}  # fmt: skip
        if self.level == self.descent_steps - 1:
            truly = bool(self.label[r, c] == 1) and a >= G
            called = bool(self.prob[r, c] > 0.5 and self.ent[r, c] <= self.entropy_threshold)
            reward += 1.0 if truly else -1.0
            info.update(
                touchdown_xy=np.array([float(c), float(r)]),
                truly_safe=truly,
                called_safe=called,
                false_safe=called and not truly,
                landed_safe=truly,
            )
            self.done = True
            return self._obs(), reward, True, False, info
        self.level += 1
        self._new_view()
        return self._obs(), reward, False, False, info

    def render(self) -> np.ndarray:
        return np.repeat((self.label * 255)[..., None], 3, axis=2).astype(np.uint8)


def test_oracle_picks_a_truly_safe_cell() -> None:
    env = FakeBennuEnv()
    oracle = OracleSelector(env=env)
    assert oracle.grid_size == G and oracle.image_size == IMG
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        a, _ = oracle.predict(obs)
        r, c = env.cell_centers()[int(a)]
        assert env.ground_truth()[r, c] == 1
        assert env.action_masks()[int(a)]  # read from the bound env
        assert env.action_expected_safety()[int(a)] == 1.0


def test_oracle_needs_an_env() -> None:
    obs = make_obs(np.ones((S, S), np.float32))
    with pytest.raises(RuntimeError, match="needs an env"):
        OracleSelector(grid_size=G).predict(obs)


@pytest.mark.parametrize("name", ["greedy", "greedy-uncertainty", "greedy-mean", "random",
                                  "nadir"])  # fmt: skip
def test_predict_accepts_batched_observations(name: str) -> None:
    env = FakeBennuEnv()
    singles = [env.reset(seed=s)[0] for s in range(3)]
    batch = batch_observations(singles)
    agent = make_agent(name, grid_size=G, image_size=IMG, **({"seed": 1} if name == "random"
                                                           else {}))  # fmt: skip
    actions, state = agent.predict(batch, episode_start=np.ones(3, bool))
    assert actions.shape == (3,) and state is None
    if name != "random":
        for i, o in enumerate(singles):
            a, _ = agent.predict(o)
            assert a.shape == () and int(a) == int(actions[i])


def test_selectors_run_under_sb3_evaluate_policy_on_a_vec_env() -> None:
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([FakeBennuEnv, FakeBennuEnv])
    venv.seed(0)
    oracle = OracleSelector(env=venv)
    mean_oracle, _ = evaluate_policy(oracle, venv, n_eval_episodes=6)
    rand = RandomSelector(seed=0, env=venv)
    mean_random, _ = evaluate_policy(rand, venv, n_eval_episodes=6)
    assert mean_oracle > 0.9 > mean_random
    venv.close()


def test_make_agent_registry() -> None:
    assert isinstance(make_agent("greedy"), GreedySelector)
    assert not make_agent("greedy").use_uncertainty
    assert make_agent("greedy-uncertainty").use_uncertainty
    assert make_agent("greedy-mean").footprint == "mean"
    assert isinstance(make_agent("oracle"), OracleSelector)
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("clever")
    with pytest.raises(FileNotFoundError):
        make_agent("ppo:/nonexistent/model.zip")
    assert parse_agent_list("random, nadir,ppo:a.zip") == ["random", "nadir", "ppo:a.zip"]
    with pytest.raises(ValueError):
        parse_agent_list("random,foo:bar")


def test_behaviour_clone_learns_the_teacher(tmp_path) -> None:
    pytest.importorskip("stable_baselines3")
    from agents.train import train_policy

    train_policy("ppo", steps=16, envs=1, out=tmp_path / "bc", seed=0, make_env=FakeBennuEnv,
                 eval_freq=0, checkpoint_freq=0, progress=False, device="cpu",
                 warm_start="greedy-uncertainty", warm_start_steps=600)  # fmt: skip
    cfg = json.loads((tmp_path / "bc" / "train_config.json").read_text())
    stats = cfg["warm_start_stats"]
    assert stats["samples"] >= 600
    assert stats["agreement"] > 10 / (G * G)  # far above a uniform policy's 1 / G^2
    agent = make_agent(f"ppo:{tmp_path / 'bc' / 'final_model.zip'}")
    teacher = make_agent("greedy-uncertainty", env=FakeBennuEnv())
    env = FakeBennuEnv()
    same = 0
    for i in range(20):
        obs, _ = env.reset(seed=1000 + i)
        same += int(agent.predict(obs)[0]) == int(teacher.predict(obs)[0])
    assert same >= 4  # a uniform policy would match about 20 / G^2 times


class _FewCellsEnv(FakeBennuEnv):
    """The fake env with only four cells allowed: masks decide most of a policy's picks."""

    def action_masks(self) -> np.ndarray:
        m = np.zeros(G * G, bool)
        m[[9, 18, 27, 36]] = True
        return m


def test_behaviour_clone_agreement_is_measured_as_a_maskable_policy_acts() -> None:
    """For MaskablePPO the reported agreement is the masked argmax's: what the policy flies.

    It equals the rate recomputed through the public ``model.predict(..., action_masks=)`` on
    the same teacher samples, and it can only exceed the unmasked argmax's (the teacher's
    action is always valid); with four cells allowed and an untrained policy, it does.
    """
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import MaskablePPO

    from agents.policy import policy_kwargs
    from agents.registry import make_agent
    from agents.train import _teacher_data, behaviour_clone

    model = MaskablePPO("MultiInputPolicy", _FewCellsEnv(), seed=0, device="cpu", n_steps=64,
                        policy_kwargs=policy_kwargs(cnn_size=16, kind="cnn"))  # fmt: skip
    stats = behaviour_clone(model, _FewCellsEnv(), "greedy", steps=200, epochs=0, seed=5,
                            progress=False)  # fmt: skip
    env = _FewCellsEnv()
    obs, actions, _, masks = _teacher_data(env, make_agent("greedy", env=env), 200, 5,
                                           float(model.gamma))  # fmt: skip
    assert masks.shape == (len(actions), G * G) and masks[np.arange(len(actions)), actions].all()
    flown = [int(model.predict({k: v[i] for k, v in obs.items()}, deterministic=True,
                               action_masks=masks[i])[0]) for i in range(len(actions))]  # fmt: skip
    assert stats["agreement"] == pytest.approx(np.mean(np.asarray(flown) == actions))
    assert stats["agreement"] > stats["agreement_unmasked"], stats


def test_maskable_ppo_needs_sb3_contrib(monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util

    real = importlib.util.find_spec
    # a dependency now, so hide it to check the error an incomplete install gets
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "sb3_contrib" else real(name, *a),
    )
    with pytest.raises(ImportError, match="pip install sb3-contrib"):
        make_agent("maskable-ppo:model.zip")
    from agents.train import train_policy

    with pytest.raises(ImportError, match="pip install sb3-contrib"):
        train_policy("maskable-ppo", steps=8, envs=1, out="unused", make_env=FakeBennuEnv)


# ---------------------------------------------------------------------- SB3 policy


@pytest.mark.parametrize("cnn_size", [32, 16])
def test_features_extractor_shapes(cnn_size: int) -> None:
    pytest.importorskip("stable_baselines3")
    import torch

    from agents.policy import BennuFeatures

    space = FakeBennuEnv().observation_space
    ext = BennuFeatures(space, cnn_size=cnn_size, cnn_dim=32, state_dim=16)
    obs = {k: torch.as_tensor(np.stack([v.sample() for _ in range(4)])).float()
           for k, v in space.spaces.items()}  # fmt: skip
    assert ext(obs).shape == (4, 48)


def test_train_policy_and_load_it_as_an_agent(tmp_path) -> None:
    pytest.importorskip("stable_baselines3")
    from agents.train import train_policy

    res = train_policy("ppo", steps=64, envs=1, out=tmp_path / "run", seed=0,
                       make_env=FakeBennuEnv, eval_freq=32, eval_episodes=2,
                       checkpoint_freq=32, cnn_size=16, progress=False,
                       device="cpu")  # fmt: skip
    assert (tmp_path / "run" / "final_model.zip").is_file()
    assert res.best_model is not None and (tmp_path / "run" / "best_model.zip").is_file()
    assert list((tmp_path / "run" / "checkpoints").glob("*.zip"))
    cfg = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert cfg["eval_env_kwargs"]["sites"] == ["osprey"]  # the validation split
    assert cfg["env_kwargs"]["sites"] == ["nightingale", "kingfisher"]  # the train split
    agent = make_agent(f"ppo:{res.final_model}")
    env = FakeBennuEnv()
    obs, _ = env.reset(seed=0)
    a, _ = agent.predict(obs)
    assert 0 <= int(a) < G * G
    batch = batch_observations([obs, env.reset(seed=1)[0]])
    assert agent.predict(batch)[0].shape == (2,)


def test_separate_value_features(tmp_path) -> None:
    pytest.importorskip("sb3_contrib")
    import torch
    from sb3_contrib import MaskablePPO

    from agents.train import train_policy

    res = train_policy("maskable-ppo", steps=32, envs=1, out=tmp_path / "run", seed=0,
                       make_env=FakeBennuEnv, eval_freq=0, checkpoint_freq=0, progress=False,
                       device="cpu", separate_value=True)  # fmt: skip
    pol = MaskablePPO.load(res.final_model, device="cpu").policy
    assert not pol.share_features_extractor
    assert pol.pi_features_extractor is not pol.vf_features_extractor
    pi = dict(pol.pi_features_extractor.named_parameters())
    vf = dict(pol.vf_features_extractor.named_parameters())
    assert pi.keys() == vf.keys() and any(not torch.equal(pi[k], vf[k]) for k in pi)
    cfg = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert cfg["separate_value"] is True


def test_default_policy_name_resolves_to_the_shipped_file(tmp_path, monkeypatch) -> None:
    pytest.importorskip("sb3_contrib")
    import agents.registry as reg
    from agents.train import train_policy

    monkeypatch.setattr(reg, "WEIGHTS_DIR", tmp_path / "weights")
    with pytest.raises(FileNotFoundError, match="no shipped maskable-ppo policy"):
        make_agent("maskable-ppo:default")
    res = train_policy("maskable-ppo", steps=32, envs=1, out=tmp_path / "run", seed=0,
                       make_env=FakeBennuEnv, eval_freq=0, checkpoint_freq=0, cnn_size=16,
                       progress=False, device="cpu")  # fmt: skip
    (tmp_path / "weights").mkdir()
    (tmp_path / "weights" / "maskable-ppo_default.zip").write_bytes(
        Path(res.final_model).read_bytes()
    )
    agent = make_agent("maskable-ppo:default")
    assert agent.masked and agent.name.endswith("maskable-ppo_default.zip")
    obs, _ = FakeBennuEnv().reset(seed=0)
    assert 0 <= int(agent.predict(obs, action_masks=np.ones(G * G, bool))[0]) < G * G
    with pytest.raises(FileNotFoundError, match="no shipped ppo policy"):
        make_agent("ppo:default")


# ------------------------------------------------------------------ residual policies


def test_prior_observation_is_the_heuristics_scores_and_passes_the_checker() -> None:
    from gymnasium.utils.env_checker import check_env

    from agents.prior import PriorInObservation

    env = PriorInObservation(FakeBennuEnv(), "greedy-mean")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    plain = {k: v for k, v in obs.items() if k != "prior"}
    want = make_agent("greedy-mean", env=FakeBennuEnv()).scores(plain)
    np.testing.assert_allclose(obs["prior"], want, rtol=1e-6, atol=1e-7)
    assert env.observation_space["prior"].shape == (G * G,)


def test_bad_priors_are_refused() -> None:
    from agents.prior import prior_selector
    from agents.train import train_policy

    for name, match in (("oracle", "ground truth"), ("random", "at random"),
                        ("ppo:x.zip", "heuristic"), ("bumpy", "unknown agent")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            prior_selector(name)
    with pytest.raises(ValueError, match="policy='cells'"):
        train_policy("ppo", steps=8, envs=1, out="unused", make_env=FakeBennuEnv,
                     policy="cnn", prior="greedy-mean")  # fmt: skip


def test_residual_policy_starts_as_its_heuristic_on_the_plain_env(tmp_path) -> None:
    """Untrained (learning rate 0), a prior policy saved, loaded and flown on the plain env
    picks what greedy-mean picks, under the same masks; trained, it still loads and runs."""
    pytest.importorskip("sb3_contrib")
    from agents.train import train_policy

    res = train_policy("maskable-ppo", steps=16, envs=1, out=tmp_path / "run", seed=0,
                       make_env=FakeBennuEnv, eval_freq=0, checkpoint_freq=0, progress=False,
                       device="cpu", prior="greedy-mean",
                       algo_kwargs={"learning_rate": 0.0})  # fmt: skip
    assert json.loads((tmp_path / "run" / "train_config.json").read_text())["prior"] == (
        "greedy-mean"
    )
    env = FakeBennuEnv()
    agent = make_agent(f"maskable-ppo:{res.final_model}", env=env)
    heuristic = make_agent("greedy-mean", env=env)
    assert agent.prior == "greedy-mean"
    picks = []
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        mask = env.action_masks()
        a = int(agent.predict(obs, action_masks=mask)[0])
        picks.append(a)
        assert a == int(heuristic.predict(obs, action_masks=mask)[0])
    assert len(set(picks)) > 5  # the picks follow the scenes, not a constant
    batch = batch_observations([env.reset(seed=s)[0] for s in (0, 1)])
    masks = np.stack([env.action_masks()] * 2)
    assert agent.predict(batch, action_masks=masks)[0].shape == (2,)
    res = train_policy("maskable-ppo", steps=64, envs=1, out=tmp_path / "trained", seed=0,
                       make_env=FakeBennuEnv, eval_freq=32, eval_episodes=2, checkpoint_freq=0,
                       progress=False, device="cpu", prior="greedy-mean")  # fmt: skip
    trained = make_agent(f"maskable-ppo:{res.best_model}", env=env)
    obs, _ = env.reset(seed=0)
    assert 0 <= int(trained.predict(obs, action_masks=env.action_masks())[0]) < G * G


def test_shift_probability_analytic_values() -> None:
    from agents.augment import shift_probability

    p = np.linspace(0.01, 0.99, 99)
    np.testing.assert_allclose(shift_probability(p, 1.0, 0.0), p, atol=1e-12)
    half = shift_probability(np.array([0.5]), 3.0, 0.7)[0]
    assert half == pytest.approx(1 / (1 + math.exp(-0.7)))  # logit 0.5 = 0: only b counts
    # logit 0.8 = ln 4: doubled is ln 16, so 16/17
    assert shift_probability(np.array([0.8]), 2.0, 0.0)[0] == pytest.approx(16 / 17)
    assert np.all(np.diff(shift_probability(p, 0.6, -1.0)) > 0)  # monotone


def test_perception_shift_wrapper_is_seeded_monotone_and_consistent() -> None:
    from gymnasium.utils.env_checker import check_env

    from agents.augment import PerceptionShift
    from agents.selectors import binary_entropy

    check_env(PerceptionShift(FakeBennuEnv()), skip_render_check=True)
    base, env = FakeBennuEnv(), PerceptionShift(FakeBennuEnv(), temperature=0.7, bias=1.5)
    o0, _ = base.reset(seed=5)
    o1, info = env.reset(seed=5)
    a, b = info["perception_shift"]
    assert env.reset(seed=5)[1]["perception_shift"] == (a, b)  # the same seed, the same shift
    assert env.reset(seed=6)[1]["perception_shift"] != (a, b)
    env.reset(seed=5)
    p0 = o0["safety"].astype(float).ravel()
    p1 = o1["safety"].astype(float).ravel()
    order = np.argsort(p0, kind="stable")
    assert np.all(np.diff(p1[order]) >= 0)  # the ranking of the pixels is kept
    q = np.clip(p0 / 255, 1 / 512, 1 - 1 / 512)
    want = np.rint(255 / (1 + np.exp(-(a * np.log(q / (1 - q)) + b))))
    np.testing.assert_array_equal(p1, want)
    h = binary_entropy(o1["safety"].astype(float) / 255) / math.log(2)
    np.testing.assert_array_equal(o1["entropy"], np.rint(255 * h).astype(np.uint8))
    o2, *_ = env.step(int(np.flatnonzero(env.action_masks())[0]))
    assert o2["safety"].dtype == np.uint8  # the shift holds for the episode's later views


def test_train_policy_under_perception_shift_records_it(tmp_path) -> None:
    pytest.importorskip("sb3_contrib")
    from agents.train import train_policy

    train_policy("maskable-ppo", steps=16, envs=1, out=tmp_path / "run", seed=0,
                 make_env=FakeBennuEnv, eval_freq=8, eval_episodes=1, checkpoint_freq=0,
                 progress=False, device="cpu", prior="greedy-mean",
                 perception_shift=(0.5, 1.0))  # fmt: skip
    cfg = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert cfg["perception_shift"] == [0.5, 1.0] and cfg["prior"] == "greedy-mean"
    with pytest.raises(ValueError, match="perception_shift"):
        train_policy("maskable-ppo", steps=8, envs=1, out=tmp_path / "bad",
                     make_env=FakeBennuEnv, perception_shift=(-1.0, 0.0))  # fmt: skip


def test_what_starts_at_zero_is_zero_after_sb3s_orthogonal_init(tmp_path) -> None:
    """SB3 re-draws every extractor layer orthogonally; FiLM (and a prior's residual) must
    still start at zero, so the policy starts as its cell scores."""
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import MaskablePPO

    from agents.train import train_policy

    res = train_policy("maskable-ppo", steps=16, envs=1, out=tmp_path / "run", seed=0,
                       make_env=FakeBennuEnv, eval_freq=0, checkpoint_freq=0, progress=False,
                       device="cpu", prior="greedy-mean", algo_kwargs={"learning_rate": 0.0},
                       extractor_kwargs={"state_conditioning": True})  # fmt: skip
    ext = MaskablePPO.load(res.final_model, device="cpu").policy.features_extractor
    for p in (ext.film.weight, ext.film.bias, ext.score.weight, ext.score.bias):
        assert not p.detach().abs().sum()
    assert any(p.detach().abs().sum() > 0 for p in ext.trunk.parameters())


# ------------------------------------------------------------------------------- CLI


def test_train_policy_cli_parser() -> None:
    import argparse

    from agents.cli import add_parsers

    ap = argparse.ArgumentParser()
    add_parsers(ap.add_subparsers(dest="command", required=True))
    t = ap.parse_args(["train-policy", "--out", "run", "--train-sites", "osprey,kingfisher"])
    assert t.train_sites == ("osprey", "kingfisher") and t.eval_site == "osprey"
    assert t.func.__name__ == "cmd_train_policy"
    d = ap.parse_args(["train-policy", "--out", "run"])
    assert d.train_sites == ("nightingale", "kingfisher")  # the protocol's train split
    assert d.prior is None
    assert ap.parse_args(["train-policy", "--out", "r", "--prior", "greedy-mean"]).prior == (
        "greedy-mean"
    )


def test_screened_everywhere_still_ranks_by_probability() -> None:
    p = np.full((S, S), 0.5, np.float32)
    p[20:32, 20:32] = 0.9
    obs = make_obs(p, np.full((S, S), 0.69, np.float32), threshold=0.3)
    # no divert penalty: everything is screened, so the unscreened P(safe) (weighted 0.01)
    # decides, and 0.005 / m of divert would tie the block with the hold cell's 0.5 at 0.9 m
    a, _ = greedy(k_sigma=0.0, divert_weight=0.0).predict(obs)
    assert cell_rc(a)[0] >= 5 and cell_rc(a)[1] >= 5


def test_screening_treats_confident_unsafe_as_unsafe() -> None:
    # the paper's screened prediction is safe only where P > 0.5 and the entropy is low: a
    # certain P = 0.3 block must not outrank an uncertain P = 0.9 one (all screened: the
    # unscreened P decides)
    p = np.zeros((S, S), np.float32)
    h = np.full((S, S), 0.69, np.float32)
    p[0:12, 0:12], h[0:12, 0:12] = 0.3, 0.0
    p[20:32, 20:32] = 0.9
    a, _ = greedy(k_sigma=0.0).predict(make_obs(p, h, threshold=0.3))
    assert cell_rc(a)[0] >= 5 and cell_rc(a)[1] >= 5


# ------------------------------------------------------------ nadir and oracle, real env


def _episode(env: Any, agent: Any, seed: int, check: Any = None) -> dict[str, Any]:
    """One episode of ``agent`` on ``env``; ``check(env, action)`` before every step."""
    obs, _ = env.reset(seed=seed)
    term = False
    diverts = []
    while not term:
        a = int(agent.predict(obs)[0])
        if check is not None:
            check(env, a)
        obs, _, term, trunc, info = env.step(a)
        assert trunc is False
        diverts.append(info["divert_m"])
    return {**info, "diverts": diverts}


def test_nadir_holds_the_aim_at_every_level() -> None:
    env = make_bennu_env(**{**TINY, "descent_steps": 3})
    agent = make_agent("nadir", env=env)
    hold = env.unwrapped.hold_action

    def check(e: Any, a: int) -> None:
        assert a == hold and e.unwrapped.action_masks()[hold]

    diverts = []
    for seed in range(3):
        info = _episode(env, agent, seed, check)
        assert len(info["diverts"]) == 3 and info["target_cell"] == hold
        assert np.array_equal(info["target_xy"], info["aim_xy"])
        diverts += info["diverts"]
    assert np.mean(diverts) < 0.1 and all(d == 0.0 for d in diverts)  # exactly no divert
    env.close()


def test_oracle_chooses_the_highest_expected_safety_of_the_allowed_actions() -> None:
    env = make_bennu_env(**TINY, divert_budget_m=3.0, sites=("kingfisher",))
    oracle = make_agent("oracle", env=env)
    seen: list[float] = []

    def check(e: Any, a: int) -> None:
        u = e.unwrapped
        ae, mask = u.action_expected_safety(), u.action_masks()
        assert mask[a]
        # ties are broken towards the aim by at most 1e-9 per observation pixel of divert
        assert ae[a] >= ae[mask].max() - 1e-7
        seen.append(float(ae[mask].max() - ae[mask].min()))

    for seed in range(3):
        _episode(env, oracle, seed, check)
    assert max(seen) > 0.1  # the choice mattered somewhere
    env.close()


def test_oracle_lands_safe_at_least_as_often_as_greedy() -> None:
    """Paired episodes (the same seeds: the same scenes, starts and dispersions)."""
    n = 16
    rates, final = {}, {}
    for name in ("oracle", "greedy"):
        env = make_bennu_env(**TINY, sites=("osprey",))
        agent = make_agent(name, env=env)
        safe, expected = [], []
        for seed in range(n):
            chosen: list[float] = []

            def check(e: Any, a: int, chosen: list = chosen) -> None:
                chosen.append(float(e.unwrapped.action_expected_safety()[a]))

            safe.append(_episode(env, agent, 500 + seed, check)["landed_safe"])
            expected.append(chosen[-1])  # at the last decision: P(safe) of the touchdown
        rates[name], final[name] = float(np.mean(safe)), float(np.mean(expected))
        env.close()
    assert rates["oracle"] >= rates["greedy"]
    assert final["oracle"] > final["greedy"]  # what the oracle maximises at touchdown
    assert rates["oracle"] >= 0.6


def test_oracle_on_an_sb3_vec_env_of_real_envs() -> None:
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: make_bennu_env(**TINY)] * 2)
    oracle = make_agent("oracle", env=venv)
    venv.seed(4)
    obs = venv.reset()
    for _ in range(TINY["descent_steps"]):
        ae = venv.env_method("action_expected_safety")
        masks = venv.env_method("action_masks")
        actions, _ = oracle.predict(obs)
        assert actions.shape == (2,)
        for a, e, m in zip(actions, ae, masks, strict=True):
            assert m[a] and e[a] >= e[m].max() - 1e-7
        obs, _, dones, _ = venv.step(actions)
    assert dones.all()
    venv.close()


def test_shipped_policy_loads_and_fits_the_default_env() -> None:
    """The committed maskable-ppo:default answers on the default env's observation space."""
    pytest.importorskip("sb3_contrib")
    import gymnasium as gym
    from gymnasium import spaces

    import hd_gym  # noqa: F401
    from agents.prior import PRIOR_KEY

    agent = make_agent("maskable-ppo:default", device="cpu")
    env = gym.make("BennuHD-v0")
    try:
        model_space = dict(agent.model.observation_space.spaces)
        if agent.prior is not None:  # a residual policy: the agent adds its heuristic's scores
            assert model_space.pop(PRIOR_KEY).shape == (env.action_space.n,)
        assert spaces.Dict(model_space) == env.observation_space
        assert agent.model.action_space == env.action_space
        obs = env.observation_space.sample()
        mask = np.zeros(env.action_space.n, bool)
        mask[7] = True  # a masked policy must take the only allowed action
        assert int(agent.predict(obs, action_masks=mask)[0]) == 7
    finally:
        env.close()
    prov = json.loads((Path(agent.name.split(":", 1)[1]).with_suffix(".json")).read_text())
    assert prov["train_config"]["algo"] == "maskable-ppo"
    assert "sandpiper" not in prov["train_config"]["env_kwargs"]["sites"]

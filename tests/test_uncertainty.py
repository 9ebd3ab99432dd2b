"""Uncertainty in the observation and the risk-aware selectors, against independent derivations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import ndtr

from agents.registry import make_agent
from agents.selectors import (
    ExpectedSafetySelector,
    GreedySelector,
    binary_entropy,
    mc_spread,
    state_fields,
)
from hd_gym.envs.config import QUICK_CONFIG, make_config

S, G, IMG = 32, 8, 128  # observation side, grid, image side: 4 image px per observation px


def obs_of(p: np.ndarray, mi: np.ndarray | None = None, *, gsd_m: float = 0.05) -> dict:
    values = {"altitude_m": 10.0, "gsd_m": gsd_m, "steps_left": 1.0,
              "divert_budget_left_m": 100.0, "sun_incidence_deg": 45.0,
              "viewing_angle_deg": 0.0, "visibility_ratio": 1.0,
              "entropy_threshold": 0.62}  # fmt: skip
    mi = np.zeros_like(p) if mi is None else mi
    u8 = lambda a: np.rint(255 * np.clip(a, 0, 1)).astype(np.uint8)[None]  # noqa: E731
    return {"image": np.full((1, *p.shape), 128, np.uint8), "safety": u8(p),
            "entropy": u8(binary_entropy(p) / math.log(2)), "epistemic": u8(mi / math.log(2)),
            "state": np.array([values[f] for f in state_fields()], np.float32)}  # fmt: skip


def test_binary_entropy_and_the_screening_identity() -> None:
    p = np.array([0.0, 0.5, 1.0, 0.25])
    h = binary_entropy(p)
    assert h[0] == 0 and h[2] == 0 and h[1] == pytest.approx(math.log(2))
    assert h[3] == pytest.approx(-(0.25 * math.log(0.25) + 0.75 * math.log(0.75)))
    # "P > 0.5 and H <= tau" is "P >= p*" with h(p*) = tau
    q = np.linspace(0.0005, 0.9995, 2000)
    tau = 0.620
    pstar = q[(q > 0.5) & (binary_entropy(q) <= tau)].min()
    assert binary_entropy(np.array([pstar]))[0] == pytest.approx(tau, abs=2e-3)
    assert pstar == pytest.approx(0.689, abs=2e-3)


@pytest.mark.parametrize("mean", [0.2, 0.5, 0.8])
def test_mc_spread_recovers_the_spread_of_the_samples(mean: float) -> None:
    rng = np.random.default_rng(0)
    for sd in (0.005, 0.02, 0.05):
        samples = np.clip(mean + sd * rng.standard_normal(200_000), 1e-6, 1 - 1e-6)
        pbar = samples.mean()
        mi = binary_entropy(np.array([pbar]))[0] - binary_entropy(samples).mean()  # BALD
        got = mc_spread(np.array([pbar]), np.array([mi]))[0]
        assert got == pytest.approx(samples.std(), rel=0.05)


def test_expected_safety_is_the_gaussian_mass_of_a_half_plane() -> None:
    # P = 1 left of column 16 (observation px), 0 right and outside the image: along a row
    # through the middle the expected safety of an aim is the Gaussian's mass on [-0.5, 15.5]
    p = np.zeros((S, S), np.float32)
    p[:, :16] = 1.0
    sel = ExpectedSafetySelector(0.0, grid_size=G, image_size=IMG, nav_sigma_m=0.3)
    score = sel.scores(obs_of(p))
    px_m = 0.05 * IMG / S  # 0.2 m per observation pixel
    sigma_px = 0.3 / px_m
    rows = np.arange(G) * (IMG // G) + (IMG // G) // 2
    cols = (rows + 0.5) * S / IMG - 0.5  # cell centres on the observation
    r = G // 2 - 1  # a row of ordinary cells away from the hold cell
    for c in range(G):
        # safe between the image's left edge (outside counts as unsafe) and pixel 16
        want = ndtr((15.5 - cols[c]) / sigma_px) - ndtr((-0.5 - cols[c]) / sigma_px)
        assert score[r * G + c] == pytest.approx(want, abs=0.03)


def test_lcb_prefers_the_certain_cell_the_mean_prefers_the_uncertain_one() -> None:
    p = np.full((S, S), 0.0, np.float32)
    mi = np.zeros((S, S), np.float32)
    p[2:10, 2:10], mi[2:10, 2:10] = 0.9, 0.6  # likely safe, but the model is unsure
    p[20:30, 20:30] = 0.8  # a little less likely, certain
    kw = dict(grid_size=G, image_size=IMG, nav_sigma_m=0.1)
    mean = ExpectedSafetySelector(0.0, **kw).predict(obs_of(p, mi))[0]
    low = ExpectedSafetySelector(0.0, lower_bound=1.0, **kw).predict(obs_of(p, mi))[0]
    r_mean, r_low = divmod(int(mean), G), divmod(int(low), G)
    assert r_mean[0] <= 2 and r_mean[1] <= 2
    assert r_low[0] >= 5 and r_low[1] >= 5


def test_greedy_without_an_entropy_map_screens_the_same() -> None:
    # h(P) from the uint8 safety map against the uint8 entropy map: the same screening up to
    # the two maps' quantisation, i.e. on all but the pixels within a level of the threshold
    rng = np.random.default_rng(3)
    p = rng.random((S, S)).astype(np.float32)
    o = obs_of(p)
    sel = GreedySelector(use_uncertainty=True, grid_size=G, image_size=IMG)
    with_h = sel.safety_map(o) > 0
    without = sel.safety_map({k: v for k, v in o.items() if k != "entropy"}) > 0
    near = np.abs(binary_entropy(p) - 0.62) < 0.01
    assert np.array_equal(with_h[~near], without[~near])
    assert with_h.mean() == pytest.approx(without.mean(), abs=0.01)


def test_lcb_needs_the_epistemic_map() -> None:
    o = obs_of(np.full((S, S), 0.7, np.float32))
    del o["epistemic"]
    with pytest.raises(ValueError, match="epistemic"):
        make_agent("lcb", grid_size=G, image_size=IMG).predict(o)


def test_uncertainty_maps_config_and_the_observation() -> None:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import hd_gym  # noqa: F401

    assert make_config()["uncertainty_maps"] == ("entropy", "epistemic")
    assert make_config(uncertainty_maps=("epistemic", "entropy"))["uncertainty_maps"] == (
        "entropy", "epistemic")  # fmt: skip
    with pytest.raises(ValueError, match="uncertainty_maps"):
        make_config(uncertainty_maps=("variance",))
    for maps in ((), ("epistemic",), ("entropy", "epistemic")):
        env = gym.make("BennuHD-v0", config={**QUICK_CONFIG, "torch_threads": 1,
                                             "uncertainty_maps": maps})  # fmt: skip
        assert set(env.observation_space.spaces) == {"image", "safety", *maps, "state"}
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        if "epistemic" in maps:
            from hd_gym.envs.observation import epistemic_u8

            mi = env.unwrapped.current_view.mutual_info
            assert np.array_equal(obs["epistemic"][0], epistemic_u8(mi, QUICK_CONFIG["obs_size"]))
        if maps == ("epistemic",):
            check_env(env.unwrapped, skip_render_check=True)
        env.close()


def test_cell_scorer_state_conditioning_starts_as_the_plain_scorer() -> None:
    import gymnasium as gym
    import torch

    from agents.policy import BennuCellScores

    o = 32
    img = gym.spaces.Box(0, 255, (1, o, o), np.uint8)
    space = gym.spaces.Dict({"image": img, "safety": img, "entropy": img, "epistemic": img,
                             "state": gym.spaces.Box(-1e4, 1e4, (8,), np.float32)})  # fmt: skip
    torch.manual_seed(0)
    plain = BennuCellScores(space, grid_size=8)
    torch.manual_seed(0)
    film = BennuCellScores(space, grid_size=8, state_conditioning=True)
    assert plain.trunk[0].in_channels == 4 + 2  # the epistemic map is an input
    rng = np.random.default_rng(0)
    obs = {k: torch.as_tensor(rng.integers(0, 255, (2, 1, o, o)), dtype=torch.float32) / 255
           for k in ("image", "safety", "entropy", "epistemic")}  # fmt: skip
    obs["state"] = torch.as_tensor(rng.uniform(0, 50, (2, 8)), dtype=torch.float32)
    with torch.no_grad():
        assert torch.allclose(plain(obs), film(obs))  # zero-initialised modulation
        torch.nn.init.normal_(film.film.weight, std=0.1)
        a = film(obs)[:, :64]
        obs2 = {**obs, "state": obs["state"] * 2}
        b = film(obs2)[:, :64]
    assert not torch.allclose(a, b)  # the cell scores now depend on the state
    loss = film(obs)[:, :64].sum()
    loss.backward()
    assert film.film.weight.grad is not None and film.film.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="state"):
        BennuCellScores(gym.spaces.Dict({"safety": img}), grid_size=8, state_conditioning=True)

"""The fitted target scorer: it starts as lcb, fits its views, and flies as an agent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from agents.benchmark import run_benchmark, scene_list
from agents.fitted import (
    CHANNELS,
    FittedSelector,
    ScorerNet,
    ViewSet,
    chosen_value,
    collect_views,
    fit_scorer,
    input_maps,
    load_scorer,
    predict_scores,
    save_scorer,
)
from agents.registry import make_agent, make_bennu_env, parse_agent_list
from hd_gym.envs import precompute as pc
from hd_gym.envs.config import make_config
from hd_gym.protocol import get_split

TINY = dict(extent_m=12.8, resolution_m=0.1, image_size=64, obs_size=32, grid_size=8,
            descent_steps=2, mc_samples=2, divert_budget_m=2.0, start_jitter_m=1.0)  # fmt: skip


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fitted") / "test"
    pc.precompute(out, split="test", scenes_per_site=3, config=make_config(TINY),
                  progress=False)  # fmt: skip
    return out


@pytest.fixture(scope="module")
def env(store: Path):
    e = make_bennu_env(**{**TINY, "source": "replay", "replay_dir": str(store),
                          "sites": ("sandpiper",)})  # fmt: skip
    yield e
    e.close()


@pytest.fixture(scope="module")
def views(env) -> ViewSet:
    rows = scene_list(env, get_split("test"), None)
    return collect_views(env, rows, episodes=3, seed=5, progress=False)


def _slow_chosen_value(score, views, divert_weight, last_only=True):
    """One view at a time, in plain Python: the best allowed cell's expected safety."""
    vals = []
    for i in range(len(views)):
        if last_only and views.steps_left[i] != 1:
            continue
        best, best_j = -float("inf"), None
        for j in range(views.mask.shape[1]):
            if views.mask[i, j]:
                s = float(score[i, j]) - divert_weight * float(views.divert[i, j])
                if s > best:
                    best, best_j = s, j
        vals.append(float(views.target[i, best_j]))
    return sum(vals) / len(vals)


def test_views_are_seeded_and_hold_the_envs_labels(env, views: ViewSet) -> None:
    assert len(views) == 3 * 3 * TINY["descent_steps"]
    assert views.inputs.shape[1:] == (len(CHANNELS), TINY["obs_size"], TINY["obs_size"])
    assert set(views.steps_left.tolist()) == {1, 2}
    assert np.all((views.target >= 0) & (views.target <= 1))
    assert views.mask.any(axis=1).all()
    rows = scene_list(env, get_split("test"), None)
    again = collect_views(env, rows, episodes=3, seed=5, progress=False)
    for name in ("inputs", "mask", "target", "divert", "scene", "steps_left"):
        np.testing.assert_array_equal(getattr(views, name), getattr(again, name))


def test_chosen_value_matches_a_plain_loop_and_the_truth_is_best(views: ViewSet) -> None:
    rng = np.random.default_rng(0)
    score = rng.random(views.target.shape)
    for last in (True, False):
        assert chosen_value(score, views, 0.02, last) == pytest.approx(
            _slow_chosen_value(score, views, 0.02, last)
        )
    # the truth itself (no divert penalty) is the best any score can choose
    assert chosen_value(views.target, views, 0.0) >= chosen_value(score, views, 0.0)


def test_unfitted_scorer_is_lcb(env) -> None:
    """Zero correction and alpha 1: the scores are lcb's, so every choice is lcb's."""
    fitted = FittedSelector(ScorerNet()).bind(env)
    lcb = make_agent("lcb", env=env)
    rows = scene_list(env, get_split("test"), None)
    n = 0
    for j, row in enumerate(rows):
        obs, _ = env.reset(seed=100 + j, options={"scene": dict(row)})
        done = False
        while not done:
            mask = env.unwrapped.action_masks()
            np.testing.assert_allclose(fitted.scores(obs), lcb.scores(obs), atol=2e-5)
            a = lcb.select(obs, mask)
            assert fitted.select(obs, mask) == a
            obs, _, term, trunc, _ = env.step(a)
            done, n = term or trunc, n + 1
    assert n == len(rows) * TINY["descent_steps"]


def test_input_maps_planes_follow_the_state(env) -> None:
    obs, _ = env.reset(seed=0)
    x = input_maps(obs, image_size=TINY["image_size"], nav_sigma_m=0.3)
    np.testing.assert_allclose(x[0], obs["safety"].reshape(x[0].shape) / 255.0, rtol=1e-6)
    i = CHANNELS.index("steps_left")
    assert np.all(x[i] == x[i, 0, 0]) and x[i, 0, 0] == pytest.approx(TINY["descent_steps"] / 3)
    r = x[CHANNELS.index("radius")]
    q = r.shape[0]
    assert r[q // 2, q // 2] < r[0, 0] and r[0, 0] == pytest.approx(r[-1, -1])


def test_fit_lowers_the_training_loss_and_keeps_the_best_validation_epoch(views) -> None:
    train = views.subset(np.arange(len(views)) < 12)
    val = views.subset(np.arange(len(views)) >= 12)
    net, log = fit_scorer(train, val, epochs=40, lr=3e-3, batch=4, width=8,
                          grid_size=TINY["grid_size"], image_size=TINY["image_size"],
                          progress=False)  # fmt: skip
    losses = [r["train_loss"] for r in log.epochs]  # epoch 0: the unfitted scorer
    assert losses[-1] < 0.8 * losses[0]
    best = max(log.epochs, key=lambda r: r["val_value_last"])
    assert log.best_epoch == best["epoch"] and log.best_value == best["val_value_last"]
    score = predict_scores(net, val, TINY["grid_size"], TINY["image_size"])
    assert chosen_value(score, val) == pytest.approx(log.best_value, abs=1e-6)


def test_a_fitted_scorer_can_fit_its_own_views(views) -> None:
    """Fitted and judged on the same views (no holdout): it must beat lcb's choices there."""
    net, log = fit_scorer(views, views, epochs=60, lr=3e-3, batch=4, width=16,
                          grid_size=TINY["grid_size"], image_size=TINY["image_size"],
                          progress=False)  # fmt: skip
    lcb_value = log.epochs[0]["val_value_all"]
    assert max(r["val_value_all"] for r in log.epochs) > lcb_value
    oracle = chosen_value(views.target, views, 0.02, last_only=False)
    assert lcb_value <= oracle + 1e-9


def test_save_load_and_the_registry(tmp_path, views, store) -> None:
    torch.manual_seed(0)
    net = ScorerNet(width=8)
    torch.nn.init.normal_(net.out.weight, std=0.1)
    path = tmp_path / "scorer.pt"
    save_scorer(net, path, {"note": "test"})
    back, info = load_scorer(path)
    assert info["provenance"] == {"note": "test"} and info["width"] == 8
    s1 = predict_scores(net, views, TINY["grid_size"], TINY["image_size"])
    s2 = predict_scores(back, views, TINY["grid_size"], TINY["image_size"])
    np.testing.assert_array_equal(s1, s2)
    assert parse_agent_list(f"fitted:{path},lcb") == [f"fitted:{path}", "lcb"]
    res = run_benchmark([f"fitted:{path}", "lcb"], split="test", episodes_per_scene=1,
                        env_kwargs={**TINY, "source": "replay", "replay_dir": str(store)},
                        reference="lcb", examples=0, progress=False)  # fmt: skip
    assert res.summary[f"fitted:{path}"]["n"] == 3 and res.scenes_identical
    torch.save({"format": "other"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a bennu-hd-fitted-1"):
        load_scorer(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="fit_selector"):
        load_scorer(tmp_path / "missing.pt")


def test_viewset_round_trip(tmp_path, views) -> None:
    views.save(tmp_path / "v.npz")
    back = ViewSet.load(tmp_path / "v.npz")
    np.testing.assert_array_equal(back.target, views.target)
    np.testing.assert_array_equal(back.scene, views.scene)
    assert back.meta == views.meta

"""The landing benchmark: scenes of a protocol split, scene-bootstrap statistics, reports."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from agents import stats
from agents.benchmark import (
    load_json,
    markdown,
    run_benchmark,
    summarize,
    write_examples_png,
    write_forest_png,
    write_json,
    write_markdown,
)
from agents.registry import make_agent
from hd_gym.envs import precompute as pc
from hd_gym.envs.config import make_config
from hd_gym.protocol import DEFAULT_SPLITS, Split, check_disjoint

TINY = dict(extent_m=12.8, resolution_m=0.1, image_size=64, obs_size=32, grid_size=8,
            descent_steps=2, mc_samples=2, divert_budget_m=2.0, start_jitter_m=1.0)  # fmt: skip


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "test"
    pc.precompute(out, split="test", scenes_per_site=3, config=make_config(TINY),
                  progress=False)  # fmt: skip
    return out


def _env(store: Path) -> dict:
    return {**TINY, "source": "replay", "replay_dir": str(store)}


def test_protocol_splits_are_disjoint_and_the_test_site_is_sandpiper() -> None:
    assert DEFAULT_SPLITS["test"].sites == ("sandpiper",)
    assert DEFAULT_SPLITS["validation"].sites == ("osprey",)
    assert DEFAULT_SPLITS["train"].sites == ("nightingale", "kingfisher")
    seeds = {s.seed for s in DEFAULT_SPLITS.values()}
    assert len(seeds) == 3
    check_disjoint(DEFAULT_SPLITS, {"train": 50, "validation": 50, "test": 50})
    # one site in two splits with the same seed shares every scene: refused
    clash = {"a": Split("a", ("osprey",), 7), "b": Split("b", ("osprey",), 7)}
    with pytest.raises(ValueError, match="share"):
        check_disjoint(clash, {"a": 2, "b": 2})


def test_precompute_split_records_it_and_refuses_contradictions(store: Path, tmp_path) -> None:
    m = json.loads((store / "manifest.json").read_text())
    assert m["arguments"]["split"] == "test"
    assert m["arguments"]["sites"] == ["sandpiper"] and m["arguments"]["seed"] == 3000
    with pytest.raises(ValueError, match="split 'test'"):
        pc.precompute(tmp_path / "x", split="test", sites="osprey", scenes_per_site=1,
                      config=make_config(TINY), progress=False)  # fmt: skip


def test_benchmark_on_a_store_runs_every_scene_with_paired_intervals(store: Path, tmp_path
                                                                     ) -> None:  # fmt: skip
    res = run_benchmark(["nadir", "greedy", "greedy-uncertainty", "oracle"], split="test",
                        episodes_per_scene=2, seed=5, env_kwargs=_env(store), progress=False,
                        examples=1)  # fmt: skip
    assert res.scenes_identical and res.reference == "greedy"
    assert res.scenes == ["sandpiper-0000", "sandpiper-0001", "sandpiper-0002"]
    for name, recs in res.records.items():
        assert len(recs) == 6
        # episodes of one scene stay together, in plan order, seeds seed + j * k + e
        assert [r["scene"] for r in recs] == [s for s in res.scenes for _ in range(2)]
        assert [r["seed"] for r in recs] == list(range(5, 11))
        assert not any(r["truncated"] for r in recs)
        for r in recs:
            assert r["landed_safe"] == (r["touchdown_truly_safe"] is True)
            assert r["false_safe"] == bool(
                r["target_predicted_safe"] and r["target_truly_safe"] is not True
            )
            assert r["nav_loss"] == bool(
                r["target_truly_safe"] is True and r["touchdown_truly_safe"] is not True
            )
        s = res.summary[name]
        assert s["n"] == 6 and s["scenes"] == 3 and s["truncated"] == 0
        lo, hi = s["safe_rate_ci95"]
        assert lo <= s["safe_rate"] <= hi
        assert 0 < s["effective_n"] <= 6
    assert res.summary["nadir"]["mean_divert_m"] == 0.0
    assert "paired_diff_vs_ref" not in res.summary["greedy"]
    for name in ("nadir", "greedy-uncertainty", "oracle"):
        pd = res.summary[name]["paired_diff_vs_ref"]
        y = np.array([r["landed_safe"] for r in res.records[name]], float)
        y0 = np.array([r["landed_safe"] for r in res.records["greedy"]], float)
        assert pd["diff"] == pytest.approx(np.mean(y - y0))
        assert pd["ci95"][0] <= pd["diff"] <= pd["ci95"][1]
    # the oracle knows the truth: never worse than greedy on these episodes' expectation
    assert res.summary["oracle"]["safe_rate"] >= res.summary["nadir"]["safe_rate"]
    write_json(res, tmp_path / "b.json")
    back = json.loads((tmp_path / "b.json").read_text())
    assert back["scene_count"] == 3 and back["split"]["name"] == "test"
    again = load_json(tmp_path / "b.json")
    for name, recs in res.records.items():  # columnar JSON, the same rows (floats to 6 digits)
        back_recs = again.records[name]
        assert [r["scene"] for r in back_recs] == [r["scene"] for r in recs]
        assert [r["landed_safe"] for r in back_recs] == [r["landed_safe"] for r in recs]
        assert [r["seed"] for r in back_recs] == [r["seed"] for r in recs]
        assert [r["return"] for r in back_recs] == pytest.approx(
            [r["return"] for r in recs], rel=1e-5
        )
    assert again.summary == back["agents"] and again.scenes == res.scenes
    assert markdown(again) == markdown(res)
    write_markdown(res, tmp_path / "b.md")
    text = (tmp_path / "b.md").read_text()
    assert "test split (sandpiper)" in text and "vs greedy" in text
    assert write_forest_png(res, tmp_path / "f.png") is not None
    assert write_examples_png(res, tmp_path / "e.png") is not None
    assert markdown(res) == text


def test_an_agent_against_its_twin_differs_by_exactly_zero(store: Path) -> None:
    agents = {"greedy": make_agent("greedy"), "twin": make_agent("greedy")}
    res = run_benchmark(agents, split="test", episodes_per_scene=2, env_kwargs=_env(store),
                        progress=False, examples=0)  # fmt: skip
    pd = res.summary["twin"]["paired_diff_vs_ref"]
    assert pd["diff"] == 0.0 and pd["ci95"] == [0.0, 0.0]


def test_a_store_of_another_split_is_refused(store: Path) -> None:
    # the sites match, the split does not: the benchmark itself refuses
    other = Split("other", ("sandpiper",), 3000)
    with pytest.raises(ValueError, match="holds the 'test' split"):
        run_benchmark(["nadir"], split=other, env_kwargs=_env(store), progress=False,
                      examples=0)  # fmt: skip
    # another split's sites are not in the store at all: the source refuses
    with pytest.raises(ValueError, match="sites"):
        run_benchmark(["nadir"], split="validation", env_kwargs=_env(store), progress=False,
                      examples=0)  # fmt: skip


def test_summary_intervals_are_the_scene_bootstrap() -> None:
    rng = np.random.default_rng(0)
    scenes = [f"s{j}" for j in range(40) for _ in range(5)]
    p = rng.uniform(0.1, 0.9, 40)
    y = (rng.random(200) < np.repeat(p, 5)).astype(float)
    recs = [
        {
            "scene": sc,
            "landed_safe": bool(v),
            "false_safe": False,
            "nav_loss": False,
            "divert_m": 0.0,
            "return": 0.0,
        }
        for sc, v in zip(scenes, y, strict=True)
    ]
    draws = stats.scene_bootstrap_draws(scenes, 2000, 1)
    s = summarize(recs, draws=draws)
    reps = stats.bootstrap_replicates(scenes, y, draws)
    assert s["safe_rate_ci95"] == pytest.approx(list(np.quantile(reps, [0.025, 0.975])))
    assert s["icc"] == pytest.approx(stats.intraclass_correlation(scenes, y))
    wl, wh = s["safe_rate_wilson95"]
    bl, bh = s["safe_rate_ci95"]
    assert bh - bl > wh - wl  # clustered episodes: the honest interval is the wider one


def test_benchmark_cli_parser() -> None:
    from agents.cli import add_parsers

    ap = argparse.ArgumentParser()
    add_parsers(ap.add_subparsers(dest="command", required=True))
    a = ap.parse_args(["benchmark", "--agents", "nadir,greedy", "--scenes", "4",
                       "--episodes-per-scene", "2", "--forest", "f.png"])  # fmt: skip
    assert a.split == "test" and a.scenes == 4 and a.episodes_per_scene == 2
    assert a.reference == "greedy" and a.func.__name__ == "cmd_benchmark"
    t = ap.parse_args(["train-policy", "--out", "run"])
    assert t.eval_site == "osprey" and t.train_sites == ("nightingale", "kingfisher")
    with pytest.raises(SystemExit):
        ap.parse_args(["benchmark", "--split", "sandpiper"])

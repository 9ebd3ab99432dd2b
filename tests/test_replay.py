"""The replay path: precompute store, ReplaySource, and its agreement with the live path."""

from __future__ import annotations

import filecmp
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from hd_gym.envs import precompute as pc
from hd_gym.envs.config import make_config
from hd_gym.envs.replay import ReplaySource, ReplayWarning

TINY = dict(extent_m=12.8, resolution_m=0.1, image_size=64, descent_steps=2, mc_samples=2,
            divert_budget_m=2.0, start_jitter_m=1.0, obs_size=64, grid_size=8,
            sites=("sandpiper",))  # fmt: skip
SITE = "sandpiper"


def tiny(**kw: object) -> dict:
    return make_config({**TINY, **kw})


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "store"
    pc.precompute(out, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(), progress=False)
    return out


def _arrays(store: Path, name: str) -> dict[str, np.ndarray]:
    """Every stored array of a scene, read the way a user inspects one."""
    with np.load(store / "scenes" / name / pc.ARRAYS_FILE) as z:
        return {k: z[k] for k in z.files}


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _same_tree(a: Path, b: Path) -> bool:
    fa, fb = _files(a), _files(b)
    return fa == fb and all(filecmp.cmp(a / f, b / f, shallow=False) for f in fa)


# ------------------------------------------------------------------------- the store


def test_store_layout_and_manifest(store: Path) -> None:
    from hd_gym.files import npz_layout

    m = json.loads((store / "manifest.json").read_text())
    assert m["format"] == "bennu-hd-replay-2" and m["complete"] and m["scene_count"] == 2
    c = m["config"]
    assert c["image_size"] == 64 and c["descent_steps"] == 2 and c["mc_samples"] == 2
    assert c["obs_size"] == 64
    assert len(c["checkpoint_sha256"]) == 64 and c["entropy_threshold"] > 0
    assert [s["name"] for s in m["scenes"]] == ["sandpiper-0000", "sandpiper-0001"]
    meta = json.loads((store / "scenes/sandpiper-0000/scene.json").read_text())
    arrays = _arrays(store, "sandpiper-0000")
    assert {"safe", "elevation"} <= set(arrays)
    for k, lv in enumerate(meta["levels"]):
        size = lv["size"]
        assert size % 32 == 0 and size >= 64
        pts = arrays[f"level{k}/points"]
        assert pts.shape == (size, size, 3) and pts.dtype == np.float32
        # obs_size = image_size: the tables are the uint8 maps themselves (one phase)
        obs = arrays[f"level{k}/obs"]
        assert obs.shape == (1, 1, size, size, 3) and obs.dtype == np.uint8
        np.testing.assert_array_equal(obs[0, 0, :, :, 0], arrays[f"level{k}/image"])
    # one file, every array's data page-aligned for the single memory map
    layout = npz_layout(store / "scenes/sandpiper-0000" / pc.ARRAYS_FILE)
    assert set(layout) == set(arrays) and all(off % 4096 == 0 for off, _, _ in layout.values())
    assert not list((store / "scenes").glob(".tmp-*"))


def test_round_trip_views_are_slices_of_the_store(store: Path) -> None:
    src = ReplaySource(store, config=tiny())
    rng = np.random.default_rng(0)
    ep = src.new_scene(rng)
    assert ep.site == SITE and np.all(np.abs(ep.start_xy) <= 1.0)
    name = ep.meta["replay_scene"]
    for level, centre in ((0, ep.start_xy), (1, ep.start_xy + [1.5, -1.0])):
        v = src.view(level, centre, rng)
        r0, c0 = v.meta["crop_origin_rc"]
        assert not v.meta["padded"] and v.level == level
        stored = _arrays(store, name)
        for field in ("image", "prob_safe", "entropy", "mutual_info", "label", "points",
                      "valid"):  # fmt: skip
            full = stored[f"level{level}/{field}"]
            got = getattr(v, field)
            assert got.shape[:2] == (64, 64) and got.dtype == full.dtype
            np.testing.assert_array_equal(got, full[r0 : r0 + 64, c0 : c0 + 64])
            assert not got.flags.writeable
        # the centre pixel sees the ground below the requested centre
        err = np.linalg.norm(v.points[32, 32, :2] - centre)
        assert err <= 1.5 * v.gsd_m
        unseen = ~stored[f"level{level}/valid"]  # visibility ratio from the summed-area table
        assert 0.0 <= v.visibility_ratio <= 1.0 - unseen[r0 : r0 + 64, c0 : c0 + 64].mean() + 1e-9
    safe = _arrays(store, name)["safe"]
    meta = json.loads((store / "scenes" / name / "scene.json").read_text())
    x0, y0, res = (meta["dem"][k] for k in ("x0", "y0", "resolution"))
    i, j = 40, 70
    want = None if safe[i, j] == 255 else bool(safe[i, j])
    assert src.safe_at(np.array([x0 + j * res, y0 + i * res])) == want
    assert src.safe_at(np.array([100.0, 0.0])) is None
    src.close()


def test_crop_padding_at_the_border(store: Path) -> None:
    src = ReplaySource(store, config=tiny())
    rng = np.random.default_rng(1)
    src.new_scene(rng)
    far = src.view(1, np.array([60.0, 60.0]), rng)
    assert far.meta["padded"] and not far.valid.any()
    assert np.all(far.label == 255) and np.all(np.isnan(far.points))
    edge = src.view(0, np.array([6.0, 0.0]), rng)  # half off the level view
    assert edge.meta["padded"]
    r0, c0 = edge.meta["crop_origin_rc"]
    name = src.episode.meta["replay_scene"]
    full = _arrays(store, name)["level0/label"]
    m = full.shape[0]
    inside = m - c0
    assert 0 < inside < 64
    np.testing.assert_array_equal(edge.label[:, :inside], full[r0 : r0 + 64, c0:])
    assert np.all(edge.label[:, inside:] == 255) and not edge.valid[:, inside:].any()
    assert np.all(np.isnan(edge.points[:, inside:]))


def test_env_runs_full_episodes_on_replay(store: Path) -> None:
    import gymnasium as gym

    cfg = {**TINY, "source": "replay", "replay_dir": str(store)}
    env = gym.make("BennuHD-v0", config=cfg, max_episode_steps=2)
    obs, info = env.reset(seed=0)
    assert obs["safety"].shape == (1, 64, 64)
    for _ in range(6):
        done = False
        while not done:
            obs, reward, term, trunc, info = env.step(env.action_space.sample())
            done = term or trunc
        assert "truly_safe" in info
        env.reset()
    env.close()


def test_stored_observations_equal_the_env_computing_them(tmp_path: Path) -> None:
    """Observation tables (f = 4) give bit-identical observations to area-averaging each view."""
    from hd_gym.envs.bennu_hd import BennuHDEnv
    from hd_gym.envs.observation import observation_maps

    cfg = tiny(obs_size=16)
    out = tmp_path / "store"
    pc.precompute(out, sites=[SITE], scenes_per_site=1, seed=5, config=cfg, progress=False)
    src = ReplaySource(out, config=cfg)
    assert src.precomputed_obs
    rng = np.random.default_rng(0)
    src.new_scene(rng)
    for level, centre in ((0, (0.0, 0.0)), (1, (1.5, -2.0)), (0, (6.0, 0.0)), (1, (60.0, 0))):
        v = src.view(level, np.array(centre), rng)  # inside, half off and wholly off the view
        want = np.stack(observation_maps(v.image, v.prob_safe, v.entropy, 16), axis=-1)
        np.testing.assert_array_equal(v.obs, want, err_msg=f"level {level} centre {centre}")
    assert v.meta["padded"]
    runs = []
    for precomputed in (True, False):
        env = BennuHDEnv({**cfg, "source": "replay", "replay_dir": str(out)})
        env.source.precomputed_obs = precomputed  # False: the env area-averages every view
        env.action_space.seed(1)
        seq = [env.reset(seed=2)[0]]
        for _ in range(8):
            obs, _, term, _, _ = env.step(env.action_space.sample())
            seq.append(obs)
            if term:
                seq.append(env.reset()[0])
        assert (env.current_view.obs is not None) == precomputed
        runs.append(seq)
        env.close()
    for a, b in zip(*runs, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
            assert a[key].flags.writeable and a[key].flags.c_contiguous
    # another observation size than the store's: served, computed per step
    other = ReplaySource(out, config=tiny(obs_size=32))
    assert not other.precomputed_obs
    other.new_scene(rng)
    assert other.view(0, np.zeros(2), rng).obs is None


# ------------------------------------------------------------------- errors and resume


def test_missing_store_and_manifest_and_format(tmp_path: Path, store: Path) -> None:
    with pytest.raises(FileNotFoundError, match="bennu-hd precompute"):
        ReplaySource(tmp_path / "nowhere", config=tiny())
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no manifest.json"):
        ReplaySource(tmp_path / "empty", config=tiny())
    bad = tmp_path / "bad"
    bad.mkdir()
    m = json.loads((store / "manifest.json").read_text())
    (bad / "manifest.json").write_text(json.dumps({**m, "format": "something-else"}))
    with pytest.raises(ValueError, match="format"):
        ReplaySource(bad, config=tiny())


def test_config_mismatch_is_refused(store: Path, tmp_path: Path) -> None:
    for kw, what in ((dict(image_size=96, obs_size=32), "image_size"),
                     (dict(hazard_mode="roughness_only"), "hazard_mode"),
                     (dict(mc_samples=4), "mc_samples"),
                     (dict(gsd_schedule=(0.1, 0.06)), "gsd_schedule"),
                     (dict(divert_budget_m=5.0), "divert_budget_m"),
                     (dict(sites=("osprey",)), "sites")):  # fmt: skip
        with pytest.raises(ValueError, match=what) as err:
            ReplaySource(store, config=tiny(**kw))
        assert "bennu-hd precompute" in str(err.value)
    # a smaller reach than the store's is fine
    ReplaySource(store, config=tiny(divert_budget_m=1.0)).close()
    # precompute on an existing store with other arguments or settings
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    with pytest.raises(ValueError, match="scenes_per_site"):
        pc.precompute(copy, sites=[SITE], scenes_per_site=3, seed=3, config=tiny(),
                      progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="mc_samples"):
        pc.precompute(copy, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(mc_samples=3),
                      progress=False)  # fmt: skip
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("x")
    with pytest.raises(ValueError, match="not a replay store"):
        pc.precompute(tmp_path / "other", sites=[SITE], scenes_per_site=1, seed=3,
                      config=tiny(), progress=False)  # fmt: skip


def test_unreadable_scene_is_skipped_with_a_warning(store: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    victim = copy / "scenes/sandpiper-0001" / pc.ARRAYS_FILE
    victim.write_bytes(victim.read_bytes()[:100_000])  # truncated
    with pytest.warns(ReplayWarning, match="sandpiper-0001"):
        src = ReplaySource(copy, config=tiny())
    assert src.skipped_scenes == 1 and "arrays.npz: unreadable" in src.skipped["sandpiper-0001"]
    rng = np.random.default_rng(0)
    assert {src.new_scene(rng).meta["replay_scene"] for _ in range(10)} == {"sandpiper-0000"}
    import gymnasium as gym

    with pytest.warns(ReplayWarning):
        env = gym.make("BennuHD-v0", config={**TINY, "source": "replay", "replay_dir": str(copy)})
        _, info = env.reset(seed=0)
    assert info["skipped_scenes"] == 1  # the episode says what was left out
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["skipped_scenes"] == 1
    env.close()
    shutil.rmtree(copy / "scenes/sandpiper-0000")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReplayWarning)
        with pytest.raises(ValueError, match="no readable scene"):
            ReplaySource(copy, config=tiny())


def test_resume_redoes_only_missing_scenes(store: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    shutil.rmtree(copy / "scenes/sandpiper-0001")
    kept = copy / "scenes/sandpiper-0000" / pc.ARRAYS_FILE
    stamp = kept.stat().st_mtime_ns
    (copy / "scenes/.tmp-sandpiper-0001").mkdir(parents=True)  # a half-written scene
    (copy / "scenes/.tmp-sandpiper-0001" / pc.ARRAYS_FILE).write_bytes(b"PK")
    pc.precompute(copy, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(), progress=False)
    assert kept.stat().st_mtime_ns == stamp
    assert _same_tree(copy, store)  # bit-identical, manifest included


def test_interrupted_precompute_resumes_bit_identically(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "again"
    real = pc._render_scene
    calls = []

    def crash_on_second(*args: object) -> str:
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(pc, "_render_scene", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        pc.precompute(out, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(),
                      progress=False)  # fmt: skip
    m = json.loads((out / "manifest.json").read_text())
    assert not m["complete"] and [s["complete"] for s in m["scenes"]] == [True, False]
    with pytest.raises(ValueError, match="incomplete"):
        ReplaySource(out, config=tiny())
    monkeypatch.setattr(pc, "_render_scene", real)
    pc.precompute(out, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(), progress=False)
    assert _same_tree(out, store)  # same arguments, same bytes
    ReplaySource(out, config=tiny()).close()


def test_cli_parser_and_main(tmp_path: Path, store: Path, capsys: pytest.CaptureFixture) -> None:
    import argparse

    ap = argparse.ArgumentParser()
    pc.add_parser(ap.add_subparsers(dest="command", required=True))
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    args = ap.parse_args(["precompute", str(copy), "--sites", SITE, "--scenes", "2", "--seed",
                          "3", "--image-size", "64", "--descent-steps", "2", "--mc-samples",
                          "2", "--extent", "12.8", "--resolution", "0.1", "--divert-budget",
                          "2", "--start-jitter", "1", "--no-progress"])  # fmt: skip
    assert args.func(args) == 0  # resumes the complete store: nothing to do
    assert "2 scenes, complete=True" in capsys.readouterr().out
    assert _same_tree(copy, store)


def test_pickled_source_remaps(store: Path) -> None:
    import pickle

    src = ReplaySource(store, config=tiny())
    rng = np.random.default_rng(0)
    ep = src.new_scene(rng)
    v = src.view(0, ep.start_xy, rng)
    clone = pickle.loads(pickle.dumps(src))
    np.testing.assert_array_equal(clone.view(0, ep.start_xy, rng).prob_safe, v.prob_safe)


# ------------------------------------------------------------ agreement with the live path


def _agreement(replay, live) -> dict[str, float]:  # noqa: ANN001 - two Views
    """Live-vs-replay figures of one view pair (see docs/replay.md)."""
    both = (replay.label != 255) & (live.label != 255)
    seen = replay.valid & live.valid
    call_r, call_l = replay.prob_safe > 0.5, live.prob_safe > 0.5
    decisive = (
        seen & (np.abs(replay.prob_safe - 0.5) >= 0.1) & (np.abs(live.prob_safe - 0.5) >= 0.1)
    )
    s = replay.label.shape[0] // 2
    err = np.linalg.norm(replay.points[s, s, :2] - live.points[s, s, :2])
    return {
        "label_agreement": float((replay.label[both] == live.label[both]).mean()),
        "prob_abs_diff": float(np.abs(replay.prob_safe[seen] - live.prob_safe[seen]).mean()),
        "safe_call_agreement": float((call_r == call_l)[seen].mean()),
        "decisive_fraction": float(decisive.mean()),
        "decisive_call_agreement": float((call_r == call_l)[decisive].mean())
        if decisive.any()
        else float("nan"),
        "centre_error_gsd": float(err / live.gsd_m),
        "off_nadir_deg": float(replay.meta["crop_off_nadir_deg"]),
    }


def _measure(
    store: Path,
    cfg: dict,
    centres: list[tuple[int, int, tuple[float, float]]],
    rescale: bool = False,
) -> list:
    from hd_gym.envs.live import load_model, make_view
    from hd_gym.render import make_renderer
    from hd_gym.scene import Scene, Sun

    src = ReplaySource(store, config=cfg, rescale=rescale)
    model, _ = load_model(cfg["checkpoint"], "cpu")
    renderer = make_renderer(cfg["renderer"])
    rows = json.loads((store / "manifest.json").read_text())["scenes"]
    out = []
    for scene_index, level, centre in centres:
        row = rows[scene_index]
        src._current, src._scene = row, None  # serve this stored scene
        scene = Scene.from_site(row["site"], row["scene_seed"], extent_m=cfg["extent_m"],
                                resolution_m=cfg["resolution_m"])  # fmt: skip
        c = np.array(centre, np.float64)
        rv = src.view(level, c, np.random.default_rng(0))
        lv = make_view(scene, level=level, center_xy=c, gsd_m=cfg["gsd_schedule"][level],
                       size=cfg["image_size"], camera=cfg["camera"],
                       sun=Sun(row["sun_incidence_deg"], row["sun_azimuth_deg"]),
                       renderer=renderer, model=model, mc_samples=cfg["mc_samples"],
                       hazard_mode=cfg["hazard_mode"], seed=row["level_seeds"][level])  # fmt: skip
        a = _agreement(rv, lv)
        a.update(scene=row["name"], level=level, centre=centre)
        out.append(a)
    src.close()
    return out


def _report(rows: list[dict]) -> None:
    print()
    for a in rows:
        print(
            f"  {a['scene']} level {a['level']} centre {a['centre']}: label agreement "
            f"{a['label_agreement']:.3f}, mean |dP(safe)| {a['prob_abs_diff']:.3f}, "
            f"P>0.5 agreement {a['safe_call_agreement']:.3f} (on the "
            f"{100 * a['decisive_fraction']:.0f}% decisive pixels, |P-0.5| >= 0.1 in both: "
            f"{a['decisive_call_agreement']:.3f}), centre error {a['centre_error_gsd']:.2f} GSD, "
            f"crop off-nadir {a['off_nadir_deg']:.1f} deg"
        )


def test_replay_agrees_with_live_views(store: Path) -> None:
    """Tiny config: 8.7 m altitude at the last level, so the geometry is harsher than the
    defaults' (35 m). Labels are the sharpest test: a 1 px shift alone changes ~10 % of them."""
    cfg = tiny()
    centres = [(0, 0, (0.3, -0.4)), (0, 1, (1.5, 2.0)), (1, 1, (-2.8, -1.2)),
               (1, 0, (-2.0, 2.5))]  # fmt: skip
    rows = _measure(store, cfg, centres)
    _report(rows)
    for a in rows:
        near = a["off_nadir_deg"] < 3.0
        assert a["label_agreement"] >= (0.95 if near else 0.7)
        assert a["centre_error_gsd"] <= 1.0
        # the crop of a wide nadir view sees the ground from up to ~20 deg off its axis at this
        # low altitude; BICNet's answer moves with the perspective (and with the checkpoint)
        assert a["prob_abs_diff"] <= (0.1 if a["off_nadir_deg"] < 15.0 else 0.2)


def test_rescaled_views(store: Path) -> None:
    src = ReplaySource(store, config=tiny(), rescale=True)
    rng = np.random.default_rng(0)
    ep = src.new_scene(rng)
    for level, centre in ((0, ep.start_xy), (1, np.array([2.5, -2.0])), (1, np.array([30.0, 0]))):
        v = src.view(level, centre, rng)
        assert v.prob_safe.shape == (64, 64) and v.points.shape == (64, 64, 3)
        assert v.valid.dtype == bool and not v.prob_safe.flags.writeable
        assert np.all(v.label[~v.valid] == 255) and np.all(np.isnan(v.points[~v.valid]))
        if v.valid[32, 32]:
            assert np.linalg.norm(v.points[32, 32, :2] - centre) <= 1.5 * v.gsd_m
    assert not v.valid.any()


def test_replay_agrees_with_live_views_default_config(tmp_path: Path) -> None:
    """The env defaults (51.2 m at 5 cm, 256 px, 3 levels, T = 8) over one scene."""
    cfg = make_config(sites=("osprey",))
    out = tmp_path / "store"
    pc.precompute(out, sites=["osprey"], scenes_per_site=1, seed=0, config=cfg, progress=False)
    centres = [(0, 0, (0.5, -1.0)), (0, 1, (6.0, 4.0)), (0, 2, (-3.0, 2.0)),
               (0, 2, (1.0, 11.0)), (0, 0, (-11.0, -9.0))]  # fmt: skip
    plain = _measure(out, cfg, centres)
    _report(plain)
    scaled = _measure(out, cfg, centres, rescale=True)
    _report(scaled)
    for a in plain + scaled:
        near = a["off_nadir_deg"] < 3.0
        assert a["label_agreement"] >= (0.9 if near else 0.55)
        assert a["centre_error_gsd"] <= 1.0
        assert a["prob_abs_diff"] <= 0.1
    mean = [np.mean([a["label_agreement"] for a in rows]) for rows in (plain, scaled)]
    assert mean[1] >= mean[0] - 0.01

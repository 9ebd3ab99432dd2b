"""The replay path: the lean precompute store, ReplaySource, and its agreement with live views.

The store fixture records the full-resolution level views that precompute reduces to the
lattice (by wrapping ``precompute.lattice_arrays``), so every stored array and every replay
view is checked against a direct computation on the full-resolution pixels.
"""

from __future__ import annotations

import filecmp
import hashlib
import json
import math
import shutil
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from hd_gym.envs import precompute as pc
from hd_gym.envs.config import make_config
from hd_gym.envs.observation import LN2, epistemic_u8, observation_maps
from hd_gym.envs.replay import ReplaySource, ReplayWarning

TINY = dict(extent_m=12.8, resolution_m=0.1, image_size=64, descent_steps=2, mc_samples=2,
            divert_budget_m=2.0, start_jitter_m=1.0, obs_size=32, grid_size=8,
            sites=("sandpiper",))  # fmt: skip
SITE = "sandpiper"
STRIDE, OFF = 2, 0  # TINY's lattice: image_size / obs_size, (image_size // 2) % STRIDE
FULL_FIELDS = ("image", "prob_safe", "entropy", "mutual_info", "label", "points", "depth",
               "shadow")  # fmt: skip
# an exotic config whose lattice has a non-zero offset: f = 32, o = 144 % 32 = 16
OFFSET = dict(extent_m=25.6, resolution_m=0.1, image_size=288, obs_size=9, grid_size=3,
              descent_steps=1, mc_samples=1, divert_budget_m=1.0, start_jitter_m=0.5,
              sites=("osprey",))  # fmt: skip


def tiny(**kw: object) -> dict:
    return make_config({**TINY, **kw})


def _precompute_recording(out: Path, cfg: dict, **kw: object) -> dict[str, list[dict]]:
    """precompute(out, ...) (workers=1) and the full-resolution level views of every scene."""
    full: dict[str, list[dict]] = {}
    current: list[str] = []
    real_scene, real_lattice = pc.scene_bytes, pc.lattice_arrays

    def scene_bytes(c: pc.ReplayConfig, draw: pc.SceneDraw) -> tuple[str, bytes, bytes]:
        current.append(draw.name)
        full[draw.name] = []
        return real_scene(c, draw)

    def lattice_arrays(c: pc.ReplayConfig, *maps: np.ndarray) -> dict[str, np.ndarray]:
        full[current[-1]].append({k: np.array(a) for k, a in zip(FULL_FIELDS, maps, strict=True)})
        return real_lattice(c, *maps)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pc, "scene_bytes", scene_bytes)
        mp.setattr(pc, "lattice_arrays", lattice_arrays)
        pc.precompute(out, config=cfg, progress=False, **kw)
    return full


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[dict]]]:
    out = tmp_path_factory.mktemp("replay") / "store"
    full = _precompute_recording(out, tiny(), sites=[SITE], scenes_per_site=2, seed=3)
    return out, full


@pytest.fixture(scope="module")
def store(recorded: tuple[Path, dict]) -> Path:
    return recorded[0]


@pytest.fixture(scope="module")
def offset_recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("replay") / "offset"
    cfg = make_config(OFFSET)
    full = _precompute_recording(out, cfg, sites=["osprey"], scenes_per_site=1, seed=1)
    return out, full


def _arrays(store: Path, name: str) -> dict[str, np.ndarray]:
    """Every stored array of a scene, read the way a user inspects one."""
    with np.load(store / "scenes" / name / pc.ARRAYS_FILE) as z:
        return {k: z[k] for k in z.files}


def _meta(store: Path, name: str) -> dict:
    return json.loads((store / "scenes" / name / "scene.json").read_text())


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _same_tree(a: Path, b: Path) -> bool:
    fa, fb = _files(a), _files(b)
    return fa == fb and all(filecmp.cmp(a / f, b / f, shallow=False) for f in fa)


def _unpack(bits: np.ndarray, width: int) -> np.ndarray:
    """Row-wise bit-packed mask -> bool (an independent unpacking: MSB first per byte)."""
    shifts = np.arange(7, -1, -1, dtype=np.uint8)
    out = ((bits[:, :, None] >> shifts) & 1).reshape(bits.shape[0], -1).astype(bool)
    assert not out[:, width:].any()  # the padding bits of the last byte are zero
    return out[:, :width]


def _seen(points: np.ndarray) -> np.ndarray:
    return np.isfinite(points).all(axis=-1)


def _lattice(a: np.ndarray, f: int, o: int) -> np.ndarray:
    """The lattice pixels (o + f i, o + f j) of a full-resolution map, by index lists."""
    idx = np.arange(o, a.shape[0], f)
    return a[np.ix_(idx, idx)]


def _pixel_crop(a: np.ndarray, r0: int, c0: int, s: int, pad: object) -> np.ndarray:
    """The s x s pixel crop at (r0, c0) of ``a``, surrounded by ``pad``: pad wide, then slice."""
    w = s + abs(r0) + abs(c0) + 2
    big = np.pad(a, ((w, w), (w, w)) + ((0, 0),) * (a.ndim - 2), constant_values=pad)
    return big[r0 + w : r0 + w + s, c0 + w : c0 + w + s]


# ------------------------------------------------------------------------- the store


def _check_level_arrays(stored: dict, full: dict, k: int, f: int, o: int, q: int) -> None:
    """The stored lattice arrays of level k against the full-resolution level view."""
    pts = full["points"]
    seen = _seen(pts)
    assert pts.shape[0] == f * q
    xy = _lattice(pts, f, o)[..., :2].copy()
    xy[~_lattice(seen, f, o)] = np.nan
    np.testing.assert_array_equal(stored[f"level{k}/points"], xy)
    for name in ("prob_safe", "entropy", "label"):
        np.testing.assert_array_equal(stored[f"level{k}/{name}"], _lattice(full[name], f, o))
    mi = _lattice(full["mutual_info"], f, o).astype(np.float16)
    np.testing.assert_array_equal(stored[f"level{k}/mutual_info"], mi)
    want = np.stack([*observation_maps(full["image"], full["prob_safe"], full["entropy"], q),
                     epistemic_u8(full["mutual_info"], q)], axis=-1)  # fmt: skip
    np.testing.assert_array_equal(stored[f"level{k}/obs"], want)
    # summed-area tables: entry [i, j] sums the pixels [0, f i) x [0, f j)
    lit = seen & ~full["shadow"]
    depth = np.where(seen, full["depth"].astype(np.float64), 0.0)
    assert np.isfinite(full["depth"][seen]).all()  # a seen pixel has a depth
    counts, dsum = stored[f"level{k}/counts"], stored[f"level{k}/depth_sum"]
    rng = np.random.default_rng(k)
    for i, j in [(q, q), (0, q), (q // 2, q), *rng.integers(0, q + 1, (12, 2)).tolist()]:
        a, b = f * i, f * j
        assert counts[i, j].tolist() == [int(lit[:a, :b].sum()), int(seen[:a, :b].sum())]
        assert math.isclose(dsum[i, j], depth[:a, :b].sum(), rel_tol=1e-12, abs_tol=1e-9)


def test_store_layout_and_manifest(recorded: tuple[Path, dict]) -> None:
    from hd_gym.files import npz_layout
    from hd_gym.terrain import TERRAIN_VERSION

    store, full = recorded
    m = json.loads((store / "manifest.json").read_text())
    assert m["format"] == "bennu-hd-replay-4" and m["complete"] and m["scene_count"] == 2
    c = m["config"]
    assert (c["image_size"], c["obs_size"], c["grid_size"]) == (64, 32, 8)
    assert c["descent_steps"] == 2 and c["mc_samples"] == 2 and len(c["gsd_schedule"]) == 2
    sha = hashlib.sha256(pc.default_checkpoint_path().read_bytes()).hexdigest()
    assert c["checkpoint_sha256"] == sha and c["entropy_threshold"] > 0
    assert c["terrain_version"] == m["terrain_version"] == TERRAIN_VERSION
    assert c["hazard_params"]["resolution"] == 0.1 and c["hazard_params"]["mode"] == c[
        "hazard_mode"] == "slope_roughness"  # fmt: skip
    assert [s["name"] for s in m["scenes"]] == ["sandpiper-0000", "sandpiper-0001"]
    assert all(s["complete"] for s in m["scenes"])
    assert sorted(full) == ["sandpiper-0000", "sandpiper-0001"]
    for name in full:
        meta = _meta(store, name)
        arrays = _arrays(store, name)
        assert meta["format"] == "bennu-hd-replay-4"
        assert meta["lattice"] == {"stride": STRIDE, "offset": OFF}
        h, w = meta["dem"]["shape"]
        cc = meta["coarse_cells"]
        want = {"safe_bits": ((h, -(-w // 8)), np.uint8), "valid_bits": ((h, -(-w // 8)), np.uint8),
                "coarse_z": ((-(-h // cc), -(-w // cc)), np.float32)}  # fmt: skip
        assert len(meta["levels"]) == len(full[name]) == 2
        for k, lv in enumerate(meta["levels"]):
            size = lv["size"]
            assert size % 32 == 0 and size >= 64 and size % STRIDE == 0
            q = size // STRIDE
            want.update({f"level{k}/obs": ((q, q, 4), np.uint8),
                         f"level{k}/points": ((q, q, 2), np.float32),
                         f"level{k}/prob_safe": ((q, q), np.float32),
                         f"level{k}/entropy": ((q, q), np.float32),
                         f"level{k}/mutual_info": ((q, q), np.float16),
                         f"level{k}/label": ((q, q), np.uint8),
                         f"level{k}/counts": ((q + 1, q + 1, 2), np.int32),
                         f"level{k}/depth_sum": ((q + 1, q + 1), np.float64)})  # fmt: skip
            assert full[name][k]["image"].shape == (size, size)
            _check_level_arrays(arrays, full[name][k], k, STRIDE, OFF, q)
        assert set(arrays) == set(want)
        for key, (shape, dtype) in want.items():
            assert arrays[key].shape == shape and arrays[key].dtype == dtype, key
        # one file, every array's data page-aligned for the single memory map
        layout = npz_layout(store / "scenes" / name / pc.ARRAYS_FILE)
        assert set(layout) == set(arrays)
        assert all(off % 4096 == 0 for off, _, _ in layout.values())
    assert not list((store / "scenes").glob(".tmp-*"))


def test_stored_truth_is_alhat_of_the_regenerated_scene(store: Path) -> None:
    from hd_gym.hazard import alhat
    from hd_gym.scene import Scene

    cfg = tiny()
    m = json.loads((store / "manifest.json").read_text())
    src = ReplaySource(store, config=cfg)
    rng = np.random.default_rng(0)
    for row in m["scenes"]:
        scene = Scene.from_site(row["site"], row["scene_seed"], extent_m=cfg["extent_m"],
                                resolution_m=cfg["resolution_m"])  # fmt: skip
        d = scene.dem
        hz = alhat(d.elevation, d.resolution, mode=cfg["hazard_mode"])
        mode_map = scene.hazard(cfg["hazard_mode"])
        np.testing.assert_array_equal(mode_map.safe, hz.safe)
        np.testing.assert_array_equal(mode_map.valid, hz.valid)
        assert m["config"]["hazard_params"] == asdict(hz.params)  # the store names the params
        arrays, meta = _arrays(store, row["name"]), _meta(store, row["name"])
        assert meta["dem"]["shape"] == list(d.shape)
        assert (meta["dem"]["x0"], meta["dem"]["y0"], meta["dem"]["resolution"]) == (
            d.x0, d.y0, d.resolution)  # fmt: skip
        w = d.shape[1]
        np.testing.assert_array_equal(_unpack(arrays["valid_bits"], w), hz.valid)
        np.testing.assert_array_equal(_unpack(arrays["safe_bits"], w), hz.safe & hz.valid)
        assert hz.safe.any() and (hz.valid & ~hz.safe).any() and not hz.valid.all()
        # coarse heights: block means of the finite DEM heights
        c = meta["coarse_cells"]
        z = d.elevation
        for i in range(arrays["coarse_z"].shape[0]):
            for j in range(arrays["coarse_z"].shape[1]):
                block = z[c * i : c * i + c, c * j : c * j + c]
                ok = np.isfinite(block)
                want = block[ok].mean() if ok.any() else np.nan
                np.testing.assert_allclose(arrays["coarse_z"][i, j], want, rtol=1e-6)
        zc = float(scene.surface_at(np.zeros(1), np.zeros(1))[0][0])
        assert math.isclose(meta["center_z"], zc, rel_tol=1e-12, abs_tol=1e-12)
        src.new_scene(rng, scene=row["name"])
        np.testing.assert_array_equal(src.truth.safe, hz.safe & hz.valid)
        np.testing.assert_array_equal(src.truth.valid, hz.valid)
    src.close()


def test_live_and_replay_safe_at_agree(store: Path) -> None:
    from hd_gym.envs.live import LiveSource

    cfg = tiny()
    live, replay = LiveSource(cfg), ReplaySource(store, config=cfg)
    rng = np.random.default_rng(7)
    grid = np.linspace(-6.6, 6.6, 67)
    pts = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)
    pts = np.concatenate([pts, rng.uniform(-7.0, 7.0, (300, 2)), [[100.0, 0.0], [0.0, -50.0]]])
    for row in replay.scene_rows:
        live.new_scene(rng, scene=row)
        replay.new_scene(rng, scene=row["name"])
        answers = [(live.safe_at(p), replay.safe_at(p)) for p in pts]
        bad = [(p, a, b) for p, (a, b) in zip(pts, answers, strict=True) if a != b]
        assert not bad, bad[:5]
        got = {a for a, _ in answers}
        assert got == {True, False, None}  # the grid meets safe, unsafe and unknown cells
        some = rng.uniform(-5.0, 5.0, (20, 2))
        np.testing.assert_array_equal(replay.truth.expected_safety(some, 0.3),
                                      live.truth.expected_safety(some, 0.3))  # fmt: skip
    live.close()
    replay.close()


# --------------------------------------------------------------------------- the views


def _nearest_lattice_entry(points: np.ndarray, f: int, o: int, xy: np.ndarray) -> tuple[int, int]:
    """Brute force over the whole level view: the lattice pixel whose point is nearest xy."""
    lat = _lattice(points, f, o)
    d = np.hypot(lat[..., 0].astype(np.float64) - xy[0], lat[..., 1].astype(np.float64) - xy[1])
    d[~_seen(lat)] = np.inf
    a, b = np.unravel_index(int(np.argmin(d)), d.shape)
    return int(a), int(b)


def _check_view(v, full: dict, cfg: dict, focal_px: float, centre: np.ndarray) -> None:  # noqa: ANN001
    """A replay view against the full-resolution level view it was cut from."""
    s, n = cfg["image_size"], cfg["obs_size"]
    f, o = s // n, (s // 2) % (s // n)
    assert (v.stride, v.offset) == (f, o)
    m = full["image"].shape[0]
    # the centre pixel s // 2 is the lattice pixel whose point lies nearest the aim; for an aim
    # far off the level view's ground, the nearest of its 3 x 3 neighbours (a local search)
    lat = _lattice(full["points"], f, o)
    dist = np.hypot(lat[..., 0] - centre[0], lat[..., 1] - centre[1]).astype(np.float64)
    dist[~_seen(lat)] = np.inf
    r0, c0 = v.meta["crop_origin_rc"]
    assert r0 % f == 0 and c0 % f == 0
    a, b = (r0 + s // 2 - o) // f, (c0 + s // 2 - o) // f
    best = _nearest_lattice_entry(full["points"], f, o, centre)
    if dist[best] <= 2 * f * v.gsd_m:
        assert (a, b) == best, (centre, dist[a, b], dist[best])
    else:
        assert dist[a, b] == dist[max(a - 1, 0) : a + 2, max(b - 1, 0) : b + 2].min()
    e = v.index((s // 2, s // 2))
    assert v.pixel(e) == (s // 2, s // 2)
    cell = s // cfg["grid_size"]  # every grid-cell centre is a lattice pixel too
    for px in [(cell * i + cell // 2, cell * j + cell // 2) for i in range(cfg["grid_size"])
               for j in range(cfg["grid_size"])]:  # fmt: skip
        assert v.pixel(v.index(px)) == px
    assert v.meta["padded"] == (not (0 <= r0 and r0 + s <= m and 0 <= c0 and c0 + s <= m))
    # per-pixel maps: the lattice pixels of the (padded) full-resolution crop
    pts = _pixel_crop(full["points"], r0, c0, s, np.nan)
    seen = _seen(pts)
    xy = _lattice(pts, f, o)[..., :2].copy()
    xy[~_lattice(seen, f, o)] = np.nan
    np.testing.assert_array_equal(v.points, xy)
    np.testing.assert_array_equal(v.valid, _lattice(seen, f, o))
    np.testing.assert_array_equal(v.points[e], xy[e])
    for name, pad in (("prob_safe", 0.0), ("entropy", LN2), ("label", 255)):
        want = _lattice(_pixel_crop(full[name], r0, c0, s, pad), f, o)
        np.testing.assert_array_equal(getattr(v, name), want.astype(full[name].dtype), name)
    mi = _lattice(_pixel_crop(full["mutual_info"], r0, c0, s, 0.0), f, o).astype(np.float16)
    np.testing.assert_array_equal(v.mutual_info, mi)
    # the observation: the env's area-averaging of the padded full-resolution crop
    crops = [_pixel_crop(full[k], r0, c0, s, p) for k, p in (("image", 0), ("prob_safe", 0.0),
                                                              ("entropy", LN2),
                                                              ("mutual_info", 0.0))]  # fmt: skip
    want_obs = np.stack([*observation_maps(*crops[:3], n), epistemic_u8(crops[3], n)], axis=-1)
    np.testing.assert_array_equal(v.obs, want_obs)
    np.testing.assert_array_equal(v.image, want_obs[..., 0])
    # visibility and altitude: direct sums over the crop's pixels
    shadow = _pixel_crop(full["shadow"], r0, c0, s, False)
    assert v.visibility_ratio == int((seen & ~shadow).sum()) / (s * s)
    depth = _pixel_crop(full["depth"], r0, c0, s, np.nan).astype(np.float64)
    assert math.isclose(v.altitude_m, depth[seen].mean(), rel_tol=1e-9)
    assert math.isclose(v.gsd_m, v.altitude_m / focal_px, rel_tol=1e-12)
    for arr in (v.obs, v.points, v.prob_safe, v.entropy, v.mutual_info, v.label):
        assert not arr.flags.writeable


def test_views_are_lattice_crops_of_the_full_resolution_views(recorded: tuple[Path, dict]) -> None:
    from hd_gym.camera import get_camera

    store, full = recorded
    cfg = tiny()
    focal = get_camera(cfg["camera"], cfg["image_size"]).focal_px
    src = ReplaySource(store, config=cfg)
    rng = np.random.default_rng(0)
    centres = [(0.0, 0.0), (0.37, -0.81), (1.5, 2.0), (-2.9, 2.6), (3.0, -3.0), (6.0, 0.0),
               (-6.3, -6.3), (60.0, 60.0), (-40.0, 3.0)]  # fmt: skip
    padded = 0
    for name in src.scene_names:
        ep = src.new_scene(rng, scene=name)
        assert ep.meta["replay_scene"] == name and np.all(np.abs(ep.start_xy) <= 1.0)
        for k, lv in enumerate(_meta(store, name)["levels"]):
            assert math.isclose(lv["focal_px"], focal, rel_tol=1e-12)  # the env's camera
            for c in [*centres, tuple(ep.start_xy)]:
                v = src.view(k, np.array(c), rng)
                assert v.level == k and v.obs.shape == (32, 32, 4)
                _check_view(v, full[name][k], cfg, focal, np.array(c))
                padded += v.meta["padded"]
    assert padded >= 6  # the border and far-away views were padded
    src.close()


def test_views_on_a_lattice_with_an_offset(offset_recorded: tuple[Path, dict]) -> None:
    """f = 32, o = 16: the centre pixel and the grid-cell centres are mid-block pixels."""
    from hd_gym.camera import get_camera

    store, full = offset_recorded
    cfg = make_config(OFFSET)
    assert _meta(store, "osprey-0000")["lattice"] == {"stride": 32, "offset": 16}
    focal = get_camera(cfg["camera"], cfg["image_size"]).focal_px
    src = ReplaySource(store, config=cfg)
    rng = np.random.default_rng(0)
    src.new_scene(rng)
    for c in [(0.0, 0.0), (0.4, -1.3), (2.0, 2.0), (-11.0, 7.0), (80.0, 0.0)]:
        v = src.view(0, np.array(c), rng)
        assert v.obs.shape == (9, 9, 4)
        _check_view(v, full["osprey-0000"][0], cfg, focal, np.array(c))
    src.close()


def test_env_runs_full_episodes_on_replay(store: Path) -> None:
    import gymnasium as gym

    cfg = {**TINY, "source": "replay", "replay_dir": str(store)}
    env = gym.make("BennuHD-v0", config=cfg, max_episode_steps=2)
    obs, info = env.reset(seed=0)
    assert obs["safety"].shape == (1, 32, 32)
    for _ in range(6):
        view = env.unwrapped.current_view
        np.testing.assert_array_equal(obs["safety"][0], view.obs[..., 1])  # the stored blocks
        done = False
        while not done:
            obs, reward, term, trunc, info = env.step(env.action_space.sample())
            done = term or trunc
        assert "truly_safe" in info
        obs, info = env.reset()
    env.close()


def test_pickled_source_remaps(store: Path) -> None:
    import pickle

    src = ReplaySource(store, config=tiny())
    rng = np.random.default_rng(0)
    ep = src.new_scene(rng)
    v = src.view(0, ep.start_xy, rng)
    clone = pickle.loads(pickle.dumps(src))
    w = clone.view(0, ep.start_xy, rng)
    for name in ("prob_safe", "obs", "points", "label"):
        np.testing.assert_array_equal(getattr(w, name), getattr(v, name))
    assert clone.safe_at(ep.start_xy) == src.safe_at(ep.start_xy)


# ------------------------------------------------------------------- errors and resume


def test_missing_store_and_manifest_and_format(tmp_path: Path, store: Path) -> None:
    with pytest.raises(FileNotFoundError, match="bennu-hd precompute"):
        ReplaySource(tmp_path / "nowhere", config=tiny())
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no manifest.json"):
        ReplaySource(tmp_path / "empty", config=tiny())
    m = json.loads((store / "manifest.json").read_text())
    for fmt in ("something-else", "bennu-hd-replay-2", "bennu-hd-replay-1"):
        bad = tmp_path / fmt
        bad.mkdir()
        (bad / "manifest.json").write_text(json.dumps({**m, "format": fmt}))
        with pytest.raises(ValueError, match=f"format '{fmt}'") as err:
            ReplaySource(bad, config=tiny())
        msg = str(err.value)
        assert "bennu-hd-replay-4" in msg and f"bennu-hd precompute {bad}" in msg
        assert ("older" in msg) == fmt.startswith("bennu-hd-replay")
        with pytest.raises(ValueError, match="holds format"):  # precompute will not mix them
            pc.precompute(bad, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(),
                          progress=False)  # fmt: skip


def test_config_mismatch_is_refused(store: Path, tmp_path: Path) -> None:
    for kw, what in ((dict(image_size=96, obs_size=32), "image_size"),
                     (dict(obs_size=16), "obs_size"),
                     (dict(obs_size=64, grid_size=16), "grid_size"),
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
    with pytest.raises(ValueError, match="only grows"):
        pc.precompute(copy, sites=[SITE], scenes_per_site=1, seed=3, config=tiny(),
                      progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="seed=3"):  # growing keeps every other argument
        pc.precompute(copy, sites=[SITE], scenes_per_site=3, seed=4, config=tiny(),
                      progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="mc_samples"):
        pc.precompute(copy, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(mc_samples=3),
                      progress=False)  # fmt: skip
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("x")
    with pytest.raises(ValueError, match="not a replay store"):
        pc.precompute(tmp_path / "other", sites=[SITE], scenes_per_site=1, seed=3,
                      config=tiny(), progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="grid_size=16: the cell centres"):  # off the lattice
        pc.precompute(tmp_path / "x", sites=[SITE], scenes_per_site=1, seed=3,
                      config=tiny(obs_size=16, grid_size=16), progress=False)  # fmt: skip
    assert not (tmp_path / "x").exists()


def test_terrain_alhat_and_checkpoint_changes_are_refused(store: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    original = json.loads((store / "manifest.json").read_text())

    def refused(edit, match: str, **kw: object) -> str:  # noqa: ANN001 - edits a config dict
        m = json.loads(json.dumps(original))
        edit(m["config"])
        (copy / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(ValueError, match=match) as err:
            ReplaySource(copy, config=tiny(**kw))
        assert "bennu-hd precompute" in str(err.value)
        return str(err.value)

    msg = refused(lambda c: c.update(terrain_version="terrain-0"), "terrain_version")
    assert "'terrain-0' in the store" in msg
    msg = refused(lambda c: c["hazard_params"].update(roughness_max=0.05), "ALHAT parameters")
    assert "roughness_max=0.05 vs 0.035" in msg
    msg = refused(lambda c: c["hazard_params"].update(lander_diameter=0.5), "ALHAT parameters")
    assert "lander_diameter=0.5 vs 0.35" in msg
    msg = refused(lambda c: c.update(checkpoint_sha256="0" * 64), "another checkpoint")
    assert "shipped default" in msg and "000000000000..." in msg
    other = tmp_path / "other.pt"
    other.write_bytes(b"not the shipped weights")
    msg = refused(lambda c: None, "another checkpoint", checkpoint=str(other))
    assert str(other) in msg
    (copy / "manifest.json").write_text(json.dumps(original))
    ReplaySource(copy, config=tiny()).close()  # the unedited copy is served


def test_replay_scenes_serves_only_the_first_scenes_of_each_site(store: Path) -> None:
    full = ReplaySource(store, config=tiny())
    assert full.scene_names == ["sandpiper-0000", "sandpiper-0001"]
    one = ReplaySource(store, config=tiny(replay_scenes=1))
    assert one.scene_names == ["sandpiper-0000"]
    rng = np.random.default_rng(0)
    assert {one.new_scene(rng).meta["replay_scene"] for _ in range(10)} == {"sandpiper-0000"}
    assert ReplaySource(store, config=tiny(replay_scenes=5)).scene_names == full.scene_names
    with pytest.raises(ValueError, match="replay_scenes"):
        tiny(replay_scenes=0)


def test_unreadable_scene_is_skipped_with_a_warning(store: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    victim = copy / "scenes/sandpiper-0001" / pc.ARRAYS_FILE
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # truncated
    with pytest.warns(ReplayWarning, match="sandpiper-0001"):
        src = ReplaySource(copy, config=tiny())
    assert src.skipped_scenes == 1 and "arrays.npz: unreadable" in src.skipped["sandpiper-0001"]
    rng = np.random.default_rng(0)
    assert {src.new_scene(rng).meta["replay_scene"] for _ in range(10)} == {"sandpiper-0000"}
    assert src.scene_names == ["sandpiper-0000"]
    import gymnasium as gym

    with pytest.warns(ReplayWarning):
        env = gym.make("BennuHD-v0", config={**TINY, "source": "replay", "replay_dir": str(copy)})
        _, info = env.reset(seed=0)
    assert info["skipped_scenes"] == 1  # the episode says what was left out
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["skipped_scenes"] == 1
    env.close()
    # an array of the wrong shape is skipped too
    arrays = _arrays(store, "sandpiper-0001")
    arrays["level1/counts"] = arrays["level1/counts"][:-1]
    from hd_gym.files import npz_aligned_bytes

    victim.write_bytes(npz_aligned_bytes(arrays))
    with pytest.warns(ReplayWarning, match="level1/counts is int32"):
        ReplaySource(copy, config=tiny()).close()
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


def test_a_grown_store_equals_one_written_whole(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "grown"
    pc.precompute(out, sites=[SITE], scenes_per_site=1, seed=3, config=tiny(), progress=False)
    first = (out / "scenes/sandpiper-0000" / pc.ARRAYS_FILE).stat().st_mtime_ns
    pc.precompute(out, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(), progress=False)
    assert (out / "scenes/sandpiper-0000" / pc.ARRAYS_FILE).stat().st_mtime_ns == first
    assert _same_tree(out, store)  # scene 0 untouched, scene 1 and the manifest as if whole


def test_interrupted_precompute_resumes_bit_identically(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "again"
    real = pc.scene_bytes
    calls = []

    def crash_on_second(*args: object) -> tuple[str, bytes, bytes]:
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(pc, "scene_bytes", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        pc.precompute(out, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(),
                      progress=False)  # fmt: skip
    m = json.loads((out / "manifest.json").read_text())
    assert not m["complete"] and [s["complete"] for s in m["scenes"]] == [True, False]
    assert sorted(p.name for p in (out / "scenes").iterdir()) == ["sandpiper-0000"]
    with pytest.raises(ValueError, match="incomplete"):
        ReplaySource(out, config=tiny())
    monkeypatch.setattr(pc, "scene_bytes", real)
    pc.precompute(out, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(), progress=False)
    assert len(calls) == 2  # the resumed run rendered only the missing scene with `real`
    assert _same_tree(out, store)  # same arguments, same bytes
    ReplaySource(out, config=tiny()).close()


@pytest.mark.parametrize("how", ["workers", "ray"])
def test_parallel_precompute_is_bit_identical(store: Path, tmp_path: Path, how: str) -> None:
    kw: dict = {"workers": 2}
    if how == "ray":
        pytest.importorskip("ray")
        kw = {"ray_address": "local"}
    out = tmp_path / how
    pc.precompute(out, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(), progress=False,
                  **kw)  # fmt: skip
    assert _same_tree(out, store)


def test_cli_parser_and_main(tmp_path: Path, store: Path, capsys: pytest.CaptureFixture) -> None:
    import argparse

    ap = argparse.ArgumentParser()
    pc.add_parser(ap.add_subparsers(dest="command", required=True))
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    args = ap.parse_args(["precompute", str(copy), "--sites", SITE, "--scenes", "2", "--seed",
                          "3", "--image-size", "64", "--obs-size", "32", "--grid-size", "8",
                          "--descent-steps", "2", "--mc-samples", "2", "--extent", "12.8",
                          "--resolution", "0.1", "--divert-budget", "2", "--start-jitter", "1",
                          "--no-progress"])  # fmt: skip
    assert args.func(args) == 0  # resumes the complete store: nothing to do
    assert "2 scenes, complete=True" in capsys.readouterr().out
    assert _same_tree(copy, store)


# ------------------------------------------------------------ agreement with the live path


def _on_lattice(replay, a: np.ndarray) -> np.ndarray:  # noqa: ANN001 - a replay View
    """The entries of a full-resolution (S, S) live map at ``replay``'s lattice pixels."""
    return a[replay.offset :: replay.stride, replay.offset :: replay.stride]


def _agreement(replay, live) -> dict[str, float]:  # noqa: ANN001 - two Views
    """Live-vs-replay figures of one view pair at the replay view's lattice pixels (see
    docs/replay.md): the live maps are (S, S), the replay maps one pixel in f x f."""
    label, prob, valid = (_on_lattice(replay, m) for m in (live.label, live.prob_safe, live.valid))
    assert label.shape == replay.label.shape
    both = (replay.label != 255) & (label != 255)
    seen = replay.valid & valid
    call_r, call_l = replay.prob_safe > 0.5, prob > 0.5
    decisive = seen & (np.abs(replay.prob_safe - 0.5) >= 0.1) & (np.abs(prob - 0.5) >= 0.1)
    s = live.label.shape[0] // 2
    err = np.linalg.norm(replay.points[replay.index((s, s))][:2] - live.points[s, s, :2])
    return {
        "label_agreement": float((replay.label[both] == label[both]).mean()),
        "prob_abs_diff": float(np.abs(replay.prob_safe[seen] - prob[seen]).mean()),
        "safe_call_agreement": float((call_r == call_l)[seen].mean()),
        "decisive_fraction": float(decisive.mean()),
        "decisive_call_agreement": float((call_r == call_l)[decisive].mean())
        if decisive.any()
        else float("nan"),
        "centre_error_gsd": float(err / live.gsd_m),
        "off_nadir_deg": float(replay.meta["crop_off_nadir_deg"]),
        "altitude_rel_diff": float(replay.altitude_m / live.altitude_m - 1.0),
        "gsd_m": float(replay.gsd_m),
        "altitude_m": float(replay.altitude_m),
    }


def _image_centre_point(v) -> np.ndarray:  # noqa: ANN001 - a replay View
    """The ground point at the replay view's image centre ((S - 1) / 2, (S - 1) / 2), where a
    live camera is aimed: bilinear between the lattice entries around it."""
    e = ((v.stride * v.valid.shape[0] - 1) / 2 - v.offset) / v.stride
    a = math.floor(e)
    t = e - a
    p = v.points[a : a + 2, a : a + 2].astype(np.float64)
    w = np.array([1 - t, t])
    return np.einsum("i,j,ijk->k", w, w, p)


def _measure(
    store: Path,
    cfg: dict,
    centres: list[tuple[int, int, tuple[float, float]]],
    recentre: bool = False,
    self_spread: bool = False,
) -> list:
    """Replay and live views of stored scenes. The live view is centred on the aim, or with
    ``recentre`` on the ground point of the replay view's centre pixel (the lattice pixel
    nearest the aim), which leaves out the snap to the lattice. With ``self_spread`` a second
    live view of the same pose with other render-noise and MC seeds gives the live env's own
    spread, ``live_self_diff``: the mean |dP(safe)| between the two at the lattice pixels."""
    from hd_gym.envs.live import load_model, make_view
    from hd_gym.render import make_renderer
    from hd_gym.scene import Scene, Sun

    src = ReplaySource(store, config=cfg)
    model, _ = load_model(cfg["checkpoint"], "cpu")
    renderer = make_renderer(cfg["renderer"])
    rows = src.scene_rows
    out = []
    for scene_index, level, centre in centres:
        row = rows[scene_index]
        src.new_scene(np.random.default_rng(0), scene=row["name"])  # serve this stored scene
        scene = Scene.from_site(row["site"], row["scene_seed"], extent_m=cfg["extent_m"],
                                resolution_m=cfg["resolution_m"])  # fmt: skip
        c = np.array(centre, np.float64)
        rv = src.view(level, c, np.random.default_rng(0))
        at = _image_centre_point(rv) if recentre else c
        pose = dict(level=level, center_xy=at, gsd_m=cfg["gsd_schedule"][level],
                    size=cfg["image_size"], camera=cfg["camera"],
                    sun=Sun(row["sun_incidence_deg"], row["sun_azimuth_deg"]),
                    renderer=renderer, model=model, mc_samples=cfg["mc_samples"],
                    hazard_mode=cfg["hazard_mode"])  # fmt: skip
        lv = make_view(scene, seed=row["level_seeds"][level], **pose)
        a = _agreement(rv, lv)
        if self_spread:
            other = make_view(scene, seed=row["level_seeds"][level] + 7919, **pose)
            seen = _on_lattice(rv, lv.valid) & _on_lattice(rv, other.valid)
            d = np.abs(_on_lattice(rv, lv.prob_safe) - _on_lattice(rv, other.prob_safe))
            a["live_self_diff"] = float(d[seen].mean())
        a.update(scene=row["name"], level=level, centre=centre, recentred=recentre)
        out.append(a)
    src.close()
    return out


def _report(rows: list[dict]) -> None:
    print()
    for a in rows:
        print(
            f"  {a['scene']} level {a['level']} centre {a['centre']}"
            f"{' (live recentred)' if a['recentred'] else ''}: label agreement "
            f"{a['label_agreement']:.3f}, mean |dP(safe)| {a['prob_abs_diff']:.3f}, "
            f"P>0.5 agreement {a['safe_call_agreement']:.3f} (on the "
            f"{100 * a['decisive_fraction']:.0f}% decisive pixels, |P-0.5| >= 0.1 in both: "
            f"{a['decisive_call_agreement']:.3f}), centre error {a['centre_error_gsd']:.2f} GSD, "
            f"crop off-nadir {a['off_nadir_deg']:.1f} deg, altitude "
            f"{100 * a['altitude_rel_diff']:+.2f} %"
            + (f", live self |dP| {a['live_self_diff']:.3f}" if "live_self_diff" in a else "")
        )


def _perception_agrees(rows: list[dict], bound) -> None:
    """P(safe) of the replay crop against the live view, after the geometry has been asserted.

    The store runs BICNet on view-sized tiles of each level's wide render (format 4); run once
    over the wide render (format 3) the retrained checkpoint's pyramid pooling gave a mean
    |dP| of 0.11-0.22 even at nadir. What remains at nadir is the context of the tiles and the
    lattice snap (a view shifted by 4 px differs from itself by ~0.09); two live renders of the
    same pose with other noise and MC seeds differ by only 0.014-0.036. Off nadir the replay
    crop also sees the terrain from another direction than the live camera pointed at it.
    """
    over = [(a["level"], a["centre"], round(a["prob_abs_diff"], 3), round(bound(a), 3))
            for a in rows if a["prob_abs_diff"] > bound(a)]  # fmt: skip
    assert not over, f"replay P(safe) differs from live beyond the bound in {over}"


def test_replay_agrees_with_live_views(store: Path) -> None:
    """Tiny config: 8.7 m altitude at the last level, so the geometry is harsher than the
    defaults' (35 m). Labels are the sharpest test: a 1 px shift alone changes ~10 % of them,
    and the replay view's centre is the lattice pixel nearest the aim (f = 2: up to 1 px off
    per axis)."""
    from hd_gym.camera import get_camera

    cfg = tiny()
    focal = get_camera(cfg["camera"], cfg["image_size"]).focal_px
    centred = [(i, k, (0.0, 0.0)) for i in (0, 1) for k in (0, 1)]
    centres = [(0, 0, (0.3, -0.4)), (0, 1, (1.5, 2.0)), (1, 1, (-2.8, -1.2)),
               (1, 0, (-2.0, 2.5))]  # fmt: skip
    at_aim = _measure(store, cfg, centred + centres)
    _report(at_aim)
    recentred = _measure(store, cfg, centres, recentre=True)
    _report(recentred)
    for a in at_aim + recentred:
        near = a["off_nadir_deg"] < 3.0
        if a["recentred"]:  # the perspective approximation alone
            assert a["label_agreement"] >= (0.95 if near else 0.7)
            assert a["centre_error_gsd"] <= 0.5
        else:  # with the snap to the lattice
            assert a["label_agreement"] >= (0.8 if near else 0.7)
            assert a["centre_error_gsd"] <= 0.75 * STRIDE
        # altitude and GSD: the mean z-depth of the crop's surface pixels, as live
        assert math.isclose(a["gsd_m"], a["altitude_m"] / focal, rel_tol=1e-12)
    for a in at_aim[: len(centred)]:
        assert a["off_nadir_deg"] < 1.0 and abs(a["altitude_rel_diff"]) <= 0.02
    # the crop of a wide nadir view sees the ground from up to ~20 deg off its axis at this
    # low altitude; BICNet's answer moves with the perspective (and with the checkpoint)
    # (T = 2 MC samples: where P ~ 0.5 everywhere the dropout noise alone is ~0.1)
    _perception_agrees(at_aim + recentred,
                       lambda a: 0.12 if a["off_nadir_deg"] < 15.0 else 0.2)  # fmt: skip


@pytest.mark.slow
def test_replay_agrees_with_live_views_default_config(tmp_path: Path) -> None:
    """The env defaults (51.2 m at 5 cm, 256 px, 3 levels, T = 8, f = 4) over one scene."""
    cfg = make_config(sites=("osprey",))
    out = tmp_path / "store"
    pc.precompute(out, sites=["osprey"], scenes_per_site=1, seed=0, config=cfg, progress=False)
    f = cfg["image_size"] // cfg["obs_size"]
    centres = [(0, 0, (0.5, -1.0)), (0, 1, (6.0, 4.0)), (0, 2, (-3.0, 2.0)),
               (0, 2, (1.0, 11.0)), (0, 0, (-11.0, -9.0)), (0, 2, (0.0, 0.0))]  # fmt: skip
    at_aim = _measure(out, cfg, centres, self_spread=True)
    _report(at_aim)
    recentred = _measure(out, cfg, centres, recentre=True, self_spread=True)
    _report(recentred)
    for a in at_aim + recentred:
        near = a["off_nadir_deg"] < 3.0
        if a["recentred"]:
            assert a["label_agreement"] >= (0.9 if near else 0.55)
            assert a["centre_error_gsd"] <= 0.5
        else:
            assert a["label_agreement"] >= (0.75 if near else 0.55)
            assert a["centre_error_gsd"] <= 0.75 * f
        if max(abs(v) for v in a["centre"]) <= 1.0:
            assert abs(a["altitude_rel_diff"]) <= 0.02
        # two live renders of one pose (other noise and MC seeds) agree far better than replay
        # and live do: what separates them is the tiling context and the pose, not noise
        assert a["live_self_diff"] <= 0.05
    # docs/replay.md: near nadir, live recentred on the replay view's centre pixel (the same
    # pose) 0.054-0.069 for the shipped hires model, 0.076-0.082 for the paper topology; at
    # the aim the lattice snap (up to 2 px) adds to it (0.106; 0.093); off nadir the finer head
    # follows the perspective and the scale more (up to 0.226; 0.184)
    _perception_agrees(at_aim + recentred,
                       lambda a: (0.1 if a["recentred"] else 0.12) if a["off_nadir_deg"] < 3.0
                       else 0.25)  # fmt: skip


def test_a_store_from_before_looks_reads_and_resumes_as_legacy(store: Path, tmp_path: Path) -> None:
    copy = tmp_path / "old"
    shutil.copytree(store, copy)
    m = json.loads((copy / "manifest.json").read_text())
    del m["config"]["look"]
    (copy / "manifest.json").write_text(json.dumps(m))
    ReplaySource(copy, config=tiny()).close()  # legacy: the look it was made with
    with pytest.raises(ValueError, match="look") as err:
        ReplaySource(copy, config=tiny(look="ocams"))
    assert "--look" in str(err.value)
    # precompute resumes it (nothing to do) with the default look, refuses another
    pc.precompute(copy, sites=[SITE], scenes_per_site=2, seed=3, config=tiny(), progress=False)
    with pytest.raises(ValueError, match="look"):
        pc.precompute(copy, sites=[SITE], scenes_per_site=2, seed=3,
                      config=tiny(look="ocams"), progress=False)  # fmt: skip


def test_a_store_of_an_earlier_ocams_look_is_refused(store: Path, tmp_path: Path) -> None:
    copy = tmp_path / "ocams1"
    shutil.copytree(store, copy)
    m = json.loads((copy / "manifest.json").read_text())
    m["config"]["look"] = "ocams"  # an ocams store written before the look had a version
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match="look_version='ocams-1'.*ocams-2"):
        ReplaySource(copy, config=tiny(look="ocams"))
    m["config"]["look_version"] = "ocams-2"
    (copy / "manifest.json").write_text(json.dumps(m))
    ReplaySource(copy, config=tiny(look="ocams")).close()

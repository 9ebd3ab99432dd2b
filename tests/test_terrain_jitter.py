"""Datasets whose scenes scale the site's preset: the draw, what is recorded, what is used."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hd_gym import camera as cam
from hd_gym import terrain
from hd_gym.cli import main
from hd_gym.dataset import (
    JITTERED_FIELDS,
    Dataset,
    GeneratorConfig,
    generate_dataset,
)
from hd_gym.render import make_renderer
from hd_gym.scene import Scene, Sun

SMALL = dict(site="kingfisher", size=64, extent_m=12.8, progress=False)


def test_without_jitter_the_manifest_and_frames_are_as_before(tmp_path: Path) -> None:
    out = generate_dataset(tmp_path / "plain", frames=1, seed=4, **SMALL)
    ds = Dataset(out)
    assert "terrain_jitter" not in ds.manifest["generator"]
    assert "terrain_overrides" not in ds[0].metadata
    assert GeneratorConfig(site="osprey", frames=1, seed=0).terrain_overrides(0) == {}


def test_the_factors_are_lognormal_per_scene_and_seeded() -> None:
    cfg = GeneratorConfig(site="osprey", frames=8, seed=2, terrain_jitter=0.3)
    again = GeneratorConfig(site="osprey", frames=8, seed=2, terrain_jitter=0.3)
    assert cfg.terrain_overrides(2005) == again.terrain_overrides(2005)
    assert cfg.terrain_overrides(2005) != cfg.terrain_overrides(2006)
    other_site = GeneratorConfig(site="nightingale", frames=8, seed=2, terrain_jitter=0.3)
    assert cfg.terrain_overrides(2005) != other_site.terrain_overrides(2005)
    preset = terrain.SITES["osprey"]
    logs = {name: [] for name, _ in JITTERED_FIELDS}
    for scene in range(600):
        over = cfg.terrain_overrides(2000 + scene)
        assert set(over) == set(logs)
        for name, cap in JITTERED_FIELDS:
            assert over[name] <= cap
            base = getattr(preset, name)
            if base > 0 and over[name] < cap:
                logs[name].append(math.log(over[name] / base))
    for name, cap in JITTERED_FIELDS:
        z = np.asarray(logs[name]) / 0.3
        if math.isinf(cap):  # uncapped: exactly the lognormal's log, N(0, 1) after scaling
            assert len(z) == 600
            assert abs(z.mean()) < 0.15 and 0.88 < z.std() < 1.12, name
    # the factors of different fields are independent draws
    a, b = np.asarray(logs["regolith_rms_m"]), np.asarray(logs["boulder_density_gt1m"])
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.15


def test_a_jittered_frame_is_rendered_over_the_terrain_it_records(tmp_path: Path) -> None:
    out = generate_dataset(tmp_path / "jit", frames=2, seed=5, frames_per_scene=1,
                           terrain_jitter=1.0, **SMALL)  # fmt: skip
    ds = Dataset(out)
    assert ds.manifest["generator"]["terrain_jitter"] == 1.0
    over = [ds[k].metadata["terrain_overrides"] for k in range(2)]
    assert over[0] != over[1]  # a new scene, new factors
    # rebuild frame 1 by hand: its scene from the recorded overrides, its recorded pose and sun
    meta = ds[1].metadata
    scene = Scene.from_site("kingfisher", meta["scene_seed"], extent_m=12.8, resolution_m=0.05,
                            **over[1])  # fmt: skip
    plain = Scene.from_site("kingfisher", meta["scene_seed"], extent_m=12.8, resolution_m=0.05)
    assert not np.array_equal(scene.dem.elevation, plain.dem.elevation)
    camera = cam.get_camera("mapcam", 64)
    s = meta["sample"]
    tx, ty = s["target_xy"]
    tz = float(scene.height_at(np.array([tx]), np.array([ty]))[0])
    pose = cam.place_camera(camera, np.array([tx, ty, tz]), gsd_m=s["gsd_m"],
                            viewing_angle_deg=s["viewing_angle_deg"], azimuth_deg=s["azimuth_deg"],
                            roll_deg=s["roll_deg"])  # fmt: skip
    sun = Sun(s["sun_incidence_deg"], s["sun_azimuth_deg"])
    rng = np.random.default_rng(0)
    frame = make_renderer("pyrender").render(scene, camera, pose, sun, rng=rng)
    np.testing.assert_array_equal(frame.label("slope_roughness"), ds[1].labels["slope_roughness"])
    np.testing.assert_allclose(frame.depth, ds[1].depth, rtol=1e-5, equal_nan=True)


def test_resuming_with_another_jitter_is_refused(tmp_path: Path) -> None:
    out = generate_dataset(tmp_path / "j", frames=1, seed=6, terrain_jitter=0.2, **SMALL)
    with pytest.raises(ValueError, match="terrain_jitter=0.2.*terrain_jitter=0.0"):
        generate_dataset(out, frames=1, seed=6, **SMALL)
    plain = generate_dataset(tmp_path / "p", frames=1, seed=6, **SMALL)
    with pytest.raises(ValueError, match="terrain_jitter=0.0.*terrain_jitter=0.2"):
        generate_dataset(plain, frames=1, seed=6, terrain_jitter=0.2, **SMALL)
    m = json.loads((out / "manifest.json").read_text())
    assert m["generator"]["terrain_jitter"] == 0.2


@pytest.mark.parametrize("bad", [-0.1, 1.5, math.nan])
def test_bad_jitter_is_a_clear_error(bad: float, tmp_path: Path, capsys) -> None:
    with pytest.raises(ValueError, match="terrain_jitter must be in"):
        GeneratorConfig(site="osprey", frames=1, seed=0, terrain_jitter=bad)
    rc = main(["generate", "--site", "osprey", "--frames", "1", "--seed", "0", "--out",
               str(tmp_path / "x"), "--terrain-jitter", str(bad)])  # fmt: skip
    assert rc == 2 and "terrain_jitter must be in" in capsys.readouterr().err

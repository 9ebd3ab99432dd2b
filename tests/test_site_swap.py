"""scripts/site_swap.py: a host site rendered with some of a donor site's preset fields.

The swap's claim is that a swapped set shares its scenes, poses and suns with the unswapped
set of the same seed and differs in the swapped terrain alone; checked here on one scene at
64 px against a plain ``generate_dataset`` of the host, with the preset table restored after
and a mismatched record refused.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _scripts import load_script

from hd_gym import terrain
from hd_gym.dataset import Dataset, generate_dataset

SWAP = "kingfisher_osprey_boulders"


def _module():
    return load_script("site_swap")


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    """The swap and the plain host, one scene of 2 frames each at 64 px."""
    mod = _module()
    tmp = tmp_path_factory.mktemp("swap")
    before = terrain.SITES["kingfisher"]
    swapped = mod.render_swap(tmp / "swap", SWAP, frames=2, size=64, progress=False)
    after = terrain.SITES["kingfisher"]
    plain = generate_dataset(tmp / "plain", site="kingfisher", frames=2, seed=2, size=64,
                             frames_per_scene=2, look="ocams", progress=False)  # fmt: skip
    return mod, tmp, swapped, plain, before, after


def _frames(path: Path) -> list[dict]:
    return json.loads((path / "manifest.json").read_text())["frames"]


def test_same_scenes_poses_and_suns(sets):
    _, _, swapped, plain, _, _ = sets
    a, b = _frames(swapped), _frames(plain)
    assert len(a) == len(b) == 2
    for fa, fb in zip(a, b, strict=True):
        assert fa["scene_seed"] == fb["scene_seed"]
        assert fa["sun_incidence_deg"] == fb["sun_incidence_deg"]
        assert fa["viewing_angle_deg"] == pytest.approx(fb["viewing_angle_deg"], abs=0.01)
        # the camera keeps its height above the terrain, which moves by millimetres
        assert fa["gsd_m"] == pytest.approx(fb["gsd_m"], rel=1e-3)


def test_the_swapped_terrain_differs(sets):
    _, _, swapped, plain, _, _ = sets
    da, db = Dataset(swapped), Dataset(plain)
    la = np.stack([da.image_and_label(k)[1] for k in range(len(da))])
    lb = np.stack([db.image_and_label(k)[1] for k in range(len(db))])
    assert la.shape == lb.shape
    assert (la != lb).mean() > 0.01  # Osprey's boulders change the ALHAT labels


def test_presets_restored_and_record_written(sets):
    mod, tmp, _, _, before, after = sets
    assert after == before  # the patch lives inside the call only
    rec = json.loads((tmp / "swap" / f"{SWAP}.swap.json").read_text())
    assert rec["host"] == "kingfisher" and rec["donor"] == "osprey"
    assert set(rec["overrides"]) == set(mod.BOULDERS)
    osprey = terrain.SITES["osprey"]
    for f, v in rec["overrides"].items():
        np.testing.assert_allclose(v, getattr(osprey, f))


def test_mismatched_record_refused(sets, tmp_path):
    mod = sets[0]
    (tmp_path / f"{SWAP}.swap.json").write_text('{"host": "osprey"}')
    with pytest.raises(ValueError, match="records another swap"):
        mod.render_swap(tmp_path, SWAP, frames=2, size=64, progress=False)
    assert not (tmp_path / SWAP).exists()
    with pytest.raises(ValueError, match="unknown swap"):
        mod.render_swap(tmp_path, "nightingale_everything", frames=2, size=64)

"""Datasets on disk: generation, determinism, resume, argument checks, reading back."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hd_gym.cli import main
from hd_gym.dataset import (
    Dataset,
    DatasetFrameError,
    generate_dataset,
    leave_one_site_out,
)
from hd_gym.looks import FIRST_LOOK_VERSIONS, LOOK_VERSIONS

SMALL = dict(site="sandpiper", size=64, extent_m=12.8, progress=False)


def files_of(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def four(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "four"
    return generate_dataset(out, frames=4, seed=3, frames_per_scene=2, **SMALL)


def test_generate_and_read_back(four: Path) -> None:
    ds = Dataset(four)
    assert len(ds) == 4 and ds.site == "sandpiper" and ds.mode == "slope_roughness"
    manifest = json.loads((four / "manifest.json").read_text())
    assert manifest["complete"] and len(manifest["frames"]) == 4
    assert manifest["terrain_version"] and manifest["generator"]["seed"] == 3
    lo, hi = manifest["sampling"]["gsd_m"]
    frames = list(ds)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    for f in frames:
        assert f.image.dtype == np.uint8 and f.image.shape == (64, 64)
        assert f.label.dtype == np.uint8 and set(np.unique(f.label)) <= {0, 1, 255}
        assert set(f.labels) == {"slope_roughness", "roughness_only"}
        assert f.depth.dtype == np.float32 and f.shadow.dtype == bool
        m = f.metadata
        for key in ("camera", "pose", "sun", "gsd_m", "imaging_depth_m", "viewing_angle_deg",
                    "visibility_ratio", "scene_seed", "frame_index", "sample"):  # fmt: skip
            assert key in m
        assert m["frame_index"] == f.index and m["scene_seed"] == 3000 + f.index // 2
        assert lo <= m["sample"]["gsd_m"] <= hi
        assert 0.7 * m["sample"]["gsd_m"] < m["gsd_m"] < 1.3 * m["sample"]["gsd_m"]
        assert 0.0 <= m["viewing_angle_deg"] <= 45.0 + 1e-6
        assert 20.0 <= m["sun"]["incidence_deg"] <= 70.0


def test_same_arguments_give_identical_bytes(four: Path, tmp_path: Path) -> None:
    again = generate_dataset(tmp_path / "again", frames=4, seed=3, frames_per_scene=2, **SMALL)
    assert files_of(again) == files_of(four)


def test_resume_renders_only_missing_frames(tmp_path: Path) -> None:
    out = generate_dataset(tmp_path / "part", frames=3, seed=5, **SMALL)
    frames = out / "frames"
    (frames / "00001.json").unlink()  # interrupted before the json
    (frames / "00002.png").unlink()
    untouched = [p for p in frames.iterdir() if not p.name.startswith(("00001", "00002"))]
    before = {p: p.stat().st_mtime_ns for p in untouched}
    generate_dataset(out, frames=3, seed=5, **SMALL)
    assert {p: p.stat().st_mtime_ns for p in untouched} == before
    fresh = generate_dataset(tmp_path / "fresh", frames=3, seed=5, **SMALL)
    assert files_of(out) == files_of(fresh)


def test_other_arguments_on_an_existing_dataset_are_refused(four: Path) -> None:
    with pytest.raises(ValueError, match="seed"):
        generate_dataset(four, frames=4, seed=4, frames_per_scene=2, **SMALL)
    with pytest.raises(ValueError, match="frames_per_scene"):
        generate_dataset(four, frames=4, seed=3, frames_per_scene=3, **SMALL)


def test_corrupt_frame_names_its_path_and_can_be_skipped(four: Path, tmp_path: Path) -> None:
    bad = Path(shutil.copytree(four, tmp_path / "bad"))
    png = bad / "frames" / "00001.png"
    png.write_bytes(b"not a png")
    (bad / "frames" / "00002.npz").unlink()
    ds = Dataset(bad)
    with pytest.raises(DatasetFrameError, match="00001.png") as info:
        ds[1]
    assert info.value.path == png
    with pytest.raises(DatasetFrameError, match="00002.npz"):
        ds[2]
    with pytest.raises(DatasetFrameError, match="00001.png"):
        list(ds)
    with pytest.warns(RuntimeWarning) as record:
        kept = list(ds.iter(skip_bad=True))
    messages = [str(w.message) for w in record]
    assert len(messages) == 2 and "00001.png" in messages[0] and "00002.npz" in messages[1]
    assert [f.index for f in kept] == [0, 3]


def test_not_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a bennu-hd dataset"):
        Dataset(tmp_path)
    (tmp_path / "junk.txt").write_text("x")
    with pytest.raises(ValueError, match="not a bennu-hd dataset"):
        generate_dataset(tmp_path, frames=1, seed=0, **SMALL)


def test_bad_arguments_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown site"):
        generate_dataset(tmp_path / "x", site="atlantis", frames=1, seed=0)
    with pytest.raises(ValueError, match="trajectory"):
        generate_dataset(tmp_path / "x", site="osprey", frames=1, seed=0, trajectory="orbit")


def test_tag_descent(tmp_path: Path) -> None:
    out = generate_dataset(tmp_path / "tag", frames=6, seed=2, trajectory="tag", **SMALL)
    ds = Dataset(out)
    meta = [ds[k].metadata for k in range(len(ds))]
    assert {m["camera"] for m in meta} == {"samcam"}
    assert {m["scene_seed"] for m in meta} == {2000}
    assert len({json.dumps(m["sun"], sort_keys=True) for m in meta}) == 1
    gsd = [m["gsd_m"] for m in meta]
    assert all(a > b for a, b in zip(gsd, gsd[1:], strict=False))
    assert gsd[0] > 3 * gsd[-1]
    assert all(abs(m["viewing_angle_deg"] - 7.0) <= 0.5 + 1e-9 for m in meta)


def test_two_workers_write_the_same_files(four: Path, tmp_path: Path) -> None:
    out = generate_dataset(tmp_path / "w2", frames=4, seed=3, frames_per_scene=2, workers=2,
                           **SMALL)  # fmt: skip
    assert files_of(out) == files_of(four)


def test_torch_dataset(four: Path) -> None:
    import torch

    tds = Dataset(four).as_torch()
    assert isinstance(tds, torch.utils.data.Dataset) and len(tds) == 4
    image, label = tds[0]
    assert image.shape == (1, 64, 64) and image.dtype == torch.float32
    assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0
    assert label.shape == (64, 64) and label.dtype == torch.int64
    assert set(label.unique().tolist()) <= {0, 1, 255}
    flipped = Dataset(four).as_torch(lambda i, lab: (i.flip(-1), lab.flip(-1)))
    assert torch.equal(flipped[0][0], image.flip(-1))


def test_leave_one_site_out(four: Path, tmp_path: Path) -> None:
    other = generate_dataset(tmp_path / "osprey", frames=1, seed=0,
                             **{**SMALL, "site": "osprey"})  # fmt: skip
    a, b = Dataset(four), Dataset(other)
    train, test = leave_one_site_out([a, b], "osprey")
    assert train == [a] and test == [b]
    with pytest.raises(ValueError, match="kingfisher"):
        leave_one_site_out([a, b], "kingfisher")


def test_cli_generate(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli"
    argv = ["generate", "--site", "kingfisher", "--frames", "2", "--seed", "1", "--out", str(out),
            "--size", "64", "--extent", "12.8", "--mode", "roughness_only"]  # fmt: skip
    assert main(argv) == 0
    ds = Dataset(out)
    assert len(ds) == 2 and ds.mode == "roughness_only" and ds[1].image.shape == (64, 64)
    assert main(["generate", "--site", "atlantis", "--frames", "1", "--seed", "0",
                 "--out", str(tmp_path / "no")]) == 2  # fmt: skip
    assert "unknown site" in capsys.readouterr().err


def test_sites_sharing_a_seed_draw_different_frames() -> None:
    from hd_gym.dataset import GeneratorConfig, draw_frame

    a = GeneratorConfig(site="nightingale", frames=4, seed=0)
    b = GeneratorConfig(site="sandpiper", frames=4, seed=0)
    assert draw_frame(a, 0)[0] != draw_frame(b, 0)[0]
    assert draw_frame(a, 0)[0] == draw_frame(a, 0)[0]


def test_look_and_sun_range_are_recorded_and_checked(four: Path, tmp_path: Path) -> None:
    out = generate_dataset(tmp_path / "ocams", frames=2, seed=3, frames_per_scene=2,
                           look="ocams", sun_incidence_deg=(75.0, 80.0), **SMALL)  # fmt: skip
    ds = Dataset(out)
    assert ds.manifest["look"] == "ocams" and ds.manifest["render_version"]
    assert ds.manifest["sampling"]["sun_incidence_deg"] == [75.0, 80.0]
    for k in range(len(ds)):
        assert 75.0 <= ds[k].metadata["sun"]["incidence_deg"] <= 80.0
    legacy = Dataset(four)
    assert not np.array_equal(ds[0].image, legacy[0].image)
    with pytest.raises(ValueError, match="look"):
        generate_dataset(out, frames=2, seed=3, frames_per_scene=2, **SMALL)
    with pytest.raises(ValueError, match="sun_incidence_deg"):
        generate_dataset(out, frames=2, seed=3, frames_per_scene=2, look="ocams",
                         sun_incidence_deg=(70.0, 80.0), **SMALL)  # fmt: skip
    with pytest.raises(ValueError, match="sun_incidence_deg"):
        generate_dataset(tmp_path / "bad", frames=2, seed=3, sun_incidence_deg=(80.0, 95.0),
                         **SMALL)  # fmt: skip
    # the ocams look records its version; frames of an earlier version are never resumed
    assert ds.manifest["look_version"] == LOOK_VERSIONS["ocams"] != FIRST_LOOK_VERSIONS["ocams"]
    assert "look_version" not in legacy.manifest  # legacy manifests are as they always were
    path = out / "manifest.json"
    m = json.loads(path.read_text())
    del m["look_version"]  # as the first ocams datasets were written
    path.write_text(json.dumps(m))
    (out / "frames" / "00001.json").unlink()
    with pytest.raises(ValueError, match="look version ocams-1.*another directory"):
        generate_dataset(out, frames=2, seed=3, frames_per_scene=2, look="ocams",
                         sun_incidence_deg=(75.0, 80.0), **SMALL)  # fmt: skip


def test_a_manifest_from_before_looks_resumes_as_legacy(tmp_path: Path) -> None:
    out = generate_dataset(tmp_path / "old", frames=2, seed=9, **SMALL)
    path = out / "manifest.json"
    m = json.loads(path.read_text())
    for key in ("look", "sun_incidence_deg"):
        del m["generator"][key]
    path.write_text(json.dumps(m))
    (out / "frames" / "00001.json").unlink()
    generate_dataset(out, frames=2, seed=9, **SMALL)  # the defaults are what it was made with
    assert Dataset(out)[1].image.shape == (64, 64)
    with pytest.raises(ValueError, match="look"):
        generate_dataset(out, frames=2, seed=9, look="ocams", **SMALL)

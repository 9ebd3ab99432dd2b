"""scripts/checkpoint_pairs.py: the frames it pools, the scenes it resamples, what it records.

The interval itself is ``perception.metrics.auroc_difference_interval`` (tested in
tests/test_metrics.py); here the script's own parts: which pixels it draws, which scene each
belongs to (checked against the generator's frames-per-scene, not against the lookup the
script uses), that a checkpoint paired with itself differs by exactly zero, and that the
table names every setting that was changed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _scripts import load_script

from hd_gym.dataset import Dataset, generate_dataset
from perception.metrics import IGNORE_LABEL

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "checkpoint_pairs.py"
DEFAULT = ROOT / "perception" / "weights" / "bicnet_default.pt"
OFFICIAL = ROOT / "perception" / "weights" / "bicnet_official.pt"


def _module():
    return load_script("checkpoint_pairs")


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory) -> tuple[Path, Path]:
    """4 Nightingale frames over 2 terrains and 3 Osprey frames over 3, 64 px raycast."""
    small = dict(size=64, extent_m=12.8, progress=False, renderer="raycast")
    root = tmp_path_factory.mktemp("pairs")
    a = generate_dataset(root / "a", site="nightingale", frames=4, seed=5, frames_per_scene=2,
                         **small)  # fmt: skip
    b = generate_dataset(root / "b", site="osprey", frames=3, seed=6, frames_per_scene=1, **small)
    return a, b


def test_sample_draws_labelled_pixels_and_groups_them_by_terrain(two_sets) -> None:
    a, b = two_sets
    mod = _module()
    frames, lab, frame_of, scene_of = mod._sample([str(a), str(b)], pixels=50)
    assert len(frames) == 7
    # the generator's frames-per-scene: a's frames 0-1 and 2-3 share a terrain, each of b's
    # frames has its own, and no terrain of one dataset is one of the other's
    per_frame = [int(scene_of[frame_of == k][0]) for k in range(7)]
    assert per_frame == [0, 0, 1, 1, 2, 3, 4]
    for k in range(7):  # one scene per frame's pixels
        assert np.unique(scene_of[frame_of == k]).size == 1
    # every drawn pixel is labelled, and carries its frame's label
    k = 0
    for root in (a, b):
        ds = Dataset(root)
        for i in range(len(ds)):
            f, idx = frames[k]
            full = ds[i].labels[ds.mode].ravel()
            n_lab = int((full != IGNORE_LABEL).sum())
            assert idx.size == min(50, n_lab) == int((frame_of == k).sum())
            assert np.unique(idx).size == idx.size
            assert np.array_equal(lab[frame_of == k], full[idx])
            k += 1
    assert not np.any(lab == IGNORE_LABEL)
    again = mod._sample([str(a), str(b)], pixels=50)  # seeded: the same draw
    assert np.array_equal(again[1], lab) and np.array_equal(again[3], scene_of)


def test_sample_reads_the_labels_of_the_mode_asked(two_sets) -> None:
    """``mode``: every drawn pixel is labelled in that mode and carries the frame's label of
    that mode, not the datasets' own (slope & roughness), which labels differently."""
    a, _ = two_sets
    mod = _module()
    frames, lab, _, _ = mod._sample([str(a)], pixels=50, mode="roughness_only")
    ds = Dataset(a)
    want = []
    for i, (_, idx) in enumerate(frames):
        rough = ds[i].labels["roughness_only"].ravel()
        assert not np.any(rough[idx] == IGNORE_LABEL)
        want.append(rough[idx])
    assert np.array_equal(lab, np.concatenate(want))
    own = mod._sample([str(a)], pixels=50)[1]
    assert own.size == lab.size and not np.array_equal(own, lab)


def test_pairs_table_zero_against_itself_and_the_settings_it_ran(two_sets, tmp_path) -> None:
    a, b = two_sets
    out = tmp_path / "pairs.md"
    cmd = [sys.executable, str(SCRIPT), "--checkpoints", str(DEFAULT), str(DEFAULT),
           str(OFFICIAL), "--set", f"both={a},{b}", "--set", f"osprey={b}", "--out", str(out),
           "--samples", "2", "--pixels", "60", "--boot", "200", "--by", "scene"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    doc = json.loads(out.with_suffix(".json").read_text())
    rows = doc["rows"]
    assert [(r["set"], r["frames"], r["scenes"]) for r in rows] == (
        [("both", 7, 5)] * 3 + [("osprey", 3, 3)] * 3
    )
    for first, same, other in (rows[:3], rows[3:]):
        assert "diff" not in first
        assert same["auroc"] == first["auroc"]
        assert same["diff"] == same["lo"] == same["hi"] == 0.0
        assert other["diff"] == pytest.approx(other["auroc"] - first["auroc"], abs=1e-12)
        assert other["lo"] <= other["hi"]
    assert all(0.0 <= r["auroc"] <= 1.0 for r in rows)
    text = out.read_text()
    command = text.splitlines()[2]
    for setting in ("--samples 2", "--pixels 60", "--boot 200", "--by scene", "--views 1"):
        assert setting in command
    assert "interval over scenes" in text
    assert f"`{OFFICIAL}`" in text


def _pair_count_auroc(p: np.ndarray, lab: np.ndarray) -> float:
    """AUROC by its definition: over every (safe, unsafe) pair, safe higher 1, a tie 1/2."""
    pos, neg = p[lab == 1], p[lab == 0]
    d = pos[:, None] - neg[None, :]
    return float(((d > 0).sum() + 0.5 * (d == 0).sum()) / d.size)


def _pairs(out: Path, checkpoints: list, data: Path, *args: str) -> tuple[Path, dict]:
    """Run the script on ``checkpoints`` and the set ``a=data`` at 60 pixels a frame, with
    ``args``; the table's path and its JSON."""
    subprocess.run([sys.executable, str(SCRIPT), "--checkpoints", *map(str, checkpoints),
                    "--set", f"a={data}", "--out", str(out), "--pixels", "60", *args],
                   check=True, capture_output=True, cwd=ROOT)  # fmt: skip
    return out, json.loads(out.with_suffix(".json").read_text())


def _mc_at_pixels(model, frames: list, samples: int, offset: int = 0) -> np.ndarray:
    """mc_predict's P(safe) at each frame's sampled pixels, frame j's masks seeded with j, one
    view; its condition planes from frame ``(j + offset) mod k``."""
    from perception.condition import model_input
    from perception.mc import mc_predict

    k = len(frames)
    return np.concatenate([
        mc_predict(model, model_input(model, f.image, frames[(j + offset) % k][0].metadata),
                   samples, seed=j, views=1).prob_safe.ravel()[idx]
        for j, (f, idx) in enumerate(frames)
    ])  # fmt: skip


def test_pairs_auroc_is_the_pooled_auroc_of_the_mc_mean(two_sets, tmp_path) -> None:
    """The reported AUROC against the pair count of MC-mean P(safe) predicted here, frame by
    frame, on the pixels the script draws (frame k's masks seeded with k)."""
    from perception.condition import model_input
    from perception.mc import mc_predict
    from perception.train import load_checkpoint

    a, _ = two_sets
    out = tmp_path / "one.md"
    subprocess.run([sys.executable, str(SCRIPT), "--checkpoints", str(OFFICIAL), str(DEFAULT),
                    "--set", f"a={a}", "--out", str(out), "--samples", "2", "--pixels", "60"],
                   check=True, capture_output=True, cwd=ROOT)  # fmt: skip
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    frames, lab, _, _ = _module()._sample([str(a)], pixels=60)
    for row, path in zip(rows, (OFFICIAL, DEFAULT), strict=True):
        model = load_checkpoint(path)[0]
        p = np.concatenate([
            mc_predict(model, model_input(model, f.image, f.metadata), 2, seed=j, views=1)
            .prob_safe.ravel()[idx]
            for j, (f, idx) in enumerate(frames)
        ])  # fmt: skip
        assert row["auroc"] == pytest.approx(_pair_count_auroc(p, lab), abs=1e-9)


def test_views_and_shifts_are_the_inference_of_every_row(two_sets, tmp_path) -> None:
    """``--views 2 --shifts 2``: each row is the pair-count AUROC of mc_predict at 2 views x 2
    phases, called here; the table and its JSON say so."""
    from perception.condition import model_input
    from perception.mc import mc_predict
    from perception.train import load_checkpoint

    a, _ = two_sets
    out = tmp_path / "vs.md"
    subprocess.run([sys.executable, str(SCRIPT), "--checkpoints", str(OFFICIAL), str(DEFAULT),
                    "--set", f"a={a}", "--out", str(out), "--samples", "4", "--pixels", "60",
                    "--views", "2", "--shifts", "2"], check=True, capture_output=True,
                   cwd=ROOT)  # fmt: skip
    doc = json.loads(out.with_suffix(".json").read_text())
    assert (doc["views"], doc["shifts"]) == (2, 2)
    assert "--views 2 --shifts 2" in out.read_text()
    frames, lab, _, _ = _module()._sample([str(a)], pixels=60)
    for row, path in zip(doc["rows"], (OFFICIAL, DEFAULT), strict=True):
        model = load_checkpoint(path)[0]
        p = np.concatenate([
            mc_predict(model, model_input(model, f.image, f.metadata), 4, seed=j, views=2,
                       shifts=2).prob_safe.ravel()[idx]
            for j, (f, idx) in enumerate(frames)
        ])  # fmt: skip
        assert row["auroc"] == pytest.approx(_pair_count_auroc(p, lab), abs=1e-9)


def test_ensemble_row_averages_each_member_at_its_share_of_the_passes(two_sets, tmp_path) -> None:
    """``--ensemble``: the last row is the pair-count AUROC of the members' MC means averaged,
    each member predicted here at T / n passes (frame k's masks seeded with k), and a T that
    the members cannot share evenly is refused with a message that says so."""
    from perception.train import load_checkpoint

    a, _ = two_sets
    out, doc = _pairs(tmp_path / "ens.md", [OFFICIAL, DEFAULT], a, "--samples", "4", "--ensemble")
    rows = doc["rows"]
    assert doc["ensemble"] is True and len(rows) == 3
    assert rows[2]["checkpoint"] == "ensemble of the 2, T = 2 each"
    frames, lab, _, _ = _module()._sample([str(a)], pixels=60)
    members = [_mc_at_pixels(load_checkpoint(path)[0], frames, 2) for path in (OFFICIAL, DEFAULT)]
    pooled = (members[0] + members[1]) / 2
    assert rows[2]["auroc"] == pytest.approx(_pair_count_auroc(pooled, lab), abs=1e-9)
    assert rows[2]["diff"] == pytest.approx(rows[2]["auroc"] - rows[0]["auroc"], abs=1e-12)
    assert "--ensemble" in out.read_text().splitlines()[2]

    bad = subprocess.run([sys.executable, str(SCRIPT), "--checkpoints", str(OFFICIAL),
                          str(DEFAULT), "--set", f"a={a}", "--out", str(tmp_path / "bad.md"),
                          "--samples", "3", "--ensemble"], capture_output=True, text=True,
                         cwd=ROOT)  # fmt: skip
    assert bad.returncode != 0 and "multiple of the 2 checkpoints" in bad.stderr


def test_swap_condition_row_gives_each_frame_another_frames_planes(two_sets, tmp_path) -> None:
    """``--swap-condition``: a conditioned checkpoint gets one more row, the pair-count AUROC of
    mc_predict with frame j's image and frame (j + k // 2) mod k's planes, called here; an
    unconditioned checkpoint gets none."""
    import torch

    from perception.bicnet import BICNet
    from perception.train import load_checkpoint

    model, meta = load_checkpoint(DEFAULT)
    torch.manual_seed(4)
    cond = BICNet(in_channels=7, head=meta["arch"].get("head", "official"),
                  condition=("sun", "up"), dropout=0.1).eval()  # fmt: skip
    arch = {**meta["arch"], "in_channels": 7, "condition": ["sun", "up"]}
    path = tmp_path / "cond.pt"
    torch.save({**meta, "arch": arch, "model": cond.state_dict()}, path)
    cond = load_checkpoint(path)[0]
    a, _ = two_sets
    out, doc = _pairs(tmp_path / "swap.md", [DEFAULT, path], a, "--samples", "2",
                      "--swap-condition")  # fmt: skip
    rows = doc["rows"]
    assert doc["swap_condition"] is True and len(rows) == 3
    assert rows[2]["checkpoint"] == f"{path}, another frame's sun, up"
    frames, lab, _, _ = _module()._sample([str(a)], pixels=60)
    own, swapped = (_mc_at_pixels(cond, frames, 2, s) for s in (0, len(frames) // 2))
    assert rows[1]["auroc"] == pytest.approx(_pair_count_auroc(own, lab), abs=1e-9)
    assert rows[2]["auroc"] == pytest.approx(_pair_count_auroc(swapped, lab), abs=1e-9)
    assert not np.allclose(own, swapped)  # the planes reach the network
    assert "--swap-condition" in out.read_text().splitlines()[2]

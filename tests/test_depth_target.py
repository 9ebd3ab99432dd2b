"""The rendered geometry as an auxiliary training target: the target, its loss, the
augmentation that carries it, the training-only head and a run that uses it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hd_gym.dataset import Dataset
from perception.bicnet import BICNet
from perception.depth_target import (
    RELIEF_SCALE_PX,
    RELIEF_SIGMA_PX,
    SCALE_PX,
    depth_loss,
    depth_target,
    frame_target,
    relief_target,
)
from perception.train import (
    TrainConfig,
    augment_batch,
    augment_with_targets,
    load_checkpoint,
    train,
)

FAST = dict(epochs=1, batch_size=2, crop_size=32, mc_samples=2, threshold_images=2, seed=3)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _plane(h: int, w: int, a: float, b: float, c: float) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return a + b * u + c * v


def test_a_tilted_plane_has_no_relief_and_a_checkerboard_keeps_its_own() -> None:
    plane = _plane(32, 48, 400.0, 0.07, -0.03)
    np.testing.assert_allclose(depth_target(plane, 0.1), 0.0, atol=1e-6)
    # a +-h checkerboard of 4 x 4 blocks is orthogonal to 1, u and v over the frame, so the
    # least-squares plane is the tilt alone and the residual is the board: tanh(+-h / 16 gsd)
    h, gsd = 0.3, 0.08
    board = np.where((np.indices((32, 48)) // 4).sum(0) % 2 == 0, h, -h)
    board -= board.mean()
    got = depth_target(plane + board, gsd)
    want = np.tanh(board / (SCALE_PX * gsd))
    np.testing.assert_allclose(got, want, atol=2e-3)
    assert got.dtype == np.float32 and np.all(np.abs(got) < 1)


def test_the_target_is_the_same_at_every_scale_and_keeps_holes() -> None:
    rng = np.random.default_rng(0)
    depth = _plane(40, 40, 300.0, 0.02, 0.05) + rng.normal(0, 0.2, (40, 40))
    t = depth_target(depth, 0.05)
    np.testing.assert_allclose(depth_target(depth * 3.0, 0.15), t, atol=1e-5)
    holed = depth.copy()
    holed[:5] = np.nan
    got = depth_target(holed, 0.05)
    assert np.isnan(got[:5]).all() and np.isfinite(got[5:]).all()
    # the plane is fitted on the finite pixels only: a plane with holes has no relief
    flat = _plane(40, 40, 300.0, 0.02, 0.05)
    flat[10:20, 10:20] = np.nan
    np.testing.assert_allclose(np.nan_to_num(depth_target(flat, 0.05)), 0.0, atol=1e-6)
    assert np.isnan(depth_target(np.full((8, 8), np.nan), 0.1)).all()
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="positive"):
            depth_target(depth, bad)
    with pytest.raises(ValueError, match="2-D"):
        depth_target(depth[None], 0.1)


def test_relief_is_the_depth_above_its_gaussian_mean_of_the_finite_pixels() -> None:
    rng = np.random.default_rng(1)
    n, gsd = 112, 0.07
    depth = _plane(n, n, 250.0, 0.03, -0.02) + rng.normal(0.0, 0.15, (n, n))
    depth[40:48, 60:70] = np.nan
    got = relief_target(depth, gsd)
    assert np.isnan(got[40:48, 60:70]).all()
    # a slow reference: the Gaussian-weighted mean over the finite pixels of a 4-sigma
    # window, at interior pixels (the fast path reflects at the borders)
    s, r = RELIEF_SIGMA_PX, int(4 * RELIEF_SIGMA_PX)
    for y, x in rng.integers(r, n - r, (12, 2)):
        if not np.isfinite(depth[y, x]):
            continue
        win = depth[y - r : y + r + 1, x - r : x + r + 1]
        dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
        wts = np.exp(-(dy**2 + dx**2) / (2 * s * s)) * np.isfinite(win)
        mean = (wts * np.nan_to_num(win)).sum() / wts.sum()
        want = np.tanh((depth[y, x] - mean) / (RELIEF_SCALE_PX * gsd))
        assert got[y, x] == pytest.approx(want, abs=2e-3)
    # a tilted plane has no relief away from the borders (a symmetric mean keeps it)
    flat = relief_target(_plane(n, n, 250.0, 0.03, -0.02), gsd)
    np.testing.assert_allclose(flat[r:-r, r:-r], 0.0, atol=1e-3)
    np.testing.assert_allclose(relief_target(depth * 2.0, 2 * gsd), got, atol=1e-3, equal_nan=True)
    np.testing.assert_array_equal(frame_target("relief", depth, gsd), got)
    np.testing.assert_array_equal(frame_target("plane", depth, gsd), depth_target(depth, gsd))
    with pytest.raises(ValueError, match="unknown geometry target"):
        frame_target("normals", depth, gsd)
    with pytest.raises(ValueError, match="sigma_px"):
        relief_target(depth, gsd, sigma_px=0.0)


def test_depth_loss_is_smooth_l1_over_the_finite_pixels_at_full_size() -> None:
    torch.manual_seed(0)
    pred = torch.randn(2, 1, 4, 4, requires_grad=True)
    target = torch.rand(2, 16, 16) * 2 - 1
    target[0, :3] = float("nan")
    up = F.interpolate(pred, size=(16, 16), mode="bilinear", align_corners=False)[:, 0]
    ok = ~torch.isnan(target)
    diff = (up - target)[ok].abs()
    want = torch.where(diff < 0.1, 0.5 * diff**2 / 0.1, diff - 0.05).mean()  # by hand
    got = depth_loss(pred, target)
    torch.testing.assert_close(got, want)
    got.backward()
    assert pred.grad is not None and float(pred.grad.abs().sum()) > 0
    empty = depth_loss(pred, torch.full((2, 16, 16), float("nan")))
    assert float(empty.detach()) == 0.0 and empty.requires_grad
    with pytest.raises(ValueError, match="expected"):
        depth_loss(torch.zeros(2, 2, 4, 4), target)


def test_targets_follow_the_labels_and_change_no_draw() -> None:
    img = torch.rand(4, 1, 32, 32)
    lab = torch.randint(0, 2, (4, 32, 32))
    lab[:, 0, :5] = 255
    gen = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    for kw in ({}, {"crop_size": 16}, {"geometric": False}):
        i0, l0 = augment_batch(img, lab, gen(), **kw)
        i1, l1, t1 = augment_with_targets(img, lab, lab[:, None].float(), gen(), **kw)
        assert torch.equal(i0, i1) and torch.equal(l0, l1)
        assert t1 is not None and torch.equal(t1[:, 0].long(), l1)  # the same transform
        i2, l2, t2 = augment_with_targets(img, lab, None, gen(), **kw)
        assert torch.equal(i0, i2) and torch.equal(l0, l2) and t2 is None


@pytest.mark.parametrize("head", ["official", "hires"])
def test_the_depth_head_is_training_only(head: str) -> None:
    torch.manual_seed(0)
    aux = BICNet(head=head, dropout=0.1, aux_depth=True)
    plain = BICNet(head=head, dropout=0.1)
    missing = plain.load_state_dict(aux.state_dict(), strict=False)
    assert set(missing.unexpected_keys) == {"depth_head.weight", "depth_head.bias"}
    assert not missing.missing_keys
    x = torch.rand(2, 1, 64, 64)
    aux.eval(), plain.eval()
    with torch.no_grad():
        torch.testing.assert_close(aux(x), plain(x))  # the logits do not see the head
    aux.train()
    outs = aux(x)
    assert len(outs) == 4
    grid = 16 if head == "hires" else 8
    assert outs[3].shape == (2, 1, grid, grid)
    plain.train()
    assert len(plain(x)) == 3


def test_the_depth_head_learns_the_geometry_of_a_frame(tiny_train_val) -> None:
    ds = Dataset(tiny_train_val["train"])
    depth, gsd = ds.depth_and_gsd(0)
    target = torch.from_numpy(depth_target(depth, gsd))[None]
    img = torch.from_numpy(ds[0].image.astype(np.float32) / 255.0)[None, None]
    torch.manual_seed(0)
    model = BICNet(head="hires", dropout=0.0, aux_depth=True).train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = last = math.nan
    for step in range(40):
        loss = depth_loss(model(img)[3], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        last = float(loss.detach())
        first = last if step == 0 else first
    baseline = float(depth_loss(torch.zeros(1, 1, 1, 1) + target.nanmean(), target))
    assert last < 0.5 * baseline and last < 0.5 * first


def test_depth_and_gsd_read_what_the_frame_holds(tiny_train_val) -> None:
    ds = Dataset(tiny_train_val["train"])
    for k in range(len(ds)):
        frame = ds[k]
        depth, gsd = ds.depth_and_gsd(k)
        np.testing.assert_array_equal(depth, frame.depth)
        assert gsd == frame.metadata["gsd_m"]
        assert ds.metadata(k) == frame.metadata
    bare = Dataset(tiny_train_val["train"])  # a manifest without its frame list: the JSON's
    bare.manifest["frames"] = []
    assert [bare.depth_and_gsd(k)[1] for k in range(len(bare))] == [
        ds[k].metadata["gsd_m"] for k in range(len(ds))
    ]


def test_training_with_the_auxiliary_loss_records_and_resumes(tiny_train_val, tmp_path) -> None:
    data = tiny_train_val
    cfg = TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(data["val"]),),
                      head="hires", dropout=0.1, aux_depth=1.0, **FAST)  # fmt: skip
    run = tmp_path / "run"
    best = train(cfg, run, progress=False)
    model, meta = load_checkpoint(best)
    assert model.aux_depth and meta["arch"]["aux_depth"] is True
    assert meta["config"]["aux_depth"] == 1.0
    (row,) = meta["history"]
    assert 0.0 < row["train_depth_loss"] < 1.0 and math.isfinite(row["train_loss"])
    assert "train_depth_loss" in (run / "log.csv").read_text().splitlines()[0]
    assert 0.0 < meta["entropy_threshold"] <= math.log(2.0) + 1e-6
    with pytest.raises(ValueError, match="aux_depth"):
        train(TrainConfig(**{**cfg.to_dict(), "aux_depth": 0.0, "epochs": 2}), run,
              resume=True, progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="aux_depth"):
        TrainConfig(train_dirs=("a",), val_dirs=("b",), aux_depth=-1.0)
    with pytest.raises(ValueError, match="aux_target"):
        TrainConfig(train_dirs=("a",), val_dirs=("b",), aux_target="normals")

"""A loss weighted toward the pixels unsafe by slope alone (``TrainConfig.slope_weight``) and a
training-only head for them (``aux_slope``): the coded labels, both losses against per-pixel
loops, and the training path."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hd_gym.cli import main
from hd_gym.dataset import Dataset
from perception.bicnet import CASCADE_WEIGHTS, BICNet, cascade_loss, slope_alone_loss
from perception.metrics import SLOPE_ALONE_LABEL, slope_alone_coded
from perception.train import TrainConfig, _torch_data, load_checkpoint, train
from tests._pixels import labelled_pixels
from tests._train_runs import straight_and_resumed

FAST = dict(epochs=1, batch_size=2, crop_size=32, mc_samples=2, threshold_images=2, seed=5,
            loss_resolution="full")  # fmt: skip

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _config(data: dict[str, Path], **kw: object) -> TrainConfig:
    return TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(data["val"]),),
                       **{**FAST, **kw})  # fmt: skip


def test_coded_labels_by_hand() -> None:
    label = np.array([[1, 0, 0, 255], [0, 1, 0, 0]], np.uint8)
    rough = np.array([[1, 0, 1, 1], [255, 1, 1, 0]], np.uint8)
    # unsafe & rough unsafe: 0; unsafe & rough safe: slope alone; rough ignored: stays unsafe
    want = np.array([[1, 0, 2, 255], [0, 1, 2, 0]], np.uint8)
    np.testing.assert_array_equal(slope_alone_coded(label, rough), want)
    assert SLOPE_ALONE_LABEL == 2
    with pytest.raises(ValueError, match="differ in shape"):
        slope_alone_coded(label, rough[:, :3])


def _loop_loss(outputs, labels, weight: float) -> float:
    """The weighted cascade loss, pixel by pixel: each head's logits upsampled bilinearly
    (align_corners) to the labels, -log softmax of the pixel's class (slope alone counting as
    unsafe), weighted ``weight`` at slope-alone pixels, 1 elsewhere, 0 where ignored."""
    total = 0.0
    _, hh, ww = labels.shape
    for out, head_w in zip(outputs, CASCADE_WEIGHTS, strict=True):
        up = F.interpolate(out.double(), size=(hh, ww), mode="bilinear", align_corners=True)
        num = den = 0.0
        for i, y, x, c in labelled_pixels(labels):
            z = up[i, :, y, x].tolist()
            cls = 0 if c == SLOPE_ALONE_LABEL else c
            ce = math.log(sum(math.exp(v) for v in z)) - z[cls]
            w = weight if c == SLOPE_ALONE_LABEL else 1.0
            num += w * ce
            den += w
        total += head_w * num / max(den, 1.0)
    return total


def _batch(seed: int = 0, size: int = 13):
    g = torch.Generator().manual_seed(seed)
    outputs = [torch.randn(2, 2, s, s, generator=g) for s in (4, 2, 1)]
    labels = torch.randint(0, 3, (2, size, size), generator=g)
    labels[torch.rand(2, size, size, generator=g) < 0.1] = 255
    return outputs, labels


@pytest.mark.parametrize("weight", [1.0, 3.0, 0.5])
def test_weighted_loss_against_a_pixel_loop(weight: float) -> None:
    outputs, labels = _batch()
    got = float(cascade_loss(outputs, labels, resolution="full", slope_weight=weight))
    assert got == pytest.approx(_loop_loss(outputs, labels, weight), rel=1e-5)


def test_weight_one_is_the_plain_loss_and_the_weight_moves_it() -> None:
    outputs, labels = _batch(1, size=16)  # the soft loss needs whole blocks
    plain = labels.masked_fill(labels == SLOPE_ALONE_LABEL, 0)
    for res in ("full", "nearest", "soft"):
        a = cascade_loss(outputs, labels, resolution=res)
        b = cascade_loss(outputs, plain, resolution=res)
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for res in ("full", "nearest"):
        heavier = cascade_loss(outputs, labels, resolution=res, slope_weight=4.0)
        assert not torch.isclose(heavier, cascade_loss(outputs, plain, resolution=res))
    with pytest.raises(ValueError, match="not 'soft'"):
        cascade_loss(outputs, labels, resolution="soft", slope_weight=2.0)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="slope_weight"):
            cascade_loss(outputs, labels, resolution="full", slope_weight=bad)


def test_config_checks(tiny_train_val) -> None:
    for bad in (0.0, -2.0, float("inf"), True):
        with pytest.raises(ValueError, match="slope_weight"):
            _config(tiny_train_val, slope_weight=bad)
    with pytest.raises(ValueError, match="not 'soft'"):
        _config(tiny_train_val, slope_weight=2.0, loss_resolution="soft")
    with pytest.raises(ValueError, match="no pixels unsafe by slope alone"):
        _config(tiny_train_val, slope_weight=2.0, label_mode="roughness_only")


def test_training_reads_coded_labels_and_validation_plain_ones(tiny_train_val) -> None:
    ds = Dataset(tiny_train_val["train"])
    cfg = _config(tiny_train_val, slope_weight=3.0)
    train_items = _torch_data(ds, cfg, training=True)
    val_items = _torch_data(ds, cfg, training=False)
    coded_total = 0
    for k in range(len(ds)):
        image, label = ds.image_and_label(k, "slope_roughness")
        _, rough = ds.image_and_label(k, "roughness_only")
        item = train_items[k]
        want = slope_alone_coded(label, rough)
        np.testing.assert_array_equal(item["label"].numpy(), want)
        np.testing.assert_array_equal(item["image"][0].numpy(), image / np.float32(255.0))
        coded_total += int((want == SLOPE_ALONE_LABEL).sum())
        _, plain = val_items[k]
        np.testing.assert_array_equal(plain.numpy(), label)
    assert coded_total > 0, "the tiny training set should hold pixels unsafe by slope alone"


def test_weighted_run_differs_resumes_exactly_and_records_its_weight(
    tiny_train_val, tmp_path: Path
) -> None:
    cfg = _config(tiny_train_val, head="hires", dropout=0.2, epochs=2, slope_weight=3.0)
    a, _ = straight_and_resumed(cfg, tmp_path)
    assert a["config"]["slope_weight"] == 3.0
    plain = _config(tiny_train_val, head="hires", dropout=0.2, epochs=2)
    train(plain, tmp_path / "plain", progress=False)
    c = torch.load(tmp_path / "plain" / "last.pt", weights_only=True)
    assert not torch.equal(a["model"]["hires_cls.weight"], c["model"]["hires_cls.weight"])
    # the same run directory cannot be resumed with another weight
    with pytest.raises(ValueError, match="slope_weight"):
        train(_config(tiny_train_val, head="hires", dropout=0.2, epochs=3, slope_weight=2.0),
              tmp_path / "straight", resume=True, progress=False)  # fmt: skip


def test_cli_flag(tiny_train_val, tmp_path: Path) -> None:
    out = tmp_path / "cli"
    rc = main(["train", "--train", str(tiny_train_val["train"]), "--val",
               str(tiny_train_val["val"]), "--out", str(out), "--epochs", "1", "--batch-size",
               "2", "--crop-size", "32", "--mc-samples", "2", "--loss-resolution", "full",
               "--slope-weight", "2.5"])  # fmt: skip
    assert rc == 0
    ckpt = torch.load(out / "last.pt", weights_only=True)
    assert ckpt["config"]["slope_weight"] == 2.5


def test_a_roughness_only_dataset_is_refused(tiny_train_val, tmp_path: Path) -> None:
    from hd_gym.dataset import generate_dataset

    rough = generate_dataset(tmp_path / "rough", site="nightingale", frames=1, seed=1, size=64,
                             extent_m=12.8, progress=False, renderer="raycast",
                             mode="roughness_only")  # fmt: skip
    cfg = TrainConfig(train_dirs=(str(rough),), val_dirs=(str(rough),), slope_weight=2.0,
                      **{**FAST, "crop_size": None})  # fmt: skip
    with pytest.raises(ValueError, match="need slope & roughness labels"):
        train(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "last.pt").exists()


def test_dataset_label_reads_one_label_as_the_whole_frame_holds_it(tiny_train_val) -> None:
    ds = Dataset(tiny_train_val["train"])
    for k in range(len(ds)):
        whole = ds[k].labels
        for mode in ("slope_roughness", "roughness_only"):
            np.testing.assert_array_equal(ds.label(k, mode), whole[mode])
        np.testing.assert_array_equal(ds.label(k), whole[ds.mode])
    with pytest.raises(ValueError, match="unknown hazard mode"):
        ds.label(0, "slope")


def test_slope_alone_loss_against_a_pixel_loop() -> None:
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 2, 4, 4, generator=g)
    labels = torch.randint(0, 3, (2, 13, 13), generator=g)
    labels[torch.rand(2, 13, 13, generator=g) < 0.1] = 255
    up = F.interpolate(logits.double(), size=(13, 13), mode="bilinear", align_corners=True)
    num = den = 0.0
    for i, y, x, c in labelled_pixels(labels):
        if c == 0:  # rough-unsafe pixels: left out
            continue
        z = up[i, :, y, x].tolist()
        num += math.log(sum(math.exp(v) for v in z)) - z[1 if c == 1 else 0]
        den += 1
    got = float(slope_alone_loss(logits, labels))
    assert got == pytest.approx(num / den, rel=1e-5)
    assert float(slope_alone_loss(logits, torch.zeros(2, 13, 13, dtype=torch.long))) == 0.0


def test_aux_slope_head_is_training_only(tiny_train_val, tmp_path: Path) -> None:
    torch.manual_seed(0)
    with_head = BICNet(dropout=0.2, head="hires", aux_slope=True)
    plain = BICNet(dropout=0.2, head="hires")
    x = torch.rand(2, 1, 64, 64)
    with_head.train()
    outs = with_head(x)
    assert len(outs) == 4 and outs[3].shape == (2, 2, 16, 16)
    # the same weights and batch-norm statistics, without the head
    state = {k: v for k, v in with_head.state_dict().items() if not k.startswith("slope_head")}
    plain.load_state_dict(state)
    with_head.eval(), plain.eval()
    with torch.no_grad():
        torch.testing.assert_close(with_head(x), plain(x), rtol=0, atol=0)
    # a run with the head: logged, recorded, resumed exactly; its loss changes the weights
    cfg = _config(tiny_train_val, head="hires", dropout=0.2, epochs=2, aux_slope=0.5)
    a, _ = straight_and_resumed(cfg, tmp_path)
    assert a["arch"]["aux_slope"] is True and a["config"]["aux_slope"] == 0.5
    assert all(0.0 < r["train_slope_loss"] < 5.0 for r in a["history"])
    train(_config(tiny_train_val, head="hires", dropout=0.2, epochs=2), tmp_path / "plain",
          progress=False)  # fmt: skip
    c = torch.load(tmp_path / "plain" / "last.pt", weights_only=True)
    assert not torch.equal(a["model"]["hires_cls.weight"], c["model"]["hires_cls.weight"])
    model, _ = load_checkpoint(tmp_path / "straight" / "last.pt")
    assert model.aux_slope and not model.training
    with pytest.raises(ValueError, match="aux_slope"):
        _config(tiny_train_val, aux_slope=-1.0)
    with pytest.raises(ValueError, match="no pixels unsafe by slope alone"):
        _config(tiny_train_val, aux_slope=1.0, label_mode="roughness_only")

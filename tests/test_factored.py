"""The factored output (``BICNet(factored=True)``, ``TrainConfig.factored``): P(safe) =
P(not rough) P(not steep | not rough). Its logits and likelihood against per-pixel loops in
float64, the network's modes, MC inference, and the training path."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from perception.bicnet import BICNet, factored_logits, factored_loss
from perception.mc import mc_predict
from perception.metrics import SAFE_LABEL, SLOPE_ALONE_LABEL, UNSAFE_LABEL
from perception.train import TrainConfig, load_checkpoint
from tests._pixels import labelled_pixels
from tests._train_runs import straight_and_resumed

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _sig(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def test_factored_logits_are_the_product_of_the_two_probabilities() -> None:
    torch.manual_seed(0)
    ab = torch.randn(3, 2, 5, 7) * 4
    ab[0, :, 0, 0] = torch.tensor([40.0, 40.0])  # P(safe) -> 1: stays finite
    ab[0, :, 0, 1] = torch.tensor([-40.0, 3.0])  # P(safe) -> 0
    p = torch.softmax(factored_logits(ab), dim=1)
    assert torch.isfinite(p).all()
    for i, y, x in [(0, 0, 0), (0, 0, 1), (1, 2, 3), (2, 4, 6)]:
        a, b = (float(v) for v in ab[i, :, y, x])
        assert float(p[i, 1, y, x]) == pytest.approx(_sig(a) * _sig(b), rel=1e-5, abs=1e-7)
    torch.testing.assert_close(p.sum(1), torch.ones(3, 5, 7))
    with pytest.raises(ValueError, match="2 channels"):
        factored_logits(torch.zeros(1, 3, 2, 2))


def _loop_nll(ab: torch.Tensor, labels: torch.Tensor) -> float:
    """Mean -log P(outcome) over the labelled pixels, pixel by pixel: (a, b) upsampled as
    inference upsamples (bilinear, align_corners), rough: 1 - s(a), slope alone: s(a)(1 - s(b)),
    safe: s(a) s(b)."""
    _, hh, ww = labels.shape
    up = F.interpolate(ab.double(), size=(hh, ww), mode="bilinear", align_corners=True)
    total, count = 0.0, 0
    for i, y, x, c in labelled_pixels(labels):
        pa, pb = _sig(float(up[i, 0, y, x])), _sig(float(up[i, 1, y, x]))
        prob = {UNSAFE_LABEL: 1 - pa, SLOPE_ALONE_LABEL: pa * (1 - pb), SAFE_LABEL: pa * pb}[c]
        total -= math.log(prob)
        count += 1
    return total / count


def test_factored_loss_against_a_per_pixel_likelihood() -> None:
    torch.manual_seed(1)
    ab = torch.randn(2, 2, 4, 4) * 2
    labels = torch.from_numpy(np.random.default_rng(2).choice([0, 1, 2, 255], size=(2, 13, 13)))
    assert float(factored_loss(ab, labels)) == pytest.approx(_loop_nll(ab, labels), rel=1e-5)
    # at the output's own size no resizing happens
    same = torch.from_numpy(np.random.default_rng(3).choice([0, 1, 2], size=(2, 4, 4)))
    assert float(factored_loss(ab, same)) == pytest.approx(_loop_nll(ab, same), rel=1e-5)
    assert float(factored_loss(ab, torch.full((2, 9, 9), 255))) == 0.0


def test_a_rough_pixel_does_not_train_the_conditional_channel() -> None:
    ab = torch.randn(1, 2, 6, 6, requires_grad=True)
    rough = torch.full((1, 6, 6), UNSAFE_LABEL)
    factored_loss(ab, rough).backward()
    assert ab.grad is not None
    assert torch.count_nonzero(ab.grad[:, 1]) == 0 and torch.count_nonzero(ab.grad[:, 0]) > 0
    ab.grad = None
    factored_loss(ab, torch.full((1, 6, 6), SLOPE_ALONE_LABEL)).backward()
    assert torch.count_nonzero(ab.grad[:, 1]) > 0


@pytest.mark.parametrize("head", ["hires", "official"])
def test_factored_network_reads_p_safe_as_the_product(head: str) -> None:
    torch.manual_seed(4)
    model = BICNet(dropout=0.2, head=head, factored=True)
    x = torch.rand(2, 1, 64, 64)
    model.train()
    outs = model(x)
    assert len(outs) == 3 and outs[0].shape == (2, 2, 16, 16)
    model.eval()
    with torch.no_grad():
        logits = model(x)
        model.factored = False  # the same weights: the raw (a, b) at full resolution
        raw = model(x)
        model.factored = True
    want = torch.sigmoid(raw[:, 0]) * torch.sigmoid(raw[:, 1])
    torch.testing.assert_close(torch.softmax(logits, 1)[:, 1], want, rtol=1e-5, atol=1e-6)
    # MC inference: the mean over passes of the product (one pass without dropout here)
    plain = BICNet(dropout=0.0, head=head, factored=True)
    plain.load_state_dict(model.state_dict())
    plain.eval()
    got = mc_predict(plain, x[0, 0].numpy(), samples=1, seed=0).prob_safe
    with torch.no_grad():
        plain.factored = False
        r = plain(x[:1])
    want1 = (torch.sigmoid(r[0, 0]) * torch.sigmoid(r[0, 1])).numpy()
    np.testing.assert_allclose(got, want1, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="2 classes"):
        BICNet(num_classes=3, factored=True)


def _config(data: dict[str, Path], **kw: object) -> TrainConfig:
    fast = dict(epochs=2, batch_size=2, crop_size=32, mc_samples=2, threshold_images=2, seed=5,
                loss_resolution="full", head="hires", dropout=0.2)  # fmt: skip
    return TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(data["val"]),),
                       **{**fast, **kw})  # fmt: skip


def test_factored_training_run(tiny_train_val, tmp_path: Path) -> None:
    cfg = _config(tiny_train_val, factored=True)
    a, _ = straight_and_resumed(cfg, tmp_path)  # resumed exactly, as every run
    assert a["arch"]["factored"] is True and a["config"]["factored"] is True
    assert all(0.0 < r["train_loss"] < 10.0 and 0.0 <= r["val_auroc"] <= 1.0
               for r in a["history"])  # fmt: skip
    model, _ = load_checkpoint(tmp_path / "straight" / "last.pt")
    assert model.factored and not model.training
    p = mc_predict(model, np.zeros((64, 64), np.uint8), samples=2, seed=0).prob_safe
    assert p.shape == (64, 64) and np.all((p >= 0) & (p <= 1))
    with pytest.raises(ValueError, match="loss_resolution 'full'"):
        _config(tiny_train_val, factored=True, loss_resolution="nearest")
    with pytest.raises(ValueError, match="neither slope_weight nor distill"):
        _config(tiny_train_val, factored=True, slope_weight=2.0)
    with pytest.raises(ValueError, match="no pixels unsafe by slope alone"):
        _config(tiny_train_val, factored=True, label_mode="roughness_only")

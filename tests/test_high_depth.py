"""A deeper 1/4-resolution high branch (``BICNet(high_depth=N)``): its parameters, its receptive
field, its place in the deterministic prefix, and a training run that records it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.bicnet import BICNet
from perception.mc import mc_predict, mc_predict_plain
from perception.train import TrainConfig, load_checkpoint, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_depth_zero_is_the_paper_branch_and_each_layer_adds_one_conv_bn() -> None:
    plain, zero = BICNet(head="hires"), BICNet(head="hires", high_depth=0)
    assert list(plain.state_dict()) == list(zero.state_dict())
    assert not any(k.startswith("high_extra") for k in zero.state_dict())  # old checkpoints load
    n0 = sum(p.numel() for p in zero.parameters())
    for depth in (1, 3):
        n = sum(p.numel() for p in BICNet(head="hires", high_depth=depth).parameters())
        assert n - n0 == depth * (32 * 32 * 9 + 2 * 32)  # a bias-free 3x3 conv and a BN each
    for bad in (-1, 1.5, True, float("inf")):
        with pytest.raises(ValueError, match="high_depth"):
            BICNet(high_depth=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="high_depth"):
            TrainConfig(train_dirs=("a",), val_dirs=("b",), high_depth=bad)  # type: ignore[arg-type]


def _reach(model: BICNet, offset: int) -> bool:
    """Does a pixel ``offset`` px right of the centre change the centre's 1/4 high feature?"""
    x = torch.zeros(1, 1, 96, 96)
    y = x.clone()
    y[0, 0, 48, 48 + offset] = 1.0
    with torch.no_grad():
        a, b = model.prefix(x).high, model.prefix(y).high
    return not torch.allclose(a[..., 12, 12], b[..., 12, 12], atol=0.0, rtol=0.0)


@pytest.mark.parametrize("depth", [0, 2])
def test_receptive_field_grows_by_two_quarter_pixels_a_side_per_layer(depth: int) -> None:
    # At 1/4 the feature at (12, 12) is centred on input pixels 48-51. Two stride-2 3x3 convs
    # (padding 1) reach input columns 4c - 3 .. 4c + 3 = 45..51; each further 3x3 conv on the
    # 1/4 grid one feature (4 px) further on each side.
    torch.manual_seed(0)
    model = BICNet(head="hires", dropout=0.0, high_depth=depth).eval()
    last = 3 + 4 * depth
    assert _reach(model, last)
    assert not _reach(model, last + 1)


def test_the_extra_layers_sit_in_the_prefix_so_mc_passes_match_the_plain_loop() -> None:
    torch.manual_seed(1)
    model = BICNet(head="hires", dropout=0.3, high_depth=2).eval()
    x = torch.rand(2, 1, 64, 96)
    with torch.no_grad():
        assert torch.equal(model.remainder(model.prefix(x)), model(x))
    img = np.random.default_rng(0).random((2, 64, 64), dtype=np.float32)
    fast = mc_predict(model, img, samples=4, seed=3)
    plain = mc_predict_plain(model, img, samples=4, seed=3)
    np.testing.assert_allclose(fast.prob_safe, plain.prob_safe, atol=1e-5)
    np.testing.assert_allclose(fast.mutual_info, plain.mutual_info, atol=1e-5)


def test_a_run_records_high_depth_and_refuses_a_resume_under_another(
    tiny_train_val, tmp_path
) -> None:
    data = tiny_train_val
    cfg = TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(data["val"]),),
                      head="hires", dropout=0.1, high_depth=2, epochs=1, batch_size=2,
                      crop_size=32, mc_samples=2, threshold_images=2, seed=3)  # fmt: skip
    run = tmp_path / "run"
    model, meta = load_checkpoint(train(cfg, run, progress=False))
    assert model.high_depth == 2 and meta["arch"]["high_depth"] == 2
    assert meta["config"]["high_depth"] == 2
    with pytest.raises(ValueError, match="high_depth"):
        train(TrainConfig(**{**cfg.to_dict(), "high_depth": 0, "epochs": 2}), run,
              resume=True, progress=False)  # fmt: skip

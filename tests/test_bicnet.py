"""BICNet (Bayesian ICNet) and MC-dropout inference: shapes, modes, equivalences, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from perception import (
    BICNet,
    MCDropout2d,
    cascade_loss,
    mc_dropout,
    mc_predict,
    mc_predict_plain,
    screen,
)


@pytest.fixture(scope="module")
def model() -> BICNet:
    torch.manual_seed(0)
    return BICNet().eval()


def _image(h: int = 64, w: int = 64, n: int | None = None, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = (h, w) if n is None else (n, h, w)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def test_shapes_train_and_eval() -> None:
    torch.manual_seed(0)
    m = BICNet(num_classes=3, in_channels=1)
    x = torch.rand(2, 1, 96, 128)
    out, aux8, aux16 = m.train()(x)
    assert out.shape == (2, 3, 24, 32)
    assert aux8.shape == (2, 3, 12, 16)
    assert aux16.shape == (2, 3, 6, 8)
    with torch.no_grad():
        full = m.eval()(x)
    assert full.shape == (2, 3, 96, 128)


def test_param_count_and_sites() -> None:
    m = BICNet(num_classes=2, in_channels=3)
    n = sum(p.numel() for p in m.parameters())
    # The official ICNet has no convs in its pyramid pooling: 6.68 M published, 6.70 M here.
    assert abs(n - 6.70e6) / 6.70e6 < 0.05
    sites = [mod for mod in m.modules() if isinstance(mod, torch.nn.Dropout2d)]
    assert len(sites) == 7 == len(m.dropout_sites)
    assert all(s.p == 0.5 for s in sites)


def test_mc_mode_keeps_bn_and_enables_dropout() -> None:
    torch.manual_seed(0)
    m = BICNet()
    m.train()(torch.rand(2, 1, 64, 64))  # non-trivial running stats
    stats = {k: v.clone() for k, v in m.state_dict().items() if "running" in k}
    x = torch.rand(1, 1, 64, 64)
    m.mc_mode(True)
    assert m.in_mc_mode
    assert all(not b.training for b in m.modules() if isinstance(b, torch.nn.BatchNorm2d))
    with torch.no_grad():
        a, b = m(x), m(x)
    assert not torch.allclose(a, b)
    for k, v in m.state_dict().items():
        if "running" in k:
            assert torch.equal(v, stats[k]), k
    m.mc_mode(False)
    with torch.no_grad():
        assert torch.equal(m(x), m(x))


def test_mc_dropout_context_restores_modes(model: BICNet) -> None:
    with mc_dropout(model) as m:
        assert m.in_mc_mode
    assert not model.training
    assert not any(s.training for s in model.dropout_sites)


def test_prefix_remainder_equivalence(model: BICNet) -> None:
    x = torch.rand(2, 1, 96, 128)
    with torch.no_grad():
        assert torch.equal(model.remainder(model.prefix(x)), model(x))


def test_fast_mc_matches_plain(model: BICNet) -> None:
    img = _image(96, 128, n=2)
    fast = mc_predict(model, img, samples=4, seed=3)
    plain = mc_predict_plain(model, img, samples=4, seed=3)
    # chunked stacking (2 + 2 + 1 samples) and one-at-a-time, against plain with T = 5
    chunked = mc_predict(model, img, samples=5, seed=3, batch_samples=2, channels_last=True)
    loop = mc_predict(model, img, samples=5, seed=3, batch_samples=False)
    plain5 = mc_predict_plain(model, img, samples=5, seed=3)
    for a, b in ((fast, plain), (chunked, plain5), (loop, plain5)):
        np.testing.assert_allclose(a.prob_safe, b.prob_safe, atol=1e-5)
        np.testing.assert_allclose(a.entropy, b.entropy, atol=1e-5)
        np.testing.assert_allclose(a.mutual_info, b.mutual_info, atol=1e-5)
    assert fast.prob_safe.shape == (2, 96, 128) and fast.prob_safe.dtype == np.float32
    assert fast.samples == 4


def test_seeds_and_global_rng(model: BICNet) -> None:
    img = _image()
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = mc_predict(model, img, samples=3, seed=7)
    b = mc_predict(model, img, samples=3, seed=7)
    c = mc_predict(model, img, samples=3, seed=8)
    assert torch.equal(before, torch.get_rng_state())
    np.testing.assert_array_equal(a.prob_safe, b.prob_safe)
    np.testing.assert_array_equal(a.entropy, b.entropy)
    assert not np.allclose(a.prob_safe, c.prob_safe)
    assert a.prob_safe.shape == (64, 64)


def test_uncertainty_bounds(model: BICNet) -> None:
    r = mc_predict(model, _image(), samples=6, seed=0)
    assert np.all(r.entropy >= 0) and np.all(r.entropy <= math.log(2) + 1e-6)
    assert np.all(r.mutual_info >= -1e-6)
    assert np.all(r.mutual_info <= r.entropy + 1e-6)
    assert np.all((r.prob_safe >= 0) & (r.prob_safe <= 1))


def test_no_dropout_zero_mutual_info() -> None:
    torch.manual_seed(0)
    m = BICNet(dropout=0.0).eval()
    r = mc_predict(m, _image(), samples=4, seed=0)
    np.testing.assert_allclose(r.mutual_info, 0.0, atol=1e-6)


def test_screen() -> None:
    p = np.array([[0.9, 0.9], [0.2, 0.6]], dtype=np.float32)
    h = np.array([[0.1, 0.6], [0.1, 0.2]], dtype=np.float32)
    safe, screened = screen(p, h, 0.5)
    np.testing.assert_array_equal(screened, [[False, True], [False, False]])
    np.testing.assert_array_equal(safe, [[True, False], [False, True]])


def test_cascade_loss_ignore_and_weights() -> None:
    torch.manual_seed(0)
    n, k, h, w = 1, 2, 64, 64
    outs = (torch.randn(n, k, 16, 16), torch.randn(n, k, 8, 8), torch.randn(n, k, 4, 4))
    labels = torch.full((n, h, w), 255, dtype=torch.long)
    labels[0, 32, 16] = 1  # on the nearest grid of every scale: (8,4), (4,2), (2,1)
    expect = [
        F.cross_entropy(outs[0][:, :, 8, 4], torch.tensor([1])),
        F.cross_entropy(outs[1][:, :, 4, 2], torch.tensor([1])),
        F.cross_entropy(outs[2][:, :, 2, 1], torch.tensor([1])),
    ]
    got = cascade_loss(outs, labels)
    want = 1.0 * expect[0] + 0.4 * expect[1] + 0.16 * expect[2]
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(cascade_loss(outs, labels, weights=(1.0, 0.0, 0.0)), expect[0])
    torch.testing.assert_close(cascade_loss(outs, labels, weights=(0.0, 2.0, 0.0)), 2 * expect[1])
    # all ignored: finite zero
    assert cascade_loss(outs, torch.full((n, h, w), 255)).item() == 0.0


def test_bad_inputs(model: BICNet) -> None:
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.rand(1, 1, 60, 64))
    with pytest.raises(ValueError, match="channel"):
        model(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="RGB"):
        mc_predict(model, np.zeros((64, 64, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        mc_predict(model, np.full((64, 64), 2.0, np.float32))
    with pytest.raises(ValueError, match="dtype"):
        mc_predict(model, np.zeros((64, 64), np.int32))
    with pytest.raises(ValueError, match="multiples of 32"):
        mc_predict(model, np.zeros((64, 70), np.uint8))
    with pytest.raises(ValueError, match="samples"):
        mc_predict(model, _image(), samples=0)
    with pytest.raises(ValueError):
        MCDropout2d(8, p=1.0)


def test_rgb_model_inputs() -> None:
    torch.manual_seed(0)
    m = BICNet(in_channels=3).eval()
    img = _image(64, 64, n=3).transpose(1, 2, 0).copy()  # (H, W, 3)
    a = mc_predict(m, img, samples=2, seed=0)
    b = mc_predict(m, torch.from_numpy(img).permute(2, 0, 1).float() / 255, samples=2, seed=0)
    assert a.prob_safe.shape == (64, 64)
    np.testing.assert_allclose(a.prob_safe, b.prob_safe, atol=1e-6)


def test_overfit_one_image() -> None:
    torch.manual_seed(0)
    m = BICNet(dropout=0.1).train()
    x = torch.rand(1, 1, 64, 64)
    yy, xx = torch.meshgrid(torch.arange(64), torch.arange(64), indexing="ij")
    labels = (((yy // 16) + (xx // 16)) % 2).long()[None]
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        opt.zero_grad()
        loss = cascade_loss(m(x), labels)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


def _random_bn(seed: int = 0) -> BICNet:
    torch.manual_seed(seed)
    net = BICNet().eval()
    with torch.no_grad():
        for mod in net.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.2, 0.2)
                mod.running_var.uniform_(0.5, 2.0)
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.1, 0.1)
    return net


def test_folded_batchnorm_is_the_same_function() -> None:
    from perception import fold_batchnorm

    net = _random_bn()
    folded = fold_batchnorm(net)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # untouched
    x = torch.rand(2, 1, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(folded(x), net(x), atol=1e-4, rtol=1e-4)
    img = _image(64, 96)
    fast = mc_predict(net, img, samples=3, seed=1)
    unfolded = mc_predict(net, img, samples=3, seed=1, fold_bn=False)
    plain = mc_predict_plain(net, img, samples=3, seed=1)
    np.testing.assert_allclose(fast.prob_safe, plain.prob_safe, atol=1e-5)
    np.testing.assert_allclose(unfolded.prob_safe, plain.prob_safe, atol=1e-5)


def test_folded_copy_follows_weight_updates() -> None:
    net = _random_bn(1)
    img = _image(64, 64)
    before = mc_predict(net, img, samples=2, seed=0).prob_safe
    with torch.no_grad():
        net.classifier.bias.add_(torch.tensor([-3.0, 3.0]))  # strongly favour "safe"
    after = mc_predict(net, img, samples=2, seed=0).prob_safe
    plain = mc_predict_plain(net, img, samples=2, seed=0).prob_safe
    np.testing.assert_allclose(after, plain, atol=1e-5)
    assert after.mean() > before.mean() + 0.1

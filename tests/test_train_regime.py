"""The training regime's pieces: the full-resolution loss, the light frame reader, overfitting."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from perception.bicnet import BICNet, cascade_loss


def test_full_loss_at_label_resolution_is_plain_cross_entropy() -> None:
    torch.manual_seed(0)
    lab = torch.randint(0, 2, (2, 16, 16))
    lab[0, :3] = 255
    outs = [torch.randn(2, 2, 16, 16) for _ in range(3)]
    got = cascade_loss(outs, lab, weights=(1.0, 0.0, 0.0), resolution="full")
    want = F.cross_entropy(outs[0], lab, ignore_index=255)
    assert float(got) == pytest.approx(float(want), rel=1e-6)


def test_full_loss_of_constant_logits_counts_every_label_pixel() -> None:
    # constant logits survive any upsampling: the loss is the label histogram's cross entropy
    lab = torch.zeros(1, 32, 32, dtype=torch.long)
    lab[0, 1::4, 1::4] = 1  # 64 safe pixels, none on the nearest-neighbour sample grid
    lab[0, 0, :8] = 255
    a, b = 0.3, -0.7  # logits of unsafe, safe
    out = torch.tensor([a, b]).view(1, 2, 1, 1).expand(1, 2, 8, 8).contiguous()
    log_p = torch.log_softmax(torch.tensor([a, b]), 0)
    n1, n0 = 64, 32 * 32 - 64 - 8
    want = -(n1 * log_p[1] + n0 * log_p[0]) / (n0 + n1)
    full = cascade_loss([out, out, out], lab, weights=(1.0, 0.0, 0.0), resolution="full")
    near = cascade_loss([out, out, out], lab, weights=(1.0, 0.0, 0.0), resolution="nearest")
    assert float(full) == pytest.approx(float(want), rel=1e-6)
    assert float(near) == pytest.approx(float(-log_p[0]), rel=1e-6)  # it never sees a safe pixel
    with pytest.raises(ValueError, match="resolution"):
        cascade_loss([out, out, out], lab, resolution="bilinear")


def test_bicnet_overfits_a_few_frames_with_the_full_loss() -> None:
    # four 64 px frames whose labels are a learnable function of the image (bright 16 px
    # blocks are safe, two logits a block at BICNet's 1/8 resolution); dropout 0: it must fit
    gen = torch.Generator().manual_seed(0)
    blocks = (torch.rand(4, 1, 4, 4, generator=gen) > 0.5).float()
    img = F.interpolate(blocks, scale_factor=16, mode="nearest")
    img = 0.25 + 0.5 * img + 0.05 * torch.randn(img.shape, generator=gen)
    lab = (img[:, 0] > 0.5).long()
    torch.manual_seed(0)
    model = BICNet(num_classes=2, in_channels=1, dropout=0.0)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    model.train()
    first = None
    for _ in range(80):
        loss = cascade_loss(model(img), lab, resolution="full")
        first = float(loss.detach()) if first is None else first
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(img)
        logits = out[0] if isinstance(out, (tuple, list)) else out
        logits = F.interpolate(logits, size=lab.shape[-2:], mode="bilinear", align_corners=False)
    acc = float((logits.argmax(1) == lab).float().mean())
    final = float(loss.detach())
    # 60 steps gave accuracy 0.90-0.96 depending on the thread count; 80 leave a margin
    assert math.isfinite(final) and final < 0.4 * first and acc > 0.9, (first, final, acc)


def test_image_and_label_reads_what_the_full_frame_holds(tmp_path) -> None:
    from hd_gym.dataset import Dataset, generate_dataset

    out = tmp_path / "ds"
    generate_dataset(out, site="sandpiper", frames=2, seed=0, size=64, extent_m=12.8,
                     resolution_m=0.1, progress=False)  # fmt: skip
    ds = Dataset(out)
    for k in range(len(ds)):
        f = ds[k]
        img, lab = ds.image_and_label(k)
        assert np.array_equal(img, f.image) and np.array_equal(lab, f.label)
        for m, other in f.labels.items():
            assert np.array_equal(ds.image_and_label(k, m)[1], other)
    with pytest.raises(IndexError):
        ds.image_and_label(2)
    with pytest.raises(ValueError, match="mode"):
        ds.image_and_label(0, "bogus")


def _checker_frames(cell: int, n: int = 4, size: int = 64, seed: int = 0):
    """Frames of ``cell`` px squares, each bright (safe) or dark (unsafe) at random."""
    gen = torch.Generator().manual_seed(seed)
    blocks = (torch.rand(n, 1, size // cell, size // cell, generator=gen) > 0.5).float()
    img = F.interpolate(blocks, scale_factor=cell, mode="nearest")
    img = 0.25 + 0.5 * img + 0.05 * torch.randn(img.shape, generator=gen)
    return img, (img[:, 0] > 0.5).long()


def test_hires_head_shapes_sites_and_prefix_equivalence() -> None:
    torch.manual_seed(0)
    model = BICNet(head="hires", dropout=0.3)
    assert len(model.dropout_sites) == 7 and not hasattr(model, "classifier")
    x = torch.rand(2, 1, 64, 96)
    model.train()
    out, aux8, aux16 = model(x)
    assert out.shape == (2, 2, 16, 24) and aux8.shape == (2, 2, 8, 12)
    assert aux16.shape == (2, 2, 4, 6)
    model.eval()
    with torch.no_grad():
        assert model(x).shape == (2, 2, 64, 96)
        assert torch.equal(model.remainder(model.prefix(x)), model(x))
    with pytest.raises(ValueError, match="head"):
        BICNet(head="wide")


def test_hires_mc_predict_matches_the_plain_loop() -> None:
    from perception.mc import mc_predict, mc_predict_plain

    torch.manual_seed(1)
    model = BICNet(head="hires", dropout=0.3).eval()
    img = np.random.default_rng(0).random((2, 64, 64), dtype=np.float32)
    fast = mc_predict(model, img, samples=4, seed=3)
    plain = mc_predict_plain(model, img, samples=4, seed=3)
    np.testing.assert_allclose(fast.prob_safe, plain.prob_safe, atol=1e-5)
    np.testing.assert_allclose(fast.mutual_info, plain.mutual_info, atol=1e-5)


def test_hires_head_resolves_what_the_official_grid_cannot() -> None:
    # 4 px squares: a logit map on the 1/8 grid (one logit per 8 px) cannot
    # separate them, the 1/4 grid can. The hires head must fit them; the official topology's
    # best possible accuracy is far lower (measured by its own ceiling below).
    img, lab = _checker_frames(cell=4)
    torch.manual_seed(0)
    model = BICNet(head="hires", dropout=0.0)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    model.train()
    for _ in range(80):
        loss = cascade_loss(model(img), lab, weights=(1.0, 0.0, 0.0), resolution="full")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        acc = float((model(img).argmax(1) == lab).float().mean())
    # the 1/8-grid ceiling: block means of the labels, upsampled as BICNet does, thresholded
    from perception.bicnet import _resize

    means = F.avg_pool2d(lab[:, None].float(), 8)
    ceil = _resize(_resize(means, (16, 16)), (64, 64))[:, 0] > 0.5
    ceiling = float((ceil.long() == lab).float().mean())
    assert ceiling < 0.8, ceiling
    assert acc > 0.9 and acc > ceiling + 0.1, (acc, ceiling)


def test_validation_auroc_from_histograms_matches_pairwise_counts() -> None:
    from perception.metrics import auroc_from_histograms

    rng = np.random.default_rng(0)
    pos_scores = rng.integers(0, 12, 40)
    neg_scores = rng.integers(0, 12, 30)
    pairs = (pos_scores[:, None] > neg_scores[None]).sum()
    ties = (pos_scores[:, None] == neg_scores[None]).sum()
    want = (pairs + 0.5 * ties) / (40 * 30)
    got = auroc_from_histograms(np.bincount(pos_scores, minlength=12).astype(float),
                                 np.bincount(neg_scores, minlength=12).astype(float))  # fmt: skip
    assert got == pytest.approx(want, rel=1e-12)
    assert math.isnan(auroc_from_histograms(np.zeros(4), np.ones(4)))


def test_selection_score_by_metric() -> None:
    from perception.train import TrainConfig, _score

    row = {"val_miou": 0.4, "val_auroc": 0.8, "val_loss": 0.6}
    assert _score(row, "miou") == 0.4 and _score(row, "auroc") == 0.8
    assert _score(row, "loss") == -0.6
    assert _score({**row, "val_auroc": math.nan}, "auroc") == -math.inf
    with pytest.raises(ValueError, match="select"):
        TrainConfig(train_dirs=("a",), val_dirs=("b",), select="accuracy")
    with pytest.raises(ValueError, match="head"):
        TrainConfig(train_dirs=("a",), val_dirs=("b",), head="wide")


def test_soft_loss_is_the_cross_entropy_of_block_constant_logits() -> None:
    # independent reference: every label pixel scored against its block's logits
    # (nearest-neighbour upsampling), plain cross entropy with the ignore label
    torch.manual_seed(3)
    lab = torch.randint(0, 2, (2, 32, 64))
    lab[0, :5, :7] = 255
    lab[1, 8:16, 8:16] = 255  # one whole 8 px block of the 1/8 head ignored
    outs = [torch.randn(2, 2, 8, 16), torch.randn(2, 2, 4, 8), torch.randn(2, 2, 2, 4)]
    w = (1.0, 0.4, 0.16)
    want = sum(
        wi * F.cross_entropy(F.interpolate(o, size=(32, 64), mode="nearest"), lab, ignore_index=255)
        for wi, o in zip(w, outs, strict=True)
    )
    got = cascade_loss(outs, lab, weights=w, resolution="soft")
    assert float(got) == pytest.approx(float(want), rel=1e-5)
    with pytest.raises(ValueError, match="multiple"):
        cascade_loss([torch.randn(1, 2, 5, 5)] * 3, lab[:1], resolution="soft")

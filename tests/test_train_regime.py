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
    for _ in range(60):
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
    # measured: loss ~1.1 -> 0.17, accuracy 0.95-0.96 (1 or 2 threads)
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

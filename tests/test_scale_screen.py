"""scripts/scale_screen.py: the input resized, the P(safe) map brought back to the frame."""

from __future__ import annotations

import numpy as np
import pytest
from _scripts import load_script

from perception.bicnet import BICNet
from perception.mc import mc_predict

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_sides_round_to_the_grid() -> None:
    mod = load_script("scale_screen")
    assert [mod.scaled_side(256, s) for s in (0.75, 1.0, 1.25, 1.5, 2.0)] == [192, 256, 320, 384,
                                                                            512]  # fmt: skip
    assert mod.scaled_side(64, 0.1) == 32


def test_rescale_and_back() -> None:
    mod = load_script("scale_screen")
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (64, 64), dtype=np.uint8)
    native = mod.rescale(img, 1.0)
    np.testing.assert_array_equal(native[0].numpy(), img.astype(np.float32) / 255.0)
    up = mod.rescale(img, 2.0)
    assert tuple(up.shape) == (1, 128, 128) and float(up.min()) >= 0 and float(up.max()) <= 1
    # area mean back from twice the size: each 2 x 2 block's mean, by a loop
    p = rng.random((128, 128)).astype(np.float32)
    got = mod.back(p, (64, 64))
    want = np.array([[p[2 * y:2 * y + 2, 2 * x:2 * x + 2].mean() for x in range(64)]
                     for y in range(64)])  # fmt: skip
    np.testing.assert_allclose(got, want, rtol=1e-5)
    flat = mod.back(np.full((1, 32, 32), 0.3, np.float32), (64, 64))
    np.testing.assert_allclose(flat, 0.3, rtol=1e-6)
    assert mod.back(p[None], (128, 128)).shape == (128, 128)


def test_native_scale_is_plain_mc_inference() -> None:
    mod = load_script("scale_screen")
    model = BICNet(dropout=0.2, head="hires").eval()
    img = np.random.default_rng(1).integers(0, 256, (64, 64), dtype=np.uint8)
    frames = [(type("F", (), {"image": img})(), np.array([0, 5, 4095]))]
    got = mod.predict_scaled(model, frames, 1.0, 2, 1, 1)
    want = mc_predict(model, img, 2, seed=0).prob_safe.ravel()[[0, 5, 4095]]
    np.testing.assert_allclose(got, want, rtol=1e-6)

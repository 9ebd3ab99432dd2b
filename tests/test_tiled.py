"""Tiled MC dropout (:func:`perception.mc.mc_predict_tiled`): the replay store's perception.

Checked against the documented construction recomputed by hand from single-tile
:func:`perception.mc_predict` passes, and against its invariants (coverage, convexity, the
BALD bounds), on a randomly initialised BICNet.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from perception import BICNet, mc_predict
from perception.mc import mc_predict_tiled, tile_origins, tile_weight

WINDOW = 64


@pytest.fixture(scope="module")
def model() -> BICNet:
    torch.manual_seed(0)
    return BICNet(dropout=0.3).eval()


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    rng = np.random.default_rng(5)
    return rng.integers(0, 256, (160, 128), dtype=np.uint8)


@settings(max_examples=200, deadline=None)
@given(window=st.integers(1, 300), extra=st.integers(0, 900), stride_frac=st.floats(0.05, 1.0),
       centre=st.booleans())  # fmt: skip
def test_tile_origins_cover_every_pixel_once_or_more(window, extra, stride_frac, centre):
    size = window + extra
    stride = max(1, int(window * stride_frac))
    o = tile_origins(size, window, stride, centre)
    assert o == sorted(set(o)) and o[0] == 0 and o[-1] == size - window
    covered = np.zeros(size, bool)
    for a in o:
        covered[a : a + window] = True
    assert covered.all()
    if centre and extra >= stride:
        assert (size - window) // 2 in o  # the centred view is one of the tiles
    gaps = np.diff(o)
    assert (gaps <= stride + stride / 2 + 1).all()  # no coarser than 1.5 strides


def test_tile_origins_bad_input():
    with pytest.raises(ValueError, match="larger than the image"):
        tile_origins(100, 128, 64)
    with pytest.raises(ValueError, match="stride"):
        tile_origins(300, 128, 0)


def test_tile_weight_is_the_documented_tent():
    w = tile_weight(8, 4)
    # pixel centres at -3.5 .. 3.5 from the tile centre, half-width 4
    np.testing.assert_allclose(w, [1 / 8, 3 / 8, 5 / 8, 7 / 8, 7 / 8, 5 / 8, 3 / 8, 1 / 8])
    assert tile_weight(8, 2).min() == pytest.approx(1e-6)  # floored, never 0


def test_one_tile_is_mc_predict(model, image):
    sq = image[:64, :64]
    a = mc_predict_tiled(model, sq, 64, samples=4, seed=3)
    b = mc_predict(model, sq, samples=4, seed=3)
    for name in ("prob_safe", "entropy", "mutual_info"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def _h(p: float) -> float:
    return -sum(q * math.log(q) for q in (p, 1 - p) if q > 0)


def test_pixels_are_the_pooled_ensemble_of_their_tiles(model, image):
    """Recompute three pixels by hand: tiles, seeds (seed, k), tent weights, pooled BALD."""
    seed, samples, stride = 11, 4, 32
    got = mc_predict_tiled(model, image, WINDOW, samples=samples, seed=seed, stride=stride)
    ys = tile_origins(image.shape[0], WINDOW, stride, True)
    xs = tile_origins(image.shape[1], WINDOW, stride, True)
    tiles = [(y, x) for y in ys for x in xs]
    outs = []
    for k, (y, x) in enumerate(tiles):
        s = int(np.random.SeedSequence([seed, k]).generate_state(1)[0])
        outs.append(mc_predict(model, image[y : y + WINDOW, x : x + WINDOW], samples=samples,
                               seed=s))  # fmt: skip

    def tent(u: int) -> float:  # pixel index inside a tile -> weight
        return max(1.0 - abs(u + 0.5 - WINDOW / 2) / stride, 1e-6)

    for i, j in [(0, 0), (70, 51), (159, 127)]:
        ws, ps, eh = [], [], []
        for (y, x), r in zip(tiles, outs, strict=True):
            if y <= i < y + WINDOW and x <= j < x + WINDOW:
                ws.append(tent(i - y) * tent(j - x))
                ps.append(float(r.prob_safe[i - y, j - x]))
                eh.append(float(r.entropy[i - y, j - x]) - float(r.mutual_info[i - y, j - x]))
        w = np.array(ws) / sum(ws)
        p = float(w @ ps)
        assert got.prob_safe[i, j] == pytest.approx(p, abs=1e-6)
        assert got.entropy[i, j] == pytest.approx(_h(p), abs=1e-5)
        assert got.mutual_info[i, j] == pytest.approx(max(_h(p) - float(w @ eh), 0.0), abs=1e-5)
        assert min(ps) - 1e-6 <= got.prob_safe[i, j] <= max(ps) + 1e-6


def test_tiled_maps_obey_the_bald_bounds_and_the_seed(model, image):
    a = mc_predict_tiled(model, image, WINDOW, samples=4, seed=2)
    b = mc_predict_tiled(model, image, WINDOW, samples=4, seed=2)
    c = mc_predict_tiled(model, image, WINDOW, samples=4, seed=9)
    assert a.prob_safe.shape == image.shape and a.prob_safe.dtype == np.float32
    np.testing.assert_array_equal(a.prob_safe, b.prob_safe)
    assert not np.array_equal(a.prob_safe, c.prob_safe)
    assert (a.prob_safe >= 0).all() and (a.prob_safe <= 1).all()
    assert (a.mutual_info >= 0).all() and (a.mutual_info <= a.entropy + 1e-7).all()
    assert (a.entropy <= math.log(2) + 1e-6).all()


def test_tiled_rejects_a_batch(model, image):
    with pytest.raises(ValueError, match="one"):
        mc_predict_tiled(model, np.zeros((2, 1, 160, 128), np.uint8), WINDOW)

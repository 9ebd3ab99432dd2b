"""The grid ceiling: block means of the labels upsampled the way BICNet upsamples its logits."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from perception.metrics import auroc, grid_ceiling


def upsample_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of 1-D linear interpolation with align_corners=True."""
    u = np.zeros((n_out, n_in))
    for o in range(n_out):
        c = o * (n_in - 1) / (n_out - 1) if n_out > 1 and n_in > 1 else 0.0
        i0 = min(math.floor(c), n_in - 1)
        i1 = min(i0 + 1, n_in - 1)
        t = c - i0
        u[o, i0] += 1 - t
        u[o, i1] += t
    return u


def bicnet_path(n: int, factor: int) -> np.ndarray:
    """(n, n // factor) matrix: the 1-D upsampling of BICNet (1/8 -> 1/4 -> full, 1/4 -> full)."""
    sizes = [n // 8, n // 4, n] if factor == 8 else [n // 4, n]
    m = np.eye(sizes[0])
    for a, b in zip(sizes, sizes[1:], strict=False):
        m = upsample_matrix(a, b) @ m
    return m


def reference_block_means(label: np.ndarray, f: int) -> np.ndarray:
    """Loop version of the documented block means and the fill of blocks without labels."""
    gh, gw = label.shape[0] // f, label.shape[1] // f
    n_lab = np.zeros((gh, gw))
    n_safe = np.zeros((gh, gw))
    for i in range(gh):
        for j in range(gw):
            block = label[i * f : (i + 1) * f, j * f : (j + 1) * f]
            n_lab[i, j] = np.count_nonzero(block != 255)
            n_safe[i, j] = np.count_nonzero(block == 1)
    out = np.zeros((gh, gw))
    for i in range(gh):
        for j in range(gw):
            if n_lab[i, j]:
                out[i, j] = n_safe[i, j] / n_lab[i, j]
                continue
            rows = slice(max(i - 1, 0), i + 2)
            cols = slice(max(j - 1, 0), j + 2)
            nb = n_lab[rows, cols].sum()
            out[i, j] = n_safe[rows, cols].sum() / nb if nb else 0.5
    return out


def reference_ceiling(label: np.ndarray, f: int) -> np.ndarray:
    h, w = label.shape
    return bicnet_path(h, f) @ reference_block_means(label, f) @ bicnet_path(w, f).T


# --------------------------------------------------------------------------- definition


@pytest.mark.parametrize("factor", [4, 8])
@pytest.mark.parametrize("shape", [(64, 96), (32, 32), (96, 64)])
def test_ceiling_equals_an_independent_reference(factor: int, shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(factor * 1000 + shape[1])
    label = rng.choice(np.array([0, 1, 255], np.uint8), size=shape, p=[0.35, 0.35, 0.3])
    label[: 2 * factor, : 3 * factor] = 255  # whole blocks without labels, some fully enclosed
    label[-factor:, -factor:] = 255
    got = grid_ceiling(label, factor)
    assert got.shape == shape and got.dtype == np.float32
    np.testing.assert_allclose(got, reference_ceiling(label, factor), atol=2e-6)


def test_ceiling_uses_bicnets_own_resize() -> None:
    from perception.bicnet import _resize

    rng = np.random.default_rng(3)
    label = rng.choice(np.array([0, 1, 255], np.uint8), size=(64, 128))
    for f, sizes in ((8, [(16, 32), (64, 128)]), (4, [(64, 128)])):
        x = torch.from_numpy(reference_block_means(label, f).astype(np.float32))[None, None]
        for size in sizes:
            x = _resize(x, size)
        np.testing.assert_allclose(grid_ceiling(label, f), x[0, 0].numpy(), atol=1e-6)


def test_batches_and_unlabelled_images() -> None:
    rng = np.random.default_rng(4)
    batch = rng.choice(np.array([0, 1, 255], np.uint8), size=(3, 2, 32, 64))
    got = grid_ceiling(batch, 8)
    assert got.shape == batch.shape
    for idx in np.ndindex(3, 2):
        np.testing.assert_allclose(got[idx], reference_ceiling(batch[idx], 8), atol=2e-6)
    assert np.all(grid_ceiling(np.full((32, 32), 255, np.uint8), 4) == 0.5)
    assert np.all(grid_ceiling(np.ones((32, 64), np.uint8), 8) == 1.0)


def test_bad_sizes_and_factors_are_named() -> None:
    with pytest.raises(ValueError, match="multiples of factor 8"):
        grid_ceiling(np.zeros((64, 68), np.uint8), 8)
    with pytest.raises(ValueError, match="multiples of factor 4"):
        grid_ceiling(np.zeros((30, 32), np.uint8), 4)
    with pytest.raises(ValueError, match="multiples of factor 4"):
        grid_ceiling(np.zeros((0, 32), np.uint8), 4)
    for bad in (3, 16, 1, True, 8.0):
        with pytest.raises(ValueError, match="factor must be 4 or 8"):
            grid_ceiling(np.zeros((32, 32), np.uint8), bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="2 dimensions"):
        grid_ceiling(np.zeros(32, np.uint8), 4)
    with pytest.raises(ValueError, match="label values"):
        grid_ceiling(np.full((32, 32), 2, np.uint8), 4)


# --------------------------------------------------------------------------- behaviour


@pytest.mark.parametrize("factor", [4, 8])
def test_labels_constant_on_aligned_blocks_are_reproduced_inside_them(factor: int) -> None:
    rng = np.random.default_rng(factor)
    blocks = rng.integers(0, 2, size=(2, 3)).astype(np.uint8)
    blocks[0, 0], blocks[0, 1] = 0, 1  # both classes
    label = np.kron(blocks, np.ones((64, 64), np.uint8))  # 128 x 192
    got = grid_ceiling(label, factor)
    # align_corners=True places grid node i at i (H - 1) / (H / f - 1), up to f / 2 pixels from
    # its block's centre: inside a 2 f margin the map is exactly the label
    yy, xx = np.mgrid[: label.shape[0], : label.shape[1]]
    m = 2 * factor
    inner = (np.minimum(yy % 64, 63 - yy % 64) >= m) & (np.minimum(xx % 64, 63 - xx % 64) >= m)
    np.testing.assert_array_equal(got[inner], label[inner].astype(np.float32))
    assert 0.0 <= got.min() and got.max() <= 1.0


@pytest.mark.parametrize("factor", [4, 8])
@pytest.mark.parametrize("edge", [32, 64, 96])
def test_a_straight_aligned_boundary_is_ranked_perfectly(factor: int, edge: int) -> None:
    # a safe half-plane: the ceiling falls monotonically across the boundary
    label = np.zeros((128, 128), np.uint8)
    label[:, :edge] = 1
    assert auroc(grid_ceiling(label, factor), label) == 1.0
    assert auroc(grid_ceiling(label.T.copy(), factor), label.T) == 1.0
    # ignored pixels do not spoil it
    label[:10, :] = 255
    assert auroc(grid_ceiling(label, factor), label) == 1.0


@pytest.mark.parametrize(("factor", "tol"), [(4, 0.01), (8, 0.01)])
def test_random_labels_give_the_expected_leak(factor: int, tol: float) -> None:
    """i.i.d. fair-coin labels: the ceiling only knows a pixel's label through its own weight in
    the linear map (block mean, then interpolation), so the AUROC is a little above 1/2. The
    expectation, from the map's weights alone: a pixel's score is 1/2 + d (y - 1/2) plus noise
    of variance v / 4, d its own weight and v the sum of its other squared weights; for a safe
    pixel x and an unsafe x' AUROC = E[Phi((d_x + d_x') / 2 / sqrt((v_x + v_x') / 4))]."""
    n = 256
    rng = np.random.default_rng(11)
    rows = bicnet_path(n, factor) @ np.kron(np.eye(n // factor), np.ones((1, factor)) / factor)
    d1 = np.diag(rows)
    s1 = (rows**2).sum(axis=1)
    d = np.outer(d1, d1).ravel()
    v = (np.outer(s1, s1).ravel() - d**2) / 4
    i, j = rng.integers(0, n * n, size=(2, 400_000))
    expected = float(np.mean(norm.cdf((d[i] + d[j]) / 2 / np.sqrt(v[i] + v[j]))))
    assert expected > 0.52  # the leak is visible at this size
    label = (rng.random((n, n)) < 0.5).astype(np.uint8)
    ceiling = grid_ceiling(label, factor)
    assert auroc(ceiling, label) == pytest.approx(expected, abs=tol)
    # against labels it never saw it is uninformative
    other = (rng.random((n, n)) < 0.5).astype(np.uint8)
    assert auroc(ceiling, other) == pytest.approx(0.5, abs=0.01)

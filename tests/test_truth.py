"""hd_gym.envs.truth: the ALHAT truth lookup and the expected safety of an aim point.

References are written here, independently of the module: a nearest-cell lookup with
``np.rint``, a Monte Carlo estimate of the touchdown safety, and the analytic half-plane case.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from hd_gym.envs.truth import TruthMap, pack, unpack

RES = 0.1
X0, Y0 = -2.05, -1.45


def random_truth(h: int = 40, w: int = 52, seed: int = 0) -> TruthMap:
    """Blobby safe regions, an invalid border two cells wide and a few invalid holes."""
    rng = np.random.default_rng(seed)
    coarse = rng.random((h // 4 + 1, w // 4 + 1)) < 0.5
    safe = np.kron(coarse, np.ones((4, 4), bool))[:h, :w] & (rng.random((h, w)) < 0.9)
    valid = np.zeros((h, w), bool)
    valid[2:-2, 2:-2] = True
    valid &= rng.random((h, w)) < 0.97
    return TruthMap(safe & valid, valid, X0, Y0, RES)


def lookup(tm: TruthMap, x: float, y: float) -> bool | None:
    """The reference: the nearest cell by np.rint; None off the grid, invalid or non-finite."""
    if not (np.isfinite(x) and np.isfinite(y)):
        return None
    j = int(np.rint((x - tm.x0) / tm.resolution))
    i = int(np.rint((y - tm.y0) / tm.resolution))
    h, w = tm.safe.shape
    if not (0 <= i < h and 0 <= j < w) or not tm.valid[i, j]:
        return None
    return bool(tm.safe[i, j])


def lookup_many(tm: TruthMap, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Vectorised reference lookup: True where the nearest cell is valid and safe."""
    j = np.rint((x - tm.x0) / tm.resolution)
    i = np.rint((y - tm.y0) / tm.resolution)
    h, w = tm.safe.shape
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    ii = np.where(inside, i, 0).astype(int)
    jj = np.where(inside, j, 0).astype(int)
    return inside & tm.valid[ii, jj] & tm.safe[ii, jj]


# ------------------------------------------------------------------------------ safe_at


def test_safe_at_is_the_nearest_cell_lookup() -> None:
    tm = random_truth()
    h, w = tm.shape
    rng = np.random.default_rng(1)
    # points over the grid and a margin of three cells around it
    xs = rng.uniform(X0 - 3 * RES, X0 + (w + 2) * RES, 3000)
    ys = rng.uniform(Y0 - 3 * RES, Y0 + (h + 2) * RES, 3000)
    got = [tm.safe_at(np.array([x, y])) for x, y in zip(xs, ys, strict=True)]
    want = [lookup(tm, x, y) for x, y in zip(xs, ys, strict=True)]
    assert got == want
    assert {True, False, None} <= set(want)  # every outcome was exercised
    # cell centres and points just inside a cell's square
    for i, j in ((5, 7), (20, 30), (h - 3, w - 3)):
        cx, cy = X0 + j * RES, Y0 + i * RES
        for dx, dy in ((0, 0), (0.49 * RES, -0.49 * RES), (-0.49 * RES, 0.49 * RES)):
            expect = bool(tm.safe[i, j]) if tm.valid[i, j] else None
            assert tm.safe_at(np.array([cx + dx, cy + dy])) is expect
            assert tm.cell(cx + dx, cy + dy) == (i, j)


def test_safe_at_none_off_the_grid_invalid_and_not_finite() -> None:
    tm = random_truth()
    h, w = tm.shape
    assert not tm.valid[0, 0] and tm.safe_at(np.array([X0, Y0])) is None  # invalid border
    hole = np.argwhere(~tm.valid[2:-2, 2:-2])[0] + 2
    assert tm.safe_at(np.array([X0 + hole[1] * RES, Y0 + hole[0] * RES])) is None
    for x, y in ((X0 - 0.51 * RES, Y0 + 10 * RES), (X0 + (w - 0.49) * RES, Y0 + 10 * RES),
                 (X0 + 10 * RES, Y0 - 0.51 * RES), (X0 + 10 * RES, Y0 + (h - 0.49) * RES),
                 (1e6, 0.0), (math.nan, 0.0), (0.0, math.inf)):  # fmt: skip
        assert tm.safe_at(np.array([x, y])) is None
        assert tm.cell(x, y) is None
    # a valid interior cell answers with its own value
    ij = tuple(np.argwhere(tm.valid & tm.safe)[0])
    assert tm.safe_at(np.array([X0 + ij[1] * RES, Y0 + ij[0] * RES])) is True
    ij = tuple(np.argwhere(tm.valid & ~tm.safe)[0])
    assert tm.safe_at(np.array([X0 + ij[1] * RES, Y0 + ij[0] * RES])) is False


# ----------------------------------------------------------------------- expected_safety


@pytest.mark.parametrize("sigma", [0.03, 0.12, 0.4])
def test_expected_safety_matches_monte_carlo(sigma: float) -> None:
    tm = random_truth(seed=2)
    h, w = tm.shape
    rng = np.random.default_rng(3)
    # interior points, points near the invalid border and one off the grid
    pts = np.array([[X0 + 20.3 * RES, Y0 + 17.8 * RES], [X0 + 3.1 * RES, Y0 + 30.5 * RES],
                    [X0 + (w - 2.5) * RES, Y0 + (h - 4) * RES], [X0 + 35.5 * RES, Y0 + 8.5 * RES],
                    [X0 - 1.5 * RES, Y0 + 20 * RES]])  # fmt: skip
    got = tm.expected_safety(pts, sigma)
    assert got.shape == (len(pts),)
    n = 200_000
    for p, g in zip(pts, got, strict=True):
        e = rng.normal(0.0, sigma, (n, 2))
        hits = lookup_many(tm, p[0] + e[:, 0], p[1] + e[:, 1])
        mc = hits.mean()
        se = math.sqrt(max(mc * (1 - mc), 1.0 / n) / n)
        assert abs(g - mc) < 5 * se + 1e-4, (p, sigma, g, mc, se)
        assert 0.0 <= g <= 1.0


@pytest.mark.parametrize("sigma", [0.05, 0.2, 0.5])
def test_expected_safety_of_a_half_plane_is_the_normal_cdf(sigma: float) -> None:
    h = w = 200
    edge_col = 99  # columns 0..99 safe: the safe half ends at x0 + 99.5 * res
    safe = np.zeros((h, w), bool)
    safe[:, : edge_col + 1] = True
    tm = TruthMap(safe, np.ones((h, w), bool), X0, Y0, RES)
    edge = X0 + (edge_col + 0.5) * RES
    y = Y0 + 100.3 * RES  # far (> 6 sigma) from the top and bottom of the grid
    xs = edge + np.array([-3.0, -1.0, -0.37, -0.05, 0.0, 0.02, 0.5, 1.3, 2.5]) * sigma
    got = tm.expected_safety(np.stack([xs, np.full_like(xs, y)], axis=1), sigma)
    want = norm.cdf(-(xs - edge) / sigma)
    np.testing.assert_allclose(got, want, atol=1e-7)


def test_expected_safety_with_zero_sigma_is_safe_at() -> None:
    tm = random_truth(seed=4)
    h, w = tm.shape
    rng = np.random.default_rng(5)
    pts = np.stack([rng.uniform(X0 - 0.3, X0 + w * RES + 0.3, 500),
                    rng.uniform(Y0 - 0.3, Y0 + h * RES + 0.3, 500)], axis=1)  # fmt: skip
    got = tm.expected_safety(pts, 0.0)
    want = np.array([1.0 if lookup(tm, x, y) else 0.0 for x, y in pts])
    np.testing.assert_array_equal(got, want)
    # a tiny sigma converges to the same 0/1 away from the cell boundaries
    centres = np.array([[X0 + j * RES, Y0 + i * RES] for i, j in ((10, 12), (20, 33), (30, 8))])
    np.testing.assert_allclose(
        tm.expected_safety(centres, 1e-4), [float(bool(lookup(tm, *c))) for c in centres], atol=1e-9
    )


def test_expected_safety_far_off_the_grid_and_not_finite_is_zero() -> None:
    tm = random_truth()
    pts = np.array([[1e3, 0.0], [0.0, -1e3], [math.nan, 0.0], [0.0, math.inf], [1e30, 0.0],
                    [0.0, -1e300]])  # fmt: skip
    np.testing.assert_array_equal(tm.expected_safety(pts, 0.3), np.zeros(len(pts)))
    np.testing.assert_array_equal(tm.expected_safety(pts, 0.0), np.zeros(len(pts)))
    one = tm.expected_safety(np.array([X0 + 20 * RES, Y0 + 20 * RES]), 0.3)
    assert one.shape == (1,)  # a single point is a batch of one


def test_expected_safety_of_an_all_safe_grid_is_the_mass_inside_it() -> None:
    h, w = 30, 40
    tm = TruthMap(np.ones((h, w), bool), np.ones((h, w), bool), 0.0, 0.0, RES)
    sigma = 0.25
    x, y = 0.7, 1.9  # 0.75 m from the left edge of the first cell's square (x = -0.05)
    got = tm.expected_safety(np.array([[x, y]]), sigma)[0]
    lo_x, hi_x = -0.5 * RES, (w - 0.5) * RES
    lo_y, hi_y = -0.5 * RES, (h - 0.5) * RES
    want = (norm.cdf((hi_x - x) / sigma) - norm.cdf((lo_x - x) / sigma)) * (
        norm.cdf((hi_y - y) / sigma) - norm.cdf((lo_y - y) / sigma)
    )
    assert got == pytest.approx(want, abs=1e-7)


# --------------------------------------------------------------------------- pack/unpack


@pytest.mark.parametrize("shape", [(1, 1), (3, 8), (7, 13), (128, 128), (5, 17)])
def test_pack_unpack_roundtrip(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    mask = rng.random(shape) < 0.4
    bits = pack(mask)
    assert bits.dtype == np.uint8 and bits.shape == (shape[0], math.ceil(shape[1] / 8))
    back = unpack(bits, shape[1])
    assert back.dtype == bool and back.shape == shape
    np.testing.assert_array_equal(back, mask)
    # a TruthMap over the packed bits (the replay store's, never unpacked whole) answers
    # every cell and the expected safety as one built from the masks
    valid = rng.random(shape) < 0.9
    a = TruthMap(mask & valid, valid, 0.0, 0.0, RES)
    b = TruthMap.packed(pack(mask & valid), pack(valid), shape[1], 0.0, 0.0, RES)
    for i in range(shape[0]):
        for j in range(shape[1]):
            p = np.array([j * RES, i * RES])
            assert a.safe_at(p) is b.safe_at(p)
    pts = rng.uniform(-RES, RES * max(shape), (20, 2))
    np.testing.assert_allclose(b.expected_safety(pts, 2 * RES), a.expected_safety(pts, 2 * RES),
                               atol=1e-12)  # fmt: skip
    assert b._safe is None  # answered from the bits

"""The linear detector and the histogram-matched response curve (hd_gym.photometry)."""

from __future__ import annotations

import numpy as np
import pytest

from hd_gym import photometry as ph


def _rank_match(pool: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Slow reference: the k-th smallest pool value gets the target's value of equal rank
    (target sorted and resampled to the pool's size)."""
    t = np.sort(target.ravel().astype(float))
    order = np.argsort(pool, kind="stable")
    out = np.empty(pool.size)
    for rank, i in enumerate(order):
        out[i] = t[int(round(rank * (t.size - 1) / (pool.size - 1)))]
    return out


def test_matched_response_agrees_with_rank_matching():
    rng = np.random.default_rng(0)
    pool = rng.gamma(2.0, 20.0, 4000)  # a skewed rendered histogram
    target = np.clip(rng.lognormal(3.0, 1.0, (64, 64)), 0, 255).astype(np.uint8)
    curve = ph.matched_response([pool[:2000], pool[2000:]], target)
    fast = curve(pool).astype(float)
    slow = _rank_match(pool, target)
    # they differ by the rounding of a quantile between knots, and a little more in the
    # sparse top tail of the target, where the curve interpolates between its levels
    err = np.abs(fast - slow)
    assert np.mean(err <= 1) > 0.99
    assert np.percentile(err, 99.9) <= 2


def test_matched_response_carries_a_uniform_onto_the_target_quantiles():
    # uniform on [0, 100] onto a target with every level 0..199 once: y = 2 x (analytic)
    rng = np.random.default_rng(1)
    pool = rng.uniform(0.0, 100.0, 200_000)
    target = np.arange(200, dtype=np.uint8)
    curve = ph.matched_response([pool], target)
    x = np.array([5.0, 25.0, 50.0, 75.0, 95.0])
    np.testing.assert_allclose(np.interp(x, curve.x, curve.y), 199.0 * x / 100.0, atol=1.0)
    # and the output's histogram is the target's: the deciles agree
    out = curve(rng.uniform(0.0, 100.0, 100_000))
    np.testing.assert_allclose(np.percentile(out, np.arange(10, 100, 10)),
                               np.percentile(target, np.arange(10, 100, 10)), atol=2.0)  # fmt: skip


def test_response_curve_is_monotone_and_maps_nan_to_zero():
    rng = np.random.default_rng(2)
    curve = ph.matched_response([rng.exponential(30.0, 5000)], rng.integers(0, 256, 999))
    x = np.sort(rng.uniform(-10.0, 400.0, 3000))
    y = curve(x).astype(int)
    assert np.all(np.diff(y) >= 0)
    assert curve(np.array([np.nan, 1e9]))[0] == 0
    assert curve(np.array([1e9]))[0] == int(round(curve.y[-1]))  # flat beyond the last knot


def test_response_curve_refuses_bad_knots():
    with pytest.raises(ValueError, match="increasing"):
        ph.ResponseCurve((0.0, 2.0, 1.0), (0.0, 1.0, 2.0))
    with pytest.raises(ValueError, match="non-decreasing"):
        ph.ResponseCurve((0.0, 1.0), (5.0, 1.0))
    with pytest.raises(ValueError, match="equal count"):
        ph.ResponseCurve((0.0, 1.0), (0.0,))
    with pytest.raises(ValueError, match="finite"):
        ph.ResponseCurve((0.0, np.inf), (0.0, 1.0))
    with pytest.raises(ValueError, match="distinct"):
        ph.matched_response([np.full(10, 3.0)], np.arange(10))


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    iof = rng.uniform(0.002, 0.03, (48, 48)).astype(np.float32)
    lit = rng.random((48, 48)) > 0.2
    iof[~lit] = 0.0
    iof[:4] = np.nan  # no surface
    return iof, lit


def test_linear_exposure_without_noise_is_expose_with_a_linear_curve():
    iof, lit = _scene(np.random.default_rng(3))
    phot = ph.Photometry(gamma=1.0, psf_sigma_px=0.6, bias_dn=0.5, noise=False)
    lin = ph.expose_linear(iof, lit, phot, None)
    assert np.all(np.isnan(lin[:4])) and np.all(np.isfinite(lin[4:]))
    ref, _ = ph.expose(iof, lit, phot, None)
    ref = ref[4:]  # expose blurs light into the pixels without surface; linear keeps NaN
    got = np.clip(np.rint(lin[4:]), 0, 255)
    assert np.abs(got.astype(int) - ref.astype(int)).max() <= 1  # float32 rounding at .5
    assert np.mean(got == ref) > 0.99


def test_linear_exposure_noise_has_the_detector_variance_and_is_seeded():
    phot = ph.Photometry(gain=4000.0, bias_dn=0.0)  # flat field at 0.02 I/F: 80 DN
    iof, lit = np.full((256, 256), 0.02, np.float32), np.ones((256, 256), bool)
    a = ph.expose_linear(iof, lit, phot, np.random.default_rng(7))
    b = ph.expose_linear(iof, lit, phot, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    e_per_dn = phot.full_well_e / 255.0
    sd = np.sqrt(80.0 * e_per_dn + phot.read_noise_e**2) / e_per_dn  # shot + read, analytic
    assert abs(a.mean() - 80.0) < 0.01
    assert abs(a.std() / sd - 1.0) < 0.02

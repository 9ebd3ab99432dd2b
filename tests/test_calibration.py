"""perception.calibration: temperature scaling, reliability and precision-coverage."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.calibration import (
    apply_temperature,
    fit_temperature,
    precision_coverage,
    precision_coverage_png,
    reliability_curve,
    reliability_png,
    safe_class_ece,
)


@pytest.mark.parametrize("t0", [0.5, 1.0, 2.5])
def test_fit_temperature_recovers_the_generating_temperature(t0: float) -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 2.0, 200_000)
    y = (rng.random(z.size) < 1 / (1 + np.exp(-z / t0))).astype(np.uint8)
    p = 1 / (1 + np.exp(-z))  # the model's P, miscalibrated by t0
    assert fit_temperature(p, y) == pytest.approx(t0, rel=0.05)
    # after scaling the probabilities are the generating ones
    np.testing.assert_allclose(apply_temperature(p, t0), 1 / (1 + np.exp(-z / t0)), atol=1e-5)


def test_temperature_one_is_the_identity_and_bad_input_is_refused() -> None:
    p = np.linspace(0.01, 0.99, 50)
    np.testing.assert_allclose(apply_temperature(p, 1.0), p, atol=1e-6)
    with pytest.raises(ValueError, match="temperature"):
        apply_temperature(p, 0.0)
    with pytest.raises(ValueError, match="labelled"):
        fit_temperature(p, np.full(p.shape, 255, np.uint8))


def test_reliability_curve_is_the_binned_mean() -> None:
    rng = np.random.default_rng(1)
    p = rng.random(5000)
    y = (rng.random(5000) < p).astype(np.uint8)
    y[:100] = 255
    c = reliability_curve(p, y, bins=10)
    for b in range(10):
        sel = (np.minimum((p * 10).astype(int), 9) == b) & (y != 255)
        assert c["count"][b] == sel.sum()
        assert c["confidence"][b] == pytest.approx(p[sel].mean())
        assert c["safe_fraction"][b] == pytest.approx((y[sel] == 1).mean())
    assert safe_class_ece(p, y) < 0.03  # calibrated by construction
    # a constant 0.8 on labels that are safe 30 % of the time: a gap of 0.5
    assert safe_class_ece(np.full(1000, 0.8), (np.arange(1000) < 300).astype(np.uint8)) == (
        pytest.approx(0.5))  # fmt: skip


def test_precision_coverage_by_hand() -> None:
    score = np.array([0.9, 0.8, 0.7, 0.1, 0.95])
    label = np.array([1, 0, 1, 0, 255], np.uint8)  # the best-scored pixel has no label
    pc = precision_coverage(score, label)
    np.testing.assert_allclose(pc.coverage, [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(pc.precision, [1.0, 0.5, 2 / 3, 0.5])
    assert pc.area == pytest.approx((1.0 + 0.5 + 2 / 3 + 0.5) / 4)
    called = np.array([True, False, True, False, True])
    pc2 = precision_coverage(score, label, called)
    np.testing.assert_allclose(pc2.coverage, [0.25, 0.5])
    np.testing.assert_allclose(pc2.precision, [1.0, 1.0])
    assert pc2.max_coverage == 0.5 and np.isnan(pc2.precision_at(0.75))
    assert pc.precision_at(0.5) == pytest.approx(0.5)


def test_plots_are_written(tmp_path) -> None:
    rng = np.random.default_rng(2)
    p = rng.random(2000)
    y = (rng.random(2000) < p).astype(np.uint8)
    a = reliability_png({"raw": reliability_curve(p, y)}, tmp_path / "r.png", title="t")
    b = precision_coverage_png({"P": precision_coverage(p, y)}, tmp_path / "c.png", title="t")
    for path in (a, b):
        img = cv2.imread(str(path))
        assert img is not None and img.shape[1] == 640

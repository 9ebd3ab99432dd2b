"""Safety-map metrics (paper's "Metric Definitions") and uncertainty-quality metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.metrics import (
    SafetyCounts,
    auroc,
    error_detection_auroc,
    expected_calibration_error,
    pavpu,
    per_image_counts,
    per_image_metrics,
    safety_metrics,
    total_counts,
)

RATES = ("precision", "sensitivity", "accuracy", "miou", "screening_rate")

# One pixel of each kind (see comments); the hand-computed results are below.
LABEL = np.array([1, 1, 1, 0, 0, 0, 255, 1], dtype=np.uint8)
PRED = np.array([1, 1, 0, 1, 0, 0, 1, 1], dtype=bool)
SCREENED = np.array([0, 0, 0, 0, 0, 1, 0, 1], dtype=bool)
# 0, 1: true safe   2: false unsafe   3: false safe   4: true unsafe
# 5: screened true unsafe   6: ignored   7: safe predicted safe but screened -> false unsafe


def assert_same_metrics(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], float) and math.isnan(a[key]):
            assert math.isnan(b[key]), key
        else:
            assert a[key] == pytest.approx(b[key], abs=1e-12), key


# --------------------------------------------------------------------------- hand-computed


def test_hand_example_without_screening() -> None:
    m = safety_metrics(PRED, LABEL)
    assert (m["true_safe"], m["false_safe"], m["true_unsafe"], m["false_unsafe"]) == (3, 1, 2, 1)
    assert (m["labelled"], m["valid"], m["screened"]) == (7, 7, 0)
    assert m["precision"] == pytest.approx(3 / 4)
    assert m["sensitivity"] == pytest.approx(3 / 4)
    assert m["accuracy"] == pytest.approx(5 / 7)
    assert m["miou"] == pytest.approx(0.5 * (3 / (7 - 2) + 2 / (7 - 3)))
    assert m["screening_rate"] == 0.0


def test_hand_example_with_screening() -> None:
    m = safety_metrics(PRED, LABEL, SCREENED)
    # the screened safe pixel 7 becomes false unsafe; the screened unsafe pixel 5 is true unsafe
    assert (m["true_safe"], m["false_safe"], m["true_unsafe"], m["false_unsafe"]) == (2, 1, 2, 2)
    assert (m["screened_safe"], m["screened_unsafe"]) == (1, 1)
    # both screened pixels leave the valid set
    assert (m["labelled"], m["valid"], m["screened"]) == (7, 5, 2)
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["sensitivity"] == pytest.approx(2 / 4)
    # valid: TS = 2, FS = 1, TU_v = 1, FU_v = 1
    assert m["accuracy"] == pytest.approx(3 / 5)
    assert m["miou"] == pytest.approx(0.5 * (2 / (5 - 1) + 1 / (5 - 2)))
    assert m["screening_rate"] == pytest.approx(2 / 7)


def test_screened_pixel_is_unsafe_whatever_the_prediction() -> None:
    label = np.array([1, 1])
    m = safety_metrics(np.array([True, True]), label, np.array([False, True]))
    assert m["true_safe"] == 1 and m["false_unsafe"] == 1
    assert m["sensitivity"] == pytest.approx(0.5)
    assert m["accuracy"] == 1.0  # the only valid pixel is right
    assert m["precision"] == 1.0


def test_screening_a_wrong_pixel_raises_accuracy_and_precision() -> None:
    label = np.array([1, 0, 0, 1])
    pred = np.array([1, 1, 0, 1], dtype=bool)
    before = safety_metrics(pred, label)
    after = safety_metrics(pred, label, np.array([0, 1, 0, 0], dtype=bool))
    assert before["accuracy"] == pytest.approx(3 / 4) and after["accuracy"] == 1.0
    assert before["precision"] == pytest.approx(2 / 3) and after["precision"] == 1.0
    assert after["miou"] == 1.0
    assert after["sensitivity"] == before["sensitivity"] == 1.0


def test_batch_shapes_and_integer_predictions() -> None:
    m1 = safety_metrics(PRED, LABEL, SCREENED)
    with pytest.raises(ValueError, match="shape mismatch"):
        safety_metrics(PRED.reshape(2, 4), LABEL.reshape(2, 4), SCREENED)  # no broadcasting
    m2 = safety_metrics(
        PRED.reshape(2, 4).astype(np.int64), LABEL.reshape(2, 4), SCREENED.reshape(2, 4)
    )
    assert_same_metrics(m1, m2)


def test_per_image_metrics_use_the_same_counts() -> None:
    pred = np.stack([PRED, ~PRED])
    label = np.stack([LABEL, LABEL])
    screened = np.stack([SCREENED, np.zeros_like(SCREENED)])
    counts = per_image_counts(pred, label, screened)
    assert len(counts) == 2
    assert_same_metrics(
        per_image_metrics(pred, label, screened)[0], safety_metrics(PRED, LABEL, SCREENED)
    )
    assert_same_metrics(sum(counts).metrics(), safety_metrics(pred, label, screened))
    assert total_counts(counts) == sum(counts)
    assert total_counts([]) == SafetyCounts()


# --------------------------------------------------------------------------- edge cases


def test_all_ignored_gives_nan() -> None:
    label = np.full((3, 4), 255, dtype=np.uint8)
    pred = np.ones((3, 4), dtype=bool)
    m = safety_metrics(pred, label, np.zeros((3, 4), dtype=bool))
    for key in RATES:
        assert math.isnan(m[key]), key
    assert m["labelled"] == m["valid"] == m["screened"] == 0
    assert math.isnan(expected_calibration_error(np.full((3, 4), 0.7), label))
    assert math.isnan(error_detection_auroc(np.zeros((3, 4)), pred, label))
    assert math.isnan(pavpu(pred, np.zeros((3, 4)), label, 0.5))
    assert math.isnan(pavpu(pred, np.zeros((3, 4)), label, 0.5, patch_size=2))


def test_everything_screened() -> None:
    m = safety_metrics(PRED, LABEL, np.ones_like(SCREENED))
    assert m["valid"] == 0 and m["screening_rate"] == 1.0
    assert math.isnan(m["accuracy"]) and math.isnan(m["miou"]) and math.isnan(m["precision"])
    assert m["sensitivity"] == 0.0


def test_no_safe_predictions_and_no_safe_labels() -> None:
    m = safety_metrics(np.zeros(3, dtype=bool), np.array([0, 0, 0]))
    assert math.isnan(m["precision"]) and math.isnan(m["sensitivity"])
    assert m["accuracy"] == 1.0
    # only the unsafe IoU term is defined; the safe term (0/0) is dropped
    assert m["miou"] == 1.0


def test_perfect_predictions() -> None:
    rng = np.random.default_rng(0)
    label = rng.choice(np.array([0, 1, 255], dtype=np.uint8), size=(4, 32, 32))
    m = safety_metrics(label == 1, label)
    for key in ("precision", "sensitivity", "accuracy", "miou"):
        assert m[key] == 1.0, key
    assert m["false_safe"] == m["false_unsafe"] == 0


def test_all_wrong_predictions() -> None:
    label = np.array([0, 1, 0, 1])
    m = safety_metrics(label == 0, label)
    assert m["precision"] == m["sensitivity"] == m["accuracy"] == m["miou"] == 0.0


# --------------------------------------------------------------------------- properties

pixel = st.tuples(st.sampled_from([0, 1, 255]), st.booleans(), st.booleans())
images = st.lists(st.lists(pixel, max_size=25), max_size=6)


def _arrays(pixels: list[tuple[int, bool, bool]]) -> tuple[np.ndarray, ...]:
    label = np.array([p[0] for p in pixels], dtype=np.uint8)
    pred = np.array([p[1] for p in pixels], dtype=bool)
    scr = np.array([p[2] for p in pixels], dtype=bool)
    return pred, label, scr


@settings(max_examples=100, deadline=None)
@given(images)
def test_counts_add_up_over_images(imgs: list[list[tuple[int, bool, bool]]]) -> None:
    counts = [SafetyCounts.from_arrays(*_arrays(img)) for img in imgs]
    whole = SafetyCounts.from_arrays(*_arrays([p for img in imgs for p in img]))
    assert sum(counts, SafetyCounts()) == whole
    assert_same_metrics(sum(counts, SafetyCounts()).metrics(), whole.metrics())
    m = whole.metrics()
    assert m["valid"] + m["screened"] == m["labelled"]
    assert m["true_safe"] + m["false_safe"] + m["true_unsafe"] + m["false_unsafe"] == m["labelled"]
    for key in RATES:
        assert math.isnan(m[key]) or 0.0 <= m[key] <= 1.0


@settings(max_examples=50, deadline=None)
@given(st.lists(pixel, min_size=1, max_size=40), st.randoms(use_true_random=False))
def test_invariant_to_pixel_order(pixels: list[tuple[int, bool, bool]], rnd) -> None:
    shuffled = list(pixels)
    rnd.shuffle(shuffled)
    assert_same_metrics(safety_metrics(*_arrays(pixels)), safety_metrics(*_arrays(shuffled)))
    pred, label, _ = _arrays(pixels)
    entropy = np.array([hash(p) % 7 for p in pixels], dtype=float)
    perm = np.array(sorted(range(len(pixels)), key=lambda i: rnd.random()))
    a = error_detection_auroc(entropy, pred, label)
    b = error_detection_auroc(entropy[perm], pred[perm], label[perm])
    assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b)


def test_safety_counts_validation() -> None:
    with pytest.raises(ValueError, match="non-negative"):
        SafetyCounts(true_safe=-1)
    with pytest.raises(ValueError, match="screened"):
        SafetyCounts(false_unsafe=1, screened_safe=2)
    with pytest.raises(TypeError):
        SafetyCounts() + 1  # type: ignore[operator]


# --------------------------------------------------------------------------- AUROC


def test_auroc_hand_examples() -> None:
    label = np.array([1, 1, 1, 1])
    pred = np.array([1, 0, 1, 0], dtype=bool)  # pixels 1 and 3 are wrong
    assert error_detection_auroc(np.array([0.3, 0.4, 0.1, 0.2]), pred, label) == pytest.approx(
        3 / 4
    )
    # tie between a wrong (0.5) and a right (0.5) pixel counts one half
    assert error_detection_auroc(np.array([0.5, 0.5, 0.1, 0.9]), pred, label) == pytest.approx(
        (0.5 + 1 + 1 + 1) / 4
    )
    # constant entropy is uninformative
    assert error_detection_auroc(np.ones(4), pred, label) == pytest.approx(0.5)


def test_auroc_perfect_inverted_and_random() -> None:
    rng = np.random.default_rng(1)
    label = rng.integers(0, 2, size=20000)
    pred = rng.random(20000) < 0.5
    wrong = pred != (label == 1)
    perfect = np.where(wrong, 1.0, 0.0) + rng.random(20000) * 0.5
    assert error_detection_auroc(perfect, pred, label) == 1.0
    assert error_detection_auroc(-perfect, pred, label) == 0.0
    assert error_detection_auroc(rng.random(20000), pred, label) == pytest.approx(0.5, abs=0.02)


def test_auroc_ignores_unlabelled_and_needs_both_classes() -> None:
    pred = np.array([1, 0, 1], dtype=bool)
    assert error_detection_auroc(np.array([0.0, 1.0, 9.0]), pred, np.array([1, 1, 255])) == 1.0
    assert math.isnan(error_detection_auroc(np.zeros(3), pred, np.array([1, 0, 1])))  # all right


def brute_force_auroc(score: np.ndarray, label: np.ndarray) -> float:
    """Pairwise count over every (safe, unsafe) pair: 1 if the safe pixel scores higher, 1/2
    if tied; O(n^2) and independent of the rank formula."""
    pos = [float(s) for s, y in zip(score.ravel(), label.ravel(), strict=True) if y == 1]
    neg = [float(s) for s, y in zip(score.ravel(), label.ravel(), strict=True) if y == 0]
    if not pos or not neg:
        return math.nan
    wins = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a in pos for b in neg)
    return wins / (len(pos) * len(neg))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 4), st.sampled_from([0, 1, 255])), min_size=0, max_size=60)
)
def test_safe_auroc_equals_the_pairwise_count(pixels: list[tuple[int, int]]) -> None:
    # scores from a 5-value set, so ties between and within the classes are common
    score = np.array([s / 4 for s, _ in pixels], dtype=np.float32)
    label = np.array([y for _, y in pixels], dtype=np.uint8)
    got, want = auroc(score, label), brute_force_auroc(score, label)
    assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want, abs=1e-12)


def test_safe_auroc_random_arrays_with_ties() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        n = int(rng.integers(2, 300))
        score = rng.integers(0, 6, size=n).astype(float) * 0.1
        label = rng.choice(np.array([0, 1, 255], np.uint8), size=n, p=[0.4, 0.4, 0.2])
        got, want = (
            auroc(score.reshape(1, -1), label.reshape(1, -1)),
            brute_force_auroc(score, label),
        )
        assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want, abs=1e-12)


def test_safe_auroc_analytic_cases() -> None:
    label = np.array([[0, 1, 0, 1], [1, 255, 0, 0]], dtype=np.uint8)
    perfect = label.astype(float) + np.linspace(0, 0.5, 8).reshape(2, 4)
    perfect[label == 255] = -9.0  # an ignored pixel's score never matters
    assert auroc(perfect, label) == 1.0
    assert auroc(-perfect, label) == 0.0
    assert auroc(np.full(label.shape, 0.3), label) == 0.5
    # one safe pixel tied with one of three unsafe pixels, above the other two
    assert auroc(np.array([0.2, 0.5, 0.5, 0.1]), np.array([0, 1, 0, 0])) == pytest.approx(
        (0.5 + 1 + 1) / 3
    )
    # the safe label's AUROC of P is the unsafe label's AUROC of 1 - P
    rng = np.random.default_rng(0)
    p, y = rng.random(500), rng.integers(0, 2, 500)
    assert auroc(p, y) == pytest.approx(auroc(1 - p, 1 - y))


def test_safe_auroc_needs_both_classes_and_checks_input() -> None:
    assert math.isnan(auroc(np.array([0.1, 0.9]), np.array([1, 1])))
    assert math.isnan(auroc(np.array([0.1, 0.9]), np.array([0, 255])))
    assert math.isnan(auroc(np.zeros(0), np.zeros(0, np.uint8)))
    with pytest.raises(ValueError, match="shape mismatch"):
        auroc(np.zeros(3), np.zeros(2, np.uint8))
    with pytest.raises(ValueError, match="finite"):
        auroc(np.array([0.1, np.nan]), np.array([0, 1]))
    with pytest.raises(ValueError, match="label values"):
        auroc(np.array([0.1, 0.2]), np.array([0, 2]))


# --------------------------------------------------------------------------- ECE


def test_ece_hand_example() -> None:
    p = np.array([0.9, 0.9, 0.2, 0.6, 0.3])
    label = np.array([1, 0, 0, 0, 255])
    # bins: {0.9, 0.9} acc 0.5 -> 0.4 * 2; {0.8} acc 1 -> 0.2; {0.6} acc 0 -> 0.6
    assert expected_calibration_error(p, label, bins=10) == pytest.approx((2 * 0.4 + 0.2 + 0.6) / 4)
    assert expected_calibration_error(p, label, bins=1) == pytest.approx(
        abs(2 / 4 - (0.9 + 0.9 + 0.8 + 0.6) / 4)
    )


def test_ece_of_calibrated_probabilities_is_small() -> None:
    rng = np.random.default_rng(2)
    p = rng.random(200_000)
    label = (rng.random(200_000) < p).astype(np.uint8)
    assert expected_calibration_error(p, label) < 0.01
    # an overconfident model is not calibrated
    sharp = np.where(p >= 0.5, 1.0, 0.0)
    assert expected_calibration_error(sharp, label) > 0.2


def test_ece_perfect_confident() -> None:
    label = np.array([0, 1, 1, 0])
    assert expected_calibration_error(label.astype(float), label) == 0.0


# --------------------------------------------------------------------------- PAvPU


def test_pavpu_per_pixel_hand_example() -> None:
    pred = np.array([1, 1, 0, 0, 1], dtype=bool)
    label = np.array([1, 0, 0, 1, 255])
    entropy = np.array([0.1, 0.9, 0.2, 0.3, 0.0])
    # accurate+certain: 0, 2; inaccurate+uncertain: 1; inaccurate+certain: 3
    assert pavpu(pred, entropy, label, threshold=0.5) == pytest.approx(3 / 4)
    # threshold is inclusive for "certain", matching screening of pixels *above* it
    assert pavpu(pred, entropy, label, threshold=0.9) == pytest.approx(2 / 4)


def test_pavpu_patches_hand_example() -> None:
    label = np.array([[1, 1, 0, 0], [1, 255, 0, 0]])
    pred = np.array([[1, 0, 0, 0], [1, 1, 1, 1]], dtype=bool)
    entropy = np.array([[0.1, 0.2, 0.9, 0.9], [0.3, 5.0, 0.8, 0.6]])
    # left patch: acc 2/3, mean entropy over labelled 0.2 -> accurate & certain
    # right patch: acc 1/2 (>= 0.5 -> accurate), entropy 0.8 -> accurate & uncertain
    assert pavpu(pred, entropy, label, 0.5, patch_size=2) == pytest.approx(1 / 2)
    assert pavpu(pred, entropy, label, 0.5, patch_size=2, accuracy_threshold=0.6) == 1.0


def test_pavpu_edge_patches_and_patch_size_one() -> None:
    rng = np.random.default_rng(3)
    label = rng.choice(np.array([0, 1, 255]), size=(2, 5, 7))
    pred = rng.random((2, 5, 7)) < 0.5
    entropy = rng.random((2, 5, 7))
    # a patch larger than the image is one patch per image
    whole = pavpu(pred, entropy, label, 0.5, patch_size=10)
    assert whole in (0.0, 0.5, 1.0)
    # patch_size=1 is the per-pixel definition
    lab = label != 255
    correct = pred == (label == 1)
    certain = entropy <= 0.5
    expected = np.count_nonzero(lab & (correct == certain)) / np.count_nonzero(lab)
    assert pavpu(pred, entropy, label, 0.5) == pytest.approx(expected)
    assert 0.0 <= pavpu(pred, entropy, label, 0.5, patch_size=2) <= 1.0


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("pred", "label", "screened", "match"),
    [
        (np.ones(3, bool), np.ones(4, np.uint8), None, "shape mismatch"),
        (np.ones(3, bool), np.ones(3, np.uint8), np.ones(2, bool), "shape mismatch"),
        (np.ones(3, bool), np.array([0, 1, 2]), None, "label values"),
        (np.ones(3, bool), np.array([0.0, 1.0, 1.0]), None, "integer array"),
        (np.ones(3, bool), np.ones(3, bool), None, "integer array"),
        (np.array([0.2, 0.9, 0.5]), np.ones(3, np.uint8), None, "threshold probabilities"),
        (np.array([0, 1, 2]), np.ones(3, np.uint8), None, "0/1"),
        (np.ones(3, bool), np.ones(3, np.uint8), np.array([0.5, 0, 0]), "screened"),
    ],
)
def test_safety_metrics_bad_input(pred, label, screened, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        safety_metrics(pred, label, screened)


def test_other_metrics_bad_input() -> None:
    label = np.array([0, 1, 1])
    pred = np.array([0, 1, 0], dtype=bool)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        expected_calibration_error(np.array([0.1, 1.2, 0.5]), label)
    with pytest.raises(ValueError, match="finite"):
        expected_calibration_error(np.array([0.1, np.nan, 0.5]), label)
    with pytest.raises(ValueError, match="bins"):
        expected_calibration_error(np.array([0.1, 0.2, 0.5]), label, bins=0)
    with pytest.raises(ValueError, match="shape mismatch"):
        expected_calibration_error(np.array([0.1, 0.2]), label)
    with pytest.raises(ValueError, match="finite"):
        error_detection_auroc(np.array([0.1, np.inf, 0.5]), pred, label)
    with pytest.raises(ValueError, match="shape mismatch"):
        error_detection_auroc(np.array([0.1, 0.5]), pred, label)
    with pytest.raises(ValueError, match="patch_size"):
        pavpu(pred, np.zeros(3), label, 0.5, patch_size=0)
    with pytest.raises(ValueError, match="2 dimensions"):
        pavpu(pred, np.zeros(3), label, 0.5, patch_size=2)
    with pytest.raises(ValueError, match="accuracy_threshold"):
        pavpu(pred, np.zeros(3), label, 0.5, accuracy_threshold=1.5)
    with pytest.raises(ValueError, match="threshold"):
        pavpu(pred, np.zeros(3), label, math.nan)
    with pytest.raises(ValueError, match="batch axis"):
        per_image_counts(np.bool_(True), np.uint8(1))


def test_auroc_difference_interval_is_paired_over_frames() -> None:
    from perception.metrics import auroc, auroc_difference_interval

    rng = np.random.default_rng(0)
    frame = np.repeat(np.arange(12), 50)
    label = rng.integers(0, 2, frame.size).astype(np.uint8)
    noisy = rng.random(frame.size)
    # a score against itself: every resample's difference is exactly 0
    assert auroc_difference_interval(noisy, noisy, label, frame, n_boot=50) == (0.0, 0.0)
    # one frame: every resample is that frame, so the interval is the point difference
    one = np.zeros(frame.size, int)
    good = label + 0.5 * noisy
    d = auroc(good, label) - auroc(noisy, label)
    lo, hi = auroc_difference_interval(good, noisy, label, one, n_boot=20)
    assert lo == pytest.approx(d) and hi == pytest.approx(d)
    # a score that ranks every pixel right beats noise in every resample
    lo, hi = auroc_difference_interval(label.astype(float), noisy, label, frame, n_boot=200)
    assert 0.3 < lo <= hi <= 0.7
    with pytest.raises(ValueError):
        auroc_difference_interval(noisy, noisy[:-1], label, frame)

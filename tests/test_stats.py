"""Scene-clustered benchmark statistics (agents/stats.py) against independent references."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

import agents.stats as stats_mod
from agents.stats import (
    Interval,
    bootstrap_replicates,
    effective_sample_size,
    forest_plot,
    intraclass_correlation,
    paired_difference,
    scene_bootstrap_draws,
    scene_bootstrap_rate,
    scene_codes,
    wilson_interval,
)

Z95 = 1.959963984540054  # standard normal 97.5% quantile


def width(iv: Interval) -> float:
    return iv.hi - iv.lo


def clustered(n_scenes: int, size: int, p: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Perfectly clustered 0/1 outcomes: every episode of a scene has the scene's value."""
    rng = np.random.default_rng(seed)
    scene_value = (rng.random(n_scenes) < p).astype(float)
    scenes = np.repeat(np.arange(n_scenes), size)
    return scenes, scene_value[scenes]


# --------------------------------------------------------------------------- Wilson


def wilson_reference(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The score interval in its other algebraic form: (k + z^2/2 +- z sqrt(...)) / (n + z^2)."""
    centre = (k + z * z / 2) / (n + z * z)
    half = z / (n + z * z) * math.sqrt(k * (n - k) / n + z * z / 4)
    return max(0.0, centre - half), min(1.0, centre + half)


@pytest.mark.parametrize(
    ("k", "n", "published"),
    [(0, 10, (0.0, 0.2775)), (5, 10, (0.2366, 0.7634)), (10, 10, (0.7225, 1.0))],
)
def test_wilson_known_values(k: int, n: int, published: tuple[float, float]) -> None:
    lo, hi = wilson_interval(k, n)
    assert (lo, hi) == pytest.approx(published, abs=1e-4)
    assert (lo, hi) == pytest.approx(wilson_reference(k, n), abs=1e-12)


def test_wilson_bounds_exact_at_extremes() -> None:
    assert wilson_interval(0, 7)[0] == 0.0
    assert wilson_interval(7, 7)[1] == 1.0
    lo, hi = wilson_interval(0, 0)
    assert math.isnan(lo) and math.isnan(hi)


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 2000),
    frac=st.floats(0.0, 1.0),
    conf=st.floats(0.5, 0.999),
)
def test_wilson_matches_scipy(n: int, frac: float, conf: float) -> None:
    k = min(n, int(round(frac * n)))
    ref = binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
    assert wilson_interval(k, n, conf) == pytest.approx((ref.low, ref.high), abs=1e-9)


@pytest.mark.parametrize(
    ("k", "n", "conf"),
    [
        (11, 10, 0.95),
        (-1, 10, 0.95),
        (0, -1, 0.95),
        (2.5, 10, 0.95),
        (3, 10, 0.0),
        (3, 10, 1.0),
        (3, 10, 1.5),
    ],
)
def test_wilson_rejects_bad_input(k: float, n: int, conf: float) -> None:
    with pytest.raises(ValueError):
        wilson_interval(k, n, conf)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- bootstrap


def test_one_episode_per_scene_is_the_iid_bootstrap() -> None:
    rng = np.random.default_rng(1)
    n = 2000
    y = (rng.random(n) < 0.3).astype(float)
    iv = scene_bootstrap_rate(np.arange(n), y, n_boot=4000, seed=3)
    p = y.mean()
    assert iv.estimate == pytest.approx(p)
    normal_width = 2 * Z95 * math.sqrt(p * (1 - p) / n)
    assert width(iv) == pytest.approx(normal_width, rel=0.06)
    # An ordinary iid bootstrap over episodes with an unrelated generator.
    idx = np.random.default_rng(12345).integers(0, n, size=(4000, n))
    lo, hi = np.quantile(y[idx].mean(axis=1), [0.025, 0.975])
    sd = math.sqrt(p * (1 - p) / n)
    assert iv.lo == pytest.approx(lo, abs=0.3 * sd)
    assert iv.hi == pytest.approx(hi, abs=0.3 * sd)


def slow_reference_replicates(scenes: list, y: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """Loop over replicates: pool every episode of every drawn scene, take the mean."""
    labels = sorted(set(scenes))  # the documented order that draws index
    episodes: dict = {label: [] for label in labels}
    for e, s in enumerate(scenes):
        episodes[s].append(e)
    reps = []
    for row in draws:
        total, count = 0.0, 0
        for j in row:
            for e in episodes[labels[j]]:
                total += y[e]
                count += 1
        reps.append(total / count)
    return np.array(reps)


@pytest.fixture
def uneven() -> tuple[list, np.ndarray]:
    """15 string-labelled scenes of 1..12 episodes in shuffled order, real-valued outcomes."""
    rng = np.random.default_rng(5)
    sizes = rng.integers(1, 13, size=15)
    scenes = [f"scene-{i:02d}" for i, m in enumerate(sizes) for _ in range(m)]
    order = rng.permutation(len(scenes))
    scenes = [scenes[i] for i in order]
    level = {s: rng.normal() for s in sorted(set(scenes))}  # sorted: sets follow the hash seed
    y = np.array([level[s] + 0.5 * rng.normal() for s in scenes])
    return scenes, y


@pytest.mark.parametrize("conf", [0.95, 0.8])
def test_fast_bootstrap_matches_slow_reference(
    uneven: tuple[list, np.ndarray], conf: float
) -> None:
    scenes, y = uneven
    draws = scene_bootstrap_draws(scenes, 400, seed=7)
    assert draws.shape == (400, 15)
    ref = slow_reference_replicates(scenes, y, draws)
    np.testing.assert_allclose(bootstrap_replicates(scenes, y, draws), ref, rtol=1e-12, atol=1e-12)
    iv = scene_bootstrap_rate(scenes, y, n_boot=400, conf=conf, seed=7)
    lo, hi = np.quantile(ref, [(1 - conf) / 2, (1 + conf) / 2])
    assert iv.estimate == pytest.approx(float(np.mean(y)), rel=1e-12)
    assert (iv.lo, iv.hi) == pytest.approx((lo, hi), rel=1e-12)


def test_chunking_does_not_change_replicates(
    uneven: tuple[list, np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    scenes, y = uneven
    whole = scene_bootstrap_rate(scenes, y, n_boot=300, seed=2)
    monkeypatch.setattr(stats_mod, "_CHUNK_ELEMENTS", 40)  # a few replicates per chunk
    assert scene_bootstrap_rate(scenes, y, n_boot=300, seed=2) == whole


def test_draws_resample_scenes_uniformly() -> None:
    draws = scene_bootstrap_draws(list(range(15)), 4000, seed=0)
    assert draws.min() >= 0 and draws.max() <= 14
    counts = np.stack([np.bincount(row, minlength=15) for row in draws])
    assert counts.sum(axis=1).tolist() == [15] * 4000
    np.testing.assert_allclose(counts.mean(axis=0), 1.0, atol=0.06)
    # multinomial(15, 1/15) variance of a scene's count: 15 * (1/15) * (14/15)
    np.testing.assert_allclose(counts.var(axis=0), 14 / 15, rtol=0.12)


def test_perfectly_clustered_interval_is_the_scene_mean_bootstrap() -> None:
    k, m = 200, 10
    scenes, y = clustered(k, m, 0.5, seed=11)
    iv = scene_bootstrap_rate(scenes, y, n_boot=4000, seed=0)
    p = y.mean()
    # Equal sizes: the rate is the mean of k iid scene values.
    assert width(iv) == pytest.approx(2 * Z95 * math.sqrt(p * (1 - p) / k), rel=0.1)
    wl, wh = wilson_interval(int(y.sum()), y.size)
    assert width(iv) > 2.5 * (wh - wl)  # sqrt(m) ~ 3.2 times wider than the naive interval
    assert intraclass_correlation(scenes, y) == pytest.approx(1.0, abs=1e-12)
    assert effective_sample_size(scenes, y) == pytest.approx(k, rel=1e-12)


def test_clustered_unequal_sizes_is_the_weighted_scene_mean_bootstrap() -> None:
    rng = np.random.default_rng(8)
    k = 150
    sizes = rng.integers(2, 20, size=k)
    value = (rng.random(k) < 0.4).astype(float)
    scenes = np.repeat(np.arange(k), sizes)
    y = value[scenes]
    iv = scene_bootstrap_rate(scenes, y, n_boot=4000, seed=0)
    # Reference: resample scene means, weight each by its size (unrelated generator).
    idx = np.random.default_rng(999).integers(0, k, size=(4000, k))
    reps = (value[idx] * sizes[idx]).sum(axis=1) / sizes[idx].sum(axis=1)
    lo, hi = np.quantile(reps, [0.025, 0.975])
    sd = reps.std()
    assert iv.lo == pytest.approx(lo, abs=0.3 * sd)
    assert iv.hi == pytest.approx(hi, abs=0.3 * sd)
    assert intraclass_correlation(scenes, y) == pytest.approx(1.0, abs=1e-12)
    n = sizes.sum()
    assert effective_sample_size(scenes, y) == pytest.approx(n * n / np.sum(sizes**2), rel=1e-12)


def test_independent_outcomes_have_no_design_effect() -> None:
    rng = np.random.default_rng(21)
    k, m = 500, 40
    scenes = np.repeat(np.arange(k), m)
    y = (rng.random(k * m) < 0.3).astype(float)
    icc = intraclass_correlation(scenes, y)
    assert abs(icc) < 0.01
    ess = effective_sample_size(scenes, y)
    assert 0.8 * y.size < ess <= y.size
    iv = scene_bootstrap_rate(scenes, y, n_boot=2000, seed=4)
    wl, wh = wilson_interval(int(y.sum()), y.size)
    assert width(iv) == pytest.approx(wh - wl, rel=0.1)


def test_single_scene_collapses() -> None:
    y = [0.1, 0.2, 0.7, 0.3]
    iv = scene_bootstrap_rate(["only"] * 4, y)
    assert iv == Interval(float(np.mean(y)), float(np.mean(y)), float(np.mean(y)))


def test_seed_determinism() -> None:
    scenes, y = clustered(30, 5, 0.5, seed=3)
    y = y.copy()
    y[::7] = 1 - y[::7]
    a = scene_bootstrap_rate(scenes, y, n_boot=500, seed=9)
    assert scene_bootstrap_rate(scenes, y, n_boot=500, seed=9) == a
    assert scene_bootstrap_rate(scenes, y, n_boot=500, seed=10) != a
    d = scene_bootstrap_draws(scenes, 50, seed=1)
    np.testing.assert_array_equal(d, scene_bootstrap_draws(scenes, 50, seed=1))
    # The draws depend only on the number of distinct scenes.
    np.testing.assert_array_equal(
        scene_bootstrap_draws(["c", "a", "b"], 20, 4), scene_bootstrap_draws([7, 8, 9], 20, 4)
    )


def test_scene_codes_sorted_labels() -> None:
    codes, labels = scene_codes(["b", "a", "c", "a"])
    assert labels == ["a", "b", "c"]
    assert codes.tolist() == [1, 0, 2, 0]
    codes, labels = scene_codes(np.array([30, 10, 30]))
    assert labels == [10, 30] and codes.tolist() == [1, 0, 1]
    codes, labels = scene_codes([(1, "x"), (0, "y"), (1, "x")])
    assert labels == [(0, "y"), (1, "x")] and codes.tolist() == [1, 0, 1]
    codes, labels = scene_codes([2, "a", 2])  # unsortable: order of first appearance
    assert labels == [2, "a"] and codes.tolist() == [0, 1, 0]


@pytest.mark.parametrize(
    ("scenes", "y", "match"),
    [
        ([0, 1, 2], [1.0, float("nan"), 0.0], "NaN"),
        ([0, 1, 2], [1.0, float("inf"), 0.0], "infinite"),
        ([0, 1, 2], [1.0, 0.0], "2 values"),
        ([], [], "empty"),
        ([0, 1], [[1.0, 0.0]], "one-dimensional"),
        ([0.0, float("nan")], [1.0, 0.0], "NaN labels"),
    ],
)
def test_bootstrap_rejects_bad_input(scenes: list, y: list, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        scene_bootstrap_rate(scenes, y, n_boot=10)


@pytest.mark.parametrize(("n_boot", "conf"), [(0, 0.95), (-5, 0.95), (10, 0.0), (10, 1.2)])
def test_bootstrap_rejects_bad_settings(n_boot: int, conf: float) -> None:
    with pytest.raises(ValueError):
        scene_bootstrap_rate([0, 1, 1], [1, 0, 1], n_boot=n_boot, conf=conf)


def test_replicates_reject_mismatched_draws() -> None:
    with pytest.raises(ValueError, match="shape"):
        bootstrap_replicates([0, 1, 2], [1, 0, 1], np.zeros((5, 2), dtype=int))
    with pytest.raises(ValueError, match="indices"):
        bootstrap_replicates([0, 1, 2], [1, 0, 1], np.full((5, 3), 3))


@settings(max_examples=40, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 6), min_size=1, max_size=12),
    data=st.data(),
)
def test_bootstrap_properties(sizes: list[int], data: st.DataObject) -> None:
    scenes = np.repeat(np.arange(len(sizes)), sizes)
    y = np.array(
        data.draw(st.lists(st.sampled_from([0.0, 1.0]), min_size=len(scenes), max_size=len(scenes)))
    )
    iv = scene_bootstrap_rate(scenes, y, n_boot=200, seed=1)
    assert 0.0 <= iv.lo <= iv.hi <= 1.0
    # Episode order does not matter (0/1 sums are exact).
    perm = np.random.default_rng(0).permutation(len(scenes))
    assert scene_bootstrap_rate(scenes[perm], y[perm], n_boot=200, seed=1) == iv
    icc = intraclass_correlation(scenes, y)
    assert math.isnan(icc) or icc <= 1.0 + 1e-12
    assert 0.0 < effective_sample_size(scenes, y) <= len(y) + 1e-9


# --------------------------------------------------------------------------- ICC / ESS


def test_icc_hand_worked_example() -> None:
    groups = {"A": [1.0, 2.0, 3.0], "B": [4.0, 6.0], "C": [5.0, 5.0, 5.0, 9.0]}
    scenes = ["C", "A", "B", "C", "A", "C", "B", "A", "C"]
    pools = {g: list(v) for g, v in groups.items()}
    y = [pools[s].pop() for s in scenes]
    # One-way ANOVA by hand.
    n = len(y)
    k = len(groups)
    grand = sum(y) / n
    ssb = 0.0
    ssw = 0.0
    for values in groups.values():
        mean = sum(values) / len(values)
        ssb += len(values) * (mean - grand) ** 2
        for v in values:
            ssw += (v - mean) ** 2
    msb = ssb / (k - 1)
    msw = ssw / (n - k)
    m0 = (n - sum(len(v) ** 2 for v in groups.values()) / n) / (k - 1)
    expected = (msb - msw) / (msb + (m0 - 1) * msw)
    icc = intraclass_correlation(scenes, y)
    assert icc == pytest.approx(expected, rel=1e-12)
    assert icc == pytest.approx(309 / 517, rel=1e-12)  # worked with fractions on paper
    m_bar = 29 / 9  # (9 + 4 + 16) / 9
    assert effective_sample_size(scenes, y) == pytest.approx(9 / (1 + (m_bar - 1) * 309 / 517))


def test_icc_undefined_cases() -> None:
    assert math.isnan(intraclass_correlation([0, 0, 0], [1, 0, 1]))  # one scene
    assert math.isnan(intraclass_correlation([0, 1, 2], [1, 0, 1]))  # no within-scene df
    assert math.isnan(intraclass_correlation([0, 0, 1, 1], [1, 1, 1, 1]))  # zero variance
    assert effective_sample_size([0, 1, 2], [1, 0, 1]) == 3.0
    assert effective_sample_size([0, 0, 1, 1], [1, 1, 1, 1]) == 4.0


def test_negative_icc_is_clipped_for_ess() -> None:
    scenes = np.repeat(np.arange(10), 2)
    y = np.tile([0.0, 1.0], 10)  # every scene has the same mean: MSB = 0
    assert intraclass_correlation(scenes, y) < 0
    assert effective_sample_size(scenes, y) == 20.0


# --------------------------------------------------------------------------- paired difference


def test_identical_agents_give_exact_zero() -> None:
    scenes, y = clustered(40, 6, 0.5, seed=2)
    assert paired_difference(scenes, y, y, n_boot=500) == Interval(0.0, 0.0, 0.0)


def test_constant_shift_gives_degenerate_interval() -> None:
    rng = np.random.default_rng(3)
    scenes = np.repeat(np.arange(25), rng.integers(1, 9, size=25))
    y_a = (rng.random(scenes.size) < 0.5).astype(float)
    iv = paired_difference(scenes, y_a, y_a + 0.25, n_boot=500)
    assert iv == Interval(-0.25, -0.25, -0.25)


def test_pairing_narrows_the_interval_for_correlated_agents() -> None:
    rng = np.random.default_rng(17)
    k, m = 100, 10
    scenes = np.repeat(np.arange(k), m)
    difficulty = rng.uniform(0.1, 0.85, size=k)[scenes]
    u = rng.random(k * m)  # shared luck: the agents are positively correlated
    y_a = (u < difficulty + 0.05).astype(float)
    y_b = (u < difficulty).astype(float)
    a = scene_bootstrap_rate(scenes, y_a, n_boot=2000)
    b = scene_bootstrap_rate(scenes, y_b, n_boot=2000)
    d = paired_difference(scenes, y_a, y_b, n_boot=2000)
    assert d.estimate == pytest.approx(a.estimate - b.estimate, abs=1e-12)
    unpaired = math.hypot(width(a), width(b))
    assert width(d) < 0.5 * unpaired
    assert d.lo > 0  # a is truly better on every scene


def test_paired_uses_the_same_replicates_as_the_rates(uneven: tuple[list, np.ndarray]) -> None:
    scenes, y_a = uneven
    y_b = y_a + np.random.default_rng(0).normal(size=y_a.size)
    draws = scene_bootstrap_draws(scenes, 300, seed=5)
    diff = bootstrap_replicates(scenes, y_a, draws) - bootstrap_replicates(scenes, y_b, draws)
    iv = paired_difference(scenes, y_a, y_b, n_boot=300, seed=5)
    lo, hi = np.quantile(diff, [0.025, 0.975])
    assert (iv.lo, iv.hi) == pytest.approx((lo, hi), rel=1e-9, abs=1e-12)


def test_paired_rejects_mismatched_agents() -> None:
    with pytest.raises(ValueError, match="y_b"):
        paired_difference([0, 1, 2], [1, 0, 1], [1, 0])
    with pytest.raises(ValueError, match="y_a"):
        paired_difference([0, 1, 2], [1, float("nan"), 1], [1, 0, 1])


def test_interval_to_dict() -> None:
    iv = Interval(np.float64(0.5), 0.25, 0.75)
    d = iv.to_dict()
    assert d == {"estimate": 0.5, "lo": 0.25, "hi": 0.75}
    assert all(type(v) is float for v in d.values())


# --------------------------------------------------------------------------- forest plot


def test_forest_plot_writes_a_png(tmp_path) -> None:
    rows = [
        ("greedy vs nadir", Interval(0.05, 0.02, 0.08)),
        ("random vs nadir", Interval(-0.05, -0.09, -0.01)),
        ("oracle vs greedy", Interval(0.01, -0.02, 0.04)),
        ("no data", Interval(math.nan, math.nan, math.nan)),
    ]
    out = tmp_path / "plots" / "forest.png"
    got = forest_plot(rows, out, title="Safe-landing rate vs nadir")
    assert got == out
    img = cv2.imread(str(out))
    assert img is not None
    assert img.shape == (100 + 36 * len(rows), 900, 3)
    assert (img[0, 0] == 255).all()  # white background
    b, g, r = (img[..., i].astype(int) for i in range(3))
    assert ((g > 120) & (r < 80) & (b < 80)).sum() > 50  # a green bar
    assert ((r > 170) & (g < 80) & (b < 80)).sum() > 50  # a red bar
    assert list(out.parent.iterdir()) == [out]  # written atomically, no temporary left


def test_forest_plot_grey_when_interval_spans_zero(tmp_path) -> None:
    out = forest_plot([("a", Interval(0.0, -0.1, 0.1))], tmp_path / "f.png", title="t")
    img = cv2.imread(str(out)).astype(int)
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    assert not ((g > 120) & (r < 80) & (b < 80)).any()
    assert not ((r > 170) & (g < 80) & (b < 80)).any()
    assert img.shape == (136, 900, 3)

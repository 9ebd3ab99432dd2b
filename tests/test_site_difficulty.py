"""scripts/site_difficulty.py's paired comparison: two sets from the same terrain seeds.

``_paired`` resamples the scenes of both sets together. Checked here against a brute-force
pair count of the AUROC, on a set paired with itself, on a consistent gain hidden under large
differences between scenes, and on sets that do not share their scenes.
"""

from __future__ import annotations

import numpy as np
import pytest
from _scripts import load_script


def _module():
    return load_script("site_difficulty")


def _brute_auroc(p: np.ndarray, lab: np.ndarray) -> float:
    """P(p of a safe pixel > p of an unsafe one), ties counting a half, over every pair."""
    pos, neg = p[lab == 1], p[lab == 0]
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(wins / (pos.size * neg.size))


def _set(rng: np.random.Generator, scene_shift: np.ndarray, gain: float) -> dict:
    """40 pixels a scene; the score separates the labels by 1 + ``gain``, shifted per scene
    (a scene-wide offset both sets share), and a 1/4 ceiling that ranks them perfectly."""
    seeds = np.repeat(1000 + np.arange(scene_shift.size), 40)
    lab = rng.integers(0, 2, seeds.size)
    p = (1.0 + gain) * lab + rng.normal(0, 1, seeds.size)
    p += np.repeat(scene_shift, 40) * lab  # easy and hard scenes
    return {"p": p, "lab": lab, "c4": lab.astype(float), "scene_seed": seeds}


def test_a_set_paired_with_itself_differs_by_exactly_zero() -> None:
    mod = _module()
    d = _set(np.random.default_rng(0), np.linspace(-1, 1, 12), 0.0)
    out = mod._paired(d, d, 200)
    assert out["d_auroc"] == 0.0 and out["d_share"] == 0.0
    assert out["d_auroc_ci"] == [0.0, 0.0] and out["d_share_ci"] == [0.0, 0.0]


def test_the_difference_is_the_brute_force_auroc_difference() -> None:
    mod = _module()
    rng = np.random.default_rng(1)
    shift = rng.normal(0, 1.0, 10)
    base, other = _set(rng, shift, 0.0), _set(rng, shift, 0.3)
    out = mod._paired(base, other, 0)
    want = _brute_auroc(other["p"], other["lab"]) - _brute_auroc(base["p"], base["lab"])
    assert out["d_auroc"] == pytest.approx(want, abs=1e-12)
    # the ceiling ranks perfectly, so the share is (AUROC - 0.5) / 0.5
    assert out["d_share"] == pytest.approx(2 * want, abs=1e-12)
    assert "d_auroc_ci" not in out  # no resamples, no interval


def test_a_consistent_gain_under_large_scene_effects_is_found() -> None:
    mod = _module()
    rng = np.random.default_rng(2)
    shift = rng.normal(0, 2.0, 30)  # scenes differ far more than the sets do
    base = _set(rng, shift, 0.0)
    other = dict(base, p=base["p"] + 0.4 * base["lab"])  # every scene a little better
    out = mod._paired(base, other, 300)
    lo, hi = out["d_auroc_ci"]
    assert 0.0 < lo <= out["d_auroc"] <= hi
    # resampled on their own, the two sets' AUROCs overlap: the pairing is what shows it
    rows = {k: np.flatnonzero(base["scene_seed"] == k) for k in np.unique(base["scene_seed"])}
    keys = sorted(rows)
    boot = np.random.default_rng(3)
    spans = []
    for d in (base, other):
        a = []
        for _ in range(300):
            idx = np.concatenate([rows[keys[j]] for j in boot.choice(len(keys), len(keys))])
            a.append(_brute_auroc(d["p"][idx], d["lab"][idx]))
        spans.append(np.percentile(a, [2.5, 97.5]))
    assert spans[1][0] < spans[0][1]


def test_sets_from_other_terrain_are_refused() -> None:
    mod = _module()
    rng = np.random.default_rng(4)
    base = _set(rng, np.zeros(4), 0.0)
    other = dict(base, scene_seed=base["scene_seed"] + 1)
    with pytest.raises(SystemExit, match="same terrain seeds"):
        mod._paired(base, other, 10)

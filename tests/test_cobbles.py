"""The cobble pavement of hd_gym.terrain: its domes against a brute-force Voronoi, a worked
two-centre case, and that switching it on changes nothing but the ground outside the ponds."""

from __future__ import annotations

import numpy as np
import pytest

from hd_gym.terrain import cobble_field, cobble_heights, generate_layers


def _brute_force(centres, tops, xs, ys, size):
    """Each point's own centre and its distance to the nearest bisector with *every* other
    centre, by loops: the Voronoi cell's edge without a search structure."""
    out = np.zeros((ys.size, xs.size))
    for a, y in enumerate(ys):
        for b, x in enumerate(xs):
            d = np.sum((centres - (x, y)) ** 2, axis=1)
            i = int(np.argmin(d))
            e = min(
                (d[j] - d[i]) / (2.0 * np.linalg.norm(centres[j] - centres[i]))
                for j in range(len(centres))
                if j != i
            )
            s = min(e / (0.5 * size), 1.0)
            out[a, b] = tops[i] * s * (2.0 - s)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_domes_match_a_brute_force_voronoi(seed: int) -> None:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.5, 1.5, (120, 2))
    tops = rng.uniform(0.01, 0.05, 120)
    xs, ys = np.linspace(0, 1, 31), np.linspace(0, 1, 23)
    fast = cobble_heights(centres, tops, xs, ys, 0.25)
    np.testing.assert_allclose(fast, _brute_force(centres, tops, xs, ys, 0.25), atol=1e-15)


def test_two_centres_worked_by_hand() -> None:
    """Centres at (0, 0) and (1, 0), size 1: the edge is x = 0.5, so a point at x < 0.5 is
    e = 0.5 - x from it, s = 2 e, and the height tops[0] * s (2 - s)."""
    centres = np.array([[0.0, 0.0], [1.0, 0.0]])
    tops = np.array([0.04, 0.02])
    xs = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    got = cobble_heights(centres, tops, xs, np.array([0.0, 3.0]), 1.0)
    s = np.array([1.0, 0.5, 0.0, 0.5, 1.0])
    want = np.where(xs <= 0.5, 0.04, 0.02) * s * (2.0 - s)
    np.testing.assert_allclose(got[0], want, atol=1e-15)
    np.testing.assert_allclose(got[1], want, atol=1e-15)  # the edge is a line: y does not matter


def test_field_is_bounded_zero_on_edges_and_seeded() -> None:
    shape, res = (64, 64), 0.05
    a, n = cobble_field(np.random.default_rng(5), shape, res, 0.0, 0.0, 0.25, 0.03, 0.3)
    b, _ = cobble_field(np.random.default_rng(5), shape, res, 0.0, 0.0, 0.25, 0.03, 0.3)
    c, _ = cobble_field(np.random.default_rng(6), shape, res, 0.0, 0.0, 0.25, 0.03, 0.3)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # one centre per 0.25 m square on average over the grid and its 0.5 m margin
    area = (63 * res + 1.0) ** 2
    assert abs(n - area / 0.0625) < 5 * np.sqrt(area / 0.0625)
    assert (a >= 0).all() and a.max() > 0.02
    # a crevice is never far: every 0.25 m square window holds a low cell
    low = a < 0.3 * a.max()
    assert all(low[i : i + 5, j : j + 5].any() for i in range(0, 60, 5) for j in range(0, 60, 5))


def test_cobbles_change_only_the_ground_outside_the_ponds() -> None:
    """Off (the presets), the DEM is the one of before; on, the regolith, craters and ponds
    are unchanged, the albedo wherever the same boulder (or the fines) shows, the ground rises
    by at most the tallest dome, nowhere inside a full pond, and the boulders keep their
    count."""
    plain = generate_layers("nightingale", 4, extent_m=12.8)
    off = generate_layers("nightingale", 4, extent_m=12.8, cobble_relief_m=0.0)
    on = generate_layers("nightingale", 4, extent_m=12.8, cobble_relief_m=0.03)
    assert np.array_equal(plain.dem.elevation, off.dem.elevation)
    assert "n_cobbles" not in plain.dem.meta and on.dem.meta["n_cobbles"] > 1000
    for name in ("regolith", "craters", "pond", "tilt"):
        assert np.array_equal(getattr(plain, name), getattr(on, name)), name
    same = plain.label == on.label
    assert same.mean() > 0.9
    assert np.array_equal(plain.albedo[same], on.albedo[same])
    assert plain.dem.meta["n_boulders"] == on.dem.meta["n_boulders"]
    rise = on.ground - plain.ground
    assert not plain.cobbles.any()
    np.testing.assert_allclose(on.ground, on.regolith + on.craters + on.cobbles, atol=1e-12)
    assert rise.min() >= 0 and rise.max() <= 0.03 * np.exp(6 * 0.3)
    assert (rise[plain.pond >= 1.0] == 0).all()
    assert (rise[plain.pond == 0.0] > 0).mean() > 0.5


@pytest.mark.parametrize(
    "field,value", [("cobble_relief_m", -0.01), ("cobble_size_m", 0.0), ("cobble_relief_sigma", -1)]
)
def test_bad_cobble_settings_are_refused(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        generate_layers("nightingale", 4, extent_m=12.8, **{field: value})

"""ALHAT thresholds at their boundaries, on DEMs whose answer follows from the definition.

The expectations here are derived by hand from the definition in the ``hd_gym.hazard``
docstring (pads on the circle of radius R at ``theta + k 90 deg``, bilinear pad heights,
optional max filter over the pad disk, resting tripods, roughness = largest perpendicular
height above the plane of a cell within R), not from the module's geometry tables:

* a plane of slope ``alpha``: every tripod is the plane itself, so slope = ``alpha`` and
  roughness = 0 on every valid cell; cells are valid exactly ``margin`` cells away from the
  border, ``margin`` = the farthest cell a pad's bilinear sample (plus pad disk) touches.
* a flat DEM with one cell raised by ``h``: in an orientation where no pad's sample touches
  the raised cell (or, with ``pad_diameter > 0``, the pad-disk-dilated bump), the four pads
  are at 0, the resting plane is ``z = 0`` and the roughness is exactly ``h`` if the cell's
  footprint (centres within R, inclusive) holds the bump; a pad resting on the bump lifts
  the plane towards it and leaves at most ``~0.45 h`` (derived in the tests below); outside
  the footprint the roughness is that of flat cells under a plane tilted by one pad, at
  most ``h (sqrt(2) - 1) / 2``.
* on a plane tilted by ``alpha``, a bump raised vertically by ``h`` stands ``h cos(alpha)``
  above it (perpendicular distance), which is what is compared with the threshold.

Thresholds are the defaults (30 deg, 3.5 cm) and the values are 0.5 deg / 2 mm either side:
far outside float32 rounding, but a 25 deg / 35 deg or 3 cm / 5 cm threshold would fail.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hd_gym.hazard import alhat, alhat_numpy, alhat_reference

RES = 0.05
SLOPE_MAX = 30.0  # degrees, the ALHAT default
ROUGH_MAX = 0.035  # metres, the ALHAT default


# ------------------------------------------------------------------------------ helpers


def tilted_plane(n: int, alpha_deg: float, azimuth_deg: float) -> np.ndarray:
    """``z`` of a plane of slope ``alpha`` rising towards ``azimuth`` (from +x towards +y)."""
    y, x = np.mgrid[0:n, 0:n] * RES
    a = math.radians(azimuth_deg)
    return math.tan(math.radians(alpha_deg)) * (x * math.cos(a) + y * math.sin(a))


def interior(n: int, margin: int) -> np.ndarray:
    """Cells at least ``margin`` cells from every border."""
    m = np.zeros((n, n), bool)
    m[margin : n - margin, margin : n - margin] = True
    return m


def offsets_from(n: int, si: int, sj: int) -> tuple[np.ndarray, np.ndarray]:
    """``(di, dj)``: offset of the bump cell ``(si, sj)`` from every lander centre."""
    ii, jj = np.mgrid[0:n, 0:n]
    return si - ii, sj - jj


def pads_clear_of_bump(
    di: int, dj: int, radius_cells: float, pad_radius_cells: float, theta_deg: float
) -> bool:
    """No pad of orientation ``theta`` samples a cell of the (dilated) bump at ``(di, dj)``.

    A bilinear sample at ``(fi, fj)`` touches cell ``(a, b)`` iff ``|fi - a| < 1`` and
    ``|fj - b| < 1`` (non-zero weight); with a pad disk the bump occupies every cell whose
    centre is within ``pad_radius_cells`` of ``(di, dj)``.
    """
    r = math.ceil(pad_radius_cells)
    bump = [
        (di + a, dj + b)
        for a in range(-r, r + 1)
        for b in range(-r, r + 1)
        if a * a + b * b <= pad_radius_cells**2 + 1e-9
    ]
    for k in range(4):
        ang = math.radians(theta_deg + 90.0 * k)
        fi, fj = radius_cells * math.sin(ang), radius_cells * math.cos(ang)
        # a 1e-9 slack: a pad exactly on a cell line does not touch the next cell
        if any(abs(fi - a) < 1 - 1e-9 and abs(fj - b) < 1 - 1e-9 for a, b in bump):
            return False
    return True


# ------------------------------------------------------------------------- slope boundary

AZIMUTHS = [0.0, 30.0, 45.0, 117.0, 200.0, 315.0]


@pytest.mark.parametrize("azimuth", AZIMUTHS)
@pytest.mark.parametrize(("alpha", "steep"), [(SLOPE_MAX - 0.5, False), (SLOPE_MAX + 0.5, True)])
def test_plane_just_below_30_deg_is_safe_just_above_is_not(
    alpha: float, steep: bool, azimuth: float
) -> None:
    n = 36
    h = alhat(tilted_plane(n, alpha, azimuth), RES)
    # R = 3.5 cells: the axis pads at +-3.5 cells sample cells 3 and 4, the footprint
    # reaches 3 cells -> valid exactly 4 cells away from the border
    np.testing.assert_array_equal(h.valid, interior(n, 4))
    v = h.valid
    np.testing.assert_allclose(h.slope[v], alpha, atol=0.05)
    np.testing.assert_allclose(h.roughness[v], 0.0, atol=1e-5)
    if steep:
        assert not h.safe.any()
    else:
        np.testing.assert_array_equal(h.safe, v)
    # roughness only: slope is ignored, the plane is smooth -> safe wherever valid
    np.testing.assert_array_equal(alhat(tilted_plane(n, alpha, azimuth), RES,
                                        mode="roughness_only").safe, v)  # fmt: skip
    np.testing.assert_array_equal(h.with_mode("roughness_only").safe, v)


@pytest.mark.parametrize("azimuth", [0.0, 117.0])
@pytest.mark.parametrize(("alpha", "steep"), [(29.5, False), (30.5, True)])
def test_slope_boundary_holds_with_a_pad_disk(alpha: float, steep: bool, azimuth: float) -> None:
    # The max filter of a plane over the (discrete) pad disk is the plane plus a constant:
    # the resting plane is parallel to the terrain, the terrain lies below it (roughness 0).
    n = 36
    h = alhat(tilted_plane(n, alpha, azimuth), RES, pad_diameter=0.1)
    # the pad disk (radius 1 cell) widens the 4-cell margin by one cell
    np.testing.assert_array_equal(h.valid, interior(n, 5))
    v = h.valid
    np.testing.assert_allclose(h.slope[v], alpha, atol=0.05)
    np.testing.assert_allclose(h.roughness[v], 0.0, atol=1e-5)
    assert h.safe[v].all() != steep


@pytest.mark.parametrize(("limit", "alpha", "ok"),
                         [(20.0, 19.5, True), (20.0, 20.5, False), (40.0, 39.5, True),
                          (40.0, 40.5, False)])  # fmt: skip
def test_slope_threshold_parameter_is_honoured(limit: float, alpha: float, ok: bool) -> None:
    n = 30
    h = alhat(tilted_plane(n, alpha, 60.0), RES, slope_max_deg=limit)
    assert h.valid.sum() == (n - 8) ** 2
    assert h.safe[h.valid].all() == ok and h.safe[h.valid].any() == ok


# --------------------------------------------------------------------- roughness boundary

N, SI, SJ = 31, 15, 14  # grid and bump cell (off-centre on purpose)


def bump_dem(height: float, base: np.ndarray | None = None) -> np.ndarray:
    z = np.zeros((N, N)) if base is None else base.copy()
    z[SI, SJ] += height
    return z


@pytest.mark.parametrize("mode", ["slope_roughness", "roughness_only"])
@pytest.mark.parametrize("pad_diameter", [0.0, 0.1])
def test_bump_unsafe_exactly_where_the_35cm_footprint_holds_it(
    mode: str, pad_diameter: float
) -> None:
    """Default lander (R = 3.5 cells), 5 deg orientations: the 37-cell footprint disk."""
    di, dj = offsets_from(N, SI, SJ)
    holds = di**2 + dj**2 <= 3.5**2  # centres within R = 0.175 m = 3.5 cells
    assert holds.sum() == 37
    # Every footprint cell has an orientation whose four pads all miss the bump (the
    # pads' touching arc is < 90 deg wide): there the plane is z = 0, roughness = h.
    pr = pad_diameter / 2 / RES
    thetas = np.arange(0.0, 90.0, 5.0)
    for a, b in zip(di[holds], dj[holds], strict=True):
        assert any(pads_clear_of_bump(int(a), int(b), 3.5, pr, t) for t in thetas)

    low = alhat(bump_dem(0.033), RES, pad_diameter=pad_diameter, mode=mode)
    high = alhat(bump_dem(0.037), RES, pad_diameter=pad_diameter, mode=mode)
    v = high.valid
    assert v[di**2 + dj**2 <= 64].all()  # every lander that can see the bump is valid
    np.testing.assert_allclose(low.roughness[holds], 0.033, atol=1e-6)
    np.testing.assert_allclose(high.roughness[holds], 0.037, atol=1e-6)
    # outside the footprint only the tilt of a pad on the bump: <= h (sqrt 2 - 1) / 2
    assert np.nanmax(np.where(holds, np.nan, high.roughness)) <= 0.037 * 0.21
    np.testing.assert_array_equal(low.safe, v)  # 3.3 cm: safe everywhere
    np.testing.assert_array_equal(high.safe, v & ~holds)  # 3.7 cm: unsafe = footprint


def expected_unsafe_one_orientation(pad_diameter: float) -> np.ndarray:
    """Lander 0.4 m (R = 4 cells), orientation 0 only: pads exactly on cells (0, +-4),
    (+-4, 0), each pad height is one cell of the pad-disk-dilated DEM.

    The bump lifts pad k to h iff it is within the pad radius of pad k (inclusive); with
    no pad lifted the plane is z = 0 and the roughness is h if the footprint (|d| <= 4,
    inclusive) holds the bump. With pad 0 at (u, v) = (R, 0) lifted (pad radius r <
    R / sqrt 2, so only one), the resting tripods share the p0-p2 diagonal: planes
    z = h/2 (1 + u/R -+ v/R); the bump at |(u, v) - (R, 0)| <= r stands at most
    h/2 (1 - u/R + |v|/R) <= h r / (sqrt(2) R) above one of them (0.44 h for r = 2.5 cells)
    and flat cells at most h (sqrt 2 - 1) / 2: safe. So unsafe = footprint minus the pad
    disks around the four pads.
    """
    di, dj = offsets_from(N, SI, SJ)
    unsafe = di**2 + dj**2 <= 16
    r2 = (pad_diameter / 2 / RES) ** 2
    for pi, pj in ((0, 4), (4, 0), (0, -4), (-4, 0)):
        unsafe &= (di - pi) ** 2 + (dj - pj) ** 2 > r2 + 1e-9
    return unsafe


ONE_ORIENTATION = dict(lander_diameter=0.4, orientation_step_deg=90.0)
# pad radius (cells) -> footprint cells removed per pad: 0 -> 1 (the pad cell itself),
# 0.5 -> 1, 1 -> 2, 1.5 -> 4, 2 -> 5, 2.5 -> 9
PADS = [(0.0, 45), (0.05, 45), (0.1, 41), (0.15, 33), (0.2, 29), (0.25, 13)]


@pytest.mark.parametrize(("pad_diameter", "count"), PADS)
def test_bump_unsafe_set_is_footprint_minus_pad_disks(pad_diameter: float, count: int) -> None:
    expected = expected_unsafe_one_orientation(pad_diameter)
    assert expected.sum() == count  # the hand count above
    low = alhat(bump_dem(0.033), RES, pad_diameter=pad_diameter, **ONE_ORIENTATION)
    high = alhat(bump_dem(0.037), RES, pad_diameter=pad_diameter, **ONE_ORIENTATION)
    di, dj = offsets_from(N, SI, SJ)
    v = high.valid
    # margin 4 + floor(pad radius) <= 6 cells; every lander that can see the bump (footprint
    # or a pad disk on it: within 4 + pad radius cells) is valid
    pr = pad_diameter / 2 / RES
    np.testing.assert_array_equal(v, interior(N, 4 + int(pr + 1e-9)))
    assert v[di**2 + dj**2 <= (4 + pr) ** 2].all()
    np.testing.assert_array_equal(low.safe, v)
    np.testing.assert_array_equal(high.safe, v & ~expected)
    np.testing.assert_allclose(high.roughness[expected], 0.037, atol=1e-6)
    others = np.where(expected, np.nan, high.roughness)
    assert np.nanmax(others) <= 0.45 * 0.037
    # one pad on the bump tilts the plane by atan(h / (sqrt 2 R)) at most: 7.45 deg
    assert np.nanmax(high.slope) <= math.degrees(math.atan(0.037 / (math.sqrt(2) * 0.2))) + 0.01


def test_unsafe_set_shrinks_as_the_pad_disk_grows() -> None:
    maps = [alhat(bump_dem(0.037), RES, pad_diameter=p, **ONE_ORIENTATION) for p, _ in PADS]
    sets = [m.valid & ~m.safe for m in maps]
    for bigger_pad, smaller_pad in zip(sets[1:], sets[:-1], strict=True):
        assert not np.any(bigger_pad & ~smaller_pad)  # nested
    assert [int(s.sum()) for s in sets] == [c for _, c in PADS]
    # and the footprint radius matters: a 0.3 m lander (R = 3 cells) holds fewer cells
    small = alhat(bump_dem(0.037), RES, lander_diameter=0.3, orientation_step_deg=90.0)
    di, dj = offsets_from(N, SI, SJ)
    pads3 = (di**2 + dj**2 == 9) & ((di == 0) | (dj == 0))
    np.testing.assert_array_equal(small.safe, small.valid & ~((di**2 + dj**2 <= 9) & ~pads3))


def test_bump_threshold_parameter_is_honoured() -> None:
    di, dj = offsets_from(N, SI, SJ)
    holds = di**2 + dj**2 <= 3.5**2
    for limit, h, unsafe in ((0.02, 0.018, False), (0.02, 0.022, True),
                             (0.05, 0.048, False), (0.05, 0.052, True)):  # fmt: skip
        m = alhat(bump_dem(h), RES, roughness_max=limit)
        np.testing.assert_array_equal(m.safe, m.valid & ~(holds & unsafe))


@pytest.mark.parametrize("alpha", [20.0, 25.0])
@pytest.mark.parametrize("azimuth", [0.0, 70.0, 200.0])
def test_roughness_is_perpendicular_to_a_tilted_plane(alpha: float, azimuth: float) -> None:
    """3.3 cm perpendicular = 3.51-3.64 cm vertical on 20-25 deg: a vertical measure fails."""
    di, dj = offsets_from(N, SI, SJ)
    holds = di**2 + dj**2 <= 3.5**2
    base = tilted_plane(N, alpha, azimuth)
    cos_a = math.cos(math.radians(alpha))
    for perp, unsafe in ((0.033, False), (0.037, True)):
        if not unsafe:  # above the threshold vertically, below it perpendicularly
            assert perp / cos_a > ROUGH_MAX
        m = alhat(bump_dem(perp / cos_a, base), RES, mode="roughness_only")
        np.testing.assert_allclose(m.roughness[holds], perp, atol=1e-6)
        np.testing.assert_array_equal(m.safe, m.valid & ~(holds & unsafe))


# ---------------------------------------------------- the slow paths on the same cases


@pytest.mark.parametrize("pad_diameter", [0.0, 0.15])
def test_reference_and_numpy_agree_on_the_one_orientation_bump(pad_diameter: float) -> None:
    n, si, sj = 21, 10, 10
    z = np.zeros((n, n))
    z[si, sj] = 0.037
    ii, jj = np.mgrid[0:n, 0:n]
    di, dj = si - ii, sj - jj
    expected = di**2 + dj**2 <= 16
    r2 = (pad_diameter / 2 / RES) ** 2
    for pi, pj in ((0, 4), (4, 0), (0, -4), (-4, 0)):
        expected &= (di - pi) ** 2 + (dj - pj) ** 2 > r2 + 1e-9
    for fn in (alhat_reference, alhat_numpy):
        m = fn(z, RES, pad_diameter=pad_diameter, **ONE_ORIENTATION)
        assert m.valid[di**2 + dj**2 <= (4 + pad_diameter / 2 / RES) ** 2].all()
        np.testing.assert_array_equal(m.safe, m.valid & ~expected)


def test_reference_agrees_on_the_slope_boundary() -> None:
    n = 14
    for alpha, steep in ((29.5, False), (30.5, True)):
        m = alhat_reference(tilted_plane(n, alpha, 117.0), RES, orientation_step_deg=30.0)
        np.testing.assert_array_equal(m.valid, interior(n, 4))
        np.testing.assert_allclose(m.slope[m.valid], alpha, atol=1e-4)
        assert m.safe[m.valid].all() != steep

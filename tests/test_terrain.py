"""Tests of hd_gym.terrain: determinism, statistics, geometry, I/O and input checks."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hd_gym import terrain as T
from hd_gym.hazard import alhat
from hd_gym.terrain import (
    DEM,
    SITES,
    SitePreset,
    crater_profile,
    dem_to_mesh,
    export_mesh,
    generate,
    generate_layers,
    hillshade,
    sample_boulder_diameters,
)

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"extent_m": 6.4, "resolution_m": 0.05}  # 128 x 128
FLAT = {
    "regolith_rms_m": 0.0,
    "gravel_rms_m": 0.0,
    "boulder_density_gt1m": 0.0,
    "crater_density": 0.0,
    "host_crater_diameter_m": 0.0,
    "landmark_boulder_d_m": 0.0,
}


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


# ----------------------------------------------------------------------------- determinism


def test_same_seed_is_bit_identical_and_seeds_differ() -> None:
    a = generate("kingfisher", 3, include_tilt=False, **SMALL)
    b = generate("kingfisher", 3, include_tilt=False, **SMALL)
    c = generate("kingfisher", 4, include_tilt=False, **SMALL)
    assert np.array_equal(a.elevation, b.elevation)
    assert a.elevation.tobytes() == b.elevation.tobytes()
    assert not np.array_equal(a.elevation, c.elevation)
    assert a.meta == b.meta


def test_sites_with_same_seed_differ() -> None:
    a = generate("nightingale", 0, include_tilt=False, **SMALL)
    b = generate("sandpiper", 0, include_tilt=False, **SMALL)
    assert not np.array_equal(a.elevation, b.elevation)


def test_bit_identical_across_processes() -> None:
    code = (
        "import hashlib, numpy as np\n"
        "from hd_gym.terrain import generate\n"
        "d = generate('osprey', 11, extent_m=6.4, include_tilt=False)\n"
        "print(hashlib.sha256(np.ascontiguousarray(d.elevation).tobytes()).hexdigest())\n"
    )
    here = _digest(generate("osprey", 11, extent_m=6.4, include_tilt=False).elevation)
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == here


def test_override_of_one_component_leaves_the_others() -> None:
    base = generate_layers("osprey", 2, include_tilt=False, **SMALL)
    more = generate_layers("osprey", 2, include_tilt=False, crater_density=0.5, **SMALL)
    assert np.array_equal(base.regolith, more.regolith)
    assert np.array_equal(base.boulder_params[:, :2], more.boulder_params[:, :2])


# ----------------------------------------------------------------------------- basics


@pytest.mark.parametrize("site", list(SITES))
def test_every_site_generates(site: str) -> None:
    dem = generate(site, 1, extent_m=12.8, resolution_m=0.05)
    assert dem.elevation.dtype == np.float32
    assert dem.shape == (256, 256)
    assert dem.resolution == 0.05
    assert dem.extent_m == pytest.approx((12.8, 12.8))
    assert np.all(np.isfinite(dem.elevation))
    assert dem.site == site and dem.seed == 1
    assert (dem.lat_deg, dem.lon_deg) == (SITES[site].lat_deg, SITES[site].lon_deg)
    assert dem.meta["preset"]["name"] == site
    assert 0.0 <= dem.regional_tilt_deg < 60.0
    assert 0.0 <= dem.tilt_azimuth_deg < 360.0


def test_site_table_is_exact() -> None:
    assert list(SITES) == ["nightingale", "kingfisher", "osprey", "sandpiper"]
    coords = {k: (v.lat_deg, v.lon_deg) for k, v in SITES.items()}
    assert coords == {
        "nightingale": (56.0, 43.0),
        "kingfisher": (11.0, 56.0),
        "osprey": (11.0, 88.0),
        "sandpiper": (-47.0, 322.0),
    }
    # statistics differ per site (generalisation across sites is a real test)
    fields = ["regolith_rms_m", "boulder_density_gt1m", "boulder_sfd_index_small", "burial_range"]
    for f in fields:
        assert len({getattr(p, f) for p in SITES.values()}) == 4, f


def test_grid_convention_and_centre() -> None:
    dem = generate("nightingale", 0, extent_m=1.0, resolution_m=0.1, include_tilt=False)
    assert dem.shape == (10, 10)
    x, y = dem.xy()
    assert x.shape == y.shape == dem.shape
    assert x[0, 1] - x[0, 0] == pytest.approx(0.1)  # column j grows with +x
    assert y[1, 0] - y[0, 0] == pytest.approx(0.1)  # row i grows with +y
    assert np.all(x[:, 0] == x[0, 0]) and np.all(y[0, :] == y[0, 0])
    assert x[0, 0] == pytest.approx(dem.x0) and y[0, 0] == pytest.approx(dem.y0)
    assert x.mean() == pytest.approx(0.0, abs=1e-12)
    assert y.mean() == pytest.approx(0.0, abs=1e-12)


def test_layers_add_up() -> None:
    lay = generate_layers("sandpiper", 5, **SMALL)
    assert np.allclose(lay.ground, lay.regolith + lay.craters)
    total = lay.ground + lay.boulders + lay.tilt
    assert np.allclose(lay.dem.elevation, total, atol=1e-5)
    assert np.all(lay.boulders >= 0)
    assert np.all(lay.boulders[lay.label < 0] == 0)
    assert lay.label.max() < lay.boulder_params.shape[0]
    assert lay.albedo.shape == lay.dem.shape and np.all(lay.albedo > 0)


ALBEDO_OVERRIDES = [
    {"albedo_fines": 0.4},
    {"albedo_fines_sigma": 0.0},
    {"albedo_boulder_sigma": 0.9, "albedo_bright_fraction": 0.3, "albedo_bright_factor": 2.5},
    {"albedo_field_sigma": 0.5, "albedo_field_scale_m": 0.5},
]


@pytest.mark.parametrize("ov", ALBEDO_OVERRIDES)
def test_albedo_changes_the_shading_only(ov: dict) -> None:
    """The albedo has its own random stream: no albedo setting moves a height or a label."""
    base = generate_layers("kingfisher", 2, **SMALL)
    lay = generate_layers("kingfisher", 2, **SMALL, **ov)
    assert np.array_equal(lay.dem.elevation, base.dem.elevation)
    assert np.array_equal(lay.label, base.label)
    assert not np.array_equal(lay.albedo, base.albedo)
    res = lay.dem.resolution
    assert np.array_equal(alhat(lay.dem.elevation, res).safe, alhat(base.dem.elevation, res).safe)


def test_albedo_settings_act_as_documented() -> None:
    """Fines level and speckle, boulder spread and the bright family, checked against the
    draws they are documented to make (a flat speckle-free fines; a log-spread that grows)."""
    flat = generate_layers("osprey", 1, **SMALL, albedo_fines=0.5, albedo_fines_sigma=0.0)
    fines = flat.label < 0
    assert np.allclose(flat.albedo[fines], 0.5)
    wide = generate_layers("osprey", 1, **SMALL, albedo_boulder_sigma=1.0,
                           albedo_bright_fraction=0.0)  # fmt: skip
    narrow = generate_layers("osprey", 1, **SMALL, albedo_boulder_sigma=0.1,
                             albedo_bright_fraction=0.0)  # fmt: skip
    per_boulder = [np.log(np.unique(g.albedo[g.label >= 0])) for g in (wide, narrow)]
    assert per_boulder[0].std() == pytest.approx(1.0, rel=0.25)
    assert per_boulder[1].std() == pytest.approx(0.1, rel=0.25)
    bright = generate_layers("osprey", 1, **SMALL, albedo_boulder_sigma=0.0,
                             albedo_bright_fraction=1.0, albedo_bright_factor=3.0)  # fmt: skip
    assert np.allclose(bright.albedo[bright.label >= 0], 3.0)


def test_smooth_field_has_the_gaussian_filter_correlation() -> None:
    """White noise filtered by a Gaussian of sd s has the autocorrelation exp(-r^2 / (4 s^2))
    (the kernel convolved with itself): checked at lags s and 2 s, on both axes."""
    s = 4.0
    f = T.smooth_field(np.random.default_rng(3), (512, 512), s)
    assert abs(f.mean()) < 1e-9 and f.std() == pytest.approx(1.0, rel=1e-9)
    for lag in (4, 8):
        want = math.exp(-(lag**2) / (4 * s * s))
        for got in (np.mean(f * np.roll(f, lag, axis=0)), np.mean(f * np.roll(f, lag, axis=1))):
            assert got == pytest.approx(want, abs=0.05), (lag, got, want)
    with pytest.raises(ValueError, match="scale_cells must be > 0"):
        T.smooth_field(np.random.default_rng(3), (8, 8), 0.0)


def test_albedo_field_multiplies_the_rest_and_is_drawn_last() -> None:
    """The field multiplies the albedo drawn before it, which it leaves as it was: the log of
    the ratio to the field-free albedo has the documented sd and a smooth map (neighbouring
    cells nearly equal); a vanishing sigma returns that albedo itself."""
    base = generate_layers("osprey", 1, **SMALL)
    tiny = generate_layers("osprey", 1, **SMALL, albedo_field_sigma=1e-12)
    assert np.allclose(tiny.albedo, base.albedo, rtol=1e-9, atol=0)
    lay = generate_layers("osprey", 1, **SMALL, albedo_field_sigma=0.4,
                          albedo_field_scale_m=0.5)  # fmt: skip
    log_ratio = np.log(lay.albedo.astype(np.float64) / base.albedo)
    assert log_ratio.std() == pytest.approx(0.4, rel=1e-3)
    assert log_ratio.mean() == pytest.approx(-0.5 * 0.4**2, abs=1e-3)  # mean factor 1
    step = np.abs(np.diff(log_ratio, axis=1)).mean()
    assert step < 0.1 * 0.4  # 10 cells of correlation: far smoother than white noise


def test_custom_preset_and_overrides() -> None:
    p = SitePreset(name="my_site", lat_deg=0.0, lon_deg=10.0, boulder_density_gt1m=2.0)
    a = generate(p, 0, include_tilt=False, **SMALL)
    assert a.site == "my_site"
    b = generate("osprey", 0, include_tilt=False, boulder_sfd_index=2.5, **SMALL)
    assert b.meta["preset"]["boulder_sfd_index"] == 2.5
    assert "boulder_sfd_index" in b.meta["overrides"]
    c = generate("osprey", 0, include_tilt=False, burial_range=[0.1, 0.2], **SMALL)
    assert c.meta["preset"]["burial_range"] == [0.1, 0.2]


# ----------------------------------------------------------------------------- statistics


@pytest.mark.parametrize("index", [2.0, 2.5, 2.9])
def test_boulder_sfd_slope_and_density(index: float) -> None:
    rng = np.random.default_rng(123)
    area, dens, d_min, d_max = 2.0e4, 5.0, 0.1, 10.0
    d = sample_boulder_diameters(rng, area, dens, index, d_min, d_max)
    assert d.min() >= d_min and d.max() <= d_max
    sizes = np.logspace(np.log10(d_min), np.log10(1.0), 12)
    counts = np.array([(d > s).sum() for s in sizes])
    slope = np.polyfit(np.log10(sizes), np.log10(counts), 1)[0]
    assert abs(-slope - index) < 0.1
    expected = dens / 100.0 * area * (1.0 - d_max**-index)
    n1 = int((d > 1.0).sum())
    assert abs(n1 - expected) < 4.0 * math.sqrt(expected)


def test_broken_power_law_has_both_slopes_and_is_continuous() -> None:
    rng = np.random.default_rng(7)
    area, dens, brk = 4.0e4, 5.0, 1.0
    d = sample_boulder_diameters(rng, area, dens, 2.9, 0.1, 8.0, break_d=brk, index_small=2.0)

    def fitted(lo: float, hi: float) -> float:
        sizes = np.logspace(np.log10(lo), np.log10(hi), 10)
        counts = np.array([(d > s).sum() for s in sizes])
        return -np.polyfit(np.log10(sizes), np.log10(counts), 1)[0]

    assert abs(fitted(0.1, 0.8) - 2.0) < 0.1
    assert abs(fitted(1.0, 3.0) - 2.9) < 0.15
    expected = dens / 100.0 * area * (1.0 - 8.0**-2.9)  # N(>1 m) on the steep branch
    n1 = int((d > 1.0).sum())
    assert abs(n1 - expected) < 4.0 * math.sqrt(expected)


def test_sfd_sampler_edge_cases() -> None:
    rng = np.random.default_rng(0)
    assert sample_boulder_diameters(rng, 100.0, 0.0, 2.9, 0.1, 1.0).size == 0
    with pytest.raises(ValueError, match="d_min < d_max"):
        sample_boulder_diameters(rng, 100.0, 1.0, 2.9, 1.0, 0.5)
    with pytest.raises(ValueError, match="both break_d and index_small"):
        sample_boulder_diameters(rng, 100.0, 1.0, 2.9, 0.1, 1.0, break_d=0.5)


def test_generated_boulder_count_matches_density() -> None:
    ext, dens, alpha, d_min, d_max = 12.8, 2.0, 2.5, 0.1, 3.0
    lay = generate_layers(
        "osprey",
        7,
        extent_m=ext,
        include_tilt=False,
        boulder_density_gt1m=dens,
        boulder_sfd_index=alpha,
        boulder_sfd_index_small=alpha,  # one unbroken law
        boulder_d_min_m=d_min,
        boulder_d_max_m=d_max,
        smooth_patch_fraction=0.0,
        landmark_boulder_d_m=0.0,
    )
    expected = dens / 100.0 * ext * ext * (d_min**-alpha - d_max**-alpha)
    n = lay.dem.meta["n_boulders"]
    assert abs(n - expected) < 5.0 * math.sqrt(expected)


def test_crater_profile_shape() -> None:
    diameter, dr, rh = 10.0, 0.15, 0.05
    radius = diameter / 2
    assert crater_profile(0.0, diameter, dr, rh) == pytest.approx(-dr * diameter)
    r = np.linspace(0.0, 4.0 * radius, 4001)
    z = crater_profile(r, diameter, dr, rh)
    assert np.all(np.abs(np.diff(z)) < 0.01)  # continuous (fine sampling, small steps)
    near_rim = z[(r > 0.85 * radius) & (r < 1.15 * radius)]
    assert near_rim.max() > 0.8 * rh * diameter
    assert near_rim.max() <= rh * diameter + 1e-12
    assert np.all(z[r >= 3.0 * radius] == 0.0)
    outside = z[(r > 1.2 * radius) & (r < 3.0 * radius)]
    assert np.all(outside > 0) and np.all(np.diff(outside) <= 0)  # ejecta decays
    inside = z[r < 0.9 * radius]
    assert np.all(np.diff(inside) >= 0)  # bowl rises monotonically to the rim
    assert np.all(crater_profile(r, 0.0, dr, rh) == 0.0)


def test_sites_order_by_roughness() -> None:
    stats = {}
    for site in ("nightingale", "sandpiper"):
        lay = generate_layers(site, 0, extent_m=20.48, include_tilt=False)
        z = lay.dem.elevation.astype(np.float64)
        gy, gx = np.gradient(z, lay.dem.resolution)
        rms_slope = float(np.sqrt(np.mean(gx**2 + gy**2)))
        stats[site] = (float((lay.boulders > 0.05).mean()), rms_slope)
    assert stats["nightingale"][0] < stats["sandpiper"][0]
    assert stats["nightingale"][1] < stats["sandpiper"][1]


# ----------------------------------------------------------------------------- tilt


def test_tilt_plane_equals_composed_tilt() -> None:
    gravity = pytest.importorskip("hd_gym.gravity")
    site = "sandpiper"
    p = SITES[site]
    dem = generate(site, 0, extent_m=5.0, resolution_m=0.05, **FLAT)
    x, y = dem.xy()
    a = np.column_stack([x.ravel(), y.ravel(), np.ones(x.size)])
    coef, *_ = np.linalg.lstsq(a, dem.elevation.ravel().astype(np.float64), rcond=None)
    resid = dem.elevation.ravel() - a @ coef
    assert np.abs(resid).max() < 1e-5  # a plane
    assert abs(coef[2]) < 1e-6  # through the site origin

    tilt, az = gravity.regional_tilt(p.lat_deg, p.lon_deg)
    g = np.zeros(2)
    for t_deg, a_deg in ((tilt, az), (p.local_slope_deg, p.local_slope_azimuth_deg)):
        t = math.tan(math.radians(t_deg))
        g += -t * np.array([math.cos(math.radians(a_deg)), math.sin(math.radians(a_deg))])
    assert coef[:2] == pytest.approx(g, abs=1e-6)
    expected_tilt = math.degrees(math.atan(math.hypot(*g)))
    assert dem.regional_tilt_deg == pytest.approx(expected_tilt, abs=1e-6)
    assert math.degrees(math.atan(math.hypot(coef[0], coef[1]))) == pytest.approx(
        expected_tilt, abs=1e-4
    )
    # azimuth = downhill direction: moving along it lowers z
    azr = math.radians(dem.tilt_azimuth_deg)
    assert coef[0] * math.cos(azr) + coef[1] * math.sin(azr) < 0
    assert dem.meta["gravity_tilt_deg"] == pytest.approx(tilt)


def test_no_tilt_is_flat() -> None:
    dem = generate("sandpiper", 0, extent_m=5.0, include_tilt=False, **FLAT)
    assert np.all(dem.elevation == 0.0)
    assert dem.regional_tilt_deg == 0.0


# ----------------------------------------------------------------------------- bad input


def test_unknown_site_lists_valid_names() -> None:
    with pytest.raises(ValueError) as err:
        generate("bennu_north", 0)
    for name in SITES:
        assert name in str(err.value)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"boulder_sfd": 2.5}, "unknown override"),
        ({"extent_m": float("nan")}, "extent_m must be finite"),
        ({"extent_m": -1.0}, "extent_m"),
        ({"resolution_m": 0.0}, "resolution_m must be > 0"),
        ({"resolution_m": -0.05}, "resolution_m must be > 0"),
        ({"resolution_m": float("inf")}, "resolution_m must be finite"),
        ({"resolution_m": 0.5}, "coarser than"),
        ({"extent_m": 0.3, "resolution_m": 0.05}, "less than 10 cells"),
        ({"extent_m": 1e4, "resolution_m": 0.05}, "cells per side"),
        ({"hurst": 1.5}, "hurst"),
        ({"burial_range": (0.5, 0.2)}, "low <= high"),
        ({"burial_range": (0.2, 1.2)}, "burial_range"),
        ({"boulder_d_min_m": 2.0, "boulder_d_max_m": 1.0}, "boulder_d_min_m"),
        ({"regolith_rms_m": "rough"}, "must be a number"),
        ({"albedo_fines": 0.0}, "albedo_fines must be > 0"),
        ({"albedo_bright_fraction": 1.5}, "albedo_bright_fraction"),
        ({"albedo_boulder_sigma": -0.1}, "albedo_boulder_sigma"),
        ({"albedo_field_sigma": -0.2}, "albedo_field_sigma must be >= 0"),
        ({"albedo_field_scale_m": 0.0}, "albedo_field_scale_m must be > 0"),
    ],
)
def test_bad_input_raises(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        generate("osprey", 0, include_tilt=False, **kwargs)


@pytest.mark.parametrize("seed", [-1, 1.5, "3", True])
def test_bad_seed_raises(seed: object) -> None:
    with pytest.raises(ValueError, match="seed"):
        generate("osprey", seed, include_tilt=False, **SMALL)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- mesh & I/O


def test_mesh_of_flat_dem_points_up(tmp_path: Path) -> None:
    dem = DEM(elevation=np.zeros((5, 7)), resolution=0.1, x0=-0.3, y0=-0.2)
    mesh = dem_to_mesh(dem)
    assert len(mesh.vertices) == 35
    assert len(mesh.faces) == 2 * 4 * 6
    assert np.all(mesh.face_normals[:, 2] > 0.999)
    assert mesh.vertices[:, 0].min() == pytest.approx(-0.3)
    assert mesh.vertices[:, 1].max() == pytest.approx(0.2)
    strided = dem_to_mesh(dem, stride=2)
    assert len(strided.vertices) == 3 * 4


def test_mesh_of_generated_dem_points_up_and_drops_nan() -> None:
    dem = generate("kingfisher", 0, extent_m=2.0, include_tilt=False)
    mesh = dem_to_mesh(dem)
    assert len(mesh.vertices) == dem.shape[0] * dem.shape[1]
    # every triangle's normal points up (z > 0): consistent winding over a heightfield
    assert np.all(mesh.face_normals[:, 2] > 0)
    z = dem.elevation.copy()
    z[3, 4] = np.nan
    holed = DEM(elevation=z, resolution=dem.resolution, x0=dem.x0, y0=dem.y0)
    m2 = dem_to_mesh(holed)
    assert len(m2.vertices) == z.size - 1
    assert np.all(np.isfinite(m2.vertices))
    assert len(m2.faces) == len(mesh.faces) - 6  # an interior cell touches 6 triangles


def test_mesh_ply_round_trip(tmp_path: Path) -> None:
    dem = generate("nightingale", 0, extent_m=1.5, include_tilt=False)
    path = export_mesh(dem, tmp_path / "site.ply")
    back = trimesh.load(path, process=False)
    mesh = dem_to_mesh(dem)
    assert len(back.vertices) == len(mesh.vertices)
    assert np.allclose(back.vertices, mesh.vertices, atol=1e-6)
    assert np.array_equal(np.asarray(back.faces), np.asarray(mesh.faces))
    with pytest.raises(ValueError, match="suffix"):
        export_mesh(dem, tmp_path / "site.stl")


def test_dem_save_load_round_trip(tmp_path: Path) -> None:
    dem = generate("osprey", 9, **SMALL)
    path = dem.save(tmp_path / "dem")
    assert path.suffix == ".npz"
    back = DEM.load(path)
    assert back.elevation.dtype == np.float32
    assert back.elevation.tobytes() == dem.elevation.tobytes()
    for f in (
        "resolution",
        "site",
        "seed",
        "lat_deg",
        "lon_deg",
        "x0",
        "y0",
        "regional_tilt_deg",
        "tilt_azimuth_deg",
        "meta",
    ):
        assert getattr(back, f) == getattr(dem, f), f


def test_dem_validates() -> None:
    with pytest.raises(ValueError, match="2-D"):
        DEM(elevation=np.zeros(4), resolution=0.1)
    with pytest.raises(ValueError, match="resolution"):
        DEM(elevation=np.zeros((2, 2)), resolution=0.0)


# ----------------------------------------------------------------------------- hillshade


def test_hillshade_flat_and_shadow() -> None:
    flat = DEM(elevation=np.zeros((40, 40)), resolution=0.05)
    img = hillshade(flat)
    assert img.dtype == np.uint8 and img.shape == (40, 40)
    assert img.min() == img.max()
    z = np.zeros((60, 60))
    z[28:32, 28:32] = 1.0  # a 1 m pillar; sun towards +x at 45 deg
    img = hillshade(DEM(elevation=z, resolution=0.05), sun_azimuth_deg=0.0, sun_elevation_deg=45)
    assert np.all(img[29:31, 15:27] == 0)  # shadow on the anti-sun (-x) side
    assert np.all(img[29:31, 34:50] > 0)  # lit on the sun side
    assert np.all(img[10:20, 10:20] > 0)  # lit far away
    north = hillshade(DEM(elevation=z, resolution=0.05), north_up=True)
    assert np.array_equal(north, np.flipud(hillshade(DEM(elevation=z, resolution=0.05))))


def test_hillshade_of_terrain_is_dark_with_shadows() -> None:
    lay = generate_layers("osprey", 0, extent_m=12.8)
    img = hillshade(lay.dem, albedo=lay.albedo)
    assert 10 < img.mean() < 70
    assert (img < 5).mean() > 0.05  # cast shadows present
    assert np.percentile(img, 99) > 120


# ----------------------------------------------------------------------------- slow


def test_default_size_generation() -> None:
    # its time is bench/bench_terrain.py's business, not a test's
    dem = generate("sandpiper", 1)
    assert dem.shape == (1024, 1024) and np.isfinite(dem.elevation).all()


def test_alhat_safe_fraction_orders_sites() -> None:
    hazard = pytest.importorskip("hd_gym.hazard")
    safe = {}
    for site in SITES:
        dem = generate(site, 0)
        safe[site] = hazard.alhat(dem.elevation, dem.resolution).safe_fraction
    assert max(safe, key=safe.get) == "nightingale"
    assert min(safe, key=safe.get) == "sandpiper"
    assert all(0.2 < v < 0.75 for v in safe.values()), safe


def test_module_constants() -> None:
    assert T.MAX_RESOLUTION_M == 0.1
    assert T.TERRAIN_VERSION.startswith("terrain-")


def test_boulder_knobs_change_only_the_boulders() -> None:
    """The knobbly relief is drawn after every other boulder parameter: off, the DEM is the
    one of before; on, only cells a detailed boulder reaches change, and the boulders keep
    their count and the fines their heights."""
    from hd_gym.terrain import generate_layers

    plain = generate_layers("kingfisher", 2, extent_m=12.8)
    off = generate_layers("kingfisher", 2, extent_m=12.8, boulder_knob_amp=0.0)
    on = generate_layers("kingfisher", 2, extent_m=12.8, boulder_knob_amp=0.2)
    assert np.array_equal(plain.dem.elevation, off.dem.elevation)
    assert plain.dem.meta["n_boulders"] == on.dem.meta["n_boulders"]
    changed = plain.dem.elevation != on.dem.elevation
    assert changed.any()
    assert np.array_equal(plain.ground, on.ground)
    # a changed cell belongs to a boulder in one of the two surfaces
    assert ((plain.label >= 0) | (on.label >= 0))[changed].all()
    with pytest.raises(ValueError, match="boulder_knob_amp"):
        generate_layers("kingfisher", 2, extent_m=12.8, boulder_knob_amp=0.9)


def test_stacked_boulder_rests_on_the_one_beneath() -> None:
    """Two round boulders with one centre on a flat bed: unstacked, the small one hides inside
    the large one; stacked, its top sits at the large one's top plus its own height."""
    from hd_gym.terrain import _BASIC_COLS, _DETAIL_COLS, _stamp_boulders

    n, res = 41, 0.05
    x0 = y0 = -0.5 * (n - 1) * res
    basic = np.zeros((2, _BASIC_COLS))
    # cx, cy, a, b, c, cos, sin, off (top = bed + c * (1 + off)), profile exponent
    basic[0] = [0.0, 0.0, 0.8, 0.8, 0.4, 1.0, 0.0, 0.0, 2.0]
    basic[1] = [0.0, 0.0, 0.2, 0.2, 0.1, 1.0, 0.0, 0.0, 2.0]
    top = {}
    for flag in (0.0, 1.0):
        ground = np.full((n, n), 1.5)
        surf = ground.copy()
        label = np.full((n, n), -1, dtype=np.int32)
        stack = np.array([0.0, flag])
        _stamp_boulders(ground, surf, label, res, x0, y0, basic, 0, np.zeros((0, _DETAIL_COLS)),
                        stack)  # fmt: skip
        c = n // 2
        top[flag] = (surf[c, c], label[c, c])
    assert top[0.0] == (pytest.approx(1.5 + 0.4), 0)
    assert top[1.0] == (pytest.approx(1.5 + 0.4 + 0.1), 1)


def test_stacking_only_raises_boulder_cells() -> None:
    """``boulder_stack_fraction`` is drawn after every other boulder parameter: a fraction so
    small that it stacks nothing still draws, and leaves the DEM the one of before; on, the
    bed under a stacked boulder is at least the ground, so no cell falls, the fines keep
    their heights and the boulders their count."""
    from hd_gym.terrain import generate_layers

    plain = generate_layers("osprey", 3, extent_m=12.8)
    off = generate_layers("osprey", 3, extent_m=12.8, boulder_stack_fraction=1e-12)
    on = generate_layers("osprey", 3, extent_m=12.8, boulder_stack_fraction=1.0)
    assert np.array_equal(plain.dem.elevation, off.dem.elevation)
    assert plain.dem.meta["n_boulders"] == on.dem.meta["n_boulders"]
    assert np.array_equal(plain.ground, on.ground)
    changed = plain.dem.elevation != on.dem.elevation
    assert changed.mean() > 0.001
    # every bed is at least the ground, the texture is the same field: nothing falls
    assert (on.dem.elevation >= plain.dem.elevation).all()
    assert ((plain.label >= 0) | (on.label >= 0))[changed].all()
    with pytest.raises(ValueError, match="boulder_stack_fraction"):
        generate_layers("osprey", 3, extent_m=12.8, boulder_stack_fraction=1.5)

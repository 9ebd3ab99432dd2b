"""Observation maps and the lean replay store's lattice arrays, against direct computations."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hd_gym.envs.observation import (
    LN2,
    OBS_PAD,
    crop_lattice,
    epistemic_u8,
    lattice_observation,
    observation_maps,
    pad_observation,
)
from hd_gym.files import npz_aligned_bytes, npz_layout, write_atomic

MI_PAD = 0.0  # what a crop's mutual information is padded with


def _padded_crop(a: np.ndarray, r0: int, c0: int, s: int, value: float) -> np.ndarray:
    """The s x s crop at pixel (r0, c0) of ``a`` surrounded by ``value``: pad wide, then slice."""
    w = s + abs(r0) + abs(c0) + 2
    big = np.pad(a, w, constant_values=value)
    return big[r0 + w : r0 + w + s, c0 + w : c0 + w + s]


def _maps(rng: np.random.Generator, m: int, nan: bool) -> tuple[np.ndarray, ...]:
    """Random image, P(safe), entropy and mutual information of an m x m view."""
    image = rng.integers(0, 256, (m, m)).astype(np.uint8)
    prob = rng.random((m, m)).astype(np.float32)
    ent = (rng.random((m, m)) * LN2).astype(np.float32)
    mi = (rng.random((m, m)) * LN2 * 0.5).astype(np.float32)
    if nan:
        for a in (prob, ent, mi):
            a[rng.random((m, m)) < 0.05] = np.nan
    return image, prob, ent, mi


def _crop_observation(maps: tuple[np.ndarray, ...], r0: int, c0: int, f: int, n: int):
    """The env's definition: observation_maps + epistemic_u8 of the padded full-res crop."""
    s = f * n
    img, prob, ent, mi = (_padded_crop(a, r0, c0, s, v)
                          for a, v in zip(maps, (*OBS_PAD, MI_PAD), strict=True))  # fmt: skip
    return np.stack([*observation_maps(img, prob, ent, n), epistemic_u8(mi, n)], axis=-1)


@settings(max_examples=60, deadline=None)
@given(
    factor=st.integers(1, 5),
    obs=st.integers(1, 12),
    extra=st.integers(0, 10),
    seed=st.integers(0, 2**32 - 1),
    nan=st.booleans(),
)
def test_lattice_observation_crops_equal_area_averaging_every_crop(
    factor: int, obs: int, extra: int, seed: int, nan: bool
) -> None:
    """A lattice slice at entry (i0, j0) is the observation of the crop at pixel (f i0, f j0)."""
    rng = np.random.default_rng(seed)
    q = obs + extra  # the level view has Q lattice blocks per side, M = f Q pixels
    m = factor * q
    maps = _maps(rng, m, nan)
    table = lattice_observation(*maps, q)
    assert table.shape == (q, q, 4) and table.dtype == np.uint8
    table.flags.writeable = False  # as the store's memory map
    pad = pad_observation(factor)
    # inside, on every border (partly outside by one entry) and wholly outside the level view
    starts = [0, q - obs, -1, q - obs + 1, -obs, q, -obs - 3, q + 2,
              *rng.integers(-obs, q + 1, 8).tolist()]  # fmt: skip
    pairs = [*zip(starts, rng.permutation(starts), strict=True), *((v, v) for v in starts)]
    for i0, j0 in pairs:
        i0, j0 = int(i0), int(j0)
        want = _crop_observation(maps, factor * i0, factor * j0, factor, obs)
        got = crop_lattice(table, i0, j0, obs, pad)
        assert got.shape == (obs, obs, 4) and got.dtype == np.uint8
        np.testing.assert_array_equal(got, want, err_msg=f"crop at entry {(i0, j0)}")
        assert not got.flags.writeable
        inside = 0 <= i0 and i0 + obs <= q and 0 <= j0 and j0 + obs <= q
        assert np.shares_memory(got, table) == inside  # a slice inside, a copy when padded


@pytest.mark.parametrize("factor", [1, 2, 3, 4, 5, 8])
def test_pad_observation(factor: int) -> None:
    """The pad entry is the observation of one f x f block made only of the pad values."""
    blocks = [np.full((factor, factor), v, np.float32) for v in (*OBS_PAD, MI_PAD)]
    blocks[0] = blocks[0].astype(np.uint8)
    want = [*(m[0, 0] for m in observation_maps(*blocks[:3], 1)), epistemic_u8(blocks[3], 1)[0, 0]]
    got = pad_observation(factor)
    assert got.shape == (4,) and got.dtype == np.uint8
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got, [0, 0, 255, 0])  # image 0, P 0, H = ln 2, MI 0


def test_crop_lattice_scalar_pad_and_trailing_dims() -> None:
    table = np.arange(5 * 5 * 2, dtype=np.float32).reshape(5, 5, 2)
    got = crop_lattice(table, -1, 3, 3, np.nan)
    want = np.full((3, 3, 2), np.nan, np.float32)
    want[1:, :2] = table[0:2, 3:5]
    np.testing.assert_array_equal(got, want)
    assert not got.flags.writeable
    np.testing.assert_array_equal(crop_lattice(table[..., 0], 1, 1, 3, -1), table[1:4, 1:4, 0])
    assert np.all(crop_lattice(table[..., 0], 9, -9, 2, 7.0) == 7.0)


# ------------------------------------------------------------- the store's lattice arrays


def _lattice_cfg(factor: int, obs: int):  # noqa: ANN202 - a ReplayConfig
    from hd_gym.envs.precompute import ReplayConfig

    # grid_size=1: the one cell's centre is the view's centre, a lattice pixel for any f
    return ReplayConfig(image_size=factor * obs, obs_size=obs, grid_size=1)


def _box_sum(a: np.ndarray, sat: np.ndarray, f: int, box: tuple[int, int, int, int]):
    """(direct sum of ``a`` over the pixels of the entry box, the same from the SAT)."""
    ra, rb, ca, cb = box
    direct = a[f * ra : f * rb, f * ca : f * cb].sum(axis=(0, 1))
    return direct, sat[rb, cb] - sat[ra, cb] - sat[rb, ca] + sat[ra, ca]


@settings(max_examples=40, deadline=None)
@given(
    factor=st.integers(1, 5),
    obs=st.integers(2, 10),
    extra=st.integers(0, 8),
    seed=st.integers(0, 2**32 - 1),
)
def test_lattice_arrays_equal_direct_full_resolution_computations(
    factor: int, obs: int, extra: int, seed: int
) -> None:
    from hd_gym.envs.precompute import lattice_arrays

    obs = max(obs, -(-8 // factor))  # image_size >= 8
    cfg = _lattice_cfg(factor, obs)
    f, o = cfg.lattice
    s = factor * obs
    assert f == factor and o == (s // 2) % f and cfg.image_size == s
    q = obs + extra
    m = f * q
    rng = np.random.default_rng(seed)
    image, prob, ent, mi = _maps(rng, m, True)
    label = rng.choice(np.array([0, 1, 255], np.uint8), (m, m))
    points = rng.uniform(-5.0, 5.0, (m, m, 3)).astype(np.float32)
    none = rng.random((m, m)) < 0.2  # no surface: all of x, y, z NaN
    points[none] = np.nan
    odd = rng.random((m, m)) < 0.05  # one coordinate not finite: no surface either
    points[odd, rng.integers(0, 3, int(odd.sum()))] = rng.choice([np.nan, np.inf, -np.inf],
                                                                 int(odd.sum()))  # fmt: skip
    seen = np.isfinite(points).all(axis=-1)
    depth = rng.uniform(5.0, 40.0, (m, m)).astype(np.float32)
    depth[~seen] = np.nan
    shadow = seen & (rng.random((m, m)) < 0.3)
    lit = seen & ~shadow

    got = lattice_arrays(cfg, image, prob, ent, mi, label, points, depth, shadow)
    want_shapes = {"obs": ((q, q, 4), np.uint8), "points": ((q, q, 2), np.float32),
                   "prob_safe": ((q, q), np.float32), "entropy": ((q, q), np.float32),
                   "mutual_info": ((q, q), np.float16), "label": ((q, q), np.uint8),
                   "counts": ((q + 1, q + 1, 2), np.int32),
                   "depth_sum": ((q + 1, q + 1), np.float64)}  # fmt: skip
    assert set(got) == set(want_shapes)
    for k, (shape, dtype) in want_shapes.items():
        assert got[k].shape == shape and got[k].dtype == dtype, k
        assert got[k].flags.c_contiguous, k

    # the lattice pixels (o + f a, o + f b), picked out by plain loops
    rows = [o + f * a for a in range(q)]
    pick = np.ix_(rows, rows)
    want_xy = points[pick][..., :2].copy()
    for a in range(q):
        for b in range(q):
            if not np.isfinite(points[rows[a], rows[b]]).all():
                want_xy[a, b] = np.nan
    np.testing.assert_array_equal(got["points"], want_xy)
    np.testing.assert_array_equal(got["prob_safe"], prob[pick])
    np.testing.assert_array_equal(got["entropy"], ent[pick])
    np.testing.assert_array_equal(got["mutual_info"], mi[pick].astype(np.float16))
    np.testing.assert_array_equal(got["label"], label[pick])
    want_obs = np.stack([*observation_maps(image, prob, ent, q), epistemic_u8(mi, q)], axis=-1)
    np.testing.assert_array_equal(got["obs"], want_obs)

    # summed-area tables: the box sums of every crop-sized window and of random boxes
    both = np.stack([lit, seen], axis=-1).astype(np.int64)
    zdepth = np.where(seen, depth.astype(np.float64), 0.0)
    boxes = [(0, q, 0, q), (0, 0, 0, q)]
    boxes += [(i, i + obs, j, j + obs) for i in range(extra + 1) for j in range(extra + 1)]
    for _ in range(10):
        ra, rb = sorted(rng.integers(0, q + 1, 2).tolist())
        ca, cb = sorted(rng.integers(0, q + 1, 2).tolist())
        boxes.append((ra, rb, ca, cb))
    for box in boxes:
        direct, from_sat = _box_sum(both, got["counts"], f, box)
        np.testing.assert_array_equal(from_sat, direct, err_msg=f"counts over {box}")
        direct, from_sat = _box_sum(zdepth, got["depth_sum"], f, box)
        np.testing.assert_allclose(from_sat, direct, rtol=1e-12, atol=1e-9, err_msg=str(box))
    assert got["counts"][0].sum() == 0 and got["counts"][:, 0].sum() == 0


def test_lattice_arrays_refuse_a_view_of_partial_blocks() -> None:
    from hd_gym.envs.precompute import lattice_arrays

    cfg = _lattice_cfg(2, 8)
    m = 15
    z = np.zeros((m, m), np.float32)
    with pytest.raises(ValueError, match="multiple of the lattice stride 2"):
        lattice_arrays(cfg, z.astype(np.uint8), z, z, z, z.astype(np.uint8),
                       np.zeros((m, m, 3), np.float32), z, z.astype(bool))  # fmt: skip


def test_aligned_npz_round_trip_and_errors(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    arrays = {"safe": rng.integers(0, 3, (5, 7)).astype(np.uint8),
              "level0/points": rng.random((9, 9, 3)).astype(np.float32),
              "level0/valid": rng.random((9, 9)) > 0.5, "empty": np.zeros(0, np.int32)}  # fmt: skip
    path = write_atomic(tmp_path / "a.npz", npz_aligned_bytes(arrays))
    with np.load(path) as z:  # an ordinary npz to numpy
        assert sorted(z.files) == sorted(arrays)
        for k, a in arrays.items():
            np.testing.assert_array_equal(z[k], a)
    layout = npz_layout(path)
    raw = path.read_bytes()
    for k, (offset, shape, dtype) in layout.items():
        assert offset % 4096 == 0 and shape == arrays[k].shape and dtype == arrays[k].dtype
        got = np.frombuffer(raw, dtype, int(np.prod(shape)), offset).reshape(shape)
        np.testing.assert_array_equal(got, arrays[k])
    assert npz_aligned_bytes(arrays) == raw  # deterministic
    np.savez_compressed(tmp_path / "c.npz", **{"x": np.zeros(10)})
    with pytest.raises(ValueError, match="compressed"):
        npz_layout(tmp_path / "c.npz")
    (tmp_path / "d.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="unreadable"):
        npz_layout(tmp_path / "d.npz")
    # a member whose header promises more data than it holds
    body = io.BytesIO()
    np.lib.format.write_array(body, np.zeros((5, 7), np.uint8))
    with zipfile.ZipFile(tmp_path / "e.npz", "w") as zf:
        zf.writestr("x.npy", body.getvalue()[:-3])
    with pytest.raises(ValueError, match="x: uint8"):
        npz_layout(tmp_path / "e.npz")
    with pytest.raises(ValueError, match="power of two"):
        npz_aligned_bytes(arrays, align=100)

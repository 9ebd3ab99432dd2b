"""Observation maps: the replay store's phase tables against area-averaging each crop."""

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
    crop_observation,
    observation_maps,
    pad_observation,
    phase_tables,
)
from hd_gym.files import npz_aligned_bytes, npz_layout, write_atomic


def _padded_crop(a: np.ndarray, r0: int, c0: int, s: int, value: float) -> np.ndarray:
    """The s x s crop at (r0, c0) of ``a`` surrounded by ``value``: pad wide, then slice."""
    w = s + 2
    big = np.pad(a, w, constant_values=value)
    return big[r0 + w : r0 + w + s, c0 + w : c0 + w + s]


def _maps(rng: np.random.Generator, m: int, nan: bool) -> tuple[np.ndarray, ...]:
    image = rng.integers(0, 256, (m, m)).astype(np.uint8)
    prob = rng.random((m, m)).astype(np.float32)
    ent = (rng.random((m, m)) * LN2).astype(np.float32)
    if nan:
        prob[rng.random((m, m)) < 0.05] = np.nan
    return image, prob, ent


@settings(max_examples=60, deadline=None)
@given(
    factor=st.integers(1, 5),
    obs=st.integers(1, 12),
    extra=st.integers(0, 30),
    seed=st.integers(0, 2**32 - 1),
    nan=st.booleans(),
)
def test_phase_tables_equal_area_averaging_every_crop(
    factor: int, obs: int, extra: int, seed: int, nan: bool
) -> None:
    rng = np.random.default_rng(seed)
    s = factor * obs
    m = s + extra
    image, prob, ent = _maps(rng, m, nan)
    table = phase_tables(image, prob, ent, factor)
    table.flags.writeable = False  # as the store's memory map
    pad = pad_observation(factor, OBS_PAD)
    q = -(-(m + factor - 1) // factor)
    assert table.shape == (factor, factor, q, q, 3) and table.dtype == np.uint8
    # inside, on every border, and wholly outside the level view
    starts = [0, m - s, -s - 1, m + 1, *rng.integers(-s, m, 12).tolist()]
    for r0, c0 in zip(starts, rng.permutation(starts), strict=True):
        crops = [_padded_crop(a, r0, c0, s, v) for a, v in zip((image, prob, ent), OBS_PAD,
                                                               strict=True)]  # fmt: skip
        want = np.stack(observation_maps(*crops, obs), axis=-1)
        got = crop_observation(table, int(r0), int(c0), obs, pad)
        np.testing.assert_array_equal(got, want, err_msg=f"crop at {(r0, c0)}")
        assert not got.flags.writeable


def test_pad_observation_and_bad_input() -> None:
    np.testing.assert_array_equal(pad_observation(4, OBS_PAD), [0, 0, 255])
    with pytest.raises(ValueError, match="factor"):
        phase_tables(np.zeros((8, 8), np.uint8), np.zeros((8, 8), np.float32),
                     np.zeros((8, 8), np.float32), 0)  # fmt: skip
    with pytest.raises(ValueError, match="square"):
        phase_tables(np.zeros((8, 9), np.uint8), np.zeros((8, 9), np.float32),
                     np.zeros((8, 9), np.float32), 2)  # fmt: skip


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

"""The agent's observation maps: a view's image and BICNet maps area-averaged to O x O, in uint8.

:func:`observation_maps` is the definition: what :class:`~hd_gym.envs.bennu_hd.BennuHDEnv`
returns for any view (``cv2.INTER_AREA`` to ``O x O``; P(safe) as ``round(255 p)``, entropy as
``round(255 H / ln 2)``, NaN as 0).

For the replay path the same maps are precomputed for *every* crop position of a level view
at once. With an integer factor ``f = S / O`` each observation pixel is the mean of one
``f x f`` block, and a crop at ``(r0, c0)`` uses the blocks starting at ``(r0 + f i, c0 + f j)``.
The blocks whose starts share the residues ``(r0 mod f, c0 mod f)`` form one *phase*: the level
view downsampled by ``f`` from that offset. :func:`phase_tables` stores the ``f x f`` phases
(the same bytes as the full-resolution map, in uint8), and :func:`crop_observation` cuts a
crop's maps out of one phase with a slice: a step reads ``O x O x 3`` bytes that lie together
instead of area-averaging three ``S x S`` crops. Both agree with :func:`observation_maps` of
the (padded) crop bit for bit (``tests/test_observation.py``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = [
    "LN2",
    "OBS_PAD",
    "crop_observation",
    "crop_window",
    "downsample",
    "observation_maps",
    "pad_observation",
    "phase_tables",
    "table_shape",
    "to_u8",
]

LN2 = math.log(2.0)
#: What a crop is padded with outside its level view: image, P(safe), entropy.
OBS_PAD = (0.0, 0.0, LN2)
_SAFETY_SCALE = np.float32(255.0)
_ENTROPY_SCALE = np.float32(255.0 / LN2)


def downsample(a: np.ndarray, size: int) -> np.ndarray:
    """``a`` (n x n) area-averaged to ``size x size`` (``a`` itself when already that size)."""
    return a if a.shape[0] == size else cv2.resize(a, (size, size), interpolation=cv2.INTER_AREA)


def to_u8(a: np.ndarray) -> np.ndarray:
    """Round a float map already scaled to 0..255 into uint8 (NaN -> 0), clipping."""
    out = np.rint(a, out=a) if a.flags.writeable else np.rint(a)
    np.clip(out, 0.0, 255.0, out=out)
    out[np.isnan(out)] = 0.0  # np.nan_to_num costs 5x more on these small maps
    return out.astype(np.uint8)


def observation_maps(
    image: np.ndarray, prob_safe: np.ndarray, entropy: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``size x size`` uint8 ``image``, ``safety`` and ``entropy`` maps of one view."""
    img = downsample(np.ascontiguousarray(image, np.uint8), size)
    safety = downsample(np.asarray(prob_safe, np.float32), size) * _SAFETY_SCALE
    ent = downsample(np.asarray(entropy, np.float32), size) * _ENTROPY_SCALE
    return img, to_u8(safety), to_u8(ent)


def pad_observation(factor: int, pad: tuple[float, float, float]) -> np.ndarray:
    """(3,) uint8: the observation of one block made only of ``pad`` (image, P(safe), entropy)."""
    f = int(factor)
    blocks = [np.full((f, f), pad[0], np.uint8), np.full((f, f), pad[1], np.float32),
              np.full((f, f), pad[2], np.float32)]  # fmt: skip
    return np.array([m[0, 0] for m in observation_maps(*blocks, 1)], np.uint8)


def table_shape(m: int, factor: int) -> tuple[int, int, int, int, int]:
    """Shape of :func:`phase_tables` of an M x M level view: (f, f, Q, Q, 3) with
    ``Q = ceil((M + f - 1) / f)``, so that every block that overlaps the view is in it."""
    f = int(factor)
    q = -(-(m + f - 1) // f)
    return (f, f, q, q, 3)


def phase_tables(
    image: np.ndarray,
    prob_safe: np.ndarray,
    entropy: np.ndarray,
    factor: int,
    pad: tuple[float, float, float] = OBS_PAD,
) -> np.ndarray:
    """(f, f, Q, Q, 3) uint8 observation blocks of an M x M level view for every crop offset.

    ``table[p, q, i, j]`` holds the (image, safety, entropy) observation of the ``f x f`` block
    starting at row ``f i + p - (f - 1)``, column ``f j + q - (f - 1)`` of the level view, which
    is padded with ``pad`` outside (the values a crop that leaves the view is padded with).
    ``Q`` as in :func:`table_shape`.
    """
    f = int(factor)
    if f < 1:
        raise ValueError(f"factor must be a positive integer, got {factor}")
    m = image.shape[0]
    if image.shape != (m, m) or prob_safe.shape != (m, m) or entropy.shape != (m, m):
        raise ValueError(f"maps must be square and alike, got {image.shape}, {prob_safe.shape}, "
                         f"{entropy.shape}")  # fmt: skip
    lead = f - 1
    shape = table_shape(m, f)
    q = shape[2]
    side = lead + f * q + f  # room for the last phase's last block
    maps = []
    for a, value, dtype in ((image, pad[0], np.uint8), (prob_safe, pad[1], np.float32),
                            (entropy, pad[2], np.float32)):  # fmt: skip
        buf = np.full((side, side), value, dtype)
        buf[lead : lead + m, lead : lead + m] = a
        maps.append(buf)
    table = np.empty(shape, np.uint8)
    for p in range(f):
        for c in range(f):
            subs = [b[p : p + f * q, c : c + f * q] for b in maps]
            for k, obs in enumerate(observation_maps(*subs, q)):
                table[p, c, :, :, k] = obs
    return table


def crop_window(start: int, size: int, total: int) -> tuple[int, int, int, int]:
    """Source ``[a, b)`` in ``[0, total)`` and destination ``[c, d)`` in ``[0, size)`` of a crop
    of ``size`` starting at ``start`` (possibly negative or past the end); empty if ``a >= b``."""
    a, b = max(start, 0), min(start + size, total)
    return a, b, a - start, b - start


def crop_observation(
    table: np.ndarray, r0: int, c0: int, size: int, pad_obs: np.ndarray
) -> np.ndarray:
    """(size, size, 3) uint8 observation of the crop of side ``f * size`` at ``(r0, c0)``.

    ``table`` is :func:`phase_tables` of the level view, ``pad_obs`` its
    :func:`pad_observation`. A read-only slice of ``table`` when the crop's blocks all lie in
    it, else a padded copy.
    """
    f, q = table.shape[0], table.shape[2]
    rr, cc = r0 + f - 1, c0 + f - 1
    i0, j0 = rr // f, cc // f
    phase = table[rr % f, cc % f]
    if 0 <= i0 and i0 + size <= q and 0 <= j0 and j0 + size <= q:
        return phase[i0 : i0 + size, j0 : j0 + size]
    out = np.empty((size, size, 3), np.uint8)
    out[:] = pad_obs
    ra, rb, rc, rd = crop_window(i0, size, q)
    ca, cb, cc_, cd = crop_window(j0, size, q)
    if ra < rb and ca < cb:
        out[rc:rd, cc_:cd] = phase[ra:rb, ca:cb]
    out.flags.writeable = False
    return out

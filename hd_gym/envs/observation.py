"""The agent's observation maps: a view's image and BICNet maps area-averaged to O x O, in uint8.

:func:`observation_maps` is the definition: what :class:`~hd_gym.envs.bennu_hd.BennuHDEnv`
returns for any view (``cv2.INTER_AREA`` to ``O x O``; P(safe) as ``round(255 p)``, entropy as
``round(255 H / ln 2)``, NaN as 0).

For the replay path the same maps are precomputed once per level view: with an integer
factor ``f = S / O`` each observation pixel is the mean of one ``f x f`` block, and a crop whose
origin is a multiple of ``f`` uses exactly the blocks of :func:`lattice_observation` of the
whole level view, so a step reads one ``O x O x 4`` slice (:func:`crop_lattice`) instead of
area-averaging three ``S x S`` crops. It agrees with :func:`observation_maps` of the (padded)
crop bit for bit (``tests/test_observation.py``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = [
    "LN2",
    "OBS_CHANNELS",
    "OBS_PAD",
    "crop_lattice",
    "crop_window",
    "downsample",
    "epistemic_u8",
    "lattice_observation",
    "observation_maps",
    "pad_observation",
    "to_u8",
]

LN2 = math.log(2.0)
#: the observation maps, in the order of the lattice blocks' channels
OBS_CHANNELS = ("image", "safety", "entropy", "epistemic")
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


def epistemic_u8(mutual_info: np.ndarray, size: int) -> np.ndarray:
    """The ``size x size`` uint8 epistemic map: mutual information on [0, ln 2] like entropy."""
    return to_u8(downsample(np.asarray(mutual_info, np.float32), size) * _ENTROPY_SCALE)


def lattice_observation(
    image: np.ndarray, prob_safe: np.ndarray, entropy: np.ndarray, mutual_info: np.ndarray,
    size: int,
) -> np.ndarray:  # fmt: skip
    """(size, size, 4) uint8 observation blocks of a level view: image, safety, entropy and
    epistemic, each the :func:`observation_maps` of the whole view at ``size``.

    With the view's side ``M = f * size`` block ``(i, j)`` is the mean over the pixels
    ``[f i, f i + f) x [f j, f j + f)``, so the observation of any crop whose origin is a
    multiple of ``f`` is a slice of this table, bit for bit (``tests/test_observation.py``).
    """
    maps = observation_maps(image, prob_safe, entropy, size)
    return np.ascontiguousarray(np.stack([*maps, epistemic_u8(mutual_info, size)], axis=-1))


def pad_observation(factor: int, pad: tuple[float, float, float] = OBS_PAD) -> np.ndarray:
    """(4,) uint8: the observation of one block made only of ``pad`` (image, P(safe),
    entropy; mutual information 0)."""
    f = int(factor)
    blocks = [np.full((f, f), pad[0], np.uint8), np.full((f, f), pad[1], np.float32),
              np.full((f, f), pad[2], np.float32), np.zeros((f, f), np.float32)]  # fmt: skip
    return lattice_observation(*blocks, 1)[0, 0].copy()


def crop_window(start: int, size: int, total: int) -> tuple[int, int, int, int]:
    """Source ``[a, b)`` in ``[0, total)`` and destination ``[c, d)`` in ``[0, size)`` of a crop
    of ``size`` starting at ``start`` (possibly negative or past the end); empty if ``a >= b``."""
    a, b = max(start, 0), min(start + size, total)
    return a, b, a - start, b - start


def crop_lattice(table: np.ndarray, i0: int, j0: int, size: int, pad: object) -> np.ndarray:
    """The ``size x size`` window at entry ``(i0, j0)`` of a 2-D (or more) lattice array.

    A read-only slice when the window lies inside ``table``, else a read-only copy padded
    with ``pad`` (a scalar or one entry's values).
    """
    q0, q1 = table.shape[:2]
    if 0 <= i0 and i0 + size <= q0 and 0 <= j0 and j0 + size <= q1:
        return table[i0 : i0 + size, j0 : j0 + size]
    out = np.empty((size, size) + table.shape[2:], table.dtype)
    out[...] = pad
    ra, rb, rc, rd = crop_window(i0, size, q0)
    ca, cb, cc, cd = crop_window(j0, size, q1)
    if ra < rb and ca < cb:
        out[rc:rd, cc:cd] = table[ra:rb, ca:cb]
    out.flags.writeable = False
    return out

"""The ALHAT ground truth of one scene at DEM resolution, as the env scores a touchdown.

:class:`TruthMap` is the single definition shared by the live and the replay sources: a
touchdown at site-frame ``(x, y)`` is scored by the DEM cell nearest it (``np.rint`` of the
cell coordinates, as :meth:`hd_gym.scene.Scene.cell_of`); off the grid or on a cell ALHAT
could not evaluate (``valid`` False) it has no answer (None). :meth:`TruthMap.expected_safety`
is the probability that a touchdown aimed at a point lands on a safe cell under the env's
Gaussian navigation error: the exact sum over cells of the bivariate normal mass of each cell's
square, which is what an oracle that knows the truth and the dispersion maximises.

The replay store keeps the map bit-packed (:func:`pack` / :func:`unpack`): 2 bits per cell.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["TruthMap", "pack", "unpack"]

#: half-width of the window summed by expected_safety, in standard deviations
WINDOW_SIGMAS = 6.0


def pack(mask: np.ndarray) -> np.ndarray:
    """A 2-D bool mask bit-packed along rows (``np.packbits(axis=1)``)."""
    return np.packbits(np.asarray(mask, bool), axis=1)


def unpack(bits: np.ndarray, width: int) -> np.ndarray:
    """The bool mask of :func:`pack` (``width`` columns)."""
    return np.unpackbits(np.asarray(bits, np.uint8), axis=1, count=int(width)).astype(bool)


class TruthMap:
    """ALHAT truth on a DEM grid: ``safe`` and ``valid`` (H, W) bool, cell (i, j) at
    ``(x0 + j * resolution, y0 + i * resolution)``; ``safe`` implies ``valid``.

    Kept bit-packed (:func:`pack`): :meth:`packed` wraps a replay store's bits without
    unpacking them (a lookup reads one byte, :meth:`expected_safety` unpacks a window), and
    :attr:`safe` / :attr:`valid` unpack on first use.
    """

    def __init__(self, safe: np.ndarray, valid: np.ndarray, x0: float, y0: float,
                 resolution: float) -> None:  # fmt: skip
        safe, valid = np.asarray(safe, bool), np.asarray(valid, bool)
        if safe.shape != valid.shape or safe.ndim != 2:
            raise ValueError(f"safe {safe.shape} and valid {valid.shape} must be one 2-D shape")
        self._init(pack(safe & valid), pack(valid), safe.shape, x0, y0, resolution)
        self._safe, self._valid = safe & valid, valid

    @classmethod
    def packed(cls, safe_bits: np.ndarray, valid_bits: np.ndarray, width: int, x0: float,
               y0: float, resolution: float) -> TruthMap:  # fmt: skip
        """A map over :func:`pack`-ed ``safe`` and ``valid`` bits of ``width`` columns."""
        tm = cls.__new__(cls)
        shape = (int(safe_bits.shape[0]), int(width))
        tm._init(safe_bits, valid_bits, shape, x0, y0, resolution)
        return tm

    def _init(self, sb: np.ndarray, vb: np.ndarray, shape: tuple[int, int], x0: float,
              y0: float, resolution: float) -> None:  # fmt: skip
        self.safe_bits, self.valid_bits = sb, vb
        self._shape = (int(shape[0]), int(shape[1]))
        self.x0, self.y0, self.resolution = float(x0), float(y0), float(resolution)
        self._safe = self._valid = None

    @property
    def safe(self) -> np.ndarray:
        """(H, W) bool: the cell is truly safe (unpacked on first use)."""
        if self._safe is None:
            self._safe = unpack(self.safe_bits, self._shape[1])
        return self._safe

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: ALHAT has an answer for the cell (unpacked on first use)."""
        if self._valid is None:
            self._valid = unpack(self.valid_bits, self._shape[1])
        return self._valid

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape (rows, columns)."""
        return self._shape

    @staticmethod
    def _bit(bits: np.ndarray, i: int, j: int) -> bool:
        return bool((int(bits[i, j >> 3]) >> (7 - (j & 7))) & 1)

    def _window(self, i0: int, i1: int, j0: int, j1: int) -> np.ndarray:
        """``safe[i0:i1, j0:j1]`` as float64, unpacking only those bytes."""
        if self._safe is not None:
            return self._safe[i0:i1, j0:j1].astype(np.float64)
        b0 = j0 >> 3
        block = np.unpackbits(self.safe_bits[i0:i1, b0 : ((j1 - 1) >> 3) + 1], axis=1)
        return block[:, j0 - 8 * b0 : j1 - 8 * b0].astype(np.float64)

    def cell(self, x: float, y: float) -> tuple[int, int] | None:
        """The DEM cell (i, j) nearest ``(x, y)``, or None off the grid (or not finite)."""
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        j = int(np.rint((x - self.x0) / self.resolution))
        i = int(np.rint((y - self.y0) / self.resolution))
        h, w = self.shape
        return (i, j) if 0 <= i < h and 0 <= j < w else None

    def safe_at(self, xy: np.ndarray) -> bool | None:
        """Truth at the DEM cell nearest ``xy``: True / False, None off the map or invalid."""
        ij = self.cell(float(xy[0]), float(xy[1]))
        if ij is None or not self._bit(self.valid_bits, *ij):
            return None
        return self._bit(self.safe_bits, *ij)

    def expected_safety(self, xy: np.ndarray, sigma_m: float) -> np.ndarray:
        """P(the cell hit by ``xy + N(0, sigma^2 I)`` is safe), for ``xy`` (n, 2) -> (n,).

        Invalid and off-grid cells count as not safe. ``sigma_m = 0``: ``safe_at`` as 0/1.
        """
        pts = np.atleast_2d(np.asarray(xy, np.float64))
        out = np.zeros(len(pts))
        s = float(sigma_m)
        if s <= 0.0:
            for n, p in enumerate(pts):
                out[n] = 1.0 if self.safe_at(p) else 0.0
            return out
        from scipy.special import ndtr  # lazily: the replay step path never needs scipy

        res = self.resolution
        half = int(math.ceil(WINDOW_SIGMAS * s / res)) + 1
        h, w = self.shape
        k = np.arange(-half, half + 1)
        for n, (x, y) in enumerate(pts):
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            u, v = (x - self.x0) / res, (y - self.y0) / res
            if not (-half - 1 < u < w + half and -half - 1 < v < h + half):
                continue  # the window misses the grid (and rint(u) could overflow int64)
            jc, ic = int(np.rint(u)), int(np.rint(v))
            jj, ii = jc + k, ic + k
            # mass of cell j: the normal's mass on [j - 1/2, j + 1/2) in cell units
            wx = ndtr((jj + 0.5 - u) * res / s) - ndtr((jj - 0.5 - u) * res / s)
            wy = ndtr((ii + 0.5 - v) * res / s) - ndtr((ii - 0.5 - v) * res / s)
            cj = (jj >= 0) & (jj < w)
            ci = (ii >= 0) & (ii < h)
            if not (cj.any() and ci.any()):
                continue
            block = self._window(int(ii[ci][0]), int(ii[ci][-1]) + 1, int(jj[cj][0]),
                                 int(jj[cj][-1]) + 1)  # fmt: skip
            out[n] = float(wy[ci] @ block @ wx[cj])
        return out

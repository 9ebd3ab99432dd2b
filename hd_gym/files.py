"""Writing files so that nothing is lost and the same content gives the same bytes.

Every file the project writes goes through :func:`write_atomic` (a temporary file in the
target directory, then ``os.replace``), so an interrupted run never leaves a half-written
file under the final name. :func:`json_bytes` and :func:`npz_bytes` serialise
deterministically (sorted keys, fixed zip timestamps), so identical inputs give
byte-identical outputs.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np


class FileError(ValueError):
    """A file is missing or unreadable; ``path`` names it (subclasses say what kind)."""

    kind = "file"

    def __init__(self, path: str | os.PathLike[str], reason: str = "missing or corrupt") -> None:
        self.path = Path(path)
        super().__init__(f"{self.kind} {self.path}: {reason}")


def write_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, with the usual (umask) permissions."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars/arrays as Python types and non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    return value


def json_bytes(obj: dict) -> bytes:
    """Deterministic, human-readable JSON (sorted keys, 2-space indent, final newline)."""
    return (json.dumps(jsonable(obj), indent=2, sort_keys=True) + "\n").encode()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A compressed npz with fixed timestamps (``np.savez_compressed`` stamps the time)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            body = io.BytesIO()
            np.lib.format.write_array(body, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, body.getvalue())
    return buf.getvalue()


# ------------------------------------------------------------- memory-mappable npz packs

_LOCAL_HEADER = 30  # bytes of a zip local file header before the name and the extra field
_PAD_FIELD_ID = 0xD935  # zip extra field used for alignment padding (as Android's zipalign)


def npz_aligned_bytes(arrays: dict[str, np.ndarray], align: int = 4096) -> bytes:
    """An uncompressed npz whose array data start on multiples of ``align`` bytes, so that one
    memory map of the file serves every array.

    ``np.load`` reads it like any npz; :func:`npz_layout` finds where each array lies. Member
    order and bytes are deterministic (fixed timestamps). Write it with :func:`write_atomic`.
    """
    if align < 64 or align & (align - 1):
        raise ValueError(f"align must be a power of two >= 64, got {align}")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            arr = np.ascontiguousarray(arr)
            body = io.BytesIO()
            np.lib.format.write_array(body, arr, allow_pickle=False)
            data = body.getbuffer()
            header_len = len(data) - arr.nbytes
            fname = f"{name}.npy"
            start = buf.tell() + _LOCAL_HEADER + len(fname.encode()) + 4 + header_len
            pad = -start % align
            info = zipfile.ZipInfo(fname, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED
            info.extra = (
                _PAD_FIELD_ID.to_bytes(2, "little") + pad.to_bytes(2, "little") + (b"\0" * pad)
            )
            zf.writestr(info, data)
    return buf.getvalue()


def npz_layout(path: str | os.PathLike[str]) -> dict[str, tuple[int, tuple[int, ...], np.dtype]]:
    """``{name: (data offset, shape, dtype)}`` of the uncompressed C-order arrays of an npz.

    ValueError (naming the member) for a compressed, Fortran-order or truncated member or a
    file that is not a zip; the offsets point into the file, for ``np.frombuffer`` over a
    memory map of it.
    """
    path = Path(path)
    out: dict[str, tuple[int, tuple[int, ...], np.dtype]] = {}
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh, zipfile.ZipFile(fh) as zf:
            for info in zf.infolist():
                name = info.filename.removesuffix(".npy")
                if info.compress_type != zipfile.ZIP_STORED:
                    raise ValueError(f"{name}: compressed (cannot be memory-mapped)")
                fh.seek(info.header_offset)
                local = fh.read(_LOCAL_HEADER)
                if len(local) < _LOCAL_HEADER or local[:4] != b"PK\x03\x04":
                    raise ValueError(f"{name}: bad local header")
                n = int.from_bytes(local[26:28], "little")
                m = int.from_bytes(local[28:30], "little")
                start = info.header_offset + _LOCAL_HEADER + n + m
                fh.seek(start)
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
                else:
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
                if fortran:
                    raise ValueError(f"{name}: Fortran order")
                offset = fh.tell()
                nbytes = int(np.prod(shape)) * dtype.itemsize
                if offset - start + nbytes != info.file_size or offset + nbytes > size:
                    raise ValueError(f"{name}: {dtype}{tuple(shape)} does not fit its member "
                                     "(truncated)")  # fmt: skip
                out[name] = (offset, tuple(int(s) for s in shape), dtype)
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ValueError(f"{path.name}: unreadable ({exc})") from exc
    return out

"""Per-frame scalars fed to BICNet as constant input planes (beyond the paper).

A monocular frame does not say its own scale: the boulder population is close to a power law,
so a field of clasts looks much the same at 5 and at 16 cm a pixel, while the hazard (a 35 cm
lander's footprint, a height above its plane) is fixed in metres. A lander knows its altitude
and hence the ground sample distance (GSD) of its frame. ``condition=("gsd",)`` gives the
network that number: the image is followed by one channel holding the encoded GSD in every
pixel, so BICNet's input has ``1 + len(condition)`` channels and nothing else changes.

Encoding: ``gsd``: the log GSD mapped linearly from [5 mm, 50 cm] to [0, 1] (clipped), so the
planes stay in the [0, 1] range that :func:`perception.mc_predict` checks for float inputs.

Directions. Whether smooth ground is too steep depends on where gravity points, and shading
tells a slope only to a network that knows where the light comes from; a lander knows both
(its attitude, the ephemeris). ``sun`` (the unit vector towards the sun) and ``up`` (against
gravity: the site's +z) are given in the camera frame (+x along the image columns, +y down the
rows, +z along the boresight), three planes each, every component ``c`` encoded as
``(c + 1) / 2``. Their first two components live in the image plane, so a flip or a quarter
turn of the image must turn them too: :func:`spatial_matrix` measures what a spatial operation
does to image directions and :func:`turned` applies it to encoded values (training's
augmentation and :func:`perception.mc_predict`'s dihedral views both do).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["CONDITIONS", "GSD_RANGE_M", "WIDTHS", "camera_vectors", "check_condition",
           "condition_values", "conditioned", "direction_pairs", "encode_gsd", "model_input",
           "plane_count", "spatial_matrix", "turned", "view_metadata"]  # fmt: skip

CONDITIONS: tuple[str, ...] = ("gsd", "sun", "up")
# planes per condition: the GSD is a scalar, the directions are 3-vectors in the camera frame
WIDTHS: dict[str, int] = {"gsd": 1, "sun": 3, "up": 3}
GSD_RANGE_M: tuple[float, float] = (0.005, 0.5)


def check_condition(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` as a tuple, each a known condition and none twice (ValueError otherwise)."""
    out = tuple(str(n) for n in names)
    bad = [n for n in out if n not in CONDITIONS]
    if bad:
        raise ValueError(f"unknown condition(s) {', '.join(map(repr, bad))}; "
                         f"choose from {', '.join(CONDITIONS)}")  # fmt: skip
    if len(set(out)) != len(out):
        raise ValueError(f"a condition is named twice in {out!r}")
    return out


def plane_count(names: Sequence[str]) -> int:
    """How many input planes the conditions ``names`` fill (1 for ``gsd``, 3 per direction)."""
    return sum(WIDTHS[n] for n in check_condition(names))


def direction_pairs(names: Sequence[str]) -> list[tuple[int, int]]:
    """(x, y) plane indices, counted among the condition planes, of each direction's in-image
    components: the planes a flip or a turn of the image must turn."""
    out, at = [], 0
    for n in check_condition(names):
        if n in ("sun", "up"):
            out.append((at, at + 1))
        at += WIDTHS[n]
    return out


def camera_vectors(frame: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """``{"sun": ..., "up": ...}``: the unit vectors towards the sun and against gravity in the
    camera frame of ``frame`` (a frame's JSON: ``pose.rotation``, site-from-camera, and
    ``sun`` with ``incidence_deg`` and ``azimuth_deg``)."""
    from hd_gym.scene import Sun

    try:
        rot = np.asarray(frame["pose"]["rotation"], np.float64)
        sun = Sun(float(frame["sun"]["incidence_deg"]), float(frame["sun"]["azimuth_deg"]))
    except (KeyError, TypeError) as exc:
        raise ValueError("conditioning on the sun or gravity direction needs the frame's pose "
                         "('pose': {'rotation': 3x3 site-from-camera}) and sun ('sun': "
                         "{'incidence_deg', 'azimuth_deg'}), as a dataset frame's JSON holds "
                         f"them; missing {exc}") from exc  # fmt: skip
    if rot.shape != (3, 3) or not np.all(np.isfinite(rot)):
        raise ValueError(f"the frame's pose rotation must be a finite 3x3 matrix, got {rot!r}")
    up = rot.T @ np.array([0.0, 0.0, 1.0])
    return {"sun": rot.T @ np.asarray(sun.direction, np.float64), "up": up}


def spatial_matrix(op: Callable[[Any], Any], size: int = 3) -> np.ndarray:
    """The 2 x 2 matrix ``M`` of a spatial operation ``op`` on (..., H, W) tensors (a flip, a
    turn, a transpose): an image direction ``(x, y)`` (x along the columns, y down the rows)
    becomes ``M @ (x, y)``. Measured by moving a marked pixel of a ``size`` x ``size`` image."""
    import torch

    c = size // 2
    out = np.zeros((2, 2))
    for j, (dy, dx) in enumerate(((0, 1), (1, 0))):  # the unit x and y steps from the centre
        img = torch.zeros(1, size, size)
        img[0, c + dy, c + dx] = 1.0
        moved = op(img)[0]
        if tuple(moved.shape) != (size, size):
            raise ValueError(f"op must keep a {size} x {size} image square, got {moved.shape}")
        y, x = divmod(int(torch.argmax(moved)), size)
        out[:, j] = (x - c, y - c)
    return out


def turned(values: Any, names: Sequence[str], matrix: Any) -> Any:
    """Encoded condition ``values`` ((k,) or (N, k), numpy or torch) with each direction's
    in-image components turned by ``matrix`` (2 x 2, or (N, 2, 2) per row): what the planes
    of an image hold after the spatial operation whose :func:`spatial_matrix` it is."""
    import torch

    pairs = direction_pairs(names)
    if not pairs:
        return values
    is_torch = isinstance(values, torch.Tensor)
    v = values.detach().cpu().numpy() if is_torch else np.asarray(values, np.float32)
    v = np.array(v, np.float32, copy=True)
    flat = v.reshape(-1, v.shape[-1])
    m = np.asarray(matrix, np.float64)
    m = np.broadcast_to(m, (flat.shape[0], 2, 2)) if m.ndim == 2 else m
    for ix, iy in pairs:
        xy = 2.0 * flat[:, [ix, iy]].astype(np.float64) - 1.0
        flat[:, [ix, iy]] = (np.einsum("nij,nj->ni", m, xy) + 1.0) / 2.0
    out = flat.reshape(v.shape)
    if is_torch:
        return torch.as_tensor(out, dtype=values.dtype, device=values.device)
    return out


def encode_gsd(gsd_m: float) -> float:
    """The GSD (m/px) as the plane value in [0, 1]: log-linear over :data:`GSD_RANGE_M`."""
    g = float(gsd_m)
    if not (math.isfinite(g) and g > 0):
        raise ValueError(f"the GSD must be a positive number of metres per pixel, got {gsd_m!r}")
    lo, hi = (math.log(v) for v in GSD_RANGE_M)
    return min(1.0, max(0.0, (math.log(g) - lo) / (hi - lo)))


def condition_values(names: Sequence[str], frame: Mapping[str, Any]) -> np.ndarray:
    """The encoded plane values of one frame, from its metadata (``gsd_m`` for ``gsd``; the
    pose and the sun for ``sun`` and ``up``, :func:`camera_vectors`), :func:`plane_count` long.

    ``frame``: a dataset manifest's frame entry, a frame's JSON or any mapping with the keys.
    """
    out: list[float] = []
    vectors = None
    for name in check_condition(names):
        if name == "gsd":
            if "gsd_m" not in frame:
                raise ValueError("conditioning on the GSD needs the frame's 'gsd_m' (metres per "
                                 "pixel); pass it with the image")  # fmt: skip
            out.append(encode_gsd(frame["gsd_m"]))
        else:
            vectors = camera_vectors(frame) if vectors is None else vectors
            out.extend(float(np.clip((c + 1.0) / 2.0, 0.0, 1.0)) for c in vectors[name])
    return np.asarray(out, np.float32)


def view_metadata(gsd_m: float, pose: Any = None, sun: Any = None) -> dict[str, Any]:
    """The frame metadata :func:`condition_values` reads, for a view rendered at ``gsd_m`` with
    an :class:`hd_gym.camera.Pose` ``pose`` and an :class:`hd_gym.scene.Sun` ``sun`` (both or
    neither; without them only ``gsd`` can be read)."""
    meta: dict[str, Any] = {"gsd_m": float(gsd_m)}
    if pose is not None and sun is not None:
        meta["pose"] = {"rotation": np.asarray(pose.rotation).tolist()}
        meta["sun"] = sun.to_dict()
    return meta


def conditioned(image: Any, values: Any) -> Any:
    """The image with one constant plane per value appended as channels.

    numpy: a uint8 (H, W) image (scaled by 1/255) or a float one in [0, 1] -> float32
    (H, W, 1 + k), the channel-last layout :func:`perception.mc_predict` reads. torch:
    (N, 1, H, W) images with (N, k) values -> (N, 1 + k, H, W).
    With no values the image is returned unchanged.
    """
    import torch

    if isinstance(image, torch.Tensor):
        v = torch.as_tensor(values, dtype=image.dtype, device=image.device)
        if v.numel() == 0:
            return image
        if image.dim() != 4 or v.dim() != 2 or v.shape[0] != image.shape[0]:
            raise ValueError(f"expected (N, C, H, W) images and (N, k) values, got "
                             f"{tuple(image.shape)} and {tuple(v.shape)}")  # fmt: skip
        n, _, h, w = image.shape
        return torch.cat([image, v[:, :, None, None].expand(n, v.shape[1], h, w)], dim=1)
    v = np.asarray(values, np.float32).reshape(-1)
    img = np.asarray(image)
    if v.size == 0:
        return img
    if img.ndim != 2:
        raise ValueError(f"expected a 2-D grey image, got shape {img.shape}")
    base = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    planes = np.broadcast_to(v, (*base.shape, v.size))
    return np.concatenate([base[..., None], planes], axis=-1)


def model_input(model: Any, image: np.ndarray, frame: Mapping[str, Any] | None = None) -> Any:
    """What ``model`` reads for a grey ``image``: the image itself, or for a conditioned model
    (``model.condition``) the image with its planes, from the frame's metadata ``frame``.

    ValueError when the model is conditioned and ``frame`` is missing or lacks a value.
    """
    names = tuple(getattr(model, "condition", ()) or ())
    if not names:
        return image
    if frame is None:
        raise ValueError(f"this BICNet is conditioned on {', '.join(names)}: pass the frame's "
                         f"metadata (e.g. {{'gsd_m': 0.08}}) with the image")  # fmt: skip
    return conditioned(image, condition_values(names, frame))

"""Monte Carlo dropout inference for :class:`perception.bicnet.BICNet`.

:func:`mc_predict` runs the deterministic prefix of the network once and its stochastic
remainder ``T`` times (the ``T`` copies stacked along the batch dimension), with Dropout2d masks
drawn from a private :class:`torch.Generator`, so the same seed gives the same result and torch's
global RNG is never touched. :func:`mc_predict_plain` is the reference: ``T`` full forward passes
with the same masks. Both return an :class:`MCResult` with the mean probability of the safe class
(class 1), the predictive entropy and the mutual information (BALD).

Beyond the paper, ``views`` spreads the ``T`` passes over a dihedral test-time ensemble: pass
``t`` sees the image under symmetry ``t mod V`` of :data:`DIHEDRAL` (flips, half and quarter
turns), and its output is mapped back before the passes are pooled. The labels (slope and
roughness) do not depend on the image's orientation, and training augments with the same
symmetries, so each view is an equally valid reading of the frame; pooling them averages out
what the network reads from the image's orientation rather than from the terrain.

``shifts`` spreads them over phases of the logit grid as well. BICNet reads its logits off a
grid ``model.grid_stride`` pixels apart (8 for the paper's head, 4 for the hires head) and
upsamples them bilinearly, so what it can say between two grid points is an interpolation. A
pass that sees the image shifted by half a grid cell (:data:`SHIFT_PHASES`: none, both axes,
then each axis alone; reflected past the edge) reads the terrain at the points halfway between,
and its output, shifted back, fills them in. A shift by a whole cell would only repeat the
grid. The views and phases form ``V * P`` transforms; pass ``t`` sees transform ``t mod (V *
P)``, the view varying fastest.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from perception.bicnet import SHIFTS, BICNet, check_shifts, check_views, fold_batchnorm, mc_dropout
from perception.condition import direction_pairs, plane_count, spatial_matrix, turned

__all__ = [
    "DIHEDRAL",
    "SHIFT_PHASES",
    "MCResult",
    "mc_predict",
    "mc_predict_plain",
    "mc_predict_tiled",
    "screen",
    "tile_origins",
    "tile_weight",
]

LN2 = math.log(2.0)
SAFE_CLASS = 1


@dataclass
class MCResult:
    """MC-dropout prediction: (H, W) float32 maps for one image, (N, H, W) for a batch.

    ``prob_safe`` is the MC mean probability of class 1 (safe), ``entropy`` the predictive entropy
    of the mean distribution in nats (0..ln K), ``mutual_info`` the BALD score (entropy minus the
    mean per-pass entropy, 0..entropy) and ``samples`` the number of stochastic passes T.
    """

    prob_safe: np.ndarray
    entropy: np.ndarray
    mutual_info: np.ndarray
    samples: int


def _as_batch(model: BICNet, image: np.ndarray | Tensor) -> tuple[Tensor, bool]:
    """Convert ``image`` to a float32 (N, C, H, W) tensor in [0, 1]; also return 'single'.

    numpy: (H, W), (N, H, W) for 1-channel models, (H, W, C) or (N, H, W, C); tensors: (H, W),
    (N, H, W) for 1-channel models, (C, H, W) or (N, C, H, W). uint8 is scaled by 1/255; floats
    must lie in [0, 1].
    """
    c = model.in_channels
    names = tuple(getattr(model, "condition", ()) or ())
    if names and np.ndim(image) == 2:
        raise ValueError(
            f"this BICNet is conditioned on {', '.join(names)} ({c} input channels): pass "
            "perception.condition.model_input(model, image, frame_metadata)"
        )
    if isinstance(image, np.ndarray):
        shape = tuple(image.shape)
        if image.dtype == np.uint8:
            t = torch.from_numpy(np.ascontiguousarray(image)).float().div_(255.0)
        elif np.issubdtype(image.dtype, np.floating):
            t = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))
        else:
            raise ValueError(f"image dtype must be uint8 or floating, got {image.dtype}")
        if t.dim() == 3 and c == 1 and shape[-1] in (3, 4):
            raise ValueError(
                f"image of shape {shape} looks like RGB(A) but the model has 1 channel"
            )
        # numpy images are channel-last: (H, W, C) and (N, H, W, C) become channel-first
        if t.dim() == 3 and c > 1:
            if shape[-1] != c:
                raise ValueError(f"image of shape {shape} does not have {c} channels (H, W, C)")
            t = t.permute(2, 0, 1)
        elif t.dim() == 4:
            if shape[-1] != c:
                raise ValueError(f"image of shape {shape} does not have {c} channels (N,H,W,C)")
            t = t.permute(0, 3, 1, 2)
    elif isinstance(image, Tensor):
        shape = tuple(image.shape)
        if image.dtype == torch.uint8:
            t = image.float() / 255.0
        elif image.is_floating_point():
            t = image.float()
        else:
            raise ValueError(f"image dtype must be uint8 or floating, got {image.dtype}")
    else:
        raise ValueError(f"image must be a numpy array or torch tensor, got {type(image).__name__}")
    # channel-first from here: (H, W), (N, H, W) for 1-channel models, (C, H, W), (N, C, H, W)
    if t.dim() == 2:
        if c != 1:
            raise ValueError(f"a 2-D image {shape} needs a 1-channel model (model has {c})")
        t, single = t[None, None], True
    elif t.dim() == 3:
        if c == 1:
            t, single = t[:, None], False
        elif t.shape[0] == c:
            t, single = t[None], True
        else:
            raise ValueError(f"image of shape {shape} does not have {c} channels (C, H, W)")
    elif t.dim() == 4:
        if t.shape[1] != c:
            raise ValueError(f"image of shape {shape} does not have {c} channels (N,C,H,W)")
        single = False
    else:
        raise ValueError(f"image must be 2-D, 3-D or 4-D, got shape {shape}")
    if t.is_floating_point() and t.numel():
        lo, hi = float(t.min()), float(t.max())
        if not (0.0 <= lo and hi <= 1.0):  # also rejects NaN
            raise ValueError(f"float image values must lie in [0, 1], got [{lo}, {hi}]")
    model.check_input(t)
    return t, single


def _sample_masks(model: BICNet, samples: int, n: int, seed: int | None) -> list[Tensor]:
    """Per dropout site, a (T, N, C) mask drawn from a private generator, scaled by 1/(1-p)."""
    gen = torch.Generator(device="cpu")
    if seed is None:
        gen.seed()
    else:
        gen.manual_seed(int(seed))
    masks = []
    for site in model.dropout_sites:
        keep = 1.0 - site.p
        u = torch.rand((samples, n, site.channels), generator=gen)
        masks.append((u < keep).float() / keep)
    return masks


@contextmanager
def _masks_set(model: BICNet, masks: list[Tensor]) -> Iterator[None]:
    """Install (N', C) masks on the dropout sites for the duration of the block."""
    try:
        for site, m in zip(model.dropout_sites, masks, strict=True):
            site.mask = m[:, :, None, None]
        yield
    finally:
        for site in model.dropout_sites:
            site.mask = None


def _summarise(logits: Tensor, samples: int, n: int, single: bool) -> MCResult:
    """Reduce (T*N, K, H, W) logits (sample-major) to an :class:`MCResult`."""
    probs = torch.softmax(logits.float(), dim=1)
    probs = probs.reshape(samples, n, *probs.shape[1:])
    mean = probs.mean(dim=0)  # (N, K, H, W)
    entropy = -torch.xlogy(mean, mean).sum(dim=1)
    per_pass = -torch.xlogy(probs, probs).sum(dim=2).mean(dim=0)
    mi = torch.minimum((entropy - per_pass).clamp_(min=0.0), entropy)
    prob_safe = mean[:, SAFE_CLASS]
    out = [a.contiguous().cpu().numpy().astype(np.float32) for a in (prob_safe, entropy, mi)]
    if single:
        out = [a[0] for a in out]
    return MCResult(prob_safe=out[0], entropy=out[1], mutual_info=out[2], samples=samples)


def _flip_w(x: Tensor) -> Tensor:
    return x.flip(-1)


def _flip_h(x: Tensor) -> Tensor:
    return x.flip(-2)


def _half_turn(x: Tensor) -> Tensor:
    return x.flip(-2, -1)


def _transpose(x: Tensor) -> Tensor:
    return x.transpose(-2, -1)


def _turn(x: Tensor) -> Tensor:
    return torch.rot90(x, 1, (-2, -1))


def _turn_back(x: Tensor) -> Tensor:
    return torch.rot90(x, -1, (-2, -1))


def _anti_transpose(x: Tensor) -> Tensor:
    return x.transpose(-2, -1).flip(-2, -1)


def _identity(x: Tensor) -> Tensor:
    return x


# The symmetries of a square as (name, forward, inverse) on the last two axes, ordered so that the
# first 1, 2 and 4 form groups that keep an H x W image H x W (identity; a left-right flip; the
# two flips and the half turn); the last four swap the axes and need a square image.
DIHEDRAL: tuple[tuple[str, Callable[[Tensor], Tensor], Callable[[Tensor], Tensor]], ...] = (
    ("identity", _identity, _identity),
    ("flip_w", _flip_w, _flip_w),
    ("flip_h", _flip_h, _flip_h),
    ("half_turn", _half_turn, _half_turn),
    ("transpose", _transpose, _transpose),
    ("quarter_turn", _turn, _turn_back),
    ("three_quarter_turn", _turn_back, _turn),
    ("anti_transpose", _anti_transpose, _anti_transpose),
)


def _resolve_views(model: BICNet, views: int | None, samples: int, shape: tuple[int, ...]) -> int:
    """The number of dihedral views the ``samples`` passes use: ``views`` (default the model's),
    at most ``samples``; ValueError when it needs a square image and ``shape`` is not."""
    v = check_views(model.views if views is None else views)
    v = min(v, samples)
    if v > 4 and shape[-1] != shape[-2]:
        raise ValueError(
            f"{v} dihedral views include quarter turns, which need a square image; got "
            f"{shape[-2]} x {shape[-1]}: pass views=4 (flips and the half turn) or a square image"
        )
    return v


# Phases of the logit grid, in half cells (dy, dx): the first 1, 2 and 4 are the ``shifts``.
SHIFT_PHASES: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (1, 0), (0, 1))


def _resolve_shifts(model: BICNet, shifts: int | None, samples: int, views: int) -> int:
    """The number of grid phases: ``shifts`` (default the model's), reduced to the largest of
    :data:`~perception.bicnet.SHIFTS` that leaves every transform at least one of the
    ``samples`` passes (``views * shifts <= samples``)."""
    p = check_shifts(model.shifts if shifts is None else shifts)
    return max(s for s in SHIFTS if s <= p and views * s <= samples)


def _shift(x: Tensor, dy: int, dx: int) -> Tensor:
    """``out[..., i, j] = x[..., i + dy, j + dx]``, reflected past the bottom and right edges."""
    if not dy and not dx:
        return x
    lead, (h, w) = x.shape[:-2], x.shape[-2:]
    y = torch.nn.functional.pad(x.reshape(-1, 1, h, w), (0, dx, 0, dy), mode="reflect")
    return y[..., dy:, dx:].reshape(*lead, h, w)


def _unshift(x: Tensor, dy: int, dx: int) -> Tensor:
    """The inverse of :func:`_shift` on outputs: ``out[..., i, j] = x[..., i - dy, j - dx]``,
    the first rows and columns repeating the edge."""
    if not dy and not dx:
        return x
    lead, (h, w) = x.shape[:-2], x.shape[-2:]
    y = torch.nn.functional.pad(x.reshape(-1, 1, h, w), (dx, 0, dy, 0), mode="replicate")
    return y[..., :h, :w].reshape(*lead, h, w)


Transform = tuple[Callable[[Tensor], Tensor], Callable[[Tensor], Tensor]]


def _directed(model: BICNet, fwd: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    """``fwd``, followed for a model conditioned on directions (``sun``, ``up``) by turning
    their constant planes' in-image components as ``fwd`` turns the image."""
    names = tuple(getattr(model, "condition", ()) or ())
    pairs = direction_pairs(names)
    mat = spatial_matrix(fwd) if pairs else np.eye(2)
    if np.array_equal(mat, np.eye(2)):
        return fwd
    base = model.in_channels - plane_count(names)

    def turned_fwd(x: Tensor) -> Tensor:
        y = fwd(x).clone()
        values = turned(y[:, base:, 0, 0], names, mat)  # the planes are constant
        y[:, base:] = values[:, :, None, None]
        return y

    return turned_fwd


def _transforms(model: BICNet, views: int, shifts: int) -> list[Transform]:
    """(forward, inverse) of the ``views * shifts`` transforms, view-major within each phase:
    transform ``p * V + v`` shifts the image by phase ``p`` and then applies symmetry ``v``
    (turning the planes of direction conditions with it, :func:`_directed`)."""
    half = model.grid_stride // 2
    fwds = [(_directed(model, fwd), inv) for _, fwd, inv in DIHEDRAL[:views]]
    return [(lambda x, f=fwd, a=py * half, b=px * half: f(_shift(x, a, b)),
             lambda o, g=inv, a=py * half, b=px * half: _unshift(g(o), a, b))
            for py, px in SHIFT_PHASES[:shifts] for fwd, inv in fwds]  # fmt: skip


def _plan(
    model: BICNet,
    x: Tensor,
    samples: int,
    seed: int | None,
    views: int | None,
    shifts: int | None,
    dev: torch.device,
) -> tuple[list[Transform], int, list[Tensor]]:
    """What both MC paths share: the transforms of the (N, C, H, W) batch ``x``, the rounds of
    passes over them and each dropout site's masks, (rounds, K*N, C) transform-major."""
    v = _resolve_views(model, views, samples, tuple(x.shape))
    tf = _transforms(model, v, _resolve_shifts(model, shifts, samples, v))
    rounds = -(-samples // len(tf))
    masks = [m.to(dev) for m in _sample_masks(model, rounds, len(tf) * x.shape[0], seed)]
    return tf, rounds, masks


def _view_batch(x: Tensor, transforms: list[Transform]) -> Tensor:
    """(N, C, H, W) -> (K*N, C, H, W): the batch under each of the K ``transforms``."""
    if len(transforms) == 1:
        return x
    return torch.cat([fwd(x) for fwd, _ in transforms])


def _unview(logits: Tensor, rounds: int, transforms: list[Transform], n: int,
            samples: int) -> Tensor:  # fmt: skip
    """(R*K*N, K', H, W) logits, round-major then transform-major, mapped back to the image
    and returned as the first ``samples`` passes (pass ``t = r * K + k``), sample-major
    (samples*N, K', H, W)."""
    k = len(transforms)
    if k == 1:
        return logits[: samples * n]
    lg = logits.reshape(rounds, k, n, *logits.shape[1:])
    back = torch.stack([inv(lg[:, j]) for j, (_, inv) in enumerate(transforms)], 1)
    return back.reshape(rounds * k * n, *logits.shape[1:])[: samples * n]


# model -> (weights signature, batch-norm-folded copy); refreshed when any weight changes.
_FOLDED: weakref.WeakKeyDictionary[BICNet, tuple[tuple, BICNet]] = weakref.WeakKeyDictionary()


def _signature(model: BICNet) -> tuple:
    tensors = [*model.parameters(), *model.buffers()]
    return tuple((t.device, t.data_ptr(), t._version) for t in tensors)


def _folded(model: BICNet) -> BICNet:
    """The cached :func:`fold_batchnorm` copy of ``model`` (rebuilt after weight updates)."""
    sig = _signature(model)
    hit = _FOLDED.get(model)
    if hit is not None and hit[0] == sig:
        return hit[1]
    folded = fold_batchnorm(model)
    _FOLDED[model] = (sig, folded)
    return folded


def _check_samples(samples: int) -> None:
    if int(samples) != samples or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples}")


def _use_channels_last(device: torch.device, size: tuple[int, int]) -> bool:
    """channels_last pays on CPU (oneDNN) and CUDA for all but tiny images."""
    return device.type in ("cpu", "cuda") and size[0] * size[1] >= 128 * 128


# Stacking samples pays while the stacked remainder stays small (better use of the cores on
# the 1/32 trunk); past ~2 M input pixels per stack it becomes memory bound on CPU.
STACK_PIXEL_BUDGET = 2**21


def _chunk_size(batch_samples: bool | int, samples: int, pixels: int) -> int:
    """How many of the T samples to stack per remainder call."""
    if batch_samples is True:
        return max(1, min(samples, STACK_PIXEL_BUDGET // max(pixels, 1)))
    if batch_samples is False:
        return 1
    if int(batch_samples) < 1:
        raise ValueError(f"batch_samples must be a bool or a positive int, got {batch_samples}")
    return min(samples, int(batch_samples))


def mc_predict(
    model: BICNet,
    image: np.ndarray | Tensor,
    samples: int = 8,
    seed: int | None = None,
    *,
    batch_samples: bool | int = True,
    device: str | torch.device | None = None,
    channels_last: bool | None = None,
    fold_bn: bool = True,
    views: int | None = None,
    shifts: int | None = None,
) -> MCResult:
    """MC-dropout prediction with the deterministic prefix computed once.

    ``image``: numpy uint8/float (H, W) or (N, H, W) for a 1-channel model ((H, W, C) /
    (N, H, W, C) otherwise), or a uint8/float tensor ((H, W), (N, H, W), (C, H, W), (N, C, H, W));
    floats must lie in [0, 1], H and W must be multiples of 32. ``samples`` T stochastic passes of
    the remainder are run, stacked along the batch dimension when ``batch_samples`` (``True``:
    as many as fit ``STACK_PIXEL_BUDGET`` input pixels, an int: that many, ``False``: one at a
    time), with masks from a generator seeded by ``seed`` (``None``: fresh entropy). ``device``
    defaults to the model's; ``channels_last`` defaults to on for images of 128x128 and up.
    ``fold_bn`` runs a cached copy with batch norm folded into the convs
    (:func:`perception.bicnet.fold_batchnorm`; rebuilt when the weights change). The model's
    train/eval modes are restored afterwards.

    ``views`` (default ``model.views``, 1 for the paper's inference) spreads the passes over that
    many :data:`DIHEDRAL` symmetries (pass ``t`` on view ``t mod V``; at most ``samples`` views;
    8 need a square image), each pass's output mapped back before pooling. The prefix runs once
    per view, stacked in one call; the number of remainder passes is still ``samples``. With one
    view the masks, and so the result, are exactly those of the paper's inference.
    ``shifts`` (default ``model.shifts``, 1: none) adds that many phases of the logit grid
    (see the module's docstring); the ``V * P`` transforms take the passes in turn, and
    ``P`` is reduced where ``V * P`` would exceed ``samples``.
    """
    _check_samples(samples)
    dev = torch.device(device) if device is not None else next(model.parameters()).device
    x, single = _as_batch(model, image)
    n = x.shape[0]
    tf, rounds, masks = _plan(model, x, samples, seed, views, shifts, dev)
    x = _view_batch(x, tf)
    cl = _use_channels_last(dev, x.shape[-2:]) if channels_last is None else channels_last
    fmt = torch.channels_last if cl else torch.contiguous_format
    model.to(dev)
    if fold_bn:
        model = _folded(model)
    with mc_dropout(model), torch.inference_mode():
        state = model.prefix(x.to(dev).contiguous(memory_format=fmt)).to(memory_format=fmt)
        nv = len(tf) * n
        chunk = _chunk_size(batch_samples, rounds, nv * x.shape[-2] * x.shape[-1])
        reps = state.repeat(chunk) if chunk > 1 else state
        parts = []
        for t0 in range(0, rounds, chunk):
            t1 = min(t0 + chunk, rounds)
            st = reps if t1 - t0 == chunk else state.repeat(t1 - t0)
            with _masks_set(model, [m[t0:t1].reshape((t1 - t0) * nv, -1) for m in masks]):
                parts.append(model.remainder(st))
        logits = torch.cat(parts) if len(parts) > 1 else parts[0]
        return _summarise(_unview(logits, rounds, tf, n, samples), samples, n, single)


def mc_predict_plain(
    model: BICNet,
    image: np.ndarray | Tensor,
    samples: int = 8,
    seed: int | None = None,
    *,
    device: str | torch.device | None = None,
    views: int | None = None,
    shifts: int | None = None,
) -> MCResult:
    """Reference MC dropout: ``samples`` full forward passes, masks as in :func:`mc_predict`.

    Same arguments as :func:`mc_predict`; no prefix reuse, batching, channels_last or batch-norm
    folding, so for the same ``seed`` the two agree to float rounding. With ``views`` (and
    ``shifts``), pass ``t`` is one forward pass of the image under transform ``t mod (V * P)``,
    mapped back, one at a time.
    """
    _check_samples(samples)
    dev = torch.device(device) if device is not None else next(model.parameters()).device
    x, single = _as_batch(model, image)
    n = x.shape[0]
    tf, _, masks = _plan(model, x, samples, seed, views, shifts, dev)  # mc_predict's masks
    model.to(dev)
    x = x.to(dev)
    with mc_dropout(model), torch.inference_mode():
        parts = []
        for t in range(samples):
            r, j = divmod(t, len(tf))
            fwd, inv = tf[j]
            with _masks_set(model, [m[r, j * n : (j + 1) * n] for m in masks]):
                out = model(fwd(x))
            assert isinstance(out, Tensor)
            parts.append(inv(out))
        return _summarise(torch.cat(parts), samples, n, single)


def tile_origins(size: int, window: int, stride: int, centre: bool = False) -> list[int]:
    """Origins of ``window``-wide tiles every ``stride`` pixels that cover ``[0, size)``.

    From 0 or, with ``centre``, placed so that one tile is centred on the image (``(size -
    window) // 2`` is an origin); the tiles at the two ends are flush with the edges (and
    replace a tile less than half a stride from them), so every pixel lies in a tile.
    """
    if window > size:
        raise ValueError(f"tile window {window} is larger than the image side {size}")
    if stride < 1 or stride > window:
        raise ValueError(f"tile stride must lie in 1..window={window}, got {stride}")
    last = size - window
    start = (last // 2) % stride if centre else 0
    origins = list(range(start, last + 1, stride))
    origins = sorted({0, last, *origins})
    # the flush end tiles replace a tile within half a stride of them where coverage allows
    keep = last // 2 if centre else -1
    if len(origins) > 2 and origins[1] != keep and origins[1] < stride / 2 \
            and origins[2] <= window:  # fmt: skip
        del origins[1]
    if len(origins) > 2 and origins[-2] != keep and last - origins[-2] < stride / 2 \
            and last - origins[-3] <= window:  # fmt: skip
        del origins[-2]
    return origins


def tile_weight(window: int, stride: int) -> np.ndarray:
    """(window,) float64 blending weight of one tile axis: a tent of half-width ``stride``.

    ``w(u) = clip(1 - |u + 1/2 - window/2| / stride, 0, 1)``, floored at 1e-6 so a pixel seen
    only by a tile's edge still gets that tile. With ``stride = window / 2`` a tile's centre
    pixels weigh ``1 - 1 / window`` in it and ``1 / window`` in a neighbour one stride away.
    """
    u = np.arange(window, dtype=np.float64) + 0.5 - window / 2
    return np.maximum(np.clip(1.0 - np.abs(u) / stride, 0.0, 1.0), 1e-6)


def mc_predict_tiled(
    model: BICNet,
    image: np.ndarray,
    window: int,
    samples: int = 8,
    seed: int | None = None,
    *,
    stride: int | None = None,
    centre: bool = True,
    device: str | torch.device | None = None,
    views: int | None = None,
    shifts: int | None = None,
) -> MCResult:
    """MC dropout over a large image as ``window`` x ``window`` tiles, blended.

    BICNet's pyramid pooling makes a pixel's output depend on the extent of the image it is
    seen in; a view of side ``window`` sees a different context from a wide image that holds
    it. This predicts the wide (H, W) or (H, W, C) ``image`` the way views of side ``window``
    see it: :func:`mc_predict` on tiles at :func:`tile_origins` (``stride``, default
    ``window // 2``; with ``centre`` one tile is the centred view), their MC ensembles pooled
    per pixel with the separable :func:`tile_weight` tents: ``prob_safe`` and the mean
    per-pass entropy are weighted means, ``entropy`` is the entropy of the pooled mean and
    ``mutual_info`` their difference (the BALD score of the pooled ensemble). Tile ``k`` draws
    its masks from ``(seed, k)``; when one tile covers the image this is :func:`mc_predict`
    of it with ``seed``. ``views`` and ``shifts`` are passed on to :func:`mc_predict` for every
    tile.
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"mc_predict_tiled takes one (H, W) or (H, W, C) image, got {img.shape}")
    from scipy.special import entr

    h, w = img.shape[:2]
    stride = window // 2 if stride is None else int(stride)
    tiles = [(y, x) for y in tile_origins(h, window, stride, centre)
             for x in tile_origins(w, window, stride, centre)]  # fmt: skip
    if len(tiles) == 1:
        return mc_predict(model, img, samples=samples, seed=seed, device=device, views=views,
                          shifts=shifts)  # fmt: skip
    wt = tile_weight(window, stride)
    w2 = wt[:, None] * wt[None, :]
    acc_w, acc_p, acc_e = np.zeros((h, w)), np.zeros((h, w)), np.zeros((h, w))
    for k, (y, x) in enumerate(tiles):
        s = (
            None
            if seed is None
            else int(np.random.SeedSequence([int(seed), k]).generate_state(1)[0])
        )
        r = mc_predict(model, img[y : y + window, x : x + window], samples=samples, seed=s,
                       device=device, views=views, shifts=shifts)  # fmt: skip
        sl = (slice(y, y + window), slice(x, x + window))
        acc_w[sl] += w2
        acc_p[sl] += w2 * r.prob_safe
        acc_e[sl] += w2 * (r.entropy.astype(np.float64) - r.mutual_info)  # per-pass entropy
    p = np.clip(acc_p / acc_w, 0.0, 1.0)
    ent = entr(p) + entr(1.0 - p)
    mi = np.minimum(np.clip(ent - acc_e / acc_w, 0.0, None), ent)
    return MCResult(prob_safe=p.astype(np.float32), entropy=ent.astype(np.float32),
                    mutual_info=mi.astype(np.float32), samples=samples)  # fmt: skip


def screen(
    prob_safe: np.ndarray, entropy: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """Uncertainty screening: return ``(pred_safe, screened)`` boolean maps.

    A pixel is predicted safe when ``prob_safe > 0.5`` and its entropy is at most ``threshold``;
    pixels with entropy above the threshold are ``screened`` (and so predicted unsafe).
    """
    prob_safe = np.asarray(prob_safe)
    entropy = np.asarray(entropy)
    if prob_safe.shape != entropy.shape:
        raise ValueError(f"shape mismatch: prob_safe {prob_safe.shape}, entropy {entropy.shape}")
    screened = entropy > threshold
    return (prob_safe > 0.5) & ~screened, screened

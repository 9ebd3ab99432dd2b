"""BICNet: a Bayesian ICNet for pixel-wise hazard segmentation with MC dropout.

The network follows ICNet (Zhao et al. 2018) as in the authors' released model, which Driver et
al. ("Deep Monocular Hazard Detection for Safe Small Body Landing") extend with channel dropout
at the central encoder/decoder sites to sample from an approximate posterior (MC dropout).

Three branches share work:

* **low (1/4 input)**: a half-width PSPNet-50 trunk. The stem (3x3 convs 32/32/64, the first with
  stride 2) and max-pool run on the 1/2-resolution image; res2 (128 ch) and the first res3 block
  (256 ch, stride 2) give the 1/16 features shared with the medium branch; those are halved again
  and res3_2..res3_4, dilated res4 (512 ch, d=2) and res5 (1024 ch, d=4) run at 1/32, followed by
  pyramid pooling (bins 6/3/2/1, averaged, upsampled and summed) and a 1x1 reduction to 256.
* **medium (1/2 input)**: the shared stem/res2/res3_1 at 1/16.
* **high (full input)**: three stride-2 3x3 convs 32/32/64 (1/8).

Two cascade feature fusion (CFF) units merge 1/32 -> 1/16 and 1/16 -> 1/8; a final 1x1 classifier
on the x2-upsampled 1/8 fusion gives 1/4-resolution logits (upsampled x4 at inference).

Dropout2d sites (7): after the stem max-pool, after res3_1, after pyramid pooling, after the 1x1
conv5 reduction, after the 2nd and 3rd high-resolution convs, and after the final x2 upsample.
The network is factored into a deterministic :meth:`BICNet.prefix` (everything before the first
dropout site on each branch) and the stochastic :meth:`BICNet.remainder`, so MC sampling can reuse
the prefix (see :mod:`perception.mc`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from perception.condition import check_condition, plane_count
from perception.metrics import SAFE_LABEL, SLOPE_ALONE_LABEL, UNSAFE_LABEL

__all__ = [
    "BICNet",
    "CASCADE_WEIGHTS",
    "MCDropout2d",
    "PrefixState",
    "cascade_loss",
    "slope_alone_loss",
    "check_high_depth",
    "check_shifts",
    "check_views",
    "fold_batchnorm",
    "mc_dropout",
]

PSP_BINS: tuple[int, ...] = (6, 3, 2, 1)


HEADS = ("official", "hires")

# Sizes of the dihedral test-time ensembles :func:`perception.mc.mc_predict` can pool: the
# identity, {id, left-right flip}, the four flips and half turn, all eight symmetries of a square.
VIEWS = (1, 2, 4, 8)
SHIFTS = (1, 2, 4)
LOSS_RESOLUTIONS = ("nearest", "full", "soft")
# Loss weights of the cascade outputs (1/4 main head, 1/8 and 1/16 auxiliary heads).
CASCADE_WEIGHTS = (1.0, 0.4, 0.16)


def _resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize (align_corners=True, like Caffe's Interp layer) to ``size``.

    Two exact shortcuts for speed on CPU: a 1x1 map is broadcast (every output pixel equals
    the single input value), and maps of few channels are resized in the contiguous layout,
    where the kernel is several times faster than in channels_last.
    """
    if x.shape[-2:] == (1, 1):
        return x.expand(*x.shape[:2], *size)
    if x.shape[1] <= 4 and not x.is_contiguous():
        x = x.contiguous()
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


def check_views(value: object) -> int:
    """``value`` as a dihedral ensemble size; ValueError unless one of :data:`VIEWS`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value not in VIEWS:
        raise ValueError(f"views must be one of {', '.join(map(str, VIEWS))}, got {value!r}")
    return int(value)


def check_shifts(value: object) -> int:
    """``value`` as a number of sub-grid phases (1, 2 or 4), or ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value not in SHIFTS:
        raise ValueError(f"shifts must be one of {', '.join(map(str, SHIFTS))}, got {value!r}")
    return int(value)


def check_high_depth(value: object) -> int:
    """``value`` as the number of extra 1/4 high-branch convs; ValueError unless an integer >= 0."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not (value >= 0 and float(value).is_integer())
    ):
        raise ValueError(f"high_depth must be a non-negative integer, got {value!r}")
    return int(value)


class MCDropout2d(nn.Dropout2d):
    """Channel dropout whose masks may be supplied from outside (for seeded MC sampling).

    With ``mask`` unset it behaves exactly like :class:`torch.nn.Dropout2d`. When ``mask`` is a
    tensor of shape (N, C, 1, 1), already scaled by ``1 / (1 - p)``, and the module is in training
    (MC) mode, the input is multiplied by it instead of drawing from torch's global RNG.
    """

    def __init__(self, channels: int, p: float = 0.5) -> None:
        """Create a dropout site over ``channels`` feature maps with drop probability ``p``."""
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        super().__init__(p=p)
        self.channels = channels
        self.mask: Tensor | None = None

    def forward(self, x: Tensor) -> Tensor:
        """Apply the external mask if one is set (and active), else standard Dropout2d."""
        if not self.training:
            return x
        if self.mask is not None:
            return x * self.mask
        return super().forward(x)


class ConvBN(nn.Sequential):
    """Conv2d (no bias) + BatchNorm2d, optionally followed by ReLU."""

    def __init__(
        self,
        cin: int,
        cout: int,
        k: int,
        stride: int = 1,
        dilation: int = 1,
        relu: bool = True,
    ) -> None:
        """Build a ``k`` x ``k`` conv with 'same' padding for the given dilation."""
        layers: list[nn.Module] = [
            nn.Conv2d(
                cin,
                cout,
                k,
                stride=stride,
                padding=dilation * (k // 2),
                dilation=dilation,
                bias=False,
            ),
            nn.BatchNorm2d(cout),
        ]
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class Bottleneck(nn.Module):
    """PSPNet/ResNet bottleneck: 1x1 reduce (carries the stride), 3x3 (dilated), 1x1 expand."""

    def __init__(self, cin: int, mid: int, cout: int, stride: int = 1, dilation: int = 1) -> None:
        """Create the block; a 1x1 projection shortcut is added when the shape changes."""
        super().__init__()
        self.reduce = ConvBN(cin, mid, 1, stride=stride)
        self.conv = ConvBN(mid, mid, 3, dilation=dilation)
        self.expand = ConvBN(mid, cout, 1, relu=False)
        self.proj = (
            ConvBN(cin, cout, 1, stride=stride, relu=False)
            if (cin != cout or stride != 1)
            else None
        )

    def forward(self, x: Tensor) -> Tensor:
        """Residual sum followed by ReLU."""
        short = x if self.proj is None else self.proj(x)
        return F.relu(self.expand(self.conv(self.reduce(x))) + short)


def _stage(cin: int, mid: int, cout: int, n: int, stride: int, dilation: int) -> nn.Sequential:
    blocks = [Bottleneck(cin, mid, cout, stride=stride, dilation=dilation)]
    blocks += [Bottleneck(cout, mid, cout, dilation=dilation) for _ in range(n - 1)]
    return nn.Sequential(*blocks)


class CFF(nn.Module):
    """Cascade feature fusion: upsample low x2, dilated 3x3 + BN; 1x1 high + BN; sum, ReLU.

    Also returns the auxiliary logits of a 1x1 classifier on the upsampled low input.
    """

    def __init__(self, c_low: int, c_high: int, cout: int, num_classes: int) -> None:
        """Fuse a ``c_low``-channel coarse map with a ``c_high``-channel map twice its size."""
        super().__init__()
        self.low = ConvBN(c_low, cout, 3, dilation=2, relu=False)
        self.high = ConvBN(c_high, cout, 1, relu=False)
        self.cls = nn.Conv2d(c_low, num_classes, 1)

    def forward(self, low: Tensor, high: Tensor) -> tuple[Tensor, Tensor | None]:
        """Return (fused features, auxiliary logits or None in eval mode), both at high's size."""
        up = _resize(low, (high.shape[-2], high.shape[-1]))
        fused = F.relu(self.low(up) + self.high(high))
        return fused, (self.cls(up) if self.training else None)


@dataclass
class PrefixState:
    """Output of :meth:`BICNet.prefix`: the deterministic features before the first dropout.

    ``stem`` is the medium-branch stem + max-pool output (1/8 of the input), ``high`` the output
    of the first two high-resolution convs (1/4), ``size`` the input (H, W).
    """

    stem: Tensor
    high: Tensor
    size: tuple[int, int]

    def repeat(self, times: int) -> PrefixState:
        """Stack ``times`` copies along the batch dimension (sample-major: copy t is rows t*N..).

        The memory format (contiguous or channels_last) of each tensor is kept.
        """

        def rep(t: Tensor) -> Tensor:
            out = t.repeat(times, 1, 1, 1)  # repeat() always returns a contiguous tensor
            if t.is_contiguous(memory_format=torch.channels_last) and not t.is_contiguous():
                out = out.contiguous(memory_format=torch.channels_last)
            return out

        return PrefixState(stem=rep(self.stem), high=rep(self.high), size=self.size)

    def to(self, *, memory_format: torch.memory_format) -> PrefixState:
        """Return the state with both tensors in ``memory_format``."""
        return PrefixState(
            stem=self.stem.contiguous(memory_format=memory_format),
            high=self.high.contiguous(memory_format=memory_format),
            size=self.size,
        )


class BICNet(nn.Module):
    """Bayesian ICNet (see the module docstring for the architecture).

    ``forward(x)`` with ``x`` of shape (N, in_channels, H, W), H and W multiples of 32, returns in
    training mode the tuple ``(out_1/4, aux_1/8, aux_1/16)`` of cascade logits (with
    ``aux_depth``, a fourth item: the geometry prediction on the last features' grid) and
    otherwise the full-resolution logits (N, num_classes, H, W). Class 1 is "safe" by convention.
    """

    def __init__(
        self,
        num_classes: int = 2,
        in_channels: int = 1,
        dropout: float = 0.5,
        head: str = "official",
        condition: Sequence[str] = (),
        aux_depth: bool = False,
        aux_slope: bool = False,
        factored: bool = False,
        high_depth: int = 0,
        views: int = 1,
        shifts: int = 1,
    ) -> None:
        """Build the network with ``dropout`` probability at each of the 7 Dropout2d sites.

        ``head="official"``: the paper's topology (logits on the 1/8 grid, upsampled).
        ``"hires"``: beyond the paper, the 1/8 features are fused with the 1/4-resolution high
        branch (after its dropout site) by a learned upsampling, so the logits live on the 1/4
        grid; the same 7 dropout sites, MC dropout unchanged.
        ``condition``: the names of the per-frame scalars that fill the last
        ``plane_count(condition)`` input channels as constant planes (:mod:`perception.condition`);
        recorded so that every user of a checkpoint knows what to pass.
        ``aux_depth``: a 1x1 head on the last features before the classifier predicts the
        frame's geometry (:mod:`perception.depth_target`) as a fourth training-mode output;
        training only, so inference, MC dropout and the logits are unchanged.
        ``aux_slope``: a 1x1 head on the same features scores safe against unsafe by slope
        alone (:func:`slope_alone_loss`) as the last training-mode output; training only too.
        ``factored``: beyond the paper, the main head's two channels are read as the logits
        ``(a, b)`` of P(not rough) and P(not steep | not rough), so that P(safe) =
        sigmoid(a) sigmoid(b) (:func:`factored_loss`); training mode returns ``(a, b)``, eval
        and MC mode the 2-class logits ``(log(1 - P), log P)`` (:func:`factored_logits`), so
        inference, MC dropout and every reader of P(safe) are unchanged. 2 classes only.
        ``high_depth``: beyond the paper, that many extra 3x3 conv + BN + ReLU layers (32
        channels) on the 1/4-resolution high branch, before its dropout site: a deeper reading
        of the finest image detail, in the deterministic prefix, so MC passes do not repeat it.
        0 is the paper's two-conv branch.
        ``views``: beyond the paper, the size of the dihedral test-time ensemble that
        :func:`perception.mc.mc_predict` spreads its MC passes over by default (1: every pass
        sees the image as it is, the paper's inference). An inference setting, not weights:
        it changes no parameter, and the checkpoint records it so that every user predicts alike.
        ``shifts``: beyond the paper, likewise an inference setting: the number of phases of the
        logit grid (1, 2 or 4) the MC passes are spread over, each pass seeing the image shifted
        by half a grid cell (:attr:`grid_stride` / 2 pixels) in none, both or one of the axes.
        """
        super().__init__()
        if num_classes < 1 or in_channels < 1:
            raise ValueError("num_classes and in_channels must be positive")
        condition = check_condition(condition)
        if plane_count(condition) >= in_channels:
            raise ValueError(f"{plane_count(condition)} condition plane(s) {condition!r} leave "
                             f"no image channel among in_channels={in_channels}")  # fmt: skip
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r}; choose one of {', '.join(HEADS)}")
        self.num_classes = num_classes
        self.in_channels = in_channels
        self.high_depth = check_high_depth(high_depth)
        self.dropout_p = dropout
        self.head = head
        self.condition = condition
        self.aux_depth = bool(aux_depth)
        self.aux_slope = bool(aux_slope)
        self.factored = bool(factored)
        if self.factored and num_classes != 2:
            raise ValueError(f"the factored output needs 2 classes, got num_classes={num_classes}")
        self.views = check_views(views)
        self.shifts = check_shifts(shifts)
        self._mc = False

        # medium branch (1/2 input): stem + pool -> 1/8, res2, res3_1 -> 1/16
        self.stem = nn.Sequential(
            ConvBN(in_channels, 32, 3, stride=2),
            ConvBN(32, 32, 3),
            ConvBN(32, 64, 3),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        self.drop_pool = MCDropout2d(64, dropout)
        self.res2 = _stage(64, 32, 128, 3, stride=1, dilation=1)
        self.res3_1 = Bottleneck(128, 64, 256, stride=2)
        self.drop_res3 = MCDropout2d(256, dropout)
        # low branch (1/32): rest of res3, dilated res4 and res5, pyramid pooling, reduction
        self.res3_rest = _stage(256, 64, 256, 3, stride=1, dilation=1)
        self.res4 = _stage(256, 128, 512, 6, stride=1, dilation=2)
        self.res5 = _stage(512, 256, 1024, 3, stride=1, dilation=4)
        self.drop_psp = MCDropout2d(1024, dropout)
        self.conv5_4 = ConvBN(1024, 256, 1)
        self.drop_conv5 = MCDropout2d(256, dropout)
        # high branch (full input) -> 1/8
        self.high1 = ConvBN(in_channels, 32, 3, stride=2)
        self.high2 = ConvBN(32, 32, 3, stride=2)
        self.high_extra = nn.Sequential(*(ConvBN(32, 32, 3) for _ in range(self.high_depth)))
        self.drop_high2 = MCDropout2d(32, dropout)
        self.high3 = ConvBN(32, 64, 3, stride=2)
        self.drop_high3 = MCDropout2d(64, dropout)
        # fusion
        self.cff_24 = CFF(256, 256, 128, num_classes)
        self.cff_12 = CFF(128, 64, 128, num_classes)
        self.drop_final = MCDropout2d(128, dropout)
        if head == "official":
            self.classifier = nn.Conv2d(128, num_classes, 1)
        else:
            # learned x2 upsampling of the 1/8 features, fused with the 1/4 high branch
            self.hires_low = ConvBN(128, 64, 1, relu=False)
            self.hires_high = ConvBN(32, 64, 1, relu=False)
            self.hires_conv = ConvBN(64, 64, 3)
            self.hires_cls = nn.Conv2d(64, num_classes, 1)
        if self.aux_depth:
            self.depth_head = nn.Conv2d(64 if head == "hires" else 128, 1, 1)
        if self.aux_slope:
            self.slope_head = nn.Conv2d(64 if head == "hires" else 128, 2, 1)

        self.dropout_sites: tuple[MCDropout2d, ...] = (
            self.drop_pool,
            self.drop_res3,
            self.drop_psp,
            self.drop_conv5,
            self.drop_high2,
            self.drop_high3,
            self.drop_final,
        )

    @property
    def grid_stride(self) -> int:
        """Pixels between the points of the grid the logits are read off before their bilinear
        upsampling: 8 for the paper's head, 4 for the hires head."""
        return 8 if self.head == "official" else 4

    # ----------------------------------------------------------------------------- checks
    def check_input(self, x: Tensor) -> None:
        """Raise ValueError unless ``x`` is (N, in_channels, H, W) with H, W multiples of 32."""
        if x.dim() != 4:
            raise ValueError(f"expected a 4-D (N, C, H, W) tensor, got shape {tuple(x.shape)}")
        if x.shape[1] != self.in_channels:
            raise ValueError(
                f"expected {self.in_channels} input channel(s), got shape {tuple(x.shape)}"
            )
        h, w = x.shape[-2:]
        if h % 32 or w % 32 or h == 0 or w == 0:
            raise ValueError(
                f"input height and width must be positive multiples of 32, got shape "
                f"{tuple(x.shape)}"
            )

    # ----------------------------------------------------------------------------- modes
    def mc_mode(self, enabled: bool = True) -> BICNet:
        """MC-dropout mode: batch norm (and all else) in eval mode, only dropout sites active.

        ``mc_mode(False)`` returns to plain eval mode. Returns ``self``.
        """
        self.train(False)
        for site in self.dropout_sites:
            site.train(enabled)
        self._mc = enabled
        return self

    @property
    def in_mc_mode(self) -> bool:
        """Whether :meth:`mc_mode` is on (and not undone by ``train()``/``eval()`` since)."""
        return self._mc and not self.training and all(s.training for s in self.dropout_sites)

    # ----------------------------------------------------------------------------- forward
    def prefix(self, x: Tensor) -> PrefixState:
        """Deterministic part: input resize, stem + max-pool, and the 1/4 high convs."""
        self.check_input(x)
        h, w = x.shape[-2:]
        half = _resize(x, (h // 2, w // 2))
        high = self.high_extra(self.high2(self.high1(x)))
        return PrefixState(stem=self.stem(half), high=high, size=(h, w))

    def remainder(self, state: PrefixState) -> Tensor | tuple[Tensor, ...]:
        """Stochastic part, from the first dropout site on each branch to the logits."""
        h, w = state.size
        # medium/low branches
        x = self.res2(self.drop_pool(state.stem))
        sub2 = self.drop_res3(self.res3_1(x))  # 1/16
        x = _resize(sub2, (h // 32, w // 32))
        x = self.res5(self.res4(self.res3_rest(x)))  # 1/32
        psp = x
        fh, fw = x.shape[-2:]
        for b in PSP_BINS:
            psp = psp + _resize(F.adaptive_avg_pool2d(x, b), (fh, fw))
        sub4 = self.drop_conv5(self.conv5_4(self.drop_psp(psp)))
        # high branch
        high = self.drop_high2(state.high)  # 1/4
        sub1 = self.drop_high3(self.high3(high))  # 1/8
        # fusion
        f24, aux16 = self.cff_24(sub4, sub2)  # 1/16
        f12, aux8 = self.cff_12(f24, sub1)  # 1/8
        if self.head == "hires":
            # 1x1 reduction on the 1/8 grid, then upsample (they commute, as below)
            low = _resize(self.hires_low(self.drop_final(f12)), (h // 4, w // 4))
            fused = F.relu(low + self.hires_high(high))
            feats = self.hires_conv(fused)
            out = self.hires_cls(feats)  # 1/4
        else:
            feats = self.drop_final(f12)
            # Dropout2d after the x2 upsample followed by the 1x1 classifier equals both
            # applied before the upsample (a per-channel mask and a per-pixel affine map
            # commute with bilinear resizing, whose weights sum to 1), 4x cheaper: do that.
            out = _resize(self.classifier(feats), (h // 4, w // 4))  # 1/4
        if self.training:
            assert aux8 is not None and aux16 is not None
            extra = (self.depth_head(feats),) if self.aux_depth else ()
            if self.aux_slope:
                extra += (self.slope_head(feats),)
            return (out, aux8, aux16, *extra)
        out = _resize(out, (h, w))
        return factored_logits(out) if self.factored else out

    def forward(self, x: Tensor) -> Tensor | tuple[Tensor, ...]:
        """``remainder(prefix(x))``: cascade logits in training mode, full-res logits otherwise."""
        return self.remainder(self.prefix(x))


def fold_batchnorm(model: BICNet) -> BICNet:
    """An inference copy of ``model`` with every batch norm folded into the conv before it.

    Each ConvBN ``bn(conv(x))`` becomes one conv with weight ``w * g / sqrt(var + eps)`` and
    bias ``b - mean * g / sqrt(var + eps)``: the same function in eval mode (to float rounding),
    one pass over memory fewer per layer. The copy is for inference only (eval or MC mode);
    ``model`` is left untouched.
    """
    folded = copy.deepcopy(model)
    for mod in folded.modules():
        if not isinstance(mod, ConvBN):
            continue
        conv, bn = mod[0], mod[1]
        assert isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)
        with torch.no_grad():
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            fused = nn.Conv2d(
                conv.in_channels,
                conv.out_channels,
                conv.kernel_size,  # type: ignore[arg-type]
                stride=conv.stride,  # type: ignore[arg-type]
                padding=conv.padding,  # type: ignore[arg-type]
                dilation=conv.dilation,  # type: ignore[arg-type]
                bias=True,
            ).to(conv.weight.device)
            fused.weight.copy_(conv.weight * scale[:, None, None, None])
            fused.bias.copy_(bn.bias - bn.running_mean * scale)
        mod[0] = fused
        mod[1] = nn.Identity()
    folded.eval()
    return folded


@contextmanager
def mc_dropout(model: BICNet) -> Iterator[BICNet]:
    """Context manager: put ``model`` in MC-dropout mode, restoring every module's mode after."""
    modes = [(m, m.training) for m in model.modules()]
    was_mc = model._mc
    model.mc_mode(True)
    try:
        yield model
    finally:
        for m, mode in modes:
            m.training = mode
        model._mc = was_mc


def factored_logits(ab: Tensor) -> Tensor:
    """The 2-class logits ``(log(1 - P), log P)`` of P(safe) = sigmoid(a) sigmoid(b) for the
    factored head's ``(a, b)`` channels (N, 2, ...): their softmax is ``(1 - P, P)`` exactly."""
    if ab.shape[1] != 2:
        raise ValueError(f"the factored output needs 2 channels (a, b), got {ab.shape[1]}")
    log_p = F.logsigmoid(ab[:, 0:1]) + F.logsigmoid(ab[:, 1:2])
    # log(1 - P) = log(-expm1(log P)); P < 1 always, kept off 1 for float rounding
    log_q = torch.log(-torch.expm1(log_p.clamp(max=-1e-7)))
    return torch.cat([log_q, log_p], dim=1)


def factored_loss(ab: Tensor, labels: Tensor, ignore_index: int = 255) -> Tensor:
    """Negative log likelihood of each labelled pixel's outcome under the factored head: rough
    (unsafe by roughness, with or without slope) with 1 - sigmoid(a), unsafe by slope alone
    (:data:`perception.metrics.SLOPE_ALONE_LABEL`) with sigmoid(a) (1 - sigmoid(b)), safe with
    sigmoid(a) sigmoid(b); ``ab`` (N, 2, h, w) upsampled to the coded ``labels`` (N, H, W) as
    inference upsamples, every labelled pixel counted once (0 when none is)."""
    if ab.shape[1] != 2:
        raise ValueError(f"the factored output needs 2 channels (a, b), got {ab.shape[1]}")
    up = _resize(ab.contiguous(), (labels.shape[-2], labels.shape[-1])).float()
    valid = labels != ignore_index
    not_rough = (labels == SAFE_LABEL) | (labels == SLOPE_ALONE_LABEL)
    safe = (labels == SAFE_LABEL).to(up.dtype)
    a, b = up[:, 0], up[:, 1]
    bce_a = F.binary_cross_entropy_with_logits(a, not_rough.to(up.dtype), reduction="none")
    bce_b = F.binary_cross_entropy_with_logits(b, safe, reduction="none")
    nll = torch.where(valid, bce_a, 0.0) + torch.where(valid & not_rough, bce_b, 0.0)
    return nll.sum() / valid.sum().clamp(min=1)


def cascade_loss(
    outputs: Sequence[Tensor],
    labels: Tensor,
    weights: Sequence[float] = CASCADE_WEIGHTS,
    ignore_index: int = 255,
    resolution: str = "nearest",
    slope_weight: float = 1.0,
) -> Tensor:
    """Weighted cross entropy over the cascade outputs ``(out_1/4, aux_1/8, aux_1/16)``.

    ``labels`` (N, H, W) are integer class indices at input resolution; ``ignore_index``
    pixels are excluded (a scale whose pixels are all ignored contributes 0). Labels may also
    hold :data:`perception.metrics.SLOPE_ALONE_LABEL` (unsafe by slope alone,
    :func:`perception.metrics.slope_alone_coded`): those pixels are unsafe, and each counts
    ``slope_weight`` times in a weighted mean (``"full"`` and ``"nearest"``; 1 is the plain
    mean).

    * ``"nearest"`` (the original ICNet recipe): labels resized by nearest neighbour to each
      output's size, which keeps one label pixel per output pixel (1/16 for the main head).
    * ``"full"``: each output's logits upsampled to the labels' size as inference does
      (bilinear, ``align_corners=True``); every label pixel counts.
    * ``"soft"``: every label pixel counts at the output's own resolution: each output pixel
      is scored against the class histogram of the labelled pixels of its block (soft
      targets), weighted by their number. Equal to ``"full"`` for logits constant over each
      block, and 2 classes only; much cheaper (no full-size logits).
    """
    if resolution not in LOSS_RESOLUTIONS:
        raise ValueError(
            f"resolution must be one of {', '.join(LOSS_RESOLUTIONS)}, got {resolution!r}"
        )
    if len(outputs) != len(weights):
        raise ValueError(f"got {len(outputs)} outputs but {len(weights)} weights")
    if labels.dim() != 3:
        raise ValueError(f"labels must be (N, H, W), got shape {tuple(labels.shape)}")
    if not math.isfinite(slope_weight) or slope_weight <= 0:
        raise ValueError(f"slope_weight must be positive, got {slope_weight}")
    if resolution == "soft" and slope_weight != 1.0:
        raise ValueError("slope_weight needs the 'full' or 'nearest' loss, not 'soft'")
    total = outputs[0].new_zeros(())
    for out, w in zip(outputs, weights, strict=True):
        if resolution == "soft":
            coded = labels == SLOPE_ALONE_LABEL
            plain = labels.masked_fill(coded, UNSAFE_LABEL) if bool(coded.any()) else labels
            total = total + w * _soft_ce(out, plain, ignore_index)
            continue
        if resolution == "full":
            out = _resize(out.contiguous(), (labels.shape[-2], labels.shape[-1]))  # as eval
            lab = labels.long()
        else:
            lab = F.interpolate(labels[:, None].float(), size=out.shape[-2:], mode="nearest")
            lab = lab[:, 0].long()
        coded = lab == SLOPE_ALONE_LABEL
        if bool(coded.any()):
            lab = lab.masked_fill(coded, UNSAFE_LABEL)
        if slope_weight == 1.0:
            valid = (lab != ignore_index).sum()
            ce = F.cross_entropy(out, lab, ignore_index=ignore_index, reduction="sum")
            total = total + w * ce / valid.clamp(min=1)
            continue
        ce = F.cross_entropy(out, lab, ignore_index=ignore_index, reduction="none")
        pix = (lab != ignore_index).to(ce.dtype)
        pix = torch.where(coded, pix * slope_weight, pix)
        total = total + w * (ce * pix).sum() / pix.sum().clamp(min=1)
    return total


def slope_alone_loss(logits: Tensor, labels: Tensor, ignore_index: int = 255) -> Tensor:
    """Cross entropy of a two-class head (``logits`` (N, 2, h, w), upsampled to the labels as
    inference upsamples) on the safe pixels (class 1) against those unsafe by slope alone
    (:data:`perception.metrics.SLOPE_ALONE_LABEL`, class 0) of coded ``labels`` (N, H, W); the
    pixels unsafe by roughness and the ignored ones do not count (0 when none is left)."""
    if logits.shape[1] != 2:
        raise ValueError(f"the slope-alone head needs 2-class logits, got {logits.shape[1]}")
    up = _resize(logits.contiguous(), (labels.shape[-2], labels.shape[-1]))
    target = torch.full_like(labels, ignore_index, dtype=torch.long)
    target[labels == SAFE_LABEL] = SAFE_LABEL
    target[labels == SLOPE_ALONE_LABEL] = UNSAFE_LABEL
    n = (target != ignore_index).sum()
    ce = F.cross_entropy(up, target, ignore_index=ignore_index, reduction="sum")
    return ce / n.clamp(min=1)


def _soft_ce(out: Tensor, labels: Tensor, ignore_index: int) -> Tensor:
    """Mean cross entropy of every labelled pixel against its block's logits (2 classes)."""
    if out.shape[1] != 2:
        raise ValueError(f"the soft loss needs 2-class logits, got {out.shape[1]} channels")
    h, w = out.shape[-2:]
    fh, fw = labels.shape[-2] // h, labels.shape[-1] // w
    if fh * h != labels.shape[-2] or fw * w != labels.shape[-1]:
        raise ValueError(
            f"labels {tuple(labels.shape[-2:])} are not a multiple of the output {(h, w)}"
        )
    valid = (labels != ignore_index).to(out.dtype)[:, None]
    safe = (labels == 1).to(out.dtype)[:, None]
    n_valid = F.avg_pool2d(valid, (fh, fw)) * (fh * fw)  # labelled pixels per block
    n_safe = F.avg_pool2d(safe, (fh, fw)) * (fh * fw)
    logp = F.log_softmax(out.contiguous().float(), dim=1)
    ce = -(n_safe * logp[:, 1:2] + (n_valid - n_safe) * logp[:, 0:1]).sum()
    return ce / n_valid.sum().clamp(min=1)

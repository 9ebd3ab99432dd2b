"""A target scorer fitted to the truth: every action's expected safety, learned from views.

For training only, the env can say what every action of a view is worth:
``env.action_expected_safety()``, the probability that a touchdown aimed at the action's target
lands truly safe under the navigation dispersion (what the oracle maximises). That labels all
``G * G`` actions of every view, without the noise of one Bernoulli touchdown per episode, so
this scorer is fitted by supervised learning instead of reinforcement learning:

- :func:`collect_views` flies a behaviour selector (lcb, with a share of random moves before
  the last decision so that later views vary) on replay scenes and keeps each view's maps,
  state, action mask and per-action expected safety (:class:`ViewSet`);
- :class:`ScorerNet`, a small fully convolutional net, reads the observation maps, the lcb
  map of the observation and the state, and predicts a logit per pixel; a cell's score is the
  value at its centre. The lcb map enters as a residual and the last layer starts at zero, so
  an unfitted scorer ranks the cells exactly as lcb does;
- :func:`fit_scorer` minimises the cross entropy against the soft targets on the allowed
  cells (reported as the KL divergence, 0 at a perfect fit), and keeps the epoch whose
  chosen actions are worth most on validation views (:func:`chosen_value`: the mean expected
  safety of each view's argmax, under the same divert penalty as the selector);
- :class:`FittedSelector` is the agent (``fitted:PATH`` in :func:`agents.make_agent`).

Every reported landing rate is still the Bernoulli touchdown outcome; the expected safety is
used only to fit and to choose the epoch.
"""

from __future__ import annotations

import copy
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from agents.registry import LCB_KW
from agents.selectors import (
    ExpectedSafetySelector,
    Selector,
    _decode_entropy_nats,
    _decode_epistemic_nats,
    _decode_prob,
    cell_centres_px,
    state_value,
)

__all__ = [
    "FORMAT",
    "FitLog",
    "FittedSelector",
    "ScorerNet",
    "ViewSet",
    "chosen_value",
    "collect_views",
    "fit_scorer",
    "input_maps",
    "load_scorer",
    "save_scorer",
]

FORMAT = "bennu-hd-fitted-1"
#: input channels of :func:`input_maps`, in order
CHANNELS = ("prob_safe", "entropy", "epistemic", "image", "lcb", "expected_safety",
            "radius", "gsd", "steps_left", "budget_left", "sun_incidence")  # fmt: skip
LCB_CHANNEL = CHANNELS.index("lcb")
_EPS = 1e-6
DIVERT_WEIGHT = LCB_KW["divert_weight"]  # the same penalty as lcb's


def _blur(p: np.ndarray, sigma_px: float) -> np.ndarray:
    return cv2.GaussianBlur(np.ascontiguousarray(p, np.float32), (0, 0),
                            sigmaX=max(sigma_px, 1e-3), borderType=cv2.BORDER_CONSTANT)  # fmt: skip


def input_maps(obs: Mapping[str, np.ndarray], *, image_size: int, nav_sigma_m: float,
               lower_bound: float = LCB_KW["lower_bound"]) -> np.ndarray:  # fmt: skip
    """The scorer's input ``(len(CHANNELS), Q, Q)`` float32 for one observation.

    The observation's maps on [0, 1] (entropy and mutual information over ln 2), P(safe) and
    its lower confidence bound (``lower_bound`` MC standard deviations; lcb's map) blurred by
    the touchdown dispersion with lcb's settings (``agents.registry.LCB_KW``), the distance from the
    view centre (metres / 10), and the state's GSD (/ 0.1 m), decisions left (/ 3), divert
    budget left (/ 10 m) and sun incidence (/ 90 deg) as constant planes.
    """
    p = _decode_prob(obs)
    q = p.shape[-1]
    ent = _decode_entropy_nats(obs) / math.log(2.0)
    mi = _decode_epistemic_nats(obs)
    img = np.asarray(obs["image"], np.float32).reshape(q, q) / 255.0
    st = obs["state"]
    pix_m = float(state_value(st, "gsd_m")) * image_size / q
    sigma_px = LCB_KW["sigma_scale"] * nav_sigma_m / max(pix_m, 1e-9)
    lcb = ExpectedSafetySelector(lower_bound=lower_bound).safety_map(obs)
    yy, xx = np.mgrid[0:q, 0:q].astype(np.float32)
    mid = (q - 1) / 2.0
    radius = np.hypot(yy - mid, xx - mid) * pix_m / 10.0
    planes = [float(state_value(st, "gsd_m")) / 0.1, float(state_value(st, "steps_left")) / 3.0,
              float(state_value(st, "divert_budget_left_m")) / 10.0,
              float(state_value(st, "sun_incidence_deg")) / 90.0]  # fmt: skip
    out = np.empty((len(CHANNELS), q, q), np.float32)
    out[0], out[1], out[2], out[3] = p, ent, mi / math.log(2.0), img
    out[4], out[5], out[6] = _blur(lcb, sigma_px), _blur(p, sigma_px), radius
    for i, v in enumerate(planes):
        out[7 + i] = v
    return out


class ScorerNet(nn.Module):
    """The expected safety's logit: ``alpha * logit(lcb)`` plus a learned per-pixel correction.

    Four 3 x 3 convolutions (dilations 1, 2, 4, 1: a receptive field of 17 observation
    pixels, 3.4-6.8 m at the default GSDs) with ReLU and a 1 x 1 output layer that starts at
    zero; :func:`cell_logits` adds ``alpha * logit(lcb)`` (``alpha`` learned, starting at 1).
    """

    def __init__(self, channels: int = len(CHANNELS), width: int = 16) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = channels
        for d in (1, 2, 4, 1):
            layers += [nn.Conv2d(c, width, 3, padding=d, dilation=d), nn.ReLU()]
            c = width
        self.body = nn.Sequential(*layers)
        self.out = nn.Conv2d(width, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.alpha = nn.Parameter(torch.ones(()))
        self.width = int(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, C, Q, Q)`` inputs -> ``(N, Q, Q)`` learned correction to lcb's logit."""
        return self.out(self.body(x))[:, 0]


def _cell_grid(grid_size: int, size: int, image_size: int) -> torch.Tensor:
    """``(1, 1, G*G, 2)`` sampling grid of the cell centres for ``F.grid_sample``."""
    rows, cols = cell_centres_px(grid_size, size, image_size)
    g = np.stack([2 * cols / (size - 1) - 1, 2 * rows / (size - 1) - 1], axis=-1)
    return torch.as_tensor(g, dtype=torch.float32).view(1, 1, -1, 2)


def cell_logits(net: ScorerNet, x: torch.Tensor, grid_size: int, image_size: int) -> torch.Tensor:
    """``(N, G*G)`` logits at the cell centres: the correction and the lcb map are sampled
    bilinearly at the centres (as the selectors sample), then lcb's logit is added."""
    grid = _cell_grid(grid_size, x.shape[-1], image_size).expand(x.shape[0], -1, -1, -1)
    maps = torch.stack([net(x), x[:, LCB_CHANNEL]], dim=1)
    corr, lcb = F.grid_sample(maps, grid, align_corners=True)[:, :, 0].unbind(1)
    return corr + net.alpha * torch.logit(lcb.clamp(_EPS, 1 - _EPS))


@dataclass
class ViewSet:
    """Views of replay episodes with every action's expected safety (for fitting)."""

    inputs: np.ndarray  # (N, C, Q, Q) float16: input_maps of each view
    mask: np.ndarray  # (N, G*G) bool: the env's action mask
    target: np.ndarray  # (N, G*G) float32: action_expected_safety()
    divert: np.ndarray  # (N, G*G) float32: divert distance of each cell, metres
    scene: np.ndarray  # (N,) str: the scene's name
    steps_left: np.ndarray  # (N,) int: decisions left including this one (1 = the last)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.mask.shape[0])

    def subset(self, keep: np.ndarray) -> ViewSet:
        """The views where ``keep`` (bool (N,) or indices) holds."""
        return ViewSet(self.inputs[keep], self.mask[keep], self.target[keep], self.divert[keep],
                       self.scene[keep], self.steps_left[keep], dict(self.meta))  # fmt: skip

    def save(self, path: str | Path) -> None:
        """Write an ``.npz`` atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
        os.close(fd)
        try:
            np.savez(tmp, inputs=self.inputs, mask=self.mask, target=self.target,
                     divert=self.divert, scene=self.scene, steps_left=self.steps_left,
                     meta=np.array(repr(self.meta)))  # fmt: skip
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    @classmethod
    def load(cls, path: str | Path) -> ViewSet:
        """Read what :meth:`save` wrote."""
        import ast

        with np.load(path) as z:
            return cls(z["inputs"], z["mask"], z["target"], z["divert"], z["scene"],
                       z["steps_left"], ast.literal_eval(str(z["meta"])))  # fmt: skip


def collect_views(env: Any, scenes: Sequence[Mapping[str, Any]], *, episodes: int = 4,
                  seed: int = 0, behaviour: Selector | None = None, explore: float = 0.3,
                  progress: bool = True) -> ViewSet:  # fmt: skip
    """Fly ``behaviour`` (default lcb) ``episodes`` times on every scene and keep every view.

    Episode ``e`` of scene ``j`` starts from ``reset(seed=seed + j * episodes + e)``. Before
    the last decision a share ``explore`` of the moves is a uniformly random allowed cell
    (seeded), so that the later levels' views are not all lcb's.
    """
    from agents.registry import make_agent

    base = env.unwrapped
    cfg = base.config
    pol = behaviour if behaviour is not None else make_agent("lcb")
    pol.bind(env)
    rng = np.random.default_rng([seed, 7])
    xs, masks, targets, diverts, names, left = [], [], [], [], [], []
    plan = [(seed + j * episodes + e, row) for j, row in enumerate(scenes)
            for e in range(episodes)]  # fmt: skip
    for ep_seed, row in tqdm(plan, desc="views", unit="ep", disable=not progress):
        obs, _ = env.reset(seed=ep_seed, options={"scene": dict(row)})
        done = False
        while not done:
            mask = np.asarray(base.action_masks(), bool)
            k = int(round(float(state_value(obs["state"], "steps_left"))))
            xs.append(input_maps(obs, image_size=cfg["image_size"],
                                 nav_sigma_m=cfg["nav_sigma_m"]).astype(np.float16))  # fmt: skip
            masks.append(mask)
            targets.append(np.asarray(base.action_expected_safety(), np.float32))
            diverts.append(pol.divert_m(obs, pol.grid_size).astype(np.float32))
            names.append(str(row["name"]))
            left.append(k)
            if k > 1 and rng.random() < explore:
                action = int(rng.choice(np.flatnonzero(mask)))
            else:
                action = pol.select(obs, mask)
            obs, _, terminated, truncated, _ = env.step(action)
            done = bool(terminated or truncated)
    meta = {"episodes": int(episodes), "seed": int(seed), "explore": float(explore),
            "behaviour": getattr(pol, "name", type(pol).__name__),
            "scenes": len(scenes)}  # fmt: skip
    return ViewSet(np.stack(xs), np.stack(masks), np.stack(targets), np.stack(diverts),
                   np.array(names), np.array(left, np.int16), meta)  # fmt: skip


def _choose(score: np.ndarray, views: ViewSet, divert_weight: float) -> np.ndarray:
    """Each view's argmax of ``score - divert_weight * divert`` over the allowed cells."""
    s = np.where(views.mask, score - divert_weight * views.divert, -np.inf)
    return np.argmax(s, axis=1)


def chosen_value(score: np.ndarray, views: ViewSet, divert_weight: float = DIVERT_WEIGHT,
                 last_only: bool = True) -> float:  # fmt: skip
    """Mean expected safety of each view's chosen cell (only the last decisions' views when
    ``last_only``): how good a score's choices are, without touchdown noise."""
    pick = _choose(score, views, divert_weight)
    val = views.target[np.arange(len(views)), pick]
    keep = views.steps_left == 1 if last_only else np.ones(len(views), bool)
    return float(val[keep].mean()) if keep.any() else math.nan


@dataclass
class FitLog:
    """Per epoch: training loss, validation loss and validation chosen value."""

    epochs: list[dict[str, float]] = field(default_factory=list)
    best_epoch: int = 0
    best_value: float = -math.inf


def predict_scores(net: ScorerNet, views: ViewSet, grid_size: int, image_size: int,
                   batch: int = 256) -> np.ndarray:  # fmt: skip
    """``(N, G*G)`` predicted expected safety of every cell of ``views``."""
    net.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(views), batch):
            x = torch.as_tensor(views.inputs[i : i + batch].astype(np.float32))
            out.append(torch.sigmoid(cell_logits(net, x, grid_size, image_size)).numpy())
    return np.concatenate(out) if out else np.zeros((0, grid_size * grid_size), np.float32)


def _loss(net: ScorerNet, views: ViewSet, idx: np.ndarray, grid_size: int,
          image_size: int) -> torch.Tensor:  # fmt: skip
    x = torch.as_tensor(views.inputs[idx].astype(np.float32))
    y = torch.as_tensor(views.target[idx])
    m = torch.as_tensor(views.mask[idx], dtype=torch.float32)
    logit = cell_logits(net, x, grid_size, image_size)
    # cross entropy minus the targets' own entropy: the KL divergence, 0 at a perfect fit
    yc = y.clamp(1e-7, 1 - 1e-7)
    floor = -(yc * torch.log(yc) + (1 - yc) * torch.log1p(-yc))
    kl = F.binary_cross_entropy_with_logits(logit, y, reduction="none") - floor
    return (kl * m).sum() / m.sum().clamp_min(1.0)


def fit_scorer(train: ViewSet, val: ViewSet, *, epochs: int = 30, lr: float = 1e-3,
               weight_decay: float = 1e-4, batch: int = 64, width: int = 16, seed: int = 0,
               grid_size: int = 16, image_size: int = 256, divert_weight: float = DIVERT_WEIGHT,
               progress: bool = True) -> tuple[ScorerNet, FitLog]:  # fmt: skip
    """Fit a :class:`ScorerNet` on ``train``; return the epoch (0 = unfitted, lcb's ranking)
    with the highest :func:`chosen_value` on ``val`` and the log."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = ScorerNet(train.inputs.shape[1], width)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    log = FitLog()
    best = copy.deepcopy(net.state_dict())

    def evaluate(epoch: int, train_loss: float) -> None:
        nonlocal best
        score = predict_scores(net, val, grid_size, image_size)
        with torch.no_grad():
            vl = float(_loss(net, val, np.arange(min(len(val), 2048)), grid_size, image_size))
        row = {"epoch": epoch, "train_loss": train_loss, "val_loss": vl,
               "val_value_last": chosen_value(score, val, divert_weight),
               "val_value_all": chosen_value(score, val, divert_weight, False)}  # fmt: skip
        log.epochs.append(row)
        if row["val_value_last"] > log.best_value:
            log.best_value, log.best_epoch = row["val_value_last"], epoch
            best = copy.deepcopy(net.state_dict())

    with torch.no_grad():  # epoch 0: the unfitted scorer (lcb's ranking)
        evaluate(0, float(_loss(net, train, np.arange(min(len(train), 2048)), grid_size,
                                image_size)))  # fmt: skip
    bar = tqdm(range(1, epochs + 1), desc="fit", unit="epoch", disable=not progress)
    for epoch in bar:
        net.train()
        order = rng.permutation(len(train))
        losses = []
        for i in range(0, len(order), batch):
            loss = _loss(net, train, order[i : i + batch], grid_size, image_size)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        evaluate(epoch, float(np.mean(losses)))
        bar.set_postfix(val=f"{log.epochs[-1]['val_value_last']:.4f}", best=log.best_epoch)
    net.load_state_dict(best)
    net.eval()
    return net, log


def save_scorer(net: ScorerNet, path: str | Path, provenance: Mapping[str, Any] | None = None,
                divert_weight: float = DIVERT_WEIGHT) -> None:  # fmt: skip
    """Write the scorer atomically (``torch.save`` of plain types)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "channels": list(CHANNELS), "width": net.width,
            "divert_weight": float(divert_weight), "state_dict": net.state_dict(),
            "provenance": dict(provenance or {})}  # fmt: skip
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(blob, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_scorer(path: str | Path) -> tuple[ScorerNet, dict[str, Any]]:
    """The scorer at ``path`` and its file's other fields; ValueError for another format."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no fitted scorer at {p}: fit one with scripts/fit_selector.py")
    blob = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{p} is not a {FORMAT} file (format {blob.get('format')!r})"
                         if isinstance(blob, dict) else f"{p} is not a fitted scorer")  # fmt: skip
    if list(blob["channels"]) != list(CHANNELS):
        raise ValueError(f"{p} was fitted on inputs {blob['channels']}, this code makes "
                         f"{list(CHANNELS)}: refit it")  # fmt: skip
    net = ScorerNet(len(CHANNELS), int(blob["width"]))
    net.load_state_dict(blob["state_dict"])
    net.eval()
    return net, {k: v for k, v in blob.items() if k != "state_dict"}


class FittedSelector(Selector):
    """The cell of highest fitted expected safety, minus ``divert_weight`` per metre."""

    def __init__(self, net: ScorerNet, divert_weight: float = DIVERT_WEIGHT, **kw: Any) -> None:
        super().__init__(divert_weight=divert_weight, **kw)
        self.net = net.eval()
        self.name = "fitted"

    @classmethod
    def load(cls, path: str | Path, **kw: Any) -> FittedSelector:
        """The selector of a file written by :func:`save_scorer`."""
        net, info = load_scorer(path)
        kw.setdefault("divert_weight", float(info.get("divert_weight", DIVERT_WEIGHT)))
        return cls(net, **kw)

    def scores(self, obs: Mapping[str, np.ndarray], index: int = 0) -> np.ndarray:
        x = input_maps(obs, image_size=self.image_size, nav_sigma_m=self.nav_sigma_m)
        with torch.no_grad():
            logit = cell_logits(self.net, torch.as_tensor(x[None]), self.grid_size,
                                self.image_size)  # fmt: skip
        p = torch.sigmoid(logit)[0].numpy().astype(np.float64)
        return p - self.divert_weight * self.divert_m(obs, self.grid_size)

    def __repr__(self) -> str:
        return f"FittedSelector(width={self.net.width}, divert_weight={self.divert_weight})"

"""A Stable-Baselines3 features extractor for ``BennuHD-v0``'s Dict observation.

:class:`BennuFeatures` stacks the ``safety``, ``entropy`` and ``image`` maps (each
``(1, S, S)`` uint8; SB3 scales image spaces to [0, 1] before the extractor) into a 3-channel
input, average-pools it to at most ``cnn_size`` (64 by default; 32 is faster), runs a small
strided CNN (3 convolutions, no NatureCNN: that needs >= 36 x 36 inputs) whose flattened output
keeps the spatial layout the grid action needs, and concatenates an MLP embedding of the
``state`` vector (signed ``log1p``-compressed, since altitudes and angles differ by orders of
magnitude). :func:`policy_kwargs` returns the ``policy_kwargs`` for ``PPO("MultiInputPolicy",
...)``.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from agents.prior import PRIOR_KEY

__all__ = [
    "BennuCellScores",
    "BennuFeatures",
    "CellPolicyNet",
    "init_cell_policy",
    "policy_kwargs",
    "space_from_spec",
    "space_spec",
]

MAP_KEYS = ("safety", "entropy", "epistemic", "image")


def _inputs(space: gym.spaces.Dict, map_keys: tuple[str, ...]) -> tuple[tuple[str, ...], int, int]:
    """The map keys present in ``space``, their side and the state length (0: no state)."""
    keys = tuple(k for k in map_keys if k in space.spaces)
    if not keys:
        raise ValueError(f"observation space has none of the maps {map_keys}")
    n_state = int(space.spaces["state"].shape[0]) if "state" in space.spaces else 0
    return keys, int(space.spaces[keys[0]].shape[-1]), n_state


def _compressed_state(observations: dict[str, torch.Tensor]) -> torch.Tensor:
    """The state vector as ``sign(x) log1p|x|`` (altitudes in metres next to fractions)."""
    s = observations["state"].float()
    return torch.sign(s) * torch.log1p(s.abs())


class BennuFeatures(BaseFeaturesExtractor):
    """CNN on the stacked maps + MLP on the state vector, concatenated.

    ``cnn_size``: side the maps are pooled to before the CNN (a power-of-two divisor of S or
    S itself). ``map_keys``: which maps to stack (default safety, entropy, image; those absent
    from the space are skipped). Output size ``cnn_dim + state_dim``.
    """

    def __init__(
        self,
        observation_space: gym.spaces.Dict,
        *,
        cnn_size: int = 64,
        cnn_dim: int = 256,
        state_dim: int = 64,
        channels: tuple[int, int, int] = (32, 64, 64),
        map_keys: tuple[str, ...] = MAP_KEYS,
    ) -> None:
        keys, size, n_state = _inputs(observation_space, map_keys)
        has_state = n_state > 0
        super().__init__(observation_space, features_dim=cnn_dim + (state_dim if has_state else 0))
        self.map_keys = keys
        self.pool: nn.Module = nn.Identity()
        if size > cnn_size:
            if size % cnn_size:
                raise ValueError(f"cnn_size {cnn_size} must divide the map size {size}")
            self.pool = nn.AvgPool2d(size // cnn_size)
            size = cnn_size
        c1, c2, c3 = channels
        self.cnn = nn.Sequential(
            nn.Conv2d(len(keys), c1, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(c2, c3, 3, stride=2 if size >= 32 else 1, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, len(keys), size, size)).shape[1]
        self.cnn_head = nn.Sequential(nn.Linear(n_flat, cnn_dim), nn.ReLU())
        self.state_net: nn.Module | None = None
        if has_state:
            self.state_net = nn.Sequential(
                nn.Linear(n_state, state_dim), nn.ReLU(), nn.Linear(state_dim, state_dim), nn.ReLU()
            )

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        maps = torch.cat([observations[k].float() for k in self.map_keys], dim=1)
        feats = self.cnn_head(self.cnn(self.pool(maps)))
        if self.state_net is None:
            return feats
        return torch.cat([feats, self.state_net(_compressed_state(observations))], dim=1)


class BennuCellScores(BaseFeaturesExtractor):
    """Fully convolutional cell scores for the ``G x G`` grid action, plus value features.

    A small CNN on the stacked maps and two coordinate channels (offset from the image centre,
    so that divert costs can be learnt) reads every cell's patch (with a margin) into a
    ``grid_size x grid_size`` feature map, mixes neighbouring cells and reduces them by
    a 1x1 conv to one score per cell: the first ``G*G`` outputs, in action order (row-major,
    row 0 at the top). The rest are value features: the pooled trunk and an MLP of the state.
    With an empty policy MLP and :func:`init_cell_policy` the action logits start as these
    scores, so the policy is translation-equivariant like the greedy selector and learns far
    faster than a flattened CNN with a dense head.

    ``state_conditioning=True`` modulates the cell features by the state (FiLM: a per-channel
    scale ``1 + gamma(s)`` and shift ``beta(s)`` from the compressed state vector, zero at
    initialisation), so one filter bank can score cells differently at 0.4 and 0.2 m
    observation pixels or with little divert budget left.

    ``prior=NAME`` (a heuristic, e.g. ``"greedy-mean"``) reads its cell scores from the
    observation's ``"prior"`` key (:class:`agents.prior.PriorInObservation`): the cell
    features are mixed with the prior's map by a 3x3 conv, and the cell scores are
    ``gain x prior`` plus a learnt residual that starts at zero (``gain`` is learnt, from
    ``prior_gain``). Such a policy starts as the heuristic: its deterministic action is the
    heuristic's pick.

    ``residual_bound=B`` (with a prior) keeps the policy near its heuristic wherever it is
    flown: the residual enters as ``B tanh(r / B)``, the gain stays fixed at ``prior_gain``,
    and :func:`init_cell_policy` freezes the identity action head. Every action logit is then
    within ``B`` of ``prior_gain x prior``, so the deterministic pick is always a cell whose
    prior score is within ``2 B / prior_gain`` of the best allowed one: a learnt re-ranking of
    the heuristic's near-ties, which cannot drift to cells the heuristic rates far worse.
    """

    def __init__(
        self,
        observation_space: gym.spaces.Dict,
        *,
        grid_size: int = 16,
        channels: int = 24,
        state_dim: int = 32,
        map_keys: tuple[str, ...] = MAP_KEYS,
        state_conditioning: bool = False,
        prior: str | None = None,
        prior_gain: float = 20.0,
        residual_bound: float | None = None,
    ) -> None:
        keys, size, n_state = _inputs(observation_space, map_keys)
        if size % grid_size:
            raise ValueError(f"grid_size {grid_size} must divide the map size {size}")
        has_state = n_state > 0
        g2 = grid_size * grid_size
        super().__init__(observation_space, features_dim=g2 + channels + (state_dim * has_state))
        self.map_keys = keys
        self.grid_size = grid_size
        lin = torch.linspace(-1.0, 1.0, size)
        yy, xx = torch.meshgrid(lin, lin, indexing="ij")
        self.register_buffer("coords", torch.stack([xx, yy])[None], persistent=False)
        c = channels
        # The first conv reads each cell's patch of the maps with half a patch of margin on
        # every side (stride P = map side / G, kernel P + 2 (P // 2)), so the rest of the trunk
        # works at G x G. PPO's minibatch updates dominate a CPU run, and this costs a sixth
        # of a full-resolution trunk.
        p = size // grid_size
        self.trunk = nn.Sequential(
            nn.Conv2d(len(keys) + 2, c, p + 2 * (p // 2), stride=p, padding=p // 2),
            nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=1),
            nn.ReLU(),
        )
        self.score = nn.Conv2d(c, 1, 1)
        self.state_net: nn.Module | None = None
        if has_state:
            self.state_net = nn.Sequential(nn.Linear(n_state, state_dim), nn.ReLU())
        self.film: nn.Module | None = None
        if state_conditioning:
            if not has_state:
                raise ValueError("state_conditioning needs a 'state' observation")
            self.film = nn.Linear(n_state, 2 * c)
        self.prior = prior
        self.prior_mix: nn.Module | None = None
        if prior is not None:
            got = observation_space.spaces.get(PRIOR_KEY)
            if got is None or tuple(got.shape) != (g2,):
                raise ValueError(f"prior={prior!r} needs a {PRIOR_KEY!r} observation of "
                                 f"shape ({g2},) (agents.prior.PriorInObservation); "
                                 f"got {got}")  # fmt: skip
            if not prior_gain > 0:
                raise ValueError(f"prior_gain must be > 0, got {prior_gain}")
            self.prior_mix = nn.Sequential(nn.Conv2d(c + 1, c, 3, padding=1), nn.ReLU())
            log_gain = torch.tensor(math.log(prior_gain))
            if residual_bound is None:
                self.log_prior_gain = nn.Parameter(log_gain)
            else:
                self.register_buffer("log_prior_gain", log_gain)  # fixed: the bound's scale
        if residual_bound is not None:
            if prior is None:
                raise ValueError("residual_bound bounds a residual: it needs a prior")
            if isinstance(residual_bound, bool) or not 0 < float(residual_bound) < math.inf:
                raise ValueError(f"residual_bound must be a finite number > 0, got "
                                 f"{residual_bound!r}")  # fmt: skip
        self.residual_bound = None if residual_bound is None else float(residual_bound)
        self.zero_init_()

    def zero_init_(self) -> None:
        """Zero what starts at zero: FiLM's scale and shift, and with a prior the residual
        scores. SB3's orthogonal initialisation re-draws every layer of the extractor after
        construction, so :func:`init_cell_policy` calls this again."""
        with torch.no_grad():
            if self.film is not None:
                self.film.weight.zero_()
                self.film.bias.zero_()
            if self.prior is not None:
                self.score.weight.zero_()
                self.score.bias.zero_()

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        maps = torch.cat([observations[k].float() for k in self.map_keys], dim=1)
        coords = self.coords.expand(maps.shape[0], -1, -1, -1)
        h = self.trunk(torch.cat([maps, coords], dim=1))
        if self.film is not None:
            gamma, beta = self.film(_compressed_state(observations)).chunk(2, dim=1)
            h = h * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
        if self.prior_mix is None:
            scores = self.score(h).flatten(1)
        else:
            g = self.grid_size
            prior = observations[PRIOR_KEY].float().reshape(-1, 1, g, g)
            h = self.prior_mix(torch.cat([h, prior], dim=1))
            residual = self.score(h).flatten(1)
            if self.residual_bound is not None:
                b = self.residual_bound
                residual = b * torch.tanh(residual / b)
            scores = self.log_prior_gain.exp() * prior.flatten(1) + residual
        parts = [scores, h.mean(dim=(2, 3))]
        if self.state_net is not None:
            parts.append(self.state_net(_compressed_state(observations)))
        return torch.cat(parts, dim=1)


def init_cell_policy(model: Any, gain: float = 1.0) -> None:
    """Make a PPO model built with :class:`BennuCellScores` start from its cell scores.

    Sets the action head to ``gain`` x the identity on the first ``G*G`` features (zero
    elsewhere, zero bias); the head stays trainable, unless the extractor bounds its residual
    (``residual_bound``): then the head is frozen, so the bound holds for the logits. Zeroes
    again what the extractors start at zero (:meth:`BennuCellScores.zero_init_`), which SB3's
    orthogonal init had re-drawn.
    """
    pol = model.policy
    bounded = False
    for name in ("features_extractor", "pi_features_extractor", "vf_features_extractor"):
        ext = getattr(pol, name, None)
        if isinstance(ext, BennuCellScores):
            ext.zero_init_()
            bounded |= ext.residual_bound is not None and name != "vf_features_extractor"
    net = model.policy.action_net
    n = net.out_features
    with torch.no_grad():
        net.weight.zero_()
        net.weight[:, :n] = gain * torch.eye(n)
        net.bias.zero_()
    net.requires_grad_(not bounded)


def policy_kwargs(
    cnn_size: int = 64, net_arch: Any = None, *, kind: str = "cnn", grid_size: int = 16,
    **extractor_kwargs: Any,
) -> dict[str, Any]:  # fmt: skip
    """``policy_kwargs`` for SB3's ``MultiInputPolicy``.

    ``kind="cells"``: :class:`BennuCellScores` with no policy MLP (call
    :func:`init_cell_policy` on the model); ``"cnn"``: :class:`BennuFeatures`.
    """
    if kind == "cells":
        return {
            "features_extractor_class": BennuCellScores,
            "features_extractor_kwargs": {"grid_size": grid_size, **extractor_kwargs},
            "net_arch": net_arch if net_arch is not None else {"pi": [], "vf": [64]},
        }
    if kind != "cnn":
        raise ValueError(f"unknown policy kind {kind!r}; choose 'cells' or 'cnn'")
    return {
        "features_extractor_class": BennuFeatures,
        "features_extractor_kwargs": {"cnn_size": cnn_size, **extractor_kwargs},
        "net_arch": net_arch if net_arch is not None else {"pi": [256], "vf": [256]},
    }


def space_spec(space: gym.spaces.Dict) -> dict[str, list[int]]:
    """The shapes of a ``BennuHD-v0`` observation space, JSON-friendly (for a saved policy)."""
    return {k: [int(n) for n in sub.shape] for k, sub in space.spaces.items()}


def space_from_spec(spec: dict[str, list[int]]) -> gym.spaces.Dict:
    """An observation space with the shapes of ``spec`` (maps uint8 0-255, ``state`` float)."""
    import numpy as np

    return gym.spaces.Dict({
        k: (gym.spaces.Box(0, 255, tuple(shape), np.uint8) if k in MAP_KEYS
            else gym.spaces.Box(-np.inf, np.inf, tuple(shape), np.float32))
        for k, shape in spec.items()
    })  # fmt: skip


class CellPolicyNet(nn.Module):
    """Actor-critic of plain torch around :class:`BennuCellScores`: ``(logits, value)``.

    The action logits are the ``G*G`` cell scores themselves (what :func:`init_cell_policy`
    makes of SB3's head) and the value is a 64-unit MLP on the cell scorer's features. It takes
    raw observations (maps 0-255, as the env gives them; SB3 scales them before its extractor).
    RLlib's PPO trains it (:mod:`agents.rllib`); scoring a saved one needs only torch.
    """

    def __init__(self, observation_space: gym.spaces.Dict, *, grid_size: int = 16,
                 vf_hidden: int = 64, **extractor_kwargs: Any) -> None:  # fmt: skip
        super().__init__()
        self.grid_size = int(grid_size)
        self.extractor = BennuCellScores(observation_space, grid_size=grid_size,
                                         **extractor_kwargs)  # fmt: skip
        self.vf = nn.Sequential(nn.Linear(self.extractor.features_dim, vf_hidden), nn.Tanh(),
                                nn.Linear(vf_hidden, 1))  # fmt: skip

    def features(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """The cell scorer's output for raw observations (maps scaled to [0, 1] here)."""
        obs = {k: (v.float() / 255.0 if k in MAP_KEYS else v.float())
               for k, v in observations.items()}  # fmt: skip
        return self.extractor(obs)

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        """The action logits (one per cell, in action order) from :meth:`features`."""
        return features[:, : self.grid_size * self.grid_size]

    def value(self, features: torch.Tensor) -> torch.Tensor:
        """The state value, shape ``(B,)``, from :meth:`features`."""
        return self.vf(features).squeeze(-1)

    def forward(self, observations: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.features(observations)
        return self.logits(f), self.value(f)

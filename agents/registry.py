"""Agents by name: ``make_agent("greedy-uncertainty", env=env)``.

Names: ``random``, ``nadir``, ``greedy`` (no uncertainty screening), ``greedy-uncertainty``,
``greedy-mean`` (mean footprint filter, screened), ``expected-safety`` (P(safe) blurred by
the touchdown dispersion), ``lcb`` (the same on a lower confidence bound of P(safe)),
``oracle``, ``ppo:PATH`` and
``maskable-ppo:PATH`` (a saved Stable-Baselines3 / sb3-contrib model; ``maskable-ppo:default``
is the shipped policy, :func:`default_policy_path`) and ``rllib-ppo:PATH`` (a ``.pt`` written by
:func:`agents.rllib.train_rllib`; loading it needs only torch) and ``fitted:PATH`` (a target
scorer fitted to the truth's expected safety, :mod:`agents.fitted`). Every agent has
``predict(observation, state=None, episode_start=None, deterministic=True, action_masks=None)``
and ``bind(env)``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np

from agents.selectors import (
    ExpectedSafetySelector,
    GreedySelector,
    NadirSelector,
    OracleSelector,
    RandomSelector,
    Selector,
    _env_call,
)

__all__ = [
    "AGENT_NAMES",
    "SB3Agent",
    "TorchPolicyAgent",
    "default_policy_path",
    "make_agent",
    "make_bennu_env",
    "parse_agent_list",
    "require_sb3_contrib",
]

AGENT_NAMES = ("random", "nadir", "greedy", "greedy-uncertainty", "greedy-mean",
               "expected-safety", "lcb", "oracle")  # fmt: skip
#: parameters of the risk-aware selectors, chosen on the validation split with the shipped
#: checkpoint (scripts/tune_selectors.py, docs/results/selector_tuning.md)
EXPECTED_SAFETY_KW: dict[str, float] = {"divert_weight": 0.02, "sigma_scale": 1.0}
LCB_KW: dict[str, float] = {"divert_weight": 0.02, "sigma_scale": 1.0, "lower_bound": 0.5}
MODEL_PREFIXES = ("ppo", "maskable-ppo", "rllib-ppo", "fitted")
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


def default_policy_path(algo: str = "maskable-ppo") -> Path:
    """The shipped policy of ``algo`` (``agents/weights/<algo>_default.zip``; its provenance
    in the ``.json`` beside it). FileNotFoundError when none is shipped for ``algo``."""
    p = WEIGHTS_DIR / f"{algo}_default.zip"
    if not p.is_file():
        shipped = sorted(q.name for q in WEIGHTS_DIR.glob("*_default.zip"))
        raise FileNotFoundError(
            f"no shipped {algo} policy ({p}); shipped: {shipped or 'none'}. Train one with "
            "`python scripts/policy_curve.py` (docs/agents.md) or pass a path, "
            f"{algo}:PATH"
        )
    return p


def make_bennu_env(env_id: str = "BennuHD-v0", **kwargs: Any) -> Any:
    """``gym.make(env_id, config=kwargs)``.

    No TimeLimit: every episode ends by termination at touchdown after ``descent_steps``
    decisions, and a TimeLimit of that length would also flag the touchdown step as
    truncated (value bootstrapping on a terminal state).
    """
    import gymnasium as gym

    import hd_gym  # noqa: F401 - registers the BennuHD envs

    # config keys go in ``config=``: ``source`` as a keyword would name the env's ViewSource
    return gym.make(env_id, config=dict(kwargs))


def require_sb3_contrib() -> None:
    """Raise a clear ImportError when sb3-contrib (MaskablePPO) is missing."""
    if importlib.util.find_spec("sb3_contrib") is None:
        raise ImportError(
            "maskable-ppo needs sb3-contrib, which is not installed: pip install sb3-contrib"
        )


class SB3Agent:
    """A saved SB3 model behind the selectors' interface (masks passed on to MaskablePPO)."""

    def __init__(self, model: Any, *, masked: bool = False, name: str = "ppo") -> None:
        self.model = model
        self.masked = masked
        self.name = name
        self.env: Any = None
        # a residual policy (agents.prior) reads its heuristic's scores from the observation
        policy = model.policy
        ext = getattr(policy, "pi_features_extractor", None) or policy.features_extractor
        self.prior: str | None = getattr(ext, "prior", None)
        self._prior_selector: Any = None
        if self.prior is not None:
            from agents.prior import prior_selector

            self._prior_selector = prior_selector(self.prior)

    @classmethod
    def load(cls, path: str | Path, *, masked: bool = False, device: str = "auto") -> SB3Agent:
        """Load ``path`` (a ``.zip`` written by SB3) as PPO or MaskablePPO."""
        if masked:
            require_sb3_contrib()
        p = Path(path)
        if not p.exists() and p.with_suffix(".zip").exists():
            p = p.with_suffix(".zip")
        if not p.exists():
            raise FileNotFoundError(f"no saved policy at {path}")
        if masked:
            from sb3_contrib import MaskablePPO

            model = MaskablePPO.load(p, device=device)
        else:
            from stable_baselines3 import PPO

            model = PPO.load(p, device=device)
        return cls(model, masked=masked, name=f"{'maskable-ppo' if masked else 'ppo'}:{p}")

    def bind(self, env: Any) -> SB3Agent:
        self.env = env
        if self._prior_selector is not None:
            self._prior_selector.bind(env)
        return self

    def reset(self, seed: int | None = None) -> None:
        """Start of an episode (nothing to do: PPO here is not recurrent)."""

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        action_masks: np.ndarray | None = None,
    ) -> tuple[np.ndarray, Any]:
        if self._prior_selector is not None:
            from agents.prior import add_prior

            observation = add_prior(observation, self._prior_selector)
        if self.masked:
            if action_masks is None and self.env is not None:
                masks = _env_call(self.env, "action_masks")
                action_masks = np.stack(masks) if np.ndim(observation["safety"]) == 4 else masks[0]
            return self.model.predict(
                observation,
                state=state,
                episode_start=episode_start,
                deterministic=deterministic,
                action_masks=action_masks,
            )
        return self.model.predict(
            observation, state=state, episode_start=episode_start, deterministic=deterministic
        )

    def __repr__(self) -> str:
        return f"SB3Agent({self.name!r})"


class TorchPolicyAgent:
    """A policy saved by :func:`agents.rllib.train_rllib` (torch only): masked argmax or sample.

    The file holds :class:`agents.policy.CellPolicyNet`'s weights and constructor arguments
    and the observation shapes; the env's ``action_masks()`` are applied as MaskablePPO does.
    """

    def __init__(self, net: Any, *, name: str = "rllib-ppo", seed: int | None = None) -> None:
        self.net = net.eval()
        self.name = name
        self.env: Any = None
        self.provenance: dict[str, Any] = {}
        self._rng = np.random.default_rng(seed)

    @classmethod
    def load(cls, path: str | Path, *, device: str = "cpu") -> TorchPolicyAgent:
        """Read ``path``; ValueError when it is not such a policy file."""
        import torch

        from agents.policy import CellPolicyNet, space_from_spec

        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"no saved policy at {path}")
        try:
            blob = torch.load(p, map_location=device, weights_only=True)
            fmt = blob.get("format")
        except Exception as exc:
            raise ValueError(f"{p} is not a policy file of agents.rllib: {exc}") from exc
        if fmt != "bennu-hd-torch-policy-1" or blob.get("net") != "CellPolicyNet":
            raise ValueError(f"{p} holds format {fmt!r}, not 'bennu-hd-torch-policy-1': write "
                             "it with agents.rllib.train_rllib")  # fmt: skip
        net = CellPolicyNet(space_from_spec(blob["observation_spec"]), **blob["net_kwargs"])
        net.load_state_dict(blob["state_dict"])
        agent = cls(net, name=f"rllib-ppo:{p}")
        agent.provenance = dict(blob.get("provenance") or {})
        return agent

    def bind(self, env: Any) -> TorchPolicyAgent:
        self.env = env
        return self

    def reset(self, seed: int | None = None) -> None:
        """Start of an episode; ``seed`` reseeds the sampling of ``deterministic=False``."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def logits(self, observation: Any, action_masks: np.ndarray | None = None) -> np.ndarray:
        """Masked logits ``(B, G*G)`` (``-inf`` on invalid cells) for one or a batch of obs."""
        import torch

        single = np.ndim(observation["safety"]) == 3
        obs = {k: torch.as_tensor(np.asarray(v)[None] if single else np.asarray(v))
               for k, v in observation.items() if k != "action_mask"}  # fmt: skip
        with torch.no_grad():
            out = self.net(obs)[0].double().numpy()
        if action_masks is None and "action_mask" in observation:
            action_masks = np.asarray(observation["action_mask"]) > 0.5
        if action_masks is None and self.env is not None:
            masks = _env_call(self.env, "action_masks")
            action_masks = masks[0] if single else np.stack(masks)
        if action_masks is not None:
            m = np.asarray(action_masks, bool).reshape(out.shape)
            out = np.where(m, out, -np.inf)
        return out

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        action_masks: np.ndarray | None = None,
    ) -> tuple[np.ndarray, Any]:
        single = np.ndim(observation["safety"]) == 3
        lg = self.logits(observation, action_masks)
        if deterministic:
            act = lg.argmax(axis=1)
        else:
            p = np.exp(lg - lg.max(axis=1, keepdims=True))
            p /= p.sum(axis=1, keepdims=True)
            act = np.array([self._rng.choice(p.shape[1], p=row) for row in p])
        return (act[0] if single else act), state

    def __repr__(self) -> str:
        return f"TorchPolicyAgent({self.name!r})"


def make_agent(name: str, env: Any = None, **kw: Any) -> Selector | SB3Agent | TorchPolicyAgent:
    """The agent called ``name``, bound to ``env`` when given (see the module docstring)."""
    key = name.strip()
    prefix, _, path = key.partition(":")
    prefix = prefix.lower()
    agent: Selector | SB3Agent | TorchPolicyAgent
    if path and prefix == "rllib-ppo":
        agent = TorchPolicyAgent.load(path.strip(), **kw)
    elif path and prefix == "fitted":
        from agents.fitted import FittedSelector  # torch only when asked for

        agent = FittedSelector.load(path.strip(), **kw)
    elif path and prefix in MODEL_PREFIXES:
        if path.strip().lower() == "default":
            path = str(default_policy_path(prefix))
        agent = SB3Agent.load(path, masked=prefix == "maskable-ppo", **kw)
    elif key.lower() == "random":
        agent = RandomSelector(**kw)
    elif key.lower() == "nadir":
        agent = NadirSelector(**kw)
    elif key.lower() == "greedy":
        agent = GreedySelector(use_uncertainty=False, **kw)
    elif key.lower() == "greedy-uncertainty":
        agent = GreedySelector(use_uncertainty=True, **kw)
    elif key.lower() == "greedy-mean":
        agent = GreedySelector(use_uncertainty=True, footprint="mean", **kw)
        agent.name = "greedy-mean"
    elif key.lower() == "expected-safety":
        agent = ExpectedSafetySelector(**{**EXPECTED_SAFETY_KW, **kw})
    elif key.lower() == "lcb":
        agent = ExpectedSafetySelector(**{**LCB_KW, **kw})
    elif key.lower() == "oracle":
        agent = OracleSelector(**kw)
    else:
        raise ValueError(
            f"unknown agent {name!r}; choose one of {', '.join(AGENT_NAMES)}, ppo:PATH, "
            "maskable-ppo:PATH, rllib-ppo:PATH, fitted:PATH"
        )
    if env is not None:
        agent.bind(env)
    return agent


def parse_agent_list(text: str) -> list[str]:
    """``"random,nadir, ppo:runs/x.zip"`` -> ``["random", "nadir", "ppo:runs/x.zip"]``."""
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ValueError("no agents given")
    for n in names:
        prefix, sep, path = n.partition(":")
        if sep:
            if prefix.lower() not in MODEL_PREFIXES or not path:
                raise ValueError(f"bad agent {n!r}: use ppo:PATH, maskable-ppo:PATH, "
                                 "rllib-ppo:PATH or fitted:PATH")  # fmt: skip
        elif n.lower() not in AGENT_NAMES:
            raise ValueError(f"unknown agent {n!r}; choose from {', '.join(AGENT_NAMES)}")
    return names

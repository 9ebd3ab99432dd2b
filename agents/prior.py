"""A heuristic's cell scores as an observation: the prior of a residual policy.

:class:`PriorInObservation` adds the key ``"prior"`` to ``BennuHD-v0``'s observations: the
``(G*G,)`` scores that a selector (``greedy-mean`` by default) gives every grid cell, computed
by the selector itself from the observation and the env's config. A
:class:`agents.policy.BennuCellScores` built with ``prior=NAME`` adds ``gain x prior`` to its
learnt cell scores, which start at zero: such a policy starts as the heuristic (its
deterministic action is the heuristic's pick) and PPO learns a residual on it.

Agents fill the key in themselves (:func:`add_prior`), so a saved policy is flown on the plain
env by ``bennu-hd benchmark`` like any other.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["PRIOR_KEY", "PriorInObservation", "add_prior", "make_prior_env", "prior_selector"]

PRIOR_KEY = "prior"
# the heuristics' scores are P(safe)-like values minus divert costs of order 1: far inside
PRIOR_BOUND = 1e3
# a prior is a function of the observation alone
_NOT_PRIORS = {"oracle": "reads the ground truth", "random": "scores at random"}


def prior_selector(name: str, env: Any = None) -> Any:
    """The selector called ``name`` (a heuristic of :func:`agents.make_agent`), bound to ``env``.

    ValueError for a learnt policy (``ppo:PATH`` and the like) or an agent without scores.
    """
    from agents.registry import make_agent
    from agents.selectors import Selector

    if ":" in name:
        raise ValueError(f"a prior must be a heuristic, not the saved policy {name!r}")
    if name.strip().lower() in _NOT_PRIORS:
        raise ValueError(f"{name!r} cannot be a prior: it {_NOT_PRIORS[name.strip().lower()]}")
    agent = make_agent(name, env=env)
    if not isinstance(agent, Selector) or type(agent).scores is Selector.scores:
        raise ValueError(f"agent {name!r} has no cell scores to serve as a prior")
    return agent


def _scores(selector: Any, obs: Mapping[str, np.ndarray], index: int = 0) -> np.ndarray:
    s = np.asarray(selector.scores(obs, index), np.float64).reshape(-1)
    return np.clip(s, -PRIOR_BOUND, PRIOR_BOUND).astype(np.float32)


def add_prior(observation: Mapping[str, np.ndarray], selector: Any) -> dict[str, np.ndarray]:
    """``observation`` (one, or a batch with a leading axis) with the ``"prior"`` key added."""
    obs = {k: np.asarray(v) for k, v in observation.items()}
    if obs["safety"].ndim == 4:  # a batch
        n = obs["safety"].shape[0]
        rows = [_scores(selector, {k: v[i] for k, v in obs.items()}, i) for i in range(n)]
        obs[PRIOR_KEY] = np.stack(rows)
    else:
        obs[PRIOR_KEY] = _scores(selector, obs)
    return obs


class PriorInObservation(gym.ObservationWrapper):
    """Adds a heuristic's cell scores to every observation (the key ``"prior"``).

    The scores are the selector's ``scores``: higher is better, on the heuristic's own scale
    (for ``greedy-mean`` a screened P(safe) averaged over the footprint, minus a divert cost).
    """

    def __init__(self, env: gym.Env, prior: str = "greedy-mean") -> None:
        super().__init__(env)
        if not isinstance(env.observation_space, spaces.Dict):
            raise ValueError("PriorInObservation needs a Dict observation space")
        if PRIOR_KEY in env.observation_space.spaces:
            raise ValueError(f"the observation already has a {PRIOR_KEY!r} key")
        n = int(env.action_space.n)  # type: ignore[attr-defined]
        self.prior = prior
        self.selector = prior_selector(prior, env=env.unwrapped)
        self.observation_space = spaces.Dict({
            **env.observation_space.spaces,
            PRIOR_KEY: spaces.Box(-PRIOR_BOUND, PRIOR_BOUND, (n,), np.float32),
        })  # fmt: skip

    def observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return add_prior(observation, self.selector)

    def action_masks(self) -> np.ndarray:
        return np.asarray(self.env.unwrapped.action_masks(), bool)  # type: ignore[attr-defined]


def make_prior_env(
    prior: str, env_id: str, make_env: Callable[..., Any] | None, **kwargs: Any
) -> gym.Env:
    """An env (``make_env(**kwargs)``, default ``gym.make(env_id)``) with the prior added."""
    if make_env is None:
        from agents.registry import make_bennu_env

        env = make_bennu_env(env_id, **kwargs)
    else:
        env = make_env(**kwargs)
    return PriorInObservation(env, prior)

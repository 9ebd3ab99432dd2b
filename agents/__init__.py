"""Landing-target selectors, SB3 policies and the landing benchmark for ``BennuHD-v0``.

- :mod:`agents.selectors`: greedy (BICNet safety, optional entropy screening, footprint
  filter, divert penalty), random, nadir and oracle selectors with SB3's ``predict``.
- :mod:`agents.registry`: :func:`make_agent` by name (``ppo:PATH`` loads a trained policy).
- :mod:`agents.policy`: the Dict-observation features extractor for SB3 policies.
- :mod:`agents.train`: :func:`train_policy` (PPO / MaskablePPO, vector envs, eval on a
  held-out site, checkpoints).
- :mod:`agents.benchmark`: :func:`run_benchmark` (safe-landing rate with Wilson intervals,
  false-safe rate, divert, return, breakdowns) and its JSON / Markdown / PNG writers.

torch and stable-baselines3 are imported only by :mod:`agents.policy` and :mod:`agents.train`.
"""

from agents.registry import AGENT_NAMES, SB3Agent, make_agent, parse_agent_list
from agents.selectors import (
    GreedySelector,
    NadirSelector,
    OracleSelector,
    RandomSelector,
    Selector,
)

__all__ = [
    "AGENT_NAMES",
    "GreedySelector",
    "NadirSelector",
    "OracleSelector",
    "RandomSelector",
    "SB3Agent",
    "Selector",
    "make_agent",
    "parse_agent_list",
]

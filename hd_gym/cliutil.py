"""argparse helpers shared by the ``bennu-hd`` command modules.

``hd_gym.cli`` (the entry point) and the later stages' command modules (``agents.cli``)
both parse ``--site`` and ``--env KEY=VALUE``; the helpers live here, below both, so that
no command module has to import another one for them.
"""

from __future__ import annotations

import argparse
import ast

from hd_gym import terrain

__all__ = ["env_kv", "site_choice"]


def site_choice(name: str) -> str:
    """argparse type: a site preset name, lower-cased, or an error listing the presets."""
    key = name.strip().lower()
    if key not in terrain.SITES:
        raise argparse.ArgumentTypeError(
            f"unknown site {name!r}; choose one of {', '.join(terrain.SITES)}"
        )
    return key


def env_kv(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with VALUE read as a Python literal when it is one (else a string)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key.strip(), value

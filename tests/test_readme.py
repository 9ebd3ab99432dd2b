"""The README's code runs as written (so it cannot rot)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from hd_gym import reference
from hd_gym.envs.config import QUICK_CONFIG

ROOT = Path(__file__).resolve().parents[1]
MAKE = 'gym.make("BennuHD-v0", render_mode="rgb_array")'
TINY = repr(QUICK_CONFIG)


def _block(containing: str) -> str:
    text = (ROOT / "README.md").read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, flags=re.S) if containing in b]
    assert blocks, f"the README has no python block with {containing!r}"
    return blocks[0]


def test_readme_simulator_walkthrough_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    code = _block("terrain.generate")
    if reference.data_dir() is None or not (ROOT.parent / "shared" / "data").exists():
        pytest.skip("the walkthrough loads ../shared/data/bennu_radar_nolan2013.obj")
    monkeypatch.chdir(ROOT)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - our own README
    assert 0.0 < namespace["h"].safe_fraction < 1.0
    assert namespace["frame"].image.shape == (256, 256)


def _run_env_example(code: str) -> dict:
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - our own README
    info = namespace["info"]
    assert isinstance(info["landed_safe"], bool)
    assert namespace["panel"].ndim == 3 and namespace["panel"].shape[2] == 3
    return namespace


def test_readme_env_example_runs_on_a_tiny_config() -> None:
    code = _block(MAKE)  # fails when the README no longer makes the env this way
    _run_env_example(code.replace(MAKE, MAKE[:-1] + f", **{TINY})"))


def test_readme_env_example_runs_as_written() -> None:
    ns = _run_env_example(_block(MAKE))
    assert ns["obs"]["safety"].shape == (1, 64, 64)

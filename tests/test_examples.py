"""The examples run end to end in their reduced-size mode (``--quick``), so they cannot rot."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_example(name: str, *args: str, timeout: float = 300) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), *args],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def test_quickstart(tmp_path: Path) -> None:
    out = run_example("quickstart.py", "--quick", "--out", str(tmp_path / "qs.png"))
    assert "landed" in out
    assert (tmp_path / "qs.png").stat().st_size > 0


def test_evaluate_agents(tmp_path: Path) -> None:
    out = run_example("evaluate_agents.py", "--quick", "--out", str(tmp_path),
                      "--agents", "nadir,oracle")  # fmt: skip
    assert "| oracle |" in out
    data = json.loads((tmp_path / "benchmark.json").read_text())
    assert set(data["agents"]) == {"nadir", "oracle"} and data["scenes_identical"]
    assert (tmp_path / "benchmark.md").is_file() and (tmp_path / "examples.png").is_file()


def test_train_ppo(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    out = run_example("train_ppo.py", "--quick", "--algo", "ppo", "--warm-start",
                      "greedy-uncertainty", "--out",
                      str(tmp_path / "ppo"), timeout=1200)  # fmt: skip
    assert "trained ppo" in out and (tmp_path / "ppo" / "final_model.zip").is_file()
    assert "| greedy |" in out  # scored against greedy on the validation split


def test_train_maskable_ppo_is_the_default(tmp_path: Path) -> None:
    pytest.importorskip("sb3_contrib")
    out = run_example("train_ppo.py", "--quick", "--warm-start", "greedy", "--out",
                      str(tmp_path / "mppo"), timeout=1200)  # fmt: skip
    assert "trained maskable-ppo" in out and (tmp_path / "mppo" / "final_model.zip").is_file()
    assert "| maskable-ppo:" in out and "| greedy |" in out

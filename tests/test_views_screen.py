"""scripts/views_screen.py: the ``V:P@T`` combinations it parses, and that a row's AUROC is the
one of ``perception.mc.mc_predict`` at that many passes, views and phases, called directly."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _scripts import load_script

from hd_gym.dataset import Dataset, generate_dataset
from perception.condition import model_input
from perception.mc import mc_predict
from perception.metrics import IGNORE_LABEL, auroc
from perception.train import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "views_screen.py"
DEFAULT = ROOT / "perception" / "weights" / "bicnet_default.pt"


@pytest.mark.parametrize(
    ("text", "want"),
    [("8", (8, 1, 8)), ("4:2", (4, 2, 8)), ("8:2@16", (8, 2, 16)), ("1:4@1", (1, 4, 1))],
)
def test_combo_parses_views_shifts_and_passes(text: str, want: tuple[int, int, int]) -> None:
    mod = load_script("views_screen")
    assert mod._combo(text) == want
    # the spelling the table prints parses back to the same combination
    assert mod._combo(mod._name(want)) == want


@pytest.mark.parametrize("text", ["3:1", "4:3", "4:2@0", "4:2@x", "x"])
def test_combo_refuses_what_it_cannot_run(text: str) -> None:
    mod = load_script("views_screen")
    with pytest.raises(argparse.ArgumentTypeError, match="VIEWS:SHIFTS"):
        mod._combo(text)


def test_a_row_at_other_passes_is_mc_predict_at_those_passes(tmp_path) -> None:
    data = generate_dataset(tmp_path / "v", site="nightingale", frames=2, seed=3, size=64,
                            extent_m=12.8, progress=False, renderer="raycast")  # fmt: skip
    out = tmp_path / "screen.md"
    cmd = [sys.executable, str(SCRIPT), "--checkpoint", str(DEFAULT), "--val", str(data),
           "--out", str(out), "--pixels", "300", "--boot", "50", "--combos", "2:2@3"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    row = next(r for r in rows if (r["views"], r["shifts"], r["samples"]) == (2, 2, 3))
    assert "| 2 | 2 | 3 |" in out.read_text()
    # the reference: every labelled pixel the script draws (rng 0, as its pixel sample), its
    # MC-mean P(safe) from mc_predict with 3 passes, frame j's masks seeded with j
    model, _ = load_checkpoint(DEFAULT)
    rng = np.random.default_rng(0)
    ds = Dataset(data)
    probs, labels = [], []
    for j in range(len(ds)):
        f = ds[j]
        lab = f.labels[ds.mode].ravel()
        idx = np.flatnonzero(lab != IGNORE_LABEL)
        idx = rng.choice(idx, size=min(300, idx.size), replace=False)
        p = mc_predict(model, model_input(model, f.image, f.metadata), 3, seed=j, views=2,
                       shifts=2).prob_safe.ravel()  # fmt: skip
        probs.append(p[idx])
        labels.append(lab[idx])
    assert row["auroc"] == pytest.approx(auroc(np.concatenate(probs), np.concatenate(labels)))

"""scripts/context_screen.py: the centre crop and the whole frame scored on the same pixels."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _scripts import load_script

from hd_gym.dataset import Dataset, generate_dataset
from perception.metrics import IGNORE_LABEL

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "context_screen.py"
DEFAULT = ROOT / "perception" / "weights" / "bicnet_default.pt"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def frames64(tmp_path_factory) -> Path:
    """3 Nightingale frames over 2 terrains, 64 px raycast, both label modes."""
    root = tmp_path_factory.mktemp("context")
    return generate_dataset(root / "a", site="nightingale", frames=3, seed=5, frames_per_scene=2,
                            size=64, extent_m=12.8, progress=False,
                            renderer="raycast")  # fmt: skip


def test_centre_is_the_middle_half_on_the_grid() -> None:
    mod = load_script("context_screen")
    assert mod.centre(512, 8) == slice(128, 384)
    assert mod.centre(64, 8) == slice(16, 48)
    assert mod.centre(72, 8) == slice(16, 52)  # 18 rounded down to the grid


def test_screen_scores_crop_and_whole_frame_on_the_same_centre_pixels(frames64) -> None:
    from perception.mc import mc_predict
    from perception.train import load_checkpoint

    mod = load_script("context_screen")
    model = load_checkpoint(DEFAULT)[0]
    d = mod.screen(model, [str(frames64)], samples=2, views=1, shifts=1, pixels=50)
    ds = Dataset(frames64)
    rng = np.random.default_rng(0)
    crop, whole, cause = [], [], []
    for k in range(len(ds)):
        f = ds[k]
        c = slice(16, 48)
        lab = f.labels["slope_roughness"][c, c]
        rough = f.labels["roughness_only"][c, c]
        idx = np.flatnonzero(lab.ravel() != IGNORE_LABEL)
        idx = rng.choice(idx, size=min(50, idx.size), replace=False)
        p_whole = mc_predict(model, f.image, 2, seed=k, views=1).prob_safe[c, c]
        p_crop = mc_predict(model, np.ascontiguousarray(f.image[c, c]), 2, seed=k,
                            views=1).prob_safe  # fmt: skip
        whole.append(p_whole.ravel()[idx])
        crop.append(p_crop.ravel()[idx])
        code = np.where(lab == 1, 0, np.where(rough == 0, 1, 2))
        cause.append(code.ravel()[idx])
    np.testing.assert_allclose(d["whole"], np.concatenate(whole), atol=1e-6)
    np.testing.assert_allclose(d["crop"], np.concatenate(crop), atol=1e-6)
    np.testing.assert_array_equal(d["cause"], np.concatenate(cause))
    assert not np.allclose(d["whole"], d["crop"])  # the context does reach the centre
    np.testing.assert_array_equal(np.unique(d["scene"]), [0, 1])


def test_report_rows_and_command(frames64, tmp_path) -> None:
    out = tmp_path / "ctx.md"
    subprocess.run([sys.executable, str(SCRIPT), "--checkpoint", str(DEFAULT), "--val",
                    str(frames64), "--out", str(out), "--samples", "2", "--views", "1",
                    "--shifts", "1", "--pixels", "50", "--boot", "50"], check=True,
                   capture_output=True, cwd=ROOT)  # fmt: skip
    doc = json.loads(out.with_suffix(".json").read_text())
    assert [r["pixels"] for r in doc["rows"]] == ["all", "roughness", "slope_only"]
    for r in doc["rows"]:
        if np.isfinite(r["crop"]):
            assert r["diff"] == pytest.approx(r["whole"] - r["crop"], abs=1e-12)
    assert "--views 1 --shifts 1 --samples 2" in out.read_text()

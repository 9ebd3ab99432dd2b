"""A checkpoint records the look of its training renders; evaluation and the env refuse frames
of another look with an error that says what to pass instead."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from hd_gym.cli import main
from hd_gym.envs.live import load_model
from perception.default import check_look
from perception.train import TrainConfig, load_checkpoint, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def run(tiny_train_val, tmp_path_factory) -> Path:
    cfg = TrainConfig(train_dirs=(str(tiny_train_val["train"]),),
                      val_dirs=(str(tiny_train_val["val"]),), epochs=1, batch_size=2,
                      crop_size=32, mc_samples=2, threshold_images=2, seed=1)  # fmt: skip
    out = tmp_path_factory.mktemp("look_run")
    train(cfg, out, progress=False)
    return out


def _relabelled(src: Path, dst: Path, looks: list[str] | None) -> Path:
    """A copy of ``src`` whose record of training looks is ``looks`` (None: no record)."""
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    ckpt.pop("looks", None)
    if looks is not None:
        ckpt["looks"] = looks
    torch.save(ckpt, dst)
    return dst


def test_training_records_the_look_of_its_datasets(run: Path) -> None:
    _, meta = load_checkpoint(run / "best.pt")
    assert meta["looks"] == ["legacy"]  # tiny_train_val is rendered in the default look


def test_check_look_passes_its_own_look_and_unrecorded_checkpoints() -> None:
    check_look({"looks": ["ocams"]}, "ocams", "frames")
    check_look({}, "ocams", "frames")  # an older checkpoint: nothing to compare with
    with pytest.raises(ValueError, match="trained on ocams renders.*'legacy' look.*--look ocams"):
        check_look({"looks": ["ocams"]}, "legacy", "frames")


def test_evaluate_refuses_frames_of_another_look(run: Path, tiny_train_val, tmp_path, capsys):
    ocams = _relabelled(run / "best.pt", tmp_path / "ocams.pt", ["ocams"])
    args = ["evaluate", "--data", str(tiny_train_val["val"]), "--out", str(tmp_path / "ev"),
            "--samples", "2"]  # fmt: skip
    assert main([*args, "--checkpoint", str(ocams)]) == 2
    err = capsys.readouterr().err
    assert "trained on ocams renders" in err and str(tiny_train_val["val"]) in err
    assert not (tmp_path / "ev").exists()
    # the same weights recorded as legacy, or not recorded at all, evaluate
    assert main([*args, "--checkpoint", str(run / "best.pt")]) == 0
    unrecorded = _relabelled(run / "best.pt", tmp_path / "old.pt", None)
    assert main([*args, "--checkpoint", str(unrecorded), "--out", str(tmp_path / "ev2")]) == 0


def test_the_env_loader_refuses_a_model_of_another_look(run: Path, tmp_path: Path) -> None:
    ocams = _relabelled(run / "best.pt", tmp_path / "ocams_env.pt", ["ocams"])
    with pytest.raises(ValueError, match="this env's frames.*'legacy' look"):
        load_model(str(ocams), "cpu", look="legacy")
    model, thr = load_model(str(ocams), "cpu", look="ocams")
    assert thr > 0 and model is load_model(str(ocams), "cpu")[0]  # cached, look or not

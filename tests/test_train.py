"""BICNet training: logs, checkpoints, threshold, determinism, resume, bad inputs, augmentation."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import pytest
import torch

from hd_gym.cli import main
from hd_gym.dataset import generate_dataset
from perception.bicnet import BICNet
from perception.train import TrainConfig, augment_batch, load_checkpoint, train

SMALL = dict(size=64, extent_m=12.8, progress=False, renderer="raycast")  # fastest for tiny data
FAST = dict(epochs=2, batch_size=2, crop_size=32, mc_samples=2, threshold_images=3, seed=7)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("train_data")
    return {
        "train": generate_dataset(root / "sandpiper", site="sandpiper", frames=4, seed=1, **SMALL),
        "val": generate_dataset(root / "osprey", site="osprey", frames=2, seed=2, **SMALL),
    }


def _config(data: dict[str, Path], **kw: object) -> TrainConfig:
    return TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(data["val"]),),
                       **{**FAST, **kw})  # fmt: skip


def _log(run: Path) -> list[dict[str, str]]:
    with (run / "log.csv").open() as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def straight(data, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "straight"
    train(_config(data), run, progress=False)
    return run


def test_two_epoch_run_writes_log_checkpoints_and_threshold(straight: Path) -> None:
    rows = _log(straight)
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert all(math.isfinite(float(r["train_loss"])) for r in rows)
    assert (straight / "last.pt").is_file() and (straight / "best.pt").is_file()
    for name in ("last.pt", "best.pt"):
        _, meta = load_checkpoint(straight / name)
        assert meta["format"] == "bennu-hd-bicnet-1"
        assert 0.0 < meta["entropy_threshold"] <= math.log(2.0) + 1e-6
        assert meta["arch"] == {"num_classes": 2, "in_channels": 1, "dropout": 0.5,
                                "head": "official"}  # fmt: skip
        assert 0.05 <= meta["temperature"] <= 20.0  # fitted on the validation dataset
        assert meta["config"]["seed"] == 7 and len(meta["manifests"]) == 2
        assert all(len(h) == 64 for h in meta["manifests"].values())


def test_loaded_model_matches_saved_state(straight: Path) -> None:
    model, _ = load_checkpoint(straight / "last.pt")
    raw = torch.load(straight / "last.pt", weights_only=True)
    ref = BICNet(**raw["arch"])
    ref.load_state_dict(raw["model"])
    ref.eval()
    assert not model.training
    x = torch.rand(1, 1, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.equal(model(x), ref(x))


def test_resume_equals_straight_run_and_same_seed_same_loss(
    data, straight: Path, tmp_path: Path
) -> None:
    run = tmp_path / "resumed"
    train(_config(data), run, progress=False, stop_after=1)
    first = _log(run)
    assert len(first) == 1
    assert first[0]["train_loss"] == _log(straight)[0]["train_loss"]  # same seed, same loss
    assert torch.load(run / "last.pt", weights_only=True)["entropy_threshold"] is None
    train(_config(data, num_workers=0), run, resume=True, progress=False)
    rows = _log(run)
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert [r["train_loss"] for r in rows] == [r["train_loss"] for r in _log(straight)]
    a = torch.load(run / "last.pt", weights_only=True)["model"]
    b = torch.load(straight / "last.pt", weights_only=True)["model"]
    # CPU kernels are deterministic for a fixed thread count, so resuming is bit-exact.
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_changed_config_on_resume_names_the_field(data, straight: Path, tmp_path: Path) -> None:
    run = tmp_path / "copy"
    shutil.copytree(straight, run)
    with pytest.raises(ValueError, match="lr="):
        train(_config(data, lr=5e-4), run, resume=True, progress=False)
    with pytest.raises(ValueError, match="already holds a run"):
        train(_config(data), run, progress=False)
    # a checkpoint written before a config field existed resumes when the field is at its
    # default, and is refused when it is not
    ckpt = torch.load(run / "last.pt", weights_only=True)
    del ckpt["config"]["head"]
    torch.save(ckpt, run / "last.pt")
    train(_config(data), run, resume=True, progress=False)  # finished: nothing to do
    with pytest.raises(ValueError, match="head="):
        train(_config(data, head="hires"), run, resume=True, progress=False)
    with pytest.raises(ValueError, match="does not exist"):
        train(_config(data), tmp_path / "none", resume=True, progress=False)


def test_bad_datasets_are_refused_naming_the_directory(data, tmp_path: Path) -> None:
    other = tmp_path / "rough"
    shutil.copytree(data["val"], other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["mode"] = "roughness"
    (other / "manifest.json").write_text(json.dumps(manifest))
    cfg = TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(other),), **FAST)
    with pytest.raises(ValueError, match=f"{other}.*mode"):
        train(cfg, tmp_path / "r1", progress=False)
    missing = tmp_path / "nowhere"
    cfg = TrainConfig(train_dirs=(str(missing),), val_dirs=(str(data["val"]),), **FAST)
    with pytest.raises(ValueError, match=str(missing)):
        train(cfg, tmp_path / "r2", progress=False)
    unlabelled = tmp_path / "unlabelled"
    shutil.copytree(data["val"], unlabelled)
    (unlabelled / "frames" / "00000_label.png").unlink()
    cfg = TrainConfig(train_dirs=(str(unlabelled),), val_dirs=(str(data["val"]),), **FAST)
    with pytest.raises(ValueError, match=f"{unlabelled}.*no labels"):
        train(cfg, tmp_path / "r3", progress=False)
    assert not (tmp_path / "r1").exists()


def test_not_a_checkpoint_and_mismatched_state(straight: Path, tmp_path: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a bennu-hd checkpoint"):
        load_checkpoint(junk)
    raw = torch.load(straight / "best.pt", weights_only=True)
    torch.save({**raw, "format": "bennu-hd-bicnet-0"}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="format"):
        load_checkpoint(tmp_path / "old.pt")
    torch.save({**raw, "arch": {**raw["arch"], "num_classes": 3}}, tmp_path / "arch.pt")
    with pytest.raises(ValueError, match=r"shape mismatch cff_24\.cls\.weight"):
        load_checkpoint(tmp_path / "arch.pt")
    state = {k: v for k, v in raw["model"].items() if k != "classifier.bias"}
    torch.save({**raw, "model": state}, tmp_path / "part.pt")
    with pytest.raises(ValueError, match=r"missing classifier\.bias"):
        load_checkpoint(tmp_path / "part.pt")


def test_bad_config_values() -> None:
    with pytest.raises(ValueError, match="optimizer"):
        TrainConfig(train_dirs=("a",), val_dirs=("b",), optimizer="adam")
    with pytest.raises(ValueError, match="crop_size"):
        TrainConfig(train_dirs=("a",), val_dirs=("b",), crop_size=48)


def test_augmentation_keeps_image_and_label_aligned() -> None:
    gen = torch.Generator().manual_seed(3)
    images = torch.rand(16, 1, 32, 32, generator=gen)
    labels = (images[:, 0] > 0.5).long()  # label = f(image), pixel by pixel
    labels[:, :4, :] = 255  # an asymmetric ignore band makes flips/rotations visible
    img, lab = augment_batch(images, labels, gen, brightness=0.0, gamma=0.0)
    expect = (img[:, 0] > 0.5).long()
    keep = lab != 255
    assert torch.equal(lab[keep], expect[keep])
    assert not torch.equal(lab, labels)  # something was actually transformed
    # the same seed gives the same augmentation; photometric jitter keeps the order of values
    a = augment_batch(images, labels, torch.Generator().manual_seed(9))
    b = augment_batch(images, labels, torch.Generator().manual_seed(9))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    crop_i, crop_l = augment_batch(images, labels, gen, crop_size=32, geometric=False)
    assert torch.equal(crop_i, images) and torch.equal(crop_l, labels)


def test_cli_train_with_site_names(data, tmp_path: Path, capsys) -> None:
    root = data["train"].parent
    out = tmp_path / "cli_run"
    rc = main(["train", "--train-sites", "sandpiper", "--val-site", "osprey", "--data-root",
               str(root), "--out", str(out), "--epochs", "1", "--batch-size", "2",
               "--crop-size", "32", "--mc-samples", "2", "--device", "cpu"])  # fmt: skip
    assert rc == 0 and len(_log(out)) == 1 and (out / "best.pt").is_file()
    assert main(["train", "--train", str(tmp_path / "missing"), "--val", str(root / "osprey"),
                 "--out", str(tmp_path / "x")]) == 2  # fmt: skip
    assert "missing" in capsys.readouterr().err

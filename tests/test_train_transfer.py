"""Training from another network: its tensors as the start (``TrainConfig.init``) and its
predictions as soft targets (``TrainConfig.distill``, :mod:`perception.distill`)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch

from hd_gym.cli import main
from perception.bicnet import BICNet, cascade_loss
from perception.distill import distill_loss, teacher_probabilities
from perception.train import TrainConfig, init_from, load_checkpoint, train
from tests._train_runs import straight_and_resumed

FAST = dict(epochs=1, batch_size=2, crop_size=32, mc_samples=2, threshold_images=2, seed=5)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tiny_train_val) -> dict[str, Path]:
    """The training tests' tiny datasets (conftest)."""
    return tiny_train_val


def _config(data: dict[str, Path], **kw: object) -> TrainConfig:
    return TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(data["val"]),),
                       **{**FAST, **kw})  # fmt: skip


@pytest.fixture(scope="module")
def hires_run(data, tmp_path_factory) -> Path:
    """A finished run of the hires head: the source the tests start other runs from."""
    run = tmp_path_factory.mktemp("init_runs") / "hires"
    train(_config(data, head="hires", dropout=0.2), run, progress=False)
    return run / "last.pt"


def test_init_copies_shared_tensors_and_leaves_the_rest_seeded(hires_run: Path) -> None:
    src = torch.load(hires_run, weights_only=True)["model"]
    torch.manual_seed(11)
    seeded = BICNet(head="official", dropout=0.2).state_dict()
    torch.manual_seed(11)
    model = BICNet(head="official", dropout=0.2)
    report = init_from(model, hires_run)
    own = model.state_dict()
    # the two topologies differ only in their last layers: the paper's 1x1 classifier on the
    # 1/8 grid against the hires head's four modules named hires_*
    assert set(report.fresh) == {"classifier.weight", "classifier.bias"}
    assert set(report.unused) == {k for k in src if k.startswith("hires_")} != set()
    assert set(report.loaded) == set(own) - set(report.fresh)
    for k, v in own.items():
        if k in report.fresh:
            assert torch.equal(v, seeded[k]), k
        else:
            assert torch.equal(v, src[k]), k
            assert not torch.equal(v, seeded[k]) or v.dtype == torch.int64, k
    assert report.sha256 == hashlib.sha256(hires_run.read_bytes()).hexdigest()


def test_init_from_the_same_topology_predicts_as_the_checkpoint(hires_run: Path) -> None:
    ref, _ = load_checkpoint(hires_run)
    model = BICNet(head="hires", dropout=0.2)
    report = init_from(model, hires_run)
    assert report.fresh == () and report.unused == ()
    x = torch.rand(1, 1, 64, 64, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        assert torch.equal(model.eval()(x), ref(x))


def test_init_refuses_other_shapes_and_non_checkpoints(hires_run: Path, tmp_path: Path) -> None:
    two_planes = BICNet(head="official", in_channels=2)  # an input plane more: other 1st convs
    before = {k: v.clone() for k, v in two_planes.state_dict().items()}
    with pytest.raises(ValueError, match=r"differ in shape \(stem\.0\.0\.weight"):
        init_from(two_planes, hires_run)
    assert all(torch.equal(before[k], v) for k, v in two_planes.state_dict().items())
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"no checkpoint")
    with pytest.raises(ValueError, match="not a bennu-hd checkpoint"):
        init_from(BICNet(), junk)
    raw = torch.load(hires_run, weights_only=True)
    torch.save({**raw, "model": {"nothing.weight": torch.zeros(1)}}, tmp_path / "empty.pt")
    with pytest.raises(ValueError, match="none of its tensors"):
        init_from(BICNet(), tmp_path / "empty.pt")


def test_training_starts_from_init_and_resumes_exactly(
    data, hires_run: Path, tmp_path: Path
) -> None:
    # a vanishing learning rate keeps every weight at its starting value: the run began from
    # the hires run's backbone, not from the seeded initialisation
    cfg = _config(data, head="official", dropout=0.2, init=str(hires_run), lr=1e-12)
    train(cfg, tmp_path / "still", progress=False)
    src = torch.load(hires_run, weights_only=True)["model"]
    model, meta = load_checkpoint(tmp_path / "still" / "last.pt")
    for name, p in model.named_parameters():
        if name in src:
            torch.testing.assert_close(p, src[name], rtol=0, atol=1e-8)
    assert meta["init"]["sha256"] == hashlib.sha256(hires_run.read_bytes()).hexdigest()
    assert meta["init"]["fresh"] == ["classifier.weight", "classifier.bias"]
    assert meta["config"]["init"] == str(hires_run)
    # two epochs straight against one, then a resume: the same weights, bit for bit
    a, b = straight_and_resumed(
        _config(data, head="official", dropout=0.2, init=str(hires_run), epochs=2), tmp_path
    )
    assert a["init"] == b["init"]
    with pytest.raises(ValueError, match="init="):
        train(_config(data, head="official", dropout=0.2, epochs=2), tmp_path / "resumed",
              resume=True, progress=False)  # fmt: skip


def test_cli_init_flag(data, hires_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli"
    rc = main(["train", "--train", str(data["train"]), "--val", str(data["val"]), "--out",
               str(out), "--epochs", "1", "--batch-size", "2", "--crop-size", "32",
               "--mc-samples", "2", "--device", "cpu", "--init", str(hires_run)])  # fmt: skip
    assert rc == 0
    assert load_checkpoint(out / "best.pt")[1]["init"]["path"] == str(hires_run)


def test_distill_loss_against_one_hot_labels_and_its_minimiser() -> None:
    gen = torch.Generator().manual_seed(4)
    out = torch.randn(2, 2, 8, 8, generator=gen)
    labels = (torch.rand(2, 32, 32, generator=gen) > 0.4).long()
    labels[0, :5] = 255
    one_hot = torch.stack([(labels == 0), (labels == 1)], 1).float()  # ignored pixels: (0, 0)
    # a one-hot target is the hard-label cross entropy, computed by F.cross_entropy
    ref = cascade_loss([out], labels, weights=(1.0,), resolution="full")
    torch.testing.assert_close(distill_loss(out, one_hot, labels), ref)
    # at full resolution the loss is minimal where the student's probabilities are the target's
    target = torch.softmax(torch.randn(2, 2, 32, 32, generator=gen), 1)
    logits = torch.log(target).requires_grad_(True)
    distill_loss(logits, target, labels).backward()
    assert float(logits.grad.abs().max()) < 1e-7
    with pytest.raises(ValueError, match="labels' resolution"):
        distill_loss(out, target[..., :16, :16], labels)
    with pytest.raises(ValueError, match="batch and classes"):
        distill_loss(out, target[:1], labels)


def test_teacher_probabilities_are_its_eval_prediction(hires_run: Path) -> None:
    teacher, _ = load_checkpoint(hires_run)
    teacher.train()
    x = torch.rand(2, 1, 64, 64, generator=torch.Generator().manual_seed(8))
    p = teacher_probabilities(teacher, x)
    assert teacher.training  # its mode is restored
    with torch.no_grad():
        ref = torch.softmax(teacher.eval()(x), 1)
    torch.testing.assert_close(p, ref, rtol=0, atol=0)
    assert p.shape == (2, 2, 64, 64) and not p.requires_grad


def test_distilled_run_records_its_teacher_and_resumes_exactly(
    data, hires_run: Path, tmp_path: Path
) -> None:
    cfg = _config(data, head="official", dropout=0.2, distill=str(hires_run), epochs=2,
                  distill_weight=0.7)  # fmt: skip
    a, b = straight_and_resumed(cfg, tmp_path)
    sha = hashlib.sha256(hires_run.read_bytes()).hexdigest()
    assert a["distill"] == b["distill"] == {"path": str(hires_run), "sha256": sha}
    rows = a["history"]
    assert all(0.0 < r["train_distill_loss"] < 2.0 for r in rows)
    header = (tmp_path / "straight" / "log.csv").read_text().splitlines()[0]
    assert "train_distill_loss" in header
    # without a teacher the run is the plain one: distillation changed its weights
    train(_config(data, head="official", dropout=0.2, epochs=2), tmp_path / "plain",
          progress=False)  # fmt: skip
    c = torch.load(tmp_path / "plain" / "last.pt", weights_only=True)
    assert not torch.equal(a["model"]["classifier.weight"], c["model"]["classifier.weight"])
    assert "distill" not in c
    # a teacher that changed since the run began is refused on resume
    moved = tmp_path / "teacher.pt"
    moved.write_bytes(hires_run.read_bytes())
    cfg2 = _config(data, head="official", dropout=0.2, distill=str(moved), epochs=3)
    train(cfg2, tmp_path / "changing", progress=False, stop_after=1)
    raw = torch.load(moved, weights_only=True)
    raw["model"]["hires_cls.bias"] += 1.0
    torch.save(raw, moved)
    with pytest.raises(ValueError, match="teacher .* changed"):
        train(cfg2, tmp_path / "changing", resume=True, progress=False)


def test_distill_settings_are_checked(data, tmp_path: Path) -> None:
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="distill_weight"):
            _config(data, distill_weight=bad)
    cfg = _config(data, distill=str(tmp_path / "none.pt"))
    with pytest.raises(ValueError, match="teacher .* does not exist"):
        train(cfg, tmp_path / "r", progress=False)
    with pytest.raises(ValueError, match=r"starting checkpoint \(init\) .* does not exist"):
        train(_config(data, init=str(tmp_path / "none.pt")), tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()


def test_distillation_adds_to_the_auxiliary_depth_loss(data, hires_run: Path, tmp_path: Path):
    # with both on, the teacher's term must survive beside the depth term: the weights differ
    # from those of the same run with the depth loss alone
    both = _config(data, head="hires", dropout=0.2, aux_depth=1.0, distill=str(hires_run))
    depth_only = _config(data, head="hires", dropout=0.2, aux_depth=1.0)
    train(both, tmp_path / "both", progress=False)
    train(depth_only, tmp_path / "depth", progress=False)
    a = torch.load(tmp_path / "both" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "depth" / "last.pt", weights_only=True)
    assert not torch.equal(a["model"]["hires_cls.weight"], b["model"]["hires_cls.weight"])
    assert 0.0 < a["history"][0]["train_depth_loss"] and 0.0 < a["history"][0]["train_distill_loss"]

"""BICNet conditioned on the frame's GSD: the encoding, the planes, training and inference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from perception.bicnet import BICNet, cascade_loss
from perception.condition import (
    GSD_RANGE_M,
    check_condition,
    condition_values,
    conditioned,
    encode_gsd,
    model_input,
)
from perception.evaluate import evaluate
from perception.mc import mc_predict
from perception.train import TrainConfig, frame_conditions, load_checkpoint, train

FAST = dict(epochs=1, batch_size=2, crop_size=32, mc_samples=2, threshold_images=2, seed=3)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_gsd_encoding_is_log_linear_clipped_and_checked() -> None:
    lo, hi = GSD_RANGE_M
    assert encode_gsd(lo) == pytest.approx(0.0, abs=1e-12)
    assert encode_gsd(hi) == pytest.approx(1.0, abs=1e-12)
    assert encode_gsd(math.sqrt(lo * hi)) == pytest.approx(0.5, abs=1e-12)  # geometric middle
    # equal ratios give equal steps
    assert encode_gsd(0.1) - encode_gsd(0.05) == pytest.approx(encode_gsd(0.2) - encode_gsd(0.1))
    assert encode_gsd(lo / 10) == 0.0 and encode_gsd(hi * 10) == 1.0
    grid = np.geomspace(lo, hi, 50)
    assert np.all(np.diff([encode_gsd(g) for g in grid]) > 0)
    for bad in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="GSD"):
            encode_gsd(bad)


def test_condition_names_and_values() -> None:
    assert check_condition(["gsd"]) == ("gsd",)
    assert check_condition(()) == ()
    with pytest.raises(ValueError, match="unknown condition"):
        check_condition(["altitude"])
    with pytest.raises(ValueError, match="twice"):
        check_condition(["gsd", "gsd"])
    assert condition_values(["gsd"], {"gsd_m": 0.05}).tolist() == [pytest.approx(0.5)]
    assert condition_values((), {"gsd_m": 0.05}).shape == (0,)
    with pytest.raises(ValueError, match="gsd_m"):
        condition_values(["gsd"], {"sun": {}})
    with pytest.raises(ValueError, match="unknown condition"):
        TrainConfig(train_dirs=("a",), val_dirs=("b",), condition=("alt",))


def test_planes_in_numpy_and_torch() -> None:
    img = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    out = conditioned(img, [0.25])
    assert out.shape == (3, 4, 2) and out.dtype == np.float32
    np.testing.assert_allclose(out[..., 0], img / 255.0, rtol=1e-6)
    assert np.all(out[..., 1] == 0.25)
    assert conditioned(img, []) is not None and conditioned(img, []).shape == (3, 4)
    t = torch.rand(3, 1, 8, 8)
    v = torch.tensor([[0.1], [0.5], [0.9]])
    tt = conditioned(t, v)
    assert tt.shape == (3, 2, 8, 8)
    assert torch.equal(tt[:, :1], t)
    for i in range(3):
        assert torch.all(tt[i, 1] == v[i, 0])
    with pytest.raises(ValueError, match="values"):
        conditioned(t, torch.zeros(2, 1))


def _twin_frames(n: int = 4, size: int = 64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """n copies of one noise image: the first half labelled all safe at a GSD of 6 cm, the
    second half all unsafe at 12 cm. Only the GSD tells them apart."""
    gen = torch.Generator().manual_seed(0)
    one = 0.3 + 0.4 * torch.rand(1, 1, size, size, generator=gen)
    img = one.expand(n, 1, size, size).clone()
    lab = torch.zeros(n, size, size, dtype=torch.long)
    lab[: n // 2] = 1
    gsd = [0.06] * (n // 2) + [0.12] * (n - n // 2)
    values = torch.tensor([[encode_gsd(g)] for g in gsd])
    return img, lab, values


def _fit_accuracy(model: BICNet, x: torch.Tensor, lab: torch.Tensor, steps: int = 40) -> float:
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    model.train()
    for _ in range(steps):
        loss = cascade_loss(model(x), lab, resolution="full")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        return float((model(x).argmax(1) == lab).float().mean())


def test_the_gsd_plane_carries_what_the_image_cannot() -> None:
    # identical images with opposite labels: an image-only net is capped at 0.5 in eval mode
    # (the same input gives the same output); with the GSD plane it separates them
    img, lab, values = _twin_frames()
    torch.manual_seed(0)
    plain = BICNet(in_channels=1, dropout=0.0, head="hires")
    acc_plain = _fit_accuracy(plain, img, lab)
    torch.manual_seed(0)
    cond = BICNet(in_channels=2, dropout=0.0, head="hires", condition=("gsd",))
    acc_cond = _fit_accuracy(cond, conditioned(img, values), lab)
    assert acc_plain == pytest.approx(0.5, abs=1e-6)
    assert acc_cond > 0.95, acc_cond


def test_bicnet_checks_its_condition_against_its_channels() -> None:
    with pytest.raises(ValueError, match="no image channel"):
        BICNet(in_channels=1, condition=("gsd",))
    assert BICNet(in_channels=2, condition=["gsd"]).condition == ("gsd",)
    assert BICNet().condition == ()


def test_mc_predict_asks_for_the_planes() -> None:
    torch.manual_seed(0)
    model = BICNet(in_channels=2, dropout=0.1, head="hires", condition=("gsd",)).eval()
    img = (np.random.default_rng(0).random((64, 64)) * 255).astype(np.uint8)
    with pytest.raises(ValueError, match="model_input"):
        mc_predict(model, img, samples=2, seed=0)
    with pytest.raises(ValueError, match="metadata"):
        model_input(model, img)
    res = mc_predict(model, model_input(model, img, {"gsd_m": 0.08}), samples=2, seed=0)
    assert res.prob_safe.shape == (64, 64)
    assert np.all((res.prob_safe >= 0) & (res.prob_safe <= 1))
    # an unconditioned model reads the image itself
    plain = BICNet(head="hires")
    assert model_input(plain, img) is img


def test_frame_conditions_read_each_frames_gsd(tiny_train_val) -> None:
    from hd_gym.dataset import Dataset

    ds = Dataset(tiny_train_val["train"])
    rows = frame_conditions(ds, ("gsd",))
    want = [encode_gsd(ds[k].metadata["gsd_m"]) for k in range(len(ds))]
    np.testing.assert_allclose(rows[:, 0], want, rtol=1e-6)
    assert frame_conditions(ds, ()).shape == (len(ds), 0)


def test_conditioned_training_checkpoint_evaluation_and_resume(tiny_train_val, tmp_path) -> None:
    data = tiny_train_val
    cfg = TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(data["val"]),),
                      head="hires", dropout=0.1, condition=("gsd",), **FAST)  # fmt: skip
    run = tmp_path / "run"
    best = train(cfg, run, progress=False)
    model, meta = load_checkpoint(best)
    assert meta["arch"]["in_channels"] == 2 and meta["arch"]["condition"] == ["gsd"]
    assert meta["config"]["condition"] == ["gsd"] and model.condition == ("gsd",)
    assert 0.0 < meta["entropy_threshold"] <= math.log(2.0) + 1e-6
    ev = evaluate(model, tiny_train_val["val"], threshold=meta["entropy_threshold"], samples=2,
                  examples=0, progress=False)  # fmt: skip
    assert 0.0 <= ev.pooled["without"]["accuracy"] <= 1.0
    # the condition decides the run: resuming under another is refused, naming it
    other = TrainConfig(**{**cfg.to_dict(), "condition": (), "epochs": 2})
    with pytest.raises(ValueError, match="condition"):
        train(other, run, resume=True, progress=False)


def test_the_env_and_the_store_give_a_conditioned_model_the_views_gsd() -> None:
    # the replay store's tiled perception and the live env's view both pass the level's GSD:
    # their P equals mc_predict on the explicitly built planes, and moves with the GSD
    from hd_gym.envs.live import make_view
    from hd_gym.envs.precompute import _perceive
    from hd_gym.render import make_renderer
    from hd_gym.scene import Scene, Sun

    torch.manual_seed(1)
    model = BICNet(in_channels=2, dropout=0.1, head="hires", condition=("gsd",)).eval()
    with torch.no_grad():  # make the plane matter more than a random init does
        model.stem[0][0].weight[:, 1] *= 50.0
        model.high1[0].weight[:, 1] *= 50.0
    img = (np.random.default_rng(0).random((64, 64)) * 255).astype(np.uint8)
    want = mc_predict(model, conditioned(img, [encode_gsd(0.1)]), samples=2, seed=5).prob_safe
    got = _perceive(model, img, 2, 5, 64, 0.1).prob_safe
    np.testing.assert_allclose(got, want, atol=1e-6)
    other = _perceive(model, img, 2, 5, 64, 0.02).prob_safe
    assert float(np.abs(other - got).max()) > 1e-3
    scene = Scene.from_site("osprey", 1, extent_m=12.8, resolution_m=0.05)
    view = make_view(scene, level=0, center_xy=np.zeros(2), gsd_m=0.1, size=64,
                     camera="samcam", sun=Sun(40.0, 90.0), renderer=make_renderer("pyrender"),
                     model=model, mc_samples=2, hazard_mode="slope_roughness", seed=3)  # fmt: skip
    ref = mc_predict(model, conditioned(view.image, [encode_gsd(0.1)]), samples=2, seed=3)
    np.testing.assert_allclose(view.prob_safe, ref.prob_safe, atol=1e-6)


def test_real_image_panels_need_a_gsd_for_a_conditioned_model() -> None:
    from perception.cli import real_image_panels

    torch.manual_seed(0)
    model = BICNet(in_channels=2, dropout=0.1, head="hires", condition=("gsd",)).eval()
    img = (np.random.default_rng(2).random((96, 96)) * 255).astype(np.uint8)
    with pytest.raises(ValueError, match="--gsd"):
        real_image_panels(model, 0.3, {"real": img}, size=64, samples=2)
    fig = real_image_panels(model, 0.3, {"real": img}, size=64, samples=2, gsd_m=0.05)
    assert fig.ndim == 3 and fig.shape[-1] == 3

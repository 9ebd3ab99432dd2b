"""Dihedral test-time views of MC dropout: against an independent numpy reference, symmetry
properties, the fast path against the plain loop, bad input, and checkpoints that record views."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.bicnet import BICNet, check_views
from perception.mc import mc_predict, mc_predict_plain
from perception.train import load_checkpoint
from tests._mc_nets import eval_prob as _eval_prob
from tests._mc_nets import image as _image
from tests._mc_nets import net as _net

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# the eight symmetries of a square as numpy maps of an (H, W) image, written independently of
# perception.mc.DIHEDRAL: (forward, inverse)
NUMPY_D4 = [
    (lambda a: a, lambda a: a),
    (np.fliplr, np.fliplr),
    (np.flipud, np.flipud),
    (lambda a: np.rot90(a, 2), lambda a: np.rot90(a, 2)),
    (np.transpose, np.transpose),
    (lambda a: np.rot90(a, 1), lambda a: np.rot90(a, -1)),
    (lambda a: np.rot90(a, -1), lambda a: np.rot90(a, 1)),
    (lambda a: np.rot90(a, 2).T, lambda a: np.rot90(a.T, 2)),
]


@pytest.mark.parametrize("views", [2, 4, 8])
def test_views_average_the_symmetric_images_like_a_numpy_loop(views: int) -> None:
    model = _net(0.0)
    img = _image()
    ref = np.mean([inv(_eval_prob(model, fwd(img))) for fwd, inv in NUMPY_D4[:views]], axis=0)
    got = mc_predict(model, img, samples=views, seed=0, views=views).prob_safe
    np.testing.assert_allclose(got, ref, atol=2e-5)
    # and it is not the plain prediction: the views do change the result
    assert np.abs(got - _eval_prob(model, img)).max() > 1e-3


def test_eight_views_make_the_prediction_dihedrally_equivariant() -> None:
    model = _net(0.0)
    img = _image(seed=1)
    p = mc_predict(model, img, samples=8, seed=0, views=8).prob_safe
    for fwd, _ in NUMPY_D4:
        q = mc_predict(model, np.ascontiguousarray(fwd(img)), samples=8, seed=0, views=8).prob_safe
        np.testing.assert_allclose(q, fwd(p), atol=2e-5)
    # one view is not equivariant: a quarter turn changes what the network reads
    one = mc_predict(model, img, samples=1, seed=0, views=1).prob_safe
    turned = mc_predict(model, np.rot90(img).copy(), samples=1, seed=0, views=1).prob_safe
    assert np.abs(turned - np.rot90(one)).max() > 1e-3


def test_four_views_are_invariant_under_the_flips_of_a_rectangle() -> None:
    model = _net(0.0)
    img = _image(64, 96, seed=2)
    p = mc_predict(model, img, samples=4, seed=0, views=4).prob_safe
    for flip in (np.fliplr, np.flipud):
        q = mc_predict(model, np.ascontiguousarray(flip(img)), samples=4, seed=0, views=4)
        np.testing.assert_allclose(q.prob_safe, flip(p), atol=2e-5)


@pytest.mark.parametrize(("views", "samples"), [(2, 4), (4, 3), (8, 8), (8, 10), (8, 2)])
def test_fast_path_matches_the_plain_loop_with_dropout(views: int, samples: int) -> None:
    model = _net(0.3, seed=1)
    img = _image(seed=3)
    a = mc_predict(model, img, samples=samples, seed=5, views=views)
    b = mc_predict_plain(model, img, samples=samples, seed=5, views=views)
    for name in ("prob_safe", "entropy", "mutual_info"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-5)
    assert a.samples == samples
    # the passes differ (dropout), so the ensemble carries disagreement
    assert float(a.mutual_info.max()) > 0


def test_one_view_is_the_papers_inference_and_views_cap_at_samples() -> None:
    model = _net(0.3, seed=2)
    img = _image(seed=4)
    base = mc_predict(model, img, samples=6, seed=9)
    same = mc_predict(model, img, samples=6, seed=9, views=1)
    assert np.array_equal(base.prob_safe, same.prob_safe)
    # with fewer passes than views, pass t still sees view t: 2 passes = the first two views
    two = mc_predict(model, img, samples=2, seed=9, views=2)
    capped = mc_predict(model, img, samples=2, seed=9, views=8)
    assert np.array_equal(two.prob_safe, capped.prob_safe)


@pytest.mark.parametrize(("key", "value"), [("views", 8), ("shifts", 4)])
def test_the_models_inference_settings_are_the_default(key: str, value: int) -> None:
    plain = _net(0.3, seed=3)
    set_ = _net(0.3, seed=3, **{key: value})
    img = _image(seed=5)
    a = mc_predict(set_, img, samples=8, seed=1)
    b = mc_predict(plain, img, samples=8, seed=1, **{key: value})
    np.testing.assert_array_equal(a.prob_safe, b.prob_safe)
    c = mc_predict(set_, img, samples=8, seed=1, **{key: 1})
    assert not np.array_equal(a.prob_safe, c.prob_safe)


def test_bad_views_are_refused_with_what_to_do() -> None:
    model = _net(0.1)
    for bad in (0, 3, 16, True, "8", 2.0):
        with pytest.raises(ValueError, match="views must be one of 1, 2, 4, 8"):
            check_views(bad)
    with pytest.raises(ValueError, match="views must be one of"):
        BICNet(views=5)
    with pytest.raises(ValueError, match="need a square image.*views=4"):
        mc_predict(model, _image(64, 96), samples=8, views=8)
    mc_predict(model, _image(64, 96), samples=8, views=4)  # flips keep the shape: fine


def test_with_views_records_views_and_recomputes_what_depends_on_them(
    finished_hires_run: Path, tiny_train_val, tmp_path: Path
) -> None:
    from hd_gym.dataset import Dataset
    from perception.default import export_checkpoint, with_views
    from perception.train import entropy_threshold

    shipped = export_checkpoint(
        finished_hires_run / "best.pt", tmp_path / "one.pt", provenance="test"
    )
    out = with_views(shipped, tmp_path / "eight.pt", 4)
    m1, meta1 = load_checkpoint(shipped)
    m4, meta4 = load_checkpoint(out)
    assert m1.views == 1 and m4.views == 4 and meta4["arch"]["views"] == 4
    assert "views" not in meta1["arch"]
    for (k, a), b in zip(m1.state_dict().items(), m4.state_dict().values(), strict=True):
        assert torch.equal(a, b), k  # the weights are unchanged, bit for bit
    # the threshold is training's definition, under the new inference
    ref = entropy_threshold(m4, [Dataset(tiny_train_val["train"])], samples=4, max_images=3,
                            seed=3)  # fmt: skip
    assert math.isclose(meta4["entropy_threshold"], ref, rel_tol=1e-9)
    assert meta4["entropy_threshold"] != meta1["entropy_threshold"]
    assert 0.05 <= meta4["temperature"] <= 20.0
    assert "with_views(4)" in meta4["provenance"] and meta4["provenance"].startswith("test")
    # and back to one view reproduces the original threshold (training computed it with the
    # float32 weights, the exported copy holds float16 ones)
    back = with_views(out, tmp_path / "back.pt", 1)
    _, meta_b = load_checkpoint(back)
    assert "views" not in meta_b["arch"]
    assert math.isclose(meta_b["entropy_threshold"], meta1["entropy_threshold"], rel_tol=1e-4)


def test_with_views_refuses_datasets_that_are_not_the_runs(
    finished_hires_run: Path, tiny_train_val, tmp_path: Path
) -> None:
    from perception.default import with_views

    with pytest.raises(ValueError, match="is not one of the train_dirs"):
        with_views(finished_hires_run / "best.pt", tmp_path / "x.pt", 8,
                   train_dirs=[tiny_train_val["val"]],
                   val_dirs=[tiny_train_val["val"]])  # fmt: skip
    with pytest.raises(ValueError, match="is not a dataset"):
        with_views(finished_hires_run / "best.pt", tmp_path / "x.pt", 8, train_dirs=[tmp_path])

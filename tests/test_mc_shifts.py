"""Sub-grid phases of MC dropout (``shifts``): against an independent numpy loop, the fast path
against the plain loop, the composition with the dihedral views, defaults and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.bicnet import BICNet, check_shifts
from perception.mc import mc_predict, mc_predict_plain, mc_predict_tiled
from tests._mc_nets import eval_prob as _eval_prob
from tests._mc_nets import image as _image
from tests._mc_nets import net as _net

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _np_shift(img: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """out[i, j] = img[i + dy, j + dx], mirrored (edge not repeated) past the far edges."""
    return np.pad(img, ((0, dy), (0, dx)), mode="reflect")[dy:, dx:]


def _np_unshift(p: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """out[i, j] = p[i - dy, j - dx], the first rows and columns repeating the edge."""
    return np.pad(p, ((dy, 0), (dx, 0)), mode="edge")[: p.shape[0], : p.shape[1]]


@pytest.mark.parametrize(("head", "half"), [("hires", 2), ("official", 4)])
@pytest.mark.parametrize("shifts", [2, 4])
def test_shifts_average_half_cell_shifted_images_like_a_numpy_loop(
    head: str, half: int, shifts: int
) -> None:
    model = _net(0.0, head=head)
    assert model.grid_stride == 2 * half
    img = _image()
    phases = [(0, 0), (half, half), (half, 0), (0, half)][:shifts]
    ref = np.mean([_np_unshift(_eval_prob(model, _np_shift(img, dy, dx)), dy, dx)
                   for dy, dx in phases], axis=0)  # fmt: skip
    got = mc_predict(model, img, samples=shifts, seed=0, shifts=shifts).prob_safe
    np.testing.assert_allclose(got, ref, atol=2e-5)
    assert np.abs(got - _eval_prob(model, img)).max() > 1e-3  # the phases change the result


def test_the_shift_moves_content_by_dy_dx_and_its_inverse_moves_it_back() -> None:
    from perception.mc import _shift, _unshift

    img = _image(32, 48, seed=7).astype(np.float32)
    x = torch.from_numpy(img)[None, None].repeat(3, 2, 1, 1)  # any leading dimensions
    for dy, dx in [(2, 2), (4, 0), (0, 4)]:
        s = _shift(x, dy, dx)
        np.testing.assert_array_equal(s[1, 1].numpy(), _np_shift(img, dy, dx))
        np.testing.assert_array_equal(s[0, 0, 5, 7].item(), img[5 + dy, 7 + dx])
        back = _unshift(s, dy, dx)
        np.testing.assert_array_equal(back[2, 0].numpy(), _np_unshift(_np_shift(img, dy, dx),
                                                                      dy, dx))  # fmt: skip
        np.testing.assert_array_equal(back[2, 0, dy:, dx:].numpy(), img[dy:, dx:])


@pytest.mark.parametrize(
    ("views", "shifts", "samples"),
    [(1, 2, 4), (1, 4, 8), (2, 4, 8), (4, 2, 8), (2, 2, 3), (2, 4, 10)],
)
def test_fast_path_matches_the_plain_loop_with_dropout(views: int, shifts: int,
                                                       samples: int) -> None:  # fmt: skip
    model = _net(0.3, seed=1)
    img = _image(seed=3)
    a = mc_predict(model, img, samples=samples, seed=5, views=views, shifts=shifts)
    b = mc_predict_plain(model, img, samples=samples, seed=5, views=views, shifts=shifts)
    for name in ("prob_safe", "entropy", "mutual_info"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-5)
    assert a.samples == samples
    assert float(a.mutual_info.max()) > 0


def test_views_and_shifts_compose_like_a_numpy_loop() -> None:
    model = _net(0.0)
    img = _image(seed=4)
    # pass t: view t mod 2 (identity, left-right flip) of phase t // 2 (none, both axes)
    ref = []
    for dy, dx in [(0, 0), (2, 2)]:
        s = _np_shift(img, dy, dx)
        ref.append(_np_unshift(_eval_prob(model, s), dy, dx))
        ref.append(_np_unshift(np.fliplr(_eval_prob(model, np.fliplr(s).copy())), dy, dx))
    got = mc_predict(model, img, samples=4, seed=0, views=2, shifts=2).prob_safe
    np.testing.assert_allclose(got, np.mean(ref, axis=0), atol=2e-5)


def test_one_phase_is_unchanged_and_phases_give_way_to_views_when_passes_are_few() -> None:
    model = _net(0.3, seed=2)
    img = _image(seed=5)
    base = mc_predict(model, img, samples=8, seed=9, views=2)
    one = mc_predict(model, img, samples=8, seed=9, views=2, shifts=1)
    assert np.array_equal(base.prob_safe, one.prob_safe)
    # 8 views leave no pass for a second phase: shifts reduce to 1
    eight = mc_predict(model, img, samples=8, seed=9, views=8)
    asked = mc_predict(model, img, samples=8, seed=9, views=8, shifts=4)
    assert np.array_equal(eight.prob_safe, asked.prob_safe)
    # 2 views and 4 phases in 4 passes: 2 phases fit
    two = mc_predict(model, img, samples=4, seed=9, views=2, shifts=2)
    four = mc_predict(model, img, samples=4, seed=9, views=2, shifts=4)
    assert np.array_equal(two.prob_safe, four.prob_safe)


def test_tiles_pass_the_shifts_on() -> None:
    # (the checkpoint's own shifts as the default: test_mc_views.py, with the views)
    model = _net(0.3, seed=3)
    img = _image(seed=6)
    b = mc_predict(model, img, samples=8, seed=1, shifts=4)
    t = mc_predict_tiled(model, img, window=64, samples=8, seed=1, shifts=4)
    np.testing.assert_array_equal(t.prob_safe, b.prob_safe)  # one tile: mc_predict itself
    assert not np.array_equal(t.prob_safe, mc_predict(model, img, 8, seed=1).prob_safe)


def test_bad_shifts_are_refused() -> None:
    for bad in (0, 3, 8, True, "2", 2.0):
        with pytest.raises(ValueError, match="shifts must be one of 1, 2, 4"):
            check_shifts(bad)
    with pytest.raises(ValueError, match="shifts must be one of"):
        BICNet(shifts=3)
    with pytest.raises(ValueError, match="shifts must be one of"):
        mc_predict(_net(0.1), _image(), samples=8, shifts=8)


def test_with_views_records_shifts_and_recomputes_the_threshold_under_them(
    finished_hires_run, tiny_train_val, tmp_path
) -> None:
    import math

    from hd_gym.dataset import Dataset
    from perception.default import with_views
    from perception.train import entropy_threshold, load_checkpoint

    out = with_views(finished_hires_run / "best.pt", tmp_path / "shifted.pt", 2, shifts=2)
    m0, meta0 = load_checkpoint(finished_hires_run / "best.pt")
    m, meta = load_checkpoint(out)
    assert (m.views, m.shifts) == (2, 2) and meta["arch"]["shifts"] == 2
    assert "shifts" not in meta0["arch"] and m0.shifts == 1
    for (k, a), b in zip(m0.state_dict().items(), m.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    ref = entropy_threshold(m, [Dataset(tiny_train_val["train"])], samples=4, max_images=3,
                            seed=3)  # fmt: skip
    assert math.isclose(meta["entropy_threshold"], ref, rel_tol=1e-9)
    assert "with_views(2, shifts=2)" in meta["provenance"]
    back = with_views(out, tmp_path / "back.pt", 2)  # shifts back to 1: the key goes
    assert "shifts" not in load_checkpoint(back)[1]["arch"]

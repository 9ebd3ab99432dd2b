"""The sun and gravity directions as condition planes: the camera-frame vectors, their turning
under flips and turns (in training's augmentation and in the MC views), and a run on them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from perception.bicnet import BICNet
from perception.condition import (
    camera_vectors,
    condition_values,
    conditioned,
    direction_pairs,
    model_input,
    plane_count,
    spatial_matrix,
    turned,
)
from perception.mc import DIHEDRAL, mc_predict
from perception.train import (
    TrainConfig,
    augment_conditioned,
    augment_with_targets,
    frame_conditions,
    load_checkpoint,
    train,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# a nadir camera: columns along site +x (east), rows along site -y (south), boresight down
NADIR = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]


def _frame(incidence: float, azimuth: float, rotation=NADIR) -> dict:
    return {"pose": {"rotation": rotation},
            "sun": {"incidence_deg": incidence, "azimuth_deg": azimuth}}  # fmt: skip


def test_plane_counts_and_pairs() -> None:
    assert plane_count(()) == 0 and plane_count(("gsd",)) == 1
    assert plane_count(("gsd", "sun", "up")) == 7
    assert direction_pairs(("gsd", "sun", "up")) == [(1, 2), (4, 5)]
    assert direction_pairs(("up",)) == [(0, 1)] and direction_pairs(("gsd",)) == []
    with pytest.raises(ValueError, match="no image channel"):
        BICNet(in_channels=3, condition=("sun",))
    assert BICNet(in_channels=7, condition=("sun", "up")).in_channels == 7


def test_camera_vectors_of_a_nadir_camera_by_hand() -> None:
    v = camera_vectors(_frame(60.0, 0.0))  # the sun 60 deg from the zenith, in the east
    np.testing.assert_allclose(v["sun"], [math.sin(math.radians(60)), 0.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(v["up"], [0.0, 0.0, -1.0], atol=1e-12)
    v = camera_vectors(_frame(30.0, 90.0))  # in the north: up the image (-y)
    np.testing.assert_allclose(v["sun"], [0.0, -0.5, -math.cos(math.radians(30))], atol=1e-12)
    # a camera tilted 20 deg about its x axis sees gravity's up leave the boresight along y
    t = math.radians(20.0)
    tilt = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    rot = (tilt @ np.array(NADIR)).tolist()
    up = camera_vectors(_frame(10.0, 0.0, rot))["up"]
    assert math.degrees(math.acos(-up[2])) == pytest.approx(20.0)
    vals = condition_values(("gsd", "sun", "up"), {**_frame(60.0, 0.0), "gsd_m": 0.05})
    assert vals.shape == (7,) and np.all((vals >= 0) & (vals <= 1))
    np.testing.assert_allclose(vals[4:], [0.5, 0.5, 0.0], atol=1e-7)
    with pytest.raises(ValueError, match="pose"):
        condition_values(("sun",), {"gsd_m": 0.05})
    with pytest.raises(ValueError, match="3x3"):
        condition_values(("up",), _frame(10.0, 0.0, [[1.0, 0.0], [0.0, 1.0]]))


def test_spatial_matrices_of_the_symmetries_by_hand() -> None:
    want = {
        "identity": [[1, 0], [0, 1]],
        "flip_w": [[-1, 0], [0, 1]],  # a point right of the centre goes left
        "flip_h": [[1, 0], [0, -1]],
        "half_turn": [[-1, 0], [0, -1]],
        "transpose": [[0, 1], [1, 0]],
        "quarter_turn": [[0, 1], [-1, 0]],  # rot90 turns right of centre to above it
        "three_quarter_turn": [[0, -1], [1, 0]],
        "anti_transpose": [[0, -1], [-1, 0]],
    }
    for name, fwd, inv in DIHEDRAL:
        m = spatial_matrix(fwd)
        np.testing.assert_array_equal(m, want[name], err_msg=name)
        np.testing.assert_array_equal(spatial_matrix(inv) @ m, np.eye(2), err_msg=name)


def test_turned_moves_only_the_in_image_components() -> None:
    names = ("gsd", "sun", "up")
    vals = np.array([0.3, 0.9, 0.2, 0.1, 0.6, 0.45, 0.05], np.float32)
    out = turned(vals, names, [[0, 1], [-1, 0]])
    np.testing.assert_allclose(out, [0.3, 0.2, 0.1, 0.1, 0.45, 0.4, 0.05], atol=1e-6)
    batch = torch.tensor(np.stack([vals, vals]))
    mats = np.stack([np.eye(2), -np.eye(2)])
    tb = turned(batch, names, mats)
    assert isinstance(tb, torch.Tensor)
    np.testing.assert_allclose(tb[0].numpy(), vals, atol=1e-6)
    np.testing.assert_allclose(tb[1, 1:3].numpy(), 1.0 - vals[1:3], atol=1e-6)
    assert turned(vals[:1], ("gsd",), -np.eye(2)) is not None


def test_augmentation_turns_the_directions_with_the_image() -> None:
    """Each image marks its sun's in-image direction with a bright pixel 3 px from the centre;
    after the flips and turns the marker must sit along the turned direction."""
    names = ("sun",)
    rng = np.random.default_rng(0)
    n, size = 24, 17
    ang = rng.uniform(0, 2 * math.pi, n)
    xy = np.stack([np.cos(ang), np.sin(ang)], 1) * 0.8
    vals = torch.tensor(np.c_[(xy + 1) / 2, np.full(n, 0.3)], dtype=torch.float32)
    imgs = torch.zeros(n, 1, size, size)
    c = size // 2
    for k in range(n):
        imgs[k, 0, c + round(3 * np.sin(ang[k])), c + round(3 * np.cos(ang[k]))] = 1.0
    labels = torch.zeros(n, size, size, dtype=torch.long)
    kw = dict(brightness=0.0, gamma=0.0)
    out, _, _, v = augment_conditioned(imgs, labels, None, vals, names,
                                       torch.Generator().manual_seed(5), **kw)  # fmt: skip
    same, _, _ = augment_with_targets(imgs, labels, None, torch.Generator().manual_seed(5), **kw)
    torch.testing.assert_close(out, same)  # the same draws with and without the values
    moved = 0
    for k in range(n):
        y, x = divmod(int(torch.argmax(out[k, 0])), size)
        d = 2 * v[k, :2].numpy() - 1
        np.testing.assert_allclose([x - c, y - c], np.round(3 * d / 0.8), atol=1e-6)
        np.testing.assert_allclose(v[k, 2].item(), 0.3)
        moved += int(not np.allclose(v[k].numpy(), vals[k].numpy()))
    assert moved > n // 2  # most images were flipped or turned


def test_mc_views_turn_the_planes_so_the_prediction_is_equivariant() -> None:
    """With dropout off and all 8 views, the view-averaged prediction of a flipped (turned)
    image with its turned directions is the flipped prediction: it holds only if every view
    turns the planes as it turns the image."""
    torch.manual_seed(0)
    names = ("sun", "up")
    model = BICNet(in_channels=7, dropout=0.0, head="hires", condition=names, views=8).eval()
    rng = np.random.default_rng(1)
    img = rng.random((64, 64)).astype(np.float32)
    vals = np.array([0.9, 0.25, 0.3, 0.55, 0.45, 0.02], np.float32)
    base = mc_predict(model, conditioned(img, vals), samples=8, seed=0, views=8).prob_safe
    for name, fwd, _ in DIHEDRAL[1:]:
        timg = fwd(torch.from_numpy(img)).numpy()
        tvals = turned(vals, names, spatial_matrix(fwd))
        got = mc_predict(model, conditioned(timg, tvals), samples=8, seed=0, views=8).prob_safe
        want = fwd(torch.from_numpy(base)).numpy()
        np.testing.assert_allclose(got, want, atol=2e-5, err_msg=name)
    # and the directions matter to this network: another sun changes the answer
    other = mc_predict(model, conditioned(img, turned(vals, names, -np.eye(2))), samples=8,
                       seed=0, views=8).prob_safe  # fmt: skip
    assert np.abs(other - base).max() > 1e-4


def test_direction_conditioned_training_and_evaluation(tiny_train_val, tmp_path) -> None:
    from hd_gym.dataset import Dataset
    from perception.evaluate import evaluate

    data = tiny_train_val
    ds = Dataset(data["train"])
    rows = frame_conditions(ds, ("sun", "up"))
    assert rows.shape == (len(ds), 6)
    for k in range(len(ds)):
        vec = camera_vectors(ds.metadata(k))
        np.testing.assert_allclose(2 * rows[k] - 1, np.r_[vec["sun"], vec["up"]], atol=1e-6)
        assert vec["up"][2] < -0.5  # the camera looks down
    cfg = TrainConfig(train_dirs=(str(data["train"]),), val_dirs=(str(data["val"]),),
                      head="hires", dropout=0.1, condition=("sun", "up"), epochs=1,
                      batch_size=2, crop_size=32, mc_samples=2, threshold_images=2,
                      seed=3)  # fmt: skip
    best = train(cfg, tmp_path / "run", progress=False)
    model, meta = load_checkpoint(best)
    assert meta["arch"]["in_channels"] == 7 and model.condition == ("sun", "up")
    frame = Dataset(data["val"])[0]
    res = mc_predict(model, model_input(model, frame.image, frame.metadata), samples=2, seed=0)
    assert res.prob_safe.shape == frame.image.shape
    ev = evaluate(model, data["val"], threshold=meta["entropy_threshold"], samples=2,
                  examples=0, progress=False)  # fmt: skip
    assert 0.0 <= ev.pooled["without"]["accuracy"] <= 1.0


def test_the_env_and_the_store_pass_the_views_pose_and_sun() -> None:
    from hd_gym.camera import get_camera, place_camera
    from hd_gym.envs.live import make_view
    from hd_gym.envs.precompute import _perceive
    from hd_gym.render import make_renderer
    from hd_gym.scene import Scene, Sun

    torch.manual_seed(2)
    names = ("sun", "up")
    model = BICNet(in_channels=7, dropout=0.1, head="hires", condition=names).eval()
    scene = Scene.from_site("osprey", 1, extent_m=12.8, resolution_m=0.05)
    sun = Sun(40.0, 90.0)
    view = make_view(scene, level=0, center_xy=np.zeros(2), gsd_m=0.1, size=64,
                     camera="samcam", sun=sun, renderer=make_renderer("pyrender"),
                     model=model, mc_samples=2, hazard_mode="slope_roughness", seed=3)  # fmt: skip
    z, _ = scene.surface_at(np.zeros(1), np.zeros(1))
    pose = place_camera(get_camera("samcam", 64), np.array([0.0, 0.0, float(z[0])]),
                        gsd_m=0.1, viewing_angle_deg=0.0)  # fmt: skip
    frame = {"pose": {"rotation": pose.rotation.tolist()}, "sun": sun.to_dict()}
    planes = condition_values(names, frame)
    ref = mc_predict(model, conditioned(view.image, planes), samples=2, seed=3)
    np.testing.assert_allclose(view.prob_safe, ref.prob_safe, atol=1e-6)
    got = _perceive(model, view.image, 2, 3, 64, 0.1, pose, sun).prob_safe
    np.testing.assert_allclose(got, ref.prob_safe, atol=1e-6)
    with pytest.raises(ValueError, match="pose"):  # a store without the attitude says so
        _perceive(model, view.image, 2, 3, 64, 0.1)

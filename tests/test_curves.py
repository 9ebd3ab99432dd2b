"""perception.curves: training logs, their summary and the training-curves figure."""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from hd_gym.cli import main
from perception.curves import (
    FIGURE_SIZE,
    LOG_COLUMNS,
    _ticks,
    read_log,
    run_names,
    summarize,
    training_curves_png,
)

# An older log: no val_auroc column, val_miou etc. missing, a 'nan' and a blank cell.
OLD_LOG = """epoch,train_loss,val_loss,val_accuracy,lr,seconds,images_per_s
1,1.25,0.9,0.61,0.001,50,15.5
2,0.75,nan,0.7,0.0005,49,
3,0.5,0.6,0.8,0.0001,48,16.5
"""

# A hand-computed summary: final train loss 0.5, best AUROC 0.80 at epoch 2 (not the last
# epoch, whose AUROC is nan), final finite val accuracy 0.75, median images/s of
# (10, 14, 12, 100) = 13.
SUMMARY_LOG = """epoch,train_loss,val_loss,val_accuracy,val_auroc,lr,images_per_s
1,1.0,0.9,0.60,0.70,0.001,10
2,0.8,0.85,0.70,0.80,0.0008,14
3,0.6,nan,0.75,0.78,0.0005,12
4,0.5,0.7,nan,nan,0.0002,100
"""


def _log(
    run: Path, n: int, *, auroc_peak: float, loss_scale: float = 1.0, auroc: bool = True
) -> Path:
    """A synthetic full-format log.csv in the run directory ``run``."""
    run.mkdir(parents=True, exist_ok=True)
    cols = [c for c in LOG_COLUMNS if auroc or c != "val_auroc"]
    lines = [",".join(cols)]
    for e in range(1, n + 1):
        row = {
            "epoch": e,
            "train_loss": loss_scale * (0.3 + math.exp(-e / 4)),
            "val_loss": loss_scale * (0.4 + math.exp(-e / 4)),
            "val_miou": 0.5,
            "val_precision": 0.6,
            "val_sensitivity": 0.7,
            "val_accuracy": 0.9 - 0.3 * math.exp(-e / 3),
            "val_auroc": 0.9 - 0.01 * (e - auroc_peak) ** 2,
            "lr": 1e-3 * 0.5 * (1 + math.cos(math.pi * e / n)),
            "seconds": 50.0,
            "images_per_s": 15.0 + e,
            "train_depth_loss": math.nan,  # a run without the auxiliary loss
            "train_distill_loss": math.nan,  # nor a teacher
            "train_slope_loss": math.nan,  # nor a slope-alone head
        }
        lines.append(",".join(f"{row[c]:.6g}" for c in cols))
    (run / "log.csv").write_text("\n".join(lines) + "\n")
    return run


def _decode(path: Path) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} is not a decodable image"
    return img


def test_read_log_of_a_hand_written_old_log(tmp_path: Path) -> None:
    (tmp_path / "log.csv").write_text(OLD_LOG)
    log = read_log(tmp_path / "log.csv")
    assert read_log(tmp_path).keys() == log.keys()  # a run directory reads its log.csv
    np.testing.assert_array_equal(log["epoch"], [1, 2, 3])
    np.testing.assert_array_equal(log["train_loss"], [1.25, 0.75, 0.5])
    np.testing.assert_array_equal(log["val_loss"], [0.9, np.nan, 0.6])  # 'nan'
    np.testing.assert_array_equal(log["images_per_s"], [15.5, np.nan, 16.5])  # blank
    np.testing.assert_array_equal(log["lr"], [0.001, 0.0005, 0.0001])
    for missing in ("val_auroc", "val_miou", "val_precision", "val_sensitivity"):
        assert log[missing].shape == (3,) and np.isnan(log[missing]).all()
    assert all(v.dtype == np.float64 for v in log.values())


def test_read_log_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"no training log .*nowhere"):
        read_log(tmp_path / "nowhere")
    (tmp_path / "no_epoch.csv").write_text("step,train_loss\n1,0.5\n")
    with pytest.raises(ValueError, match=r"no_epoch\.csv.*'epoch'"):
        read_log(tmp_path / "no_epoch.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match=r"empty\.csv.*'epoch'"):
        read_log(tmp_path / "empty.csv")
    (tmp_path / "bad.csv").write_text("epoch,train_loss\n1,0.5\n2,oops\n")
    with pytest.raises(ValueError, match=r"bad\.csv, line 3: column 'train_loss' holds 'oops'"):
        read_log(tmp_path / "bad.csv")


def test_summarize_equals_the_hand_computed_numbers(tmp_path: Path) -> None:
    (tmp_path / "log.csv").write_text(SUMMARY_LOG)
    s = summarize(read_log(tmp_path))
    assert s["epochs"] == 4
    assert s["final_train_loss"] == pytest.approx(0.5)
    assert s["best_val_auroc"] == pytest.approx(0.80) and s["best_epoch"] == 2
    assert s["final_val_accuracy"] == pytest.approx(0.75)
    assert s["median_images_per_s"] == pytest.approx(13.0)
    # no AUROC at all (an old log): NaN and no epoch, not an error
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "log.csv").write_text(OLD_LOG)
    s = summarize(read_log(tmp_path / "old"))
    assert math.isnan(s["best_val_auroc"]) and s["best_epoch"] is None
    assert s["median_images_per_s"] == pytest.approx(16.0)


def test_cli_prints_the_hand_computed_summary(tmp_path: Path, capsys) -> None:
    (tmp_path / "r1").mkdir()
    (tmp_path / "r1" / "log.csv").write_text(SUMMARY_LOG)
    out = tmp_path / "docs" / "curves.png"
    assert main(["curves", str(tmp_path / "r1"), "--out", str(out), "--title", "T"]) == 0
    text = capsys.readouterr().out
    m = re.search(
        r"^r1: (\d+) epochs, final train loss ([\d.]+), best val AUROC ([\d.]+) \(epoch (\d+)\), "
        r"final val accuracy ([\d.]+), median ([\d.]+) images/s$",
        text,
        re.M,
    )
    assert m, text
    assert int(m[1]) == 4 and int(m[4]) == 2
    np.testing.assert_allclose([float(m[i]) for i in (2, 3, 5, 6)], [0.5, 0.8, 0.75, 13.0])
    assert f"wrote {out}" in text
    assert _decode(out).shape == (FIGURE_SIZE[1], FIGURE_SIZE[0], 3)


def test_cli_names_and_clear_errors(tmp_path: Path, capsys) -> None:
    a, b = _log(tmp_path / "a", 5, auroc_peak=3), _log(tmp_path / "b", 5, auroc_peak=2)
    out = tmp_path / "c.jpg"
    assert main(["curves", str(a), str(b / "log.csv"), "--out", str(out), "--names", "x,y"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"^x: 5 epochs.*\(epoch 3\)", text, re.M), text
    assert re.search(r"^y: 5 epochs.*\(epoch 2\)", text, re.M), text
    missing = tmp_path / "no_such_run"
    assert main(["curves", str(a), str(missing), "--out", str(tmp_path / "m.png")]) == 2
    err = capsys.readouterr().err
    assert "bennu-hd curves: error" in err and "no_such_run" in err
    assert not (tmp_path / "m.png").exists()
    assert main(["curves", str(a), str(b), "--out", str(out), "--names", "x"]) == 2
    assert "distinct legend names" in capsys.readouterr().err


def test_default_names_are_the_run_directories_made_unique(tmp_path: Path) -> None:
    a = _log(tmp_path / "one" / "run", 3, auroc_peak=1)
    b = _log(tmp_path / "two" / "run", 3, auroc_peak=1)
    c = _log(tmp_path / "nko", 3, auroc_peak=1)
    assert run_names([c]) == ["nko"] and run_names([c / "log.csv"]) == ["nko"]
    assert run_names([a, b, c]) == ["one/run", "two/run", "nko"]
    twice = f"{tmp_path.name}/nko"
    assert run_names([c, c / "log.csv"]) == [f"{twice} #1", f"{twice} #2"]


def test_figure_is_an_image_of_the_expected_size_and_follows_the_data(tmp_path: Path) -> None:
    a = _log(tmp_path / "a", 12, auroc_peak=8)
    b = _log(tmp_path / "b", 20, auroc_peak=5, loss_scale=2.0)
    p1 = training_curves_png({"a": a}, tmp_path / "f1.png")
    p2 = training_curves_png({"b": b / "log.csv"}, tmp_path / "f2.png")
    p1_again = training_curves_png({"a": a / "log.csv"}, tmp_path / "f1_again.png")
    both = training_curves_png({"a": a, "b": b}, tmp_path / "both.jpg", title="two runs")
    size = (FIGURE_SIZE[1], FIGURE_SIZE[0], 3)
    img1, img2, img_both = _decode(p1), _decode(p2), _decode(both)
    assert img1.shape == img2.shape == img_both.shape == size
    for p in (p1, p2, both):
        assert p.stat().st_size < 200_000
    assert both.read_bytes()[:2] == b"\xff\xd8"  # JPEG
    assert p1.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(img1, _decode(p1_again))  # deterministic
    assert (img1 != img2).any(axis=2).mean() > 0.005  # different data, different picture
    # the run's colour (RGB (200, 80, 20) -> BGR) is drawn; the figure is not blank
    assert ((img1 == (20, 80, 200)).all(axis=2)).sum() > 500
    assert (img1 < 250).any(axis=2).mean() > 0.02
    # only the best-AUROC epoch moved: the picture still differs (the dot moved)
    c = _log(tmp_path / "c", 12, auroc_peak=4)
    assert (img1 != _decode(training_curves_png({"a": c}, tmp_path / "f3.png"))).any()


def test_figure_tolerates_old_logs_and_refuses_bad_input(tmp_path: Path) -> None:
    old = _log(tmp_path / "old", 6, auroc_peak=3, auroc=False)
    p = training_curves_png({"old": old}, tmp_path / "old.png")
    assert _decode(p).shape == (FIGURE_SIZE[1], FIGURE_SIZE[0], 3)
    with pytest.raises(ValueError, match="missing_run"):
        training_curves_png({"x": tmp_path / "missing_run"}, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"\.png or \.jpg"):
        training_curves_png({"old": old}, tmp_path / "x.gif")
    with pytest.raises(ValueError, match="no runs"):
        training_curves_png({}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "x.gif").exists()


@pytest.mark.parametrize(
    ("lo", "hi", "integer"),
    [
        (0.23, 1.31, False),
        (0.71, 0.905, False),
        (0.0, 1e-3, False),
        (1, 30, True),
        (1, 1, True),
        (0.5, 0.5, False),
        (math.nan, math.nan, False),
    ],  # fmt: skip
)
def test_ticks_cover_the_data_with_even_steps(lo: float, hi: float, integer: bool) -> None:
    a, b, t = _ticks(lo, hi, integer=integer)
    assert 3 <= t.size <= 9
    assert t[0] == pytest.approx(a) and t[-1] == pytest.approx(b)
    if math.isfinite(lo):
        assert a <= lo + 1e-12 and b >= hi - 1e-12 and a < b
    np.testing.assert_allclose(np.diff(t), t[1] - t[0])
    if integer:
        assert t[1] - t[0] >= 1 and float(t[1] - t[0]).is_integer()


def test_line_panel_draws_solid_and_dashed_lines_and_the_best_dot() -> None:
    from perception.curves import _line_panel, _Series

    x = np.arange(1.0, 7.0)
    y = np.array([0.7, 0.8, 0.87, 0.85, 0.8, 0.75])  # the dot clear of the frame
    red, blue = (200, 30, 30), (30, 30, 200)
    img = np.full((400, 560, 3), 255, np.uint8)
    xy = _line_panel(img, (0, 0, 560, 400), [_Series(x, y, red, dot=2),
                     _Series(x, y - 0.12, blue, dashed=True)],
                     title="t", xlabel="epoch", ylabel="y")  # fmt: skip

    def near(p: tuple[int, int], colour: tuple[int, int, int]) -> bool:
        return bool(np.abs(img[p[1], p[0]].astype(int) - colour).max() < 60)

    cx, cy = xy(3.0, 0.87)
    assert near((cx, cy), red) and near((cx + 6, cy), (0, 0, 0))  # the dot: colour, black rim
    for k in (0, 4):  # no dot elsewhere
        px, py = xy(x[k], y[k])
        assert not near((px + 6, py), (0, 0, 0))
    # solid: every sample along a segment is on the line; dashed: some samples are gaps
    for k in range(5):
        solid = [xy(x[k] + f, y[k] + f * (y[k + 1] - y[k])) for f in np.linspace(0.1, 0.9, 9)]
        assert all(near(p, red) for p in solid), k
    dashed = [xy(1 + f, 0.58 + f * 0.1) for f in np.linspace(0.05, 0.95, 40)]
    hits = [near(p, blue) for p in dashed]
    assert 0.3 < np.mean(hits) < 0.9
    assert xy(1.0, 0.6)[0] < xy(6.0, 0.6)[0] and xy(1.0, 0.9)[1] < xy(1.0, 0.6)[1]


def test_figure_marks_the_best_auroc_epoch_in_panel_b(tmp_path: Path) -> None:
    from perception.curves import _HEADER, _PANEL_H, _PANEL_W, _line_panel, _Series

    run = _log(tmp_path / "a", 12, auroc_peak=8.5)  # epochs 8 and 9 tie: the first is best
    log = read_log(run)
    assert summarize(log)["best_epoch"] == 8
    fig = _decode(training_curves_png({"a": run}, tmp_path / "f.png"))[..., ::-1]  # RGB
    # panel (b)'s data -> pixel mapping, redrawn on a scratch canvas
    scratch = np.full_like(fig, 255)
    series = [_Series(log["epoch"], log["val_auroc"], (200, 80, 20))]
    xy = _line_panel(scratch, (_PANEL_W, _HEADER, _PANEL_W, _PANEL_H), series, title="",
                     xlabel="", ylabel="", xlim=(1.0, 12.0))  # fmt: skip

    def near(p: tuple[int, int], colour: tuple[int, int, int]) -> bool:
        return bool(np.abs(fig[p[1], p[0]].astype(int) - colour).max() < 60)

    for k, dot in ((7, True), (8, False), (3, False)):
        cx, cy = xy(log["epoch"][k], log["val_auroc"][k])
        assert near((cx, cy), (200, 80, 20))
        assert near((cx - 6, cy), (0, 0, 0)) == dot, k


def test_epoch_images_puts_runs_of_equal_cost_at_the_same_x(tmp_path: Path, capsys) -> None:
    """A run of 8 epochs of 100 images and one of 2 epochs of 400 images reach the same AUROC
    at the same images seen: against images their points coincide, against epochs they do not."""
    from perception.curves import _HEADER, _PANEL_H, _PANEL_W, _line_panel, _Series

    cols = ["epoch", "train_loss", "val_auroc", "lr"]

    def write(run: Path, epochs: int, per: int) -> Path:
        run.mkdir()
        seen = [per * e for e in range(1, epochs + 1)]
        rows = [f"{e},{1 - s / 1000:.4f},{0.7 + s / 4000:.4f},0.001" for e, s in
                zip(range(1, epochs + 1), seen, strict=True)]  # fmt: skip
        (run / "log.csv").write_text(",".join(cols) + "\n" + "\n".join(rows) + "\n")
        return run

    small, big = write(tmp_path / "small", 8, 100), write(tmp_path / "big", 2, 400)
    figs = {}
    for name, kw in (("images", {"epoch_images": {"small": 100, "big": 400}}), ("epochs", {})):
        p = training_curves_png({"small": small, "big": big}, tmp_path / f"{name}.png", **kw)
        figs[name] = _decode(p)[..., ::-1]  # RGB
    big_rgb = (30, 140, 30)  # the second run's colour

    def on_big(fig: np.ndarray, xlim: tuple[float, float], x: float, y: float) -> bool:
        scratch = np.full_like(fig, 255)
        xy = _line_panel(scratch, (_PANEL_W, _HEADER, _PANEL_W, _PANEL_H),
                         [_Series(np.array(xlim), np.array([0.725, 0.9]), big_rgb)],
                         title="", xlabel="", ylabel="", xlim=xlim)  # fmt: skip
        cx, cy = xy(x, y)
        return bool(np.abs(fig[cy, cx].astype(int) - big_rgb).max() < 60)

    # against images: the big run's second point (800 images, AUROC 0.9) is where it belongs
    assert on_big(figs["images"], (100.0, 800.0), 800.0, 0.9)
    assert on_big(figs["images"], (100.0, 800.0), 600.0, 0.85)  # on its segment from 400
    # against epochs the same run ends at epoch 2, far from x = 8
    assert not on_big(figs["epochs"], (1.0, 8.0), 8.0, 0.9)
    assert on_big(figs["epochs"], (1.0, 8.0), 2.0, 0.9)
    with pytest.raises(ValueError, match="one count for each run"):
        training_curves_png({"small": small, "big": big}, tmp_path / "x.png",
                            epoch_images={"small": 100})  # fmt: skip
    with pytest.raises(ValueError, match="positive integers"):
        training_curves_png({"small": small}, tmp_path / "x.png", epoch_images={"small": 0})
    assert main(["curves", str(small), str(big), "--out", str(tmp_path / "cli.png"),
                 "--epoch-images", "100,400"]) == 0  # fmt: skip
    np.testing.assert_array_equal(_decode(tmp_path / "cli.png")[..., ::-1], figs["images"])
    capsys.readouterr()
    assert main(["curves", str(small), str(big), "--out", str(tmp_path / "y.png"),
                 "--epoch-images", "100"]) == 2  # fmt: skip
    assert "--epoch-images needs 2" in capsys.readouterr().err
    assert not (tmp_path / "y.png").exists()

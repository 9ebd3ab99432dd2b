"""The bennu-hd command line: hazard pictures, terrain export, demo and clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from hd_gym import viz
from hd_gym.cli import main
from hd_gym.envs.config import QUICK_CONFIG

SMALL = ["--extent", "6.4", "--resolution", "0.05"]


def test_hazard_writes_a_four_panel_png_and_maps(tmp_path: Path, capsys) -> None:
    out, npz = tmp_path / "h.png", tmp_path / "h.npz"
    assert main(["hazard", "--site", "osprey", "--seed", "1", *SMALL, "--out", str(out),
                 "--npz", str(npz)]) == 0  # fmt: skip
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 1000 and img.shape[1] > 1000
    maps = np.load(npz)
    assert maps["safe"].shape == (128, 128) and maps["safe"].dtype == bool
    assert "osprey" in capsys.readouterr().out


def test_terrain_command_saves_dem_and_mesh(tmp_path: Path) -> None:
    from hd_gym.terrain import DEM

    dem_path, mesh = tmp_path / "d.npz", tmp_path / "d.ply"
    assert main(["terrain", "--site", "kingfisher", *SMALL, "--out", str(dem_path),
                 "--mesh", str(mesh)]) == 0  # fmt: skip
    assert DEM.load(dem_path).shape == (128, 128)
    assert mesh.stat().st_size > 0


TINY_ENV = [f"{k}={v}" for k, v in QUICK_CONFIG.items()]


def test_demo_flies_episodes_and_covers_every_site(tmp_path: Path) -> None:
    env = [a for kv in TINY_ENV for a in ("--env", kv)]
    assert main(["demo", *SMALL, "--episodes", "2", "--agents", "nadir,greedy-uncertainty",
                 *env, "--out", str(tmp_path)]) == 0  # fmt: skip
    table = (tmp_path / "episodes.md").read_text()
    assert "| nadir |" in table and "| greedy-uncertainty |" in table
    assert (tmp_path / "episodes.png").stat().st_size > 0
    ep = json.loads((tmp_path / "episodes.json").read_text())
    assert ep["episodes"] == 2 and ep["scenes_identical"]
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert [r["site"] for r in rows] == ["nightingale", "kingfisher", "osprey", "sandpiper"]
    assert all(0.0 <= r["safe_percent"] <= 100.0 for r in rows)
    assert len(list(tmp_path.glob("hazard_*.png"))) == 4


def test_bad_input_is_one_clear_line(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hd_gym.cli", "hazard", "--site", "bennu", "--out",
         str(tmp_path / "x.png")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "nightingale, kingfisher, osprey, sandpiper" in proc.stderr
    assert main(["hazard", "--resolution", "0.5", "--extent", "6.4", "--out",
                 str(tmp_path / "y.png")]) == 2  # fmt: skip


def test_paper_colours_and_confusion_map() -> None:
    label = np.array([[1, 1, 0, 0, 255]], np.uint8)
    pred = np.array([[True, False, False, True, True]])
    rgb = viz.confusion_rgb(pred, label)
    assert tuple(rgb[0, 0]) == viz.PAPER_COLOURS["true_safe"]  # green
    assert tuple(rgb[0, 1]) == viz.PAPER_COLOURS["false_unsafe"]  # blue
    assert tuple(rgb[0, 2]) == viz.PAPER_COLOURS["true_unsafe"]  # yellow
    assert tuple(rgb[0, 3]) == viz.PAPER_COLOURS["false_safe"]  # red
    assert tuple(rgb[0, 4]) == viz.INVALID_RGB


def test_save_png_is_atomic_and_round_trips(tmp_path: Path) -> None:
    img = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    path = viz.save_png(tmp_path / "sub" / "a.png", img)
    back = cv2.imread(str(path))[..., ::-1]
    np.testing.assert_array_equal(back, img)
    assert [p.name for p in path.parent.iterdir()] == ["a.png"]  # no temp file left


@pytest.mark.parametrize("bad", ["0", "-1", "nan"])
def test_positive_arguments_are_checked(bad: str, tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        main(["hazard", "--extent", bad, "--out", str(tmp_path / "z.png")])


def test_generate_and_export_astrovision(tmp_path: Path) -> None:
    from hd_gym.astrovision import read_astrovision

    ds, av = tmp_path / "ds", tmp_path / "av"
    assert main(["generate", "--site", "osprey", "--frames", "2", "--seed", "0", "--size", "32",
                 "--extent", "12.8", "--out", str(ds)]) == 0  # fmt: skip
    assert main(["export-astrovision", str(ds), "--out", str(av)]) == 0
    assert len(read_astrovision(av)) == 2
    assert main(["export-astrovision", str(tmp_path / "nope"), "--out", str(av)]) == 2


def test_distributions_figure(tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    assert main(["generate", "--site", "kingfisher", "--frames", "3", "--seed", "2", "--size",
                 "32", "--extent", "12.8", "--out", str(ds)]) == 0  # fmt: skip
    out = tmp_path / "dist.png"
    assert main(["distributions", str(ds), "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] > 1000
    assert main(["distributions", str(tmp_path), "--out", str(out)]) == 2  # not a dataset


def test_building_the_parser_imports_no_torch() -> None:
    # every bennu-hd command builds the whole parser: torch (~1 s) must wait for a command
    code = "import sys, hd_gym.cli; hd_gym.cli.build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout  # fmt: skip
    assert out.strip() == "False"

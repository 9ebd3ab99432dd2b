"""scripts/realism_frontier.py: which stored rows a run reuses and which its report lists."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tests._scripts import load_script

rf = load_script("realism_frontier")


def _args(**kw) -> argparse.Namespace:
    base = dict(sites=["nightingale", "kingfisher"], frames=8, seed=7, sun=[20.0, 80.0],
                extent=51.2, resolution=0.05, sensor_grid="standard")  # fmt: skip
    return argparse.Namespace(**(base | kw))


def _row(name: str, args: argparse.Namespace, *, recorded_scale: bool = True) -> dict:
    """A stored result as measure_geometry writes it, with made-up figures."""
    r = {**rf._spec(name, args), "name": name, "classifier_mean": 0.9,
         "classifier_range": [0.89, 0.91], "safe_fraction": {s: 0.5 for s in args.sites},
         "best": {"sensor": {"gamma": 0.55, "exposure_percentile": 97.0}, "clf_A": 0.9},
         "gaps": [], "feature_groups": {}, "seconds": 1.0}  # fmt: skip
    if recorded_scale:
        r["gsd_m"] = {"min": 0.006, "median": 0.012, "max": 0.02}
    else:  # written before the DEM's scale was an option: no scale keys at all
        for k in ("extent_m", "resolution_m"):
            r.pop(k)
    return json.loads(json.dumps(r))


def test_a_row_stored_before_the_scale_was_recorded_is_the_default_scale() -> None:
    old = _row("presets", _args(), recorded_scale=False)
    assert rf._matches(old, rf._spec("presets", _args()))
    assert not rf._matches(old, rf._spec("presets", _args(extent=12.8, resolution=0.0125)))


def test_another_scale_or_sensor_grid_is_measured_again_in_its_own_file() -> None:
    fine = _args(extent=12.8, resolution=0.0125)
    assert rf._file("presets", fine.sun, fine.extent, fine.resolution) != rf._file(
        "presets", fine.sun
    )
    assert rf._file("presets", [20.0, 80.0]) == "presets@20-80.json"  # the names stored so far
    row = _row("presets", fine)
    assert rf._matches(row, rf._spec("presets", fine))
    assert not rf._matches(row, rf._spec("presets", _args()))
    assert not rf._matches(row, rf._spec("presets", _args(extent=12.8, resolution=0.0125,
                                                          sensor_grid="wide")))  # fmt: skip
    wide = rf.SENSOR_GRIDS["wide"]
    for k, v in rf.SENSOR_GRID.items():  # the wide grid holds every standard setting
        assert set(v) <= set(wide[k])


def test_the_report_lists_every_scale_and_band_of_its_sensor_grid(tmp_path: Path) -> None:
    geo = tmp_path / "geometries"
    geo.mkdir()
    default, fine = _args(), _args(extent=12.8, resolution=0.0125)
    rows = {
        "old": _row("presets", default, recorded_scale=False),
        "fine": _row("presets", fine),
        "band": _row("presets", _args(sun=[65.0, 80.0])),
        "wide": _row("presets", _args(sensor_grid="wide")),
        "other-seed": _row("presets", _args(seed=8)),
    }
    for k, r in rows.items():
        (geo / f"{k}.json").write_text(json.dumps(r))
    rf.report(tmp_path, default)
    listed = json.loads((tmp_path / "realism_frontier.json").read_text())["geometries"]
    got = sorted((g["extent_m"], tuple(g["sun_incidence_deg"])) for g in listed)
    assert got == [(12.8, (20.0, 80.0)), (51.2, (20.0, 80.0)), (51.2, (65.0, 80.0))]
    md = (tmp_path / "realism_frontier.md").read_text()
    assert "| 12.8 / 0.0125 | 0.012 (0.006-0.020) |" in md
    assert "| 51.2 / 0.05 |  |" in md  # the old row: no GSD recorded, left blank
    assert (tmp_path / "realism_frontier.png").stat().st_size > 0

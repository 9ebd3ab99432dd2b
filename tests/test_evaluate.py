"""The paper's evaluation, the shipped checkpoint and the perception CLI."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import mannwhitneyu

from hd_gym.cli import main
from hd_gym.dataset import Dataset, generate_dataset
from hd_gym.files import json_bytes
from perception import DEFAULT_CHECKPOINT, export_checkpoint, load_default, mc_predict, screen
from perception.bicnet import BICNet
from perception.evaluate import PAPER, _gsd_bins, evaluate, markdown_table, write_report
from perception.metrics import SafetyCounts, grid_ceiling
from perception.train import TrainConfig, load_checkpoint, train

SMALL = dict(size=64, extent_m=12.8, progress=False, renderer="raycast")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("eval_data")
    return generate_dataset(root / "sandpiper", site="sandpiper", frames=3, seed=3, **SMALL)


@pytest.fixture(scope="module")
def model() -> BICNet:
    torch.manual_seed(0)
    return BICNet().eval()


def test_pooled_metrics_equal_the_sum_of_per_frame_counts(data: Path, model: BICNet) -> None:
    threshold = 0.6
    ev = evaluate(model, data, threshold=threshold, samples=2, seed=5, progress=False)
    ds = Dataset(data)
    totals = {v: SafetyCounts() for v in ("without", "with", "with_noshadow")}
    for k, f in enumerate(ds):
        res = mc_predict(model, f.image, samples=2, seed=5 + k)  # the documented seeding
        pred, scr = screen(res.prob_safe, res.entropy, threshold)
        lab_ns = np.where(f.shadow, np.uint8(255), f.label)
        totals["without"] += SafetyCounts.from_arrays(res.prob_safe > 0.5, f.label)
        totals["with"] += SafetyCounts.from_arrays(pred, f.label, scr)
        totals["with_noshadow"] += SafetyCounts.from_arrays(pred, lab_ns, scr)
    for v, c in totals.items():
        m = c.metrics()
        for key in ("precision", "sensitivity", "accuracy", "miou", "screening_rate"):
            a, b = ev.pooled[v][key], float(m[key])
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b), (v, key)
    assert len(ev.per_image) == len(ds)
    assert {"gsd_m", "viewing_angle_deg", "visibility_ratio"} <= set(ev.per_image[0])
    # shadowed pixels leave the labelled set
    shadow_lab = sum(int(((f.label != 255) & f.shadow).sum()) for f in ds)
    assert ev.pooled["with"]["labelled"] - ev.pooled["with_noshadow"]["labelled"] == shadow_lab


def test_evaluation_is_seeded(data: Path, model: BICNet) -> None:
    a = evaluate(model, data, threshold=0.5, samples=2, seed=1, progress=False)
    b = evaluate(model, data, threshold=0.5, samples=2, seed=1, progress=False)
    c = evaluate(model, data, threshold=0.5, samples=2, seed=2, progress=False)
    assert a.pooled == b.pooled
    assert a.extra["ece"] != c.extra["ece"]
    # via JSON, where NaN equals NaN
    assert json.dumps([a.extra, a.by_gsd]) == json.dumps([b.extra, b.by_gsd])
    assert json.dumps([a.extra, a.by_gsd]) != json.dumps([c.extra, c.by_gsd])


def mw_auroc(score: np.ndarray, label: np.ndarray) -> float:
    """AUROC for the safe label from scipy's Mann-Whitney U (ties count 1/2)."""
    keep = label != 255
    s, y = score[keep].astype(np.float64), label[keep]
    pos, neg = s[y == 1], s[y == 0]
    if not pos.size or not neg.size:
        return math.nan
    return float(mannwhitneyu(pos, neg).statistic) / (pos.size * neg.size)


def area_bracket(score: np.ndarray, label: np.ndarray) -> tuple[float, float]:
    """The area under precision-coverage (mean over k of the safe fraction of the k top-scored
    pixels) with ties broken worst (unsafe first) and best (safe first)."""
    safe = (label == 1).astype(np.float64)
    out = []
    for tie in (safe, -safe):
        order = np.lexsort((tie, -score.astype(np.float64)))
        prec = np.cumsum(safe[order]) / np.arange(1, safe.size + 1)
        out.append(float(prec.mean()))
    return out[0], out[1]


def same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, abs=1e-9)


def test_segmentation_skill_against_independent_computations(data: Path, model: BICNet) -> None:
    ds = Dataset(data)
    size = sum(f.label.size for f in ds)  # a budget that samples every labelled pixel
    ev = evaluate(model, data, threshold=0.6, samples=2, seed=5, progress=False,
                  max_pixels_extra=size)  # fmt: skip
    per = []
    for k, f in enumerate(ds):
        prob = mc_predict(model, f.image, samples=2, seed=5 + k).prob_safe
        keep = f.label != 255
        ceil = {key: grid_ceiling(f.label, g)[keep] for key, g in (("1/8", 8), ("1/4", 4))}
        per.append((f.metadata["gsd_m"], prob[keep], f.label[keep], ceil))
        assert same(ev.per_image[k]["auroc"], mw_auroc(prob, f.label)), k
    p = np.concatenate([x[1] for x in per])
    y = np.concatenate([x[2] for x in per])
    assert ev.extra["pixels"] == p.size
    assert 0 < (y == 1).sum() < y.size  # both classes, so nothing below is NaN
    assert same(ev.extra["auroc"], mw_auroc(p, y))
    assert same(ev.extra["safe_prior"], float(np.mean(y == 1)))
    lo, hi = area_bracket(p, y)
    assert lo - 1e-9 <= ev.extra["precision_coverage_area"] <= hi + 1e-9
    assert set(ev.extra["ceiling"]) == {"1/8", "1/4"}
    for key, c in ev.extra["ceiling"].items():
        score = np.concatenate([x[3][key] for x in per])
        assert same(c["auroc"], mw_auroc(score, y)), key
        assert same(c["accuracy"], float(np.mean((score > 0.5) == (y == 1)))), key
        lo, hi = area_bracket(score, y)
        assert lo - 1e-9 <= c["precision_coverage_area"] <= hi + 1e-9, key
    # the finer grid can follow the labels better
    assert ev.extra["ceiling"]["1/4"]["auroc"] > ev.extra["ceiling"]["1/8"]["auroc"]
    # GSD bins: contiguous, covering every frame, each scored on its own frames' pixels
    rows = ev.by_gsd
    gsd = np.array([x[0] for x in per])
    assert 1 <= len(rows) <= 4
    assert rows[0]["gsd_lo"] == gsd.min() and rows[-1]["gsd_hi"] == gsd.max()
    assert all(a["gsd_hi"] == b["gsd_lo"] for a, b in zip(rows, rows[1:], strict=False))
    assert sum(r["frames"] for r in rows) == len(ds)
    assert sum(r["pixels"] for r in rows) == p.size
    for i, r in enumerate(rows):
        last = i == len(rows) - 1
        members = [
            x for x in per if r["gsd_lo"] <= x[0] < r["gsd_hi"] or (last and x[0] == r["gsd_hi"])
        ]
        assert r["frames"] == len(members)
        pb = np.concatenate([x[1] for x in members])
        yb = np.concatenate([x[2] for x in members])
        assert r["pixels"] == yb.size
        assert same(r["safe_prior"], float(np.mean(yb == 1)))
        assert same(r["accuracy"], float(np.mean((pb > 0.5) == (yb == 1))))
        assert same(r["auroc"], mw_auroc(pb, yb))
        for key, g in (("1/8", 8), ("1/4", 4)):
            cb = np.concatenate([x[3][key] for x in members])
            assert same(r[f"ceiling_1_{g}_auroc"], mw_auroc(cb, yb))
            assert same(r[f"ceiling_1_{g}_accuracy"], float(np.mean((cb > 0.5) == (yb == 1))))


def test_by_cause_splits_the_unsafe_pixels_by_their_roughness_only_label(
    data: Path, model: BICNet, tmp_path: Path
) -> None:
    """With every labelled pixel sampled, the split is the frames' two labels counted here:
    shares, mean P(safe) and Mann-Whitney AUROC of each unsafe cause against the safe pixels;
    the report prints it, and a roughness-only evaluation has no split."""
    ds = Dataset(data)
    size = sum(f.label.size for f in ds)
    ev = evaluate(model, data, threshold=0.6, samples=2, seed=5, progress=False,
                  max_pixels_extra=size)  # fmt: skip
    probs, causes, ceil4 = [], [], []
    for k, f in enumerate(ds):
        sr, ro = f.labels["slope_roughness"], f.labels["roughness_only"]
        keep = sr != 255
        assert np.all(ro[keep] != 255)  # the two modes label the same pixels
        prob = mc_predict(model, f.image, samples=2, seed=5 + k).prob_safe
        cause = np.where(sr == 1, "safe", np.where(ro == 0, "roughness", "slope_only"))
        probs.append(prob[keep])
        causes.append(cause[keep])
        ceil4.append(grid_ceiling(sr, 4)[keep])
    p, c, g4 = np.concatenate(probs), np.concatenate(causes), np.concatenate(ceil4)
    got = ev.extra["by_cause"]
    assert set(got) == {"safe", "roughness", "slope_only"}
    assert sum(v["share"] for v in got.values()) == pytest.approx(1.0)
    assert 0 < (c == "slope_only").sum() and 0 < (c == "roughness").sum()
    for key in ("safe", "roughness", "slope_only"):
        assert same(got[key]["share"], float(np.mean(c == key))), key
        assert same(got[key]["mean_p"], float(p[c == key].astype(np.float64).mean())), key
    for key in ("roughness", "slope_only"):
        sel = (c == "safe") | (c == key)
        assert same(got[key]["auroc"], mw_auroc(p[sel], (c[sel] == "safe").astype(np.uint8)))
        want = mw_auroc(g4[sel], (c[sel] == "safe").astype(np.uint8))
        assert got[key]["ceiling_1_4_auroc"] == pytest.approx(want, abs=1e-6), key
    md = write_report({"sandpiper/slope_roughness": ev}, tmp_path, name="x")["md"].read_text()
    assert "| sandpiper/slope_roughness | unsafe by slope alone | " in md
    assert f"{got['slope_only']['auroc']:.3f} |" in md
    ro = evaluate(model, data, threshold=0.6, samples=2, mode="roughness_only", progress=False)
    assert "by_cause" not in ro.extra


def test_gsd_bins_are_quantiles_of_the_frames() -> None:
    gsd = np.array([0.3, 0.1, math.nan, 0.2, 0.4, 0.5, 0.6, 0.7, 0.8])
    edges, idx = _gsd_bins(gsd, 4)
    # inverted-CDF quantiles 0, 1/4, 1/2, 3/4, 1 of the eight finite values
    np.testing.assert_array_equal(edges, [0.1, 0.2, 0.4, 0.6, 0.8])
    np.testing.assert_array_equal(idx, [1, 0, -1, 1, 2, 2, 3, 3, 3])
    edges, idx = _gsd_bins(np.array([0.2, 0.2, 0.2]), 4)
    np.testing.assert_array_equal(edges, [0.2, 0.2])
    np.testing.assert_array_equal(idx, [0, 0, 0])
    edges, idx = _gsd_bins(np.array([0.5, 0.1]), 4)  # few frames: fewer bins, none empty
    np.testing.assert_array_equal(edges, [0.1, 0.5])
    np.testing.assert_array_equal(idx, [0, 0])
    edges, idx = _gsd_bins(np.array([math.nan]), 4)
    assert edges.size == 0 and idx.tolist() == [-1]


def test_other_label_mode_and_report_files(data: Path, model: BICNet, tmp_path: Path) -> None:
    sr = evaluate(model, data, threshold=0.5, samples=2, progress=False)
    ro = evaluate(model, data, threshold=0.5, samples=2, mode="roughness_only", progress=False)
    assert ro.mode == "roughness_only"
    assert sr.pooled["without"]["labelled"] == ro.pooled["without"]["labelled"]
    assert sr.pooled["without"]["true_safe"] != ro.pooled["without"]["true_safe"] or (
        sr.pooled["without"]["false_safe"] != ro.pooled["without"]["false_safe"]
    )
    paths = write_report({"sandpiper/slope_roughness": sr}, tmp_path, name="exp")
    payload = json.loads(paths["json"].read_text())
    assert payload["paper"]["sandpiper/slope_roughness"]["with"]["precision"] == 76.98
    res = payload["results"]["sandpiper/slope_roughness"]
    assert res["by_gsd"] == json.loads(json.dumps(sr.by_gsd)) and res["by_gsd"]
    assert res["extra"]["ceiling"]["1/8"]["auroc"] == sr.extra["ceiling"]["1/8"]["auroc"]
    assert {"auroc", "precision_coverage_area", "safe_prior"} <= set(res["extra"])
    assert "auroc" in res["per_image"][0]
    md = paths["md"].read_text()
    assert "76.98 (77.67)" in md and "bennu-hd" in md
    assert "## Segmentation skill" in md
    assert f"| MC-mean P(safe) | {sr.extra['auroc']:.3f} |" in md
    assert f"| ceiling, 1/4 grid | {sr.extra['ceiling']['1/4']['auroc']:.3f} |" in md
    assert f"{sr.by_gsd[0]['gsd_lo']:.4f}-{sr.by_gsd[0]['gsd_hi']:.4f}" in md
    assert "sandpiper_slope_roughness_precision_coverage.png" in md
    for key in ("per_image/sandpiper/slope_roughness", "examples/sandpiper/slope_roughness",
                "precision_coverage/sandpiper/slope_roughness"):  # fmt: skip
        assert paths[key].stat().st_size > 1000
    assert paths["precision_coverage/sandpiper/slope_roughness"].stat().st_size < 100_000


def test_markdown_table_puts_shadow_ignored_figures_in_parentheses(
    data: Path, model: BICNet
) -> None:
    ev = evaluate(model, data, threshold=math.log(2), samples=2, progress=False)
    table = markdown_table({"tag/nko": ev})
    ours = ev.pooled["with"]
    ns = ev.pooled["with_noshadow"]
    assert f"{100 * ours['precision']:.2f} ({100 * ns['precision']:.2f})" in table
    assert f"{PAPER['tag/nko']['with']['precision']:.2f}" in table


def test_bad_inputs_are_named(data: Path, model: BICNet, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        evaluate(model, tmp_path / "nope", threshold=0.5)
    with pytest.raises(ValueError, match="threshold"):
        evaluate(model, data, threshold=2.0)
    bare = tmp_path / "unlabelled"
    shutil.copytree(data, bare)
    for p in bare.glob("frames/*_label*.png"):
        p.unlink()
    with pytest.raises(ValueError, match="no labels"):
        evaluate(model, bare, threshold=0.5)
    with pytest.raises(ValueError, match="hazard mode"):
        evaluate(model, data, threshold=0.5, mode="slopes")


def test_shipped_checkpoint_loads_without_download() -> None:
    assert DEFAULT_CHECKPOINT.is_file()
    assert DEFAULT_CHECKPOINT.stat().st_size < 40e6
    model, meta = load_default()
    assert isinstance(model, BICNet) and not model.training
    assert 0.0 < meta["entropy_threshold"] < math.log(2)
    assert meta["provenance"]
    assert all(p.dtype == torch.float32 for p in model.parameters())


def test_export_keeps_predictions_and_rejects_unfinished(data: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(train_dirs=(str(data),), val_dirs=(str(data),), epochs=1, batch_size=2,
                      crop_size=32, mc_samples=2, threshold_images=2)  # fmt: skip
    run = tmp_path / "run"
    train(cfg, run, progress=False, stop_after=None)
    out = export_checkpoint(run / "last.pt", tmp_path / "ship.pt", provenance="test run")
    assert out.stat().st_size < (run / "last.pt").stat().st_size / 2
    full, _ = load_checkpoint(run / "last.pt")
    slim, meta = load_checkpoint(out)
    assert meta["provenance"] == "test run"
    img = Dataset(data)[0].image
    a = mc_predict(full, img, samples=2, seed=0).prob_safe
    b = mc_predict(slim, img, samples=2, seed=0).prob_safe
    assert np.abs(a - b).max() < 2e-2  # float16 weights
    ck = torch.load(run / "last.pt", weights_only=True)
    ck["entropy_threshold"] = None
    torch.save(ck, tmp_path / "unfinished.pt")
    with pytest.raises(ValueError, match="entropy threshold"):
        export_checkpoint(tmp_path / "unfinished.pt", tmp_path / "x.pt", provenance="x")


def test_label_mode_trains_on_the_other_labels(data: Path, tmp_path: Path) -> None:
    base = dict(train_dirs=(str(data),), val_dirs=(str(data),), epochs=1, batch_size=2,
                crop_size=32, mc_samples=2, threshold_images=2)  # fmt: skip
    train(TrainConfig(**base), tmp_path / "a", progress=False)
    train(TrainConfig(**base, label_mode="roughness_only"), tmp_path / "b", progress=False)
    _, ma = load_checkpoint(tmp_path / "a" / "last.pt")
    _, mb = load_checkpoint(tmp_path / "b" / "last.pt")
    assert ma["history"][0]["train_loss"] != mb["history"][0]["train_loss"]
    with pytest.raises(ValueError, match="label_mode"):
        TrainConfig(**base, label_mode="bumpy")


def test_cli_evaluate_writes_report(data: Path, tmp_path: Path, capsys) -> None:
    assert main(["evaluate", "--data", str(data), "--out", str(tmp_path), "--samples", "2"]) == 0
    out = capsys.readouterr().out
    assert "with uncertainty: precision" in out
    assert (tmp_path / f"{data.name}.md").is_file()
    assert main(["evaluate", "--data", str(tmp_path / "none"), "--out", str(tmp_path)]) != 0


def _ship_one_epoch_run(data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Train one epoch on ``data``, ship it as the default checkpoint of
    ``perception.experiments`` (with an empty regime) and return it with its run spec."""
    import perception.experiments as ex

    cfg = TrainConfig(train_dirs=(str(data),), val_dirs=(str(data),), epochs=1, batch_size=2,
                      crop_size=32, mc_samples=2, threshold_images=2)  # fmt: skip
    train(cfg, tmp_path / "run", progress=False)
    shipped = export_checkpoint(tmp_path / "run" / "last.pt", tmp_path / "ship.pt",
                                provenance="test")  # fmt: skip
    monkeypatch.setattr(ex, "DEFAULT_CHECKPOINT", shipped)
    monkeypatch.setattr(ex, "REGIME", {})
    return shipped, ex.RunSpec("s", ("sandpiper",), ("sandpiper",), epochs=1)


def test_experiments_reuse_the_shipped_run_only_on_identical_data(
    data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import perception.experiments as ex

    shipped, spec = _ship_one_epoch_run(data, tmp_path, monkeypatch)
    runs = tmp_path / "runs"
    assert ex.trained_checkpoint(spec, data.parent, runs, progress=False) == shipped
    assert not (runs / "s").exists()  # nothing trained
    # another label mode, another epoch count or an edited manifest: not the same run
    assert not ex._is_shipped_run(ex.RunSpec("s", ("sandpiper",), ("sandpiper",), "roughness_only",
                                             epochs=1), data.parent, 1, 0)  # fmt: skip
    assert not ex._is_shipped_run(spec, data.parent, 2, 0)
    copy = tmp_path / "copy" / "sandpiper"
    shutil.copytree(data, copy)
    (copy / "manifest.json").write_text((copy / "manifest.json").read_text() + "\n")
    assert not ex._is_shipped_run(spec, copy.parent, 1, 0)


def test_experiments_refuse_a_run_directory_of_another_regime(
    data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A finished run of the paper's topology is not taken for a run of the hires regime."""
    import perception.experiments as ex

    _, spec = _ship_one_epoch_run(data, tmp_path, monkeypatch)
    runs = tmp_path / "runs"
    shutil.copytree(tmp_path / "run", runs / "s")  # trained with head="official"
    assert ex.trained_checkpoint(spec, data.parent, runs, progress=False) == runs / "s" / "best.pt"
    monkeypatch.setattr(ex, "REGIME", {"head": "hires"})
    with pytest.raises(ValueError, match="head='official' \\(want 'hires'\\)"):
        ex.trained_checkpoint(spec, data.parent, runs, progress=False)
    assert not ex._is_shipped_run(spec, data.parent, 1, 0)


def test_the_shipped_run_is_recognised_from_a_manifest_written_before_looks(
    data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A checkpoint that recorded a manifest from before ``look``/``render_version`` and the
    sun range were written still matches today's manifest of the same frames, and only that."""
    import perception.experiments as ex

    old = tmp_path / "old" / "sandpiper"
    shutil.copytree(data, old)
    manifest = json.loads((old / "manifest.json").read_text())
    assert manifest["look"] == "legacy" and manifest["render_version"] == "render-2"
    for entry in (manifest, manifest["generator"]):  # the manifest as it was written then
        del entry["look"]
    del manifest["render_version"], manifest["generator"]["sun_incidence_deg"]
    (old / "manifest.json").write_bytes(json_bytes(manifest))
    _, spec = _ship_one_epoch_run(old, tmp_path, monkeypatch)
    assert ex._is_shipped_run(spec, data.parent, 1, 0)  # today's manifest of those frames
    other = tmp_path / "other" / "sandpiper"
    shutil.copytree(data, other)
    changed = json.loads((other / "manifest.json").read_text())
    changed["generator"]["sun_incidence_deg"] = [20.0, 80.0]  # frames drawn otherwise
    (other / "manifest.json").write_bytes(json_bytes(changed))
    assert not ex._is_shipped_run(spec, other.parent, 1, 0)


def test_cli_evaluate_overrides_the_inference_and_the_report_says_so(
    data: Path, tmp_path: Path
) -> None:
    import json

    from perception.default import load_default

    args = ["evaluate", "--data", str(data), "--samples", "4", "--views", "2", "--shifts", "2"]
    assert main([*args, "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / f"{data.name}.json").read_text())
    (row,) = doc["results"].values()
    assert (row["views"], row["shifts"]) == (2, 2)
    assert "over 2 views x 2 grid phases" in (tmp_path / f"{data.name}.md").read_text()
    # the same as evaluating the checkpoint with those settings; its threshold is kept
    model, meta = load_default()
    model.views, model.shifts = 2, 2
    ev = evaluate(model, data, threshold=meta["entropy_threshold"], samples=4, progress=False)
    assert ev.extra["auroc"] == row["extra"]["auroc"]
    assert row["entropy_threshold"] == meta["entropy_threshold"]

"""Fit the target scorer of ``agents.fitted`` to the truth's expected safety, and measure it.

``fit``: views of the train store (lcb with random moves before the last decision, every
action labelled with its expected safety under the dispersion), the epoch chosen on views of
the validation store by the mean expected safety of the chosen cells; curves, log and the
scorer written to ``--out`` with its provenance (none is shipped: docs/agents.md). Fly it
with ``bennu-hd benchmark --agents fitted:PATH,...``.

``crossfit``: a reference, not an agent of the protocol. The test store's scenes are split
in two folds; a scorer fitted on one fold's views (its epoch chosen on a third of that
fold's scenes) flies the other fold's scenes, and the two are flown together against the
heuristics on every test scene. It measures what a selector could gain if it had learnt
the test site's own perception errors: an upper reference for any policy trained elsewhere.

    python scripts/fit_selector.py fit --train-dir runs/bench/train \
        --val-dir runs/bench/validation --out runs/fitted
    python scripts/fit_selector.py crossfit --test-dir runs/bench/test --out runs/fitted_crossfit
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import subprocess
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from agents.benchmark import markdown, run_benchmark, scene_list, write_json
from agents.fitted import (
    FitLog,
    FittedSelector,
    ViewSet,
    collect_views,
    fit_scorer,
    load_scorer,
    save_scorer,
)
from agents.registry import make_bennu_env
from hd_gym.files import write_atomic
from hd_gym.protocol import get_split

HEURISTICS = ("greedy", "greedy-uncertainty", "greedy-mean", "expected-safety", "lcb")


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None


def _manifest(store: Path) -> dict[str, Any]:
    raw = (store / "manifest.json").read_bytes()
    m = json.loads(raw)
    return {"path": str(store), "arguments": m.get("arguments"),
            "scene_count": m.get("scene_count"),
            "checkpoint_sha256": m.get("config", {}).get("checkpoint_sha256"),
            "manifest_sha256": hashlib.sha256(raw).hexdigest()}  # fmt: skip


def _env(store: Path, split: str) -> Any:
    return make_bennu_env(source="replay", replay_dir=str(store),
                          sites=tuple(get_split(split).sites))  # fmt: skip


def views_of(store: Path, split: str, cache: Path, *, episodes: int, seed: int,
             rows: list[dict] | None = None) -> ViewSet:  # fmt: skip
    """Views of ``store`` (cached at ``cache``; rebuilt when its settings differ)."""
    env = _env(store, split)
    try:
        rows = rows if rows is not None else scene_list(env, get_split(split), None)
        want = {"episodes": episodes, "seed": seed, "scenes": len(rows),
                "store": str(store)}  # fmt: skip
        if cache.is_file():
            v = ViewSet.load(cache)
            if {k: v.meta.get(k) for k in want} == want:
                return v
        v = collect_views(env, rows, episodes=episodes, seed=seed)
        v.meta.update(want)
        v.save(cache)
        return v
    finally:
        env.close()


def write_log(log: FitLog, out: Path) -> None:
    """``fit_log.csv`` and ``fit_curves.png`` (KL divergence and validation chosen value)."""
    from perception.curves import _encode, _line_panel, _Series

    keys = list(log.epochs[0])
    with open(out / "fit_log.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(log.epochs)
    ep = np.array([r["epoch"] for r in log.epochs], float)

    def col(k: str) -> np.ndarray:
        return np.array([r[k] for r in log.epochs], float)

    blue, orange, grey = (31, 119, 180), (255, 127, 14), (90, 90, 90)
    img = np.full((340, 980, 3), 255, np.uint8)
    _line_panel(img, (0, 0, 490, 340), [_Series(ep, col("train_loss"), blue),
                                         _Series(ep, col("val_loss"), orange, dashed=True)],
                title="KL to the expected safety: training, validation (dashed)",
                xlabel="epoch (0: unfitted = lcb)", ylabel="KL")  # fmt: skip
    best = int(np.argmax(np.where(np.isfinite(col("val_value_last")), col("val_value_last"),
                                  -np.inf)))  # fmt: skip
    _line_panel(img, (490, 0, 490, 340), [_Series(ep, col("val_value_last"), blue, dot=best),
                                           _Series(ep, col("val_value_all"), grey, dashed=True)],
                title="validation: expected safety of the chosen cell",
                xlabel="epoch (dot: chosen)", ylabel="last; every decision (dashed)")  # fmt: skip
    write_atomic(out / "fit_curves.png", _encode(img, out / "fit_curves.png"))


def cmd_fit(args: argparse.Namespace) -> None:
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train = views_of(args.train_dir, "train", args.out / "train_views.npz",
                     episodes=args.episodes, seed=args.seed)  # fmt: skip
    val = views_of(args.val_dir, "validation", args.out / "val_views.npz",
                   episodes=args.episodes, seed=args.seed + 1)  # fmt: skip
    t1 = time.perf_counter()
    net, log = fit_scorer(train, val, epochs=args.epochs, lr=args.lr, width=args.width,
                          seed=args.seed, batch=args.batch)  # fmt: skip
    t2 = time.perf_counter()
    write_log(log, args.out)
    prov = {"made_by": "scripts/fit_selector.py fit", "git_commit": _git_commit(),
            "date": time.strftime("%Y-%m-%d"),
            "fit": {"epochs": args.epochs, "lr": args.lr, "width": args.width,
                    "batch": args.batch, "seed": args.seed, "episodes": args.episodes,
                    "best_epoch": log.best_epoch, "best_val_value_last": log.best_value,
                    "lcb_val_value_last": log.epochs[0]["val_value_last"],
                    "train_views": len(train), "val_views": len(val),
                    "collect_s": round(t1 - t0, 1), "fit_s": round(t2 - t1, 1)},
            "train_store": _manifest(args.train_dir),
            "validation_store": _manifest(args.val_dir),
            "chosen_on": "the epoch of highest mean expected safety of the last decision's "
                         "chosen cell on the validation views"}  # fmt: skip
    save_scorer(net, args.out / "scorer.pt", prov)
    write_atomic(args.out / "provenance.json", (json.dumps(prov, indent=2) + "\n").encode())
    print(json.dumps(prov["fit"], indent=2))


class CrossFitSelector(FittedSelector):
    """One fitted scorer per fold; each scene is scored by the scorer of the other fold."""

    def __init__(self, nets: dict[int, Any], fold_of: dict[int, int], **kw: Any) -> None:
        super().__init__(nets[0], **kw)
        self.nets, self.fold_of = nets, fold_of
        self.name = "fitted-crossfit"

    def scores(self, obs, index: int = 0):  # noqa: ANN001 - the Selector signature
        seed = int(self.env.unwrapped.episode.scene_seed)
        self.net = self.nets[1 - self.fold_of[seed]]
        return super().scores(obs, index)


def cmd_crossfit(args: argparse.Namespace) -> None:
    args.out.mkdir(parents=True, exist_ok=True)
    env = _env(args.test_dir, "test")
    try:
        rows = scene_list(env, get_split("test"), None)
    finally:
        env.close()
    fold_of = {int(r["scene_seed"]): i % 2 for i, r in enumerate(rows)}
    nets, logs = {}, {}
    for fold in (0, 1):
        mine = [r for i, r in enumerate(rows) if i % 2 == fold]
        inner = [r for i, r in enumerate(mine) if i % 3 == 2]  # a third chooses the epoch
        fit_rows = [r for i, r in enumerate(mine) if i % 3 != 2]
        # episode seeds far from the benchmark's (0 .. scenes * episodes)
        tr = views_of(args.test_dir, "test", args.out / f"fold{fold}_fit.npz",
                      episodes=args.episodes, seed=100_000 + fold, rows=fit_rows)  # fmt: skip
        va = views_of(args.test_dir, "test", args.out / f"fold{fold}_choose.npz",
                      episodes=args.episodes, seed=200_000 + fold, rows=inner)  # fmt: skip
        sub = args.out / f"fold{fold}"
        sub.mkdir(exist_ok=True)
        done = sub / "scorer.pt"
        if done.is_file() and (sub / "fit_log.json").is_file():  # resume: fitted already
            nets[fold] = load_scorer(done)[0]
            logs[fold] = FitLog(**json.loads((sub / "fit_log.json").read_text()))
            continue
        nets[fold], logs[fold] = fit_scorer(tr, va, epochs=args.epochs, lr=args.lr,
                                            width=args.width, seed=args.seed,
                                            batch=args.batch)  # fmt: skip
        save_scorer(nets[fold], done, {"fold": fold, "fitted_on": "test scenes"})
        write_atomic(sub / "fit_log.json", json.dumps(asdict(logs[fold])).encode())
        write_log(logs[fold], sub)
    agents: dict[str, Any] = {"fitted-crossfit": CrossFitSelector(nets, fold_of)}
    from agents.registry import make_agent

    for name in (*HEURISTICS, "oracle"):
        agents[name] = make_agent(name)
    res = run_benchmark(agents, split="test", episodes_per_scene=args.episodes_per_scene,
                        env_kwargs={"source": "replay", "replay_dir": str(args.test_dir)},
                        reference=args.reference, examples=0)  # fmt: skip
    write_json(res, args.out / "crossfit.json")
    text = markdown(res)
    summary = {f: {"best_epoch": logs[f].best_epoch, "best_value": logs[f].best_value,
                   "lcb_value": logs[f].epochs[0]["val_value_last"]} for f in (0, 1)}  # fmt: skip
    ev = evidence(res)
    write_atomic(args.out / "crossfit.md", (text + "\n" + ev + "\n```\n"
                                            + json.dumps(summary, indent=2)
                                            + "\n```\n").encode())  # fmt: skip
    print(ev)
    print(text)
    print(json.dumps(summary, indent=2))


def evidence(res: Any, agent: str = "fitted-crossfit") -> str:
    """Per-scene evidence of where the landings are lost: Markdown.

    The best heuristic is the one of highest test rate (the issue's reference). For it: how
    its unsafe landings split (the target called safe by the screened prediction, the target
    truly safe but the dispersed touchdown not), how many scenes the oracle gains on and
    whether ``agent`` recovers them.
    """
    from agents import stats

    recs = res.records
    rate = {n: float(np.mean([r["landed_safe"] for r in recs[n]])) for n in recs}
    best = max((n for n in HEURISTICS if n in recs), key=lambda n: rate[n])
    scenes = [r["scene"] for r in recs[best]]
    names = sorted(set(scenes))

    def per_scene(name: str) -> np.ndarray:
        y = np.array([r["landed_safe"] for r in recs[name]], float)
        return np.array([y[[s == n for s in scenes]].mean() for n in names])

    h, o = per_scene(best), per_scene("oracle")
    lines = [f"Best heuristic on these episodes: `{best}` ({100 * rate[best]:.1f} %); oracle "
             f"{100 * rate['oracle']:.1f} %; {len(names)} scenes x {res.episodes_per_scene}.",
             "", "| agent | safe % | minus best heuristic (pp, paired scene bootstrap) | "
             "scenes better / worse |", "|---|---:|---|---:|"]  # fmt: skip
    yb = np.array([r["landed_safe"] for r in recs[best]], float)
    for n in recs:
        y = np.array([r["landed_safe"] for r in recs[n]], float)
        iv = stats.paired_difference(scenes, y, yb)
        ps = per_scene(n)
        lines.append(f"| `{n}` | {100 * rate[n]:.1f} | {100 * iv.estimate:+.1f} "
                     f"[{100 * iv.lo:+.1f}, {100 * iv.hi:+.1f}] | "
                     f"{np.mean(ps > h):.2f} / {np.mean(ps < h):.2f} |")  # fmt: skip
    fails = [r for r in recs[best] if not r["landed_safe"]]
    called = sum(bool(r.get("called_safe")) for r in fails)
    nav = sum(bool(r.get("nav_loss")) for r in fails)
    lines += ["", f"`{best}`'s {len(fails)} unsafe landings: {called} "
              f"({100 * called / max(len(fails), 1):.0f} %) on a target the screened "
              f"prediction called safe, {nav} ({100 * nav / max(len(fails), 1):.0f} %) on a "
              "truly safe target whose dispersed touchdown was not.",
              f"Scenes where the oracle lands more often than `{best}`: "
              f"{int(np.sum(o > h))} of {len(names)}; the same or fewer: "
              f"{int(np.sum(o <= h))}. `{best}` lands every episode in {int(np.sum(h == 1))} "
              f"scenes and none in {int(np.sum(h == 0))}."]  # fmt: skip
    if agent in recs:
        a = per_scene(agent)
        gap = o > h
        share = float(np.sum((a - h)[gap])) / max(float(np.sum((o - h)[gap])), 1e-9)
        rest = float(np.mean((a - h)[~gap])) if (~gap).any() else 0.0
        lines.append(f"In the {int(gap.sum())} scenes the oracle gains on, `{agent}` "
                     f"recovers {100 * share:.0f} % of the oracle's margin (mean "
                     f"{100 * float(np.mean((a - h)[gap])):+.1f} pp a scene against the "
                     f"oracle's {100 * float(np.mean((o - h)[gap])):+.1f}), and in the other "
                     f"{int((~gap).sum())} it moves {100 * rest:+.1f} pp a scene.")  # fmt: skip
    return "\n".join(lines) + "\n"


def cmd_evidence(args: argparse.Namespace) -> None:
    from agents.benchmark import load_json

    text = evidence(load_json(args.json), args.agent)
    if args.md:
        write_atomic(args.md, text.encode())
    print(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("evidence")
    p.add_argument("--json", type=Path, required=True, help="a crossfit.json or benchmark JSON")
    p.add_argument("--agent", default="fitted-crossfit")
    p.add_argument("--md", type=Path, default=None)
    for name in ("fit", "crossfit"):
        p = sub.add_parser(name)
        p.add_argument("--out", type=Path, required=True)
        p.add_argument("--episodes", type=int, default=8, help="episodes a scene for views")
        p.add_argument("--epochs", type=int, default=20)
        p.add_argument("--lr", type=float, default=1e-3)
        p.add_argument("--width", type=int, default=16)
        p.add_argument("--batch", type=int, default=64)
        p.add_argument("--seed", type=int, default=0)
        if name == "fit":
            p.add_argument("--train-dir", type=Path, required=True)
            p.add_argument("--val-dir", type=Path, required=True)
        else:
            p.add_argument("--test-dir", type=Path, required=True)
            p.add_argument("--episodes-per-scene", type=int, default=5)
            p.add_argument("--reference", default="greedy-uncertainty")
    args = ap.parse_args()
    {"fit": cmd_fit, "crossfit": cmd_crossfit, "evidence": cmd_evidence}[args.cmd](args)


if __name__ == "__main__":
    main()

"""Train MaskablePPO target-selection policies against the number of training scenes.

    python scripts/policy_curve.py --train-dir runs/bench/train --val-dir runs/bench/validation \
        --out runs/policy_curve --docs docs/results/policy_curve --ship

Every variant trains on the train split's replay store (Nightingale + Kingfisher), limited to
its first ``N / 2`` scenes a site (``replay_scenes``), keeps the checkpoint that
``MaskableEvalCallback`` scores best on the validation store (Osprey), and that checkpoint is
then flown on every validation scene (``--val-episodes`` each) beside the heuristics of
``HEURISTICS`` on the same episodes: the validation safe-landing rate, its scene-bootstrap
interval and the paired difference against the best of them. ``--only`` runs a subset.
The test split is never touched. A variant whose run directory already has
``train_result.json`` is not retrained, so an interrupted run resumes with the variants it
lacks (a variant itself restarts).

``--ship`` copies the variant with the highest validation safe-landing rate to
``agents/weights/maskable-ppo_default.zip`` with its provenance beside it (``.json``: the
variant, the training config, the stores' manifests, the BICNet checkpoint hash, the
validation figures). Writes ``DOCS.md``, ``DOCS.json`` and ``DOCS.png`` (the curve).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.benchmark import run_benchmark
from agents.registry import AGENT_NAMES, WEIGHTS_DIR, make_agent
from agents.train import train_policy
from hd_gym.cliutil import env_kv
from hd_gym.files import write_atomic

# every selector of the registry that reads BICNet's maps (not the baselines, not the oracle)
HEURISTICS = tuple(a for a in AGENT_NAMES if a not in ("random", "nadir", "oracle"))
# a residual that stays near its prior: smaller steps and no entropy bonus, which would
# otherwise flatten the prior's peaked distribution
SLOW = {"learning_rate": 1e-4, "ent_coef": 0.0}


def variants(counts: list[int], extras: bool, long_steps: int = 0,
             extras_at: list[int] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """The runs: the plain cell scorer at each scene count; at the largest (or at each of
    ``extras_at``), the options; the plain scorer for ``long_steps`` steps at the largest."""
    out = [{"name": f"cells-n{n}", "scenes": n} for n in counts]
    if long_steps:
        n = max(counts)
        out.append({"name": f"cells-n{n}-{long_steps // 1000}k", "scenes": n,
                    "steps": long_steps})  # fmt: skip
    for n in (extras_at or [max(counts)]) if extras else []:
        out += [
            {"name": f"film-n{n}", "scenes": n, "state_conditioning": True},
            {"name": f"film-expected-n{n}", "scenes": n, "state_conditioning": True,
             "reward_mode": "expected"},
            {"name": f"film-warm-n{n}", "scenes": n, "state_conditioning": True,
             "warm_start": "expected-safety"},
            {"name": f"cells-sepvf-n{n}", "scenes": n, "separate_value": True},
            {"name": f"cells-warm-gm-n{n}", "scenes": n, "warm_start": "greedy-mean"},
            # residual policies: a heuristic's scores in the logits, a learnt correction
            {"name": f"prior-gm-n{n}", "scenes": n, "prior": "greedy-mean"},
            {"name": f"prior-gm-warm-n{n}", "scenes": n, "prior": "greedy-mean",
             "warm_start": "greedy-mean"},
            {"name": f"prior-es-n{n}", "scenes": n, "prior": "expected-safety"},
            {"name": f"prior-gm-shift-n{n}", "scenes": n, "prior": "greedy-mean",
             "perception_shift": [0.5, 1.0]},
            {"name": f"cells-warm-gm-shift-n{n}", "scenes": n, "warm_start": "greedy-mean",
             "perception_shift": [0.5, 1.0]},
            {"name": f"prior-gm-warm-slow-n{n}", "scenes": n, "prior": "greedy-mean",
             "warm_start": "greedy-mean", "algo_kwargs": SLOW},
            # the same on lcb, the best heuristic on validation with the default checkpoint
            {"name": f"cells-warm-lcb-n{n}", "scenes": n, "warm_start": "lcb"},
            {"name": f"prior-lcb-warm-slow-n{n}", "scenes": n, "prior": "lcb",
             "warm_start": "lcb", "algo_kwargs": SLOW},
            # the same with the residual bounded (B logits at the prior's gain of 20): it can
            # re-rank lcb's near-ties (cells within 2 B / 20 of its best) and nothing else
            *({"name": f"prior-lcb-bound{b:g}-warm-slow-n{n}", "scenes": n, "prior": "lcb",
               "residual_bound": b, "warm_start": "lcb", "algo_kwargs": SLOW}
              for b in (0.5, 2.0)),
        ]  # fmt: skip
    return out


def _manifest(store: Path) -> dict[str, Any]:
    m = json.loads((store / "manifest.json").read_text())
    return {"format": m.get("format"), "arguments": m.get("arguments"),
            "scene_count": m.get("scene_count"),
            "checkpoint_sha256": m.get("config", {}).get("checkpoint_sha256")}  # fmt: skip


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None


def train(v: dict[str, Any], args: argparse.Namespace) -> Path:
    """Train variant ``v`` (unless done); the path of its validation-chosen model."""
    run = args.out / v["name"]
    done = run / "train_result.json"
    if not done.exists():
        if run.exists():
            shutil.rmtree(run)  # a variant interrupted mid-way restarts
        train_kw = {**args.env_kw, "source": "replay", "replay_dir": str(args.train_dir),
                    "replay_scenes": max(1, v["scenes"] // 2),
                    "reward_mode": v.get("reward_mode", "touchdown")}  # fmt: skip
        eval_kw = {**args.env_kw, "source": "replay", "replay_dir": str(args.val_dir),
                   "sites": ("osprey",)}  # fmt: skip
        train_policy(
            "maskable-ppo",
            steps=int(v.get("steps", args.steps)),
            envs=args.envs,
            out=run,
            seed=args.seed,
            env_kwargs=train_kw,
            eval_env_kwargs=eval_kw,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            checkpoint_freq=0,
            warm_start=v.get("warm_start"),
            extractor_kwargs={"state_conditioning": True} if v.get("state_conditioning") else None,
            separate_value=bool(v.get("separate_value", False)),
            prior=v.get("prior"),
            residual_bound=v.get("residual_bound"),
            perception_shift=v.get("perception_shift"),
            algo_kwargs=v.get("algo_kwargs"),
            progress=not args.no_progress,
        )
    res = json.loads(done.read_text())
    return Path(res["best_model"] or res["final_model"])


def validate(models: dict[str, Path], args: argparse.Namespace) -> Any:
    """Every model and the heuristics on the same validation episodes."""
    agents: dict[str, Any] = {h: make_agent(h) for h in HEURISTICS}
    for name, path in models.items():
        agents[name] = make_agent(f"maskable-ppo:{path}")
    return run_benchmark(agents, split="validation", episodes_per_scene=args.val_episodes,
                         env_kwargs={**args.env_kw, "source": "replay",
                                     "replay_dir": str(args.val_dir)},
                         reference="greedy", examples=0,
                         progress=not args.no_progress)  # fmt: skip


def paired_vs(res: Any, a: str, b: str, reps: int = 10_000, seed: int = 0) -> dict[str, float]:
    """Paired difference a - b (safe landings) with a scene-bootstrap 95 % interval."""
    from agents.stats import paired_difference

    ra, rb = res.records[a], res.records[b]
    assert [r["seed"] for r in ra] == [r["seed"] for r in rb]
    scenes = [r["scene"] for r in ra]
    x = np.array([r["landed_safe"] for r in ra], float)
    y = np.array([r["landed_safe"] for r in rb], float)
    pd = paired_difference(scenes, x, y, n_boot=reps, seed=seed)
    return {"diff": pd.estimate, "ci95": [pd.lo, pd.hi]}


def write_reports(rows: list[dict[str, Any]], heur: dict[str, dict], docs: Path) -> None:
    best_h = max(heur, key=lambda h: heur[h]["safe_rate"])
    lines = [
        "# Learned target selection against the number of training scenes (validation)",
        "",
        "MaskablePPO, cell-scoring policy; trained on the first N / 2 scenes of each training "
        "site (Nightingale, Kingfisher), the checkpoint chosen by the evaluation callback on "
        "Osprey, then every model flown on every validation scene beside the heuristics on the "
        "same episodes. Intervals: 95 %, bootstrap over scenes. The test site is not used.",
        "",
        f"| run | training scenes | PPO steps | validation safe landing % | 95% CI "
        f"| minus {best_h} (pp) | 95% CI (paired) | train minutes |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for h, s in heur.items():
        lo, hi = s["ci95"]
        lines.append(f"| {h} | | | {100 * s['safe_rate']:.1f} | {100 * lo:.1f}-{100 * hi:.1f} "
                     "| | | |")  # fmt: skip
    for r in rows:
        lo, hi = r["ci95"]
        d = r["vs_best_heuristic"]
        lines.append(f"| {r['name']} | {r['scenes']} | {r['steps']:,} | "
                     f"{100 * r['safe_rate']:.1f} | "
                     f"{100 * lo:.1f}-{100 * hi:.1f} | {100 * d['diff']:+.1f} | "
                     f"{100 * d['ci95'][0]:+.1f} to {100 * d['ci95'][1]:+.1f} | "
                     f"{r['train_minutes']:.1f} |")  # fmt: skip
    docs.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(docs.with_suffix(".md"), ("\n".join(lines) + "\n").encode())
    write_atomic(docs.with_suffix(".json"), json.dumps({"runs": rows, "heuristics": heur},
                                                      indent=2).encode())  # fmt: skip
    from agents.stats import Interval, forest_plot

    order = sorted(rows, key=lambda r: (r["scenes"], r["name"]))
    forest_plot([(f"{r['name']} ({r['scenes']} scenes)",
                  Interval(r["vs_best_heuristic"]["diff"], *r["vs_best_heuristic"]["ci95"]))
                 for r in order], docs.with_suffix(".png"),
                title=f"validation (Osprey): policy minus {best_h}, by scenes")  # fmt: skip


def ship(row: dict[str, Any], model: Path, args: argparse.Namespace) -> Path:
    """Copy ``model`` to the package with its provenance."""
    WEIGHTS_DIR.mkdir(parents=True, exist_ok=True)
    dest = WEIGHTS_DIR / "maskable-ppo_default.zip"
    if dest.is_file() and dest.read_bytes() == model.read_bytes():
        return dest  # already shipped: its provenance names the commit that trained it
    write_atomic(dest, model.read_bytes())
    run = args.out / row["name"]
    prov = {
        "made_by": "scripts/policy_curve.py --ship",
        "git_commit": _git_commit(),
        "date": time.strftime("%Y-%m-%d"),
        "variant": row,
        "train_config": json.loads((run / "train_config.json").read_text()),
        "train_store": _manifest(args.train_dir),
        "validation_store": _manifest(args.val_dir),
        "chosen_on": "the highest validation (Osprey) safe-landing rate of the runs in "
        f"{args.docs.with_suffix('.md')}",
    }
    write_atomic(dest.with_suffix(".json"), (json.dumps(prov, indent=2, default=str) + "\n")
                 .encode())  # fmt: skip
    return dest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-dir", type=Path, required=True, help="train-split replay store")
    ap.add_argument("--val-dir", type=Path, required=True, help="validation-split replay store")
    ap.add_argument(
        "--scene-counts",
        default="36,150,300",
        help="comma-separated training-scene counts (both sites together)",
    )
    ap.add_argument(
        "--no-extras",
        action="store_true",
        help="only the plain scorer (no FiLM / expected reward / warm start)",
    )
    ap.add_argument(
        "--extras-at",
        default="",
        help="comma-separated scene counts for the options (default: the largest)",
    )
    ap.add_argument("--steps", type=int, default=60_000)
    ap.add_argument(
        "--long-steps",
        type=int,
        default=0,
        help="also the plain scorer at the largest count for this many steps",
    )
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--eval-freq", type=int, default=6_000)
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument("--val-episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/policy_curve"))
    ap.add_argument("--docs", type=Path, default=Path("docs/results/policy_curve"))
    ap.add_argument("--ship", action="store_true", help="ship the best run on validation")
    ap.add_argument("--env", type=env_kv, action="append", metavar="KEY=VALUE",
                    help="env config override for every env (repeatable)")  # fmt: skip
    ap.add_argument("--only", default="",
                    help="comma-separated variant names to run (default: all of them)")  # fmt: skip
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    args.env_kw = dict(args.env or [])
    counts = [int(c) for c in args.scene_counts.split(",") if c.strip()]
    extras_at = [int(c) for c in args.extras_at.split(",") if c.strip()] or None
    vs = variants(counts, not args.no_extras, args.long_steps, extras_at)
    if args.only:
        want = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = sorted(set(want) - {v["name"] for v in vs})
        if unknown:
            ap.error(f"--only names no variant of these counts: {unknown}; "
                     f"the variants are {[v['name'] for v in vs]}")  # fmt: skip
        vs = [v for v in vs if v["name"] in want]
    models, minutes = {}, {}
    for v in vs:
        models[v["name"]] = train(v, args)
        done = json.loads((args.out / v["name"] / "train_result.json").read_text())
        minutes[v["name"]] = done["seconds"] / 60
    res = validate(models, args)
    heur = {h: {"safe_rate": res.summary[h]["safe_rate"],
                "ci95": list(res.summary[h]["safe_rate_ci95"])} for h in HEURISTICS}  # fmt: skip
    best_h = max(heur, key=lambda h: heur[h]["safe_rate"])
    rows = []
    for v in vs:
        s = res.summary[v["name"]]
        rows.append({**v, "steps": int(v.get("steps", args.steps)),
                     "safe_rate": s["safe_rate"], "ci95": list(s["safe_rate_ci95"]),
                     "false_safe_rate": s["false_safe_rate"],
                     "vs_best_heuristic": paired_vs(res, v["name"], best_h),
                     "best_heuristic": best_h, "train_minutes": minutes[v["name"]],
                     "model": str(models[v["name"]])})  # fmt: skip
    write_reports(rows, heur, args.docs)
    print(args.docs.with_suffix(".md").read_text())
    if args.ship:
        best = max(rows, key=lambda r: r["safe_rate"])
        print("shipped", best["name"], "->", ship(best, models[best["name"]], args),
              "(ties: the first run in the table)")  # fmt: skip


if __name__ == "__main__":
    main()

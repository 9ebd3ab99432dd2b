"""Choose the risk-aware selectors' parameters on the validation split (never on test).

    python scripts/tune_selectors.py --replay-dir runs/bench/validation \
        --out docs/results/selector_tuning.md

Every candidate flies the same episodes of every validation scene (Osprey); the best
safe-landing rate of each family (``expected-safety``: the divert weight and the dispersion
scale; ``lcb``: the same and the number of MC standard deviations) is printed with the whole
grid and its paired differences against greedy. The rule follows the uncertainty target's two
parts: of each family, the candidate with the highest validation safe-landing rate among those
whose validation perception false-safe rate is below greedy's (the highest overall when none
is). The chosen values go into
``agents.registry.EXPECTED_SAFETY_KW`` / ``LCB_KW`` by hand, with this table as the record.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

from agents.benchmark import run_benchmark
from agents.registry import make_agent
from agents.selectors import ExpectedSafetySelector


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replay-dir", type=Path, required=True)
    ap.add_argument("--episodes-per-scene", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    agents: dict = {"greedy": make_agent("greedy"),
                    "greedy-uncertainty": make_agent("greedy-uncertainty")}  # fmt: skip
    weights, scales, bounds = (0.0, 0.01, 0.02, 0.05, 0.1), (1.0, 1.5, 2.0), (0.5, 1.0, 2.0)
    for w, s in itertools.product(weights, scales):
        agents[f"expected-safety w={w} s={s}"] = ExpectedSafetySelector(w, sigma_scale=s)
    for w, s, k in itertools.product(weights, scales, bounds):
        agents[f"lcb w={w} s={s} k={k}"] = ExpectedSafetySelector(w, sigma_scale=s,
                                                                 lower_bound=k)  # fmt: skip
    res = run_benchmark(agents, split="validation", episodes_per_scene=args.episodes_per_scene,
                        env_kwargs={"source": "replay", "replay_dir": str(args.replay_dir)},
                        examples=0)  # fmt: skip
    rows = sorted(res.summary.items(), key=lambda kv: -kv[1]["safe_rate"])
    greedy_fs = res.summary["greedy"]["false_safe_rate"]
    best = {}
    for fam in ("expected", "lcb"):
        cands = [n for n, _ in rows if n.startswith(fam)]
        lower = [n for n in cands if res.summary[n]["false_safe_rate"] < greedy_fs]
        best[fam] = (lower or cands)[0]
    lines = [
        "# Risk-aware selectors: parameters chosen on the validation split",
        "",
        f"Validation split (Osprey), {len(res.scenes)} scenes x {res.episodes_per_scene} "
        "episodes, the same episodes for every candidate; w = divert weight per metre, s = "
        "dispersion scale (x nav_sigma_m), k = MC standard deviations taken off P(safe). "
        f"Chosen: **{best['expected']}** and **{best['lcb']}** (of each family, the highest "
        "validation safe-landing rate among the candidates whose validation perception "
        f"false-safe rate is below greedy's {100 * greedy_fs:.1f} %).",
        "",
        "| candidate | safe landing % | 95% CI | minus greedy (pp) | 95% CI | perception "
        "false-safe % |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, s in rows:
        pd = s.get("paired_diff_vs_ref")
        diff = "(reference)" if pd is None else f"{100 * pd['diff']:+.1f}"
        ci = "" if pd is None else f"{100 * pd['ci95'][0]:+.1f} to {100 * pd['ci95'][1]:+.1f}"
        lo, hi = s["safe_rate_ci95"]
        lines.append(f"| {name} | {100 * s['safe_rate']:.1f} | {100 * lo:.1f}-{100 * hi:.1f} | "
                     f"{diff} | {ci} | {100 * s['false_safe_rate']:.1f} |")  # fmt: skip
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:6]))
    print("\n".join(lines[6:16]))


if __name__ == "__main__":
    main()

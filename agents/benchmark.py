"""The landing benchmark: every agent lands on the same scenes of one protocol split.

:func:`run_benchmark` runs each agent on ``episodes_per_scene`` episodes of every scene of a
split (by default the test split of :mod:`hd_gym.protocol`, Sandpiper): on a replay store the
store's scenes of the split's sites, live the split's scene draws. Episode ``e`` of scene ``j``
starts from ``env.reset(seed=seed + j * episodes_per_scene + e, options={"scene": ...})``, so
every agent sees the same scene, start point and navigation dispersion (checked and reported
as ``scenes_identical``). Per agent it reports

- the safe-landing rate (touchdown cell truly safe) with a 95 % interval from a bootstrap over
  scenes (the episodes of a scene stay together: they share terrain, sun and perception), the
  Wilson interval beside it (which treats episodes as independent), the intra-scene
  correlation and the effective sample size;
- the paired difference of its safe-landing rate against a reference agent (default greedy)
  on the same episodes, with a paired scene-bootstrap interval (the same resampled scenes for
  both agents);
- the perception false-safe rate (BICNet predicted the *target* safe, ALHAT says it is not)
  and the navigation loss (the target is truly safe, the dispersed *touchdown* is not),
  separately, each with its scene-bootstrap interval;
- mean divert distance and mean (and std) episode return;
- the safe-landing rate by bins of the final decision view's GSD, viewing angle, visibility
  ratio and sun incidence (values from the observation's ``state``; quantile bins pooled over
  all agents, so every agent is binned alike), with scene-bootstrap intervals.

:func:`write_json`, :func:`write_markdown`, :func:`write_forest_png` and
:func:`write_examples_png` write the results; the forest plot shows the paired differences, the
examples PNG ``env.render()`` frames of the first episodes of every agent.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from agents import stats
from agents.registry import make_agent, make_bennu_env
from agents.selectors import state_fields
from agents.stats import wilson_interval  # re-exported: the benchmark's second column

__all__ = [
    "BREAKDOWN_FIELDS",
    "BenchmarkResults",
    "agreement",
    "examples_image",
    "load_json",
    "markdown",
    "run_benchmark",
    "scene_list",
    "summarize",
    "wilson_interval",
    "write_examples_png",
    "write_forest_png",
    "write_json",
    "write_markdown",
]

BREAKDOWN_FIELDS = ("gsd_m", "viewing_angle_deg", "visibility_ratio", "sun_incidence_deg")
N_BOOT = 10_000


@dataclass
class BenchmarkResults:
    """What :func:`run_benchmark` measured; :meth:`to_dict` is what the JSON holds."""

    split: dict[str, Any]
    scenes: list[str]
    episodes_per_scene: int
    seed: int
    env_kwargs: dict[str, Any]
    reference: str | None
    summary: dict[str, dict[str, Any]]
    records: dict[str, list[dict[str, Any]]]
    scenes_identical: bool
    bin_edges: dict[str, list[float]]
    frames: dict[str, list[list[np.ndarray]]] = field(default_factory=dict, repr=False)

    @property
    def site(self) -> str:
        """The split's sites, comma-separated."""
        return ",".join(self.split["sites"])

    @property
    def episodes(self) -> int:
        """Episodes per agent."""
        return len(self.scenes) * self.episodes_per_scene

    def to_dict(self, *, with_episodes: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "split": self.split,
            "scene_count": len(self.scenes),
            "episodes_per_scene": self.episodes_per_scene,
            "episodes": self.episodes,
            "seed": self.seed,
            "env_kwargs": {k: _plain(v) for k, v in self.env_kwargs.items()},
            "reference": self.reference,
            "scenes_identical": self.scenes_identical,
            "bin_edges": self.bin_edges,
            "agents": self.summary,
            "agent_order": list(self.summary),  # the JSON's keys are sorted
            "scenes": self.scenes,
        }
        if with_episodes:  # columnar: one list per field (a fifth of the rows' JSON)
            out["episode_records"] = {
                name: {k: [r.get(k) for r in recs] for k in (recs[0] if recs else {})}
                for name, recs in self.records.items()
            }
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BenchmarkResults:
        """The results of :meth:`to_dict` (as :func:`load_json` reads them; no frames)."""
        order = list(d.get("agent_order") or d["agents"])
        cols = d.get("episode_records") or {}
        records = {name: (list(c) if isinstance(c, list)  # rows, as earlier versions wrote
                          else [dict(zip(c, vals, strict=True))
                                for vals in zip(*c.values(), strict=True)])
                   for name, c in cols.items()}  # fmt: skip
        return cls(split=d["split"], scenes=list(d["scenes"]),
                   episodes_per_scene=int(d["episodes_per_scene"]), seed=int(d["seed"]),
                   env_kwargs=dict(d["env_kwargs"]), reference=d.get("reference"),
                   summary={n: d["agents"][n] for n in order},
                   records={n: records[n] for n in order if n in records},
                   scenes_identical=bool(d["scenes_identical"]),
                   bin_edges=dict(d["bin_edges"]))  # fmt: skip


def _plain(v: Any) -> Any:
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return str(v)


def _masks(env: Any) -> np.ndarray | None:
    try:
        fn = env.get_wrapper_attr("action_masks")
    except AttributeError:
        fn = getattr(env.unwrapped, "action_masks", None)
    return None if fn is None else np.asarray(fn(), bool)


def _as_bool(v: Any) -> bool | None:
    if v is None:
        return None
    try:
        return bool(v)
    except (TypeError, ValueError):
        return None


def _episode(
    env: Any, agent: Any, seed: int, scene: Mapping[str, Any], *, render: bool
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """One episode of ``agent`` on ``scene`` from ``reset(seed=seed)``: record and frames."""
    obs, info = env.reset(seed=seed, options={"scene": dict(scene)})
    agent.reset(seed=seed) if _accepts_seed(agent) else agent.reset()
    frames: list[np.ndarray] = []
    if render:
        frames.append(np.asarray(env.render()))
    total, divert, steps, done = 0.0, 0.0, 0, False
    actions: list[int] = []
    last_state = np.asarray(obs["state"], np.float64)
    reset_info = dict(info)
    truncated = False
    while not done:
        last_state = np.asarray(obs["state"], np.float64)
        action, _ = agent.predict(obs, deterministic=True, action_masks=_masks(env))
        action = np.asarray(action)
        actions.append(int(action) if action.ndim == 0 else action.tolist())
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        divert += float(info.get("divert_m", 0.0))
        steps += 1
        done = bool(terminated or truncated)
        if render:
            frames.append(np.asarray(env.render()))
    fields_ = state_fields()
    view = {f: float(last_state[fields_.index(f)]) for f in BREAKDOWN_FIELDS if f in fields_}
    landed = _as_bool(info.get("landed_safe", info.get("truly_safe")))
    rec: dict[str, Any] = {
        "seed": int(seed),
        "scene": str(scene["name"]),
        "scene_seed": info.get("scene_seed", reset_info.get("scene_seed")),
        "site": info.get("site", reset_info.get("site")),
        "return": total,
        "steps": steps,
        "actions": actions,
        "landed_safe": bool(landed) if landed is not None else False,
        "touchdown_truly_safe": _as_bool(info.get("touchdown_truly_safe", info.get("truly_safe"))),
        "target_truly_safe": _as_bool(info.get("target_truly_safe")),
        "target_predicted_safe": _as_bool(info.get("target_predicted_safe")),
        "called_safe": _as_bool(info.get("called_safe")),
        "false_safe": bool(_as_bool(info.get("false_safe")) or False),
        "nav_loss": bool(_as_bool(info.get("nav_loss")) or False),
        "divert_m": divert,
        "touchdown_xy": _plain(np.asarray(info["touchdown_xy"]).tolist())
        if info.get("touchdown_xy") is not None
        else None,
        "truncated": bool(truncated),
        **view,
    }
    return rec, frames


def _accepts_seed(agent: Any) -> bool:
    import inspect

    try:
        return "seed" in inspect.signature(agent.reset).parameters
    except (TypeError, ValueError):
        return False


def _quantile_edges(values: np.ndarray, bins: int) -> list[float]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return []
    edges = np.unique(np.round(np.quantile(v, np.linspace(0, 1, bins + 1)), 6))
    if edges.size == 1:
        return [float(edges[0]), float(edges[0])]
    return [float(e) for e in edges]


def _bin_index(x: float, edges: list[float]) -> int:
    if len(edges) < 2 or not math.isfinite(x):
        return -1
    if edges[0] == edges[-1]:
        return 0
    i = int(np.searchsorted(edges, x, side="right")) - 1
    return min(max(i, 0), len(edges) - 2)


def _rate(scenes: list[str], y: np.ndarray, draws: np.ndarray | None) -> dict[str, Any]:
    """Rate, scene-bootstrap 95 % interval (on ``draws``) and Wilson interval of 0/1 ``y``."""
    n = int(y.size)
    if n == 0:
        return {"rate": math.nan, "ci95": [math.nan, math.nan], "wilson95": [math.nan, math.nan]}
    k = int(y.sum())
    if draws is None:
        iv = stats.scene_bootstrap_rate(scenes, y, n_boot=N_BOOT)
        lo, hi = iv.lo, iv.hi
    else:
        reps = stats.bootstrap_replicates(scenes, y, draws)
        lo, hi = (float(v) for v in np.quantile(reps, [0.025, 0.975]))
    return {"rate": k / n, "ci95": [lo, hi], "wilson95": list(wilson_interval(k, n))}


def summarize(
    records: Sequence[Mapping[str, Any]],
    bin_edges: Mapping[str, list[float]] | None = None,
    draws: np.ndarray | None = None,
) -> dict[str, Any]:
    """The summary statistics of one agent's episode records (see the module docstring).

    ``draws``: scene-bootstrap draws (:func:`agents.stats.scene_bootstrap_draws` over the
    records' scenes) shared by all agents; None draws them here.
    """
    n = len(records)
    scenes = [str(r.get("scene", r.get("scene_seed"))) for r in records]
    safe = np.array([bool(r["landed_safe"]) for r in records], float)
    fs = np.array([bool(r["false_safe"]) for r in records], float)
    nav = np.array([bool(r.get("nav_loss")) for r in records], float)
    div = np.array([r["divert_m"] for r in records], np.float64)
    ret = np.array([r["return"] for r in records], np.float64)
    sr, fr, nr = _rate(scenes, safe, draws), _rate(scenes, fs, draws), _rate(scenes, nav, draws)
    out: dict[str, Any] = {
        "n": n,
        "scenes": len(set(scenes)),
        "safe_landings": int(safe.sum()),
        "safe_rate": sr["rate"],
        "safe_rate_ci95": sr["ci95"],
        "safe_rate_wilson95": sr["wilson95"],
        "icc": stats.intraclass_correlation(scenes, safe) if n else math.nan,
        "effective_n": stats.effective_sample_size(scenes, safe) if n else math.nan,
        "false_safe_landings": int(fs.sum()),
        "false_safe_rate": fr["rate"],
        "false_safe_rate_ci95": fr["ci95"],
        "nav_loss_rate": nr["rate"],
        "nav_loss_rate_ci95": nr["ci95"],
        "mean_divert_m": float(np.nanmean(div)) if np.isfinite(div).any() else math.nan,
        "mean_return": float(ret.mean()) if n else math.nan,
        "std_return": float(ret.std()) if n else math.nan,
        "truncated": sum(bool(r.get("truncated")) for r in records),
    }
    breakdown: dict[str, list[dict[str, Any]]] = {}
    for name, edges in (bin_edges or {}).items():
        if len(edges) < 2:
            continue
        nb = 1 if edges[0] == edges[-1] else len(edges) - 1
        idx = np.array([_bin_index(float(r.get(name, math.nan)), edges) for r in records])
        rows = []
        for i in range(nb):
            lo, hi = (edges[0], edges[-1]) if nb == 1 else (edges[i], edges[i + 1])
            sel = np.flatnonzero(idx == i)
            r = _rate([scenes[j] for j in sel], safe[sel], None)
            rows.append({"lo": lo, "hi": hi, "n": int(sel.size), "safe_rate": r["rate"],
                         "safe_rate_ci95": r["ci95"]})  # fmt: skip
        breakdown[name] = rows
    out["breakdown"] = breakdown
    return out


def scene_list(env: Any, split: Any, scenes: int | None) -> list[dict[str, Any]]:
    """The scenes of a benchmark run: a replay store's scenes of the split's sites (store
    order), or live the split's scene draws (``scenes`` per site); at most ``scenes`` per
    site. ValueError when a replay store was precomputed for another split."""
    from hd_gym.envs.precompute import ReplayConfig, draw_scene

    base = env.unwrapped
    cfg = base.config
    if cfg["source"] == "replay":
        src = base.source
        stored = src.manifest.get("arguments", {}).get("split")
        if stored is not None and stored != split.name:
            raise ValueError(f"replay store {src.root} holds the {stored!r} split, not "
                             f"{split.name!r}: benchmark it with --split {stored}")  # fmt: skip
        rows = [r for r in src.scene_rows if r["site"] in split.sites]
        by_site: dict[str, list[dict]] = {}
        for r in rows:
            by_site.setdefault(r["site"], []).append(r)
        out = []
        for site in split.sites:
            out += by_site.get(site, [])[: scenes if scenes else None]
        if not out:
            raise ValueError(f"replay store {src.root} has no scene of {list(split.sites)}")
        return out
    rc = ReplayConfig.from_config(cfg)
    n = int(scenes) if scenes else 50
    return [draw_scene(rc, site, i, split.seed).to_dict() for site in split.sites
            for i in range(n)]  # fmt: skip


def run_benchmark(
    agents: Sequence[str] | Mapping[str, Any],
    split: Any = "test",
    scenes: int | None = None,
    episodes_per_scene: int = 3,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    *,
    reference: str | None = "greedy",
    bins: int = 3,
    examples: int = 2,
    progress: bool = True,
    env_id: str = "BennuHD-v0",
    make_env: Callable[..., Any] | None = None,
) -> BenchmarkResults:
    """Run every agent on the same episodes of every scene of ``split``.

    ``agents``: names for :func:`agents.make_agent` (``"greedy"``, ``"ppo:run/model.zip"``
    ...) or a mapping name -> agent object with ``predict`` (and optionally ``bind``/``reset``).
    ``split``: a split name of :mod:`hd_gym.protocol` or a :class:`~hd_gym.protocol.Split`
    (its sites become the env's ``sites``).
    ``scenes``: at most this many scenes per site (None: all of a replay store's, 50 live).
    ``env_kwargs`` go to ``gym.make(env_id, config=...)`` (or to ``make_env`` when given, a
    callable returning an env). ``reference``: the agent every other is compared with
    (paired differences; None or absent: the first agent). ``examples`` first episodes of
    every agent are rendered (``render_mode="rgb_array"``) for :func:`write_examples_png`;
    0 renders nothing.
    """
    from hd_gym.protocol import get_split

    if episodes_per_scene < 1:
        raise ValueError(f"episodes_per_scene must be >= 1, got {episodes_per_scene}")
    sp = split if hasattr(split, "sites") else get_split(split)
    kwargs = dict(env_kwargs or {})
    kwargs["sites"] = tuple(sp.sites)
    if examples > 0:
        kwargs.setdefault("render_mode", "rgb_array")
    env = make_bennu_env(env_id, **kwargs) if make_env is None else make_env(**kwargs)
    try:
        named: dict[str, Any] = {}
        if isinstance(agents, Mapping):
            for name, agent in agents.items():
                if hasattr(agent, "bind"):
                    agent.bind(env)
                named[str(name)] = agent
        else:
            for name in agents:
                named[name] = make_agent(name, env=env)
        rows = scene_list(env, sp, scenes)
        k = int(episodes_per_scene)
        plan = [(seed + j * k + e, row) for j, row in enumerate(rows) for e in range(k)]
        records: dict[str, list[dict[str, Any]]] = {name: [] for name in named}
        frames: dict[str, list[list[np.ndarray]]] = {name: [] for name in named}
        timing: dict[str, float] = dict.fromkeys(named, 0.0)
        render_ok = kwargs.get("render_mode") == "rgb_array"
        bar = tqdm(total=len(plan) * len(named), desc="benchmark", disable=not progress,
                   unit="ep")  # fmt: skip
        # scene-major: the agents fly one scene after another (live, the scene is built once)
        for i, (ep_seed, row) in enumerate(plan):
            bar.set_postfix_str(str(row["name"]))
            for name, agent in named.items():
                t0 = time.perf_counter()
                rec, fr = _episode(env, agent, ep_seed, row, render=render_ok and i < examples)
                timing[name] += time.perf_counter() - t0
                records[name].append(rec)
                if fr:
                    frames[name].append(fr)
                bar.update(1)
        bar.close()
    finally:
        env.close()
    ids = [tuple((r["seed"], r["scene"], r["scene_seed"]) for r in recs)
           for recs in records.values()]  # fmt: skip
    identical = all(s == ids[0] for s in ids)
    pooled = [r for recs in records.values() for r in recs]
    edges = {f: _quantile_edges(np.array([r.get(f, math.nan) for r in pooled], float), bins)
             for f in BREAKDOWN_FIELDS}  # fmt: skip
    first = next(iter(records.values()))
    scene_ids = [r["scene"] for r in first]
    draws = stats.scene_bootstrap_draws(scene_ids, N_BOOT, seed) if identical else None
    ref = reference if reference in records else next(iter(records))
    summary = {}
    for name, recs in records.items():
        s = summarize(recs, edges, draws)
        s["seconds"] = timing[name]
        s["episodes_per_s"] = len(recs) / timing[name] if timing[name] > 0 else math.nan
        if identical and name != ref:
            y = np.array([r["landed_safe"] for r in recs], float)
            y0 = np.array([r["landed_safe"] for r in records[ref]], float)
            # the same draws as summarize's (they depend only on the scenes and the seed)
            pd = stats.paired_difference(scene_ids, y, y0, n_boot=N_BOOT, seed=seed)
            s["paired_diff_vs_ref"] = {"reference": ref, "diff": pd.estimate,
                                       "ci95": [pd.lo, pd.hi]}  # fmt: skip
        summary[name] = s
    return BenchmarkResults(
        split=sp.to_dict(),
        scenes=list(dict.fromkeys(scene_ids)),
        episodes_per_scene=k,
        seed=seed,
        env_kwargs={k_: v for k_, v in kwargs.items() if k_ != "render_mode"},
        reference=ref,
        summary=summary,
        records=records,
        scenes_identical=identical,
        bin_edges=edges,
        frames=frames,
    )


def agreement(a: BenchmarkResults, b: BenchmarkResults, *, seed: int = 0) -> dict[str, Any]:
    """Per agent of both runs: safe-landing rates of ``a`` and of ``b`` on ``a``'s scenes,
    ``b``'s rate on all its scenes with its interval, and the difference ``a - b`` on the
    common scenes with a scene-bootstrap 95 % interval (the same drawn scenes for both).

    For checking one source against another (live ``a`` against replay ``b``) on the same
    scenes, whatever the episodes per scene of each.
    """
    out: dict[str, Any] = {}
    common = sorted(set(a.scenes) & set(b.scenes))
    if not common:
        raise ValueError("the two runs share no scene")
    draws = stats.scene_bootstrap_draws(common, N_BOOT, seed)
    for name in a.summary:
        if name not in b.summary:
            continue
        ra = [r for r in a.records[name] if r["scene"] in common]
        rb = [r for r in b.records[name] if r["scene"] in common]
        ya = np.array([r["landed_safe"] for r in ra], float)
        yb = np.array([r["landed_safe"] for r in rb], float)
        reps = (stats.bootstrap_replicates([r["scene"] for r in ra], ya, draws)
                - stats.bootstrap_replicates([r["scene"] for r in rb], yb, draws))  # fmt: skip
        lo, hi = (float(v) for v in np.quantile(reps, [0.025, 0.975]))
        full = b.summary[name]
        out[name] = {
            "a_rate": float(ya.mean()), "b_rate_same_scenes": float(yb.mean()),
            "diff": float(ya.mean() - yb.mean()), "diff_ci95": [lo, hi],
            "b_rate": full["safe_rate"], "b_rate_ci95": full["safe_rate_ci95"],
            "a_inside_b_ci95": bool(full["safe_rate_ci95"][0] <= ya.mean()
                                    <= full["safe_rate_ci95"][1]),
            "scenes": len(common), "a_episodes": int(ya.size), "b_episodes": int(yb.size),
        }  # fmt: skip
    return out


def load_json(path: str | Path) -> BenchmarkResults:
    """Read results written by :func:`write_json`."""
    import json

    return BenchmarkResults.from_dict(json.loads(Path(path).read_text()))


def write_json(results: BenchmarkResults, path: str | Path, *, with_episodes: bool = True) -> Path:
    """Write the results as deterministic JSON: the summary indented, the per-episode records
    (one list per field, floats to 6 significant digits) on one compact line at the end."""
    import json

    from hd_gym.files import json_bytes, jsonable, write_atomic

    d = results.to_dict(with_episodes=with_episodes)
    episodes = d.pop("episode_records", None)
    text = json_bytes(d).decode()
    if episodes is not None:
        rec = json.dumps(_rounded(jsonable(episodes)), sort_keys=True, separators=(",", ":"))
        text = text.rstrip()[:-1].rstrip() + f',\n  "episode_records": {rec}\n}}\n'
    return write_atomic(Path(path), text.encode())


def _rounded(v: Any) -> Any:
    """``v`` with every float rounded to 6 significant digits (for compact records)."""
    if isinstance(v, float):
        return float(f"{v:.6g}") if math.isfinite(v) else v
    if isinstance(v, list):
        return [_rounded(x) for x in v]
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    return v


def _finite(x: Any) -> bool:
    """A finite number (NaN is written to JSON as null, read back as None)."""
    return x is not None and math.isfinite(x)


def _pct(x: float | None) -> str:
    return f"{100 * x:.1f}" if _finite(x) else "n/a"


def _num(x: float | None, digits: int) -> str:
    return f"{x:.{digits}f}" if _finite(x) else "n/a"


def _ci(ci: Sequence[float | None]) -> str:
    lo, hi = ci
    return f"{_pct(lo)}-{_pct(hi)}" if _finite(lo) and _finite(hi) else "n/a"


def _pp(x: float | None) -> str:
    return f"{100 * x:+.1f}" if _finite(x) else "n/a"


def markdown(results: BenchmarkResults) -> str:
    """The results as a Markdown report (headline table, paired differences, breakdowns)."""
    sp = results.split
    ref = results.reference
    lines = [
        f"# Landing benchmark: {sp['name']} split ({', '.join(sp['sites'])})",
        "",
        f"{len(results.scenes)} scenes x {results.episodes_per_scene} episodes = "
        f"{results.episodes} episodes per agent (split seed {sp['seed']}, episode seeds "
        f"{results.seed}...{results.seed + results.episodes - 1}); same episodes for every "
        f"agent: {'yes' if results.scenes_identical else 'NO'}. Intervals: 95 %, bootstrap "
        f"over scenes ({N_BOOT} replicates); Wilson treats episodes as independent.",
        "",
        f"| agent | safe landing % | 95% CI (scenes) | Wilson 95% | vs {ref} (pp) | 95% CI "
        "(paired) | perception false-safe % | 95% CI | navigation loss % | mean divert (m) "
        "| effective n | n |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, s in results.summary.items():
        pd = s.get("paired_diff_vs_ref")
        diff = ("(reference)", "") if pd is None else (
            _pp(pd["diff"]), f"{_pp(pd['ci95'][0])} to {_pp(pd['ci95'][1])}")  # fmt: skip
        lines.append(
            f"| {name} | {_pct(s['safe_rate'])} | {_ci(s['safe_rate_ci95'])} | "
            f"{_ci(s['safe_rate_wilson95'])} | {diff[0]} | {diff[1]} | "
            f"{_pct(s['false_safe_rate'])} | {_ci(s['false_safe_rate_ci95'])} | "
            f"{_pct(s['nav_loss_rate'])} | {_num(s['mean_divert_m'], 2)} | "
            f"{_num(s['effective_n'], 0)} | {s['n']} |"
        )
    lines += ["", "Perception false-safe: BICNet's P(safe) > 0.5 at the target, and the target's "
              "DEM cell is not truly safe. Navigation loss: the target is truly safe, the "
              "dispersed touchdown is not. Effective n: episodes / design effect "
              "(1 + (m - 1) ICC)."]  # fmt: skip
    for f in BREAKDOWN_FIELDS:
        edges = results.bin_edges.get(f, [])
        if len(edges) < 2:
            continue
        first = next(iter(results.summary.values()))["breakdown"].get(f, [])
        heads = [f"{b['lo']:.3g}-{b['hi']:.3g}" for b in first]
        lines += ["", f"## Safe landing % by {f} (final decision view)", "",
                  "| agent | " + " | ".join(heads) + " |",
                  "|---|" + "---:|" * len(heads)]  # fmt: skip
        for name, s in results.summary.items():
            cells = [f"{_pct(b['safe_rate'])} [{_ci(b['safe_rate_ci95'])}] (n={b['n']})"
                     for b in s["breakdown"].get(f, [])]  # fmt: skip
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_forest_png(results: BenchmarkResults, path: str | Path) -> Path | None:
    """The forest plot of every agent's paired difference against the reference (PNG)."""
    rows = []
    for name, s in results.summary.items():
        pd = s.get("paired_diff_vs_ref")
        if pd is not None:
            rows.append((name, stats.Interval(pd["diff"], pd["ci95"][0], pd["ci95"][1])))
    if not rows:
        return None
    sp = results.split
    title = (
        f"{sp['name']} split ({', '.join(sp['sites'])}): safe landing minus "
        f"{results.reference}, {len(results.scenes)} scenes, paired scene bootstrap"
    )
    return stats.forest_plot(rows, path, title=title)


def write_markdown(results: BenchmarkResults, path: str | Path) -> Path:
    """Write :func:`markdown` to ``path``."""
    from hd_gym.files import write_atomic

    return write_atomic(Path(path), markdown(results).encode())


def _rgb(frame: np.ndarray) -> np.ndarray:
    f = np.asarray(frame)
    if f.ndim == 2:
        f = np.repeat(f[..., None], 3, axis=2)
    return np.ascontiguousarray(f[..., :3].astype(np.uint8))


def examples_image(results: BenchmarkResults, *, height: int = 108) -> np.ndarray | None:
    """One row per agent: its example episodes' frames side by side (None: no frames)."""
    import cv2

    from hd_gym import viz

    rows = []
    for name, episodes in results.frames.items():
        panels = []
        for j, ep in enumerate(episodes):
            rec = results.records[name][j]
            tiles = []
            for fr in ep:
                f = _rgb(fr)
                w = max(1, round(f.shape[1] * height / f.shape[0]))
                tiles.append(cv2.resize(f, (w, height), interpolation=cv2.INTER_AREA))
                tiles.append(np.zeros((height, 4, 3), np.uint8))
            strip = np.hstack(tiles[:-1])
            verdict = "SAFE" if rec["landed_safe"] else "UNSAFE"
            panels.append(viz.titled(strip, f"{name} seed {rec['seed']}: {verdict}"))
        if panels:
            rows.append(panels)
    if not rows:
        return None
    flat = [p for r in rows for p in r]
    width = max(p.shape[1] for p in flat)
    flat = [np.hstack([p, np.zeros((p.shape[0], width - p.shape[1], 3), np.uint8)]) for p in flat]
    cols = max(len(r) for r in rows)
    padded: list[np.ndarray] = []
    k = 0
    for r in rows:
        padded += flat[k : k + len(r)]
        padded += [np.zeros_like(flat[0])] * (cols - len(r))
        k += len(r)
    return viz.grid(padded, cols)


def write_examples_png(results: BenchmarkResults, path: str | Path) -> Path | None:
    """Write :func:`examples_image` as PNG (JPEG for a ``.jpg`` path: the figure is large);
    None (nothing written) when no frames were kept."""
    from hd_gym import viz

    img = examples_image(results)
    return None if img is None else viz.save_png(path, img)

"""The landing benchmark: every agent lands on the same scenes of one site.

:func:`run_benchmark` runs each agent for ``episodes`` episodes of ``BennuHD-v0`` restricted to
one site, episode ``i`` starting from ``env.reset(seed=seed + i)`` so that all agents see the
same scenes (the per-episode ``scene_seed`` of every agent is compared and reported as
``scenes_identical``). Per agent it reports

- the safe-landing rate (touchdown point truly safe) with a 95 % Wilson score interval,
- the false-safe landing rate (the perception called the touchdown point safe, ALHAT says it is
  not) with its interval,
- mean divert distance and mean (and std) episode return,
- the safe-landing rate by bins of the final decision view's GSD, viewing angle, visibility
  ratio and sun incidence (values from the observation's ``state``; quantile bins pooled over
  all agents, so every agent is binned alike).

:func:`write_json`, :func:`write_markdown` and :func:`write_examples_png` write the results;
the PNG shows ``env.render()`` frames of the first episodes of every agent.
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

from agents.registry import make_agent, make_bennu_env
from agents.selectors import state_fields

__all__ = [
    "BREAKDOWN_FIELDS",
    "BenchmarkResults",
    "examples_image",
    "markdown",
    "run_benchmark",
    "summarize",
    "wilson_interval",
    "write_examples_png",
    "write_json",
    "write_markdown",
]

BREAKDOWN_FIELDS = ("gsd_m", "viewing_angle_deg", "visibility_ratio", "sun_incidence_deg")
Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default); (nan, nan) for n=0."""
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class BenchmarkResults:
    """What :func:`run_benchmark` measured; :meth:`to_dict` is what the JSON holds."""

    site: str
    episodes: int
    seed: int
    env_kwargs: dict[str, Any]
    summary: dict[str, dict[str, Any]]
    records: dict[str, list[dict[str, Any]]]
    scenes_identical: bool
    bin_edges: dict[str, list[float]]
    frames: dict[str, list[list[np.ndarray]]] = field(default_factory=dict, repr=False)

    def to_dict(self, *, with_episodes: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "site": self.site,
            "episodes": self.episodes,
            "seed": self.seed,
            "env_kwargs": {k: _plain(v) for k, v in self.env_kwargs.items()},
            "scenes_identical": self.scenes_identical,
            "bin_edges": self.bin_edges,
            "agents": self.summary,
        }
        if with_episodes:
            out["episode_records"] = self.records
        return out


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
    env: Any, agent: Any, seed: int, *, render: bool
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """One episode of ``agent`` from ``reset(seed=seed)``: its record and rendered frames."""
    obs, info = env.reset(seed=seed)
    agent.reset(seed=seed) if _accepts_seed(agent) else agent.reset()
    frames: list[np.ndarray] = []
    if render:
        frames.append(np.asarray(env.render()))
    total, divert, steps, done = 0.0, 0.0, 0, False
    actions: list[int] = []
    last_state = np.asarray(obs["state"], np.float64)
    reset_info = dict(info)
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
        "scene_seed": info.get("scene_seed", reset_info.get("scene_seed")),
        "site": info.get("site", reset_info.get("site")),
        "return": total,
        "steps": steps,
        "actions": actions,
        "landed_safe": bool(landed) if landed is not None else False,
        "truly_safe": _as_bool(info.get("truly_safe")),
        "called_safe": _as_bool(info.get("called_safe")),
        "false_safe": bool(_as_bool(info.get("false_safe")) or False),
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


def summarize(
    records: Sequence[Mapping[str, Any]], bin_edges: Mapping[str, list[float]] | None = None
) -> dict[str, Any]:
    """The summary statistics of one agent's episode records (see the module docstring)."""
    n = len(records)
    safe = sum(bool(r["landed_safe"]) for r in records)
    fs = sum(bool(r["false_safe"]) for r in records)
    div = np.array([r["divert_m"] for r in records], np.float64)
    ret = np.array([r["return"] for r in records], np.float64)
    out: dict[str, Any] = {
        "n": n,
        "safe_landings": safe,
        "safe_rate": safe / n if n else math.nan,
        "safe_rate_ci95": list(wilson_interval(safe, n)),
        "false_safe_landings": fs,
        "false_safe_rate": fs / n if n else math.nan,
        "false_safe_rate_ci95": list(wilson_interval(fs, n)),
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
        counts = np.zeros(nb, int)
        safes = np.zeros(nb, int)
        for r in records:
            i = _bin_index(float(r.get(name, math.nan)), edges)
            if i >= 0:
                counts[i] += 1
                safes[i] += bool(r["landed_safe"])
        rows = []
        for i in range(nb):
            lo, hi = (edges[0], edges[-1]) if nb == 1 else (edges[i], edges[i + 1])
            k, m = int(safes[i]), int(counts[i])
            rows.append({
                "lo": lo,
                "hi": hi,
                "n": m,
                "safe_rate": k / m if m else math.nan,
                "safe_rate_ci95": list(wilson_interval(k, m)),
            })  # fmt: skip
        breakdown[name] = rows
    out["breakdown"] = breakdown
    return out


def run_benchmark(
    agents: Sequence[str] | Mapping[str, Any],
    site: str = "sandpiper",
    episodes: int = 100,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    *,
    bins: int = 3,
    examples: int = 2,
    progress: bool = True,
    env_id: str = "BennuHD-v0",
    make_env: Callable[..., Any] | None = None,
) -> BenchmarkResults:
    """Run every agent on the same ``episodes`` scenes of ``site``.

    ``agents``: names for :func:`agents.make_agent` (``"greedy"``, ``"ppo:run/best_model.zip"``
    ...) or a mapping name -> agent object with ``predict`` (and optionally ``bind``/``reset``).
    ``env_kwargs`` go to ``gym.make(env_id, sites=(site,), **env_kwargs)`` (TimeLimit fitted to
    ``descent_steps``; or to ``make_env``
    when given, a callable returning an env). ``examples`` first episodes of every agent are
    rendered (``render_mode="rgb_array"``) for :func:`write_examples_png`; 0 renders nothing.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    kwargs = dict(env_kwargs or {})
    kwargs["sites"] = (site,)
    if examples > 0:
        kwargs.setdefault("render_mode", "rgb_array")
    if make_env is None:
        env = make_bennu_env(env_id, **kwargs)
    else:
        env = make_env(**kwargs)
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
        records: dict[str, list[dict[str, Any]]] = {}
        frames: dict[str, list[list[np.ndarray]]] = {}
        timing: dict[str, float] = {}
        render_ok = kwargs.get("render_mode") == "rgb_array"
        bar = tqdm(total=episodes * len(named), desc="benchmark", disable=not progress,
                   unit="ep")  # fmt: skip
        for name, agent in named.items():
            bar.set_postfix_str(name)
            recs, frs = [], []
            t0 = time.perf_counter()
            for i in range(episodes):
                rec, fr = _episode(env, agent, seed + i, render=render_ok and i < examples)
                recs.append(rec)
                if fr:
                    frs.append(fr)
                bar.update(1)
            timing[name] = time.perf_counter() - t0
            records[name] = recs
            frames[name] = frs
        bar.close()
    finally:
        env.close()
    scene_ids = [tuple((r["seed"], r["scene_seed"], r["site"]) for r in recs)
                 for recs in records.values()]  # fmt: skip
    identical = all(s == scene_ids[0] for s in scene_ids)
    pooled = [r for recs in records.values() for r in recs]
    edges = {f: _quantile_edges(np.array([r.get(f, math.nan) for r in pooled], float), bins)
             for f in BREAKDOWN_FIELDS}  # fmt: skip
    summary = {}
    for name, recs in records.items():
        s = summarize(recs, edges)
        s["seconds"] = timing[name]
        s["episodes_per_s"] = len(recs) / timing[name] if timing[name] > 0 else math.nan
        summary[name] = s
    return BenchmarkResults(
        site=site,
        episodes=episodes,
        seed=seed,
        env_kwargs={k: v for k, v in kwargs.items() if k != "render_mode"},
        summary=summary,
        records=records,
        scenes_identical=identical,
        bin_edges=edges,
        frames=frames,
    )


def write_json(results: BenchmarkResults, path: str | Path, *, with_episodes: bool = True) -> Path:
    """Write the results (and per-episode records) as deterministic JSON."""
    from hd_gym.files import json_bytes, write_atomic

    return write_atomic(Path(path), json_bytes(results.to_dict(with_episodes=with_episodes)))


def _pct(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{100 * x:.1f}"


def _ci(ci: Sequence[float]) -> str:
    lo, hi = ci
    return "n/a" if not (math.isfinite(lo) and math.isfinite(hi)) else f"{_pct(lo)}-{_pct(hi)}"


def markdown(results: BenchmarkResults) -> str:
    """The results as a Markdown report (headline table, then breakdowns)."""
    lines = [
        f"# Landing benchmark: {results.site}",
        "",
        f"{results.episodes} episodes per agent, seeds {results.seed}..."
        f"{results.seed + results.episodes - 1}; same scenes for every agent: "
        f"{'yes' if results.scenes_identical else 'NO'}.",
        "",
        "| agent | safe landing % | 95% CI | false-safe % | 95% CI | mean divert (m) "
        "| mean return | n |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, s in results.summary.items():
        lines.append(
            f"| {name} | {_pct(s['safe_rate'])} | {_ci(s['safe_rate_ci95'])} | "
            f"{_pct(s['false_safe_rate'])} | {_ci(s['false_safe_rate_ci95'])} | "
            f"{s['mean_divert_m']:.2f} | {s['mean_return']:.3f} | {s['n']} |"
        )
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
            cells = [f"{_pct(b['safe_rate'])} (n={b['n']})" for b in s["breakdown"].get(f, [])]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_markdown(results: BenchmarkResults, path: str | Path) -> Path:
    """Write :func:`markdown` to ``path``."""
    from hd_gym.files import write_atomic

    return write_atomic(Path(path), markdown(results).encode())


def _rgb(frame: np.ndarray) -> np.ndarray:
    f = np.asarray(frame)
    if f.ndim == 2:
        f = np.repeat(f[..., None], 3, axis=2)
    return np.ascontiguousarray(f[..., :3].astype(np.uint8))


def examples_image(results: BenchmarkResults, *, height: int = 160) -> np.ndarray | None:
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
    """Write :func:`examples_image` as PNG; None (nothing written) when no frames were kept."""
    from hd_gym import viz

    img = examples_image(results)
    return None if img is None else viz.save_png(path, img)

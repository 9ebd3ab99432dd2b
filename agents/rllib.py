"""Train the cell-scoring policy with Ray RLlib's PPO: :func:`train_rllib` (``bennu-hd[ray]``).

For users who outgrow one machine: the same ``BennuHD-v0`` and the same network as the
shipped MaskablePPO policy (:class:`agents.policy.CellPolicyNet`), with rollouts in RLlib env
runners, locally or on a Ray cluster (``ray_address``). Masking follows MaskablePPO: the env
is wrapped so that its observation carries ``action_mask`` (the env's ``action_masks()``), and
the RL module adds ``log(mask)`` to the logits in every forward pass, so invalid cells are
never sampled and take no probability in the loss.

The run directory gets ``best_policy.pt`` (the policy scored best on the validation env,
``eval_episodes`` deterministic episodes on fixed seeds every ``eval_freq`` env steps),
``final_policy.pt``, ``checkpoint/`` (RLlib's, for resuming), ``evaluations.csv``,
``train_config.json`` and ``train_result.json``. The ``.pt`` files need only torch to load:
``rllib-ppo:PATH`` in the benchmark (:class:`agents.registry.TorchPolicyAgent`).

Ray RLlib pins ``gymnasium==1.2.2`` while the base install takes the newest gymnasium; the env
runs on both, and ``make ray-env`` builds ``.venv-ray`` with the extra, apart from ``.venv``.
On a cluster every node needs bennu-hd installed and the replay stores at the same path.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.train import EVAL_SITE, PPO_DEFAULTS, TRAIN_SITES, protocol_env_kwargs
from hd_gym.files import write_atomic

__all__ = ["ENV_NAME", "MaskInObservation", "RLlibResult", "require_rllib", "train_rllib"]

ENV_NAME = "bennu-hd-masked"
RLLIB_MISSING = ("rllib-ppo needs the optional extra: pip install 'bennu-hd[ray]' (it pins "
                 "gymnasium==1.2.2; `make ray-env` builds .venv-ray for it)")  # fmt: skip
POLICY_FORMAT = "bennu-hd-torch-policy-1"


def require_rllib() -> Any:
    """The ``ray`` module with RLlib importable; ImportError naming the extra otherwise."""
    try:
        import ray
        import ray.rllib  # noqa: F401
    except ImportError as exc:
        raise ImportError(RLLIB_MISSING) from exc
    return ray


class MaskInObservation(gym.ObservationWrapper):
    """Adds ``action_mask`` (float 0/1, the env's ``action_masks()``) to the Dict observation."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        n = int(env.action_space.n)
        self.observation_space = gym.spaces.Dict({
            **env.observation_space.spaces,
            "action_mask": gym.spaces.Box(0.0, 1.0, (n,), np.float32),
        })  # fmt: skip

    def observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        mask = np.asarray(self.env.unwrapped.action_masks(), np.float32)
        return {**observation, "action_mask": mask}


def make_masked_env(env_config: Mapping[str, Any] | None = None) -> gym.Env:
    """RLlib's env creator: ``BennuHD-v0`` with ``env_config`` as its config, mask included.

    ``env_config["env_factory"]`` (``"module:callable"``) builds another env instead.
    """
    import importlib

    from agents.registry import make_bennu_env

    cfg = dict(env_config or {})
    env_id = cfg.pop("env_id", "BennuHD-v0")
    factory = cfg.pop("env_factory", None)  # "module:callable", e.g. a test's fake env
    if factory is None:
        return MaskInObservation(make_bennu_env(env_id, **cfg))
    module, _, name = str(factory).partition(":")
    return MaskInObservation(getattr(importlib.import_module(module), name)(**cfg))


def _module_class() -> type:
    """The RLlib RL module (built lazily: it subclasses RLlib's classes)."""
    require_rllib()
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.apis import ValueFunctionAPI
    from ray.rllib.core.rl_module.torch import TorchRLModule

    from agents.policy import CellPolicyNet

    class BennuCellModule(TorchRLModule, ValueFunctionAPI):
        """:class:`agents.policy.CellPolicyNet` with the observation's action mask applied."""

        def setup(self) -> None:
            spaces = {k: v for k, v in self.observation_space.spaces.items()
                      if k != "action_mask"}  # fmt: skip
            # RLlib merges its default model settings into model_config: ours sit apart
            kw = dict((self.model_config or {}).get("bennu") or {})
            self.net = CellPolicyNet(gym.spaces.Dict(spaces), **kw)

        def _split(self, batch: dict[str, Any]) -> tuple[dict[str, Any], Any]:
            obs = dict(batch[Columns.OBS])
            mask = obs.pop("action_mask")
            return obs, mask

        def _masked(self, logits: Any, mask: Any) -> Any:
            return logits + torch.clamp(torch.log(mask.float()), min=-1e9)

        def _forward(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
            obs, mask = self._split(batch)
            f = self.net.features(obs)
            return {Columns.ACTION_DIST_INPUTS: self._masked(self.net.logits(f), mask)}

        def _forward_train(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
            obs, mask = self._split(batch)
            f = self.net.features(obs)
            return {Columns.ACTION_DIST_INPUTS: self._masked(self.net.logits(f), mask),
                    Columns.EMBEDDINGS: f}  # fmt: skip

        def compute_values(self, batch: dict[str, Any], embeddings: Any = None) -> Any:
            if embeddings is None:
                embeddings = self.net.features(self._split(batch)[0])
            return self.net.value(embeddings)

    return BennuCellModule


@dataclass
class RLlibResult:
    """Where a :func:`train_rllib` run left its policies, and what it cost."""

    out: str
    final_policy: str
    best_policy: str | None
    best_eval: float | None
    steps: int
    iterations: int
    seconds: float
    ray_address: str | None


def save_policy(path: Path, state_dict: Mapping[str, Any], space: gym.spaces.Dict,
                net_kwargs: Mapping[str, Any], provenance: Mapping[str, Any]) -> None:  # fmt: skip
    """Write a torch-only policy file (``TorchPolicyAgent.load`` reads it), atomically."""
    import io

    import torch

    from agents.policy import space_spec

    state = {k.removeprefix("net."): torch.as_tensor(np.asarray(v))
             for k, v in state_dict.items()}  # fmt: skip
    buf = io.BytesIO()
    torch.save({"format": POLICY_FORMAT, "net": "CellPolicyNet", "net_kwargs": dict(net_kwargs),
                "observation_spec": space_spec(space), "state_dict": state,
                "provenance": dict(provenance)}, buf)  # fmt: skip
    write_atomic(path, buf.getvalue())


def _evaluate(agent: Any, env_kwargs: Mapping[str, Any], episodes: int, seed: int) -> float:
    """Mean return of ``agent`` over ``episodes`` episodes seeded ``seed, seed+1, ...``."""
    env = make_masked_env(env_kwargs)
    try:
        agent.bind(env)
        total = 0.0
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            done = False
            while not done:
                action, _ = agent.predict(obs, deterministic=True)
                obs, reward, term, trunc, _ = env.step(int(action))
                total += float(reward)
                done = term or trunc
        return total / max(episodes, 1)
    finally:
        env.close()


def train_rllib(
    steps: int = 200_000,
    out: str | Path = "runs/rllib",
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    eval_env_kwargs: Mapping[str, Any] | None = None,
    *,
    train_sites: Sequence[str] = TRAIN_SITES,
    eval_site: str = EVAL_SITE,
    ray_address: str | None = None,
    env_runners: int = 2,
    envs_per_runner: int = 2,
    eval_freq: int = 10_000,
    eval_episodes: int = 50,
    algo_kwargs: Mapping[str, Any] | None = None,
    net_kwargs: Mapping[str, Any] | None = None,
    progress: bool = True,
) -> RLlibResult:
    """Train RLlib's PPO for at least ``steps`` env steps; policies under ``out``.

    ``ray_address``: ``None`` starts a local Ray (``"local"`` too), anything else joins that
    cluster (``ray.init(address=...)``). ``env_runners`` remote env runners (0: rollouts in
    the driver) with ``envs_per_runner`` envs each; one iteration collects ``n_steps`` per env.
    The policy is evaluated every ``eval_freq`` env steps (rounded to whole iterations) and
    at the end. ``algo_kwargs`` override the SB3 run's
    :data:`agents.train.PPO_DEFAULTS` (same names). A run directory with ``checkpoint/``
    resumes from it when the config is the same (ValueError otherwise). The test site is
    refused in training and evaluation, as in :func:`agents.train.train_policy`.
    """
    ray = require_rllib()
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env
    from tqdm.auto import tqdm

    from agents.registry import TorchPolicyAgent

    if steps < 1 or env_runners < 0 or envs_per_runner < 1 or eval_freq < 1:
        raise ValueError(f"need steps >= 1, env_runners >= 0, envs_per_runner >= 1 and "
                         f"eval_freq >= 1; got {steps}, {env_runners}, {envs_per_runner}, "
                         f"{eval_freq}")  # fmt: skip
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    train_kw, eval_kw = protocol_env_kwargs(env_kwargs, eval_env_kwargs, train_sites, eval_site)
    hp = {**PPO_DEFAULTS, **dict(algo_kwargs or {})}
    probe = make_masked_env(train_kw)
    obs_space = gym.spaces.Dict({k: v for k, v in probe.observation_space.spaces.items()
                                 if k != "action_mask"})  # fmt: skip
    grid = int(math.isqrt(int(probe.action_space.n)))
    probe.close()
    nkw = {"grid_size": grid, **dict(net_kwargs or {})}
    n_envs = max(1, env_runners) * envs_per_runner
    batch = int(hp["n_steps"]) * n_envs
    eval_every = max(1, int(eval_freq) // batch)  # iterations between evaluations
    config = {
        "algo": "rllib-ppo",
        "steps": int(steps),
        "seed": int(seed),
        "env_kwargs": train_kw,
        "eval_env_kwargs": eval_kw,
        "hyperparameters": hp,
        "net_kwargs": nkw,
        "env_runners": int(env_runners),
        "envs_per_runner": int(envs_per_runner),
        "train_batch": batch,
        "eval_freq": int(eval_freq),
        "eval_episodes": int(eval_episodes),
    }
    cfg_path = out / "train_config.json"
    ckpt = out / "checkpoint"
    text = json.dumps(config, indent=2, default=str) + "\n"
    if ckpt.exists() and cfg_path.exists() and cfg_path.read_text() != text:
        raise ValueError(f"{out} holds a run with another config ({cfg_path}): resume with the "
                         "same arguments, or choose another directory")  # fmt: skip
    write_atomic(cfg_path, text.encode())

    started = not ray.is_initialized()
    if started:
        address = None if ray_address in (None, "local") else ray_address
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    register_env(ENV_NAME, make_masked_env)
    algo_cfg = (
        PPOConfig()
        .environment(env=ENV_NAME, env_config=train_kw)
        .env_runners(
            num_env_runners=env_runners,
            num_envs_per_env_runner=envs_per_runner,
            rollout_fragment_length=int(hp["n_steps"]),
        )  # fmt: skip
        .training(
            lr=float(hp["learning_rate"]),
            gamma=float(hp["gamma"]),
            lambda_=float(hp["gae_lambda"]),
            clip_param=float(hp["clip_range"]),
            entropy_coeff=float(hp["ent_coef"]),
            num_epochs=int(hp["n_epochs"]),
            minibatch_size=int(hp["batch_size"]),
            train_batch_size_per_learner=batch,
            vf_loss_coeff=0.5,
            grad_clip=0.5,
            vf_clip_param=10.0,
        )  # fmt: skip
        .rl_module(
            rl_module_spec=RLModuleSpec(module_class=_module_class(), model_config={"bennu": nkw})
        )  # fmt: skip
        .debugging(seed=int(seed))
    )
    algo = algo_cfg.build_algo()
    evals_path = out / "evaluations.csv"
    rows: list[dict[str, float]] = []
    best: float | None = None
    try:
        if ckpt.exists():
            algo.restore_from_path(str(ckpt.resolve()))
            if evals_path.exists():
                with evals_path.open() as fh:
                    rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]
                best = max((r["mean_return"] for r in rows), default=None)
        done = int(rows[-1]["steps"]) if rows else 0
        it = int(rows[-1]["iteration"]) if rows else 0
        bar = tqdm(total=steps, initial=done, desc="rllib-ppo", unit="step",
                   disable=not progress)  # fmt: skip
        t0 = time.perf_counter()
        provenance = {"train_config": config, "ray_version": ray.__version__}

        def export(path: Path, extra: Mapping[str, Any]) -> None:
            weights = algo.learner_group.get_weights()["default_policy"]
            save_policy(path, weights, obs_space, nkw, {**provenance, **extra})

        while done < steps:
            result = algo.train()
            it += 1
            now = int(result.get("num_env_steps_sampled_lifetime",
                                 result.get("env_runners", {}).get(
                                     "num_env_steps_sampled_lifetime", done + batch)))  # fmt: skip
            bar.update(max(0, now - done))
            done = now
            if it % eval_every == 0 or done >= steps:
                tmp = out / "latest_policy.pt"
                export(tmp, {"iteration": it, "steps": done})
                score = _evaluate(TorchPolicyAgent.load(tmp), eval_kw, eval_episodes,
                                  seed=int(seed) + 10_000)  # fmt: skip
                rows.append({"iteration": it, "steps": done, "mean_return": score})
                if best is None or score > best:
                    best = score
                    export(
                        out / "best_policy.pt",
                        {"iteration": it, "steps": done, "eval_mean_return": score},
                    )
                algo.save_to_path(str(ckpt.resolve()))
                with evals_path.open("w", newline="") as fh:
                    w = csv.DictWriter(fh, fieldnames=["iteration", "steps", "mean_return"])
                    w.writeheader()
                    w.writerows(rows)
        bar.close()
        seconds = time.perf_counter() - t0
        export(out / "final_policy.pt", {"iteration": it, "steps": done})
    finally:
        algo.stop()
        if started:
            ray.shutdown()
    best_path = out / "best_policy.pt"
    res = RLlibResult(out=str(out), final_policy=str(out / "final_policy.pt"),
                      best_policy=str(best_path) if best_path.exists() else None,
                      best_eval=best, steps=done, iterations=it, seconds=seconds,
                      ray_address=ray_address)  # fmt: skip
    write_atomic(out / "train_result.json", (json.dumps(asdict(res), indent=2) + "\n").encode())
    return res

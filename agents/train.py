"""Train a Stable-Baselines3 policy on ``BennuHD-v0``: :func:`train_policy`.

PPO (``algo="ppo"``) or, when sb3-contrib is installed, MaskablePPO (``"maskable-ppo"``, the
env's ``action_masks()`` through sb3-contrib's ``ActionMasker``) with ``MultiInputPolicy`` and
:class:`agents.policy.BennuFeatures`. Training envs draw the training sites (Nightingale,
Kingfisher by default: the protocol's train split, :mod:`hd_gym.protocol`) in ``envs`` worker
processes (``SubprocVecEnv``; ``DummyVecEnv`` when ``envs == 1``); an ``EvalCallback`` scores
the deterministic policy on the validation site (Osprey) and keeps ``best_model.zip``, the
checkpoint chosen on validation. The test site (Sandpiper) is never seen in training; the
evaluation site must not be a test site (ValueError). Use the replay source
(``env_kwargs={"source": "replay", "replay_dir": DIR}``, from ``bennu-hd precompute``): the
live source renders and runs BICNet for every view.

The run directory ``out`` gets ``final_model.zip``, ``best_model.zip`` (when an evaluation
ran), ``checkpoints/``, ``eval/evaluations.npz``, ``train_config.json`` and, only when
tensorboard is installed, ``tb/``. GPU when present (``device="auto"``).
"""

from __future__ import annotations

import functools
import importlib.util
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.registry import require_sb3_contrib
from hd_gym.protocol import DEFAULT_SPLITS

__all__ = [
    "ALGOS",
    "EVAL_SITE",
    "TRAIN_SITES",
    "TrainResult",
    "behaviour_clone",
    "make_vec_env",
    "protocol_env_kwargs",
    "train_policy",
]

ALGOS = ("ppo", "maskable-ppo")
TRAIN_SITES = DEFAULT_SPLITS["train"].sites
EVAL_SITE = DEFAULT_SPLITS["validation"].sites[0]
PPO_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "n_steps": 128,
    "batch_size": 256,
    "n_epochs": 4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.01,
}


@dataclass
class TrainResult:
    """Where a training run left its models, and how it went."""

    out: str
    final_model: str
    best_model: str | None
    algo: str
    steps: int
    seconds: float
    device: str


def _action_masks(env: Any) -> np.ndarray:
    return np.asarray(env.unwrapped.action_masks(), bool)


def _make_env(env_id: str, kwargs: dict[str, Any], masked: bool, make_env: Any) -> Any:
    """One monitored (and, for MaskablePPO, mask-exposing) env; top level for pickling."""
    from stable_baselines3.common.monitor import Monitor

    if make_env is None:
        from agents.registry import make_bennu_env

        env = make_bennu_env(env_id, **kwargs)
    else:
        env = make_env(**kwargs)
    env = Monitor(env)
    if masked:
        from sb3_contrib.common.wrappers import ActionMasker

        env = ActionMasker(env, _action_masks)
    return env


def make_vec_env(
    n: int,
    env_kwargs: Mapping[str, Any],
    *,
    seed: int = 0,
    masked: bool = False,
    env_id: str = "BennuHD-v0",
    make_env: Callable[..., Any] | None = None,
    subprocess: bool | None = None,
) -> Any:
    """``n`` envs as an SB3 VecEnv (subprocesses when ``n > 1`` unless ``subprocess=False``)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fn = functools.partial(_make_env, env_id, dict(env_kwargs), masked, make_env)
    use_sub = (n > 1) if subprocess is None else subprocess
    venv = SubprocVecEnv([fn] * n) if use_sub else DummyVecEnv([fn] * n)
    venv.seed(seed)
    return venv


def _teacher_data(
    env: Any, teacher: Any, steps: int, seed: int, gamma: float
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """``steps`` (observation, teacher action, discounted return-to-go, action mask) samples
    from ``env``."""
    obs_list: list[dict[str, np.ndarray]] = []
    mask_list: list[np.ndarray] = []
    actions: list[int] = []
    returns: list[float] = []
    episode = 0
    obs, _ = env.reset(seed=seed)
    rewards: list[float] = []
    while len(obs_list) < steps or rewards:
        masks = env.unwrapped.action_masks()
        action, _ = teacher.predict(obs, deterministic=True, action_masks=masks)
        obs_list.append(obs)
        mask_list.append(np.asarray(masks, bool))
        actions.append(int(action))
        obs, reward, terminated, truncated, _ = env.step(action)
        rewards.append(float(reward))
        if terminated or truncated:
            g, rtg = 0.0, []
            for r in reversed(rewards):
                g = r + gamma * g
                rtg.append(g)
            returns.extend(reversed(rtg))
            rewards = []
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    batch = {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}
    return (batch, np.asarray(actions, np.int64), np.asarray(returns, np.float32),
            np.stack(mask_list))  # fmt: skip


def behaviour_clone(
    model: Any,
    env: Any,
    teacher: str | Any = "greedy-uncertainty",
    *,
    steps: int = 15_000,
    epochs: int = 8,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, float]:
    """Warm-start an SB3 actor-critic ``model`` by imitating ``teacher`` on ``env``.

    Rolls the teacher (an agent name for :func:`agents.make_agent`, or an object with
    ``predict``) for ``steps`` decisions, then fits the policy's action distribution to its
    actions (cross-entropy) and the value head to the discounted returns it obtained (MSE).
    PPO then starts from the teacher's behaviour instead of a uniform policy and can only
    have to improve on it. Returns the final losses and the teacher's agreement rate:
    ``agreement`` is the share of samples where the policy's deterministic action, as the
    policy would act (under the env's action masks for a maskable policy), is the teacher's;
    ``agreement_unmasked`` compares the argmax over every action.
    """
    import inspect

    import torch
    from tqdm import tqdm

    from agents.registry import make_agent

    agent = make_agent(teacher, env=env) if isinstance(teacher, str) else teacher
    obs, actions, returns, masks = _teacher_data(env, agent, steps, seed, float(model.gamma))
    policy = model.policy
    policy.set_training_mode(True)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    gen = np.random.default_rng(seed)
    n = len(actions)
    stats: dict[str, float] = {}
    for _ in tqdm(range(epochs), desc="behaviour cloning", unit="epoch", disable=not progress):
        order = gen.permutation(n)
        for start in range(0, n, batch_size):
            idx = order[start : start + batch_size]
            obs_t, _ = policy.obs_to_tensor({k: v[idx] for k, v in obs.items()})
            act_t = torch.as_tensor(actions[idx], device=policy.device)
            ret_t = torch.as_tensor(returns[idx], device=policy.device)
            values, log_prob, _ = policy.evaluate_actions(obs_t, act_t)
            policy_loss = -log_prob.mean()
            value_loss = torch.nn.functional.mse_loss(values.flatten(), ret_t)
            opt.zero_grad()
            (policy_loss + 0.5 * value_loss).backward()
            opt.step()
            stats = {"policy_loss": policy_loss.item(), "value_loss": value_loss.item()}
    policy.set_training_mode(False)
    maskable = "action_masks" in inspect.signature(policy._predict).parameters
    with torch.no_grad():
        agree = agree_unmasked = 0
        for start in range(0, n, batch_size):
            sl = slice(start, start + batch_size)
            obs_t, _ = policy.obs_to_tensor({k: v[sl] for k, v in obs.items()})
            free = policy._predict(obs_t, deterministic=True).cpu().numpy()
            agree_unmasked += int((free == actions[sl]).sum())
            if maskable:
                acted = policy._predict(obs_t, deterministic=True,
                                        action_masks=masks[sl]).cpu().numpy()  # fmt: skip
                agree += int((acted == actions[sl]).sum())
    stats["agreement_unmasked"] = agree_unmasked / n
    stats["agreement"] = (agree if maskable else agree_unmasked) / n
    stats["teacher_mean_return"] = float(returns.mean())
    stats["samples"] = float(n)
    return stats


class _Progress:
    """A tqdm progress bar as an SB3 callback (SB3's own bar needs ``rich``)."""

    @staticmethod
    def make(total: int) -> Any:
        from stable_baselines3.common.callbacks import BaseCallback
        from tqdm import tqdm

        class TqdmCallback(BaseCallback):
            def _on_training_start(self) -> None:
                self.bar = tqdm(total=total, desc="train", unit="step")

            def _on_step(self) -> bool:
                self.bar.n = min(self.num_timesteps, total)
                self.bar.refresh()
                return True

            def _on_training_end(self) -> None:
                self.bar.close()

        return TqdmCallback()


def _grid_size(venv: Any) -> int:
    """G of a vector env of ``BennuHD-v0`` (its Discrete(G*G) action space)."""
    n = int(getattr(venv.action_space, "n", 0))
    g = int(round(math.sqrt(n)))
    return g if g * g == n and g > 0 else 16


def protocol_env_kwargs(
    env_kwargs: Mapping[str, Any] | None,
    eval_env_kwargs: Mapping[str, Any] | None,
    train_sites: Sequence[str] = TRAIN_SITES,
    eval_site: str = EVAL_SITE,
    *,
    allow_test_sites: bool = False,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The training and evaluation env configs of a run, the test site refused in either.

    ``sites`` defaults to ``train_sites`` for training; the evaluation config defaults to the
    training one on ``(eval_site,)``. ValueError when either uses a test site, unless
    ``allow_test_sites``.
    """
    train_kw = dict(env_kwargs or {})
    train_kw.setdefault("sites", tuple(train_sites))
    eval_kw = dict(eval_env_kwargs) if eval_env_kwargs is not None else {
        **train_kw, "sites": (eval_site,)}  # fmt: skip
    test_sites = set(DEFAULT_SPLITS["test"].sites)
    for label, kw in (("evaluation", eval_kw), ("training", train_kw)):
        used = set(kw.get("sites") or ())
        if used & test_sites and not allow_test_sites:
            raise ValueError(f"the {label} env uses the test site(s) {sorted(used & test_sites)}: "
                             f"checkpoints are chosen on the validation split ({EVAL_SITE}) "
                             "and the test site is only benchmarked (docs/benchmark.md); pass "
                             "allow_test_sites=True for another protocol")  # fmt: skip
    return train_kw, eval_kw


def train_policy(
    algo: str = "ppo",
    steps: int = 200_000,
    envs: int = 4,
    out: str | Path = "runs/ppo",
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    eval_env_kwargs: Mapping[str, Any] | None = None,
    *,
    train_sites: Sequence[str] = TRAIN_SITES,
    eval_site: str = EVAL_SITE,
    eval_freq: int = 10_000,
    eval_episodes: int = 50,
    checkpoint_freq: int = 50_000,
    device: str = "auto",
    progress: bool = True,
    cnn_size: int = 64,
    policy: str = "cells",
    algo_kwargs: Mapping[str, Any] | None = None,
    warm_start: str | None = None,
    warm_start_steps: int = 15_000,
    env_id: str = "BennuHD-v0",
    make_env: Callable[..., Any] | None = None,
    verbose: int = 0,
    allow_test_sites: bool = False,
    extractor_kwargs: Mapping[str, Any] | None = None,
    separate_value: bool = False,
    prior: str | None = None,
    prior_gain: float = 20.0,
    residual_bound: float | None = None,
    perception_shift: tuple[float, float] | None = None,
) -> TrainResult:
    """Train ``algo`` for ``steps`` env steps on ``envs`` parallel envs; models under ``out``.

    ``env_kwargs`` configure the training envs (``sites`` defaults to ``train_sites``);
    ``eval_env_kwargs`` the evaluation env (defaults to ``env_kwargs`` with
    ``sites=(eval_site,)``). ``eval_freq`` / ``checkpoint_freq`` count total env steps (0
    disables). ``policy``: ``"cells"`` (fully convolutional cell scores,
    :class:`agents.policy.BennuCellScores`) or ``"cnn"`` (:class:`agents.policy.BennuFeatures`
    with a dense head). ``algo_kwargs`` override :data:`PPO_DEFAULTS`; ``n_steps`` and
    ``batch_size`` are clamped so a short run does not collect far more than ``steps``.
    ``warm_start``: an agent name (e.g. ``"greedy-uncertainty"``) to imitate for
    ``warm_start_steps`` decisions on a training env before PPO (:func:`behaviour_clone`);
    the PPO steps count on top of those. ``extractor_kwargs`` go to the features extractor
    (e.g. ``{"state_conditioning": True}`` for :class:`agents.policy.BennuCellScores`).
    ``separate_value=True`` gives the value function its own features extractor (SB3's
    ``share_features_extractor=False``), so its gradients do not shape the cell scores.
    ``prior``: a heuristic (e.g. ``"greedy-mean"``) whose cell scores every env adds to its
    observations (:class:`agents.prior.PriorInObservation`) and the cells policy starts from,
    learning a residual on ``prior_gain`` x its scores; the saved model is flown by
    :class:`agents.registry.SB3Agent`, which adds the scores itself. ``residual_bound=B``
    bounds that residual to ``B`` logits (:class:`agents.policy.BennuCellScores`).
    ``perception_shift=(t, d)``: the training envs (not the evaluation env) re-draw the
    calibration of P(safe) every episode (:class:`agents.augment.PerceptionShift`).
    """
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; choose one of {', '.join(ALGOS)}")
    if steps < 1 or envs < 1:
        raise ValueError(f"steps and envs must be >= 1, got steps={steps}, envs={envs}")
    masked = algo == "maskable-ppo"
    if masked:
        require_sb3_contrib()
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    from agents.policy import init_cell_policy, policy_kwargs

    extractor_kwargs = dict(extractor_kwargs or {})
    train_make = eval_make = make_env
    if perception_shift is not None:
        from agents.augment import make_shifted_env

        shift = tuple(float(x) for x in perception_shift)
        if len(shift) != 2 or min(shift) < 0:
            raise ValueError(f"perception_shift must be (temperature, bias) >= 0, got "
                             f"{perception_shift}")  # fmt: skip
        train_make = functools.partial(make_shifted_env, shift, env_id, train_make)
    if prior is not None:
        if policy != "cells":
            raise ValueError(f"prior={prior!r} needs policy='cells', got {policy!r}")
        from agents.prior import make_prior_env, prior_selector

        prior_selector(prior)  # a bad name fails here, before any env starts
        train_make = functools.partial(make_prior_env, prior, env_id, train_make)
        eval_make = functools.partial(make_prior_env, prior, env_id, eval_make)
        extractor_kwargs.update(prior=prior, prior_gain=float(prior_gain))
        if residual_bound is not None:
            extractor_kwargs.update(residual_bound=residual_bound)
    elif residual_bound is not None:
        raise ValueError("residual_bound bounds a residual: it needs a prior")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    train_kw, eval_kw = protocol_env_kwargs(env_kwargs, eval_env_kwargs, train_sites, eval_site,
                                            allow_test_sites=allow_test_sites)  # fmt: skip

    hp = {**PPO_DEFAULTS, **dict(algo_kwargs or {})}
    hp["n_steps"] = int(max(8, min(int(hp["n_steps"]), math.ceil(steps / envs))))
    hp["batch_size"] = int(max(8, min(int(hp["batch_size"]), hp["n_steps"] * envs)))
    tb = str(out / "tb") if importlib.util.find_spec("tensorboard") is not None else None

    venv = make_vec_env(envs, train_kw, seed=seed, masked=masked, env_id=env_id,
                        make_env=train_make)  # fmt: skip
    eval_env = None
    try:
        if masked:
            from sb3_contrib import MaskablePPO as Algo
            from sb3_contrib.common.maskable.callbacks import MaskableEvalCallback as Eval
        else:
            from stable_baselines3 import PPO as Algo
            from stable_baselines3.common.callbacks import EvalCallback as Eval
        pkw = policy_kwargs(cnn_size=cnn_size, kind=policy, grid_size=_grid_size(venv),
                            **extractor_kwargs)  # fmt: skip
        if separate_value:
            pkw["share_features_extractor"] = False
        model = Algo(
            "MultiInputPolicy",
            venv,
            policy_kwargs=pkw,
            seed=seed,
            device=device,
            tensorboard_log=tb,
            verbose=verbose,
            **hp,
        )
        if policy == "cells":
            init_cell_policy(model)
        warm: dict[str, float] | None = None
        if warm_start is not None:
            from agents.registry import make_bennu_env

            teacher_env = (make_bennu_env(env_id, **train_kw) if train_make is None
                           else train_make(**train_kw))  # fmt: skip
            try:
                warm = behaviour_clone(model, teacher_env, warm_start, steps=warm_start_steps,
                                       seed=seed + 20_000, progress=progress)  # fmt: skip
            finally:
                teacher_env.close()
        callbacks: list[Any] = []
        if checkpoint_freq > 0:
            callbacks.append(CheckpointCallback(
                save_freq=max(checkpoint_freq // envs, 1),
                save_path=str(out / "checkpoints"),
                name_prefix=algo,
            ))  # fmt: skip
        if eval_freq > 0 and eval_episodes > 0:
            eval_env = make_vec_env(1, eval_kw, seed=seed + 10_000, masked=masked,
                                    env_id=env_id, make_env=eval_make)  # fmt: skip
            callbacks.append(Eval(
                eval_env,
                n_eval_episodes=eval_episodes,
                eval_freq=max(eval_freq // envs, 1),
                best_model_save_path=str(out),
                log_path=str(out / "eval"),
                deterministic=True,
                verbose=verbose,
            ))  # fmt: skip
        if progress:
            callbacks.append(_Progress.make(steps))
        config = {
            "algo": algo,
            "steps": steps,
            "envs": envs,
            "seed": seed,
            "env_kwargs": train_kw,
            "eval_env_kwargs": eval_kw,
            "hyperparameters": hp,
            "cnn_size": cnn_size,
            "policy": policy,
            "separate_value": bool(separate_value),
            "prior": prior,
            "prior_gain": float(prior_gain) if prior is not None else None,
            "residual_bound": residual_bound,
            "perception_shift": list(perception_shift) if perception_shift else None,
            "warm_start": warm_start,
            "warm_start_steps": warm_start_steps if warm_start else 0,
            "warm_start_stats": warm,
            "device": str(model.device),
            "tensorboard": tb is not None,
        }
        (out / "train_config.json").write_text(json.dumps(config, indent=2, default=str) + "\n")
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps, callback=CallbackList(callbacks), tb_log_name=algo)
        seconds = time.perf_counter() - t0
        final = out / "final_model.zip"
        model.save(final)
    finally:
        venv.close()
        if eval_env is not None:
            eval_env.close()
    best = out / "best_model.zip"
    result = TrainResult(
        out=str(out),
        final_model=str(final),
        best_model=str(best) if best.exists() else None,
        algo=algo,
        steps=steps,
        seconds=seconds,
        device=str(model.device),
    )
    (out / "train_result.json").write_text(json.dumps(asdict(result), indent=2) + "\n")
    return result

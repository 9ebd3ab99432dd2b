"""Train a PPO landing policy on BennuHD-v0 and score it against the greedy selector.

    bennu-hd precompute runs/replay --scenes 64          # the fast replay store, once
    python examples/train_ppo.py --replay-dir runs/replay --steps 250000 --envs 4 --out runs/ppo \
        --warm-start greedy-uncertainty
    python examples/train_ppo.py --quick --out /tmp/ppo   # a few steps on a tiny live env

Trains on Nightingale, Kingfisher and Osprey, evaluates on the held-out Sandpiper every
``--eval-freq`` steps (``best_model.zip``), then benchmarks the final policy against the
greedy selector on Sandpiper scenes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.benchmark import markdown, run_benchmark
from agents.train import train_policy
from hd_gym.envs.config import QUICK_CONFIG


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/ppo"))
    ap.add_argument("--replay-dir", type=Path, default=None)
    ap.add_argument("--algo", default="maskable-ppo", choices=("ppo", "maskable-ppo"))
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--eval-episodes", type=int, default=50)
    ap.add_argument("--eval-freq", type=int, default=10_000)
    ap.add_argument(
        "--benchmark-episodes",
        type=int,
        default=50,
        help="validation scenes the trained policy is scored on (one episode each)",
    )
    ap.add_argument("--warm-start", default=None, help="imitate this agent first")
    ap.add_argument("--warm-start-steps", type=int, default=15_000)
    ap.add_argument("--quick", action="store_true", help="tiny live env, 16 steps (for tests)")
    args = ap.parse_args()

    env_kwargs: dict = {}
    if args.replay_dir is not None:
        env_kwargs.update(source="replay", replay_dir=str(args.replay_dir))
    extra: dict = {}
    if args.quick:
        env_kwargs.update(QUICK_CONFIG)
        args.steps, args.envs, args.eval_freq, args.eval_episodes = 16, 1, 8, 1
        args.benchmark_episodes = 1
        args.warm_start_steps = min(args.warm_start_steps, 16)
        extra = dict(cnn_size=16, checkpoint_freq=8, device="cpu",
                     algo_kwargs={"n_steps": 8, "batch_size": 8, "n_epochs": 1})  # fmt: skip
    res = train_policy(args.algo, steps=args.steps, envs=args.envs, out=args.out, seed=args.seed,
                       env_kwargs=env_kwargs, eval_freq=args.eval_freq,
                       eval_episodes=args.eval_episodes, warm_start=args.warm_start,
                       warm_start_steps=args.warm_start_steps,
                       **{"device": args.device, **extra})  # fmt: skip
    print(
        f"trained {res.algo} for {res.steps} steps in {res.seconds:.1f} s on {res.device}: "
        f"{res.final_model} (best: {res.best_model})"
    )
    # scored on the validation split: the test split is for the final table only
    bench = run_benchmark([f"{args.algo}:{res.final_model}", "greedy"], split="validation",
                          scenes=args.benchmark_episodes, episodes_per_scene=1, seed=10_000,
                          env_kwargs=env_kwargs, examples=0)  # fmt: skip
    print(markdown(bench), end="")


if __name__ == "__main__":
    main()

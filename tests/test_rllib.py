"""RLlib's PPO on the env (the ``[ray]`` extra) and the torch-only policy files it writes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from agents.policy import CellPolicyNet, space_spec
from agents.registry import TorchPolicyAgent, make_agent, parse_agent_list
from agents.rllib import RLLIB_MISSING, MaskInObservation, make_masked_env, save_policy
from tests.test_agents import FakeBennuEnv, G

FAKE = {"env_factory": "tests.test_agents:FakeBennuEnv"}


def _net(seed: int = 0) -> CellPolicyNet:
    torch.manual_seed(seed)
    net = CellPolicyNet(FakeBennuEnv().observation_space, grid_size=G)
    with torch.no_grad():  # the score conv starts near zero; make the logits distinct
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return net


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")
def test_the_mask_rides_in_the_observation() -> None:
    env = MaskInObservation(FakeBennuEnv())
    obs, _ = env.reset(seed=0)
    assert obs["action_mask"].dtype == np.float32
    np.testing.assert_array_equal(obs["action_mask"] > 0.5, env.unwrapped.action_masks())
    assert env.observation_space.contains(obs)
    check_env(env, skip_render_check=True)
    # the creator RLlib calls builds the same thing from a config dict
    made = make_masked_env({**FAKE, "sites": ("osprey",)})
    assert made.unwrapped.sites == ("osprey",) and "action_mask" in made.observation_space.spaces


def test_a_saved_policy_scores_like_its_net_and_obeys_the_mask(tmp_path: Path) -> None:
    net = _net()
    env = FakeBennuEnv()
    path = tmp_path / "p.pt"
    # RLlib's module names the net "net."; the file drops the prefix
    state = {f"net.{k}": v.numpy() for k, v in net.state_dict().items()}
    save_policy(path, state, env.observation_space, {"grid_size": G}, {"made_by": "test"})
    agent = make_agent(f"rllib-ppo:{path}")
    assert isinstance(agent, TorchPolicyAgent) and agent.provenance == {"made_by": "test"}
    obs, _ = env.reset(seed=1)
    batch = {k: torch.as_tensor(v[None]) for k, v in obs.items()}
    with torch.no_grad():
        ref = net(batch)[0][0].double().numpy()
    mask = env.action_masks()
    lg = agent.logits(obs, mask)[0]
    np.testing.assert_allclose(lg[mask], ref[mask], rtol=1e-6, atol=1e-6)
    assert np.all(np.isneginf(lg[~mask]))
    # deterministic: the best allowed cell, found by a plain loop
    best = max((i for i in range(G * G) if mask[i]), key=lambda i: ref[i])
    assert int(agent.predict(obs, action_masks=mask)[0]) == best
    # the same through the bound env's action_masks()
    agent.bind(env)
    assert int(agent.predict(obs)[0]) == best
    # forbid the net's own favourite: the runner-up is taken
    fav = int(np.argmax(ref))
    no_fav = np.ones(G * G, bool)
    no_fav[fav] = False
    second = int(np.argsort(ref)[-2])
    assert int(agent.predict(obs, action_masks=no_fav)[0]) == second
    agent.reset(seed=3)
    draws = {int(agent.predict(obs, deterministic=False)[0]) for _ in range(200)}
    assert draws and all(mask[a] for a in draws) and len(draws) > 1
    # a batch of two
    two = {k: np.stack([v, v]) for k, v in obs.items()}
    assert agent.predict(two, action_masks=np.stack([mask, mask]))[0].tolist() == [best, best]


def test_bad_policy_files_get_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no saved policy"):
        make_agent(f"rllib-ppo:{tmp_path / 'none.pt'}")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a policy file"):
        TorchPolicyAgent.load(junk)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(ValueError, match="bennu-hd-torch-policy-1"):
        TorchPolicyAgent.load(other)
    assert parse_agent_list("greedy, rllib-ppo:x.pt") == ["greedy", "rllib-ppo:x.pt"]
    with pytest.raises(ValueError, match="rllib-ppo:PATH"):
        parse_agent_list("rllib-ppo:")


def test_the_saved_spec_rebuilds_the_observation_space() -> None:
    from agents.policy import space_from_spec

    space = FakeBennuEnv().observation_space
    again = space_from_spec(space_spec(space))
    assert {k: v.shape for k, v in again.spaces.items()} == {
        k: v.shape for k, v in space.spaces.items()
    }
    assert again["safety"].dtype == np.uint8


def test_without_ray_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    from agents import rllib

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"bennu-hd\[ray\]"):
        rllib.require_rllib()
    assert "gymnasium==1.2.2" in RLLIB_MISSING


@pytest.mark.slow
def test_rllib_ppo_trains_resumes_and_refuses_the_test_site(tmp_path: Path) -> None:
    pytest.importorskip("ray.rllib")
    from agents.rllib import train_rllib

    kw = dict(env_kwargs={**FAKE, "sites": ("nightingale",)},
              eval_env_kwargs={**FAKE, "sites": ("osprey",)}, env_runners=0, envs_per_runner=2,
              eval_freq=128, eval_episodes=4, algo_kwargs={"n_steps": 32, "batch_size": 32},
              progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="test site"):
        train_rllib(steps=64, out=tmp_path / "x", **{**kw, "eval_env_kwargs": {
            **FAKE, "sites": ("sandpiper",)}})  # fmt: skip
    out = tmp_path / "run"
    res = train_rllib(steps=256, out=out, **kw)
    assert res.steps >= 256 and res.iterations == 4
    rows = (out / "evaluations.csv").read_text().splitlines()
    assert rows[0] == "iteration,steps,mean_return" and len(rows) == 3
    agent = make_agent(f"rllib-ppo:{res.best_policy}")
    assert agent.provenance["train_config"]["algo"] == "rllib-ppo"
    env = FakeBennuEnv()
    obs, _ = env.reset(seed=0)
    assert env.action_masks()[int(agent.predict(obs, action_masks=env.action_masks())[0])]
    # the same arguments resume from the checkpoint (nothing left to do); others are refused
    again = train_rllib(steps=256, out=out, **kw)
    assert again.iterations == 4 and again.best_eval == res.best_eval
    with pytest.raises(ValueError, match="another config"):
        train_rllib(steps=512, out=out, **{**kw, "eval_episodes": 5})
    cfg = json.loads((out / "train_config.json").read_text())
    assert cfg["env_kwargs"]["sites"] == ["nightingale"]


@pytest.mark.slow
def test_cli_trains_on_a_local_ray_cluster_and_benchmarks_the_policy(tmp_path: Path) -> None:
    """Remote env runners on a local Ray, the real env on a tiny replay store."""
    pytest.importorskip("ray.rllib")
    from hd_gym.cli import main
    from hd_gym.envs import precompute as pc
    from hd_gym.envs.config import make_config
    from tests.test_benchmark import TINY

    stores = {}
    for split in ("train", "validation"):
        stores[split] = tmp_path / split
        pc.precompute(stores[split], split=split, scenes_per_site=1, config=make_config(TINY),
                      progress=False)  # fmt: skip
    env_args = [a for k, v in TINY.items() for a in ("--env", f"{k}={v!r}")]
    out = tmp_path / "rl"
    assert main(["train-policy", "--algo", "rllib-ppo", "--ray", "--envs", "1", "--steps",
                 "512", "--out", str(out), "--replay-dir", str(stores["train"]),
                 "--eval-replay-dir", str(stores["validation"]), "--eval-freq", "256",
                 "--eval-episodes", "3", "--no-progress", *env_args]) == 0  # fmt: skip
    cfg = json.loads((out / "train_config.json").read_text())
    assert cfg["env_runners"] == 1 and cfg["env_kwargs"]["replay_dir"] == str(stores["train"])
    policy = out / "best_policy.pt"
    assert policy.is_file()
    report = tmp_path / "bench.json"
    assert main(["benchmark", "--split", "validation", "--replay-dir", str(stores["validation"]),
                 "--agents", f"greedy,rllib-ppo:{policy}", "--episodes-per-scene", "2",
                 "--json", str(report), "--no-progress", *env_args]) == 0  # fmt: skip
    from agents.benchmark import load_json

    res = load_json(report)
    name = f"rllib-ppo:{policy}"
    assert set(res.summary) == {"greedy", name} and res.scenes_identical
    assert len(res.records[name]) == 2  # one validation scene, two episodes

"""A bounded residual policy stays within its bound of the heuristic it is built on.

The reference is the heuristic's own scores, computed by the selector from the observation
(:func:`agents.prior.prior_selector`), not read back from the policy: every action logit must
lie within ``B`` of ``prior_gain x score``, and the deterministic pick must be an allowed cell
whose score is within ``2 B / prior_gain`` of the best allowed one, however large the learnt
residual is made. The same residual without the bound breaks that (so the check can fail).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents.prior import add_prior, prior_selector
from agents.registry import make_agent
from tests.test_agents import FakeBennuEnv, G

pytest.importorskip("sb3_contrib")

GAIN, BOUND = 20.0, 0.5


def _train(tmp_path, bound: float | None, lr: float = 3e-3) -> str:
    from agents.train import train_policy

    res = train_policy("maskable-ppo", steps=64, envs=1, out=tmp_path / f"run_{bound}", seed=0,
                       make_env=FakeBennuEnv, eval_freq=0, checkpoint_freq=0, progress=False,
                       device="cpu", prior="greedy-mean", prior_gain=GAIN,
                       residual_bound=bound, algo_kwargs={"learning_rate": lr})  # fmt: skip
    return res.final_model


def _inflate(model) -> None:
    """Make the learnt residual huge and cell-dependent (what long training could reach)."""
    ext = model.policy.features_extractor
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        ext.score.weight.copy_(50.0 * torch.randn(ext.score.weight.shape, generator=g))
        ext.score.bias.fill_(3.0)


def _check(model, bound: float | None) -> tuple[int, int]:
    """(violations of the bound, picks that differ from the heuristic) over 40 views."""
    env = FakeBennuEnv()
    sel = prior_selector("greedy-mean", env=env)
    bad = differ = 0
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        mask = env.action_masks()
        want = np.asarray(sel.scores(obs), np.float64).reshape(-1)  # the independent reference
        o = add_prior(obs, sel)
        t, _ = model.policy.obs_to_tensor(o)
        with torch.no_grad():
            logits = model.policy.get_distribution(t).distribution.logits[0].double().numpy()
        pick = int(model.predict(o, deterministic=True, action_masks=mask)[0])
        best = want[mask].max()
        b = math.inf if bound is None else bound
        # softmax logits are shifted by a constant per view: compare up to that shift
        r = logits - GAIN * want
        r = r - (r.max() + r.min()) / 2
        bad += int(np.any(np.abs(r[mask]) > b + 1e-4) or want[pick] < best - 2 * b / GAIN - 1e-6)
        differ += int(pick != int(np.argmax(np.where(mask, want, -np.inf))))
    return bad, differ


def test_a_bounded_residual_keeps_its_picks_among_the_heuristics_near_ties(tmp_path) -> None:
    from sb3_contrib import MaskablePPO

    model = MaskablePPO.load(_train(tmp_path, BOUND), device="cpu")
    head = model.policy.action_net.weight.detach()
    n = G * G
    torch.testing.assert_close(head[:, :n], torch.eye(n))  # frozen: trained, still identity
    assert not head[:, n:].abs().sum()
    ext = model.policy.features_extractor
    assert ext.residual_bound == BOUND
    assert float(ext.log_prior_gain.exp()) == pytest.approx(GAIN)  # fixed, not learnt
    assert "log_prior_gain" not in dict(ext.named_parameters())
    _inflate(model)
    bad, differ = _check(model, BOUND)
    assert bad == 0
    assert differ > 0  # the residual is live: it re-ranks some near-ties

    free = MaskablePPO.load(_train(tmp_path, None), device="cpu")
    _inflate(free)
    assert _check(free, BOUND)[0] > 0  # the same residual unbounded leaves the heuristic


def test_a_bounded_policy_flies_through_the_registry_and_records_its_bound(tmp_path) -> None:
    import json

    path = _train(tmp_path, BOUND)
    cfg = json.loads((tmp_path / f"run_{BOUND}" / "train_config.json").read_text())
    assert cfg["residual_bound"] == BOUND and cfg["prior"] == "greedy-mean"
    env = FakeBennuEnv()
    agent = make_agent(f"maskable-ppo:{path}", env=env)
    obs, _ = env.reset(seed=3)
    assert 0 <= int(agent.predict(obs, action_masks=env.action_masks())[0]) < G * G


@pytest.mark.parametrize("bound", [0.0, -1.0, math.inf, math.nan, True])
def test_bad_bounds_are_refused(bound) -> None:
    from agents.policy import BennuCellScores
    from agents.prior import PriorInObservation

    space = PriorInObservation(FakeBennuEnv(), "greedy-mean").observation_space
    with pytest.raises(ValueError, match="residual_bound"):
        BennuCellScores(space, grid_size=G, prior="greedy-mean", residual_bound=bound)


def test_a_bound_without_a_prior_is_refused() -> None:
    from agents.policy import BennuCellScores
    from agents.train import train_policy

    with pytest.raises(ValueError, match="needs a prior"):
        BennuCellScores(FakeBennuEnv().observation_space, grid_size=G, residual_bound=1.0)
    with pytest.raises(ValueError, match="needs a prior"):
        train_policy("maskable-ppo", steps=8, envs=1, out="unused", make_env=FakeBennuEnv,
                     residual_bound=1.0)  # fmt: skip


def test_train_policy_cli_takes_a_residual_bound() -> None:
    import argparse

    from agents.cli import add_parsers

    ap = argparse.ArgumentParser()
    add_parsers(ap.add_subparsers(dest="command", required=True))
    args = ap.parse_args(["train-policy", "--out", "r", "--prior", "lcb", "--residual-bound", "2"])
    assert args.residual_bound == 2.0 and args.prior == "lcb"
    assert ap.parse_args(["train-policy", "--out", "r"]).residual_bound is None

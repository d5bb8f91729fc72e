"""Policy exports keep the greedy actions (half precision, int8 large matrices)."""

from pathlib import Path

import numpy as np
import torch

from agents import export
from agents.testing import GridChaseEnv
from agents.train import load_agent, train
from tests.test_agents_train import small_config


def test_exports_act_like_the_trained_agent(tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "run"
    train(GridChaseEnv, small_config(300), out)
    env = GridChaseEnv()
    full, _ = load_agent(out, env.observation_space, env.action_space)
    # Quantize every matrix of the small test network (the threshold is for Model-1's).
    monkeypatch.setattr(export, "QUANTIZE_MIN_ELEMENTS", 1)
    half = export.export_policy(out, tmp_path / "half.pt")
    int8 = export.export_policy(out, tmp_path / "int8.pt", quantize=True)
    assert int8.stat().st_size < half.stat().st_size
    agree = {"half": 0, "int8": 0}
    n = 300
    agents = {k: load_agent(p, env.observation_space, env.action_space)[0]
              for k, p in (("half", half), ("int8", int8))}
    for _ in range(n):
        obs = env.observation_space.sample()
        obs = {k: np.asarray(v) for k, v in obs.items()}
        a = full.act(obs)
        for k, ag in agents.items():
            agree[k] += ag.act(obs) == a
    assert agree["half"] >= 0.99 * n and agree["int8"] >= 0.95 * n
    payload = torch.load(int8, weights_only=True)
    assert payload["agent"]["optimizer"] is None and payload["agent"]["q_int8"]

"""The shipped Chapter VI Model-1 policy (agents/pretrained/ch6-model1.pt, trained by this
code: `counterdrone train thesis/ch6-model1 --out runs/ch6-model1`, best checkpoint exported
with int8 rows by agents.export; see docs/results.md)."""

import json
import os
import subprocess
import sys

import pytest

from scenarios.training import PRETRAINED_DIR


def _evaluate(source: str, episodes: int, scenario: str | None = None,
              env: dict[str, str] | None = None) -> dict:
    """`counterdrone evaluate SOURCE --episodes N [--scenario S] --json`, its summary."""
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "evaluate", source,
                          *(["--scenario", scenario] if scenario else []),
                          "--episodes", str(episodes), "--json"],
                         capture_output=True, text=True, check=True, env=env)
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_shipped_policy_is_small_and_catches():
    path = PRETRAINED_DIR / "ch6-model1.pt"
    assert path.stat().st_size < 10e6
    out = _evaluate("pretrained:ch6-model1", 5)
    assert out["scenario"] == "thesis/ch6-model1"
    assert out["success_rate"] == 1.0 and out["mean_steps"] <= 12


@pytest.mark.slow
def test_shipped_policy_passes_100_episodes():
    out = _evaluate("pretrained:ch6-model1", 100)
    assert out["success_rate"] >= 0.95 and out["mean_steps"] <= 12


def test_shipped_checkpoint_from_before_the_channel_axis_acts_as_before():
    """The shipped file stores the (144, 256) image shape of its training; it loads into the
    env's (1, 144, 256) space and its Q-values on real observations are the network's on the
    same images without the channel axis, bit for bit (the same actions)."""
    import numpy as np
    import torch

    from agents.checkpoint import load_checkpoint
    from agents.networks import JNN
    from agents.train import load_agent
    from sim_bridge.envs.thesis import Counter3DEnv

    path = PRETRAINED_DIR / "ch6-model1.pt"
    assert list(load_checkpoint(path)["image_shape"]) == [144, 256]
    env = Counter3DEnv("thesis/ch6-model1")
    obs, _ = env.reset(seed=11)
    observations = [obs]
    for a in (0, 0, 2, 4):
        obs, *_ = env.step(a)
        observations.append(obs)
    env.close()
    agent, _ = load_agent(path, env.observation_space, env.action_space)
    old = JNN((144, 256), 4, 5, agent.q.config)
    old.load_state_dict(agent.q.state_dict())
    images = np.stack([o["image"] for o in observations])
    scalars = torch.as_tensor(np.stack([o["scalars"] for o in observations]))
    assert images.shape == (5, 1, 144, 256)
    with torch.no_grad():
        q_new = agent.q(torch.as_tensor(images), scalars)
        q_old = old(torch.as_tensor(images[:, 0]), scalars)
    assert torch.equal(q_new, q_old)
    assert [agent.act(o) for o in observations] == q_old.argmax(dim=1).tolist()


def test_shipped_navigation_policy_is_small_and_reaches_the_goal():
    """The Chapter IV policy (agents/pretrained/ch4-nav.pt, trained on two random drones,
    docs/results.md) loads by its pretrained: name and flies to the goal with one and with
    two random drones."""
    from scenarios.training import resolve_source

    path = PRETRAINED_DIR / "ch4-nav.pt"
    assert resolve_source("pretrained:ch4-nav") == str(path)
    assert path.stat().st_size < 2e6
    for scenario in ("thesis/ch4-nav-2drones", "thesis/ch4-nav-1drones"):
        out = _evaluate("pretrained:ch4-nav", 3, scenario)
        assert out["scenario"] == scenario
        assert out["success_rate"] >= 2 / 3 and out["outcomes"].get("goal", 0) >= 2


def test_a_checkpoint_trained_in_bf16_acts_on_a_cpu_without_bf16(monkeypatch, tmp_path):
    """A policy trained with --dqn.precision bf16 on a CPU with AMX (as the first
    pretrained:ch4-nav was) evaluated on one without bf16 (an AMD EPYC without AVX512, say)
    must not fail: it acts in fp32 on the fp32 weights every checkpoint holds."""
    import agents.train as train
    from agents.checkpoint import load_checkpoint, save_checkpoint
    from scenarios.training import make_env

    payload = load_checkpoint(PRETRAINED_DIR / "ch4-nav.pt")
    payload["config"]["dqn"]["precision"] = "bf16"
    path = tmp_path / "bf16.pt"
    save_checkpoint(path, payload)
    monkeypatch.setattr(train, "bf16_supported", lambda: False)
    env = make_env("thesis/ch4-nav-2drones")
    try:
        agent, _ = train.load_agent(path, env.observation_space, env.action_space)
        obs, _ = env.reset(seed=0)
        assert agent.precision == "fp32" and agent.act(obs, 0.0) in range(5)
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["thesis/ch4-nav-1drones", "thesis/ch4-nav-2drones"])
def test_shipped_navigation_policy_passes_100_episodes(scenario):
    """Table IV-3 at the issue's bound (measured 97 % with one random drone and with two)."""
    assert _evaluate("pretrained:ch4-nav", 100, scenario)["success_rate"] >= 0.95


ONE_THREAD = {**os.environ, "OMP_NUM_THREADS": "1"}


def test_shipped_drl3d_policy_catches_and_its_evaluation_is_recorded():
    """The Chapter VII DRL-3D policy (agents/pretrained/ch7-drl3d.pt: Model-1's weights trained
    on the thesis/ch7-3d-train mix, docs/results.md) loads by its pretrained: name, catches the
    stationary target, and its shipped evaluation is the three Chapter VII presets'."""
    from scenarios.training import resolve_source

    path = PRETRAINED_DIR / "ch7-drl3d.pt"
    assert resolve_source("pretrained:ch7-drl3d") == str(path)
    assert path.stat().st_size < 10e6
    recorded = json.loads((PRETRAINED_DIR / "ch7-drl3d.eval.json").read_text())
    assert set(recorded) == {f"thesis/ch7-3d-{p}" for p in ("stationary", "moving", "obstacle")}
    assert all(r["episodes"] == 100 for r in recorded.values())
    out = _evaluate("pretrained:ch7-drl3d", 3, "thesis/ch7-3d-stationary", ONE_THREAD)
    assert out["outcomes"].get("caught", 0) == 3


@pytest.mark.slow
def test_shipped_drl3d_policy_reaches_the_thesis_rows():
    """Tables VII-3 / VII-4: 100 greedy episodes per preset (measured 100 / 84 / 100 %)."""
    need = {"stationary": 0.93, "moving": 0.56, "obstacle": 0.72}
    got = {p: _evaluate("pretrained:ch7-drl3d", 100, f"thesis/ch7-3d-{p}",
                     ONE_THREAD)["success_rate"]
           for p in need}
    assert all(got[p] >= need[p] for p in need), got

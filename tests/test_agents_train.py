"""Training loop, run folder, resume after a kill, evaluation summary, CLI entry points."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.checkpoint import load_checkpoint
from agents.dqn import DQNConfig, EpsilonSchedule
from agents.replay import ReplayConfig
from agents.testing import (
    GridChaseConfig,
    GridChaseEnv,
    expert_action,
    make_grid_chase,
    torch_threads,
)
from agents.train import (
    TrainConfig,
    config_to_dict,
    evaluate,
    load_agent,
    main_evaluate,
    main_train,
    train,
)


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    with torch_threads(1):
        yield


def small_config(steps: int = 400, **kw: Any) -> TrainConfig:
    base = TrainConfig(
        scenario="grid",
        total_steps=steps,
        seed=3,
        eval_interval=200,
        eval_episodes=5,
        checkpoint_interval=100,
        progress=False,
        dqn=DQNConfig(lr=1e-3, target_update=0.01, batch_size=16),
        replay=ReplayConfig(capacity=1000, beta_steps=steps),
        epsilon=EpsilonSchedule(anneal_steps=steps // 2, warmup_steps=50),
    )
    return TrainConfig(**{**base.__dict__, **kw})


class _StripInfo(gym.Wrapper):
    """Drops info keys, to check the time fallbacks of evaluate."""

    def __init__(self, env: gym.Env, keys: tuple[str, ...]) -> None:
        super().__init__(env)
        self.keys = keys

    def step(self, action: Any) -> Any:
        obs, r, te, tr, info = self.env.step(action)
        return obs, r, te, tr, {k: v for k, v in info.items() if k not in self.keys}


def test_evaluate_summary_of_the_expert() -> None:
    env = GridChaseEnv()
    distances = []
    for ep in range(20):
        env.reset(seed=100 + ep)
        distances.append(env.manhattan())
    result = evaluate(expert_action, GridChaseEnv(), 20, seed=100)
    assert result["success_rate"] == 1.0
    assert result["mean_steps"] == pytest.approx(np.mean(distances))
    # return of a d-step catch: 10 - (d - 1)
    assert result["mean_return"] == pytest.approx(np.mean([11 - d for d in distances]))
    assert result["max_return"] == 11 - min(distances)
    assert result["min_return"] == 11 - max(distances)
    t = result["time_to_catch_s"]
    assert (t["best"], t["worst"]) == (0.5 * min(distances), 0.5 * max(distances))
    assert t["median"] == pytest.approx(0.5 * float(np.median(distances)))
    assert result["outcomes"] == {"caught": 20} and result["crash_categories"] == {}


def test_evaluate_counts_crashes_and_time_fallbacks() -> None:
    result = evaluate(lambda obs: 0, GridChaseEnv(), 30, seed=0)  # always up
    outcomes = result["outcomes"]
    assert set(outcomes) <= {"caught", "geofence"} and sum(outcomes.values()) == 30
    assert result["crash_categories"] == {"geofence": outcomes["geofence"]}
    assert result["success_rate"] == pytest.approx(outcomes.get("caught", 0) / 30)
    by_sim_time = evaluate(expert_action, _StripInfo(GridChaseEnv(), ("step_period_s",)), 5, 100)
    by_steps = evaluate(
        expert_action, _StripInfo(GridChaseEnv(), ("step_period_s", "sim_time")), 5, 100
    )
    with_period = evaluate(expert_action, GridChaseEnv(), 5, 100)
    assert by_sim_time["time_to_catch_s"] == with_period["time_to_catch_s"]
    assert by_steps["time_to_catch_s"]["worst"] == 2 * with_period["time_to_catch_s"]["worst"]


def _rows(path: Path, drop_col: str | None = None) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if drop_col:
        for r in rows:
            r.pop(drop_col)
    return rows


def test_run_folder_contents(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = train(GridChaseEnv, small_config(300), out)
    assert result.steps == 300
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["total_steps"] == 300 and cfg["dqn"]["lr"] == 1e-3
    metrics = _rows(out / "metrics.csv")
    assert len(metrics) == result.episodes
    assert list(metrics[0]) == [
        "episode", "step", "return", "steps", "outcome", "crash_category", "epsilon",
        "wall_time_s",
    ]
    assert sum(int(r["steps"]) for r in metrics) == 300
    rewards = _rows(out / "rewards.csv")
    assert len(rewards) == 300
    # per-episode return is the sum of that episode's per-step rewards
    first = [float(r["reward"]) for r in rewards if r["episode"] == "0"]
    assert float(metrics[0]["return"]) == pytest.approx(sum(first))
    assert float(metrics[0]["epsilon"]) == 1.0  # warm-up
    evals = _rows(out / "evaluations.csv")
    # one at the first episode end past step 200 (episodes last <= 20 steps), one at the end
    assert len(evals) == 2 and 200 <= int(evals[0]["step"]) < 220
    assert int(evals[-1]["step"]) == 300
    for name in ("last.pt", "best.pt", "replay-000000300.npz"):
        assert (out / "checkpoints" / name).is_file()
    assert len(list((out / "checkpoints").glob("replay-*.npz"))) == 1
    assert not list(out.rglob("*.tmp"))
    payload = load_checkpoint(out / "checkpoints" / "last.pt")
    assert payload["loop"]["finished"] and payload["loop"]["step"] == 300


KILL_SCRIPT = """
import json, os, signal, sys
import agents.train as T
from agents.testing import GridChaseEnv

config = T.config_from_dict(T.TrainConfig, json.loads(open(sys.argv[1]).read()))
mode = sys.argv[3]
saves = []


def kill_at_step(step, episode):
    if mode == "step" and step == 290:
        os.kill(os.getpid(), signal.SIGKILL)


real_save = T.save_checkpoint


def save(path, payload):
    # 'save': die after the replay of the second last-checkpoint is written, before last.pt
    if path.name == "last.pt":
        saves.append(path)
        if mode == "save" and len(saves) == 2:
            os.kill(os.getpid(), signal.SIGKILL)
    real_save(path, payload)


T.save_checkpoint = save
T.train(GridChaseEnv, config, sys.argv[2], callback=kill_at_step)
"""


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[torch.Tensor]]:
    out = tmp_path_factory.mktemp("whole") / "run"
    with torch_threads(1):
        result = train(GridChaseEnv, small_config(400), out)
    return out, [p.detach().clone() for p in result.agent.q.parameters()]


@pytest.mark.parametrize("mode", ["step", "save"])
def test_killed_run_resumes_to_the_same_result(
    tmp_path: Path, mode: str, uninterrupted: tuple[Path, list[torch.Tensor]]
) -> None:
    whole_dir, whole_params = uninterrupted
    cfg = small_config(400)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(config_to_dict(cfg)))
    out = tmp_path / "killed"
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run(
        [sys.executable, "-c", KILL_SCRIPT, str(cfg_file), str(out), mode],
        cwd=root, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    saved = load_checkpoint(out / "checkpoints" / "last.pt")["loop"]
    assert not saved["finished"]
    if mode == "step":
        assert 200 <= saved["step"] < 290
    else:  # killed between writing the second replay file and its last.pt
        assert 100 <= saved["step"] < 200
        assert len(list((out / "checkpoints").glob("replay-*.npz"))) == 2
    resumed = train(GridChaseEnv, cfg, out)
    assert resumed.steps == 400
    for a, b in zip(whole_params, resumed.agent.q.parameters(), strict=True):
        assert torch.equal(a, b)
    assert _rows(whole_dir / "metrics.csv", "wall_time_s") == _rows(
        out / "metrics.csv", "wall_time_s"
    )
    for name in ("rewards.csv", "evaluations.csv"):
        assert _rows(whole_dir / name) == _rows(out / name)
    assert [p.name for p in (out / "checkpoints").glob("replay-*.npz")] == [
        "replay-000000400.npz"
    ]
    with pytest.raises(ValueError, match="another config"):
        train(GridChaseEnv, small_config(400, seed=4), out)


def test_tensorboard_scalars_match_the_csv_logs(tmp_path: Path) -> None:
    """With ``tensorboard`` the run writes event files whose per-episode returns and
    evaluation figures are those of metrics.csv and evaluations.csv; resuming with it on
    (the run was started without) is allowed and the figures continue."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    train(GridChaseEnv, small_config(300, total_steps=200), out)
    train(GridChaseEnv, small_config(300, tensorboard=True), out)  # resumes at 200
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"episode/return", "episode/steps", "episode/success_rate_100", "episode/epsilon",
            "eval/success_rate", "eval/mean_return", "loss/loss", "loss/td_loss"} <= tags
    metrics = [r for r in _rows(out / "metrics.csv") if int(r["step"]) > 200]
    logged = acc.Scalars("episode/return")
    assert [e.step for e in logged] == [int(r["step"]) for r in metrics]
    assert [e.value for e in logged] == pytest.approx([float(r["return"]) for r in metrics],
                                                      rel=1e-5)
    evals = [r for r in _rows(out / "evaluations.csv") if int(r["step"]) > 200]
    assert [e.value for e in acc.Scalars("eval/success_rate")] == pytest.approx(
        [float(r["success_rate"]) for r in evals])


def test_tensorboard_missing_is_a_clear_error(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_tensorboard(name: str, *args: Any, **kw: Any) -> Any:
        if name.startswith("torch.utils.tensorboard"):
            raise ImportError("No module named 'tensorboard'")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_tensorboard)
    with pytest.raises(RuntimeError, match="needs the tensorboard package"):
        train(GridChaseEnv, small_config(50, tensorboard=True), tmp_path / "run")


def test_cli_entry_points(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    argv = [
        "grid", "--out", str(out), "--steps", "200", "--seed", "5", "--no-progress",
        "--dqn.lr", "0.001", "--epsilon.warmup_steps", "50", "--replay.capacity", "500",
        "--eval_interval", "0", "--eval_episodes", "3", "--network.dueling_type", "max",
        "--transfer.freeze", "head", "dense3", "--json",
    ]
    assert main_train(argv, make_grid_chase) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 200 and summary["last_eval"]["episodes"] == 3
    assert summary["demonstrations"] == 0  # none given
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["scenario"] == "grid" and cfg["seed"] == 5 and cfg["dqn"]["lr"] == 0.001
    assert cfg["epsilon"]["warmup_steps"] == 50 and cfg["replay"]["capacity"] == 500
    assert cfg["network"]["dueling_type"] == "max"
    assert cfg["transfer"]["freeze"] == ["head", "dense3"]
    assert main_evaluate([str(out), "--episodes", "7", "--json"], make_grid_chase) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["episodes"] == 7 and result["scenario"] == "grid"
    for key in ("success_rate", "mean_return", "max_return", "min_return", "mean_steps",
                "time_to_catch_s", "outcomes", "crash_categories"):
        assert key in result
    assert set(result["time_to_catch_s"]) == {"best", "median", "worst"}
    assert sum(result["outcomes"].values()) == 7
    # the same numbers from the checkpoint file and the python API
    agent, _ = load_agent(out / "checkpoints" / "last.pt", *_spaces())
    again = evaluate(agent, GridChaseEnv(), 7, seed=1_000_000)
    main_evaluate([str(out), "--which", "last", "--episodes", "7", "--json"], make_grid_chase)
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["mean_return"] == again["mean_return"]


def _spaces() -> tuple[gym.Space, gym.Space]:
    env = GridChaseEnv()
    return env.observation_space, env.action_space


def test_ddqn_dueling_per_learns_the_grid_chase(tmp_path: Path) -> None:
    # 4x4 grid: with these settings seeds 0-3 all reached 100 % greedy success at the optimal
    # mean steps (+0.06 at most) in 3,000 steps, ~30 s each on the dev machine; on the 5x5 grid
    # 3,000 steps gave 74-98 %, too close to the bound to be a stable test.
    def make() -> GridChaseEnv:
        return GridChaseEnv(GridChaseConfig(size=4))

    cfg = TrainConfig(
        scenario="grid", total_steps=3000, seed=0, eval_interval=1000, eval_episodes=50,
        checkpoint_interval=1000, progress=False,
        dqn=DQNConfig(lr=1e-3, target_update=0.01, batch_size=32),
        replay=ReplayConfig(capacity=10_000, beta_steps=3000),
        epsilon=EpsilonSchedule(anneal_steps=1500, warmup_steps=200, end=0.05),
    )
    result = train(make, cfg, tmp_path / "learn")
    expert = evaluate(expert_action, make(), 100, seed=2_000)
    learned = evaluate(result.agent, make(), 100, seed=2_000)
    assert expert["success_rate"] == 1.0
    assert learned["success_rate"] >= 0.95
    assert learned["mean_steps"] <= expert["mean_steps"] + 0.3

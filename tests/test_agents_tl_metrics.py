"""Transfer-learning metrics over hand-made run folders (agents/tl_metrics.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agents.tl_metrics import compare, training_curve

HEADER = "episode,step,return,steps,outcome,crash_category,epsilon,wall_time_s\n"


def _run(folder: Path, returns: list[float], outcomes: list[str],
         evals: list[tuple[int, float, float]]) -> Path:
    folder.mkdir(parents=True)
    lines, step = [HEADER], 0
    for i, (ret, out) in enumerate(zip(returns, outcomes, strict=True)):
        step += 10
        lines.append(f"{i},{step},{ret},10,{out},,1,0\n")
    (folder / "metrics.csv").write_text("".join(lines))
    (folder / "evaluations.csv").write_text(
        "step,episode,success_rate,mean_return,mean_steps\n"
        + "".join(f"{s},0,{rate},{ret},10\n" for s, rate, ret in evals))
    return folder


def test_training_curve_is_the_moving_mean_at_episode_ends(tmp_path: Path) -> None:
    run = _run(tmp_path / "a", [0.0, 10.0, 20.0, 30.0], ["crash"] * 4, [(40, 0.0, 0.0)])
    assert training_curve(run, 2) == [(20, 5.0), (30, 15.0), (40, 25.0)]
    assert training_curve(run, 1)[0] == (10, 0.0)
    with pytest.raises(ValueError, match="window"):
        training_curve(run, 0)


def test_jump_start_threshold_asymptote_and_crashes(tmp_path: Path) -> None:
    # scratch: -100 x 4, then climbs 20 per episode; transfer: starts at -60, climbs 40.
    scratch = _run(tmp_path / "s", [-100.0] * 4 + [-80.0 + 20 * k for k in range(12)],
                   ["crash"] * 10 + ["caught"] * 6, [(50, 0.0, -100.0), (160, 0.9, 150.0)])
    transfer = _run(tmp_path / "t", [-60.0 + 40 * k for k in range(8)],
                    ["crash"] * 3 + ["caught"] * 5, [(50, 0.2, 20.0), (80, 0.8, 180.0)])
    out = compare(scratch, transfer, window=2, threshold=100.0, success=0.8)
    assert out["jump_start_curve"] == pytest.approx((-60 + -20) / 2 - (-100.0))
    assert out["jump_start_first_eval"] == pytest.approx(120.0)
    # scratch curve >= 100 first at the episodes returning (100, 120): the 15th, step 150
    assert out["scratch"]["time_to_threshold_steps"] == 150
    # transfer: (100, 140) at the 6th episode, step 60
    assert out["transfer"]["time_to_threshold_steps"] == 60
    assert out["time_to_threshold_shorter"] is True
    assert out["scratch"]["eval_time_to_success_steps"] == 160
    assert out["transfer"]["eval_time_to_success_steps"] == 80
    assert out["crashed_episodes_change"] == 3 - 10
    assert out["transfer"]["crashed_share"] == pytest.approx(3 / 8)


def test_never_reaching_the_threshold_and_the_cli(tmp_path: Path) -> None:
    flat = _run(tmp_path / "flat", [-100.0] * 5, ["crash"] * 5, [(50, 0.0, -100.0)])
    up = _run(tmp_path / "up", [-100.0, 200.0, 200.0], ["crash", "caught", "caught"],
              [(30, 1.0, 200.0)])
    out = compare(flat, up, window=2)
    assert out["scratch"]["time_to_threshold_steps"] is None
    assert out["time_to_threshold_shorter"] is True
    assert compare(up, flat, window=2)["time_to_threshold_shorter"] is None
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "transfer-metrics", str(flat),
                          str(up), "--window", "2", "--json"], capture_output=True, text=True,
                         check=True)
    assert json.loads(res.stdout.strip().splitlines()[-1])["transfer"]["episodes"] == 3
    bad = subprocess.run([sys.executable, "-m", "scenarios.cli", "transfer-metrics",
                          str(tmp_path / "nope"), str(up)], capture_output=True, text=True)
    assert bad.returncode != 0 and "no such file" in bad.stderr

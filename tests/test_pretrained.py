"""The shipped Chapter VI Model-1 policy (agents/pretrained/ch6-model1.pt, trained by this
code: `counterdrone train thesis/ch6-model1 --out runs/ch6-model1`, best checkpoint exported
with int8 rows by agents.export; see docs/results.md)."""

import json
import subprocess
import sys

import pytest

from scenarios.training import PRETRAINED_DIR


def _evaluate(episodes: int) -> dict:
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "evaluate",
                          "pretrained:ch6-model1", "--episodes", str(episodes), "--json"],
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_shipped_policy_is_small_and_catches():
    path = PRETRAINED_DIR / "ch6-model1.pt"
    assert path.stat().st_size < 10e6
    out = _evaluate(5)
    assert out["scenario"] == "thesis/ch6-model1"
    assert out["success_rate"] == 1.0 and out["mean_steps"] <= 12


@pytest.mark.slow
def test_shipped_policy_passes_100_episodes():
    out = _evaluate(100)
    assert out["success_rate"] >= 0.95 and out["mean_steps"] <= 12

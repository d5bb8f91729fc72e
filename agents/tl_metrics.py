"""Transfer-learning metrics of two training runs (Taylor & Stone 2009; thesis Figure II-13,
Figures V-11 and V-17): a run from scratch against a run started by transfer.

From each run's ``metrics.csv`` (one row per training episode) the *training curve* is the mean
return of the last ``window`` episodes against the env step at each episode's end, the curve
the thesis reads its metrics off (Figure V-17: "TL starts training with mean reward around -85
while the training without TL is worse, around -120 ... reaches a pre-specified performance
level faster (at around 10K steps)"); from ``evaluations.csv`` the greedy evaluations.

- jump-start: transfer minus scratch, of the first point of the training curve (the mean of the
  first ``window`` episodes) and of the first evaluation's mean return;
- time to threshold: the first step at which the training curve reaches ``threshold`` (and at
  which an evaluation's success rate reaches ``success``), None when never;
- asymptotic performance: the last point of the training curve and the last evaluation;
- crashed training episodes: count and share (outcome ``crash`` or ``geofence``).
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

CRASH_OUTCOMES = ("crash", "geofence")


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (not a training run folder?)")
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def training_curve(run: str | Path, window: int = 20) -> list[tuple[int, float]]:
    """(step, mean return of the last ``window`` episodes) at each episode's end, from the
    ``window``-th episode on."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    rows = _rows(Path(run) / "metrics.csv")
    returns = [float(r["return"]) for r in rows]
    steps = [int(r["step"]) for r in rows]
    out = []
    total = 0.0
    for i, ret in enumerate(returns):
        total += ret
        if i >= window:
            total -= returns[i - window]
        if i >= window - 1:
            out.append((steps[i], total / window))
    return out


def _first(points: Sequence[tuple[int, float]], level: float) -> int | None:
    return next((s for s, v in points if v >= level), None)


def run_summary(run: str | Path, window: int = 20, threshold: float = 100.0,
                success: float = 0.8) -> dict[str, Any]:
    """The metrics of one run on its own."""
    run = Path(run)
    curve = training_curve(run, window)
    rows = _rows(run / "metrics.csv")
    evals = _rows(run / "evaluations.csv")
    crashed = sum(r["outcome"] in CRASH_OUTCOMES for r in rows)
    ev = [(int(r["step"]), float(r["success_rate"]), float(r["mean_return"])) for r in evals]
    return {
        "run": str(run),
        "episodes": len(rows),
        "steps": int(rows[-1]["step"]) if rows else 0,
        "first_curve_point": curve[0][1] if curve else None,
        "last_curve_point": curve[-1][1] if curve else None,
        "time_to_threshold_steps": _first(curve, threshold),
        "first_eval_mean_return": ev[0][2] if ev else None,
        "first_eval_success_rate": ev[0][1] if ev else None,
        "last_eval_success_rate": ev[-1][1] if ev else None,
        "eval_time_to_success_steps": next((s for s, rate, _ in ev if rate >= success), None),
        "crashed_episodes": crashed,
        "crashed_share": crashed / len(rows) if rows else None,
    }


def compare(scratch: str | Path, transfer: str | Path, window: int = 20,
            threshold: float = 100.0, success: float = 0.8) -> dict[str, Any]:
    """Both runs' summaries and the transfer metrics (transfer minus scratch)."""
    a = run_summary(scratch, window, threshold, success)
    b = run_summary(transfer, window, threshold, success)

    def diff(key: str) -> float | None:
        return None if a[key] is None or b[key] is None else b[key] - a[key]

    return {
        "window": window, "threshold": threshold, "success": success,
        "scratch": a, "transfer": b,
        "jump_start_curve": diff("first_curve_point"),
        "jump_start_first_eval": diff("first_eval_mean_return"),
        "time_to_threshold_shorter": (
            None if b["time_to_threshold_steps"] is None
            else a["time_to_threshold_steps"] is None
            or b["time_to_threshold_steps"] < a["time_to_threshold_steps"]),
        "asymptotic_curve": diff("last_curve_point"),
        "crashed_episodes_change": diff("crashed_episodes"),
    }

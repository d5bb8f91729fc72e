"""Fly a scripted pilot through an environment's MAVLink path and score its episodes.

The pilot is any callable ``pilot(pos, vel, yaw, target, dt) -> PositionTarget`` (with a
``reset()``); it is asked for a setpoint every ``decision_period_s`` and the setpoint goes to
the learner's autopilot exactly as an env action does. Time to catch counts from the
episode start (thesis Chapter VII).
"""

from __future__ import annotations

import statistics
from collections import Counter
from typing import Any, Protocol

from autopilot_emulator.messages import PositionTarget
from sim_bridge.envs.thesis import _ThesisEnv


class Pilot(Protocol):
    name: str

    def reset(self) -> None: ...

    def __call__(self, pos: tuple[float, float, float], vel: tuple[float, float, float],
                 yaw: float, target: tuple[float, float, float], dt: float
                 ) -> PositionTarget: ...


def fly_episode(env: _ThesisEnv, pilot: Pilot, seed: int, decision_period_s: float = 0.1
                ) -> dict[str, Any]:
    """One episode; returns outcome, crash category, time (s) and final distance."""
    env.reset(seed=seed)
    pilot.reset()
    assert env.ss is not None
    t0 = env.ss.time_s
    limit = env.config.max_steps * env.config.agent_period_s
    outcome = None
    category = None
    while env.ss.time_s - t0 < limit:
        st = env.state
        sp = pilot(st.pos, st.vel, st.yaw, env.target_position(), decision_period_s)
        out = env._fly(sp, decision_period_s, check_events=True)
        env._read_telemetry()
        if out.outcome is not None:
            outcome, category = out.outcome, out.category
            break
    return {"outcome": outcome or "timeout", "crash_category": category,
            "time_s": env.ss.time_s - t0, "distance_m": env._goal_distance()}


def evaluate_pilot(env: _ThesisEnv, pilot: Pilot, episodes: int, seed: int = 0
                   ) -> dict[str, Any]:
    """success_rate, time_to_catch_s {best, median, worst}, outcomes, crash_categories."""
    results = [fly_episode(env, pilot, seed + i) for i in range(episodes)]
    times = [r["time_s"] for r in results if r["outcome"] == "caught"]
    return {
        "pilot": pilot.name,
        "scenario": env.scenario.name,
        "episodes": episodes,
        "success_rate": len(times) / episodes,
        "time_to_catch_s": {"best": min(times) if times else None,
                            "median": statistics.median(times) if times else None,
                            "worst": max(times) if times else None},
        "outcomes": dict(Counter(r["outcome"] for r in results)),
        "crash_categories": dict(Counter(r["crash_category"] for r in results
                                         if r["crash_category"])),
    }

"""Rewards of the thesis environments (SPEC.md), as pure functions."""

from __future__ import annotations

import math

CATCH_REWARD = 100.0
GOAL_REWARD = 100.0
CRASH_PENALTY = -100.0
INNOCENT_PENALTY = -10.0


def ch6_step_penalty(step_index: int) -> float:
    """k of Chapter VI's stepped reward: 1, 2, 3, 4 for steps 0-49, 50-99, 100-149, 150+."""
    return float(1 + min(step_index // 50, 3))


def reward_ch6(step_index: int, dist_prev_m: float, dist_m: float, caught: bool) -> float:
    """Chapter VI: +100 on catch; else -k - delta_distance (delta > 0 when moving away).
    No collision penalty: a crash only ends the episode."""
    if caught:
        return CATCH_REWARD
    return -ch6_step_penalty(step_index) - (dist_m - dist_prev_m)


def track_bonus(psi_rad: float) -> float:
    """Chapter V track-angle term (ours: linear, 1 at zero deviation, 0 facing away)."""
    return 1.0 - min(abs(psi_rad), math.pi) / math.pi


def reward_ch5(dist_prev_m: float, dist_m: float, psi_rad: float, outcome: str | None,
               detected: bool = False, detection_bonus: float = 0.0) -> float:
    """Chapter V: +100 catch; -100 collision or geofence; else -1 + distance reduction +
    track-angle bonus (+ detection_bonus when the detector sees the target, Chapter VII)."""
    if outcome == "caught":
        return CATCH_REWARD
    if outcome in ("crash", "geofence"):
        return CRASH_PENALTY
    r = -1.0 + (dist_prev_m - dist_m) + track_bonus(psi_rad)
    if detected:
        r += detection_bonus
    return r


def reward_ch4(dist_prev_m: float, dist_m: float, outcome: str | None, innocent: bool
               ) -> float:
    """Chapter IV: +100 goal; -100 collision or geofence (-10 for an innocent collision);
    else -1 + reduction of the distance to the goal."""
    if outcome == "goal":
        return GOAL_REWARD
    if outcome in ("crash", "geofence"):
        return INNOCENT_PENALTY if innocent else CRASH_PENALTY
    return -1.0 + (dist_prev_m - dist_m)

"""When something is next due: the one rule by which the environments, the bridge and the
scenario stepping run the physics in stretches between the steps at which anything acts.

Whatever acts at some physics steps and not at others is a *due source*: a traffic pilot
(its setpoint stream), a scenario's timed events, an endpoint's telemetry streams, a link's
poll cadence, the collision and catch checks. ``due(t)`` says whether it acts at a step whose
clock reads ``t`` (monotone in ``t``: once due, due until it has acted), ``next_due_s`` the
earliest time at which it can be (math.inf: never). ``first_due_step`` finds the first step at
which some source is due exactly as asking every step in turn would, in a few questions.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Protocol

EVENT_CHECK_STEPS = 5
"""Physics steps between collision / catch checks of an episode (every 20 ms at 250 Hz)."""


class DueSource(Protocol):
    """Something that acts at some steps: see the module docstring."""

    @property
    def next_due_s(self) -> float: ...

    def due(self, t: float) -> bool: ...


def first_due_step(sources: Iterable[DueSource], start: int, end: int, dt: float) -> int:
    """The first step in [start, end) at whose time ``step * dt`` some source is due; ``end``
    when none is before it."""
    best = end
    for src in sources:
        t = src.next_due_s
        if t == math.inf:
            continue
        # A step at or before the first due one (due(t) holds from about t on), then up.
        s = max(start, int(t / dt) - 1)
        while s < best and not src.due(s * dt):
            s += 1
        best = min(best, s)
    return best


def next_multiple(step: int, every: int) -> int:
    """The first step after ``step`` that is a multiple of ``every`` (a cadence's next)."""
    return step - step % every + every

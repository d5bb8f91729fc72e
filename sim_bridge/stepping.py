"""When something is next due: the one rule by which the environments, the bridge and the
scenario stepping run the physics in stretches between the steps at which anything acts.

Whatever acts at some physics steps and not at others is a *due source*, asked for the first
step in ``[start, end)`` at which it acts (``first_step``): a traffic pilot (its setpoint
stream) and a scenario's timed events (``Timed``: due once the clock reaches a time), a link's
poll or a client's setpoint stream (``Cadence``: every so many steps), an endpoint's telemetry
(due at a time, acted on at a poll: a ``Cadence`` with a time), the collision and catch checks
(every EVENT_CHECK_STEPS, or from the event monitor's quiet bound on). ``first_due_step``
is the first step at which any is due, exactly the step that asking every step in turn would
find; a stretch up to it has nothing to do but physics (``LockstepSim.advance``, which runs
it in stretches by the same rule, each autopilot's position-loop ticks a ``Cadence``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Protocol

EVENT_CHECK_STEPS = 5
"""Physics steps between collision / catch checks of an episode (every 20 ms at 250 Hz): the
environments, the bridge's episode events and the tlog demonstrations check at its multiples."""


class DueSource(Protocol):
    """Something that acts at some steps: see the module docstring."""

    def first_step(self, start: int, end: int, dt: float) -> int:
        """The first step in [start, end) at which it acts; ``end`` when none."""
        ...


def first_due_step(sources: Iterable[DueSource], start: int, end: int, dt: float) -> int:
    """The first step in [start, end) at which some source acts; ``end`` when none does."""
    best = end
    for src in sources:
        best = src.first_step(start, best, dt)
    return best


def first_timed_step(at_s: float, due: Callable[[float], bool], start: int, end: int,
                     dt: float) -> int:
    """The first step in [start, end) at whose time ``step * dt`` ``due`` holds, for a ``due``
    that holds from about ``at_s`` on (monotone; math.inf: never); ``end`` when none."""
    if at_s == math.inf:
        return end
    s = start if at_s == -math.inf else max(start, int(at_s / dt) - 1)  # at or before the
    # first due step (due holds from about at_s on, to well within a step)
    while s < end and not due(s * dt):
        s += 1
    return min(s, end)


class Timed:
    """Due from the step whose time reaches ``at_s`` on (an endpoint's next telemetry)."""

    __slots__ = ("at_s",)

    def __init__(self, at_s: float) -> None:
        self.at_s = at_s

    def due(self, t: float) -> bool:
        return t >= self.at_s

    def first_step(self, start: int, end: int, dt: float) -> int:
        return first_timed_step(self.at_s, self.due, start, end, dt)


class Cadence:
    """Due at the steps ``origin + k * every`` whose time is at least ``after_s`` (-inf: at
    every one): a poll, a setpoint stream, an event check."""

    __slots__ = ("origin", "every", "after_s")

    def __init__(self, origin: int, every: int, after_s: float = -math.inf) -> None:
        self.origin = origin
        self.every = every
        self.after_s = after_s

    def first_step(self, start: int, end: int, dt: float) -> int:
        every, origin, after = self.every, self.origin, self.after_s
        s = start + (origin - start) % every
        if after > -math.inf:
            if after == math.inf:
                return end
            lo = int(after / dt) - 1
            if lo > s:
                s = lo + (origin - lo) % every
            while s < end and s * dt < after:
                s += every
        return min(s, end)


def next_multiple(step: int, every: int) -> int:
    """The first step after ``step`` that is a multiple of ``every`` (a cadence's next)."""
    return step - step % every + every

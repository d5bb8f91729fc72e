"""The stepping rule: the first step at which something is due, found in a few questions,
equals the one found by asking every step in turn."""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import numpy as np

from sim_bridge.stepping import Cadence, Timed, first_due_step, first_timed_step, next_multiple

DT = 1.0 / 250.0


class _At:
    """Due from ``t`` on, with the traffic pilots' tolerance or none."""

    def __init__(self, t: float, tol: float) -> None:
        self.t = t
        self.tol = tol

    def due(self, now: float) -> bool:
        return now + self.tol >= self.t

    def first_step(self, start: int, end: int, dt: float) -> int:
        return first_timed_step(self.t, self.due, start, end, dt)

    def at(self, step: int) -> bool:
        return self.due(step * DT)


def _timed_at(t: Timed, step: int) -> bool:
    return t.due(step * DT)


def _cadence_at(c: Cadence, step: int) -> bool:
    return (step - c.origin) % c.every == 0 and step * DT >= c.after_s


def _random_time(rng: np.random.Generator, start: int, end: int) -> float:
    kind = rng.integers(0, 5)
    if kind == 0:  # a period's multiple, as the pilots' clocks land on them
        return round(float(rng.integers(0, 60)) * 0.1 + start * DT, 9)
    if kind == 1:
        return float(rng.uniform(0.0, end * DT + 1.0))
    if kind == 2:
        return math.inf
    if kind == 3:
        return -math.inf
    return float(rng.integers(0, end + 50)) * DT  # exactly a step's time


def test_first_due_step_equals_the_step_by_step_scan() -> None:
    rng = np.random.default_rng(0)
    for _ in range(4000):
        start = int(rng.integers(0, 5000))
        end = start + int(rng.integers(1, 400))
        sources: list[_At | Timed | Cadence] = []
        checks: list[Callable[[int], bool]] = []
        for _ in range(int(rng.integers(0, 4))):
            if rng.uniform() < 0.5:
                at = _At(_random_time(rng, start, end), 1e-9 if rng.uniform() < 0.5 else 0.0)
                sources.append(at)
                checks.append(at.at)
            elif rng.uniform() < 0.5:
                timed = Timed(_random_time(rng, start, end))
                sources.append(timed)
                checks.append(partial(_timed_at, timed))
            else:
                cad = Cadence(int(rng.integers(-10, 10)), int(rng.choice([1, 5, 25])),
                              _random_time(rng, start, end))
                sources.append(cad)
                checks.append(partial(_cadence_at, cad))
        scan = start
        while scan < end and not any(c(scan) for c in checks):
            scan += 1
        assert first_due_step(sources, start, end, DT) == scan


def test_next_multiple() -> None:
    assert [next_multiple(s, 5) for s in (0, 1, 4, 5, 9)] == [5, 5, 5, 10, 10]

"""The stepping rule: the first step at which something is due, found in a few questions,
equals the one found by asking every step in turn."""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.stepping import first_due_step, next_multiple


class _At:
    """Due from ``t`` on, with the traffic pilots' tolerance or none."""

    def __init__(self, t: float, tol: float) -> None:
        self.next_due_s = t
        self.tol = tol

    def due(self, now: float) -> bool:
        return now + self.tol >= self.next_due_s


def _scan(sources: list[_At], start: int, end: int, dt: float) -> int:
    s = start
    while s < end and not any(src.due(s * dt) for src in sources):
        s += 1
    return s


def test_first_due_step_equals_the_step_by_step_scan() -> None:
    rng = np.random.default_rng(0)
    dt = 1.0 / 250.0
    for _ in range(3000):
        start = int(rng.integers(0, 5000))
        end = start + int(rng.integers(1, 400))
        sources = []
        for _ in range(int(rng.integers(0, 4))):
            kind = rng.integers(0, 4)
            if kind == 0:  # a period's multiple, as the pilots' clocks land on them
                t = round(float(rng.integers(0, 60)) * 0.1 + start * dt, 9)
            elif kind == 1:
                t = float(rng.uniform(0.0, end * dt + 1.0))
            elif kind == 2:
                t = math.inf
            else:
                t = float(rng.integers(0, end + 50)) * dt  # exactly a step's time
            sources.append(_At(t, 1e-9 if rng.uniform() < 0.5 else 0.0))
        assert first_due_step(sources, start, end, dt) == _scan(sources, start, end, dt)


def test_next_multiple() -> None:
    assert [next_multiple(s, 5) for s in (0, 1, 4, 5, 9)] == [5, 5, 5, 10, 10]

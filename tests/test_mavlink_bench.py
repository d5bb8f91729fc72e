"""The in-process link's overhead per 1 s lockstep step (issue: <= 5 %)."""

from __future__ import annotations

from sim_bridge.bench_link import BOUND, bench


def test_link_overhead_within_five_percent_of_a_lockstep_step() -> None:
    out = bench(reps=9)
    assert out["lockstep_step_s"] > 0.0
    assert 0.0 < out["link_overhead_ratio"] <= BOUND, out

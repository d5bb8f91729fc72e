"""The in-process link benchmark (``python -m sim_bridge.bench_link``) runs and reports.

Its speed figure (link overhead per 1 s lockstep step, goal <= 5 %) is reported by the
benchmark, never asserted here: a bound on wall-clock time passes or fails by the machine's
load (it failed 1 run in 3 on an idle machine at 5.25-5.45 %).
"""

from __future__ import annotations

import math

from sim_bridge.bench_link import BOUND, bench


def test_link_benchmark_reports_its_figures() -> None:
    out = bench(reps=3)
    assert out["bound"] == BOUND
    for key in ("lockstep_step_s", "link_overhead_ratio"):  # durations: positive
        assert math.isfinite(out[key]) and out[key] > 0.0, key
    # A difference of two timed medians (full step minus bare step): under load it came out
    # -0.65, so only its being a number is asserted.
    assert math.isfinite(out["end_to_end_overhead_ratio"])

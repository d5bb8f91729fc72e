"""The flight-core acceptance bounds, measured by the same code as `validate-flight`.

Throughput (realtime_factor) is a benchmark figure printed by `counterdrone validate-flight`,
not asserted here: timing on a shared machine is not a test.
"""

import math

import numpy as np
import pytest

from scenarios.validate_flight import (
    RESPONSE_ACCEPTANCE,
    circle_path,
    hausdorff,
    polyline_path,
    step_metrics,
    validate_flight,
)

RESPONSE_KEYS = list(RESPONSE_ACCEPTANCE)


@pytest.fixture(scope="module")
def figures():
    return validate_flight()


@pytest.mark.parametrize("key", RESPONSE_KEYS)
def test_response_bound(figures, key):
    op, bound = RESPONSE_ACCEPTANCE[key]
    value = figures[key]
    assert math.isfinite(value)
    assert (value <= bound) if op == "<=" else (value >= bound), (key, value, bound)


def test_validation_flight_is_complete(figures):
    assert figures["fdm"] == "jsbsim:F450"
    assert figures["physics_hz"] >= 250
    assert figures["landed_and_disarmed"] is True
    assert 0.40 < figures["hover_esc_mean"] < 0.43  # the probed hover command of the F450
    for key in ("realtime_factor", "fdm_only_realtime_factor", "realtime_ratio_to_fdm_only"):
        assert figures[key] > 0.0


def test_step_metrics_on_a_known_response():
    # First-order response, time constant 0.5 s: 10-90 % rise = 0.5 ln 9, 5 % settle = 0.5 ln 20
    t = np.arange(0.0, 10.0, 0.001)
    y = 2.0 * (1.0 - np.exp(-t / 0.5))
    m = step_metrics(t, y, 0.0, 2.0, band=0.1)
    assert m["rise_s"] == pytest.approx(0.5 * math.log(9.0), abs=2e-3)
    assert m["settle_s"] == pytest.approx(0.5 * math.log(20.0), abs=2e-3)
    assert m["overshoot_pct"] == 0.0
    # Second-order, zeta 0.5: overshoot exp(-pi zeta / sqrt(1 - zeta^2)) = 16.3 %
    wn, z = 4.0, 0.5
    wd = wn * math.sqrt(1 - z * z)
    y2 = 1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t))
    assert step_metrics(t, y2, 0.0, 1.0, 0.05)["overshoot_pct"] == pytest.approx(16.3, abs=0.1)


def test_hausdorff_known_cases():
    ref = circle_path((0.0, 0.0), 10.0)
    assert hausdorff(ref, ref) == 0.0
    assert hausdorff(circle_path((0.0, 0.0), 10.5), ref) == pytest.approx(0.5, abs=1e-3)
    # A track covering only half of the square is far from the other half.
    sq = polyline_path([(0, 0), (5, 0), (5, 5), (0, 5), (0, 0)])
    half = polyline_path([(0, 0), (5, 0), (5, 5)])
    assert hausdorff(half, sq) == pytest.approx(5.0, abs=0.02)

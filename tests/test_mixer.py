"""Quad-X allocation: round trip, thrust model, saturation priorities."""

import itertools
import math
import random

import pytest

from autopilot_emulator.mixer import QuadXMixer, allocation_matrix, unmix


@pytest.mark.parametrize("thrust,roll,pitch,yaw", [
    (0.3, 0.0, 0.0, 0.0), (0.3, 0.05, -0.02, 0.01), (0.5, -0.1, 0.1, -0.05),
    (0.45, 0.2, 0.1, 0.1)])
def test_allocation_round_trip(thrust, roll, pitch, yaw):
    m = QuadXMixer(0.6)
    esc = m.mix(thrust, roll, pitch, yaw)
    assert m.sat_pos == (False, False, False) and m.sat_neg == (False, False, False)
    back = unmix(m.thrusts)
    assert all(math.isclose(a, b, abs_tol=1e-12) for a, b in zip(back, (thrust, roll, pitch, yaw),
                                                                strict=True))
    # ESC commands map back to the allocated motor thrusts through the thrust model.
    for u, t in zip(esc, m.thrusts, strict=True):
        assert math.isclose(m.esc_to_thrust(u), t, abs_tol=1e-12)


def test_allocation_matrix_rows_orthogonal():
    a = allocation_matrix()
    for i, j in itertools.combinations(range(4), 2):
        assert sum(x * y for x, y in zip(a[i], a[j], strict=True)) == 0.0


def test_motor_signs_px4_quad_x():
    m = QuadXMixer(0.0)
    fr, al, fl, ar = m.mix(0.5, 0.1, 0.0, 0.0)  # roll right: left motors up
    assert al > fr and fl > ar
    fr, al, fl, ar = m.mix(0.5, 0.0, 0.1, 0.0)  # pitch up: front motors up
    assert fr > al and fl > ar
    fr, al, fl, ar = m.mix(0.5, 0.0, 0.0, 0.1)  # yaw right: CCW motors (FR, AL) up
    assert fr > fl and al > ar


@pytest.mark.parametrize("f", [0.0, 0.3, 0.6, 1.0])
def test_thrust_model_inverse(f):
    m = QuadXMixer(f)
    for t in [0.0, 0.01, 0.2, 0.27, 0.5, 0.9, 1.0]:
        assert math.isclose(m.esc_to_thrust(m.thrust_to_esc(t)), t, abs_tol=1e-12)


def test_outputs_always_in_range():
    rng = random.Random(3)
    m = QuadXMixer(0.6)
    for _ in range(5000):
        esc = m.mix(rng.uniform(-0.5, 1.5), rng.uniform(-2, 2), rng.uniform(-2, 2),
                    rng.uniform(-2, 2))
        assert all(0.0 <= u <= 1.0 for u in esc)


def test_roll_pitch_prioritised_over_yaw():
    m = QuadXMixer(0.0)
    m.mix(0.5, 0.3, 0.0, 0.9)
    thrust, roll, pitch, yaw = unmix(m.thrusts)
    assert math.isclose(roll, 0.3, abs_tol=1e-12)  # roll kept whole
    assert 0.0 <= yaw < 0.9  # yaw cut to the headroom left
    assert m.sat_pos[2] and not m.sat_pos[0]


def test_thrust_shifted_to_keep_attitude_authority():
    m = QuadXMixer(0.0)
    m.mix(0.95, 0.2, 0.0, 0.0)  # top motor would need 1.15
    thrust, roll, _, _ = unmix(m.thrusts)
    assert math.isclose(roll, 0.2, abs_tol=1e-12)
    assert math.isclose(thrust, 0.8, abs_tol=1e-12)
    assert m.sat_pos[0]
    m.mix(0.02, 0.0, -0.1, 0.0)  # low motors would need negative thrust
    thrust, _, pitch, _ = unmix(m.thrusts)
    assert math.isclose(pitch, -0.1, abs_tol=1e-12) and math.isclose(thrust, 0.1)


def test_bad_thrust_model_rejected():
    with pytest.raises(ValueError):
        QuadXMixer(1.5)


@pytest.mark.parametrize("f", [0.0, 0.6])
def test_nan_input_stops_the_motors_and_is_counted(f):
    m = QuadXMixer(f)
    for args in [(math.nan, 0.0, 0.0, 0.0), (0.3, math.nan, 0.0, 0.0), (0.3, 0.0, 0.0, math.nan)]:
        assert m.mix(*args) == (0.0, 0.0, 0.0, 0.0)
    assert m.faults == 3

"""The battery: the pack drained by the F450's motors, PX4's low-battery failsafes and the
BATTERY_STATUS / SYS_STATUS telemetry, on real JSBSim flights."""

from __future__ import annotations

import math

import pytest

from autopilot_emulator.messages import NavState, PositionTarget
from autopilot_emulator.params import ParameterError, Parameters
from sim_bridge.battery import (
    AMP_SECONDS_PER_MAH,
    AVIONICS_CURRENT_A,
    MOTOR_CURRENT_FIT,
    Battery,
    BatteryConfig,
)
from sim_bridge.lockstep import LockstepSim
from tests.compiled_helpers import needs_compiler
from tests.flight_helpers import ARM, LAND, Flight
from tests.mavlink_helpers import Rig, of_type, texts

PACK_R_OHM = 4 * 0.005
"""The default pack's internal resistance (BAT1_N_CELLS x BAT1_R_INTERNAL), ohm."""
CAPACITY_AS = 5000 * AMP_SECONDS_PER_MAH


def _flight(soc: float = 1.0, params: dict[str, float] | None = None,
            inner_loop: str = "auto") -> Flight:
    """A Flight whose vehicle starts with its battery at ``soc``."""
    return Flight(params, inner_loop=inner_loop, battery_soc=soc)


def test_hover_draws_the_load_models_current_and_the_pack_sags_and_recovers() -> None:
    f = _flight()
    bat = f.v.battery
    ap = f.v.autopilot
    rest = ap.read_power()
    assert rest is not None
    # Disarmed, motors stopped: only the avionics draw; the pack is full.
    assert rest.current_a == AVIONICS_CURRENT_A
    assert rest.remaining == pytest.approx(1.0 - 0.2 * 0.3 / CAPACITY_AS, abs=1e-12)
    assert rest.voltage_v == pytest.approx(4 * 4.05 - 0.3 * PACK_R_OHM, abs=1e-4)
    f.takeoff(10.0)
    samples = []
    for _ in range(20):
        f.sim.run(1.0)
        r = ap.read_power()
        assert r is not None
        samples.append((r, bat.open_circuit_v()))
    # Hover: four motors near ESC 0.416 draw 12.55 A by the fit (JSBSim's coil model: 12.33 A
    # with the avionics); a 1.4 kg quad on a 4S pack draws 10-15 A.
    for r, ocv in samples:
        assert 12.3 < r.current_a < 12.8
        assert ocv - r.voltage_v == pytest.approx(r.current_a * PACK_R_OHM, rel=1e-9)
    socs = [r.remaining for r, _ in samples]
    assert all(b < a for a, b in zip(socs, socs[1:], strict=False))
    # 20 s at ~12.55 A is 251 A s: 1.39 % of the 18000 A s pack.
    assert socs[0] - socs[-1] == pytest.approx(19 * 12.55 / CAPACITY_AS, rel=0.01)
    hover_v = samples[-1][0].voltage_v
    af = f.v.airframe
    jsbsim_a = sum(u * af.fdm[f"propulsion/engine[{i}]/current-amperes"]
                   for i, u in enumerate(af.motor_commands))
    assert abs(samples[-1][0].current_a - AVIONICS_CURRENT_A - jsbsim_a) < 4 * 0.1
    # Land, disarm: the load goes, the voltage recovers to open circuit less the avionics' sag.
    assert f.command(LAND).accepted
    assert f.sim.run_until(lambda: not f.cmd.armed, 60.0)
    f.sim.run(0.5)
    idle = ap.read_power()
    assert idle is not None and idle.current_a == AVIONICS_CURRENT_A
    assert idle.voltage_v > hover_v + 12.0 * PACK_R_OHM * 0.9
    assert idle.voltage_v == pytest.approx(bat.open_circuit_v() - 0.3 * PACK_R_OHM, rel=1e-12)
    assert idle.discharged_mah == pytest.approx(bat.drawn_as / AMP_SECONDS_PER_MAH)


def test_motor_current_fit_reproduces_the_probe() -> None:
    """The fitted per-motor current at the probe's points (scenarios/probe_battery.py)."""
    c1, c2, c3 = MOTOR_CURRENT_FIT
    for u, probe_a, tol in ((0.4, 2.712, 0.07), (0.5, 4.923, 0.01), (0.8, 17.113, 0.15),
                            (1.0, 30.631, 0.35)):
        assert u * (c1 + u * (c2 + u * c3)) == pytest.approx(probe_a, abs=tol)
    bat = Battery(BatteryConfig(), 0.004)
    assert bat.frame_current_a((0.0, 0.0, 0.0, 0.0)) == AVIONICS_CURRENT_A
    assert bat.frame_current_a((0.02, 0.0, 0.0, 0.0)) == AVIONICS_CURRENT_A  # clamped at 0


Trace = list[tuple[float, ...]]
Texts = list[tuple[float, str]]


def _mission(inner_loop: str, mode: str, counts: dict[str, int] | None = None
             ) -> tuple[Trace, Texts, Flight]:
    """Take-off, OFFBOARD velocity steps (the low-battery warning falls in them), LOITER and a
    landing; the battery counter, SoC and ESC commands after every 0.1 s, and each
    STATUSTEXT with the time of the tick that said it. ``mode``: ``step``
    (LockstepSim.step every frame), ``advance`` (C stretches, OFFBOARD ticks in Python) or
    ``fast`` (C stretches with compiled OFFBOARD ticks)."""
    f = _flight(soc=0.1565, inner_loop=inner_loop)
    f.sim.fast_ticks = mode == "fast"
    ap = f.v.autopilot
    say = f.cmd._say

    def timed_say(severity: int, text: str) -> None:
        texts_at.append((f.cmd._now, text))
        say(severity, text)

    f.cmd._say = timed_say  # type: ignore[method-assign]
    if counts is not None:
        fast_end = ap.fast_end

        def counted_end() -> int:
            ticks = fast_end()
            counts["fast"] = counts.get("fast", 0) + ticks
            return ticks

        ap.fast_end = counted_end  # type: ignore[method-assign]
    trace: Trace = []
    texts_at: Texts = []

    def run(seconds: float) -> None:
        for _ in range(int(round(seconds / 0.1))):
            if mode == "step":
                for _ in range(25):
                    f.sim.step()
            else:
                f.sim.advance(25)
            trace.append((f.v.battery.drawn_as, f.v.battery.soc, *f.v.airframe.motor_commands))

    assert f.command(ARM, 1.0).accepted
    assert f.command(22, *([math.nan] * 6), f.cmd.origin.alt_m + 8.0).accepted  # NAV_TAKEOFF
    run(8.0)
    for _ in range(3):
        f.setpoint(PositionTarget.velocity_ned(0.0, 0.0, 0.0))
        run(0.1)
    assert f.set_mode(NavState.OFFBOARD).accepted
    for vn, ve, vd in ((8.0, 0.0, 0.0), (-6.0, 4.0, -2.0), (0.0, 0.0, 0.0)):
        for _ in range(30):
            f.setpoint(PositionTarget.velocity_ned(vn, ve, vd, yaw_rate=0.5))
            run(0.1)
    assert f.set_mode(NavState.AUTO_LOITER).accepted
    run(2.0)
    assert f.command(LAND).accepted
    run(25.0)
    return trace, texts_at, f


@needs_compiler
def test_charge_drawn_is_the_same_to_the_bit_on_every_path() -> None:
    reference, ref_texts, fr = _mission("python", "step")
    assert fr.v.battery.drawn_as > 400.0  # A s: the mission drew real charge
    low = [t for _, t in ref_texts if t.startswith("Low battery level!")]
    assert len(low) == 1  # the warning fell in the mission...
    assert fr.cmd.landed and not fr.cmd.armed  # ...and the landing was flown to the end
    for inner_loop, mode in (("compiled", "step"), ("compiled", "advance"),
                             ("compiled", "fast")):
        got, got_texts, _ = _mission(inner_loop, mode)
        assert got_texts == ref_texts
        assert len(got) == len(reference)
        for k, (a, b) in enumerate(zip(got, reference, strict=True)):
            assert a == b, f"{inner_loop}/{mode}, sample {k}: {a} != {b}"


@needs_compiler
def test_the_low_battery_warning_comes_at_the_same_tick_with_compiled_offboard_ticks() -> None:
    """...and in OFFBOARD, where the compiled tick must hand the crossing to the Python
    tick: same text, same tick."""
    _, ref_texts, _ = _mission("compiled", "advance")
    counts: dict[str, int] = {}
    _, got_texts, _ = _mission("compiled", "fast", counts)
    assert counts["fast"] > 300  # most of the 9 s of OFFBOARD flown by compiled ticks
    when_ref = [w for w, t in ref_texts if t.startswith("Low battery")]
    when_got = [w for w, t in got_texts if t.startswith("Low battery")]
    assert when_got == when_ref and len(when_ref) == 1
    # The warning came while in OFFBOARD (after the 8.3 s take-off, before 17.3 s).
    assert 8.5 < when_ref[0] < 17.3


def _hover_until_text(f: Flight, prefix: str, timeout_s: float) -> float:
    """Run until a STATUSTEXT starting with ``prefix`` (not yet said); its time."""
    assert not any(t.startswith(prefix) for _, t in f.cmd.statustext)
    assert f.sim.run_until(lambda: any(t.startswith(prefix) for _, t in f.cmd.statustext),
                           timeout_s), f"no {prefix!r} in {f.cmd.statustext}"
    return f.now


def test_critical_battery_returns_after_com_fail_act_t() -> None:
    """COM_LOW_BAT_ACT 3: at BAT_CRIT_THR a warning and Hold; RTL COM_FAIL_ACT_T (5 s) later."""
    f = _flight(soc=0.085, params={"COM_LOW_BAT_ACT": 3})
    f.takeoff(10.0)
    assert f.cmd.battery_warning == 1  # low (15 %) passed long ago, from the start
    t_crit = _hover_until_text(f, "Critical battery level!", 30.0)
    bat = f.cmd.battery
    assert bat is not None and 0.0699 < bat.remaining < 0.07
    assert f.cmd.nav_state is NavState.AUTO_LOITER and f.cmd.failsafe == "battery critical"
    assert any(t == "Failsafe: battery critical, holding, RTL in 5 s" for _, t in
               f.cmd.statustext)
    assert f.sim.run_until(lambda: f.cmd.nav_state is NavState.AUTO_RTL, 6.0)
    assert f.now - t_crit == pytest.approx(5.0, abs=0.021)  # one position-loop tick
    assert f.cmd.statustext[-1][1] == "Failsafe: battery critical, switching to RTL"


def test_critical_battery_lands_with_com_low_bat_act_2_at_once_without_delay() -> None:
    f = _flight(soc=0.08, params={"COM_LOW_BAT_ACT": 2, "COM_FAIL_ACT_T": 0.0})
    f.takeoff(10.0)
    t_crit = _hover_until_text(f, "Critical battery level!", 30.0)
    assert f.cmd.nav_state is NavState.AUTO_LAND
    # The switch came in the tick that saw the crossing (run_until stops one step later).
    assert f.cmd.mode_history[-1] == (pytest.approx(t_crit - 0.004, abs=1e-9),
                                      NavState.AUTO_LAND)
    assert f.cmd.statustext[-1][1] == "Failsafe: battery critical, switching to LAND"


def test_emergency_battery_lands_and_the_ground_sees_only_warnings() -> None:
    """COM_LOW_BAT_ACT 3 with the pack critical already on the ground: warnings only (no
    action on the ground); below BAT_EMERGEN_THR in the climb: Hold, then Land."""
    f = _flight(soc=0.054, params={"COM_LOW_BAT_ACT": 3})
    assert f.command(ARM, 1.0).accepted
    f.sim.run(0.1)
    assert f.cmd.battery_warning == 2 and f.cmd.nav_state is NavState.AUTO_LOITER
    texts = [t for _, t in f.cmd.statustext]
    assert sum(t.startswith("Critical battery level!") for t in texts) == 1  # the level now
    assert not any(t.startswith("Low battery level!") for t in texts)
    assert not any(t.startswith("Failsafe") for t in texts)
    assert f.command(22, *([math.nan] * 6), f.cmd.origin.alt_m + 10.0).accepted
    t_em = _hover_until_text(f, "Emergency battery level!", 30.0)
    assert not f.cmd.landed and f.cmd.nav_state is NavState.AUTO_LOITER
    assert f.sim.run_until(lambda: f.cmd.nav_state is NavState.AUTO_LAND, 6.0)
    assert f.now - t_em == pytest.approx(5.0, abs=0.021)
    assert f.cmd.failsafe == "battery emergency"


def test_warning_only_by_default() -> None:
    """COM_LOW_BAT_ACT 0 (PX4's default): the texts, no mode change."""
    f = _flight(soc=0.08)
    f.takeoff(10.0)
    _hover_until_text(f, "Critical battery level!", 30.0)
    f.sim.run(6.0)
    assert f.cmd.nav_state is NavState.AUTO_LOITER and f.cmd.failsafe is None


def test_battery_status_falls_in_flight_and_sys_status_agrees() -> None:
    rig = Rig()
    rig.takeoff()
    msgs = rig.run(20.0)
    bs = of_type(msgs, "BATTERY_STATUS")
    ss = of_type(msgs, "SYS_STATUS")
    assert len(bs) >= 9 and len(ss) >= 19
    consumed = [m.current_consumed for m in bs]
    assert all(b > a for a, b in zip(consumed, consumed[1:], strict=False))
    # 20 s of hover at ~12.55 A is 70 mAh.
    assert consumed[-1] - consumed[0] == pytest.approx(12.55 * 2 * (len(bs) - 1) / 3.6,
                                                       rel=0.05)
    last = bs[-1]
    assert last.voltages[:4] == [last.voltages[0]] * 4 and 3950 < last.voltages[0] < 4000
    assert list(last.voltages[4:]) == [65535] * 6
    assert 1230 < last.current_battery < 1280  # cA
    assert last.battery_remaining in (97, 98, 99)
    assert last.charge_state == 1  # MAV_BATTERY_CHARGE_STATE_OK
    # Time left: the charge left at this current (5000 mAh x 0.98 / 12.55 A: ~23 min).
    assert 1300 < last.time_remaining < 1450
    # SYS_STATUS reports the same pack: its voltage within the drift (1.3 mV/s in hover) since
    # the SYS_STATUS sent last before each BATTERY_STATUS, and the cells' rounding.
    last_ss = None
    compared = 0
    for m in msgs:
        if m.get_type() == "SYS_STATUS":
            last_ss = m
        elif m.get_type() == "BATTERY_STATUS" and last_ss is not None:
            assert abs(last_ss.voltage_battery - 4 * m.voltages[0]) <= 4
            assert abs(last_ss.current_battery - m.current_battery) <= 2
            assert last_ss.battery_remaining == m.battery_remaining
            compared += 1
    assert compared >= 9


def test_sim_bat_drain_and_min_pct_as_in_px4_sitl() -> None:
    """SIM_BAT_DRAIN 60: the whole pack in 60 s while the motors turn; SIM_BAT_MIN_PCT 50:
    the drain stops at half."""
    f = _flight(params={"SIM_BAT_DRAIN": 60.0, "SIM_BAT_MIN_PCT": 50.0})
    f.sim.run(1.0)
    assert f.v.battery.soc == pytest.approx(1.0 - 1.2 * 0.3 / CAPACITY_AS, abs=1e-9)
    assert f.command(ARM, 1.0).accepted
    f.sim.run(0.1)
    soc0 = f.v.battery.soc
    f.sim.run(6.0)  # idle on the ground: the motors turn
    assert soc0 - f.v.battery.soc == pytest.approx(6.0 * (1 / 60 + 0.3 / CAPACITY_AS),
                                                   rel=1e-6)
    f.takeoff(5.0)
    f.sim.run(30.0)
    assert f.v.battery.soc == 0.5


def test_bad_battery_parameters_are_refused() -> None:
    with pytest.raises(ParameterError, match=r"BAT1_CAPACITY: -100 outside"):
        Parameters({"BAT1_CAPACITY": -100.0})
    with pytest.raises(ParameterError, match="battery thresholds must fall"):
        Parameters({"BAT_CRIT_THR": 0.2})  # above BAT_LOW_THR 0.15
    p = Parameters()
    with pytest.raises(ParameterError, match=r"BAT_EMERGEN_THR: 0.08 refused: battery "
                                             r"thresholds must fall"):
        p.set("BAT_EMERGEN_THR", 0.08)  # above BAT_CRIT_THR 0.07
    assert p["BAT_EMERGEN_THR"] == 0.05
    with pytest.raises(ParameterError, match="BAT1_V_EMPTY 4.1 V must be below"):
        p.set("BAT1_V_EMPTY", 4.1)
    with pytest.raises(ParameterError, match="COM_LOW_BAT_ACT: 1 is not a valid value"):
        p.set("COM_LOW_BAT_ACT", 1)
    # Overrides are checked together, so their order does not matter.
    assert Parameters({"BAT_CRIT_THR": 0.2, "BAT_LOW_THR": 0.3})["BAT_CRIT_THR"] == 0.2
    with pytest.raises(ValueError, match="capacity_mah must be > 0"):
        BatteryConfig(capacity_mah=0.0)
    with pytest.raises(ValueError, match=r"start_soc must be in \[0, 1\]"):
        LockstepSim().add_vehicle(battery_soc=1.5)


def test_critical_battery_over_mavlink_statustext_mode_and_charge_state() -> None:
    """A GCS sees the critical level: STATUSTEXT, BATTERY_STATUS charge_state CRITICAL, and
    the HEARTBEAT in Hold, then RTL (COM_LOW_BAT_ACT 3, COM_FAIL_ACT_T 5 s)."""
    from pymavlink import mavutil

    from autopilot_emulator.mavlink_client import MavClient
    from autopilot_emulator.transports import MemoryLink
    from sim_bridge.bridge import SimLoop
    from tests.mavlink_helpers import texts

    sim = LockstepSim()
    sim.add_vehicle(params={"COM_LOW_BAT_ACT": 3}, battery_soc=0.08)
    loop = SimLoop(sim)
    mem = MemoryLink()
    loop.endpoint(1).add_link(mem.vehicle, "gcs")
    client = MavClient(mem.client)
    client.command(ARM, 1.0)
    client.takeoff()
    msgs: list = []
    for _ in range(30):
        loop.run(1.0)
        msgs += client.recv()
    said = texts(msgs)
    crit = [t for t in said if t.startswith("Critical battery level!")]
    assert len(crit) == 1 and "Failsafe: battery critical, holding, RTL in 5 s" in said
    assert "Failsafe: battery critical, switching to RTL" in said
    modes = [mavutil.interpret_px4_mode(h.base_mode, h.custom_mode)
             for h in of_type(msgs, "HEARTBEAT")]
    seen = [m for k, m in enumerate(modes) if k == 0 or modes[k - 1] != m]
    assert seen[-3:] == ["TAKEOFF", "LOITER", "RTL"]
    states = [m.charge_state for m in of_type(msgs, "BATTERY_STATUS")]
    assert states[0] == 2 and states[-1] == 3  # MAV_BATTERY_CHARGE_STATE LOW, then CRITICAL
    assert of_type(msgs, "SYS_STATUS")[-1].battery_remaining in (6, 7)  # % (critical: < 7)


def test_battery_fault_empties_the_gauge_and_the_emergency_action_lands() -> None:
    """MAV_CMD_INJECT_FAILURE, FAILURE_UNIT_SYSTEM_BATTERY, FAILURE_TYPE_OFF (SYS_FAILURE_EN
    1): the gauge reads the pack empty as PX4's battery simulator does, BATTERY_STATUS says so,
    and COM_LOW_BAT_ACT 3 lands at the emergency level after COM_FAIL_ACT_T; FAILURE_TYPE_OK
    restores the reading; unmodelled battery fault types are UNSUPPORTED."""
    from pymavlink.dialects.v20 import common as mavlink

    rig = Rig(params={"SYS_FAILURE_EN": 1, "COM_LOW_BAT_ACT": 3}, sensors="ideal")
    rig.takeoff()
    cmd = rig.ep.autopilot.commander
    full = rig.ep.autopilot.read_power()
    assert full is not None and full.remaining > 0.9
    rig.client.command(mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_BATTERY,
                       mavlink.FAILURE_TYPE_SLOW, 0)
    msgs = rig.run(0.1)
    assert (mavlink.MAV_CMD_INJECT_FAILURE, mavlink.MAV_RESULT_UNSUPPORTED) in rig.acks(msgs)
    rig.client.command(mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_BATTERY,
                       mavlink.FAILURE_TYPE_OFF, 0)
    msgs = rig.run(1.0)
    assert (mavlink.MAV_CMD_INJECT_FAILURE, mavlink.MAV_RESULT_ACCEPTED) in rig.acks(msgs)
    empty = rig.ep.autopilot.read_power()
    assert empty is not None and empty.remaining == 0.0 and empty.voltage_v < full.voltage_v
    assert any(t.startswith("Emergency battery level!") for t in texts(msgs))
    assert cmd.nav_state is NavState.AUTO_LOITER  # holding for COM_FAIL_ACT_T
    msgs += rig.run(6.0)
    assert cmd.nav_state is NavState.AUTO_LAND and cmd.failsafe == "battery emergency"
    assert of_type(msgs, "BATTERY_STATUS")[-1].battery_remaining == 0
    rig.client.command(mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_BATTERY,
                       mavlink.FAILURE_TYPE_OK, 0)
    rig.run(0.2)
    back = rig.ep.autopilot.read_power()
    assert back is not None and back.remaining > 0.9

"""The compiled inner loop (inner_loop.c) flies exactly as the Python reference controllers.

Both backends fly the same mission in lockstep: take-off, OFFBOARD velocity steps with yaw
rate (hard enough to saturate the mixer), STABILIZED sticks (attitude setpoints), a full-stick
yaw, landing and disarm. Every ESC command and every state must agree to the last bit.
"""

from __future__ import annotations

import math
import warnings

import pytest

from autopilot_emulator import compiled
from autopilot_emulator.autopilot import Autopilot
from autopilot_emulator.messages import NavState, PositionTarget
from sim_bridge import native
from tests.flight_helpers import LAND, Flight

needs_compiler = pytest.mark.skipif(not compiled.available(),
                                    reason=f"no compiled inner loop: "
                                           f"{compiled.unavailable_reason()}")


def _record(inner_loop: str, every_step: bool = True
            ) -> tuple[list[tuple[float, ...]], Flight]:
    """The mission's trace: the state after every physics step, or (``every_step`` False:
    flown through ``LockstepSim.advance``) after every stretch of the script."""
    f = Flight(inner_loop=inner_loop)
    assert f.v.autopilot.inner_loop == inner_loop
    trace: list[tuple[float, ...]] = []
    af = f.v.airframe

    def log() -> None:
        trace.append((*af.motor_commands, *af.read_rates(), *af.read_euler(),
                      *af.read_position_velocity()))

    def run(seconds: float) -> None:
        if every_step:
            f.sim.run(seconds, every_step=log)
        else:
            f.sim.run(seconds)
            log()

    f.takeoff(8.0)
    for _ in range(3):  # the OFFBOARD stream must be alive before the switch
        f.setpoint(PositionTarget.velocity_ned(0.0, 0.0, 0.0))
        run(0.1)
    assert f.set_mode(NavState.OFFBOARD).accepted
    for vn, ve, vd, yr in ((12.0, 0.0, 0.0, 0.0), (-12.0, 8.0, -3.0, 2.5), (0.0, -10.0, 3.0, -4.0),
                           (0.0, 0.0, 0.0, 0.0)):
        for _ in range(20):
            f.setpoint(PositionTarget.velocity_ned(vn, ve, vd, yaw_rate=yr))
            run(0.1)
    def sticks(seconds: float, x: int = 0, y: int = 0, z: int = 500, r: int = 0) -> None:
        for _ in range(int(round(seconds * 25))):
            f.sticks(x, y, z, r)
            run(0.04)

    sticks(0.2)
    assert f.set_mode(NavState.STABILIZED).accepted
    sticks(1.0, x=600, y=-400, z=560, r=1000)
    sticks(1.0, x=-1000, y=1000, z=520, r=-1000)
    sticks(1.5)
    assert f.set_mode(NavState.POSCTL).accepted
    sticks(2.0)
    assert f.command(LAND).accepted
    for _ in range(120):
        run(0.5)
        if not f.cmd.armed:
            break
    assert not f.cmd.armed
    run(1.0)
    return trace, f


@needs_compiler
def test_compiled_inner_loop_is_bit_identical_to_the_python_reference() -> None:
    python, fp = _record("python")
    fast, fc = _record("compiled")
    assert len(python) == len(fast) > 5000
    for k, (a, b) in enumerate(zip(python, fast, strict=True)):
        assert a == b, f"step {k}: {a} != {b}"
    # The mission drove a motor to full command (the mixer's saturation handling ran) and
    # yawed hard (r, rad/s).
    assert max(max(t[:4]) for t in python) == 1.0
    assert max(abs(t[6]) for t in python) > 1.0
    assert fc.v.autopilot.mixer_faults == fp.v.autopilot.mixer_faults == 0


@needs_compiler
def test_advance_in_c_is_bit_identical_to_stepping_in_python() -> None:
    """LockstepSim.advance (stretches of frames run in C between outer steps) against the
    Python reference stepped one frame at a time."""
    python, _ = _record("python", every_step=False)
    fast, fc = _record("compiled", every_step=False)
    assert len(python) == len(fast) > 200
    for k, (a, b) in enumerate(zip(python, fast, strict=True)):
        assert a == b, f"segment {k}: {a} != {b}"
    assert fc.v.airframe.steps == fc.sim.steps > 5000


@needs_compiler
def test_parameter_change_reaches_the_compiled_gains() -> None:
    ap = Autopilot(inner_loop="compiled")
    assert ap._c is not None
    ap.params.set("MC_ROLLRATE_P", 0.31)
    assert ap._c.state()["rate_kp"][0] == 0.31
    ap.params.set("THR_MDL_FAC", 0.0)
    assert ap._c.state()["mdl_inv2f"] == 0.0


@needs_compiler
def test_nan_torque_stops_the_motors_and_counts_a_fault() -> None:
    ap = Autopilot(inner_loop="compiled")
    c = ap._c
    assert c is not None
    c.set_setpoint(1.0, 0.0, 0.0, 0.0, 0.5, 0.0, False)
    assert c.step_rate(math.nan, 0.0, 0.0) == (0.0, 0.0, 0.0, 0.0)
    assert ap.mixer_faults == 1


def test_unknown_backend_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="inner_loop"):
        Autopilot(inner_loop="fortran")
    monkeypatch.setenv("COUNTERDRONE_INNER_LOOP", "fortran")
    with pytest.raises(ValueError, match="COUNTERDRONE_INNER_LOOP"):
        Autopilot()


def test_environment_variable_selects_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COUNTERDRONE_INNER_LOOP", "python")
    assert Autopilot().inner_loop == "python"


def test_without_a_compiler_auto_falls_back_with_a_warning(
        monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:  # noqa: ANN001
    """No compiler on PATH and no cached library: ``auto`` runs Python and says why once;
    ``compiled`` refuses with the reason."""
    monkeypatch.delenv("COUNTERDRONE_INNER_LOOP", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-compiler-counterdrone")
    monkeypatch.setattr(compiled, "_module", None)
    monkeypatch.setattr(compiled, "_error", None)
    monkeypatch.setattr(native, "_warned", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert Autopilot().inner_loop == "python"
        assert Autopilot().inner_loop == "python"
    assert len([w for w in caught if "no C compiler" in str(w.message)]) == 1
    with pytest.raises(RuntimeError, match="no C compiler"):
        Autopilot(inner_loop="compiled")


def test_a_compile_error_is_reported(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:  # noqa: ANN001
    bad = tmp_path / "broken.c"
    bad.write_text("this is not C;\n")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(compiled, "SOURCE", str(bad))
    monkeypatch.setattr(compiled, "_module", None)
    monkeypatch.setattr(compiled, "_error", None)
    if compiled._compiler() is None:
        pytest.skip("no C compiler")
    assert not compiled.available()
    assert "failed" in (compiled.unavailable_reason() or "")
    assert not list(tmp_path.glob("counterdrone-inner-loop-*"))  # no half-built library left


@needs_compiler
def test_compiled_position_loop_matches_the_reference_on_hard_cases() -> None:
    """Loop.position against PositionController.update + thrust_to_attitude, to the bit, on
    random states and setpoints with NaN (free) components, horizontal limits exceeded by the
    position correction and by the feed-forward, a landing tilt limit, and yaw across +-pi."""
    import random

    from autopilot_emulator.control import PositionController, thrust_to_attitude
    from autopilot_emulator.params import Parameters

    nan = float("nan")
    rng = random.Random(3)
    prm = Parameters()
    ref = PositionController(prm, 0.02)
    c = compiled.new_loop(0.004, 2, Autopilot(prm, inner_loop="compiled")._gains(),
                          compiled.position_gains(ref))

    def maybe(x: float, p_nan: float) -> float:
        return nan if rng.random() < p_nan else x

    for i in range(3000):
        if i % 500 == 0:
            ref.reset()
            c.reset_position()
        pos = tuple(rng.uniform(-50, 50) for _ in range(3))
        vel = tuple(rng.uniform(-15, 15) for _ in range(3))
        far = rng.random() < 0.3  # a position error large enough to exceed MPC_XY_VEL_MAX
        psp = tuple(maybe(p + rng.uniform(-40, 40) * (1 if far else 0.05), 0.4) for p in pos)
        vsp = tuple(maybe(rng.uniform(-20, 20), 0.3) for _ in range(3))
        asp = tuple(maybe(rng.uniform(-25, 25), 0.7) for _ in range(3))
        tilt = math.radians(12.0) if rng.random() < 0.2 else None
        yaw = rng.uniform(-math.pi, math.pi)
        thr = ref.update(pos, vel, psp, vsp, asp, tilt)
        q, thrust = thrust_to_attitude(thr, yaw)
        got = c.position(*pos, *vel, *psp, *vsp, *asp, nan if tilt is None else tilt, yaw,
                         0.5, False)
        assert got == (*q, thrust), i
        st = c.state()
        assert st["vel_int"] == tuple(ref.vel_int) and st["vel_dot"] == tuple(ref.vel_dot)
        assert st["vel_sp"] == ref.vel_sp or all(
            a == b or (a != a and b != b) for a, b in zip(st["vel_sp"], ref.vel_sp, strict=True))
        assert st["q_sp"] == q and st["thrust"] == thrust  # the inner loop's setpoint


def _offboard_mission(fast: bool) -> tuple[list[tuple[float, ...]], dict[str, int], Flight]:
    """Take-off, then OFFBOARD through every setpoint form (BODY_NED velocity with yaw rate,
    LOCAL_NED velocity with yaw, position with velocity and acceleration feed-forward, a
    saturating step), a lost setpoint stream (failsafe to hold), back to OFFBOARD and a
    descent onto the ground (the land detector's count, landing, auto-disarm); traced after
    every 0.1 s, with the number of ticks the compiled tick took and left to Python."""
    f = Flight(inner_loop="compiled")
    f.sim.fast_ticks = fast
    ap = f.v.autopilot
    counts = {"fast": 0, "python": 0}
    fast_end, outer = ap.fast_end, ap._outer

    def counted_end() -> int:
        ticks = fast_end()
        counts["fast"] += ticks
        return ticks

    def counted_outer(io: object) -> bool:
        done = outer(io)  # type: ignore[arg-type]
        counts["python"] += not done
        return done

    ap.fast_end = counted_end  # type: ignore[method-assign]
    ap._outer = counted_outer  # type: ignore[method-assign]
    af = f.v.airframe
    trace: list[tuple[float, ...]] = []

    def fly(sp: PositionTarget | None, seconds: float) -> None:
        for _ in range(int(round(seconds * 10))):
            if sp is not None:
                f.setpoint(sp)
            f.sim.run(0.1)
            trace.append((*af.motor_commands, *af.read_rates(), *af.read_euler(),
                          *af.read_position_velocity(), f.cmd._yaw_sp, f.cmd.thrust_sp))

    f.takeoff(6.0)
    fly(PositionTarget.velocity_ned(0.0, 0.0, 0.0), 0.3)
    assert f.set_mode(NavState.OFFBOARD).accepted
    fly(PositionTarget.velocity_body(4.0, 1.0, -0.5, yaw_rate=0.8), 3.0)
    fly(PositionTarget.velocity_body(15.0, 0.0, 0.0, yaw_rate=-3.0), 2.0)  # saturating
    fly(PositionTarget.velocity_ned(-3.0, 2.0, 0.5, yaw=2.5), 3.0)
    fly(PositionTarget.position_ned(5.0, -4.0, -8.0, yaw=-2.9, velocity=(1.0, -1.0, 0.0),
                                    accel=(0.5, 0.2, 0.0)), 4.0)
    fly(None, 2.0)  # the stream stops: OFFBOARD loss failsafe
    assert f.cmd.nav_state is not NavState.OFFBOARD
    fly(PositionTarget.velocity_ned(0.0, 0.0, 0.0), 0.3)
    assert f.set_mode(NavState.OFFBOARD).accepted
    fly(PositionTarget.velocity_ned(0.0, 0.0, 1.5), 14.0)  # down onto the ground
    assert f.cmd.landed
    return trace, counts, f


@needs_compiler
def test_compiled_offboard_tick_flies_exactly_as_the_python_tick() -> None:
    """The compiled OFFBOARD tick (health, estimate, commander, position loop in one call)
    against the Python tick on the same compiled inner loop: every state, ESC command, yaw
    setpoint and thrust identical to the bit through all setpoint forms, a failsafe and a
    landing; most ticks compiled, the ones that change modes or count the land detector in
    Python."""
    ref, ref_counts, _ = _offboard_mission(fast=False)
    got, counts, f = _offboard_mission(fast=True)
    assert ref_counts["fast"] == 0 and ref_counts["python"] > 1000
    assert len(got) == len(ref)
    for i, (a, b) in enumerate(zip(got, ref, strict=True)):
        assert a == b, f"trace differs at {i / 10:.1f} s"
    assert counts["fast"] > 800 and counts["python"] > 0
    assert f.cmd.landed


@needs_compiler
def test_advance_stops_after_a_python_tick_only_when_asked() -> None:
    """OFFBOARD flight runs whole stretches compiled; a vehicle in LOITER has its ticks in
    Python, and ``stop_after_python_tick`` then ends the call one step after the tick."""
    f = Flight(inner_loop="compiled")
    f.takeoff(5.0)  # LOITER: Python ticks
    to_tick = -f.sim.steps % 5  # steps to the next tick (the take-off ran step by step)
    assert f.sim.advance(25, stop_after_python_tick=True) == to_tick + 1
    assert f.sim.advance(25) == 25
    for _ in range(3):
        f.setpoint(PositionTarget.velocity_ned(1.0, 0.0, 0.0))
        f.sim.run(0.1)
    assert f.set_mode(NavState.OFFBOARD).accepted
    f.setpoint(PositionTarget.velocity_ned(1.0, 0.0, 0.0))
    f.sim.advance(5)  # the switch's first tick
    assert f.sim.advance(20, stop_after_python_tick=True) == 20


@needs_compiler
def test_rearmed_between_ticks_keeps_the_motors_off_till_the_next_tick() -> None:
    """A vehicle force-disarmed in the air and force-armed again between two ticks (still
    OFFBOARD) keeps its ESCs at 0 until its next tick, compiled ticks or not (found in
    review: the compiled stretch had run the controlled inner loop at once)."""
    from sim_bridge.airframe import AirframeConfig
    from sim_bridge.lockstep import LockstepSim

    def run(fast: bool) -> list[tuple[float, ...]]:
        sim = LockstepSim()
        sim.fast_ticks = fast
        v = sim.add_vehicle(AirframeConfig(start_alt_m=20.0), airborne=True)
        cmd = v.commander

        def sp() -> None:
            cmd.set_position_target(PositionTarget.velocity_ned(0, 0, 0, yaw=0.0), sim.time_s)

        sp()
        assert cmd.set_mode(NavState.OFFBOARD, sim.time_s).accepted
        sim.advance(50)
        sp()
        cmd.disarm(sim.time_s, force=True)
        sim.advance(5)  # one tick: motors off
        sim.advance(2)  # between ticks
        sp()
        cmd.arm(sim.time_s, force=True)
        trace = []
        for _ in range(3):
            sim.advance(1)
            trace.append(v.airframe.motor_commands)
        sim.advance(200)
        trace.append(v.airframe.read_position_velocity())
        return trace

    python, fast = run(False), run(True)
    assert python[:3] == [(0.0, 0.0, 0.0, 0.0)] * 3
    assert fast == python

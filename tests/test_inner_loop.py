"""The compiled inner loop (inner_loop.c) flies exactly as the Python reference controllers.

Both backends fly the same mission in lockstep: take-off, OFFBOARD velocity steps with yaw
rate (hard enough to saturate the mixer), STABILIZED sticks (attitude setpoints), a full-stick
yaw, landing and disarm. Every ESC command and every state must agree to the last bit.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import os
import random
import warnings
from pathlib import Path
from typing import Any

import pytest

from autopilot_emulator import compiled
from autopilot_emulator.autopilot import Autopilot
from autopilot_emulator.messages import NavState, PositionTarget
from sim_bridge import native
from tests.compiled_helpers import needs_compiler
from tests.flight_helpers import LAND, Flight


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


@needs_compiler
def test_compiled_position_loop_matches_the_reference_at_the_vertical_integrator_limit() -> None:
    """The vertical velocity integrator held at +-GRAVITY_M_S2 (its clamp; the random cases
    above never reach it): a steady vertical speed error with an acceleration feed-forward
    that keeps the thrust off its limits (where the integrator would stop), both ways."""
    from autopilot_emulator.control import PositionController, thrust_to_attitude
    from autopilot_emulator.params import Parameters
    from sim_bridge.frames import GRAVITY_M_S2

    nan = float("nan")
    prm = Parameters()
    ref = PositionController(prm, 0.02)
    c = compiled.new_loop(0.004, 2, Autopilot(prm, inner_loop="compiled")._gains(),
                          compiled.position_gains(ref))
    for vz in (-5.0, 5.0):
        ref.reset()
        c.reset_position()
        for i in range(150):
            acc_z = -(ref.vel_int[2] + (0.0 - vz) * ref.vel_p[2])  # cancel P and I
            pos, vel = (0.0, 0.0, -20.0), (0.0, 0.0, vz)
            psp, vsp, asp = (nan, nan, nan), (0.0, 0.0, 0.0), (nan, nan, acc_z)
            q, thrust = thrust_to_attitude(ref.update(pos, vel, psp, vsp, asp, None), 0.3)
            got = c.position(*pos, *vel, *psp, *vsp, *asp, nan, 0.3, 0.0, False)
            assert got == (*q, thrust), (vz, i)
            assert c.state()["vel_int"] == tuple(ref.vel_int), (vz, i)
        assert ref.vel_int[2] == math.copysign(GRAVITY_M_S2, -vz)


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


# -- the compiled OFFBOARD tick, one tick at a time, against the Python reference ---------------

_FDM = ("p", "q", "r", "phi", "theta", "psi", "lat", "lon", "hagl", "vn", "ve", "vd", "wow")
"""The FDM reads of the compiled tick (``Loop.bind``'s getters), in order."""


@dataclasses.dataclass
class _Case:
    """One tick's inputs: the FDM reads and the tick state both sides start from."""

    fdm: dict[str, float]
    now: float
    sp: PositionTarget
    sp_age: float
    """Age of the setpoint (the OFFBOARD stream's last message), s."""
    yaw_sp: float
    thrust_sp: float
    was_on_ground: bool = False
    air_speed: float = 0.0


class _TickPair:
    """A compiled autopilot, its OFFBOARD tick in C, and a Python-backend one (the reference),
    each on an F450 whose FDM reads are this object's ``fdm`` (the airframes' getters are
    replaced; their FDMs never run). ``tick`` puts both in one tick state and runs one
    position-loop tick on each."""

    def __init__(self) -> None:
        self.fdm = dict.fromkeys(_FDM, 0.0)
        self.renew()
        self.params = self.sides[0].autopilot.params
        self.plane = self.sides[0].airframe.plane

    def renew(self) -> None:
        """Both vehicles anew (after a crash or a failsafe of the reference)."""
        from sim_bridge.airframe import AirframeConfig
        from sim_bridge.lockstep import LockstepSim, Vehicle

        self.sides: list[Vehicle] = []
        for backend in ("compiled", "python"):
            sim = LockstepSim(inner_loop=backend)
            v = sim.add_vehicle(AirframeConfig(start_alt_m=20.0), airborne=True)
            af = v.airframe
            for name in _FDM:
                setattr(af, f"_get_{name}", functools.partial(self.fdm.__getitem__, name))
            if backend == "compiled":
                c = v.autopilot._c
                assert c is not None
                c.bind(tuple(getattr(af, f"_get_{k}") for k in _FDM), tuple(af._esc), af._run)
                v.autopilot.enable_fast_tick(af)
            self.sides.append(v)

    def tick(self, case: _Case) -> tuple[bool | None, tuple, tuple]:  # type: ignore[type-arg]
        """(the compiled tick ran: True, declined: False, the setpoint refused: None; the
        compiled side's results, the reference's)."""
        self.fdm.update(case.fdm)
        now, sp, sp_age = case.now, case.sp, case.sp_age
        accepted = []
        for v in self.sides:
            ap, cmd, af = v.autopilot, v.autopilot.commander, v.airframe
            accepted.append(cmd.set_position_target(sp, now - sp_age).accepted)
            if not accepted[-1]:
                continue
            if cmd.nav_state is not NavState.OFFBOARD:
                assert cmd.set_mode(NavState.OFFBOARD, now - sp_age).accepted
            cmd._yaw_sp = case.yaw_sp
            cmd.thrust_sp = case.thrust_sp
            cmd._landed_timer = 0.0
            af._was_on_ground = case.was_on_ground
            af._air_speed = case.air_speed
            af.time_s = now
            ap._fixed_esc = None
            ap.pos_ctrl.reset()
            if ap._c is not None:
                ap._c.reset_position()
        assert accepted[0] == accepted[1], sp
        if not accepted[0]:
            return None, (), ()
        c_side, p_side = self.sides
        ran = c_side.autopilot._fast_tick(now)
        assert not p_side.autopilot._outer(p_side.airframe)
        out = []
        for v in self.sides:
            ap, cmd, af = v.autopilot, v.autopilot.commander, v.airframe
            if ap._c is not None:
                st = ap._c.state()
                pos = (st["vel_sp"], st["acc_sp"], st["thr_sp"], st["vel_int"])
            else:
                pc = ap.pos_ctrl
                pos = (pc.vel_sp, pc.acc_sp, pc.thr_sp, tuple(pc.vel_int))
            out.append((cmd._yaw_sp, ap.yawspeed, ap.thrust, cmd.thrust_sp, ap.q_sp,
                        cmd.est.pos, cmd.est.vel, cmd.est.roll, cmd.est.pitch, cmd.est.yaw,
                        af._was_on_ground, af._air_speed, *pos))
        return ran, out[0], out[1]

    def reference_did_more(self) -> str:
        """What the reference's tick did beyond the compiled tick's path ('' for nothing)."""
        v = self.sides[1]
        cmd = v.autopilot.commander
        if v.airframe.crashed is not None:
            return "crash"
        if cmd.nav_state is not NavState.OFFBOARD:
            return "failsafe"
        if cmd._landed_timer > 0.0:
            return "land detector"
        return ""


def _flat(t: object) -> list[object]:
    return [y for x in t for y in _flat(x)] if isinstance(t, tuple) else [t]


def _same(a: tuple, b: tuple) -> bool:  # type: ignore[type-arg]
    """Equal to the bit, NaN equal to NaN (free setpoint components)."""
    fa, fb = _flat(a), _flat(b)
    return len(fa) == len(fb) and all(
        x == y or (isinstance(x, float) and isinstance(y, float) and x != x and y != y)
        for x, y in zip(fa, fb, strict=True))


def _fly_cases(pair: _TickPair, cases: list[_Case]) -> list[str]:
    """Every case through both ticks: where the compiled one ran, the results are identical
    to the bit and the reference did nothing more; where it declined, the reference did
    something else (a crash, a failsafe, the land detector's count). Returns each case's
    outcome: "compiled", "refused" (the setpoint, by both) or the reason of the decline."""
    outcome: list[str] = []
    for i, case in enumerate(cases):
        ran, got, want = pair.tick(case)
        if ran is None:
            key = "refused"
        elif ran:
            assert pair.reference_did_more() == "", (i, case)
            assert _same(got, want), (i, case, got, want)
            key = "compiled"
        else:
            key = pair.reference_did_more()
            assert key, f"case {i}: the compiled tick declined a plain tick: {case}"
        outcome.append(key)
        if key in ("crash", "failsafe"):
            pair.renew()
    return outcome


def _fdm(rng: random.Random, pair: _TickPair, **fixed: float) -> dict[str, float]:
    """An airborne FDM state (ft, ft/s, rad): any heading (beyond +-pi: the wrap), moderate
    tilt, a position within ~1.3 km of the origin and speeds beyond every setpoint limit."""
    u = rng.uniform
    plane = pair.plane
    fdm = {"p": u(-1, 1), "q": u(-1, 1), "r": u(-2, 2), "phi": u(-0.6, 0.6),
           "theta": u(-0.6, 0.6), "psi": u(-2 * math.pi, 2 * math.pi),
           "lat": plane.lat0_rad + u(-2e-4, 2e-4), "lon": plane.lon0_rad + u(-2e-4, 2e-4),
           "hagl": u(3.0, 300.0), "vn": u(-60, 60), "ve": u(-60, 60), "vd": u(-20, 20),
           "wow": 0.0}
    fdm.update(fixed)
    return fdm


def _case(rng: random.Random, pair: _TickPair, i: int, sp: PositionTarget,
          **over: Any) -> _Case:
    """Tick ``i``'s inputs: a random FDM, ``sp`` and a tick state (a fresh stream, a yaw
    setpoint anywhere, a thrust above the land detector's low thrust), ``over`` replacing."""
    case = _Case(_fdm(rng, pair), 60.0 + 0.02 * i, sp, rng.uniform(0.0, 0.5),
                 rng.uniform(-math.pi, math.pi), rng.uniform(0.3, 0.9))
    return dataclasses.replace(case, **over)


_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")


def _setpoint(rng: random.Random, mask: int, frame: int, scale: float = 1.0) -> PositionTarget:
    """Every field set, beyond its clamp by up to ``scale`` times: horizontal speed to 3x
    MPC_XY_VEL_MAX, vertical beyond both MPC_Z_VEL_MAX_*, acceleration to 4x MAX_ACCEL_M_S2,
    yaw rate to 3x MC_YAWRATE_MAX, yaw beyond +-pi."""
    u = rng.uniform
    k = scale
    values = (u(-500, 500), u(-500, 500), u(-100, 5), u(-36, 36) * k, u(-36, 36) * k,
              u(-10, 10) * k, u(-80, 80) * k, u(-80, 80) * k, u(-80, 80) * k,
              u(-2 * math.pi, 2 * math.pi), u(-10.5, 10.5) * k)
    return PositionTarget(frame, mask, **dict(zip(_FIELDS, values, strict=True)))


@needs_compiler
def test_compiled_tick_clamps_every_setpoint_field_as_the_commander() -> None:
    """Setpoints beyond every clamp of Commander._offboard_setpoint (horizontal and vertical
    speed, acceleration, yaw rate), in LOCAL_NED and BODY_NED, on random FDM states (the
    lat/lon -> NED conversion, the heading's wrap): the compiled tick's estimate, yaw
    setpoint, yaw rate, position-loop setpoints and attitude setpoint equal the Python
    reference's to the bit, and some of each clamp was exceeded."""
    from autopilot_emulator.commander import MAX_ACCEL_M_S2
    from autopilot_emulator.messages import FRAME_BODY_NED, FRAME_LOCAL_NED, IGNORE_YAW

    rng = random.Random(15)
    pair = _TickPair()
    cases: list[_Case] = []
    for i in range(600):
        frame = FRAME_BODY_NED if i % 3 == 0 else FRAME_LOCAL_NED
        mask = rng.choice((0, IGNORE_YAW, 0x7, 0x7 | IGNORE_YAW, 0x38, 0x1C0))
        cases.append(_case(rng, pair, i, _setpoint(rng, mask, frame)))
    assert _fly_cases(pair, cases) == ["compiled"] * len(cases)
    sps = [c.sp for c in cases]
    p = pair.params
    assert sum(math.hypot(s.vx, s.vy) > p["MPC_XY_VEL_MAX"] for s in sps) > 100
    assert sum(s.vz < -p["MPC_Z_VEL_MAX_UP"] for s in sps) > 50
    assert sum(s.vz > p["MPC_Z_VEL_MAX_DN"] for s in sps) > 50
    assert sum(abs(s.afx) > MAX_ACCEL_M_S2 for s in sps) > 100
    assert sum(abs(s.yaw_rate) > math.radians(p["MC_YAWRATE_MAX"]) for s in sps) > 100


@needs_compiler
def test_compiled_tick_reads_every_type_mask_as_the_commander() -> None:
    """Every combination of the 11 type_mask bits the commander reads (force 0x200 is
    refused), in both frames: the same acceptance, and where accepted the same tick."""
    from autopilot_emulator.messages import FORCE_SETPOINT, FRAME_BODY_NED, FRAME_LOCAL_NED

    rng = random.Random(2048)
    pair = _TickPair()
    bits = compiled.TYPE_MASK_BITS
    assert len(set(bits)) == 11 and FORCE_SETPOINT not in bits
    cases: list[_Case] = []
    for combo in range(1 << len(bits)):
        mask = sum(b for j, b in enumerate(bits) if combo >> j & 1)
        for frame in (FRAME_LOCAL_NED, FRAME_BODY_NED):
            cases.append(_case(rng, pair, len(cases), _setpoint(rng, mask, frame, 0.5)))
    outcome = collections.Counter(_fly_cases(pair, cases))
    # Refused: nothing in use (LOCAL_NED: 4 yaw combinations; BODY_NED, where position does
    # not count: 8 x 4); every other setpoint flies the compiled tick.
    assert outcome == {"compiled": 4096 - 36, "refused": 36}, outcome


@needs_compiler
def test_compiled_tick_yaw_lead_bound_as_the_commander() -> None:
    """A yaw rate without a yaw (Commander._integrate_yaw): the integrated setpoint just
    inside and just beyond YAW_SP_MAX_LEAD_RAD of the heading, across +-pi."""
    from autopilot_emulator.commander import YAW_SP_MAX_LEAD_RAD
    from autopilot_emulator.messages import IGNORE_YAW
    from sim_bridge.frames import wrap_pi

    rng = random.Random(30)
    pair = _TickPair()
    dt = pair.sides[0].autopilot.position_dt
    cases: list[_Case] = []
    for i in range(400):
        fdm = _fdm(rng, pair, psi=rng.choice((math.pi - 0.01, -math.pi + 0.01,
                                               rng.uniform(-math.pi, math.pi))))
        rate = rng.uniform(-3.0, 3.0)
        lead = YAW_SP_MAX_LEAD_RAD * rng.choice((1.0, -1.0)) + rng.choice(
            (-1e-12, 1e-12, -1e-9, 1e-9, -1e-6, 1e-6, 0.0))
        yaw_sp = wrap_pi(wrap_pi(fdm["psi"]) + lead - rate * dt)
        sp = PositionTarget.velocity_ned(rng.uniform(-5, 5), rng.uniform(-5, 5), 0.0,
                                         yaw_rate=rate)
        assert sp.type_mask & IGNORE_YAW
        cases.append(_case(rng, pair, i, sp, yaw_sp=yaw_sp, fdm=fdm))
    assert _fly_cases(pair, cases) == ["compiled"] * len(cases)
    held = sum(abs(wrap_pi(c.yaw_sp + c.sp.yaw_rate * dt - wrap_pi(c.fdm["psi"])))
               > YAW_SP_MAX_LEAD_RAD for c in cases)
    assert 100 < held < 300  # both sides of the bound


@needs_compiler
def test_compiled_tick_hands_the_land_detector_to_python_at_its_thresholds() -> None:
    """Slow near the ground with a descending setpoint: each land-detector condition (the
    velocity setpoint's LAND_DESCEND_VEL_M_S, the position setpoint's LAND_DESCEND_BELOW_M,
    the low thrust LAND_LOW_THRUST_FRACTION, LNDMC_Z_VEL_MAX, LNDMC_XY_VEL_MAX) just met, just
    missed and exactly on its threshold, the others met: the compiled tick declines exactly
    where the reference's land detector starts counting, and otherwise flies the same tick."""
    from autopilot_emulator import commander as cm
    from autopilot_emulator.messages import IGNORE_YAW_RATE
    from sim_bridge.frames import M_TO_FT

    rng = random.Random(4)
    pair = _TickPair()
    p = pair.params
    low = p["MPC_THR_MIN"] + (p["MPC_THR_HOVER"] - p["MPC_THR_MIN"]) * cm.LAND_LOW_THRUST_FRACTION
    up, down = -math.inf, math.inf

    def near(x: float) -> tuple[float, float]:
        """(just below, just above) x: one ulp or a little more."""
        d = rng.choice((0.0, 1e-12, 1e-9)) * max(abs(x), 1.0)
        return math.nextafter(x - d, down), math.nextafter(x + d, up)

    cases: list[_Case] = []
    for i in range(1200):
        which = i % 5
        at = {0: cm.LAND_DESCEND_VEL_M_S, 1: cm.LAND_DESCEND_BELOW_M, 2: low,
              3: p["LNDMC_Z_VEL_MAX"], 4: p["LNDMC_XY_VEL_MAX"]}[which]
        below, above = near(at)
        pick = rng.random()  # on the threshold itself too: a strict test against an inclusive
        value = below if pick < 0.4 else above if pick < 0.8 else at
        vz_fps = rng.uniform(-0.2, 0.2) * M_TO_FT
        vh = rng.uniform(0.0, 1.4)
        thrust = low if rng.random() < 0.5 else rng.uniform(0.05, low)
        fdm = _fdm(rng, pair, hagl=rng.uniform(0.5, 3.0), vd=vz_fps)
        if which == 3:  # |vz| just under / over LNDMC_Z_VEL_MAX (as read: fps -> m/s)
            vz_fps = rng.choice((1, -1)) * value * M_TO_FT
            fdm["vd"] = vz_fps
        course = rng.uniform(-math.pi, math.pi)
        if which == 4:
            vh = value
        fdm["vn"], fdm["ve"] = vh * math.cos(course) * M_TO_FT, vh * math.sin(course) * M_TO_FT
        if which == 2:
            thrust = value
        if which == 1:  # a position setpoint ``value`` below the estimate
            d_est = pair.plane.ned(fdm["lat"], fdm["lon"], fdm["hagl"], 0.0, 0.0, 0.0)[2]
            sp = PositionTarget.position_ned(0.0, 0.0, d_est + value, yaw=0.0)
        else:
            vd_sp = value if which == 0 else rng.uniform(0.2, 1.0)
            sp = PositionTarget(type_mask=0x7 | 0x1C0 | IGNORE_YAW_RATE, vx=0.0, vy=0.0,
                                vz=vd_sp, yaw=0.5)
        cases.append(_case(rng, pair, i, sp, thrust_sp=thrust, fdm=fdm))
    outcome = _fly_cases(pair, cases)
    for which in range(5):  # each threshold met and missed, the tick counted and compiled
        got = collections.Counter(outcome[which::5])
        assert set(got) == {"compiled", "land detector"} and min(got.values()) > 40, (which,
                                                                                      got)


@needs_compiler
def test_compiled_tick_hands_crashes_and_stream_loss_to_python_at_their_thresholds() -> None:
    """The airframe's health check (a touchdown just under / over the crash speed, at the
    wow threshold; a tilt at the flip limit; a non-finite read) and the commander's
    OFFBOARD loss (a setpoint just under / over COM_OF_LOSS_T old): the compiled tick
    declines exactly where the reference crashes or fails safe."""
    from sim_bridge.airframe import WOW_CONTACT_MIN
    from sim_bridge.frames import M_TO_FT

    rng = random.Random(100)
    pair = _TickPair()
    af = pair.sides[1].airframe
    crash = af._crash_speed
    loss = pair.params["COM_OF_LOSS_T"]
    cases: list[_Case] = []
    for i in range(240):
        which = i % 4
        side = rng.choice((math.nextafter(1.0, 0.0), 1.0, math.nextafter(1.0, 2.0), 0.999,
                           1.001))
        case = _case(rng, pair, i, PositionTarget.velocity_ned(1.0, -1.0, 0.5, yaw=1.0))
        fdm = case.fdm
        if which == 0:  # touchdown at ``side`` times the crash speed (now or last check)
            fdm["wow"] = rng.choice((WOW_CONTACT_MIN, math.nextafter(WOW_CONTACT_MIN, 1.0),
                                     1.0))
            speed = crash * side
            if rng.random() < 0.5:
                fdm["vn"], fdm["ve"], fdm["vd"] = 0.0, 0.0, speed * M_TO_FT
            else:
                fdm["vn"], fdm["ve"], fdm["vd"] = 0.0, 0.0, 0.1 * M_TO_FT
                case.air_speed = speed
        elif which == 1:  # a tilt at ``side`` times the flip limit's angle
            angle = math.acos(af._flip_cos) * side
            fdm["phi"], fdm["theta"] = (angle, 0.0) if rng.random() < 0.5 else (0.0, angle)
        elif which == 2:  # one FDM read not finite
            fdm[rng.choice(_FDM[:12])] = rng.choice((math.nan, math.inf, -math.inf))
        else:  # the stream ``side`` times COM_OF_LOSS_T old
            case.sp_age = loss * side
        cases.append(case)
    outcome = _fly_cases(pair, cases)
    want = ({"compiled", "crash"}, {"compiled", "crash"}, {"crash"}, {"compiled", "failsafe"})
    for which in range(4):
        got = collections.Counter(outcome[which::4])
        assert set(got) == want[which] and min(got.values()) > 5, (which, got)


def test_tangent_plane_is_the_origin_s_flat_earth() -> None:
    """FdmTangentPlane (the airframe's and, by its constants, the compiled tick's lat/lon ->
    NED) agrees with GeoOrigin.ned_from_geodetic, feet and ft/s to metres."""
    from sim_bridge.frames import FT_TO_M, GeoOrigin

    origin = GeoOrigin()
    plane = origin.tangent_plane()
    for dn, de in ((0.0, 0.0), (120.0, -45.0), (-800.0, 1300.0)):
        lat, lon, _ = origin.geodetic_from_ned(dn, de, 0.0)
        n, e, d, vn, ve, vd = plane.ned(math.radians(lat), math.radians(lon), 10.0, 1.0, -2.0,
                                        3.0)
        assert n == pytest.approx(dn, abs=1e-6) and e == pytest.approx(de, abs=1e-6)
        assert (d, vn, ve, vd) == (-10.0 * FT_TO_M, FT_TO_M, -2.0 * FT_TO_M, 3.0 * FT_TO_M)
    assert plane.compiled_consts() == (FT_TO_M, plane.lat0_rad, plane.lon0_rad,
                                       plane.north_m_per_rad, plane.east_m_per_rad)


def test_a_missing_compiled_loop_skips_locally_and_fails_in_ci(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Without the compiled loop an equivalence test skips on a developer's machine and fails,
    with the reason, where CI is set (CI=true, as CI services set it)."""
    from tests.compiled_helpers import require_compiled

    monkeypatch.setattr(compiled, "_module", None)
    monkeypatch.setattr(compiled, "_error", "no C compiler (set CC or install cc/gcc)")
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no C compiler"):
        require_compiled()
    monkeypatch.setenv("CI", "false")
    with pytest.raises(pytest.skip.Exception):
        require_compiled()
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI is set.*no C compiler|no C compiler.*CI"):
        require_compiled()


def test_the_build_cache_key_covers_every_source_and_header(
        monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:  # noqa: ANN001
    """The extension is rebuilt when any of its sources or the header they include changes
    (and only then): native.build's key, and compiled.py passing all three files to it."""
    from tests.compiled_helpers import require_compiled

    require_compiled()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    main, other, header = tmp_path / "a.c", tmp_path / "b.c", tmp_path / "b.h"
    main.write_text('#include "b.h"\nint f(void) { return B; }\n')
    other.write_text("int g(void) { return 2; }\n")
    header.write_text("#define B 1\n")

    def build() -> str:
        return native.build((str(main), str(other)), "counterdrone-key-test",
                            headers=(str(header),))

    first = build()
    assert build() == first
    header.write_text("#define B 3\n")
    second = build()
    other.write_text("int g(void) { return 4; }\n")
    third = build()
    assert len({first, second, third}) == 3
    header.write_text("#define B 1\n")
    other.write_text("int g(void) { return 2; }\n")
    assert build() == first

    own = compiled._build()
    for name in ("CORE_HEADERS", "CORE_SOURCES"):
        original = getattr(compiled, name)[0]
        copy = tmp_path / os.path.basename(original)
        copy.write_text(open(original).read() + "\n/* changed */\n")
        with monkeypatch.context() as m:
            m.setattr(compiled, name, (str(copy),))
            assert compiled._build() != own, name


def test_every_mutation_of_the_drift_check_still_applies() -> None:
    """tests/mutation_check.py (``make mutation-check``) mutates one rule at a time on one
    side: each text it replaces must still occur exactly once in its file, or the check would
    stop mutating what it claims to."""
    from tests import mutation_check

    root = Path(__file__).resolve().parent.parent
    sides: collections.Counter[str] = collections.Counter()
    for m in mutation_check.MUTATIONS:
        text = (root / m.path).read_text()
        assert text.count(m.old) == 1, (m.name, m.path)
        assert m.new != m.old
        sides[m.path] += 1
    assert sides["autopilot_emulator/inner_loop.c"] >= 3
    assert sides["autopilot_emulator/commander.py"] >= 3
    for t in mutation_check.TESTS:
        assert (root / t).is_file(), t

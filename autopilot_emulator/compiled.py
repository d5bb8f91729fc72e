"""The control cascade (position, attitude, rate, mixer) compiled from ``inner_loop_core.c``
(the numerics) and ``inner_loop.c`` (the Python bindings and the OFFBOARD tick) as one CPython
extension.

The inner loop runs every physics step for every drone: in Python it was the largest share of
an environment step after the FDM itself; the position loop followed. The C port does the
same arithmetic in the same order, so a compiled and a Python autopilot give bit-identical
flights (``tests/test_inner_loop.py``); its ``advance`` also runs whole frames (inner loop,
ESC writes, JSBSim's run) without returning to the interpreter. The module is compiled on
first use (``sim_bridge.native``: the system C compiler and the running Python's headers,
into the user cache folder, by a hash of both sources, the header, flags and interpreter).
Where that fails, ``available()`` is False with the reason in ``unavailable_reason()``, and
``Autopilot`` falls back to the Python reference.
"""

from __future__ import annotations

import os
from types import ModuleType

from autopilot_emulator import commander, messages
from autopilot_emulator.control import (
    RATE_I_FADE_S_RAD,
    AttitudeController,
    PositionController,
    RateController,
)
from autopilot_emulator.mixer import PITCH_FACTORS, ROLL_FACTORS, QuadXMixer
from sim_bridge import native
from sim_bridge.frames import GRAVITY_M_S2

_HERE = os.path.dirname(os.path.abspath(__file__))
SOURCE = os.path.join(_HERE, "inner_loop.c")
"""The bindings and the OFFBOARD tick."""
CORE_SOURCES = (os.path.join(_HERE, "inner_loop_core.c"),)
"""The numerics, linked into the same extension."""
CORE_HEADERS = (os.path.join(_HERE, "inner_loop_core.h"),)
"""Included by both; in the cache key with the sources."""
CFLAGS = native.CFLAGS
MODULE_NAME = "autopilot_emulator._inner_loop"

_module: ModuleType | None = None
_error: str | None = None


def _compiler() -> str | None:
    return native.compiler()


def _build() -> str:
    """Path of the compiled module, compiling it if this source has not been built yet."""
    return native.build((SOURCE, *CORE_SOURCES), "counterdrone-inner-loop", CFLAGS,
                        headers=CORE_HEADERS)


def load() -> ModuleType | None:
    """The compiled module, or None (reason in ``unavailable_reason()``)."""
    global _module, _error
    if _module is not None or _error is not None:
        return _module
    _module, _error = native.try_load(_build, MODULE_NAME)
    return _module


def available() -> bool:
    """True when the compiled inner loop can be used on this machine."""
    return load() is not None


def unavailable_reason() -> str | None:
    load()
    return _error


def gains(rc: RateController, ac: AttitudeController, mx: QuadXMixer) -> tuple[float, ...]:
    """The 30 numbers ``Loop.configure`` takes, read off the configured Python controllers
    (one conversion from the parameters for both backends), then the constants of their
    code: the rate integrator's fade and the mixer's roll and pitch factors of motors 0 and 2
    (the mix is written for the quad-X symmetry that mixer.py checks at import)."""
    return (*rc.kp, *rc.ki, *rc.kd, *rc.int_lim, rc.alpha, *ac.kp, ac.yaw_w, *ac.rate_lim,
            mx.f, mx._a, mx._a2, mx._4f, mx._inv2f, RATE_I_FADE_S_RAD,
            ROLL_FACTORS[0], PITCH_FACTORS[0], ROLL_FACTORS[2], PITCH_FACTORS[2])


def position_gains(pc: PositionController) -> tuple[float, ...]:
    """The 24 numbers ``Loop.configure_position`` takes, read off a configured controller,
    then gravity (control.py's, m/s^2)."""
    return (*pc.pos_p, *pc.vel_p, *pc.vel_i, *pc.vel_d, pc.hover, pc.thr_min, pc.thr_max,
            pc.thr_xy_marg, pc.tilt_max, pc.cos_tilt_max, pc.vel_max_xy, pc.vel_max_up,
            pc.vel_max_dn, pc.veld_alpha, pc.dt, GRAVITY_M_S2)


TYPE_MASK_BITS = (messages.IGNORE_PX, messages.IGNORE_PY, messages.IGNORE_PZ,
                  messages.IGNORE_VX, messages.IGNORE_VY, messages.IGNORE_VZ,
                  messages.IGNORE_AX, messages.IGNORE_AY, messages.IGNORE_AZ,
                  messages.IGNORE_YAW, messages.IGNORE_YAW_RATE)
"""The SET_POSITION_TARGET type_mask bits the compiled OFFBOARD tick reads, in the order of
``configure_offboard``'s mask tuple (x y z vx vy vz afx afy afz yaw yaw_rate)."""


def offboard_rules() -> tuple[float, ...]:
    """The commander's constants the compiled OFFBOARD tick applies, in
    ``configure_offboard``'s order: the acceleration clamp (m/s^2), the rate-driven yaw
    setpoint's lead bound (rad), and the land detector's low-thrust fraction, descent speed
    (m/s) and descent depth (m). Their one home is commander.py."""
    return (commander.MAX_ACCEL_M_S2, commander.YAW_SP_MAX_LEAD_RAD,
            commander.LAND_LOW_THRUST_FRACTION, commander.LAND_DESCEND_VEL_M_S,
            commander.LAND_DESCEND_BELOW_M)


def new_loop(physics_dt: float, att_div: int,  # noqa: ANN201 - C type
             gains: tuple[float, ...], position_gains: tuple[float, ...]):
    """A configured ``Loop`` (raises RuntimeError where the module is unavailable)."""
    module = load()
    if module is None:
        raise RuntimeError(f"compiled inner loop unavailable: {_error}")
    loop = module.Loop(physics_dt, att_div)
    loop.configure(gains)
    loop.configure_position(position_gains)
    loop.reset_position()
    return loop

"""The control cascade (position, attitude, rate, mixer) compiled from ``inner_loop.c`` as a
CPython extension.

The inner loop runs every physics step for every drone: in Python it was the largest share of
an environment step after the FDM itself; the position loop followed. The C port does the
same arithmetic in the same order, so a compiled and a Python autopilot give bit-identical
flights (``tests/test_inner_loop.py``); its ``advance`` also runs whole frames (inner loop,
ESC writes, JSBSim's run) without returning to the interpreter. The module is compiled on
first use (``sim_bridge.native``: the system C compiler and the running Python's headers,
into the user cache folder, by a hash of source, flags and interpreter). Where that fails,
``available()`` is False with the reason in ``unavailable_reason()``, and ``Autopilot`` falls
back to the Python reference.
"""

from __future__ import annotations

import os
from types import ModuleType

from autopilot_emulator.control import AttitudeController, PositionController, RateController
from autopilot_emulator.mixer import QuadXMixer
from sim_bridge import native

SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "inner_loop.c")
CFLAGS = native.CFLAGS
MODULE_NAME = "autopilot_emulator._inner_loop"

_module: ModuleType | None = None
_error: str | None = None


def _compiler() -> str | None:
    return native.compiler()


def _build() -> str:
    """Path of the compiled module, compiling it if this source has not been built yet."""
    return native.build(SOURCE, "counterdrone-inner-loop", CFLAGS)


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
    """The 25 gains ``Loop.configure`` takes, read off the configured Python controllers: one
    conversion from the parameters for both backends."""
    return (*rc.kp, *rc.ki, *rc.kd, *rc.int_lim, rc.alpha, *ac.kp, ac.yaw_w, *ac.rate_lim,
            mx.f, mx._a, mx._a2, mx._4f, mx._inv2f)


def position_gains(pc: PositionController) -> tuple[float, ...]:
    """The 23 gains ``Loop.configure_position`` takes, read off a configured controller."""
    return (*pc.pos_p, *pc.vel_p, *pc.vel_i, *pc.vel_d, pc.hover, pc.thr_min, pc.thr_max,
            pc.thr_xy_marg, pc.tilt_max, pc.cos_tilt_max, pc.vel_max_xy, pc.vel_max_up,
            pc.vel_max_dn, pc.veld_alpha, pc.dt)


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

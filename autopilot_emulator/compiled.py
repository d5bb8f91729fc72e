"""The inner loop (attitude, rate, mixer) compiled from ``inner_loop.c`` and bound by ctypes.

The inner loop runs every physics step for every drone: in Python it was the largest share of
an environment step (profiled: attitude + rate + mixer ~25 us a step against the F450's 8 us).
The C port does the same arithmetic in the same order, so a compiled and a Python autopilot
give bit-identical flights (``tests/test_inner_loop.py``). The library is compiled on first use
with the system C compiler (``$CC``, else ``cc``) into the user cache folder, named by a hash
of the source and flags, built under a scratch name and renamed into place (parallel processes
are safe). Where no compiler works, ``available()`` is False with the reason in
``unavailable_reason()``, and ``Autopilot`` falls back to the Python reference.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from typing import Any

from autopilot_emulator.params import Parameters
from sim_bridge.cache import cache_dir

SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "inner_loop.c")
CFLAGS = ("-O2", "-shared", "-fPIC", "-fno-fast-math", "-ffp-contract=off", "-std=c99")

_D3 = ctypes.c_double * 3
_D4 = ctypes.c_double * 4
_I3 = ctypes.c_int * 3


class InnerLoopState(ctypes.Structure):
    """Mirror of the C ``InnerLoop`` struct (its size is checked against the library's)."""

    _fields_ = [
        ("rate_kp", _D3), ("rate_ki", _D3), ("rate_kd", _D3), ("rate_int_lim", _D3),
        ("rate_alpha", ctypes.c_double), ("rate_dt", ctypes.c_double),
        ("att_kp", _D3), ("att_yaw_w", ctypes.c_double), ("att_rate_lim", _D3),
        ("mdl_f", ctypes.c_double), ("mdl_a", ctypes.c_double), ("mdl_a2", ctypes.c_double),
        ("mdl_4f", ctypes.c_double), ("mdl_inv2f", ctypes.c_double),
        ("q_sp", _D4), ("thrust", ctypes.c_double), ("yawspeed", ctypes.c_double),
        ("landed", ctypes.c_int),
        ("rates_sp", _D3),
        ("integral", _D3), ("accel", _D3), ("prev", _D3),
        ("has_prev", ctypes.c_int),
        ("sat_pos", _I3), ("sat_neg", _I3),
        ("thrusts", _D4), ("torque", _D3),
        ("esc", _D4),
        ("faults", ctypes.c_long),
    ]


_lib: Any = None
_error: str | None = None


def _compiler() -> str | None:
    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc)


def _build() -> str:
    """Path of the compiled library, compiling it if this source has not been built yet."""
    with open(SOURCE, "rb") as f:
        src = f.read()
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (set CC or install cc/gcc)")
    digest = hashlib.sha256(src + " ".join(CFLAGS).encode() + cc.encode()).hexdigest()[:16]
    path = os.path.join(cache_dir(), f"counterdrone-inner-loop-{digest}.so")
    if os.path.isfile(path):
        return path
    fd, scratch = tempfile.mkstemp(prefix="counterdrone-inner-loop-", suffix=".so",
                                   dir=os.path.dirname(path))
    os.close(fd)
    try:
        run = subprocess.run([cc, *CFLAGS, "-o", scratch, SOURCE, "-lm"],
                             capture_output=True, text=True, timeout=120)
        if run.returncode != 0:
            raise RuntimeError(f"{cc} failed: {run.stderr.strip()[:500]}")
        os.replace(scratch, path)
    finally:
        if os.path.exists(scratch):
            os.unlink(scratch)
    return path


def _load() -> Any:
    global _lib, _error
    if _lib is not None or _error is not None:
        return _lib
    try:
        lib = ctypes.CDLL(_build())
        if lib.cd_inner_loop_size() != ctypes.sizeof(InnerLoopState):
            raise RuntimeError("inner_loop.c and InnerLoopState disagree on the struct layout")
        ptr = ctypes.POINTER(InnerLoopState)
        lib.cd_step_rate.argtypes = [ptr, ctypes.c_double, ctypes.c_double, ctypes.c_double]
        lib.cd_step_rate.restype = None
        lib.cd_step_attitude_rate.argtypes = [ptr] + [ctypes.c_double] * 6
        lib.cd_step_attitude_rate.restype = None
        lib.cd_rate_reset.argtypes = [ptr]
        lib.cd_rate_reset.restype = None
        _lib = lib
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        _error = str(exc)
    return _lib


def available() -> bool:
    """True when the compiled inner loop can be used on this machine."""
    return _load() is not None


def unavailable_reason() -> str | None:
    _load()
    return _error


class CompiledInnerLoop:
    """Attitude + rate + mixer state of one autopilot, stepped in C."""

    def __init__(self, params: Parameters, physics_dt: float) -> None:
        lib = _load()
        if lib is None:
            raise RuntimeError(f"compiled inner loop unavailable: {_error}")
        self.state = InnerLoopState()
        self.ref = ctypes.pointer(self.state)
        self.state.rate_dt = physics_dt
        self.state.q_sp[0] = 1.0
        self.step_rate = lib.cd_step_rate
        self.step_attitude_rate = lib.cd_step_attitude_rate
        self._reset = lib.cd_rate_reset
        self.configure(params)

    def configure(self, params: Parameters) -> None:
        """Gains from the parameters, converted exactly as the Python controllers do."""
        # Build the Python controllers' derived constants and copy them: one conversion.
        from autopilot_emulator.control import AttitudeController, RateController
        from autopilot_emulator.mixer import QuadXMixer

        s = self.state
        rc = RateController(params, s.rate_dt)
        ac = AttitudeController(params)
        mx = QuadXMixer(params["THR_MDL_FAC"])
        for i in range(3):
            s.rate_kp[i], s.rate_ki[i], s.rate_kd[i] = rc.kp[i], rc.ki[i], rc.kd[i]
            s.rate_int_lim[i] = rc.int_lim[i]
            s.att_kp[i], s.att_rate_lim[i] = ac.kp[i], ac.rate_lim[i]
        s.rate_alpha = rc.alpha
        s.att_yaw_w = ac.yaw_w
        s.mdl_f, s.mdl_a, s.mdl_a2 = mx.f, mx._a, mx._a2
        s.mdl_4f, s.mdl_inv2f = mx._4f, mx._inv2f

    def reset_rate(self) -> None:
        self._reset(self.ref)

    @property
    def faults(self) -> int:
        return int(self.state.faults)

"""A MAVSDK flight on simulated GPS, ending in an injected GPS failure.

    python tests/clients/mavsdk_gps_failure.py PORT

For ``counterdrone bridge --sensors gps`` (the vehicle flies on its estimator): connect, wait
until health reports a global position and home (the estimator must have converged), read
GPS info, raw GPS and battery, try to inject a failure while SYS_FAILURE_EN is 0 (refused:
by MAVSDK itself, and by the vehicle when MAVSDK's cached value is stale), arm, take off,
fly offboard as ``mavsdk_flight.py`` does, read the battery again, set SYS_FAILURE_EN = 1
with the Param plugin, inject FailureUnit.SENSOR_GPS / FailureType.OFF and record the
reaction: the flight mode becomes LAND after EKF2_NOAID_TOUT, health's global position goes
not-OK, the vehicle lands and disarms. Which came first is the order MAVSDK handed them on
(its health and flight-mode subscriptions, in the order the vehicle's messages arrived), not
when a poll of this script noticed them (a loaded machine's late poll can see both at once);
times are the vehicle's simulated seconds since the injection, as the script saw them. Prints
one JSON object with what it saw as its last line (with ``error`` on a failure); exits
non-zero at the first failure.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

from mavsdk.plugins.failure import Failure, FailureError, FailureType, FailureUnit
from mavsdk.plugins.param import Param
from mavsdk_flight import Flight, wait_for


def finite(x: float) -> float | None:
    """``x``, or None where MAVSDK reports NaN (not known yet): the output stays JSON."""
    return float(x) if math.isfinite(x) else None


def battery(f: Flight) -> dict[str, float | None]:
    b = f.tel.battery()
    return {"remaining_percent": finite(b.remaining_percent), "voltage_v": finite(b.voltage_v),
            "current_a": finite(b.current_battery_a)}


def gps(f: Flight) -> dict[str, Any]:
    info, raw = f.tel.gps_info(), f.tel.raw_gps()
    return {"fix_type": info.fix_type.name, "satellites": int(info.num_satellites),
            "h_acc_m": float(raw.horizontal_uncertainty_m),
            "v_acc_m": float(raw.vertical_uncertainty_m), "hdop": float(raw.hdop)}


def inject_gps(failure: Failure, kind: FailureType = FailureType.OFF) -> str:
    """The FailureResult name of one GPS injection (SUCCESS or the error's result)."""
    try:
        return str(failure.inject(FailureUnit.SENSOR_GPS, kind, 0).name)
    except FailureError as exc:
        return str(exc.result.name)


def main(port: int, out: dict[str, Any]) -> int:
    f = Flight(port)
    f.out = out
    out["modes"] = []
    tel = f.tel
    texts: list[str] = []
    tel.subscribe_status_text(lambda st, _ud: texts.append(st.text))
    f.wait_position_and_home()
    wait_for("a 3D fix", lambda: tel.gps_info().fix_type.value >= 3)
    out["gps_before"] = gps(f)
    out["battery_start"] = battery(f)
    param = Param(f.system)
    out["sys_failure_en_before"] = param.get_param_int("SYS_FAILURE_EN")
    # MAVSDK's Failure plugin reads SYS_FAILURE_EN when it is created and refuses by itself
    # (DISABLED, no command sent) while it is 0.
    out["inject_before_enable"] = inject_gps(Failure(f.system))
    # The vehicle's own refusal: a plugin created while the parameter was 1 keeps that value
    # (it does not follow the later PARAM_SET here), so it sends MAV_CMD_INJECT_FAILURE with
    # SYS_FAILURE_EN back at 0 and reports the vehicle's COMMAND_ACK (DENIED); unless its own
    # read of the parameter answered only after the parameter went back to 0 (a loaded
    # machine): then it refuses by itself (DISABLED).
    param.set_param_int("SYS_FAILURE_EN", 1)
    stale = Failure(f.system)
    out["inject_gps_ok_enabled"] = inject_gps(stale, FailureType.OK)  # a no-op fault
    param.set_param_int("SYS_FAILURE_EN", 0)
    out["inject_with_param_back_at_0"] = inject_gps(stale)
    f.take_off(3.0)
    f.fly_offboard()  # leaves 2 m/s east streaming
    out["gps_in_flight"] = gps(f)
    out["battery_in_flight"] = battery(f)
    param.set_param_int("SYS_FAILURE_EN", 1)
    out["sys_failure_en_after"] = param.get_param_int("SYS_FAILURE_EN")
    order: list[str] = []  # the reactions, first of each, in the order MAVSDK handed them on
    watching = [False]

    def note(what: str) -> None:
        if watching[0] and what not in order:
            order.append(what)

    tel.subscribe_health(lambda h, _ud: None if h.is_global_position_ok
                         else note("global_position_not_ok"))
    tel.subscribe_flight_mode(lambda m, _ud: note("land") if m.name == "LAND" else None)
    t0 = f.sim_s()
    watching[0] = True
    out["inject_after_enable"] = inject_gps(Failure(f.system))
    seen: dict[str, float] = {}

    def reaction() -> bool:
        f.mode()
        for what in order:
            seen.setdefault(f"sim_{what}_s", f.sim_s() - t0)
        return len(order) == 2

    wait_for("LAND and global position not OK after the GPS failure", reaction)
    out["reaction_order"] = list(order)
    out.update(seen)
    out["gps_after_failure"] = gps(f)
    wait_for("landed and disarmed",
             lambda: (f.mode(), not tel.in_air() and not tel.armed())[1])
    out["sim_disarmed_s"] = f.sim_s() - t0
    out["in_air_at_end"], out["armed_at_end"] = tel.in_air(), tel.armed()
    out["landed_state_at_end"] = tel.landed_state().name
    out["battery_end"] = battery(f)
    out["status_texts"] = texts[-20:]
    out["ok"] = True
    print(json.dumps(out, allow_nan=False), flush=True)
    return 0


def run(port: int) -> int:
    """``main``; on a failure, what it saw so far as the last line (with ``error``)."""
    partial: dict[str, Any] = {}
    try:
        return main(port, partial)
    except Exception as exc:
        partial["error"] = repr(exc)
        print(json.dumps(partial), flush=True)
        raise


if __name__ == "__main__":
    sys.exit(run(int(sys.argv[1])))

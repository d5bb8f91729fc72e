"""The MAVLink command protocol of one endpoint [PX4 mavlink_receiver.cpp, commander]: every
COMMAND_LONG and COMMAND_INT addressed to the vehicle is answered with one COMMAND_ACK.

The endpoint serves the commands about the link itself: SET_MESSAGE_INTERVAL (the link's
stream schedule), REQUEST_MESSAGE (a stream, AUTOPILOT_VERSION, one PARAM_VALUE or the
AVAILABLE_MODES), REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION, DO_SET_STANDARD_MODE and
INJECT_FAILURE (``sim_bridge.faults``, with SYS_FAILURE_EN = 1); the commander takes the rest.
A command that raises is still ACKed (FAILED); DENIED and UNSUPPORTED ones count as
``bad_command``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator import streams, telemetry, wire
from autopilot_emulator.link import STREAM_NAMES, Link
from autopilot_emulator.messages import (
    ACCEPTED,
    DENIED,
    FAILED,
    UNSUPPORTED,
    CommandLong,
    NavState,
    Result,
)
from autopilot_emulator.telemetry import time_us

if TYPE_CHECKING:
    from autopilot_emulator.mavlink_endpoint import Endpoint

_CMD_SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
_CMD_REQUEST_MESSAGE = mavlink.MAV_CMD_REQUEST_MESSAGE
_CMD_REQUEST_CAPS = mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
_CMD_GET_HOME = mavlink.MAV_CMD_GET_HOME_POSITION
INT32_MAX = 0x7FFFFFFF
"""COMMAND_INT x/y of an unset position."""


class CommandProtocol:
    """COMMAND_LONG / COMMAND_INT of one endpoint, answered on the link they came in on; a
    part of the endpoint (its addressing check, refusals, output and message builders)."""

    def __init__(self, ep: Endpoint) -> None:
        self.ep = ep

    def on_command_long(self, link: Link, msg: Any) -> None:
        if not self.ep._for_us(msg.target_system, msg.target_component):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        cmd = CommandLong(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent(),
                          msg.confirmation)
        self._command(link, cmd)

    def on_command_int(self, link: Link, msg: Any) -> None:
        if not self.ep._for_us(msg.target_system, msg.target_component):
            return
        # PX4: x/y are degE7 (INT32_MAX: unset); the frame tells how z is meant.
        params = (msg.param1, msg.param2, msg.param3, msg.param4, _deg_e7(msg.x),
                  _deg_e7(msg.y), msg.z)
        cmd = CommandLong(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent(),
                          frame=msg.frame)
        self._command(link, cmd)

    def _command(self, link: Link, cmd: CommandLong) -> None:
        now = self.ep._now
        c = cmd.command
        if c == _CMD_SET_MESSAGE_INTERVAL:
            res = self._set_message_interval(link, cmd.params[0], cmd.params[1], now)
        elif c == _CMD_REQUEST_MESSAGE:
            res = self._request_message(link, cmd.params[0], cmd.params[1], now)
        elif c == _CMD_REQUEST_CAPS:
            res = self._request_message(link, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, now)
        elif c == _CMD_GET_HOME:
            res = self._request_message(link, mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, now)
        elif c == mavlink.MAV_CMD_INJECT_FAILURE:
            res = self._inject_failure(cmd)
        elif c == streams.dev.MAV_CMD_DO_SET_STANDARD_MODE:
            res = self._set_standard_mode(cmd.params[0], now)
        else:
            try:
                res = self.ep.commander.handle_command(cmd, now)
            except Exception as exc:  # noqa: BLE001 - a command that breaks is still ACKed
                self.ep.rejected.add("handler_error")
                res = Result(FAILED, f"command {c} failed: {exc}")
        self._ack(link, cmd, res)

    def _inject_failure(self, cmd: CommandLong) -> Result:
        """MAV_CMD_INJECT_FAILURE: param1 unit, param2 type, param3 instance; PX4 honours it
        only with SYS_FAILURE_EN = 1 and answers DENIED otherwise."""
        from sim_bridge.faults import FaultError

        if self.ep.params["SYS_FAILURE_EN"] != 1:
            self.ep.rejected.add("failure_injection_disabled")
            return self.ep._reject(DENIED, "Failure injection denied: SYS_FAILURE_EN is 0")
        p = cmd.params
        if not all(math.isfinite(x) for x in p[:3]):
            return self.ep._reject(DENIED, "Failure injection: unit, type and instance must be set")
        try:
            done = self.ep.faults.inject_mavlink(int(p[0]), int(p[1]), int(p[2]))
        except FaultError as exc:
            return self.ep._reject(UNSUPPORTED, f"Failure injection: {exc}")
        self.ep._say(mavlink.MAV_SEVERITY_WARNING, f"Failure injected: {done}")
        return Result(ACCEPTED)

    def _ack(self, link: Link, cmd: CommandLong, res: Result) -> None:
        name = mavlink.enums["MAV_RESULT"][res.result].name
        self.ep.acks[name] = self.ep.acks.get(name, 0) + 1
        if res.result in (DENIED, UNSUPPORTED):  # bad or unknown input, not a busy vehicle
            self.ep.rejected.add("bad_command")
        wire.send(link.codec, link.codec.command_ack_encode(
            cmd.command, res.result, 0, 0, cmd.source_system, cmd.source_component))
        link.stats.sent += 1

    def _set_message_interval(self, link: Link, msg_id: float, interval: float,
                              now: float) -> Result:
        if not (math.isfinite(msg_id) and math.isfinite(interval)):
            return self.ep._reject(DENIED, "SET_MESSAGE_INTERVAL: NaN parameter")
        name = STREAM_NAMES.get(int(msg_id))
        if name is None:
            return self.ep._reject(UNSUPPORTED, f"SET_MESSAGE_INTERVAL: msg {int(msg_id)} "
                                "is not a stream")
        if name == "HEARTBEAT":
            return self.ep._reject(DENIED, "SET_MESSAGE_INTERVAL: HEARTBEAT rate is fixed")
        if interval == 0:
            us = link.defaults_us.get(name, -1)
        elif interval < 0:
            us = -1
        else:
            us = max(int(interval), 1000)  # at most 1 kHz
        link.set_interval(name, us, time_us(now))
        self.ep._next_due_any_us = 0
        self.ep.next_telemetry_s = 0.0
        return Result(ACCEPTED)

    def _request_message(self, link: Link, msg_id: float, param2: float, now: float) -> Result:
        if not math.isfinite(msg_id):
            return self.ep._reject(DENIED, "REQUEST_MESSAGE: message id is NaN")
        mid = int(msg_id)
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.ep._send(link, telemetry.autopilot_version(self.ep, link.codec))
            return Result(ACCEPTED)
        if mid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            if not math.isfinite(param2) or not 0 <= int(param2) < len(self.ep.param.names):
                return self.ep._reject(DENIED, f"REQUEST_MESSAGE: no parameter {param2}")
            self.ep.param.send_value(link, self.ep.param.names[int(param2)])
            return Result(ACCEPTED)
        if mid == streams.dev.MAVLINK_MSG_ID_AVAILABLE_MODES:
            return self._request_available_modes(link, param2)
        name = STREAM_NAMES.get(mid)
        if name is None:
            return self.ep._reject(UNSUPPORTED, f"REQUEST_MESSAGE: msg {mid} not available")
        msg = self.ep._build(link, name, now)
        if msg is None:
            return self.ep._reject(DENIED, f"REQUEST_MESSAGE: {name} not available yet")
        self.ep._send(link, msg)
        return Result(ACCEPTED)

    def _request_available_modes(self, link: Link, index: float) -> Result:
        """AVAILABLE_MODES: param2 0 for every mode (one message each), else mode 1..N."""
        n = len(streams.AVAILABLE)
        if not math.isfinite(index) or not 0 <= int(index) <= n:
            return self.ep._reject(DENIED, f"REQUEST_MESSAGE AVAILABLE_MODES: no mode {index} "
                                f"(1..{n}, 0 for all)")
        for i in range(1, n + 1) if int(index) == 0 else (int(index),):
            self.ep._send(link, streams.available_modes(self.ep, link.codec, i))
        return Result(ACCEPTED)

    def _set_standard_mode(self, mode: float, now: float) -> Result:
        """MAV_CMD_DO_SET_STANDARD_MODE: the PX4 mode of a MAV_STANDARD_MODE."""
        state = streams.state_from_standard_mode(int(mode)) if math.isfinite(mode) else None
        if state is None or state is NavState.ORBIT:
            return self.ep._reject(FAILED, f"DO_SET_STANDARD_MODE: standard mode {mode} not "
                                "available")
        return self.ep.commander.set_mode(state, now)


def _deg_e7(v: int) -> float:
    return math.nan if v == INT32_MAX else v * 1e-7

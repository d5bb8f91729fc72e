"""The MAVLink endpoint of one autopilot: PX4's dialect over injected transports.

One ``Endpoint`` per vehicle (sysid from MAV_SYS_ID, compid 1). It owns one ``Link`` per
transport (link.py: its own pymavlink codec, sequence numbers and signing, its own stream rates
of PX4's GCS or onboard profile) and answers on the link a request came in on. Transports are
injected (transports.py): ``UdpTransport`` or ``MemoryLink``. The endpoint never reads a clock:
the stepping code passes the simulation time to ``poll(now)`` (decode and handle what arrived)
and ``send_telemetry(now)`` (the streams due).

This module wires the parts: it decodes what arrives and hands each message to its handler:
commands (command_protocol.py), parameters (param_protocol.py), missions, geofence and rally
points (mission_protocol.py), offboard setpoints and manual control (setpoints.py),
heartbeats, TIMESYNC and PING; it schedules the streams of telemetry.py and streams.py on each
link and sends what statustext.py queues.

Every frame in and out can go to a ``TlogWriter``. Bad input (bad CRC, bad prefix, truncated
frames, unknown ids, bad signatures, wrong target, NaN or out-of-range fields) never reaches
the commander as a valid command: it is counted in ``Endpoint.rejected`` and reported in
rate-limited STATUSTEXT messages.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator import streams, telemetry, wire
from autopilot_emulator.autopilot import Autopilot
from autopilot_emulator.command_protocol import CommandProtocol
from autopilot_emulator.commander import Commander
from autopilot_emulator.link import COMPID, SENSOR_RATES_HZ, Link, stream_interval_us
from autopilot_emulator.messages import Result
from autopilot_emulator.mission_protocol import MISSION_MESSAGE_IDS, MissionProtocol
from autopilot_emulator.param_protocol import ParamProtocol
from autopilot_emulator.setpoints import SetpointReceiver
from autopilot_emulator.statustext import RejectCounters, StatusTextQueue, bad_data_cause
from autopilot_emulator.telemetry import time_us
from autopilot_emulator.tlog import TlogWriter
from autopilot_emulator.transports import Transport

MAX_CHUNKS_PER_POLL = 1024
"""Datagrams read per link per poll at most, so a flood cannot stall the simulation (at the
50 Hz poll of ``SimLoop`` that is 51,200 datagrams/s per link)."""


class StateSource(Protocol):
    """The navigation truth telemetry is built from (an F450Airframe provides it)."""

    def read_rates(self) -> tuple[float, float, float]: ...
    def read_euler(self) -> tuple[float, float, float]: ...
    def read_position_velocity(self) -> tuple[float, float, float, float, float, float]: ...


class Endpoint:
    """PX4-style MAVLink endpoint of one autopilot; sysid from MAV_SYS_ID, compid 1."""

    def __init__(self, autopilot: Autopilot, state: StateSource,
                 tlog: TlogWriter | None = None, faults: Any = None) -> None:
        from sim_bridge.faults import FaultInjector

        self.autopilot = autopilot
        self.commander: Commander = autopilot.commander
        self.params = autopilot.params
        self.truth = state
        """The vehicle's true state (the airframe): HIGHRES_IMU and SCALED_PRESSURE on truth."""
        self.state = autopilot.navigation_source(state)
        """What telemetry reports: the estimate (or the truth of a vehicle on truth)."""
        self.faults = faults if faults is not None else FaultInjector(autopilot, state)
        """Applies MAV_CMD_INJECT_FAILURE (``sim_bridge.faults.FaultInjector``)."""
        self.sysid = int(self.params["MAV_SYS_ID"])
        self.tlog = tlog
        self.links: list[Link] = []
        self.rejected = RejectCounters()
        self.acks: dict[str, int] = {}
        self.handled: dict[str, int] = {}
        self.signing_key: bytes | None = None
        self.statustext = StatusTextQueue(self.rejected)
        """STATUSTEXT waiting to go out (statustext.py)."""
        self.param = ParamProtocol(self.params, self._send, self._reject, self._for_us)
        """The parameter protocol (param_protocol.py)."""
        self.commands = CommandProtocol(self)
        """The command protocol (command_protocol.py)."""
        self.setpoints = SetpointReceiver(self.commander, self._for_us, self._reject,
                                          self.rejected.add, lambda: self._now)
        """Offboard setpoints and manual control (setpoints.py)."""
        self._next_due_any_us = 0
        self.next_telemetry_s = 0.0
        """Simulated time of the next due stream: callers may skip send_telemetry before it."""
        self._now = 0.0
        self._handlers: dict[int, Callable[[Link, Any], None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self.commands.on_command_long,
            mavlink.MAVLINK_MSG_ID_COMMAND_INT: self.commands.on_command_int,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self.setpoints.on_position_target,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self.setpoints.on_global_target,
            mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self.setpoints.on_attitude_target,
            mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL: self.setpoints.on_manual_control,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self.param.on_request_list,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self.param.on_request_read,
            mavlink.MAVLINK_MSG_ID_PARAM_SET: self.param.on_set,
            mavlink.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            mavlink.MAVLINK_MSG_ID_PING: self._on_ping,
        }
        self.mission = MissionProtocol(
            self.commander.missions, self.commander.navigator, self.sysid, COMPID, self._send,
            self._say, self.rejected.add, lambda: self._now)
        """The mission protocol (mission, geofence, rally points; mission_protocol.py)."""
        self._handlers.update(dict.fromkeys(MISSION_MESSAGE_IDS, self.mission.handle))

    # -- links ----------------------------------------------------------------------------
    def add_link(self, transport: Transport, profile: str = "gcs", name: str = "") -> Link:
        """Serve MAVLink on an (already open) transport with PX4's ``profile`` stream rates."""
        link = Link(transport, self.sysid, profile, self.tlog, name)
        if self.autopilot.sensors is not None:
            for stream, hz in SENSOR_RATES_HZ.get(profile, {}).items():
                link.set_interval(stream, stream_interval_us(hz), 0)
        if self.signing_key is not None:
            self._sign(link)
        self.links.append(link)
        return link

    def enable_signing(self, key: bytes, initial_timestamp: int = 0) -> None:
        """MAVLink 2 signing on every link: sign outgoing frames, reject unsigned ones.

        ``initial_timestamp`` is in signing units (10 us since 2015-01-01); the caller owns
        the clock (the real-time bridge passes the wall clock, lockstep code 0).
        """
        if len(key) != 32:
            raise ValueError(f"signing key must be 32 bytes, got {len(key)}")
        self.signing_key = key
        self._signing_timestamp = initial_timestamp
        for link in self.links:
            self._sign(link)

    def _sign(self, link: Link) -> None:
        s = link.codec.signing
        s.secret_key = self.signing_key
        s.sign_outgoing = True
        s.timestamp = self._signing_timestamp
        s.allow_unsigned_callback = None

    def close(self) -> None:
        for link in self.links:
            link.transport.close()

    # -- input ----------------------------------------------------------------------------
    def poll(self, now: float) -> int:
        """Read, decode and handle everything that arrived on every link; returns the count
        of messages handled."""
        self._now = now
        links = self.links
        if now >= self.mission.next_due_s:
            self.mission.update(now, links)
        if len(links) == 1:
            # The common case at 50 Hz, kept cheap: one link, nothing arrived, nothing to say.
            data = links[0].transport.read()
            if not data:
                rej = self.rejected
                if self.commander.statustext or self.statustext.queue or \
                        rej.total != rej.reported_total:
                    self._drain_statustext(now)
                return 0
            first: bytes | None = data
        else:
            first = None
        handled = 0
        for link in links:
            read = link.transport.read
            if first is not None:
                data, first = first, None
            else:
                data = read()
            if not data:  # nothing arrived
                continue
            link.now = now
            for _ in range(MAX_CHUNKS_PER_POLL):
                handled += self._receive(link, data, now)
                data = read()
                if not data:
                    break
        rej = self.rejected
        if self.commander.statustext or self.statustext.queue or rej.total != rej.reported_total:
            self._drain_statustext(now)
        return handled

    def idle(self) -> bool:
        """Whether a ``poll`` now would do nothing: no link can have input (only in-process
        links can tell; any other counts as maybe) and nothing waits to be said."""
        for link in self.links:
            pending = getattr(link.transport, "pending", None)
            if pending is None or pending():
                return False
        if self.mission.busy:
            return False
        rej = self.rejected
        return not (self.commander.statustext or self.statustext.queue
                    or rej.total != rej.reported_total)

    def _receive(self, link: Link, data: bytes, now: float) -> int:
        codec = link.codec
        try:
            msgs = wire.parse_buffer(codec, data)
        except Exception as exc:  # noqa: BLE001 - a parser bug must not stop the vehicle
            self.rejected.add("parser_error")
            link.reset_parser()
            self._say(mavlink.MAV_SEVERITY_WARNING, f"MAVLink parser error: {exc}")
            return 0
        if codec.buf_len() > 0:
            self.rejected.add("truncated")
            link.reset_parser()
        if not msgs:
            return 0
        n = 0
        tlog = self.tlog
        for msg in msgs:
            mid = msg.get_msgId()
            if mid == mavlink.MAVLINK_MSG_ID_BAD_DATA:
                self.rejected.add(bad_data_cause(str(msg.reason)))
                continue
            if mid == mavlink.MAVLINK_MSG_ID_UNKNOWN:  # not in the dialect: CRC unverifiable
                self.rejected.add("unknown_id")
                continue
            link.stats.received += 1
            if tlog is not None:
                tlog.record(now, msg.get_msgbuf())
            handler = self._handlers.get(mid)
            if handler is None:
                continue  # a known message PX4 does not act on either (e.g. RADIO_STATUS)
            try:
                handler(link, msg)
            except Exception as exc:  # noqa: BLE001 - never let one message crash the link
                self.rejected.add("handler_error")
                self._say(mavlink.MAV_SEVERITY_ERROR,
                          f"{msg.get_type()} not handled: {exc}")
                continue
            name = msg.get_type()
            self.handled[name] = self.handled.get(name, 0) + 1
            n += 1
        return n

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        """PX4's addressing: sysid 0 (broadcast) or ours; compid 0 or ours."""
        if target_system not in (0, self.sysid):
            self.rejected.add("wrong_target")
            return False
        if target_component is not None and target_component not in (0, COMPID):
            self.rejected.add("wrong_target")
            return False
        return True

    def _on_heartbeat(self, link: Link, msg: Any) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            self.commander.gcs_heartbeat(self._now)  # NAV_DLL_ACT's link-loss clock
        if msg.type == mavlink.MAV_TYPE_GCS and msg.get_srcSystem() not in link.gcs_sysids:
            link.gcs_sysids.add(msg.get_srcSystem())
            self._say(mavlink.MAV_SEVERITY_INFO,
                      f"GCS {msg.get_srcSystem()} connected on {link.name} link")

    def _reject(self, result: int, reason: str, cause: str = "") -> Result:
        """Report a refusal; ``cause`` counts it (commands are counted at their ACK)."""
        self._say(mavlink.MAV_SEVERITY_WARNING, reason)
        if cause:
            self.rejected.add(cause)
        return Result(result, reason)

    # -- time -------------------------------------------------------------------------------------
    def _on_timesync(self, link: Link, msg: Any) -> None:
        if msg.tc1 == 0:  # a request: answer with our (simulated) time in ns
            self._send(link, link.codec.timesync_encode(int(round(self._now * 1e9)), msg.ts1))

    def _on_ping(self, link: Link, msg: Any) -> None:
        if msg.target_system == 0 and msg.target_component == 0:  # a request: echo it
            self._send(link, link.codec.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                    msg.get_srcComponent()))

    # -- output ---------------------------------------------------------------------------------
    def _send(self, link: Link, msg: Any) -> None:
        wire.send(link.codec, msg)
        link.stats.sent += 1

    def _say(self, severity: int, text: str) -> None:
        self.statustext.queue.append((severity, text))

    def announce(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """Queue a STATUSTEXT (sent on every link at the next poll or telemetry call)."""
        self._say(severity, text)

    def _drain_statustext(self, now: float) -> None:
        self.statustext.drain(now, self.commander.statustext, self.links, self._send)

    def send_telemetry(self, now: float) -> None:
        """Send every stream that is due at simulated time ``now`` on every link."""
        now_us = time_us(now)
        if now_us < self._next_due_any_us:
            return
        self._drain_statustext(now)
        next_any = 1 << 62
        for link in self.links:
            link.now = now
            due = link.next_due_us
            for name, interval in link.interval_us.items():
                if interval < 0:
                    continue
                t = due[name]
                if now_us >= t:
                    msg = self._build(link, name, now)
                    if msg is not None:
                        self._send(link, msg)
                    t += interval
                    if t <= now_us:
                        t = now_us + interval
                    due[name] = t
                if t < next_any:
                    next_any = t
        self._next_due_any_us = next_any
        self.next_telemetry_s = next_any * 1e-6 - 1e-7

    def send_now(self, names: Iterable[str], now: float, link: Link | None = None) -> None:
        """Send the named streams once, now (a training client's snapshot), as one datagram
        per link (the tlog records each message)."""
        for lk in [link] if link is not None else self.links:
            lk.now = now
            frames: list[bytes] = []
            for name in names:
                msg = self._build(lk, name, now)
                if msg is None:
                    continue
                buf = wire.encode(lk.codec, msg)
                if buf is None:  # pymavlink sends it: what came before goes first
                    self._flush(lk, frames)
                    self._send(lk, msg)
                    continue
                frames.append(buf)
                lk.stats.sent += 1
            self._flush(lk, frames)

    @staticmethod
    def _flush(link: Link, frames: list[bytes]) -> None:
        if not frames:
            return
        link.transport.write(b"".join(frames))
        if link.tlog is not None:
            for buf in frames:
                link.tlog.record(link.now, buf)
        frames.clear()

    def _build(self, link: Link, name: str, now: float) -> Any:
        builder = telemetry.BUILDERS.get(name)
        if builder is None:
            return streams.BUILDERS[name](self, link.codec, now)
        return builder(self, link.codec, now)


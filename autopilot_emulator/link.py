"""One link of an endpoint: its codec, its stream schedule and its statistics, and the link
profiles the schedule starts from.

Each link has its own pymavlink codec (sequence numbers, signing) and its own stream rates,
PX4's MAV_x_MODE profiles (``PROFILES``: the GCS or onboard defaults of PX4's
mavlink_main.cpp, ``quiet`` for training), which SET_MESSAGE_INTERVAL changes per link.
Everything a link sends goes to its transport and, when there is one, to the tlog.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator import streams
from autopilot_emulator.tlog import TlogWriter

if TYPE_CHECKING:
    from autopilot_emulator.transports import Transport

COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
"""Component id of the autopilot (PX4: MAV_COMP_ID_AUTOPILOT1)."""

HEARTBEAT_HZ = 1.0
"""HEARTBEAT rate, Hz (fixed in PX4, SET_MESSAGE_INTERVAL cannot change it)."""

# Default stream rates in Hz [PX4 mavlink_main.cpp, configure_streams_to_default, PX4_NOTES].
GCS_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": HEARTBEAT_HZ,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 15.0,
    "ATTITUDE_QUATERNION": 10.0,
    "LOCAL_POSITION_NED": 1.0,
    "GLOBAL_POSITION_INT": 5.0,
    "GPS_RAW_INT": 5.0,
    "HOME_POSITION": 0.5,
    "VFR_HUD": 4.0,
    "BATTERY_STATUS": 0.5,
}
ONBOARD_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": HEARTBEAT_HZ,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "GPS_RAW_INT": 5.0,
    "HOME_POSITION": 0.5,
    "VFR_HUD": 10.0,
    "BATTERY_STATUS": 0.5,
}
SENSOR_RATES_HZ: dict[str, dict[str, float]] = {
    "gcs": {"ESTIMATOR_STATUS": 1.0, "SCALED_PRESSURE": 1.0},
    "onboard": {"ESTIMATOR_STATUS": 1.0, "SCALED_PRESSURE": 4.0, "HIGHRES_IMU": 50.0},
}
"""Streams added on a vehicle that flies on sensors (PX4 mavlink_main.cpp's normal and onboard
sets). On truth they are served on request only."""
QUIET_RATES_HZ: dict[str, float] = {"HEARTBEAT": HEARTBEAT_HZ}
"""Training links: only the heartbeat streams; the client asks for what it needs."""
PROFILES: dict[str, dict[str, float]] = {
    "gcs": GCS_RATES_HZ | streams.STREAM_RATES_HZ["gcs"],
    "gcs_sitl": GCS_RATES_HZ | streams.STREAM_RATES_HZ["gcs"] | streams.GCS_SITL_RATES_HZ,
    "onboard": ONBOARD_RATES_HZ | streams.STREAM_RATES_HZ["onboard"],
    "onboard_low_bandwidth": streams.ONBOARD_LOW_BANDWIDTH_RATES_HZ
    | streams.STREAM_RATES_HZ["onboard_low_bandwidth"],
    "quiet": QUIET_RATES_HZ}
"""Link profiles (PX4's MAV_x_MODE): ``gcs`` Normal, ``gcs_sitl`` Normal with the rates PX4
SITL raises on its GCS link, ``onboard``, ``onboard_low_bandwidth``; ``quiet`` is ours."""

_STREAM_IDS = {
    "HEARTBEAT": mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "GPS_RAW_INT": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    "HOME_POSITION": mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    "VFR_HUD": mavlink.MAVLINK_MSG_ID_VFR_HUD,
    "BATTERY_STATUS": mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
    "ESTIMATOR_STATUS": mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
    "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    "SCALED_PRESSURE": mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE,
} | streams.STREAM_IDS
STREAM_NAMES: dict[int, str] = {v: k for k, v in _STREAM_IDS.items()}
"""Stream name by message id (what SET_MESSAGE_INTERVAL and REQUEST_MESSAGE name)."""
STREAM_IDS: dict[str, int] = dict(_STREAM_IDS)
"""Every stream a link schedules, by name: its message id (some are of MAVLink's development
dialect, as in PX4)."""


class _Sink:
    """The file object pymavlink's ``MAVLink.send`` writes to: transport + tlog."""

    def __init__(self, link: Link) -> None:
        self.link = link

    def write(self, buf: bytes) -> None:
        link = self.link
        link.transport.write(buf)
        if link.tlog is not None:
            link.tlog.record(link.now, buf)


@dataclass
class LinkStats:
    received: int = 0
    sent: int = 0


class Link:
    """One transport of an endpoint: codec, stream schedule, statistics."""

    def __init__(self, transport: Transport, sysid: int, profile: str = "gcs",
                 tlog: TlogWriter | None = None, name: str = "") -> None:
        if profile not in PROFILES:
            raise ValueError(f"link profile {profile!r}: expected one of {sorted(PROFILES)}")
        self.transport = transport
        self.profile = profile
        self.name = name or profile
        self.tlog = tlog
        self.now = 0.0
        self.codec = mavlink.MAVLink(_Sink(self), srcSystem=sysid, srcComponent=COMPID)
        self.codec.robust_parsing = True
        self.defaults_us = {k: stream_interval_us(hz) for k, hz in PROFILES[profile].items()}
        self.interval_us: dict[str, int] = dict(self.defaults_us)
        self.next_due_us: dict[str, int] = {k: 0 for k in _STREAM_IDS}
        self.stats = LinkStats()
        self.gcs_sysids: set[int] = set()

    def set_interval(self, name: str, interval_us: int, now_us: int) -> None:
        self.interval_us[name] = interval_us
        self.next_due_us[name] = now_us

    def reset_parser(self) -> None:
        """Drop a partial frame left at the end of a datagram (a truncated frame)."""
        codec = self.codec
        codec.buf = bytearray()
        codec.buf_index = 0
        codec.expected_length = mavlink.HEADER_LEN_V1 + 2


def stream_interval_us(hz: float) -> int:
    """Stream interval in microseconds; -1 for a stream that is off."""
    return int(round(1e6 / hz)) if hz > 0 else -1

"""QGroundControl's video, the way PX4 SITL's Gazebo camera gives it: the learner's camera as
H.264 over RTP on UDP (5600 by default), and a MAVLink camera component that lets QGC find
the stream by itself; the traffic drones as ADSB_VEHICLE on QGC's map.

- ``RtpH264Stream``: PyAV's libx264 (preset ultrafast, tune zerolatency, baseline profile, no
  B-frames, a keyframe every second with SPS/PPS in-band at each: a receiver joins at the next
  one) muxed as RTP, payload type 96, 90 kHz clock. PyAV's wheels bundle FFmpeg with libx264,
  which is GPL: the ``video`` extra is optional and nothing else imports this module.
- ``PayloadNode``: a MAVLink node of the vehicle's system (sysid 1) on a UDP socket of its
  own, as the Gazebo camera plugin is: the camera component (compid 100, HEARTBEAT with
  MAV_TYPE_CAMERA) answers CAMERA_INFORMATION (259) and VIDEO_STREAM_INFORMATION (269) asked
  for by REQUEST_MESSAGE (512) or the legacy MAV_CMD_REQUEST_CAMERA_INFORMATION (521) /
  MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION (2504), VIDEO_STREAM_STATUS (2505), and ACKs every
  command addressed to it; the ADS-B component (compid 156) reports the other drones.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Sequence
from fractions import Fraction
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator import wire
from sim_bridge.frames import GeoOrigin

CAMERA_COMPID = mavlink.MAV_COMP_ID_CAMERA
"""100: QGC treats compids 100-105 of a vehicle's system as its cameras."""
ADSB_COMPID = mavlink.MAV_COMP_ID_ADSB
RTP_PAYLOAD_TYPE = 96
RTP_PACKET_BYTES = 1200
HEARTBEAT_PERIOD_S = 1.0
ADSB_PERIOD_S = 0.5
"""ADSB_VEHICLE per drone every this many seconds of wall time."""


def parse_udp_url(url: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` (or ``HOST:PORT``) as (host, port)."""
    rest = url[len("udp://"):] if url.startswith("udp://") else url
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536 or not host:
        raise ValueError(f"video URL {url!r}: expected udp://HOST:PORT")
    return host, int(port)


def sdp(host: str, port: int) -> str:
    """The SDP a receiver opens the stream with (FFmpeg: protocol_whitelist file,udp,rtp)."""
    return ("v=0\r\no=- 0 0 IN IP4 127.0.0.1\r\ns=counterdrone camera\r\n"
            f"c=IN IP4 {host}\r\nt=0 0\r\nm=video {port} RTP/AVP {RTP_PAYLOAD_TYPE}\r\n"
            f"a=rtpmap:{RTP_PAYLOAD_TYPE} H264/90000\r\n"
            f"a=fmtp:{RTP_PAYLOAD_TYPE} packetization-mode=1\r\n")


class RtpH264Stream:
    """RGB frames in, H.264 RTP datagrams out to ``udp://HOST:PORT``."""

    def __init__(self, url: str, width: int, height: int, fps: float = 25.0,
                 bitrate_bps: int = 1_500_000) -> None:
        self.host, self.port = parse_udp_url(url)
        if width % 2 or height % 2:
            raise ValueError(f"H.264 4:2:0 needs an even frame size, got {width}x{height}")
        self.width, self.height, self.fps = width, height, fps
        self.bitrate_bps = bitrate_bps
        self.frames_sent = 0
        self._out: Any = None
        self._stream: Any = None

    def open(self) -> None:
        import av

        self._out = av.open(f"rtp://{self.host}:{self.port}?pkt_size={RTP_PACKET_BYTES}",
                            mode="w", format="rtp")
        gop = max(1, int(round(self.fps)))
        st = self._out.add_stream("libx264", rate=Fraction(self.fps).limit_denominator(1000))
        st.width, st.height, st.pix_fmt = self.width, self.height, "yuv420p"
        st.bit_rate = self.bitrate_bps
        st.options = {"preset": "ultrafast", "tune": "zerolatency", "profile": "baseline",
                      "x264-params": f"keyint={gop}:min-keyint={gop}:scenecut=0:bframes=0:"
                                     "repeat-headers=1"}
        st.codec_context.time_base = Fraction(1, 90000)
        self._stream = st

    def send(self, rgb: np.ndarray) -> None:
        """Encode one frame (H x W x 3 uint8 RGB, the stream's size) and send its packets."""
        import av

        if self._out is None:
            self.open()
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame = frame.reformat(format="yuv420p")
        frame.pts = int(round(self.frames_sent * 90000 / self.fps))
        frame.time_base = Fraction(1, 90000)
        for packet in self._stream.encode(frame):
            self._out.mux(packet)
        self.frames_sent += 1

    def close(self) -> None:
        if self._out is not None:
            try:
                for packet in self._stream.encode(None):
                    self._out.mux(packet)
            except Exception:  # noqa: BLE001 - flushing a closed socket: nothing to save
                pass
            self._out.close()
            self._out = None


class PayloadNode:
    """The vehicle's camera (compid 100) and ADS-B receiver (compid 156) on one UDP socket
    that sends to the ground stations at ``gcs``, ``(host, port)`` each."""

    def __init__(self, gcs: Sequence[tuple[str, int]], video_port: int, width: int,
                 height: int, fps: float, sysid: int = 1, origin: GeoOrigin | None = None
                 ) -> None:
        self.gcs = list(gcs)
        self.video_port = video_port
        self.width, self.height, self.fps = width, height, fps
        self.sysid = sysid
        self.origin = origin or GeoOrigin()
        self.requests: dict[str, int] = {}
        """Requests answered, by what was sent back."""
        self.rejected = 0
        self._sock: socket.socket | None = None
        self._peers: set[tuple[str, int]] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._boot = time.monotonic()
        self._cam = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=CAMERA_COMPID)
        self._adsb = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=ADSB_COMPID)
        self._next_adsb = 0.0
        self.drones: Callable[[], list[tuple[int, tuple[float, float, float],
                                             tuple[float, float, float]]]] | None = None
        """The other drones: (sysid, NED position m, NED velocity m/s), for ADSB_VEHICLE."""

    @property
    def stream_uri(self) -> str:
        return f"udp://0.0.0.0:{self.video_port}"

    # pymavlink's file interface: each encoded frame goes to every ground station.
    def write(self, data: bytes) -> None:
        sock = self._sock
        if sock is None:
            return
        for peer in {*self.gcs, *self._peers}:
            try:
                sock.sendto(data, peer)
            except OSError:
                pass

    def open(self) -> None:
        self._sock = sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        local = all(h in ("127.0.0.1", "localhost") for h, _ in self.gcs)
        sock.bind(("127.0.0.1" if local else "0.0.0.0", 0))
        sock.settimeout(0.1)
        wire.start_socket_threads((self._receive_loop, self._periodic_loop), "payload",
                                  self._threads)

    def close(self) -> None:
        wire.stop_socket_threads(self._stop, self._threads, self._sock)
        self._sock = None

    def _send(self, codec: Any, msg: Any) -> None:
        with self._lock:
            wire.send(codec, msg)

    def _ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1e3)

    # -- periodic: heartbeats and traffic ------------------------------------------------------
    def _periodic_loop(self) -> None:
        next_hb = 0.0
        while not self._stop.wait(0.05):
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + HEARTBEAT_PERIOD_S
                self._send(self._cam, self._cam.heartbeat_encode(
                    mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavlink.MAV_STATE_ACTIVE))
            if now >= self._next_adsb and self.drones is not None:
                self._next_adsb = now + ADSB_PERIOD_S
                for msg in self.adsb_messages(self.drones()):
                    self._send(self._adsb, msg)

    def adsb_messages(self, drones: list[tuple[int, tuple[float, float, float],
                                               tuple[float, float, float]]]) -> list[Any]:
        out = []
        for sysid, (n, e, d), (vn, ve, vd) in drones:
            lat, lon, alt = self.origin.geodetic_from_ned(n, e, d)
            heading = math.degrees(math.atan2(ve, vn)) % 360.0
            flags = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
                     | mavlink.ADSB_FLAGS_VALID_HEADING | mavlink.ADSB_FLAGS_VALID_VELOCITY
                     | mavlink.ADSB_FLAGS_VALID_CALLSIGN | mavlink.ADSB_FLAGS_SIMULATED)
            out.append(self._adsb.adsb_vehicle_encode(
                0xC0FF00 + sysid, int(round(lat * 1e7)), int(round(lon * 1e7)),
                mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC, int(round(alt * 1000.0)),
                int(round(heading * 100.0)) % 36000, int(round(math.hypot(vn, ve) * 100.0)),
                int(round(-vd * 100.0)), f"DRONE{sysid:02d}".encode(),
                mavlink.ADSB_EMITTER_TYPE_UAV, 1, flags, 0))
        return out

    # -- requests -------------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        wire.receive_datagrams(lambda: self._sock, self._stop, self._on_datagram,
                               self._count_rejected)

    def _count_rejected(self) -> None:
        self.rejected += 1

    def _on_datagram(self, msgs: list[Any], addr: Any) -> None:
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.rejected += 1
            elif msg.get_type() == "COMMAND_LONG":
                self._peers.add(addr)
                self.handle_command(msg)

    def handle_command(self, msg: Any) -> None:
        if msg.target_system not in (0, self.sysid) or \
                msg.target_component not in (0, CAMERA_COMPID):
            return
        c = msg.command
        answer: str | None = None
        if c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            answer = {mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION: "CAMERA_INFORMATION",
                      mavlink.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION:
                          "VIDEO_STREAM_INFORMATION",
                      mavlink.MAVLINK_MSG_ID_VIDEO_STREAM_STATUS: "VIDEO_STREAM_STATUS",
                      }.get(int(msg.param1) if math.isfinite(msg.param1) else -1)
        elif c == mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION:
            answer = "CAMERA_INFORMATION"
        elif c == mavlink.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION:
            answer = "VIDEO_STREAM_INFORMATION"
        elif c == mavlink.MAV_CMD_REQUEST_VIDEO_STREAM_STATUS:
            answer = "VIDEO_STREAM_STATUS"
        if msg.target_component == 0 and answer is None:
            return  # a broadcast command for someone else: the autopilot answers it
        result = mavlink.MAV_RESULT_ACCEPTED if answer else mavlink.MAV_RESULT_UNSUPPORTED
        self._send(self._cam, self._cam.command_ack_encode(
            c, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if answer is None:
            self.rejected += 1
            return
        self.requests[answer] = self.requests.get(answer, 0) + 1
        self._send(self._cam, self._build(answer))

    def _build(self, name: str) -> Any:
        cam = self._cam
        if name == "CAMERA_INFORMATION":
            return cam.camera_information_encode(
                self._ms(), list(b"counterdrone".ljust(32, b"\0")),
                list(b"learner FPV".ljust(32, b"\0")),
                1, 0.0, 0.0, 0.0, self.width, self.height, 0,
                mavlink.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM, 0, b"")
        hfps = float(self.fps)
        if name == "VIDEO_STREAM_INFORMATION":
            return cam.video_stream_information_encode(
                1, 1, mavlink.VIDEO_STREAM_TYPE_RTPUDP,
                mavlink.VIDEO_STREAM_STATUS_FLAGS_RUNNING, hfps, self.width, self.height,
                1_500_000, 0, 90, b"learner FPV", self.stream_uri.encode(),
                mavlink.VIDEO_STREAM_ENCODING_H264)
        return cam.video_stream_status_encode(
            1, mavlink.VIDEO_STREAM_STATUS_FLAGS_RUNNING, hfps, self.width, self.height,
            1_500_000, 0, 90)

"""QGroundControl's video: the station's camera as H.264 RTP (decoded back with PyAV), the
MAVLink camera component answering QGC's discovery requests, traffic as ADSB_VEHICLE."""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from scenarios.pilot_station.episodes import StationConfig
from scenarios.pilot_station.server import PilotStation
from scenarios.presets import resolve
from sim_bridge.frames import GeoOrigin
from sim_bridge.qgc_video import CAMERA_COMPID, PayloadNode, parse_udp_url, sdp


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


HANG_S = 120.0
"""A limit on waits for an event (a datagram, a socket bound) that fails only a hang: a loaded
machine takes longer, never fails on it."""


def udp_port_bound(port: int) -> bool:
    """Whether some socket of this machine is bound to UDP ``port`` (Linux's /proc/net)."""
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        if any(int(row.split()[1].rsplit(":", 1)[1], 16) == port for row in rows):
            return True
    return False


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(float) - b.astype(float)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


def test_station_rtp_video_decodes_back_to_its_frames(tmp_path: Path) -> None:
    port = free_udp_port()
    sdp_file = tmp_path / "camera.sdp"
    sdp_file.write_text(sdp("127.0.0.1", port))
    decoded: list[np.ndarray] = []
    errors: list[BaseException] = []
    want = 40

    def receive() -> None:  # QGC's side: udpsrc ! rtph264depay ! decode, here FFmpeg's
        try:
            with av.open(str(sdp_file), format="sdp", timeout=(HANG_S, HANG_S),
                         options={"protocol_whitelist": "file,udp,rtp"}) as c:
                for frame in c.decode(video=0):
                    decoded.append(frame.to_ndarray(format="rgb24"))
                    if len(decoded) >= want:
                        return
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            errors.append(exc)

    rx = threading.Thread(target=receive)
    rx.start()
    # The receiver's socket is bound before the first datagram is sent.
    end = time.monotonic() + HANG_S
    while not udp_port_bound(port):
        assert time.monotonic() < end and rx.is_alive(), (errors, "the receiver never bound")
        time.sleep(0.01)
    st = PilotStation(StationConfig(scenario="thesis/ch7-3d-stationary", out_dir=tmp_path,
                                    urls=()), resolve, port=0)
    line = st.add_video(f"udp://127.0.0.1:{port}")
    assert f"127.0.0.1:{port}" in line
    st.start_in_thread()
    try:
        rx.join(timeout=HANG_S)
        sent = list(st.recent_frames)
    finally:
        st.stop_thread()
    assert not errors, errors
    assert not rx.is_alive(), f"{len(decoded)} frames decoded in {HANG_S:g} s: hung"
    assert len(decoded) >= want
    assert decoded[0].shape == sent[0].rgb.shape == (144, 256, 3)
    # Each decoded frame is one the station rendered, to within H.264's loss.
    scores = [max(psnr(d, f.rgb) for f in sent) for d in decoded[-20:]]
    assert min(scores) >= 30.0, scores


def _qgc(port: int) -> Any:
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                      source_component=190)
    return conn


def _wait(conn: Any, kind: str, timeout: float = HANG_S, **match: Any) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = conn.recv_match(type=kind, blocking=True, timeout=0.2)
        if msg is not None and all(getattr(msg, k) == v for k, v in match.items()):
            return msg
    raise AssertionError(f"no {kind} {match}")


def test_camera_component_answers_qgc_discovery() -> None:
    port = free_udp_port()
    node = PayloadNode([("127.0.0.1", port)], video_port=5600, width=256, height=144, fps=25.0)
    conn = _qgc(port)
    node.open()
    try:
        hb = _wait(conn, "HEARTBEAT", type=mavlink.MAV_TYPE_CAMERA)
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, CAMERA_COMPID)
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_INVALID
        # QGC alternates REQUEST_MESSAGE and the legacy commands.
        conn.mav.command_long_send(1, CAMERA_COMPID, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION, 0, 0, 0, 0, 0, 0)
        ack = _wait(conn, "COMMAND_ACK", command=mavlink.MAV_CMD_REQUEST_MESSAGE)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.target_system == 255
        info = _wait(conn, "CAMERA_INFORMATION")  # after its ACK, as PX4 answers
        assert info.flags & mavlink.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
        assert (info.resolution_h, info.resolution_v) == (256, 144)
        conn.mav.command_long_send(1, CAMERA_COMPID, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mavlink.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION, 0, 0, 0, 0,
                                   0, 0)
        vsi = _wait(conn, "VIDEO_STREAM_INFORMATION")
        assert vsi.type == mavlink.VIDEO_STREAM_TYPE_RTPUDP
        assert vsi.uri == "udp://0.0.0.0:5600"
        assert vsi.encoding == mavlink.VIDEO_STREAM_ENCODING_H264
        conn.mav.command_long_send(1, CAMERA_COMPID,
                                   mavlink.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION, 0,
                                   1, 0, 0, 0, 0, 0, 0)
        assert _wait(conn, "VIDEO_STREAM_INFORMATION").uri == "udp://0.0.0.0:5600"
        conn.mav.command_long_send(1, CAMERA_COMPID, mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION,
                                   0, 1, 0, 0, 0, 0, 0, 0)
        _wait(conn, "CAMERA_INFORMATION")
        # A camera command this camera does not have: ACKed UNSUPPORTED, never ignored.
        conn.mav.command_long_send(1, CAMERA_COMPID, mavlink.MAV_CMD_IMAGE_START_CAPTURE, 0,
                                   0, 1, 1, 0, 0, 0, 0)
        ack = _wait(conn, "COMMAND_ACK", command=mavlink.MAV_CMD_IMAGE_START_CAPTURE)
        assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
        assert node.requests == {"CAMERA_INFORMATION": 2, "VIDEO_STREAM_INFORMATION": 2}
    finally:
        node.close()
        conn.close()


def test_traffic_drones_as_adsb_vehicle() -> None:
    port = free_udp_port()
    node = PayloadNode([("127.0.0.1", port)], video_port=5600, width=256, height=144, fps=25.0)
    node.drones = lambda: [(2, (30.0, -12.0, -6.0), (1.0, 1.0, -0.5))]
    conn = _qgc(port)
    node.open()
    try:
        msg = _wait(conn, "ADSB_VEHICLE")
    finally:
        node.close()
        conn.close()
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, mavlink.MAV_COMP_ID_ADSB)
    lat, lon, alt = GeoOrigin().geodetic_from_ned(30.0, -12.0, -6.0)
    assert msg.lat == round(lat * 1e7) and msg.lon == round(lon * 1e7)
    assert msg.altitude == round(alt * 1000)
    assert msg.heading == 4500 and msg.hor_velocity == round(math.sqrt(2) * 100)
    assert msg.ver_velocity == 50 and msg.callsign == "DRONE02"
    assert msg.emitter_type == mavlink.ADSB_EMITTER_TYPE_UAV


@pytest.mark.parametrize("bad", ["udp://nohost", "udp://:5600", "udp://h:0", "tcp://h:5600x"])
def test_bad_video_urls(bad: str) -> None:
    with pytest.raises(ValueError):
        parse_udp_url(bad)

"""Integration over real UDP sockets: ``counterdrone bridge`` as a subprocess, flown by real
clients (MAVSDK, MAVProxy) and by a pymavlink script sending signed, unsigned and bad input.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.transports import UDP_RCVBUF_BYTES
from sim_bridge.bridge import replay
from sim_bridge.frames import GeoOrigin
from tests.data.record_fixtures import bad_frames
from tests.mavlink_helpers import ARM, read_tlog

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
CLIENTS = Path(__file__).resolve().parent / "clients"


HANG_S = 120.0
"""The limit of a wait for an event (a banner, an answer, an exit): a guard against a hang,
never a speed bound (a loaded machine's real-time bridge only answers later)."""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class BridgeProcess:
    """``counterdrone bridge ... --json`` in a subprocess; ``stop()`` sends SIGINT."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            [str(BIN / "counterdrone"), "bridge", "--json", *args], cwd=cwd,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert self.proc.stdout is not None
        self.banner: list[str] = []
        deadline = time.monotonic() + HANG_S
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"bridge exited: {self.banner}")
            self.banner.append(line.rstrip())
            if line.startswith("Ctrl-C stops"):
                return
        raise TimeoutError("bridge did not start")

    def stop(self) -> dict[str, Any]:
        self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=HANG_S)
        assert self.proc.returncode == 0, out
        return dict(json.loads(out.strip().splitlines()[-1]))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@contextmanager
def bridge(args: list[str], cwd: Path) -> Iterator[BridgeProcess]:
    b = BridgeProcess(args, cwd)
    try:
        yield b
    finally:
        b.kill()


def run_client(script: str, *args: str, timeout_s: float = 600.0) -> dict[str, Any]:
    """Run a client of tests/clients; ``timeout_s`` guards a hang (its waits are for events
    and simulated time, each within its own HANG_S)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, str(CLIENTS / script), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout_s)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return dict(json.loads(done.stdout.strip().splitlines()[-1]))


def test_bridge_banner_and_bad_arguments(tmp_path: Path) -> None:
    port = free_udp_port()
    with bridge(["--mavlink", f"udpin:127.0.0.1:{port}", "--duration", "0.5"], tmp_path) as b:
        assert any(f"udpin:127.0.0.1:{port}" in line and "listens" in line
                   for line in b.banner)
        out, _ = b.proc.communicate(timeout=HANG_S)  # --duration: stops by itself
        assert json.loads(out.strip().splitlines()[-1])["sim_time_s"] == pytest.approx(0.5)
    with bridge(["--mavlink", f"udpin:127.0.0.1:{port}", "--duration", "4", "--speed", "4"],
                tmp_path) as b:
        t = time.monotonic()  # from the banner: 4 s simulated at x4 is 1 s of wall clock
        out, _ = b.proc.communicate(timeout=HANG_S)
        wall = time.monotonic() - t
    assert json.loads(out.strip().splitlines()[-1])["sim_time_s"] == pytest.approx(4.0)
    # Real-time pacing is a wall-clock behaviour, so it is checked on the wall clock, from
    # below only: a paced bridge is never faster than x4 and a loaded machine only makes it
    # slower (no upper bound is asserted). The clock starts after the banner is printed and
    # stops after the bridge's teardown (about 0.3 s: 1.3 s measured on an idle machine), so
    # only a read of the banner that this process was kept from for more than that could
    # fail it. An unpaced bridge took 0.46 s for the same 4 s on the same machine.
    assert wall > 0.95, wall
    for bad in (["--mavlink", "tcp:1.2.3.4:5"], ["--signing-key", "abc"],
                ["--scenario", "nope"], ["--sensors", "nope"]):
        done = subprocess.run([str(BIN / "counterdrone"), "bridge", *bad], cwd=tmp_path,
                              capture_output=True, text=True, timeout=HANG_S)
        assert done.returncode == 2, (bad, done.stdout, done.stderr)
    assert "unknown profile 'nope'" in done.stderr, done.stderr


@pytest.mark.parametrize(("scenario", "sensors", "expected"), [
    ("hover", None, "ideal"), ("hover", "rtk", "rtk"),
    ("open-sky-30m", None, "ideal"), ("open-sky-30m", "gps", "gps")])
def test_bridge_sensors_option_sets_the_learners_profile(
        scenario: str, sensors: str | None, expected: str) -> None:
    from scenarios.presets import resolve
    from sim_bridge.bridge import Bridge, BridgeConfig

    b = Bridge(BridgeConfig(scenario=scenario, sensors=sensors, resolver=resolve,
                            urls=(f"udpin:127.0.0.1:{free_udp_port()}",)))
    try:
        b.open()
        assert b.loop is not None
        suite = b.loop.sim.vehicles[0].autopilot.sensors
        assert b.summary()["sensors"] == expected
        assert (suite is None) if expected == "ideal" else suite.profile.name == expected
    finally:
        b.close()


def test_mavsdk_arms_takes_off_flies_offboard_and_lands(tmp_path: Path) -> None:
    port = free_udp_port()
    tlog = tmp_path / "mavsdk.tlog"
    with bridge(["--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2", "--tlog",
                 str(tlog)], tmp_path) as b:
        seen = run_client("mavsdk_flight.py", str(port))
        summary = b.stop()
    assert seen["ok"]
    assert seen["modes"][-5:] == ["TAKEOFF", "HOLD", "OFFBOARD", "HOLD", "LAND"]
    assert seen["takeoff_altitude_param_m"] == pytest.approx(3.0)
    assert seen["alt_after_takeoff_m"] > 2.5
    vn, ve, vd = seen["velocity_ned_m_s"]
    assert abs(ve - 2.0) < 0.3 and abs(vn) < 0.3 and abs(vd) < 0.3
    assert abs(seen["yaw_after_ned_deg"] - 90.0) < 5.0
    assert seen["yaw_after_body_deg"] > 20.0  # 20 deg/s yaw rate for 3 s
    assert abs(seen["quaternion_norm"] - 1.0) < 1e-3
    assert seen["moved_m"][1] > 4.0 and seen["in_air_at_end"] is False
    assert summary["mode"] == "LAND" and summary["armed"] is False
    assert summary["rejected_total"] == 0
    assert summary["acks"] == {"MAV_RESULT_ACCEPTED": summary["acks"]["MAV_RESULT_ACCEPTED"]}
    # The tlog was closed on SIGINT and replays exactly.
    out = replay(tlog)
    assert out["position_samples_compared"] > 10
    assert out["max_position_deviation_m"] == 0.0


AUTO_LAND = 100925440
"""HEARTBEAT custom_mode of AUTO.LAND (main 4, sub 6)."""
EKF2_NOAID_TOUT_S = 5.0
"""The parameter's default (5,000,000 us): how long the estimate outlives its last GPS."""


def test_mavsdk_on_gps_sensors_injects_gps_failure_and_lands(tmp_path: Path) -> None:
    """The MAVSDK client on ``--sensors gps``: a converged estimate, GPS info, a draining
    battery, SYS_FAILURE_EN set by the Param plugin, and the GPS-off failover to AUTO.LAND
    after EKF2_NOAID_TOUT, landing and disarming."""
    port = free_udp_port()
    tlog = tmp_path / "gps.tlog"
    with bridge(["--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2", "--sensors", "gps",
                 "--tlog", str(tlog)], tmp_path) as b:
        assert any("sensors gps" in line for line in b.banner), b.banner
        seen = run_client("mavsdk_gps_failure.py", str(port))
        summary = b.stop()
    assert seen["ok"], seen
    assert summary["sensors"] == "gps"
    # GPS before the fault: a 3D fix with satellites, the accuracy the profile reports.
    for key in ("gps_before", "gps_in_flight"):
        assert seen[key]["fix_type"] == "FIX_3D" and seen[key]["satellites"] > 0, seen[key]
        assert 0.0 < seen[key]["h_acc_m"] < 5.0
    # Offboard velocity on the estimate: looser than on truth.
    assert seen["modes"][-4:] == ["TAKEOFF", "HOLD", "OFFBOARD", "LAND"], seen["modes"]
    assert seen["alt_after_takeoff_m"] > 2.5
    vn, ve, vd = seen["velocity_ned_m_s"]
    assert abs(ve - 2.0) < 0.5 and abs(vn) < 0.5 and abs(vd) < 0.5
    assert abs(seen["yaw_after_ned_deg"] - 90.0) < 10.0
    assert seen["moved_m"][1] > 4.0
    # Refused while SYS_FAILURE_EN is 0: by MAVSDK itself (it read the parameter: DISABLED)
    # or, when its read did not answer in time, by the vehicle (DENIED). The plugin created
    # while the parameter was 1 usually keeps "enabled", sends the command and gets the
    # vehicle's DENIED; on a loaded machine its own read of the parameter can answer after
    # the parameter went back to 0, and then MAVSDK refuses by itself (DISABLED; seen in 1 of
    # 5 loaded runs). The vehicle's DENIED is also asserted without MAVSDK in between
    # (tests/test_sensors.py).
    assert seen["sys_failure_en_before"] == 0 and seen["sys_failure_en_after"] == 1
    assert seen["inject_before_enable"] in ("DISABLED", "DENIED")
    assert seen["inject_gps_ok_enabled"] == "SUCCESS"
    assert seen["inject_with_param_back_at_0"] in ("DISABLED", "DENIED")
    assert seen["inject_after_enable"] == "SUCCESS"
    # The reaction, seen by MAVSDK: health's global position at once, LAND, landed, disarmed.
    assert seen["reaction_order"] == ["global_position_not_ok", "land"], seen
    assert seen["gps_after_failure"]["fix_type"] in ("NO_GPS", "NO_FIX")
    assert seen["in_air_at_end"] is False and seen["armed_at_end"] is False
    assert seen["landed_state_at_end"] == "ON_GROUND"
    assert "Failsafe: position estimate lost, descending" in seen["status_texts"]
    assert summary["mode"] == "LAND" and summary["armed"] is False
    # The battery drained while flying (BATTERY_STATUS through MAVSDK).
    start, mid, end = (seen[k] for k in ("battery_start", "battery_in_flight", "battery_end"))
    assert end["remaining_percent"] < start["remaining_percent"]
    assert mid["voltage_v"] < start["voltage_v"] and mid["current_a"] > 5.0
    # In simulated time (the tlog): the 420 ACKs; the failsafe EKF2_NOAID_TOUT after the last
    # GPS sample fused (at most one 5 Hz GPS period before the accepted GPS-off), announced
    # at once and shown by the next 1 Hz HEARTBEAT as AUTO.LAND; landed, disarmed, no crash.
    log = read_tlog(tlog)
    acks = [(m._timestamp, m.result) for m in log["COMMAND_ACK"]
            if m.command == mavlink.MAV_CMD_INJECT_FAILURE]
    sent = [(key, ok) for key, ok in (("inject_before_enable", False),
                                      ("inject_gps_ok_enabled", True),
                                      ("inject_with_param_back_at_0", False),
                                      ("inject_after_enable", True))
            if seen[key] != "DISABLED"]  # what MAVSDK refused by itself never reached the vehicle
    assert [r for _, r in acks] == [mavlink.MAV_RESULT_ACCEPTED if ok else
                                    mavlink.MAV_RESULT_DENIED for _, ok in sent]
    t_fail = acks[-1][0]
    t_text = min(m._timestamp for m in log["STATUSTEXT"]
                 if m.text == "Failsafe: position estimate lost, descending")
    assert EKF2_NOAID_TOUT_S - 0.25 < t_text - t_fail <= EKF2_NOAID_TOUT_S + 0.05, \
        t_text - t_fail
    t_land = min(m._timestamp for m in log["HEARTBEAT"]
                 if m.custom_mode == AUTO_LAND and m._timestamp > t_fail)
    assert 0.0 <= t_land - t_text <= 1.0 + 1e-6, t_land - t_text
    gps_bad = min(m._timestamp for m in log["SYS_STATUS"] if m._timestamp > t_fail and not
                  m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS)
    assert gps_bad - t_fail < 1.5
    texts = [m.text for m in log["STATUSTEXT"]]
    assert not any(t.startswith("Crash detected") for t in texts)
    assert texts.index("Landing detected") < texts.index(
        "Disarmed by auto-disarm after landing")
    # The session replays exactly, on the same profile (the bridge's "sensors: gps" tag).
    out = replay(tlog)
    assert out["sensors"] == "gps" and out["position_samples_compared"] > 10
    assert out["max_position_deviation_m"] == 0.0


def test_mavproxy_shows_mode_arms_takes_off_and_lands(tmp_path: Path) -> None:
    port = free_udp_port()
    state = tmp_path / "mavproxy"
    state.mkdir()
    with bridge(["--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2"], tmp_path) as b:
        seen = run_client("mavproxy_flight.py", str(port), str(state))
        summary = b.stop()
    assert seen["ok"]
    assert "Mode LOITER" in seen["seen"]["mode"]
    assert seen["seen"]["takeoff_mode"].startswith("TAKEOFF>")
    assert seen["seen"]["land_mode"].startswith("LAND>")
    assert summary["mode"] == "LAND" and summary["armed"] is False
    assert summary["acks"].get("MAV_RESULT_ACCEPTED", 0) >= 3
    assert summary["handled"]["COMMAND_LONG"] >= 3 and summary["handled"]["HEARTBEAT"] >= 5
    # MAVProxy's own tlog of the session is readable by pymavlink and holds our heartbeats.
    logs = list(state.rglob("*.tlog"))
    assert logs
    conn = mavutil.mavlink_connection(str(logs[0]))
    hb = conn.recv_match(type="HEARTBEAT", condition="HEARTBEAT.autopilot==12")
    assert hb is not None and hb.custom_mode in (50593792, 33816576, 100925440)


class UdpClient:
    """A pymavlink client sending to a bridge that listens (udpin) on ``port``."""

    def __init__(self, port: int, key: bytes | None = None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                               source_component=190, dialect="common")
        # As large a buffer as the bridge's own: a test process starved on a loaded machine
        # must not lose the bridge's answers to a full socket while it is not reading.
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                     0)

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)

    def wait(self, mtype: str, timeout_s: float, **fields: Any) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=mtype, blocking=True, timeout=0.05)
            if m is not None and all(getattr(m, k) == v for k, v in fields.items()):
                return m
        return None

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def ping(self, seq: int, timeout_s: float) -> Any:
        """A PING request and its echo: the bridge has read everything sent before it. Asked
        again every 5 s while no echo comes (an answer is a datagram a loaded kernel may drop
        as well); None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.ping_send(seq, seq, 0, 0)
            echo = self.wait("PING", min(5.0, max(0.0, deadline - time.monotonic())), seq=seq)
            if echo is not None:
                return echo
        return None


def test_signing_rejects_unsigned_frames_over_udp(tmp_path: Path) -> None:
    port = free_udp_port()
    key = bytes(range(100, 132))
    with bridge(["--mavlink", f"udpin:127.0.0.1:{port}", "--signing-key", key.hex()],
                tmp_path) as b:
        unsigned = UdpClient(port)
        for _ in range(3):
            unsigned.heartbeat()
            unsigned.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                             mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        # No answer to unsigned frames: a negative wait (a late ACK that a loaded machine let
        # slip past this second would still fail the exact counts of the summary below).
        assert unsigned.wait("COMMAND_ACK", 1.0) is None
        signed = UdpClient(port, key)
        signed.heartbeat()
        signed.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        ack = signed.wait("COMMAND_ACK", HANG_S)
        assert ack is not None and ack.result == 0
        hb = signed.wait("HEARTBEAT", HANG_S)
        assert hb is not None and hb.get_signed()
        summary = b.stop()
    assert summary["rejected"] == {"bad_signature": 6}
    assert summary["acks"] == {"MAV_RESULT_ACCEPTED": 1}


BURST_WINDOW = 100
"""Frames of the burst between two PING round trips: 100 small datagrams take well under
Linux's default 208 KiB receive buffer (the bridge asks for 1 MiB)."""


def test_burst_and_bad_input_over_udp_keep_it_flying(tmp_path: Path) -> None:
    """Bad frames of every kind, then 100,000 messages paced at up to 20,000/s: the drone
    holds its hover, every bad frame is counted, and a command afterwards is answered. How fast
    the answer comes is printed (a speed figure, not asserted: it varies with the machine's
    load). The burst goes in windows of BURST_WINDOW, each followed by a PING whose echo is
    awaited: no more than a window is ever queued in the bridge's socket, so the kernel drops
    none however slowly a loaded machine's bridge reads, and the counts below are of what the
    bridge was sent, not of what a machine's speed let through."""
    port = free_udp_port()
    with bridge(["--mavlink", f"udpin:127.0.0.1:{port}"], tmp_path) as b:
        c = UdpClient(port)
        c.heartbeat()
        c.command(ARM, 1.0)
        assert c.wait("COMMAND_ACK", HANG_S, command=ARM).result == 0
        c.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, *([math.nan] * 6),
                                     GeoOrigin().alt_m + 3.0)
        assert c.wait("COMMAND_ACK", HANG_S, command=mavlink.MAV_CMD_NAV_TAKEOFF).result == 0
        # Climb to 3 m and settle in LOITER: waited for on the vehicle's own telemetry (a
        # loaded machine's real-time bridge gets there later); 120 s only guards a hang.
        before = None
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            c.drain()
            before = c.wait("LOCAL_POSITION_NED", 10.0)
            if before is not None and abs(before.z + 3.0) < 0.1 and abs(before.vz) < 0.05:
                break
        assert before is not None and abs(before.z + 3.0) < 0.3
        enc = mavlink.MAVLink(None, 200, 1)
        nan = math.nan
        rng = np.random.default_rng(7)
        frames = bad_frames(enc, rng)
        frames += [bytes(m.pack(enc)) for m in (
            enc.heartbeat_encode(6, 8, 0, 0, 4),
            enc.command_long_encode(9, 1, ARM, 0, 0, 21196, 0, 0, 0, 0, 0),
            enc.set_position_target_local_ned_encode(0, 1, 1, 1, 0x9C7, 0, 0, 0, nan, 0, 0, 0,
                                                     0, 0, 0, 0),
            enc.manual_control_encode(1, 3000, 0, 500, 0, 0),
        )]
        sock = c.conn.port
        dest = ("127.0.0.1", port)
        rate, total = 20_000, 100_000
        sent = 0
        t0 = time.monotonic()
        while sent < total:  # a slower machine takes longer; the count is fixed
            target = min(int((time.monotonic() - t0) * rate), total)
            while sent < target:
                sock.sendto(frames[sent % len(frames)], dest)
                sent += 1
                if sent % BURST_WINDOW == 0:  # the bridge has read the window: the next one
                    seq = sent // BURST_WINDOW
                    assert c.ping(seq, HANG_S) is not None, "no PING echo"
            time.sleep(0.0005)
        c.drain()
        latencies = []
        for _ in range(5):
            t = time.perf_counter()
            c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            # The ACK waits behind whatever of the burst the kernel still buffers: a loaded
            # machine takes longer (the latency is printed, not asserted); 60 s only guards
            # against a bridge that stopped answering.
            ack = c.wait("COMMAND_ACK", 60.0, command=mavlink.MAV_CMD_REQUEST_MESSAGE)
            assert ack is not None and ack.result == 0
            latencies.append(time.perf_counter() - t)
        c.drain()
        after = c.wait("LOCAL_POSITION_NED", HANG_S)
        summary = b.stop()
    print(f"ACK latencies after the burst {latencies}, sent {sent}, rejected "
          f"{summary['rejected_total']}, handled {summary['handled']}")
    assert math.dist((before.x, before.y, before.z), (after.x, after.y, after.z)) < 0.2
    assert summary["armed"] is True and summary["mode"] == "LOITER"
    rej = summary["rejected"]
    for cause in ("bad_prefix", "bad_crc", "truncated", "unknown_id", "wrong_target",
                  "bad_setpoint", "bad_manual_control"):
        assert rej.get(cause, 0) > 1000, (cause, rej)
    assert summary["rejected_total"] > 0.5 * sent

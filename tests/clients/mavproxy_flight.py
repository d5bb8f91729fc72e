"""Drive MAVProxy (PyPI ``MAVProxy``) as a ground station against a MAVLink endpoint.

    python tests/clients/mavproxy_flight.py PORT STATE_DIR

MAVProxy listens on udp 127.0.0.1:PORT (``--master=udpin:...``, the bridge sends there) and
is driven through its console (stdin) like a person would: wait for the vehicle and its
mode, ``arm throttle``, ``takeoff ALT`` (PX4 reads NAV_TAKEOFF param7 as AMSL), wait for
TAKEOFF then LOITER, ``long NAV_LAND``, wait for LAND and the auto-disarm. Note:
``mode TAKEOFF`` by name fails inside MAVProxy 1.8 / pymavlink 2.4 for PX4 (the px4_map
tuple reaches command_long_send), so modes are entered with commands here. Prints one JSON
object as last line: the console lines it waited for and the ground altitude it used.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

from sim_bridge.frames import GeoOrigin

GROUND_AMSL_M = GeoOrigin().alt_m
"""Altitude of the hover scenario's origin (the GeoOrigin default), m."""
TAKEOFF_AGL_M = 3.0
HANG_S = 120.0
"""The limit of each wait for a console line: a guard against a hang, not a speed bound."""
VEHICLE_HEARD_US = "AP: GCS 255 connected"
"""The vehicle's STATUSTEXT on the first HEARTBEAT it heard from MAVProxy (sysid 255): the
console's commands reach it from then on (MAVProxy prints it with its AP: prefix)."""


class Console:
    def __init__(self, port: int, state_dir: Path) -> None:
        exe = Path(sys.executable).with_name("mavproxy.py")
        self.proc = subprocess.Popen(
            [sys.executable, str(exe), f"--master=udpin:127.0.0.1:{port}", "--nodtr",
             f"--state-basedir={state_dir}", "--cmd=set moddebug 0"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1, cwd=state_dir)
        self.lines: queue.Queue[str] = queue.Queue()
        self.transcript: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip())

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.transcript.append(f">> {command}")
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, text: str, timeout_s: float = HANG_S) -> str:
        """The next console line with ``text`` (waited for: HANG_S only guards a hang)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                continue
            self.transcript.append(line)
            if text in line:
                return line
        raise TimeoutError(f"MAVProxy never printed {text!r}; saw: {self.transcript[-15:]}")

    def expect_seen(self, text: str) -> str:
        """A console line with ``text``, already printed or the next one."""
        for line in self.transcript:
            if text in line and not line.startswith(">> "):
                return line
        return self.expect(text)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def main(port: int, state_dir: Path) -> int:
    con = Console(port, state_dir)
    seen: dict[str, str] = {}
    try:
        seen["vehicle"] = con.expect("Detected vehicle 1:1")
        seen["mode"] = con.expect("Mode LOITER")
        seen["heard_us"] = con.expect_seen(VEHICLE_HEARD_US)
        con.send("arm throttle")
        seen["arm_ack"] = con.expect("COMPONENT_ARM_DISARM: ACCEPTED")
        seen["armed"] = con.expect("ARMED")
        con.send(f"takeoff {GROUND_AMSL_M + TAKEOFF_AGL_M:g}")
        seen["takeoff_ack"] = con.expect("NAV_TAKEOFF: ACCEPTED")
        seen["takeoff_mode"] = con.expect("TAKEOFF>")  # the console prompt is the mode
        seen["loiter_mode"] = con.expect("LOITER>")
        con.send("long NAV_LAND")
        seen["land_ack"] = con.expect("NAV_LAND: ACCEPTED")
        seen["land_mode"] = con.expect("LAND>")
        seen["disarmed"] = con.expect("DISARMED")
    finally:
        con.close()
    print(json.dumps({"ok": True, "seen": seen, "takeoff_agl_m": TAKEOFF_AGL_M}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), Path(sys.argv[2])))

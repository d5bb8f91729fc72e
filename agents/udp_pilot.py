"""An agent flying the real-time bridge as a separate process, over UDP, like a companion
computer: MAVLink (pymavlink) for commands and its own telemetry, the bridge's world channel
for the camera image and the target's position.

Two kinds of pilot plug in: a discrete policy of the Counter3D environment (``obs -> action``,
the observation built exactly as the env builds it), or a scripted pilot
(``agents.pilots``: ``(pos, vel, yaw, target, dt) -> PositionTarget``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.commander import VehicleEstimate
from autopilot_emulator.messages import MAIN_OFFBOARD, NavState, PositionTarget
from sim_bridge.camera import PinholeCamera
from sim_bridge.envs.core import SETPOINT_PERIOD_S, EnvConfig
from sim_bridge.envs.observations import projected_box
from sim_bridge.envs.thesis import counter3d_observation, counter3d_setpoint
from sim_bridge.frames import quat_from_euler
from sim_bridge.world import Geofence
from sim_bridge.world_channel import WorldFrame, WorldReceiver


@dataclass
class OwnState(VehicleEstimate):
    """Own state from telemetry, plus the session's clock, mode and messages."""

    time_s: float = 0.0
    mode: NavState | None = None
    episode: str | None = None
    texts: list[str] = field(default_factory=list)


class UdpAgentClient:
    """MAVLink + world-channel client of one bridge."""

    def __init__(self, mavlink_url: str, world_url: str) -> None:
        self.world = WorldReceiver(world_url)
        self.mav: Any = mavutil.mavlink_connection(mavlink_url, source_system=255,
                                                   source_component=190)
        self.state = OwnState()
        self.frame: WorldFrame | None = None
        self.acks: list[tuple[int, int]] = []

    def close(self) -> None:
        self.mav.close()
        self.world.close()

    # -- input --------------------------------------------------------------------------
    def pump(self) -> None:
        """Read everything that arrived on both channels."""
        st = self.state
        while True:
            msg = self.mav.recv_match(blocking=False)
            if msg is None:
                break
            if msg.get_srcSystem() != 1:
                continue
            t = msg.get_type()
            if t == "LOCAL_POSITION_NED":
                st.pos = (msg.x, msg.y, msg.z)
                st.vel = (msg.vx, msg.vy, msg.vz)
                st.time_s = max(st.time_s, msg.time_boot_ms / 1000.0)
            elif t == "ATTITUDE":
                st.roll, st.pitch, st.yaw = msg.roll, msg.pitch, msg.yaw
                st.time_s = max(st.time_s, msg.time_boot_ms / 1000.0)
            elif t == "HEARTBEAT" and msg.get_srcComponent() == 1:
                st.mode = NavState.from_custom_mode(msg.custom_mode)
            elif t == "COMMAND_ACK":
                self.acks.append((msg.command, msg.result))
            elif t == "STATUSTEXT":
                st.texts.append(msg.text)
                if msg.text.startswith("episode: "):
                    st.episode = msg.text[len("episode: "):]
        frame = self.world.latest()
        if frame is not None:
            self.frame = frame

    # -- output -------------------------------------------------------------------------
    def heartbeat(self) -> None:
        self.mav.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                    mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)

    def command(self, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.mav.mav.command_long_send(1, 1, command, 0, *p)

    def setpoint(self, sp: PositionTarget) -> None:
        self.mav.mav.set_position_target_local_ned_send(
            int(self.state.time_s * 1000), 1, 1, sp.frame, sp.type_mask, sp.x, sp.y, sp.z,
            sp.vx, sp.vy, sp.vz, sp.afx, sp.afy, sp.afz, sp.yaw, sp.yaw_rate)

    # -- the session --------------------------------------------------------------------
    def connect(self, timeout_s: float = 20.0) -> None:
        """Wait for the autopilot's heartbeat (and a world frame), ask for telemetry."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            self.heartbeat()
            time.sleep(0.05)
            self.pump()
            if self.state.mode is not None and self.frame is not None:
                break
        else:
            raise TimeoutError("no heartbeat and world frame from the bridge")
        for name, hz in (("LOCAL_POSITION_NED", 20.0), ("ATTITUDE", 20.0)):
            self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                         getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), 1e6 / hz)

    def wait_sim(self, dt_s: float, timeout_s: float = 10.0) -> None:
        """Pump until dt_s of simulated time has passed (by the telemetry's clock)."""
        t0 = self.state.time_s
        t_end = time.monotonic() + timeout_s
        while self.state.time_s < t0 + dt_s and self.state.episode is None:
            if time.monotonic() > t_end:
                raise TimeoutError("the bridge's telemetry stopped")
            time.sleep(0.002)
            self.pump()

    def start_offboard(self) -> None:
        """Stream a hold setpoint, switch to OFFBOARD, wait until the heartbeat says so."""
        st = self.state
        hold = PositionTarget.position_ned(*st.pos, yaw=st.yaw)
        for _ in range(6):
            self.setpoint(hold)
            self.wait_sim(SETPOINT_PERIOD_S)
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                     MAIN_OFFBOARD)
        for _ in range(40):
            self.setpoint(hold)
            self.wait_sim(SETPOINT_PERIOD_S)
            if st.mode is NavState.OFFBOARD:
                return
        raise RuntimeError(f"OFFBOARD not entered; acks {self.acks}, texts {st.texts[-3:]}")

    def fly(self, decide: Callable[[], PositionTarget], period_s: float, max_time_s: float
            ) -> str:
        """Ask ``decide()`` for a setpoint every period_s, stream it; until an episode event
        (returned) or max_time_s ("timeout")."""
        st = self.state
        t_start = st.time_s
        sp = decide()
        next_decision = st.time_s + period_s
        while st.episode is None and st.time_s - t_start < max_time_s:
            self.setpoint(sp)
            self.wait_sim(SETPOINT_PERIOD_S)
            if st.time_s >= next_decision:
                sp = decide()
                next_decision += period_s
        return st.episode or "timeout"


def _frame_and_target(client: UdpAgentClient
                      ) -> tuple[WorldFrame, tuple[float, float, float]]:
    frame = client.frame
    if frame is None:
        raise RuntimeError("no world frame received yet")
    target = frame.target()
    if target is None:
        raise RuntimeError("the world channel reports no target drone")
    return frame, target


def counter3d_decider(client: UdpAgentClient, policy: Callable[[dict[str, np.ndarray]], int],
                      cfg: EnvConfig, geofence: Geofence, camera: PinholeCamera
                      ) -> Callable[[], PositionTarget]:
    """A decide() that builds the Counter3D observation from the latest world frame and
    telemetry and maps the policy's action through the env's action table. The detection
    box is the target's projection: the world channel carries depth, not the RGB frame a
    detector needs, so ``detection_source = "detector"`` is refused here."""
    if cfg.detection and cfg.detection_source == "detector":
        raise ValueError("detection_source 'detector' needs the RGB frame, which the world "
                         "channel does not carry: the detector runs in the environments only")

    def decide() -> PositionTarget:
        st = client.state
        frame, target = _frame_and_target(client)
        box = None
        if cfg.detection:
            box = projected_box(camera, target, st.pos,
                                quat_from_euler(st.roll, st.pitch, st.yaw))
        obs = counter3d_observation(cfg, frame.nearness, box, geofence.distances(*st.pos),
                                    st.pos, target)
        action = int(policy(obs))
        dist = math.dist(st.pos, target)
        dash = cfg.attack_mode and box is not None and dist < cfg.attack_distance_m
        return counter3d_setpoint(cfg, action, st.yaw, dash)

    return decide


def scripted_decider(client: UdpAgentClient, pilot: Any, period_s: float
                     ) -> Callable[[], PositionTarget]:
    def decide() -> PositionTarget:
        st = client.state
        _, target = _frame_and_target(client)
        return pilot(st.pos, st.vel, st.yaw, target, period_s)  # type: ignore[no-any-return]

    return decide

"""Shared helpers for MAVLink tests: a lockstep vehicle with an endpoint and an in-memory
client, and decoders for tlogs."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.link import Link
from autopilot_emulator.mavlink_client import MavClient
from autopilot_emulator.mavlink_endpoint import Endpoint
from autopilot_emulator.messages import PositionTarget
from autopilot_emulator.transports import MemoryLink
from sim_bridge.bridge import SimLoop, build_scenario
from sim_bridge.lockstep import LockstepSim

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
DATA = Path(__file__).resolve().parent / "data"


class Rig:
    """A hover scenario, one endpoint link of ``profile``, one client."""

    def __init__(self, profile: str = "gcs", sensors: str | None = None, seed: int = 0,
                 params: dict[str, float] | None = None) -> None:
        if sensors is None and params is None:
            self.loop = SimLoop(build_scenario("hover"))
        else:
            sim = LockstepSim(seed=seed)
            sim.add_vehicle(params=params, sensors=sensors)
            self.loop = SimLoop(sim)
        self.sim = self.loop.sim
        self.ep: Endpoint = self.loop.endpoint(1)
        self.mem = MemoryLink()
        self.link: Link = self.ep.add_link(self.mem.vehicle, profile)
        self.client = MavClient(self.mem.client)
        self.cmd = self.ep.commander
        self.airframe = self.sim.vehicles[0].airframe
        self.setpoint: PositionTarget | None = None

    def run(self, seconds: float) -> list[Any]:
        """Run (streaming ``setpoint`` at 20 Hz when set); return what the client received."""
        def each(now: float) -> None:
            if self.setpoint is not None and self.sim.steps % 12 == 0:
                self.client.setpoint(self.setpoint)
        self.loop.run(seconds, each)
        return self.client.recv()

    def step(self) -> list[Any]:
        """One position-loop tick (the endpoint polls once in it); what the client got."""
        for _ in range(self.loop.poll_every):
            self.loop.step()
        return self.client.recv()

    def acks(self, msgs: list[Any]) -> list[tuple[int, int]]:
        return [(m.command, m.result) for m in msgs if m.get_type() == "COMMAND_ACK"]

    def takeoff(self) -> None:
        self.client.command(ARM, 1.0)
        self.client.takeoff()
        self.run(8.0)
        assert self.cmd.nav_state.px4_name == "LOITER"

    def position(self) -> tuple[float, float, float]:
        return self.airframe.read_position_velocity()[:3]


def of_type(msgs: list[Any], name: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == name]


def texts(msgs: list[Any]) -> list[str]:
    """STATUSTEXT texts, chunked ones (same id, chunk_seq 0, 1, ...) reassembled."""
    out: list[str] = []
    parts: dict[int, list[str]] = {}
    for m in msgs:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id == 0:
            out.append(m.text)
            continue
        parts.setdefault(m.id, []).append(m.text)
        if len(m.text) < 50:
            out.append("".join(parts.pop(m.id)))
    return out


def counts(msgs: list[Any]) -> Counter[str]:
    return Counter(m.get_type() for m in msgs)


def read_tlog(path: Path, sysid: int = 1) -> dict[str, list[Any]]:
    """Decode a tlog with pymavlink's own reader: the vehicle's messages by type, plus
    'incoming' (every message from another sender)."""
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    out: dict[str, list[Any]] = {"incoming": []}
    try:
        while True:
            msg = conn.recv_match()
            if msg is None:
                break
            if msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1:
                out.setdefault(msg.get_type(), []).append(msg)
            else:
                out["incoming"].append(msg)
    finally:
        conn.close()
    return out


def transitions(values: list[Any]) -> list[Any]:
    """The sequence with consecutive repeats removed."""
    out: list[Any] = []
    for v in values:
        if not out or out[-1] != v:
            out.append(v)
    return out


def modes(heartbeats: list[Any]) -> list[str]:
    return transitions([mavutil.interpret_px4_mode(h.base_mode, h.custom_mode)
                        for h in heartbeats])


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)

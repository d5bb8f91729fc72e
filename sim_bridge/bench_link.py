"""Benchmark: the in-process MAVLink link's cost per 1 s lockstep step of a training env.

    .venv/bin/python -m sim_bridge.bench_link [--json] [--reps N]

A training step is 1 s of simulated time (250 physics steps) of one hovering F450. Its link
work: the agent encodes one SET_POSITION_TARGET_LOCAL_NED, the endpoint decodes and hands it
to the commander; the endpoint encodes the snapshot the observation needs (HEARTBEAT,
EXTENDED_SYS_STATE, LOCAL_POSITION_NED, ATTITUDE_QUATERNION) and the agent decodes it; and
the training env's schedule (``MavlinkPilotEnv._fly``): a poll and a telemetry check at every
position-loop tick, the physics in between running without the link (a "quiet" link: no
streams but the 1 Hz HEARTBEAT). Encoding and decoding go through ``autopilot_emulator.wire``
as everywhere in the project.

Two figures, both medians over ``reps``: ``link_overhead_ratio`` times that link work alone
and divides it by the cost of the bare 1 s step (``LockstepSim.run(1.0)``);
``end_to_end_overhead_ratio`` compares a full step through ``SimLoop`` with the link against
the bare step, measured alternately (noisier: it includes timer and cache noise).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from autopilot_emulator.mavlink_client import MavClient
from autopilot_emulator.messages import PositionTarget
from autopilot_emulator.transports import MemoryLink
from sim_bridge.bridge import SimLoop, build_scenario

SNAPSHOT = ("HEARTBEAT", "EXTENDED_SYS_STATE", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")
"""The telemetry a training observation reads once per step."""
BOUND = 0.05
"""Acceptance: link overhead at most 5 % of a 1 s lockstep step."""


def _setup() -> tuple[SimLoop, MavClient]:
    loop = SimLoop(build_scenario("hover"))
    ep = loop.endpoint(1)
    mem = MemoryLink()
    ep.add_link(mem.vehicle, "quiet")
    client = MavClient(mem.client)
    client.command(400, 1.0)
    client.takeoff()
    loop.run(8.0)
    client.recv()
    if ep.commander.nav_state.px4_name != "LOITER":
        raise RuntimeError("benchmark vehicle did not take off")
    return loop, client


def bench(reps: int = 15) -> dict[str, float]:
    loop, client = _setup()
    sim = loop.sim
    ep = loop.endpoint(1)
    steps = int(round(sim.physics_hz))
    poll_every = loop.poll_every
    sp = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=0.0)

    def link_work() -> None:
        now = sim.time_s
        client.setpoint(sp)
        ep.poll(now)
        ep.send_now(SNAPSHOT, now)
        if len(client.recv()) < len(SNAPSHOT):
            raise RuntimeError("snapshot incomplete")
        for _ in range(poll_every, steps, poll_every):
            ep.poll(now)
            if now >= ep.next_telemetry_s:
                ep.send_telemetry(now)

    def bare_step() -> None:
        sim.run(1.0)

    def full_step() -> None:
        now = sim.time_s
        client.setpoint(sp)
        loop.run(1.0)
        ep.send_now(SNAPSHOT, now)
        client.recv()

    link_t, bare_t, full_t = [], [], []
    for _ in range(reps):
        t = time.perf_counter()
        bare_step()
        bare_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        for _ in range(10):
            link_work()
        link_t.append((time.perf_counter() - t) / 10)
        t = time.perf_counter()
        full_step()
        full_t.append(time.perf_counter() - t)
    bare = statistics.median(bare_t)
    link = statistics.median(link_t)
    full = statistics.median(full_t)
    return {
        "lockstep_step_s": bare,
        "link_work_s": link,
        "link_overhead_ratio": link / bare,
        "full_step_s": full,
        "end_to_end_overhead_ratio": (full - bare) / bare,
        "bound": BOUND,
        "reps": reps,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.add_argument("--reps", type=int, default=15)
    args = p.parse_args(argv)
    out = bench(args.reps)
    if not args.json:
        print(f"1 s lockstep step (bare):  {out['lockstep_step_s'] * 1e3:8.3f} ms")
        print(f"link work per step:        {out['link_work_s'] * 1e3:8.3f} ms")
        print(f"link overhead ratio:       {out['link_overhead_ratio'] * 100:8.2f} % "
              f"(bound {BOUND * 100:.0f} %)")
        print(f"end-to-end overhead ratio: {out['end_to_end_overhead_ratio'] * 100:8.2f} %")
    else:
        print(json.dumps(out))
    return 0 if out["link_overhead_ratio"] <= BOUND else 1


if __name__ == "__main__":
    sys.exit(main())

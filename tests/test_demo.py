"""The world channel and the two-process demo (bridge + agent over real UDP sockets)."""

import json

import numpy as np
import pytest

from scenarios.demo import demo
from sim_bridge.world_channel import WorldPublisher, WorldReceiver, decode, encode


def test_world_frame_round_trip():
    img = (np.arange(144 * 256) % 251).astype(np.uint8).reshape(144, 256)
    drones = [(2, "target", (11.0, 0.5, -5.0)), (3, "obstacle", (5.5, 0.0, -4.5))]
    data = encode(12.345678, (1.0, 2.0, -4.0, 0.1, -0.2, 3.0), 100.0, img, drones)
    assert len(data) < 65507
    f = decode(data)
    assert f.time_s == pytest.approx(12.345678, abs=1e-6)
    assert f.pose == pytest.approx((1.0, 2.0, -4.0, 0.1, -0.2, 3.0), abs=1e-6)
    assert np.array_equal(f.nearness, img) and f.depth_range_m == 100.0
    assert f.target() == pytest.approx((11.0, 0.5, -5.0))
    assert [d[1] for d in f.drones] == ["target", "obstacle"]
    assert f.box is None
    # Positions travel in double precision (the agent's scalars are the env's to the bit)
    # and the target's box with them.
    exact = (11.123456789012345, -0.1, -5.000000000000001)
    g = decode(encode(1.0, (0.1, 0.2, -4.3, 0.0, 0.0, 1e-17), 100.0, img,
                      [(2, "target", exact)], (10, 20, 30, 44)))
    assert g.target() == exact and g.pose[5] == 1e-17 and g.box == (10, 20, 30, 44)
    with pytest.raises(ValueError, match="magic"):
        decode(b"XXXX" + data[4:])
    with pytest.raises(ValueError, match="bytes"):
        decode(data[:-1])
    with pytest.raises(ValueError, match="datagram"):
        encode(0.0, (0.0,) * 6, 100.0, np.zeros((300, 300), np.uint8), [])


def test_world_channel_over_udp():
    rx = WorldReceiver("udpin:127.0.0.1:0")
    port = rx.sock.getsockname()[1]
    tx = WorldPublisher(f"udpout:127.0.0.1:{port}")
    tx.open()
    img = np.zeros((144, 256), np.uint8)
    frames = [encode(float(k), (0.0,) * 6, 100.0, img, []) for k in range(3)]
    for data in frames:
        tx.send(data)
    rx.sock.sendto(b"junk", ("127.0.0.1", port))
    # Until all four datagrams have arrived (loopback delivers them in order; when they are
    # queued depends on the machine's load): each latest() returns the newest it drained.
    import time

    seen: list[float] = []
    deadline = time.monotonic() + 60.0  # a guard against a hang, not a speed bound
    while not (seen and seen[-1] == 2.0 and rx.bad == 1):
        assert time.monotonic() < deadline, (seen, rx.bad)
        f = rx.latest()
        if f is not None:
            seen.append(f.time_s)
        time.sleep(0.001)
    assert seen == sorted(set(seen)) and rx.bad == 1
    assert rx.latest() is None  # nothing left behind
    tx.close()
    rx.close()

    # latest() drains the queue to the newest frame, counting what does not decode: on a
    # socket that holds them all at once (a stub, so no timing decides what is queued).
    class Queued:
        def __init__(self, datagrams: list[bytes]) -> None:
            self.datagrams = datagrams

        def recv(self, _n: int) -> bytes:
            if not self.datagrams:
                raise BlockingIOError
            return self.datagrams.pop(0)

    stub = WorldReceiver("udpin:127.0.0.1:0")
    stub.sock.close()
    stub.sock = Queued([frames[0], frames[1], b"junk", frames[2]])  # type: ignore[assignment]
    f = stub.latest()
    assert f is not None and f.time_s == 2.0 and stub.bad == 1 and not stub.sock.datagrams
    assert stub.latest() is None
    with pytest.raises(ValueError, match="udpout"):
        WorldPublisher("udpin:127.0.0.1:1")


def test_demo_catches_the_target_over_udp(tmp_path):
    """Two processes: `counterdrone bridge` and the agent, MAVLink over UDP."""
    out = demo("thesis/ch7-3d-stationary", 2, tmp_path, speed=4.0)
    assert out["success_rate"] == 1.0
    assert 2.0 < out["time_to_catch_s"]["best"] < 12.0
    for r in out["results"]:
        assert r["agent_error"] is None and r["bridge_rc"] == 0
        assert (tmp_path / "tlogs").exists()
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["episodes"] == 2
    # The episode's tlog replays to the same trajectory.
    from scenarios.presets import resolve
    from sim_bridge.bridge import replay

    rep = replay(out["results"][0]["tlog"], resolver=resolve)
    assert rep["scenario"] == "thesis/ch7-3d-stationary"
    assert rep["max_position_deviation_m"] == 0.0 and rep["incoming_replayed"] > 20


def test_lockstep_needs_the_world_channel_at_a_position_loop_rate():
    """The frames are what the agent answers, and each answer is handled at a poll."""
    from scenarios.presets import resolve
    from sim_bridge.bridge import Bridge, BridgeConfig

    for extra, match in (({}, "world channel"),
                         ({"world_url": "udpout:127.0.0.1:9", "world_hz": 7.0}, "divide")):
        b = Bridge(BridgeConfig(scenario="thesis/ch6-model1", urls=(), lockstep=True,
                                resolver=resolve, **extra))
        with pytest.raises(ValueError, match=match):
            b.open()
        b.close()

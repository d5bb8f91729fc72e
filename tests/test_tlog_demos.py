"""Demonstrations from recorded sessions (scenarios.tlog_demos): a human-like stick pilot at a
ground station and the UDP agent's setpoints, each converted into Counter3D transitions."""

import numpy as np
import pytest

from autopilot_emulator.mavlink_client import MavClient
from autopilot_emulator.messages import MAIN_POSCTL
from autopilot_emulator.transports import MemoryLink
from scenarios.presets import resolve
from scenarios.tlog_demos import classify_sticks, tlog_demonstrations
from sim_bridge.bridge import Bridge, BridgeConfig


def _record_stick_session(path, seed=3):
    """A ground station flying thesis/ch6-model1 in POSCTL with MANUAL_CONTROL at 25 Hz, the
    way a person with QGC's virtual joystick would: climb the metre, then stick forward."""
    b = Bridge(BridgeConfig(scenario="thesis/ch6-model1", urls=(), tlog=path, seed=seed,
                            resolver=resolve))
    b.open()
    assert b.loop is not None
    link = MemoryLink()
    b.loop.endpoint(1).add_link(link.vehicle, "gcs")
    gcs = MavClient(link.client)
    sim = b.loop.sim
    sticks = (0, 0, 500, 0)
    for i in range(250 * 20):
        t = sim.time_s
        if i % 10 == 0:  # 25 Hz
            if t > 2.5:
                sticks = (0, 0, 700, 0) if t < 3.9 else (600, 0, 500, 0)
            gcs.manual(*sticks)
        if i == 50:
            gcs.set_mode_px4(MAIN_POSCTL)
        gcs.recv()
        b.loop.step()
        b._tick()
        if b.outcome is not None and t > b.outcome["time_s"] + 0.2:
            break
    outcome = b.outcome
    b.close()
    return outcome


def test_stick_session_becomes_counter3d_transitions(tmp_path):
    path = tmp_path / "human.tlog"
    outcome = _record_stick_session(path)
    assert outcome is not None and outcome["outcome"] == "caught"
    t = tlog_demonstrations(path)
    actions = t.action.tolist()
    assert 4 in actions and 0 in actions  # climbed, then flew forward
    assert actions.index(4) < actions.index(0)
    assert t.terminated[-1] and t.reward[-1] == 100.0
    assert not t.terminated[:-1].any()
    assert t.image.shape[1:] == (1, 144, 256) and t.scalars.shape[1] == 4
    # next observation of row i is the observation of row i + 1
    assert np.array_equal(t.next_scalars[:-1], t.scalars[1:])


def test_stick_classification():
    assert classify_sticks(0, 500, -600) == 1
    assert classify_sticks(0, 500, 600) == 2
    assert classify_sticks(0, 800, 0) == 4
    assert classify_sticks(0, 200, 0) == 3
    assert classify_sticks(700, 500, 0) == 0
    assert classify_sticks(0, 500, 0) is None


def test_hover_sessions_are_refused(tmp_path):
    from tests.data.record_fixtures import RECORDERS  # noqa: F401 - fixtures exist

    with pytest.raises(ValueError, match="not a recording of an environment scenario"):
        tlog_demonstrations("tests/data/offboard.tlog")


def test_train_with_a_recorded_session(tmp_path):
    import json

    from scenarios.cli import main

    path = tmp_path / "human.tlog"
    _record_stick_session(path)
    out = tmp_path / "run"
    assert main(["train", "thesis/ch6-model1", "--out", str(out), "--steps", "5",
                 "--demo-tlog", str(path), "--pretrain_steps", "2", "--eval_interval", "0",
                 "--eval_episodes", "1", "--no-progress", "--no-save_replay"]) == 0
    assert json.loads((out / "config.json").read_text())["dqn"]["dqfd"] is True


@pytest.mark.parametrize("scenario", ["thesis/ch6-model1", "thesis/ch6-model3"])
def test_converter_observes_as_the_env(scenario):
    """The converter's observation of a state (its builder's inputs: the telemetry the
    endpoint reports, float32 as sent, and the ground-truth box with the occlusion rule) is the
    env's observation of that state, array for array, step by step."""
    from scenarios.tlog_demos import _observe
    from sim_bridge.envs.thesis import Counter3DEnv

    env = Counter3DEnv(scenario)
    obs, _ = env.reset(seed=4)
    for a in (2, 2, 0, 3, 1, 1, 0):
        mine, _ = _observe(env.ss, env.config, env.endpoint.state)
        assert np.array_equal(mine["image"], obs["image"])
        assert np.array_equal(mine["scalars"], obs["scalars"])
        obs, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            break
    env.close()

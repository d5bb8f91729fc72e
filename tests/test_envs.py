"""Gymnasium environments: API conformance, determinism, observation and reward pieces,
scripted baselines, bad configuration."""

import dataclasses
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim_bridge.envs
from agents.pilots import DirectPursuit, ProportionalNavigation
from scenarios import thesis_presets
from scenarios.presets import preset_names
from sim_bridge.envs import observations as obs
from sim_bridge.envs import rewards
from sim_bridge.envs.pilot_runner import evaluate_pilot
from sim_bridge.scenario import ScenarioError

THESIS = [n for n in preset_names() if n.startswith("thesis/")]
REQUIRED = (["thesis/ch4-nav-0drones", "thesis/ch4-nav-1drones", "thesis/ch4-nav-2drones",
             "thesis/ch5-baseline"] + [f"thesis/ch5-case{c}" for c in
                                       ("1.1", "1.2", "1.3", "1.4", "2.1", "2.2")]
            + [f"thesis/ch6-model{m}" for m in range(1, 10)]
            + [f"thesis/ch6-model{m}-detector" for m in range(2, 10)]
            + ["thesis/ch7-2d-stationary", "thesis/ch7-2d-moving", "thesis/ch7-3d-stationary",
               "thesis/ch7-3d-moving", "thesis/ch7-3d-obstacle", "thesis/ch7-3d-train"])


def _make(name):
    from scenarios.presets import resolve

    sc = resolve(name)
    return gym.make(sim_bridge.envs.KIND_TO_ID[sc.extra["env"]["kind"]], scenario=sc,
                    max_steps=12)


def test_every_thesis_preset_exists():
    assert sorted(REQUIRED) == sorted(THESIS)


def test_preset_files_match_their_generator():
    for p in thesis_presets.presets():
        path = thesis_presets.OUT / (p["name"].split("/", 1)[1] + ".toml")
        assert path.read_text() == thesis_presets.render(p), path


@pytest.mark.parametrize("name", REQUIRED)
def test_check_env(name):
    env = _make(name)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_spaces_of_each_environment():
    e3 = _make("thesis/ch6-model1")
    assert e3.observation_space["image"].shape == (1, 144, 256)  # channel-first
    assert e3.observation_space["scalars"].shape == (4,)
    assert e3.action_space.n == 5
    assert _make("thesis/ch6-model2").observation_space["image"].shape == (1, 84, 84)
    e2 = _make("thesis/ch5-baseline")
    assert e2.observation_space["image"].shape == (1, 30, 100)
    assert e2.observation_space["scalars"].shape == (11,) and e2.action_space.n == 3
    en = _make("thesis/ch4-nav-2drones")
    assert en.observation_space["image"].shape == (1, 20, 100)
    assert en.observation_space["scalars"].shape == (10,) and en.action_space.n == 5


def test_same_seed_same_episode():
    def run():
        env = _make("thesis/ch7-3d-moving")
        o, _ = env.reset(seed=11)
        trace = [o["scalars"].copy()]
        for a in [0, 0, 1, 0, 3, 0, 2, 0]:
            o, r, te, tr, info = env.step(a)
            trace.append(np.append(o["scalars"], [r, info["sim_time"]]))
            if te or tr:
                break
        return np.concatenate(trace), o["image"]

    (a, ia), (b, ib) = run(), run()
    assert np.array_equal(a, b) and np.array_equal(ia, ib)


def test_actions_fly_through_mavlink():
    env = _make("thesis/ch6-model1").unwrapped
    env.reset(seed=3)
    p0 = env.learner_truth()
    sent = env.mavlink_stats["sent"]
    _, _, _, _, info = env.step(0)  # forward 2 m/s for 1 s
    p1 = info["position"]
    yaw = env.state.yaw
    moved = (p1[0] - p0[0]) * math.cos(yaw) + (p1[1] - p0[1]) * math.sin(yaw)
    assert 1.0 < moved < 2.2
    assert env.mavlink_stats["sent"] - sent == 10  # 10 Hz stream over the 1 s step
    assert env.endpoint.handled.get("SET_POSITION_TARGET_LOCAL_NED", 0) >= 10
    yaw0 = env.state.yaw
    env.step(1)  # yaw left 30 deg
    assert math.degrees(obs_wrap(env.state.yaw - yaw0)) == pytest.approx(-30.0, abs=3.0)
    z0 = env.state.pos[2]
    env.step(4)  # up 0.25 m/s
    assert z0 - env.state.pos[2] == pytest.approx(0.25, abs=0.1)


def obs_wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_action_out_of_range_rejected():
    env = _make("thesis/ch6-model1")
    env.reset(seed=0)
    for bad in (5, -1, 2.5, "forward"):
        with pytest.raises(ValueError):
            env.unwrapped.step(bad)


def test_bad_configuration():
    with pytest.raises(ScenarioError):
        gym.make("counterdrone/Counter3D-v0", scenario="thesis/no-such-model")
    with pytest.raises(ValueError, match="too small"):
        gym.make("counterdrone/Counter3D-v0", image_width=20, image_height=20)
    with pytest.raises(ValueError, match="unknown"):
        gym.make("counterdrone/Counter3D-v0", not_a_setting=1)
    with pytest.raises(ValueError, match="counter2d"):
        gym.make("counterdrone/Counter3D-v0", scenario="thesis/ch5-baseline")


def test_vector_env_two_processes():
    vec = gym.vector.AsyncVectorEnv([lambda: _make("thesis/ch6-model2")] * 2,
                                    autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
    o, _ = vec.reset(seed=5)
    assert o["image"].shape == (2, 1, 84, 84)
    for _ in range(3):
        o, r, te, tr, info = vec.step(np.array([0, 1]))
    assert r.shape == (2,) and o["scalars"].shape == (2, 4)
    vec.close()


# -- observation pieces --------------------------------------------------------------------
def test_track_angle_bar_pixels():
    bar = obs.track_angle_bar(100, 0.0)
    assert bar.shape == (10, 100)
    black = np.nonzero(bar[0] == 0)[0]
    assert list(black) == [48, 49, 50]  # centred for zero deviation
    assert (bar[:, :48] == 255).all() and (bar[:, 51:] == 255).all()
    assert list(np.nonzero(obs.track_angle_bar(100, -math.pi)[0] == 0)[0]) == [0, 1, 2]
    assert list(np.nonzero(obs.track_angle_bar(100, math.pi)[0] == 0)[0]) == [97, 98, 99]
    assert obs.bar_column(100, math.pi / 2) == 73  # round(0.75 * 97)


def test_geofence_grid_pixels():
    img = np.zeros((30, 100), np.uint8)
    assert (obs.draw_geofence_grid(img, 5.0, 4.0) == 0).all()  # beyond the threshold
    near = obs.draw_geofence_grid(img, 3.0, 4.0)
    nearer = obs.draw_geofence_grid(img, 0.2, 4.0)
    assert near[:, 5].all() and near[15, :].all()  # grid lines at x=5, y=15
    assert (nearer == 255).sum() > (near == 255).sum()  # thicker when closer
    top = obs.draw_geofence_grid(img, 9.0, 1.0, top_m=0.5)
    assert (top[:2] == 255).all() and (top[10:] == 0).all()


def test_depth_nearness_and_box():
    d = np.array([[0.0, 50.0, 100.0, 300.0]], np.float32)
    assert obs.depth_to_nearness(d, 100.0).tolist() == [[255, 128, 0, 0]]
    img = obs.paint_box(np.zeros((84, 84), np.uint8), (10, 20, 15, 30))
    assert (img[20:30, 10:15] == 255).all() and img.sum() == 255 * 50
    assert obs.scale_box((128, 72, 132, 76), (256, 144), (84, 84)) == (42, 42, 44, 45)


# -- rewards -------------------------------------------------------------------------------
def test_ch6_reward_values_and_minimum_return():
    assert rewards.reward_ch6(0, 10.0, 9.0, False) == -1.0 + 1.0
    assert rewards.reward_ch6(60, 10.0, 10.5, False) == -2.0 - 0.5
    assert rewards.reward_ch6(120, 5.0, 5.0, True) == 100.0
    assert [rewards.ch6_step_penalty(s) for s in (0, 49, 50, 99, 100, 150, 179)] == \
        [1, 1, 2, 2, 3, 4, 4]
    worst = sum(rewards.reward_ch6(s, 10.0, 10.0, False) for s in range(180))
    assert worst == -420.0


def test_ch5_and_ch4_reward_values():
    assert rewards.reward_ch5(20.0, 18.0, 0.0, None) == pytest.approx(-1 + 2 + 1)
    assert rewards.reward_ch5(20.0, 18.0, math.pi, None) == pytest.approx(-1 + 2 + 0)
    assert rewards.reward_ch5(20.0, 18.0, math.pi / 2, None, True, 1.0) == pytest.approx(2.5)
    assert rewards.reward_ch5(1.0, 0.5, 0.0, "caught") == 100.0
    assert rewards.reward_ch5(1.0, 0.5, 0.0, "geofence") == -100.0
    assert rewards.reward_ch4(30.0, 29.5, None, False) == pytest.approx(-0.5)
    assert rewards.reward_ch4(30.0, 29.5, "crash", True) == -10.0
    assert rewards.reward_ch4(30.0, 29.5, "crash", False) == -100.0
    assert rewards.reward_ch4(3.0, 1.0, "goal", False) == 100.0


def test_env_rewards_follow_the_functions():
    env = _make("thesis/ch6-model1").unwrapped
    env.reset(seed=2)
    d0 = env._goal_distance()
    _, r, te, _, info = env.step(0)
    assert not te
    assert r == pytest.approx(-1.0 - (info["distance_m"] - d0), abs=1e-9)


# -- scripted baselines (thesis Table VII-3 / VII-4) ----------------------------------------
def test_direct_method_catches_a_stationary_target():
    env = gym.make("counterdrone/Counter3D-v0", scenario="thesis/ch7-3d-stationary").unwrapped
    res = evaluate_pilot(env, DirectPursuit(), 20)
    assert res["success_rate"] >= 0.95
    assert res["time_to_catch_s"]["best"] <= 2 * 4.3


def test_direct_method_crashes_into_the_obstacle_drone():
    env = gym.make("counterdrone/Counter3D-v0", scenario="thesis/ch7-3d-obstacle").unwrapped
    res = evaluate_pilot(env, DirectPursuit(), 5)
    assert res["success_rate"] == 0.0
    assert res["crash_categories"] == {"drone": 5}


def test_obstacle_preset_varies_each_episode_with_the_obstacle_on_the_line():
    """Each episode of thesis/ch7-3d-obstacle has its own target distance (8-14 m) and the
    obstacle 40-60 % of the way to it, on the line (the test's 100 episodes are 100)."""
    env = gym.make("counterdrone/Counter3D-v0", scenario="thesis/ch7-3d-obstacle").unwrapped
    seen = set()
    for seed in range(5):
        sc = env._episode_scenario(np.random.default_rng(seed))
        (target,) = [d.start for d in sc.drones if d.role == "target"]
        (obstacle,) = [d.start for d in sc.drones if d.role == "obstacle"]
        start = sc.learner.start
        assert 8.0 <= target[0] - start[0] <= 14.0
        f = (obstacle[0] - start[0]) / (target[0] - start[0])
        assert 0.4 <= f <= 0.6
        for axis in (1, 2):
            assert obstacle[axis] == pytest.approx(start[axis] + f * (target[axis] - start[axis]))
        seen.add(round(target[0], 3))
    assert len(seen) == 5


def test_pronav_catches_a_moving_target():
    env = gym.make("counterdrone/Counter3D-v0", scenario="thesis/ch7-3d-moving").unwrapped
    res = evaluate_pilot(env, ProportionalNavigation(), 5)
    assert res["success_rate"] == 1.0


def test_teleport_starts_around_the_target():
    env = _make("thesis/ch6-model7").unwrapped
    starts = []
    for seed in range(6):
        _, info = env.reset(seed=seed)
        p, t = info["position"], info["target_position"]
        r = math.hypot(p[0] - t[0], p[1] - t[1])
        assert 3.9 <= r <= 10.1
        starts.append(p)
    assert len({round(p[0], 1) for p in starts}) > 3  # different places each episode


def test_target_noise_is_seeded_and_off_by_default():
    def scalars(**kw):
        env = gym.make("counterdrone/Counter3D-v0", scenario="thesis/ch6-model1", **kw)
        o, _ = env.reset(seed=4)
        return o["scalars"]

    clean = scalars()
    noisy = scalars(target_noise_m=0.5)
    assert np.array_equal(noisy, scalars(target_noise_m=0.5))
    assert not np.array_equal(clean, noisy)
    assert np.abs(noisy[:3] - clean[:3]).max() < 3.0



def test_navigation_yaw_rel_at_reset_is_this_episodes_heading():
    """Regression: the reset observation used the previous episode's start yaw. yaw_rel is
    the heading relative to the scenario's start heading (tests/test_nav_ch4.py)."""
    env = gym.make("counterdrone/Navigation-v0", scenario="thesis/ch4-nav-0drones",
                   random_heading=True)
    for seed in (1, 2, 3):
        o, _ = env.reset(seed=seed)
        assert o["scalars"][9] == pytest.approx(math.remainder(env.unwrapped.state.yaw,
                                                               2 * math.pi), abs=1e-3)


def test_detection_needs_the_target_visible():
    from scenarios.presets import resolve
    from sim_bridge.scenario import parse_scenario

    sc = resolve("thesis/ch6-model2")
    env = gym.make("counterdrone/Counter3D-v0", scenario=sc).unwrapped
    o, info = env.reset(seed=0)
    assert info["detected"] and (o["image"] == 255).sum() > 0
    data = {"name": "occluded", "seed": 1,
            "box": [{"category": "house", "north_m": 5.0, "east_m": 0.0, "size_x_m": 1.0,
                     "size_y_m": 8.0, "height_m": 12.0}],
            "learner": {"start": [0.0, 0.0, 4.0]},
            "env": {"kind": "counter3d", "image_width": 84, "image_height": 84,
                    "detection": True},
            "drone": [{"role": "target", "start": [11.0, 0.0, 5.0]}]}
    hidden = gym.make("counterdrone/Counter3D-v0",
                      scenario=parse_scenario(data, "occluded.toml")).unwrapped
    _, info = hidden.reset(seed=0)
    assert not info["detected"]  # the centre projects into the image, but a wall hides it


def test_cropped_envs_render_only_the_crop_with_the_same_pixels():
    """Counter2D (no detector) and Navigation render just their central crop: the image is
    the full frame's crop, checked against a full render at every step."""
    for name in ("thesis/ch5-case2.1", "thesis/ch4-nav-2drones"):
        env = _make(name).unwrapped
        o, _ = env.reset(seed=2)
        cfg = env.config
        for k in range(6):
            full = env.ss.render(rgb=False)
            crop = obs.center_crop(obs.depth_to_nearness(full.depth_m, cfg.depth_range_m),
                                   cfg.crop_height, cfg.crop_width)
            d = env._wall_distances()
            if name.startswith("thesis/ch5"):
                psi, _ = env.track_angles(env.observed_target())
                want = obs.draw_geofence_grid(
                    np.vstack([obs.track_angle_bar(cfg.crop_width, psi), crop]), min(d[:4]),
                    cfg.grid_threshold_m)
            else:
                want = crop
            np.testing.assert_array_equal(o["image"], want[None])
            o, _, term, trunc, _ = env.step(1 if k % 3 else 0)
            if term or trunc:
                break


@pytest.mark.parametrize(("alt_m", "in_crop"), [(4.0, True), (7.5, False)])
def test_counter2d_detected_flag_sees_the_full_frame(alt_m, in_crop):
    """Counter2D without the detector renders only its 30-row crop, but ``detected`` (and the
    Chapter VII detection reward) still means the target is visible anywhere in the frame:
    a target 3.5 m above the learner 8 m ahead is outside the crop and still detected."""
    from sim_bridge.scenario import parse_scenario

    data = {"name": "ahead", "seed": 1, "learner": {"start": [0.0, 0.0, 4.0]},
            "env": {"kind": "counter2d", "detection_reward": 1.0},
            "drone": [{"role": "target", "start": [8.0, 0.0, alt_m]}]}
    env = gym.make("counterdrone/Counter2D-v0",
                   scenario=parse_scenario(data, "ahead.toml")).unwrapped
    _, info = env.reset(seed=0)
    full = env.ss.render(rgb=False)
    rows = np.nonzero((full.drone_index == 0).any(axis=1))[0]
    top = (full.depth_m.shape[0] - env.config.crop_height) // 2
    assert len(rows) > 0
    assert ((rows >= top) & (rows < top + env.config.crop_height)).any() == in_crop
    assert info["detected"]
    assert env._frame.depth_m.shape == (env.config.crop_height, env.config.crop_width)


def test_bench_reports_every_figure_on_one_core():
    """``counterdrone bench --json`` fields (a 3-step run: shapes, not speeds): per env the
    throughput, its FDM-only ceiling and ratio, the breakdown shares summing to 1; the
    single-process figures measured on one pinned CPU, the affinity restored afterwards."""
    import os

    from scenarios.bench import bench

    before = os.sched_getaffinity(0)
    out = bench(steps=3, vector_steps=0, only=["Counter2D"])
    assert os.sched_getaffinity(0) == before
    assert out["single_process_cpus"] == 1
    e = out["envs"]["Counter2D"]
    assert set(out["envs"]) == {"Counter2D"} and e["drones"] == 2
    assert e["env_steps_per_s"] > 0 and e["fdm_only_steps_per_s"] > 0
    assert e["ratio_to_fdm_only"] == pytest.approx(e["env_steps_per_s"] / e["fdm_only_steps_per_s"])
    assert e["realtime_factor"] == pytest.approx(e["env_steps_per_s"])  # 1 s agent period
    assert set(e["breakdown"]) >= {"physics", "autopilot", "mavlink", "rendering",
                                   "observation", "reward"}
    assert sum(e["breakdown"].values()) == pytest.approx(1.0)
    assert e["renderer"] in ("raster", "open3d")


def test_one_core_runs_torch_on_one_thread_and_restores_it():
    """Regression: the Counter3D+detector bench row ran at 2 steps/s, two torch threads
    taking turns on the one pinned core."""
    import torch

    from scenarios.bench import one_core

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with one_core() as cpus:
            assert cpus == 1 and torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_bench_names_match_the_cli_choices():
    from scenarios.bench import BENCH_ENVS
    from scenarios.cli import build_parser

    bench_parser = build_parser()._subparsers._group_actions[0].choices["bench"]  # type: ignore[union-attr]
    env_action = next(a for a in bench_parser._actions if a.dest == "env")
    assert sorted(env_action.choices) == sorted(BENCH_ENVS)


def _fly_tick_by_tick(patch):
    """Make envs built after this fly the reference way: every position-loop tick in Python,
    every poll and event check taken (``patch``: a monkeypatch or its context)."""
    from sim_bridge.envs.core import MavlinkPilotEnv
    from sim_bridge.lockstep import LockstepSim

    orig = LockstepSim.__init__

    def python_ticks(self, *a, **k):
        orig(self, *a, **k)
        self.fast_ticks = False

    patch.setattr(LockstepSim, "__init__", python_ticks)
    patch.setattr(MavlinkPilotEnv, "quiet_stretches", False)


def test_compiled_ticks_and_quiet_stretches_change_nothing(monkeypatch):
    """An env flown with the compiled OFFBOARD ticks and multi-tick stretches (polls and event
    checks that would do nothing skipped) against the same env flown tick by tick in Python:
    identical observations, rewards, infos and every MAVLink frame the endpoint sent, at the
    same simulated time (a tlog of the link)."""
    import io

    from autopilot_emulator.tlog import TlogWriter

    def episode(reference: bool):
        if reference:
            _fly_tick_by_tick(monkeypatch)
        env = _make("thesis/ch7-3d-moving").unwrapped
        env.config = dataclasses.replace(env.config, max_steps=25)
        rng = np.random.default_rng(3)
        o, info = env.reset(seed=4)
        log = io.BytesIO()  # every frame the endpoint sends, with its simulated time
        env.endpoint.links[0].tlog = TlogWriter(log)
        trace = [(o["image"].tobytes(), o["scalars"].tobytes(), repr(info))]
        for _ in range(25):
            o, r, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
            trace.append((o["image"].tobytes(), o["scalars"].tobytes(), r, repr(info)))
            if term or trunc:
                break
        env.endpoint.links[0].tlog.flush()
        frames = log.getvalue()
        monkeypatch.undo()
        return trace, frames, env

    got, got_frames, env = episode(False)
    want, want_frames, _ = episode(True)
    assert len(got) > 5 and got == want
    assert got_frames == want_frames and len(got_frames) > 1000


def test_endpoint_idle_only_when_a_poll_would_do_nothing():
    from autopilot_emulator.mavlink_client import MavClient
    from autopilot_emulator.transports import MemoryLink
    from sim_bridge.bridge import SimLoop, build_scenario

    loop = SimLoop(build_scenario("hover"))
    ep = loop.endpoint(1)
    mem = MemoryLink()
    ep.add_link(mem.vehicle, "quiet")
    assert ep.idle()
    MavClient(mem.client).heartbeat()
    assert not ep.idle()  # a datagram waits
    ep.poll(loop.sim.time_s)
    assert ep.idle()
    ep.announce("hello")
    assert not ep.idle()  # a STATUSTEXT waits
    ep.poll(loop.sim.time_s)
    assert ep.idle()

    class Socketish:  # a transport that cannot tell whether input waits
        def read(self) -> bytes:
            return b""

        def write(self, data: bytes) -> None:
            pass

        def close(self) -> None:
            pass

    ep.add_link(Socketish(), "quiet")  # type: ignore[arg-type]
    assert not ep.idle()


@pytest.mark.parametrize(("lead_s", "backend"), [(0.012, "auto"), (0.02, "python")])
def test_env_stretches_exact_when_misaligned_and_on_the_python_backend(
        monkeypatch, lead_s, backend):
    """The env's stretches with the position-loop ticks out of step with its polls (a flight
    starting 3 physics steps off a tick), and on the Python control backend (every tick in
    Python): a descent to landing gives the same link tlog (STATUSTEXT 'Landing detected' at
    the same simulated time), the same landing and disarm, as flying tick by tick (found in
    review: a stretch had run on to the next tick and skipped the poll before it)."""
    import io

    from autopilot_emulator.messages import PositionTarget
    from autopilot_emulator.tlog import TlogWriter

    if backend == "python":
        monkeypatch.setenv("COUNTERDRONE_INNER_LOOP", "python")

    def flight(reference: bool):
        with monkeypatch.context() as m:
            if reference:
                _fly_tick_by_tick(m)
            env = _make("thesis/ch7-3d-moving").unwrapped
            env.reset(seed=4)
            log = io.BytesIO()
            env.endpoint.links[0].tlog = TlogWriter(log)
            st = env.state
            env._fly(PositionTarget.position_ned(*st.pos, yaw=st.yaw), lead_s)
            env._fly(PositionTarget.velocity_ned(0.0, 0.0, 1.0, yaw=st.yaw), 8.0)
            env.endpoint.links[0].tlog.flush()
            cmd = env.ss.learner.commander
            return log.getvalue(), cmd.landed, cmd.armed, env.ss.sim.steps

    got, want = flight(False), flight(True)
    assert want[1] and not want[2]  # landed and auto-disarmed in both
    assert got == want


DOCS_SCENARIOS = Path(__file__).resolve().parent.parent / "docs" / "scenarios"
RESULT_VARIANTS = sorted(str(p) for p in DOCS_SCENARIOS.glob("*.toml"))


@pytest.mark.parametrize("path", RESULT_VARIANTS)
def test_the_results_variant_scenarios_still_load_and_run(path):
    """The preset variants docs/results.md trains on (docs/scenarios/*.toml) stay valid."""
    from scenarios.training import make_env

    env = make_env(path)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    env.close()

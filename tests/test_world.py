"""World geometry, cameras, collisions and events, scenario files, traffic."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from autopilot_emulator.messages import FORCE_MAGIC, CommandLong, NavState, PositionTarget
from scenarios.presets import preset_names, resolve
from sim_bridge.camera import CameraConfig, PinholeCamera
from sim_bridge.frames import quat_from_euler
from sim_bridge.scenario import ScenarioError, load_scenario, parse_scenario
from sim_bridge.scenario_sim import ScenarioSim
from sim_bridge.world import DRONE_RADIUS_M, BoxObstacle, Geofence, NeighbourhoodLayout, build_world
from tests.flight_helpers import ARM


def _scenario(**tables):
    data = {"name": "test", "seed": 1}
    data.update(tables)
    return parse_scenario(data, "test.toml")


# -- cameras -------------------------------------------------------------------------------
def test_depth_of_a_box_equals_the_analytic_range():
    world = build_world(Geofence(), None, 0, (BoxObstacle("house", 20.0, 0.0, 4.0, 30.0, 20.0),))
    cam = PinholeCamera(CameraConfig(max_range_m=200.0))
    pos, q = (0.0, 0.0, -4.0), quat_from_euler(0.0, 0.0, 0.0)
    frame = cam.render(world, pos, q)
    r_wc, t = cam.pose(pos, q)
    dirs = cam._dirs_cam.astype(float) @ r_wc.T
    face_n = 20.0 - 2.0
    expected = (face_n - t[0]) / dirs[:, 0]
    house = np.array([world.geometry_category[c] == "house" if c >= 0 else False
                      for c in frame.category.ravel()])
    assert house.sum() > 0.3 * house.size
    err = np.abs(frame.depth_m.ravel()[house] - expected[house])
    assert err.max() < 0.01
    # DepthPerspective: along the ray, so the image corners read farther than the centre.
    assert frame.depth_m[10, 10] > frame.depth_m[72, 128]


def test_projection_round_trip_and_intrinsics():
    cam = PinholeCamera()
    assert cam.K[0, 0] == pytest.approx(128.0)  # 90 deg over 256 px
    pos, q = (3.0, -2.0, -5.0), quat_from_euler(0.1, -0.05, 0.7)
    world_pt = cam.unproject(40.5, 100.5, 12.0, pos, q)
    uv, z, inside = cam.project(world_pt[None, :], pos, q)
    assert inside[0]
    assert uv[0] == pytest.approx((40.5, 100.5), abs=1e-6)
    # A point straight ahead of the camera lands on the image centre.
    ahead = cam.pose(pos, q)[1] + cam.pose(pos, q)[0] @ np.array([0.0, 0.0, 7.0])
    assert cam.project(ahead[None, :], pos, q)[0][0] == pytest.approx((128.0, 72.0), abs=1e-6)
    behind = cam.pose(pos, q)[1] - cam.pose(pos, q)[0] @ np.array([0.0, 0.0, 7.0])
    assert not cam.project(behind[None, :], pos, q)[2][0]
    ext = cam.extrinsics(pos, q)
    pc = ext @ np.append(world_pt, 1.0)
    assert pc[2] == pytest.approx(z[0])


def test_other_drones_appear_at_their_current_pose():
    world = build_world(Geofence(), None, 0)
    cam = PinholeCamera()
    q = quat_from_euler(0.0, 0.0, 0.0)
    other = ((3.0, 0.0, -4.0), quat_from_euler(0.0, 0.0, 0.4))
    frame = cam.render(world, (0.0, 0.0, -4.0), q, [other])
    mask = frame.drone_index == 0
    assert mask.sum() > 40
    rows, cols = np.nonzero(mask)
    assert abs(cols.mean() - 128) < 4 and abs(rows.mean() - 72) < 4
    # Nearest point: 3 m minus the camera's 0.12 m mount offset minus the rotor tips.
    assert frame.depth_m[mask].min() == pytest.approx(3.0 - 0.12 - 0.28, abs=0.15)
    moved = cam.render(world, (0.0, 0.0, -4.0), q, [((3.0, 1.0, -4.0), other[1])])
    shift = np.nonzero(moved.drone_index == 0)[1].mean() - cols.mean()
    assert shift == pytest.approx(128.0 * 1.0 / 3.0, abs=6.0)
    rgb = frame.rgb
    assert rgb is not None and rgb.shape == (144, 256, 3) and rgb.dtype == np.uint8
    sky = rgb[5, 128].astype(int)
    ground = rgb[140, 128].astype(int)
    assert sky[2] > sky[0] and ground[1] > ground[2]  # blue sky, green grass


@pytest.mark.parametrize("renderer", ["raster", "open3d"])
def test_window_render_equals_the_crop_of_the_full_frame(renderer):
    """A window renders the full frame's rays there: every value identical, other drones
    included (also one cut by the window's edge), and a bad window is refused."""
    world = build_world(Geofence(), NeighbourhoodLayout(), 0)
    cam = PinholeCamera(renderer=renderer)
    rng = np.random.default_rng(4)
    seen = 0
    for _ in range(40):
        pos = (rng.uniform(-20, 20), rng.uniform(-20, 20), -rng.uniform(1, 10))
        q = quat_from_euler(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-3, 3))
        yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        ahead = rng.uniform(1.5, 5.0)
        drone = ((pos[0] + ahead * math.cos(yaw) + rng.uniform(-1, 1),
                  pos[1] + ahead * math.sin(yaw) + rng.uniform(-1, 1),
                  pos[2] + rng.uniform(-0.5, 0.5)), quat_from_euler(0, 0, rng.uniform(-3, 3)))
        full = cam.render(world, pos, q, [drone])
        for top, left, h, w in ((57, 78, 30, 100), (62, 78, 20, 100), (0, 120, 144, 9)):
            part = cam.render(world, pos, q, [drone], window=(top, left, h, w))
            for name in ("depth_m", "rgb", "category", "drone_index"):
                np.testing.assert_array_equal(getattr(part, name),
                                              getattr(full, name)[top:top + h, left:left + w])
            seen += int((part.drone_index == 0).any())
    assert seen > 5  # the drone was inside windows often enough to test its rays
    with pytest.raises(ValueError, match="outside the 256x144 image"):
        cam.render(world, (0, 0, -4), quat_from_euler(0, 0, 0), window=(130, 0, 20, 100))


def test_render_size_for_datasets():
    world = build_world(Geofence(), NeighbourhoodLayout(), 2)
    frame = PinholeCamera(CameraConfig(1280, 960)).render(world, (0, 0, -4),
                                                          quat_from_euler(0, 0, 0))
    assert frame.rgb.shape == (960, 1280, 3) and frame.depth_m.shape == (960, 1280)


# -- world ---------------------------------------------------------------------------------
def test_same_seed_same_world_and_other_seed_differs():
    def verts(seed):
        w = build_world(Geofence(), NeighbourhoodLayout(), seed)
        return np.concatenate([np.asarray(m.mesh.vertices) for m in w.meshes]), w.obstacle_counts()

    a, ca = verts(5)
    b, cb = verts(5)
    c, _ = verts(6)
    assert ca == cb and np.array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    assert all(ca[k] > 0 for k in ("house", "tree", "car", "pole", "cable"))


def test_cables_are_thin_but_collidable():
    w = build_world(Geofence(), NeighbourhoodLayout(poles=2), 1)
    cable = [m for m in w.meshes if m.category == "cable"][0]
    v = np.asarray(cable.mesh.vertices)
    mid = v[np.argmax(v[:, 2])]  # lowest point of the sag (largest down)
    d, cats = w.nearest_obstacle(np.array([mid + (0.0, 0.0, 0.2)]))
    assert cats[0] == "cable" and d[0] < DRONE_RADIUS_M
    d, _ = w.nearest_obstacle(np.array([mid + (0.0, 0.0, 1.0)]))
    assert d[0] > 0.5


@pytest.mark.parametrize("wall,point", [("x_min", (-6, 0, -5)), ("x_max", (151, 0, -5)),
                                        ("y_min", (10, -71, -5)), ("y_max", (10, 21, -5)),
                                        ("ceiling", (10, 0, -41)), ("floor", (10, 0, -0.5))])
def test_geofence_all_six_walls(wall, point):
    fence = Geofence(floor_alt_m=1.0)
    assert fence.violation(*point) == wall
    assert fence.violation(10.0, 0.0, -5.0) is None
    assert min(fence.distances(10.0, 0.0, -5.0)) > 0


# -- events --------------------------------------------------------------------------------
def _fly_into(ss, velocity, seconds, stop_at_event=True):
    cmd = ss.learner.autopilot.commander
    sp = PositionTarget.velocity_ned(*velocity, yaw=0.0)
    cmd.set_position_target(sp, ss.time_s)
    assert cmd.set_mode(NavState.OFFBOARD, ss.time_s).accepted
    for i in range(int(seconds * 250)):
        if i % 5 == 0:
            cmd.set_position_target(sp, ss.time_s)
            events = ss.events()
            if events and stop_at_event:
                return events
        ss.step()
    return ss.events()


@pytest.mark.parametrize("category", ["house", "tree", "car", "pole", "cable"])
def test_static_collision_category(category):
    sc = _scenario(box=[{"category": category, "north_m": 8.0, "east_m": 0.0, "size_x_m": 1.0,
                         "size_y_m": 6.0, "height_m": 10.0}],
                   learner={"start": [0.0, 0.0, 4.0]})
    ss = ScenarioSim(sc)
    events = _fly_into(ss, (3.0, 0.0, 0.0), 6.0)
    assert events and events[0].kind == "collision" and events[0].category == category
    assert events[0].position_ned[0] == pytest.approx(7.5 - DRONE_RADIUS_M, abs=0.15)


def test_drone_collision_and_innocent_rule():
    sc = _scenario(learner={"start": [0.0, 0.0, 4.0]},
                   drone=[{"role": "random", "start": [5.0, 0.0, 4.0]}])
    ss = ScenarioSim(sc)
    events = _fly_into(ss, (2.0, 0.0, 0.0), 5.0)
    mine = [e for e in events if e.sysid == 1]
    assert mine[0].category == "drone" and mine[0].other_sysid == 2
    assert mine[0].innocent is False  # it was in front of the camera
    # A drone flying into the learner from behind is an innocent collision.
    sc = _scenario(learner={"start": [10.0, 0.0, 4.0]},
                   drone=[{"role": "random", "start": [4.0, 0.0, 4.0], "behaviour": "path",
                           "speed_m_s": 3.0, "path": [[4.0, 0.0, 4.0], [20.0, 0.0, 4.0]]}])
    ss = ScenarioSim(sc)
    for _ in range(250 * 6):
        ss.step()
        ev = [e for e in ss.events() if e.sysid == 1]
        if ev:
            break
    assert ev and ev[0].category == "drone" and ev[0].innocent is True


def test_ground_impact_event():
    ss = ScenarioSim(_scenario(learner={"start": [0.0, 0.0, 8.0]}))
    ss.run(1.0)
    cmd = ss.learner.autopilot.commander
    assert cmd.handle_command(CommandLong(ARM, (0.0, FORCE_MAGIC) + (0.0,) * 5),
                              ss.time_s).accepted
    for _ in range(250 * 3):
        ss.step()
    ev = ss.events()
    assert ev and ev[0].category == "ground" and "ground_impact" in ev[0].detail


@pytest.mark.parametrize("velocity,wall", [((-3, 0, 0), "x_min"), ((3, 0, 0), "x_max"),
                                           ((0, -3, 0), "y_min"), ((0, 3, 0), "y_max"),
                                           ((0, 0, -3), "ceiling"), ((0, 0, 1.5), "floor")])
def test_geofence_event_each_direction(velocity, wall):
    fence = {"x_min": -3.0, "x_max": 3.0, "y_min": -3.0, "y_max": 3.0, "floor_alt_m": 2.0,
             "ceiling_alt_m": 8.0}
    ss = ScenarioSim(_scenario(geofence=fence, learner={"start": [0.0, 0.0, 5.0]}))
    events = _fly_into(ss, velocity, 8.0)
    assert events[0].kind == "geofence" and events[0].detail == wall


def test_catch_within_radius_and_not_a_collision():
    sc = _scenario(learner={"start": [0.0, 0.0, 4.0]},
                   drone=[{"role": "target", "start": [4.0, 0.0, 4.0]}])
    ss = ScenarioSim(sc)
    events = _fly_into(ss, (1.0, 0.0, 0.0), 6.0)
    assert events[0].kind == "catch" and events[0].other_sysid == 2
    d = math.dist(ss.learner.airframe.read_position_velocity()[:3],
                  ss.target.airframe.read_position_velocity()[:3])
    assert 0.9 < d <= sc.catch_radius_m
    assert not [e for e in events if e.category == "drone"]


def test_no_event_in_free_flight():
    ss = ScenarioSim(resolve("open-sky-30m"))
    cmd = ss.learner.autopilot.commander
    events = []
    for k in range(20 * 50):
        t = ss.time_s
        sp = PositionTarget.velocity_ned(2.0 + math.cos(t / 2), 2.0 * math.sin(t / 3), 0.3,
                                         yaw=0.0)
        cmd.set_position_target(sp, t)
        if k == 2:
            assert cmd.set_mode(NavState.OFFBOARD, t).accepted
        events += ss.events()
        for _ in range(5):
            ss.step()
    assert events == []


# -- traffic -------------------------------------------------------------------------------
def test_traffic_moves_only_through_its_autopilot():
    ss = ScenarioSim(resolve("open-sky-30m"))
    pilot = ss.traffic[0]
    v = pilot.vehicle
    start = v.airframe.read_position_velocity()[:3]
    positions = []
    for _ in range(20):
        ss.run(1.0)
        positions.append(v.airframe.read_position_velocity()[:3])
    assert v.autopilot.commander.nav_state is NavState.OFFBOARD
    assert pilot.setpoints_sent >= 199
    assert v.autopilot.commander.counters.setpoints_accepted == pilot.setpoints_sent
    steps = np.linalg.norm(np.diff(np.array([start] + positions), axis=0), axis=1)
    assert steps.max() < 2.0  # ~1 m per 1 s decision, flown, never a jump
    assert np.linalg.norm(np.array(positions[-1]) - np.array(start)) > 0.5
    (x0, x1), (y0, y1) = pilot.spec.region
    assert all(x0 - 0.5 <= p[0] <= x1 + 0.5 and y0 - 0.5 <= p[1] <= y1 + 0.5 for p in positions)
    assert max(v.airframe.motor_commands) > 0.3  # its motors carry it


def test_traffic_is_seeded():
    def track(seed):
        ss = ScenarioSim(resolve("open-sky-30m"), seed=seed)
        ss.run(5.0)
        return [v.airframe.read_position_velocity() for v in ss.vehicles]

    assert track(3) == track(3)
    assert track(3) != track(4)


# -- scenario files ------------------------------------------------------------------------
def test_every_preset_loads_and_builds():
    names = preset_names()
    for required in ("hover", "open-sky-30m", "low-alt-4m", "ch6-3d", "obstacle-between"):
        assert required in names
    for name in names:
        ScenarioSim(resolve(name)).run(0.2)


@pytest.mark.parametrize("text,key,problem", [
    ('name = "x"\nbogus = 1\n', "bogus", "unknown key"),
    ('name = "x"\n[geofence]\nx_min = "a"\n', "geofence.x_min", "expected a number"),
    ('name = "x"\n[learner]\nstart = [0, 0]\n', "learner.start", "list of 3 numbers"),
    ('name = "x"\n[[drone]]\nrole = "pilot"\n', "drone[0].role", "not one of"),
    ('name = "x"\n[[drone]]\nrole = "target"\nbehaviour = "random_walk"\n', "drone[0].region",
     "required"),
    ('seed = 1\n', "name", "missing"),
    ('name = "x"\n[[box]]\ncategory = "house"\nnorth_m = 0.0\neast_m = 0.0\nsize_x_m = 4.0\n'
     'size_y_m = 4.0\nheight_m = 5.0\n[learner]\nstart = [0.0, 0.0, 2.0]\n', "learner.start",
     "inside or touching a house"),
    ('name = "x"\n[learner]\nstart = [500.0, 0.0, 2.0]\n', "learner.start", "outside the geofence"),
    ('name = "x"\n[camera]\nhfov_deg = 500.0\n', "camera", "hfov_deg"),
    ('name = = "x"\n', "", "not valid TOML"),
])
def test_malformed_scenario_files_fail_clearly(tmp_path, text, key, problem):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path).build_world()
    msg = str(err.value)
    assert str(path) in msg and problem in msg
    assert not key or f"'{key}" in msg


def test_unknown_preset_names_the_choices():
    with pytest.raises(ScenarioError, match="hover"):
        resolve("no-such-scenario")


# -- command line --------------------------------------------------------------------------
def test_render_and_scenarios_commands(tmp_path):
    out = tmp_path / "r"
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "render", "--scenario",
                          "neighbourhood", "--out", str(out), "--frames", "5", "--json"],
                         capture_output=True, text=True, check=True)
    data = json.loads(res.stdout.strip().splitlines()[-1])
    assert data["render_ms"] > 0 and data["obstacles"]["house"] > 0
    for name in ("depth.png", "depth.npy", "rgb.png", "map.png"):
        assert (out / name).stat().st_size > 1000
    depth = np.load(out / "depth.npy")
    assert depth.shape == (144, 256) and depth.dtype == np.float32
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "scenarios", "--json"],
                         capture_output=True, text=True, check=True)
    listed = json.loads(res.stdout.strip().splitlines()[-1])["scenarios"]
    assert {s["name"] for s in listed} == set(preset_names())
    assert all(set(s["obstacles"]) == {"house", "tree", "car", "pole", "cable"} for s in listed)


def test_wind_and_turbulence_are_flown_through_and_seeded():
    sc = _scenario(learner={"start": [0.0, 0.0, 10.0]},
                   wind={"north_m_s": 6.0, "east_m_s": -3.0, "turbulence_severity": 4})

    def track(seed):
        ss = ScenarioSim(sc, seed=seed)
        pts = []
        for _ in range(8):
            ss.run(1.0)
            pts.append(ss.learner.airframe.read_position_velocity()[:3])
        return pts, ss

    a, ss = track(1)
    b, _ = track(1)
    c, _ = track(2)
    assert a == b and a != c
    assert max(math.dist(p, (0.0, 0.0, -10.0)) for p in a[2:]) < 0.3  # position hold
    roll, pitch, _ = ss.learner.airframe.read_euler()
    assert pitch > math.radians(0.5)  # leaning into the northerly wind (nose up)
    with pytest.raises(ScenarioError, match="turbulence_severity"):
        _scenario(wind={"turbulence_severity": 9})


def test_reach_time_bounds_the_travel():
    from sim_bridge.events import MAX_ACCEL_M_S2, reach_time_s

    assert reach_time_s(0.0, 5.0) == 0.0
    assert reach_time_s(-1.0, 5.0) == 0.0
    assert reach_time_s(10.0, 0.0) == pytest.approx(math.sqrt(2 * 10.0 / MAX_ACCEL_M_S2))
    for gap, v in ((0.5, 0.0), (3.0, 12.0), (40.0, 25.0)):
        t = reach_time_s(gap, v)
        assert v * t + 0.5 * MAX_ACCEL_M_S2 * t * t == pytest.approx(gap)


def test_skipped_obstacle_queries_miss_no_collision():
    """The monitor skips mesh queries while a drone cannot reach anything; a drone flown at
    full speed into a house is still caught at the same check as by a monitor that queries
    every time, with far fewer queries."""
    from sim_bridge.events import EventMonitor

    def fly(always_query: bool):
        sc = _scenario(box=[{"category": "house", "north_m": 60.0, "east_m": 0.0,
                             "size_x_m": 8.0, "size_y_m": 10.0, "height_m": 10.0}],
                       learner={"start": [0.0, 0.0, 4.0]})
        ss = ScenarioSim(sc)
        mon = EventMonitor(ss.world)
        cmd = ss.learner.autopilot.commander
        sp = PositionTarget.velocity_ned(20.0, 0.0, 0.0, yaw=0.0)
        cmd.set_position_target(sp, ss.time_s)
        assert cmd.set_mode(NavState.OFFBOARD, ss.time_s).accepted
        for i in range(250 * 12):
            if i % 5 == 0:
                cmd.set_position_target(sp, ss.time_s)
                if always_query:
                    mon._safe_until.clear()
                    mon._quiet_until = -math.inf
                events = mon.check(ss.sim.vehicles, ss.learner, None, 0.5, ss.time_s)
                if events:
                    assert 1 <= mon.queries <= mon.looks  # the mesh only near the house
                    return events[0], mon.looks
            ss.step()
        raise AssertionError("no collision")

    ref, ref_queries = fly(True)
    skip, skip_queries = fly(False)
    assert ref.category == skip.category == "house"
    assert skip.time_s == ref.time_s and skip.position_ned == ref.position_ned
    assert skip_queries < ref_queries / 2


@pytest.mark.parametrize(("case", "velocity", "kind"), [
    ("catch", (6.0, 0.0, 0.0), "catch"),
    ("drone", (0.0, 6.0, 0.0), "collision"),
    ("geofence", (0.0, 0.0, -5.0), "geofence"),
    ("ground", (0.0, 0.0, 3.0), "collision"),
])
def test_quiet_bound_misses_no_event(case, velocity, kind):
    """Checks answered by the no-event bound (nothing within reach of any drone) give the
    same answer, at every check, as a monitor that checks everything every time: a catch, a
    drone collision, a geofence wall and the ground all come at the same check, with the
    same events, and most checks before them were skipped."""
    from sim_bridge.events import EventMonitor

    sc = _scenario(learner={"start": [0.0, 0.0, 5.0]},
                   geofence={"x_min": -60.0, "x_max": 60.0, "y_min": -60.0, "y_max": 60.0,
                             "ceiling_alt_m": 30.0},
                   drone=[{"role": "target", "start": [30.0, 0.0, 5.0]},
                          {"role": "obstacle", "start": [0.0, 25.0, 5.0]}])
    ss = ScenarioSim(sc)
    bounded = EventMonitor(ss.world)
    cmd = ss.learner.autopilot.commander
    sp = PositionTarget.velocity_ned(*velocity, yaw=0.0)
    cmd.set_position_target(sp, ss.time_s)
    assert cmd.set_mode(NavState.OFFBOARD, ss.time_s).accepted
    args = (ss.sim.vehicles, ss.learner, ss.target, sc.catch_radius_m)
    for i in range(250 * 40):
        if i % 5 == 0:
            cmd.set_position_target(sp, ss.time_s)
            got = bounded.check(*args, ss.time_s)
            want = EventMonitor(ss.world).check(*args, ss.time_s)
            assert got == want, (case, ss.time_s)
            if want:
                break
        ss.step()
    assert want and want[0].kind == kind and want[0].sysid == ss.learner.sysid
    assert bounded.skipped > 0.5 * (i // 5)


def test_compiled_renderer_agrees_with_open3d_ray_casting():
    """The compiled renderer and open3d's ray caster, over 30 random poses in a dense suburb
    and four extreme ones (looking straight down and up, rolled 80 deg, facing a house from
    just outside its footprint),
    with another drone in view: the same category at all but coplanar-overlap pixels (house
    body and roof, crossing roads: the same category, another mesh), the same range to 1e-4
    at all but 1e-4 of the pixels, and RGB shades within 3 levels at 99.9 % of them."""
    world = build_world(Geofence(), NeighbourhoodLayout(rows=4, trees=50), 3)
    fast, ref = PinholeCamera(renderer="raster"), PinholeCamera(renderer="open3d")
    assert (fast.renderer, ref.renderer) == ("raster", "open3d")
    rng = np.random.default_rng(0)
    far_category = close = shade = total = 0
    house = next(fp for fp in world.footprints if fp[0] == "house")
    special = [  # straight down, straight up, rolled on its side, facing a house up close
        ((0.0, 0.0, -6.0), quat_from_euler(0.0, -1.5, 0.3)),
        ((5.0, -3.0, -2.0), quat_from_euler(0.0, 1.5, 0.0)),
        ((-8.0, 2.0, -3.0), quat_from_euler(1.4, 0.2, 2.0)),
        ((house[1] - house[3] - 0.3, house[2], -2.0), quat_from_euler(0.0, 0.0, 0.0)),
    ]
    for k in range(30 + len(special)):
        pos = (rng.uniform(-60, 60), rng.uniform(-40, 40), -rng.uniform(0.5, 15))
        q = quat_from_euler(rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-3, 3))
        if k >= 30:
            pos, q = special[k - 30]
        drone = ((pos[0] + 4.0, pos[1], pos[2]), quat_from_euler(0, 0, 0.3))
        a = fast.render(world, pos, q, [drone])
        b = ref.render(world, pos, q, [drone])
        cats = np.array([*world.geometry_category, "drone", "sky"])
        name_a = cats[np.where(a.category == -2, -2, a.category)]
        name_b = cats[np.where(b.category == -2, -2, b.category)]
        far_category += int((name_a != name_b).sum())
        close += int((np.abs(a.depth_m - b.depth_m) <= 1e-4 * b.depth_m).sum())
        shade += int((np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max(axis=2) <= 3).sum())
        np.testing.assert_array_equal(a.drone_index, b.drone_index)
        total += a.depth_m.size
    assert far_category <= 1e-4 * total
    assert close >= (1 - 1e-4) * total
    assert shade >= 0.999 * total


def test_renderer_choice_and_fallback(monkeypatch):
    """``COUNTERDRONE_RENDERER`` picks open3d; without a compiler ``auto`` falls back to
    open3d with one warning and ``raster`` refuses with the reason."""
    import warnings

    from sim_bridge import native, raster

    monkeypatch.setenv("COUNTERDRONE_RENDERER", "open3d")
    assert PinholeCamera().renderer == "open3d"
    monkeypatch.setenv("COUNTERDRONE_RENDERER", "bogus")
    with pytest.raises(ValueError, match="COUNTERDRONE_RENDERER"):
        PinholeCamera()
    monkeypatch.delenv("COUNTERDRONE_RENDERER")
    with pytest.raises(ValueError, match="renderer must be one of"):
        PinholeCamera(renderer="gpu")
    monkeypatch.setattr(raster, "_module", None)
    monkeypatch.setattr(raster, "_error", "no C compiler (set CC or install cc/gcc)")
    monkeypatch.setattr(native, "_warned", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert PinholeCamera().renderer == "open3d"
        assert PinholeCamera().renderer == "open3d"
    assert len([w for w in caught if "no C compiler" in str(w.message)]) == 1
    with pytest.raises(RuntimeError, match="no C compiler"):
        PinholeCamera(renderer="raster")


def test_compiled_renderer_survives_degenerate_input():
    """A triangle whose clipped corner projects beyond any int (a vertex 0.1 mm in front of
    the camera, 2 km aside) draws what a ray caster sees (here nothing) instead of indexing
    outside the image; a non-finite pose sees nothing."""
    from sim_bridge.raster import RasterScene

    scene = RasterScene([(np.array([(-101.0, 0.0, -100.0), (2000.0, -5.0, 1e-4),
                                    (2000.0, 5.0, 1e-4)]), np.array([[0, 1, 2]]))])
    eye = np.eye(3)
    depth, hit = scene.render(eye, np.zeros(3), 128.0, 128.0, 128.0, 72.0, (0, 0, 144, 256))
    assert (hit < 0).all() and np.isinf(depth).all()
    world = build_world(Geofence(), None, 0)
    for bad in ((math.inf, 0.0, -5.0), (math.nan, 0.0, -5.0)):
        frame = PinholeCamera(renderer="raster").render(world, bad, quat_from_euler(0, 0, 3.1))
        assert (frame.category == -1).all()


def test_obstacle_bounding_boxes_bound_the_mesh_distance_from_below(monkeypatch):
    """The event monitor's cheap look (distance to the nearest obstacle's bounding box) never
    exceeds the exact mesh distance, and is not far below it on average; the numpy path
    (no compiler) gives the same figures as the compiled one."""
    from sim_bridge import raster

    world = build_world(Geofence(), NeighbourhoodLayout(rows=4, trees=50), 3)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-70, 150, 3000), rng.uniform(-70, 20, 3000),
                -rng.uniform(0, 15, 3000)]
    exact, _ = world.nearest_obstacle(pts)
    bound = world.obstacle_distance_lower_bound(pts)
    assert (bound <= exact + 1e-6).all()
    assert np.mean(bound / np.maximum(exact, 1e-9)) > 0.6
    monkeypatch.setattr(raster, "_module", None)
    monkeypatch.setattr(raster, "_error", "no C compiler")
    np.testing.assert_allclose(world.obstacle_distance_lower_bound(pts), bound, rtol=1e-12)
    empty = build_world(Geofence(), None, 0)
    assert np.isinf(empty.obstacle_distance_lower_bound(pts[:3])).all()

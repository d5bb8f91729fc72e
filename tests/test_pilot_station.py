"""The browser pilot station, end to end: a real Chromium (Debian's, driven by Playwright) on
the station's page, the station a MAVLink ground station of the simulated vehicle.

Every check reads the vehicle's side: the autopilot's endpoint (what MANUAL_CONTROL it
handled), its commander (mode, failsafe), its telemetry, the episode's .tlog and summary.
"""

from __future__ import annotations

import asyncio
import base64
import bisect
import json
import math
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from playwright.sync_api import Browser, Page, sync_playwright
from pymavlink.dialects.v20 import common as mavlink2

from autopilot_emulator.commander import hover_throttle_stick
from autopilot_emulator.messages import NavState
from autopilot_emulator.params import Parameters
from autopilot_emulator.tlog import read_records
from scenarios.pilot_station.episodes import StationConfig
from scenarios.pilot_station.server import PilotStation, hover_sticks
from scenarios.presets import resolve
from scenarios.tlog_demos import classify_sticks, tlog_demonstrations
from sim_bridge.bridge import replay
from sim_bridge.envs.core import EnvConfig

SCENARIO = "thesis/ch7-3d-stationary"  # learner hovering at 4 m, target 11 m ahead at 5 m

STUB_GAMEPAD = """
window.__pad = {id: "Stub standard gamepad (Vendor: 0000 Product: 0000)", index: 0,
  connected: true, mapping: "standard", axes: [0, 0, 0, 0], timestamp: 0,
  buttons: Array.from({length: 17}, () => ({pressed: false, touched: false, value: 0}))};
Object.defineProperty(Navigator.prototype, "getGamepads",
  {value: function () { return [window.__pad, null, null, null]; }, configurable: true});
"""


def chromium_path() -> str:
    path = os.environ.get("COUNTERDRONE_CHROMIUM") or shutil.which("chromium") or \
        shutil.which("chromium-headless-shell")
    assert path, "no chromium: .ci/install-system-libs installs Debian's (make venv runs it)"
    return path


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture
def make_station(tmp_path: Path) -> Iterator[Callable[..., PilotStation]]:
    started: list[PilotStation] = []

    def make(**kw: Any) -> PilotStation:
        cfg = StationConfig(**{"scenario": SCENARIO, "out_dir": tmp_path, "urls": (),
                               "countdown_s": 0.5, **kw})
        st = PilotStation(cfg, resolve, port=0)
        st.start_in_thread()
        started.append(st)
        return st

    yield make
    for st in started:
        st.stop_thread()


HANG_S = 120.0
"""How long a wait may take before the test calls it a hang. Every wait here is for an event
(a message handled, a mode entered, simulated time passed), never a wall-clock interval being
long enough: a loaded machine only takes longer; the limit fails only what stopped answering."""


def wait_for(cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def wait_js(page: Page, expr: str, timeout_s: float = HANG_S) -> Any:
    """Poll a page expression from here (Playwright's polling evaluates through eval in the
    page, which the station's Content-Security-Policy rightly refuses)."""
    return wait_for(lambda: page.evaluate(expr), timeout_s, expr)


def endpoint(st: PilotStation) -> Any:
    bridge = st.runner.bridge
    assert bridge is not None and bridge.loop is not None
    return bridge.loop.endpoint(1)


def open_page(browser: Browser, st: PilotStation, gamepad: bool) -> Page:
    page = browser.new_page()
    if gamepad:
        page.add_init_script(STUB_GAMEPAD)
    page.goto(st.url)
    wait_js(page, "window.station && window.station.role === 'pilot'")
    return page


def start_episode(page: Page, st: PilotStation) -> None:
    wait_for(lambda: st.sticks_forwarded > 5, HANG_S, "sticks from the page")
    page.click("#start")
    wait_for(lambda: st.runner.phase == "running", HANG_S, "the episode to run")


def test_canvas_shows_the_camera_frame(browser: Browser, make_station: Callable[..., PilotStation]
                                       ) -> None:
    st = make_station()
    page = open_page(browser, st, gamepad=False)
    wait_js(page, "window.station.framesDrawn >= 5")
    seq, url = page.evaluate(
        "[window.station.lastSeq, document.getElementById('camera').toDataURL('image/png')]")
    png = base64.b64decode(url.split(",", 1)[1])
    canvas = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR),
                          cv2.COLOR_BGR2RGB)
    frame = next(f for f in st.recent_frames if f.seq == seq)
    assert canvas.shape == frame.rgb.shape == (144, 256, 3)
    sent = cv2.cvtColor(cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)
    # The canvas holds the JPEG sent, as decoded (both decoders are libjpeg-turbo's) ...
    diff = np.abs(canvas.astype(int) - sent.astype(int))
    assert diff.mean() < 1.0 and np.percentile(diff, 99) <= 8
    # ... and that is the rendered camera frame to within JPEG's loss.
    mse = np.mean((canvas.astype(float) - frame.rgb.astype(float)) ** 2)
    assert 10 * math.log10(255.0 ** 2 / mse) >= 30.0
    assert canvas.std() > 10  # a real scene, not a blank canvas
    # The page reports each frame drawn: the station measures render-to-draw latency.
    wait_for(lambda: len(st.frame_latency_ms) >= 3, HANG_S, "drawn reports")
    page.close()


def test_gamepad_throttle_up_climbs_in_altctl(browser: Browser,
                                             make_station: Callable[..., PilotStation]) -> None:
    st = make_station(mode="altctl")
    page = open_page(browser, st, gamepad=True)
    start_episode(page, st)
    ep = endpoint(st)
    cmd = ep.commander
    wait_for(lambda: cmd.nav_state is NavState.ALTCTL, HANG_S, "ALTCTL")
    t_altctl = st.runner.sim_time_s
    wait_for(lambda: st.runner.sim_time_s >= t_altctl + 0.5, HANG_S, "0.5 s simulated in ALTCTL")
    alt0 = st.link.telemetry.rel_alt_m
    assert abs(alt0 - 4.0) < 0.3  # centred throttle in ALTCTL holds the start altitude
    handled0 = ep.handled.get("MANUAL_CONTROL", 0)
    page_ms0, page_sent0 = page.evaluate("[performance.now(), window.station.sticksSent]")
    page.evaluate("window.__pad.axes[1] = -1.0")  # left stick full up: throttle 100 %
    wait_for(lambda: st.link.telemetry.rel_alt_m > alt0 + 2.0, HANG_S, "the climb")
    assert cmd.nav_state is NavState.ALTCTL
    # The sticks reached the endpoint as MANUAL_CONTROL (z 1000: full throttle, PX4's range),
    # and keep coming (a count, not a rate: a loaded machine only delays them).
    assert ep.handled["MANUAL_CONTROL"] > handled0
    wait_for(lambda: ep.handled["MANUAL_CONTROL"] >= handled0 + 20, HANG_S,
             "20 MANUAL_CONTROL handled since the climb began")
    # The page's token bucket caps what it sends at 50/s and a burst of 2, on the page's own
    # clock (performance.now, read with the count in one evaluate): an inequality that no
    # load can break, as a rate measured on another clock (the station's) could.
    page_ms1, page_sent1 = page.evaluate("[performance.now(), window.station.sticksSent]")
    assert page_sent1 - page_sent0 <= 2 + 50.0 * (page_ms1 - page_ms0) / 1000.0
    sticks = cmd._manual
    assert sticks is not None and sticks.throttle == 1.0 and sticks.pitch == 0.0
    page.close()
    wait_for(lambda: st.runner.phase == "ended", HANG_S, "the episode to end")
    # In the episode's .tlog: MANUAL_CONTROL from the station, sysid 255, each one the
    # endpoint handled, stamped in simulated time (no rate asserted: messages per simulated
    # second depend on how well a loaded machine keeps the simulation real-time).
    tlog = st.runner.folder / "episode-0001.tlog"
    from pymavlink.dialects.v20 import common as mavlink
    dec = mavlink.MAVLink(None)
    dec.robust_parsing = True
    mc = [(t, m) for t, f in read_records(tlog) for m in [dec.decode(bytearray(f))]
          if m.get_type() == "MANUAL_CONTROL"]
    assert {m.get_srcSystem() for _, m in mc} == {255}
    assert len(mc) == ep.handled["MANUAL_CONTROL"]  # every one handled is logged
    assert any(m.z == 1000 for _, m in mc)
    stamps = [t for t, _ in mc]
    assert stamps == sorted(stamps)
    flying = [t for t in stamps if t > stamps[0]]  # the countdown's all stand at t = 0
    assert len(flying) >= 20  # at least those handled during and after the climb


def test_keyboard_sticks(browser: Browser, make_station: Callable[..., PilotStation]) -> None:
    st = make_station(mode="altctl")
    page = open_page(browser, st, gamepad=False)
    page.focus("body")
    page.keyboard.down("ArrowUp")  # pitch forward, half deflection
    start_episode(page, st)
    ep = endpoint(st)
    cmd = ep.commander
    wait_for(lambda: cmd._manual is not None and cmd._manual.pitch == 0.5, HANG_S, "pitch 0.5")
    page.keyboard.up("ArrowUp")
    wait_for(lambda: cmd._manual.pitch == 0.0, HANG_S, "pitch centred")
    hover = cmd._manual.throttle
    page.keyboard.down("w")  # throttle ramps up from the hover value and stays there
    wait_for(lambda: cmd._manual.throttle > 0.6, HANG_S, "throttle up")
    page.keyboard.up("w")
    # The throttle the page holds once W is up: the sticks of a message it sent after the
    # key-up (keyboard is the page script's own; sticksSent counts what it sent).
    wait_js(page, "!keyboard.down.has('w')")
    sent0 = page.evaluate("window.station.sticksSent")
    wait_js(page, f"window.station.sticksSent > {sent0}")
    z = page.evaluate("window.station.lastSticks.z")
    assert z > 600 and z / 1000.0 > hover
    wait_for(lambda: cmd._manual.throttle == z / 1000.0, HANG_S, "the throttle left at z")
    # No spring on the throttle: it stays where W left it over the next 20 MANUAL_CONTROL the
    # endpoint handles (counted, not timed).
    handled0 = ep.handled["MANUAL_CONTROL"]
    wait_for(lambda: ep.handled["MANUAL_CONTROL"] >= handled0 + 20, HANG_S,
             "20 more MANUAL_CONTROL")
    assert cmd._manual.throttle == z / 1000.0
    assert page.evaluate("window.station.lastSticks.z") == z
    page.keyboard.down("ArrowLeft")
    wait_for(lambda: cmd._manual.roll == -0.5, HANG_S, "roll left")
    assert sum(st.rejected.values()) == 0
    page.close()


def test_closing_the_page_triggers_rc_loss_failsafe(
        browser: Browser, make_station: Callable[..., PilotStation]) -> None:
    st = make_station(mode="altctl")
    page = open_page(browser, st, gamepad=True)
    start_episode(page, st)
    cmd = endpoint(st).commander
    wait_for(lambda: cmd.nav_state is NavState.ALTCTL, HANG_S, "ALTCTL")
    # Half a simulated second flown on the page's sticks, at least 3 of them logged, before
    # the page goes.
    t_altctl = st.runner.sim_time_s
    episode = st.runner.episode
    assert episode is not None
    wait_for(lambda: st.runner.sim_time_s >= t_altctl + 0.5 and len(episode.sticks) >= 3
             and episode.sticks[-1][0] > episode.sticks[0][0], HANG_S, "sticks in flight")
    page.close()
    wait_for(lambda: cmd.failsafe == "manual control lost", HANG_S, "the RC-loss failsafe")
    assert cmd.nav_state is not NavState.ALTCTL  # NAV_RCL_ACT took over
    wait_for(lambda: st.runner.phase == "ended", HANG_S, "the episode to end")
    summary = json.loads((st.runner.folder / "episode-0001.json").read_text())
    assert summary["outcome"] == "rc_loss"
    assert summary["mode"] == "altctl" and summary["pilot"] == "pilot"
    samples = summary["sticks"]["samples"]
    assert len(samples) >= 3 and summary["path"]["samples"]
    # Their rate in simulated time, as the tlog's (its value is the load's: a real-time
    # simulation that a loaded machine delays; what is checked is how it is worked out).
    span = samples[-1][0] - samples[0][0]
    assert span > 0 and summary["sticks"]["rate_hz"] == round((len(samples) - 1) / span, 2)
    board = json.loads((st.runner.folder / "scoreboard.json").read_text())
    assert board["episodes"] == 1 and board["caught"] == 0 and board["best"] == []


def run_async(make: Callable[[], Any]) -> Any:
    """asyncio.run in a thread of its own (Playwright's sync API holds this thread's loop)."""
    out: dict[str, Any] = {}

    def main() -> None:
        try:
            out["value"] = asyncio.run(make())
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            out["error"] = exc

    t = threading.Thread(target=main)
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out.get("value")


def _ws_url(st: PilotStation) -> tuple[str, str]:
    origin = st.url.split("/?")[0].rstrip("/")
    return origin.replace("http://", "ws://") + "/ws", origin


def test_bad_messages_dropped_and_counted(make_station: Callable[..., PilotStation]) -> None:
    import aiohttp

    st = make_station(mode="altctl")
    ws_url, origin = _ws_url(st)

    async def run() -> dict[str, int]:
        async with aiohttp.ClientSession() as s:
            # Another origin, or none, is refused before any WebSocket opens.
            for hdr in ({"Origin": "http://evil.example"}, {}):
                with pytest.raises(aiohttp.WSServerHandshakeError):
                    await s.ws_connect(ws_url, headers=hdr)
            async with s.get(origin + "/", headers={"Host": "rebind.example:80"}) as r:
                assert r.status == 403
            async with s.get(origin + "/static/../server.py") as r:
                assert r.status == 404
            async with s.ws_connect(ws_url, origin=origin) as ws:
                for bad in ("not json", "[1, 2]", json.dumps({"t": 5}),
                            json.dumps({"t": "sticks", "x": 0, "y": 0, "z": 500}),
                            json.dumps({"t": "sticks", "x": 0.5, "y": 0, "z": 500, "r": 0}),
                            json.dumps({"t": "sticks", "x": 0, "y": 0, "z": 1001, "r": 0}),
                            json.dumps({"t": "sticks", "x": -2000, "y": 0, "z": 0, "r": 0}),
                            '{"t": "sticks", "x": NaN, "y": 0, "z": 0, "r": 0}',
                            json.dumps({"t": "mode", "mode": "offboard"}),
                            json.dumps({"t": "launch_missiles"}),
                            json.dumps({"t": "sticks", "pad": "x" * 5000})):
                    await ws.send_str(bad)
                await ws.send_bytes(b"\x00" * 100)
                await ws.send_str(json.dumps({"t": "sticks", "x": 0, "y": 0, "z": 500, "r": 0}))
                # The station handles a page's messages in order: once the valid one last
                # is forwarded, every bad one before it has been counted.
                end = asyncio.get_running_loop().time() + HANG_S
                while st.link.manual_sent < 1:
                    assert asyncio.get_running_loop().time() < end, "the valid sticks"
                    await asyncio.sleep(0.01)
        return dict(st.rejected)

    rejected = run_async(run)
    assert rejected == {"bad_origin": 2, "bad_host": 1, "malformed": 6, "out_of_range": 3,
                        "unknown_type": 1, "oversized": 1, "binary": 1}
    assert st.link.manual_sent == 1  # only the one valid message moved anything
    assert st.runner.phase == "ready"


def test_sticks_bunched_together_are_forwarded_not_dropped(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Regression: the station dropped any stick message within 15 ms of the last, so two
    that the network or a busy event loop delivered together lost the newer one. Its token
    bucket forwards a burst of STICK_BURST and STICK_RATE_HZ on average; beyond that a page
    is rate-limited and counted (the clock is the test's, not the machine's)."""
    from scenarios.pilot_station import server

    st = PilotStation(StationConfig(scenario=SCENARIO, out_dir=tmp_path, urls=()), resolve,
                      port=0)
    pilot = server._Client(ws=None)  # type: ignore[arg-type]
    st._pilot = pilot
    clock = [100.0]
    monkeypatch.setattr(server.time, "monotonic", lambda: clock[0])

    def stick(x: int) -> None:
        st.handle_message(pilot, json.dumps({"t": "sticks", "x": x, "y": 0, "z": 500, "r": 0}))

    stick(1)
    clock[0] += 0.001
    stick(2)  # 1 ms later: forwarded (the old rule dropped it)
    assert st.sticks_forwarded == 2 and st.rate_limited == 0
    for x in range(3, 13):  # a flood at one instant: the burst, then nothing
        stick(x)
    assert st.sticks_forwarded == server.STICK_BURST and st.rate_limited == 9
    clock[0] += 1.0  # a second at 50 Hz (the page's most) all goes through
    for _ in range(50):
        clock[0] += 0.02
        stick(0)
    assert st.sticks_forwarded == server.STICK_BURST + 50 and st.rate_limited == 9
    assert not st.rejected


def test_token_required_beyond_loopback(tmp_path: Path) -> None:
    st = PilotStation(StationConfig(scenario=SCENARIO, out_dir=tmp_path, urls=()), resolve,
                      host="0.0.0.0", port=0)
    assert st.token and f"token={st.token}" in st.url
    assert st.allowed_hosts() is None  # a wildcard bind: the token guards it


def fly_scripted_pilot(st: PilotStation) -> None:
    """A scripted pilot (not a person) on the station's WebSocket sticks, from the HUD alone
    (the thesis' external means: distance, bearing and elevation of the target): start an
    episode and fly it until it ends. Throttle around the mode's hover stick (the hello's)."""
    import aiohttp

    ws_url, origin = _ws_url(st)

    async def fly() -> None:
        async with aiohttp.ClientSession() as s, s.ws_connect(ws_url, origin=origin) as ws:
            hello: dict[str, Any] = {}
            hud: dict[str, Any] = {}

            async def receive() -> None:
                async for msg in ws:
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        m = json.loads(msg.data)
                        if m["t"] == "hello":
                            hello.update(m)
                        elif m["t"] == "hud":
                            hud.clear()
                            hud.update(m)

            task = asyncio.create_task(receive())
            started = False
            t0 = time.monotonic()
            while time.monotonic() - t0 < 600.0:  # a hang guard: the episode ends by 90 s sim
                await asyncio.sleep(0.025)
                if not hello or "target_distance_m" not in hud:
                    continue
                hover = hello["hover_throttle"][st.config.mode]
                dist = hud["target_distance_m"]
                bearing = math.radians(hud["target_bearing_deg"])
                elev = math.radians(hud["target_elevation_deg"])
                horiz = dist * math.cos(elev)
                up = dist * math.sin(elev)  # target above us, m
                vn, ve, vd = hud["vel_ned_m_s"]
                yaw = math.radians(hud["heading_deg"])
                fwd = vn * math.cos(yaw) + ve * math.sin(yaw)
                right = -vn * math.sin(yaw) + ve * math.cos(yaw)
                running = hud["phase"] == "running"
                z = hover + (0.06 * up + 0.08 * vd if running else 0.0)
                x = y = r = 0.0
                if running:
                    r = max(-0.5, min(0.5, 1.5 * bearing))
                    v_want = min(3.5, 0.5 * horiz) if abs(bearing) < 0.3 else 0.0
                    x = max(-0.5, min(0.5, 0.2 * (v_want - fwd)))
                    y = max(-0.2, min(0.2, 0.25 * (1.0 * horiz * math.sin(bearing) - right)))
                await ws.send_str(json.dumps({
                    "t": "sticks", "x": round(1000 * x), "y": round(1000 * y),
                    "z": round(1000 * max(0.0, min(1.0, z))), "r": round(1000 * r)}))
                if not started and st.sticks_forwarded > 10:
                    await ws.send_str(json.dumps({"t": "start"}))
                    started = True
                if hud["phase"] == "ended" and hud.get("last"):
                    break
            task.cancel()

    run_async(fly)
    st.stop_thread()  # the episode's .tlog closed


def test_scripted_stick_pilot_catches_stationary_target_in_stabilized(
        make_station: Callable[..., PilotStation]) -> None:
    """The scripted pilot flies the station's WebSocket sticks in STABILIZED (hover at the
    centred throttle, PX4's MPC_THR_CURVE 0) and catches the stationary target: the channel
    end to end."""
    st = make_station(mode="stabilized", time_limit_s=90.0)
    assert hover_sticks()["stabilized"] == 0.5  # what the page's hello says
    fly_scripted_pilot(st)
    summary = json.loads((st.runner.folder / "episode-0001.json").read_text())
    assert summary["outcome"] == "caught", summary["outcome"]
    assert summary["mode"] == "stabilized"
    assert 0 < summary["time_to_catch_s"] < 90.0
    board = json.loads((st.runner.folder / "scoreboard.json").read_text())
    assert board["caught"] == 1 and board["best"][0]["episode"] == 1
    assert board["best"][0]["time_to_catch_s"] == summary["time_to_catch_s"]
    # No side channel: the session re-simulates from its .tlog's incoming MAVLink alone ...
    tlog = st.runner.folder / "episode-0001.tlog"
    out = replay(tlog, resolver=resolve)
    assert out["scenario"] == SCENARIO and out["position_samples_compared"] >= 5
    assert out["max_position_deviation_m"] == 0.0
    # ... and it is a demonstration for DQfD (train --demo-tlog): the sticks as env actions.
    demos = tlog_demonstrations(tlog)
    assert len(demos.action) >= 3 and demos.terminated[-1]
    assert 0 in set(demos.action.tolist())  # forward: the pitch stick that flew it there


def stick_actions_of(tlog: Path, rows: int, end_s: float) -> list[int]:
    """The Counter3D actions of the last ``rows`` agent periods before ``end_s`` (the catch),
    by the rule scenarios.tlog_demos documents, recomputed from the .tlog's incoming
    MANUAL_CONTROL at the times the endpoint handled them: the sticks in effect sampled every
    millisecond of each period [t_k, t_k+1) (exact: the endpoint polls at multiples of 4 ms),
    their mean classified, a period that classifies as nothing keeping the action before."""
    cfg = EnvConfig.from_scenario(resolve(SCENARIO), {})
    period_us = round(cfg.agent_period_s * 1e6)
    z_hover = 1000.0 * hover_throttle_stick(NavState.STABILIZED, Parameters())
    assert z_hover == 500.0  # PX4's MPC_THR_CURVE 0: the centred stick hovers
    records = read_records(tlog)
    base = records[0][0]
    codec = mavlink2.MAVLink(None)
    times: list[int] = []
    values: list[tuple[int, int, int]] = []
    for t_us, frame in records:
        msg = codec.decode(bytearray(frame))
        if msg.get_type() == "MANUAL_CONTROL" and msg.get_srcSystem() == 255:
            times.append(t_us - base)
            values.append((msg.x, msg.z, msg.r))
    end_us = round(end_s * 1e6)
    last_start = (-(-end_us // period_us) - 1) * period_us  # the period the catch ends
    actions: list[int] = []
    for k in range(rows):
        lo = last_start - (rows - 1 - k) * period_us
        grid = range(lo, min(lo + period_us, end_us), 1000)
        held = [values[bisect.bisect_right(times, t) - 1] for t in grid]
        assert bisect.bisect_right(times, lo) > 0, "a stick in effect from the period's start"
        x, z, r = (float(np.mean([v[i] for v in held])) for i in range(3))
        a = classify_sticks(x, z, r, z_hover)
        if a is None:
            assert actions, "the first demonstration row has a classifiable stick"
            a = actions[-1]
        actions.append(a)
    return actions


def test_station_episode_is_a_train_demonstration(
        make_station: Callable[..., PilotStation], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 13, item 4: a station episode (the scripted pilot's sticks in STABILIZED) is a
    demonstration for ``counterdrone train --demo-tlog``: its .tlog converts into Counter3D
    transitions whose actions are the sticks' by the documented rule, and train loads every
    one of them into its replay memory."""
    from scenarios.cli import main

    st = make_station(mode="stabilized", time_limit_s=90.0)
    fly_scripted_pilot(st)
    summary = json.loads((st.runner.folder / "episode-0001.json").read_text())
    assert summary["outcome"] == "caught", summary["outcome"]
    tlog = st.runner.folder / summary["tlog"]
    demos = tlog_demonstrations(tlog)
    n = len(demos.action)
    assert n >= 3 and demos.terminated[-1] and not demos.terminated[:-1].any()
    assert demos.reward[-1] == 100.0  # the catch's reward (reward_ch6)
    actions = demos.action.tolist()
    assert set(actions) <= set(range(5)) and 0 in actions
    assert actions == stick_actions_of(tlog, n, summary["time_to_catch_s"])
    capsys.readouterr()
    out = tmp_path / "run"
    assert main(["train", SCENARIO, "--out", str(out), "--steps", "3", "--demo-tlog", str(tlog),
                 "--pretrain_steps", "2", "--eval_interval", "0", "--eval_episodes", "1",
                 "--no-progress", "--no-save_replay", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["demonstrations"] == n  # every transition of the tlog, no more
    assert report["steps"] == 3
    assert json.loads((out / "config.json").read_text())["dqn"]["dqfd"] is True


STUB_RC = """
window.__pad = {id: "EdgeTX RadioMaster TX16S Joystick (Vendor: 1209 Product: 4f54)", index: 0,
  connected: true, mapping: "", axes: [0, 0, 0, 0, 0, 0, 0, 0], timestamp: 0,
  buttons: Array.from({length: 24}, () => ({pressed: false, touched: false, value: 0}))};
Object.defineProperty(Navigator.prototype, "getGamepads",
  {value: function () { return [window.__pad, null, null, null]; }, configurable: true});
"""


def test_rc_transmitter_through_the_calibration_page(
        browser: Browser, make_station: Callable[..., PilotStation]) -> None:
    """A non-standard pad (an RC transmitter in USB joystick mode) flies in AETR order by
    default; the calibration page re-maps it (axis, invert, centre, range), kept in the
    browser, and the station's sticks follow the calibration."""
    st = make_station(mode="altctl")
    context = browser.new_context()
    context.add_init_script(STUB_RC)
    page = context.new_page()
    page.goto(st.url)
    wait_js(page, "window.station && window.station.role === 'pilot'")
    cmd = endpoint(st).commander
    page.evaluate("window.__pad.axes = [0.5, 0, -1, 0, 0, 0, 0, 0]")  # AETR: roll right, thr 0
    wait_for(lambda: cmd._manual is not None and cmd._manual.roll == 0.5
             and cmd._manual.throttle == 0.0, HANG_S, "AETR defaults")
    page.close()

    cal = context.new_page()
    cal.goto(st.url.split("/?")[0].rstrip("/") + "/calibrate")
    cal.evaluate("window.__pad.axes = [0.05, 0.05, 0.05, 0.05, 0, 0, 0, 0]")
    cal.wait_for_selector("#axis-roll")
    # This radio sends TAER: throttle on axis 0, roll on 2; its pitch is reversed.
    cal.select_option("#axis-throttle", "0")
    cal.select_option("#axis-roll", "2")
    cal.check("#invert-pitch")
    cal.click("#centre")
    cal.click("#range")
    for v in (-0.8, 0.9, 0.05):
        cal.evaluate(f"window.__pad.axes = [{v}, {v}, {v}, {v}, 0, 0, 0, 0]")
        # Until the page's refresh has read these axes (it shows them raw, in the same pass
        # that captures the range).
        wait_js(cal, "document.getElementById('raw').textContent === "
                     f"'{' '.join([f'{v:.2f}'] * 4 + ['0.00'] * 4)}'")
    cal.click("#range")
    cal.click("#save")
    saved = json.loads(cal.evaluate(
        "localStorage.getItem('counterdrone.calib.' + window.__pad.id)"))
    assert saved["throttle"] == {"axis": 0, "invert": False, "min": -0.8, "center": 0.05,
                                 "max": 0.9}
    assert saved["pitch"]["invert"] and saved["roll"]["axis"] == 2
    cal.close()

    page = context.new_page()
    page.goto(st.url)
    wait_js(page, "window.station && window.station.role === 'pilot'")
    # Throttle at its top, pitch at its bottom (reversed: full forward), roll centred, yaw
    # half way to its top.
    page.evaluate("window.__pad.axes = [0.9, -0.8, 0.05, 0.475, 0, 0, 0, 0]")
    wait_for(lambda: (cmd._manual.throttle, cmd._manual.pitch, cmd._manual.roll,
                      cmd._manual.yaw) == (1.0, 1.0, 0.0, 0.5), HANG_S, "the calibrated sticks")
    context.close()


def test_mjpeg_fallback_serves_the_camera(make_station: Callable[..., PilotStation]) -> None:
    """``/video.mjpg``: the same frames for a page without JavaScript."""
    import aiohttp

    st = make_station()
    origin = _ws_url(st)[1]

    async def run() -> bytes:
        async with aiohttp.ClientSession() as s, s.get(origin + "/video.mjpg") as r:
            assert r.status == 200
            assert r.headers["Content-Type"].startswith("multipart/x-mixed-replace")
            head = await r.content.readuntil(b"\r\n\r\n")
            assert head.startswith(b"--frame\r\nContent-Type: image/jpeg")
            length = int(head.split(b"Content-Length: ")[1].split(b"\r\n")[0])
            return await r.content.readexactly(length)

    jpeg = run_async(run)
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (144, 256, 3)
    assert any(f.jpeg == jpeg for f in st.recent_frames)

"""Timed episodes for a human pilot: the scenario behind its MAVLink endpoint, paced by the
wall clock, its first-person camera rendered at the station's frame rate.

One thread (``EpisodeRunner``) owns the simulation. Phases:

- ``ready``: the scenario runs (the learner holds in AUTO.LOITER when it starts airborne), so a
  ground station sees the vehicle and the pilot sees the view;
- ``countdown``: a fresh episode (seed = the station's seed + episode number - 1, the start
  state the environments draw from it) is built and held at t = 0 for ``countdown_s`` of wall
  time; MAVLink is still read, so the sticks reach the autopilot, and the station switches the
  vehicle to the pilot's mode (DO_SET_MODE over its MAVLink link; PX4 refuses a manual mode
  without sticks);
- ``running``: the episode clock runs from t = 0 in the pilot's mode until a catch, a
  collision, the geofence, the time limit, or RC loss (the sticks stopped and the autopilot's
  failsafe took over);
- ``ended``: the summary and the scoreboard are written; the simulation goes on until the next
  start.

Per pilot and scenario, under ``out_dir/PILOT/SCENARIO/``: ``episode-NNNN.tlog`` (every frame
in and out, as the bridge writes it), ``episode-NNNN.json`` (outcome, time to catch, the sticks
sent at their rate, the path at 10 Hz) and ``scoreboard.json`` (the best 10 catches).
"""

from __future__ import annotations

import json
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from autopilot_emulator.messages import NavState
from scenarios.pilot_station.link import StationLink
from sim_bridge.bridge import SCENARIOS, Bridge, BridgeConfig
from sim_bridge.camera import CameraConfig, PinholeCamera
from sim_bridge.files import atomic_write_text
from sim_bridge.frames import wrap_pi
from sim_bridge.scenario import Scenario

MODES: dict[str, NavState] = {
    "stabilized": NavState.STABILIZED,
    "altctl": NavState.ALTCTL,
    "posctl": NavState.POSCTL,
    "acro": NavState.ACRO,
}
"""The pilot's flight modes by their CLI names (STABILIZED: the thesis' no altitude hold)."""
SCOREBOARD_SIZE = 10
"""Thesis Chapter VII: the best 10 episodes of each pilot."""
PATH_HZ = 10.0
"""Rate of the episode summary's path samples, Hz of simulated time."""
RC_LOSS = "manual control lost"
"""The commander's failsafe reason when MANUAL_CONTROL stops."""
MAX_SLEEP_S = 0.004
"""The simulation thread's longest sleep (it wakes for the next step, the next frame, or this:
a start or stop request waits no longer)."""


@dataclass(frozen=True)
class StationConfig:
    """What ``counterdrone pilot`` runs."""

    scenario: str = "thesis/ch7-3d-stationary"
    """Scenario name or file (needs a world: the pilot flies by its camera)."""
    pilot: str = "pilot"
    """The pilot's name: their episodes and scoreboard are kept under it."""
    mode: str = "stabilized"
    """Flight mode at the start of each episode (MODES)."""
    out_dir: Path = Path("out/pilot")
    """Episode logs, summaries and scoreboards."""
    urls: tuple[str, ...] = ("udpout:127.0.0.1:14550",)
    """Further MAVLink links of the vehicle (QGroundControl's by default)."""
    speed: float = 1.0
    """Simulated seconds per wall-clock second."""
    fps: float = 25.0
    """Camera frames per second of wall time."""
    countdown_s: float = 3.0
    """Wall-clock seconds the episode is held at t = 0 before the clock runs."""
    seed: int = 0
    """Seed of episode 1; episode k flies seed + k - 1."""
    time_limit_s: float | None = None
    """Episode time limit, s of simulated time; None: the scenario's [env] max_steps x
    agent_period_s (the environments' truncation)."""
    camera_size: tuple[int, int] | None = None
    """Width, height of a larger pilot camera (same field of view); None: the scenario's."""
    sensors: str | None = None
    """Sensor profile of the learner (None: the scenario's)."""
    jpeg_quality: int = 90
    """JPEG quality of the frames sent to the page."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"speed must be a positive number, got {self.speed}")
        if not 1.0 <= self.fps <= 60.0:
            raise ValueError(f"fps must be within 1..60, got {self.fps}")
        if not re.fullmatch(r"[A-Za-z0-9_.-]{1,40}", self.pilot):
            raise ValueError(f"pilot name {self.pilot!r}: 1-40 of A-Z a-z 0-9 _ . -")
        if self.scenario in SCENARIOS:
            raise ValueError(f"scenario {self.scenario!r} has no world to see; the station "
                             "needs a preset with one (e.g. thesis/ch7-3d-stationary)")


@dataclass
class VideoFrame:
    """One camera frame as the station sends it."""

    seq: int
    sim_time_s: float
    rendered_s: float
    """time.monotonic() when it was rendered and encoded."""
    rgb: np.ndarray
    jpeg: bytes


@dataclass
class EpisodeLog:
    number: int
    seed: int
    tlog: Path
    summary: Path
    started_utc: str
    sticks: list[list[float]] = field(default_factory=list)
    path: list[list[float]] = field(default_factory=list)


def scenario_slug(name: str) -> str:
    """A scenario name or path as one folder name."""
    stem = Path(name).stem if name.endswith(".toml") else name
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", stem).strip("-") or "scenario"


class EpisodeRunner:
    """The simulation thread of the pilot station."""

    def __init__(self, config: StationConfig, link: StationLink,
                 resolver: Callable[[str], Scenario],
                 on_frame: Callable[[VideoFrame], None] | None = None) -> None:
        self.config = config
        self.link = link
        self.resolver = resolver
        self.scenario = resolver(config.scenario)  # an unknown name fails here, early
        self.on_frame = on_frame
        self.frame_sinks: list[Callable[[VideoFrame], None]] = []
        """Further consumers of each frame (the RTP video for QGroundControl)."""
        self.mode = config.mode
        self.phase = "ready"
        self.bridge: Bridge | None = None
        self.episode: EpisodeLog | None = None
        self.last_summary: dict[str, Any] | None = None
        self.countdown_left_s = 0.0
        self.frames_rendered = 0
        self.traffic_snapshot: list[tuple[int, tuple[float, float, float],
                                          tuple[float, float, float]]] = []
        """The other drones at the last frame: sysid, NED position, NED velocity (ADS-B)."""
        self.folder = config.out_dir / config.pilot / scenario_slug(config.scenario)
        env = self.scenario.extra.get("env", {})
        self.time_limit_s = config.time_limit_s if config.time_limit_s is not None else \
            float(env.get("max_steps", 180)) * float(env.get("agent_period_s", 1.0))
        self._camera: PinholeCamera | None = None
        if config.camera_size is not None:
            w, h = config.camera_size
            base = self.scenario.camera
            self._camera = PinholeCamera(CameraConfig(
                width=w, height=h, hfov_deg=base.hfov_deg, max_range_m=base.max_range_m,
                offset_frd_m=base.offset_frd_m, pitch_deg=base.pitch_deg, sun_ned=base.sun_ned))
        self._start = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._hud: dict[str, Any] = {}
        self._sim_time = 0.0
        link.on_manual = self._log_sticks

    # -- control (any thread) ------------------------------------------------------------------
    def start(self) -> None:
        self.bridge = self._open_bridge(None, self.config.seed)
        self._thread = threading.Thread(target=self._run, daemon=True, name="station-sim")
        self._thread.start()

    def request_start(self) -> None:
        """Start a new episode (from any phase)."""
        self._start.set()

    def set_mode(self, mode: str) -> None:
        """The pilot's mode: switched now while an episode runs, else at its start."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}")
        self.mode = mode
        if self.phase == "running":
            self.link.set_mode(MODES[mode])

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self.bridge is not None:
            self.bridge.close()
            self.bridge = None

    def hud(self) -> dict[str, Any]:
        """The simulation half of the HUD (episode clock, target bearing, phase)."""
        return dict(self._hud)

    @property
    def camera_size(self) -> tuple[int, int]:
        """Width, height of the frames the station renders."""
        cam = self._camera.config if self._camera is not None else self.scenario.camera
        return cam.width, cam.height

    @property
    def sim_time_s(self) -> float:
        return self._sim_time

    # -- the thread ------------------------------------------------------------------------------
    def _open_bridge(self, tlog: Path | None, seed: int) -> Bridge:
        cfg = self.config
        bridge = Bridge(BridgeConfig(
            scenario=cfg.scenario, speed=cfg.speed, urls=(self.link.url, *cfg.urls), tlog=tlog,
            seed=seed, resolver=lambda _name: self.scenario, sensors=cfg.sensors))
        try:
            bridge.open()
        except BaseException:
            bridge.close()
            raise
        return bridge

    def _next_number(self) -> int:
        numbers = [int(m.group(1)) for p in self.folder.glob("episode-*.json")
                   if (m := re.fullmatch(r"episode-(\d+)\.json", p.name))]
        return max(numbers, default=0) + 1

    def _begin_episode(self) -> None:
        if self.bridge is not None:
            self.bridge.close()
            self.bridge = None
        self.folder.mkdir(parents=True, exist_ok=True)
        k = self._next_number()
        seed = self.config.seed + k - 1
        stem = self.folder / f"episode-{k:04d}"
        self.episode = EpisodeLog(k, seed, stem.with_suffix(".tlog"), stem.with_suffix(".json"),
                                  datetime.now(UTC).isoformat(timespec="seconds"))
        # A placeholder claims the number at once (a second station in the same folder).
        atomic_write_text(self.episode.summary, json.dumps({"episode": k, "outcome": None}))
        self.bridge = self._open_bridge(self.episode.tlog, seed)

    def _run(self) -> None:
        try:
            self._loop()
        finally:
            if self.phase in ("countdown", "running"):
                self._finish("aborted", None, None)

    def _loop(self) -> None:
        frame_dt = 1.0 / self.config.fps
        next_frame = time.monotonic()
        countdown_end = next_mode_request = 0.0
        wall0 = last_flush = time.monotonic()
        sim0 = 0.0
        while not self._stop.is_set():
            wake = time.monotonic() + MAX_SLEEP_S
            if self._start.is_set():
                self._start.clear()
                if self.phase in ("countdown", "running"):
                    self._finish("aborted", None, None)
                self._begin_episode()
                self.phase = "countdown"
                countdown_end = time.monotonic() + self.config.countdown_s
                next_mode_request = 0.0
            bridge = self.bridge
            assert bridge is not None and bridge.loop is not None
            loop = bridge.loop
            sim = loop.sim
            now_wall = time.monotonic()
            if self.phase == "countdown":
                self.countdown_left_s = max(0.0, countdown_end - now_wall)
                for ep in loop.endpoints:
                    ep.poll(sim.time_s)  # the sticks arrive; the clock stands at t = 0
                    if sim.time_s >= ep.next_telemetry_s:
                        ep.send_telemetry(sim.time_s)  # t = 0's: the station finds the link
                # The pilot's mode from t = 0 on, asked over MAVLink until the vehicle is in it
                # (refused while no sticks arrive, as PX4 refuses a manual mode without RC).
                cmd = loop.endpoint(1).commander
                if cmd.nav_state is not MODES[self.mode] and now_wall >= next_mode_request:
                    self.link.set_mode(MODES[self.mode])
                    next_mode_request = now_wall + 0.25
                if now_wall >= countdown_end:
                    self.phase = "running"
                    wall0, sim0 = now_wall, sim.time_s
            else:
                target = sim0 + (now_wall - wall0) * self.config.speed
                steps = 0
                while sim.time_s + 0.5 * sim.dt < target and steps < 500:
                    bridge.step()
                    steps += 1
                    if self.phase == "running":
                        self._record_path(bridge)
                        if self._check_end(bridge):
                            break
                if steps >= 500:  # fell behind (a slow machine): drop the backlog
                    wall0, sim0 = now_wall, sim.time_s
                # The wall time at which the loop above takes the next step: no later wake-up
                # (an endpoint poll, and the sticks it hands on, waits for it).
                wake = min(wake, wall0 + (sim.time_s + 0.5 * sim.dt - sim0) / self.config.speed)
            self._sim_time = sim.time_s
            if now_wall >= next_frame:
                self._frame(bridge)
                self._update_hud(bridge)
                next_frame = max(next_frame + frame_dt, now_wall)  # on schedule unless late
            if loop.tlog is not None and now_wall - last_flush > 1.0:
                loop.tlog.flush()  # a killed station loses at most a second of log
                last_flush = now_wall
            time.sleep(max(0.0, min(wake, next_frame) - time.monotonic()))

    def _record_path(self, bridge: Bridge) -> None:
        ep = self.episode
        assert ep is not None and bridge.scenario_sim is not None
        sim = bridge.scenario_sim.sim
        if sim.steps % int(round(sim.physics_hz / PATH_HZ)) == 0:
            n, e, d = bridge.scenario_sim.learner.airframe.read_position_velocity()[:3]
            ep.path.append([round(sim.time_s, 3), round(n, 3), round(e, 3), round(d, 3)])

    def _check_end(self, bridge: Bridge) -> bool:
        assert bridge.loop is not None
        t = bridge.loop.sim.time_s
        out = bridge.outcome
        if out is not None:
            caught = out["outcome"] == "caught"
            self._finish(out["outcome"], out["category"], out["time_s"] if caught else None)
            return True
        cmd = bridge.loop.endpoint(1).commander
        if cmd.failsafe == RC_LOSS:
            self._finish("rc_loss", None, None)
            return True
        if cmd.crashed is not None:
            self._finish("crash", cmd.crashed, None)
            return True
        if t >= self.time_limit_s:
            self._finish("timeout", None, None)
            return True
        return False

    def _log_sticks(self, x: int, y: int, z: int, r: int) -> None:
        ep = self.episode
        if ep is not None and self.phase == "running":
            ep.sticks.append([round(self._sim_time, 3), x, y, z, r])

    def _finish(self, outcome: str, category: str | None, time_to_catch: float | None) -> None:
        ep = self.episode
        bridge = self.bridge
        if ep is None or bridge is None or bridge.loop is None:
            return
        duration = bridge.loop.sim.time_s
        sticks_rate = 0.0
        if len(ep.sticks) > 1:
            span = ep.sticks[-1][0] - ep.sticks[0][0]
            sticks_rate = (len(ep.sticks) - 1) / span if span > 0 else 0.0
        if bridge.loop.tlog is not None:
            bridge.loop.tlog.flush()
        summary = {
            "pilot": self.config.pilot,
            "scenario": self.config.scenario,
            "episode": ep.number,
            "seed": ep.seed,
            "mode": self.mode,
            "started_utc": ep.started_utc,
            "outcome": outcome,
            "category": category,
            "time_to_catch_s": time_to_catch,
            "duration_s": round(duration, 3),
            "time_limit_s": self.time_limit_s,
            "tlog": ep.tlog.name,
            "sticks": {"fields": ["t_s", "x", "y", "z", "r"], "rate_hz": round(sticks_rate, 2),
                       "samples": ep.sticks},
            "path": {"fields": ["t_s", "north_m", "east_m", "down_m"], "rate_hz": PATH_HZ,
                     "samples": ep.path},
        }
        atomic_write_text(ep.summary, json.dumps(summary, indent=1))
        write_scoreboard(self.folder, self.config.pilot, self.config.scenario)
        self.last_summary = {k: v for k, v in summary.items() if k not in ("sticks", "path")}
        self.phase = "ended"  # after the files: a reader that sees "ended" finds them

    def _frame(self, bridge: Bridge) -> None:
        ss = bridge.scenario_sim
        assert ss is not None
        rgb = ss.render(rgb=True, camera=self._camera).rgb
        assert rgb is not None
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
        if not ok:
            return
        self.frames_rendered += 1
        self.traffic_snapshot = [
            (v.sysid, tuple(v.airframe.read_position_velocity()[:3]),
             tuple(v.airframe.read_position_velocity()[3:]))  # type: ignore[misc]
            for v in ss.vehicles if v is not ss.learner]
        frame = VideoFrame(self.frames_rendered, ss.time_s, time.monotonic(), rgb, buf.tobytes())
        if self.on_frame is not None:
            self.on_frame(frame)
        for sink in self.frame_sinks:
            sink(frame)

    def _update_hud(self, bridge: Bridge) -> None:
        ss = bridge.scenario_sim
        assert ss is not None
        hud: dict[str, Any] = {"phase": self.phase, "episode_clock_s": round(ss.time_s, 2),
                               "time_limit_s": self.time_limit_s, "mode_wanted": self.mode,
                               "countdown_s": round(self.countdown_left_s, 1)
                               if self.phase == "countdown" else None,
                               "episode": self.episode.number if self.episode else None}
        if ss.target is not None:
            # The thesis' "external means": where the target is, relative to the nose.
            n, e, d = ss.learner.airframe.read_position_velocity()[:3]
            tn, te, td = ss.target.airframe.read_position_velocity()[:3]
            yaw = ss.learner.airframe.read_euler()[2]
            dn, de, dd = tn - n, te - e, td - d
            horiz = math.hypot(dn, de)
            hud["target_distance_m"] = round(math.sqrt(horiz * horiz + dd * dd), 2)
            hud["target_bearing_deg"] = round(math.degrees(wrap_pi(math.atan2(de, dn) - yaw)), 1)
            hud["target_elevation_deg"] = round(math.degrees(math.atan2(-dd, horiz)), 1)
        if self.last_summary is not None:
            hud["last"] = {k: self.last_summary[k] for k in
                           ("episode", "outcome", "category", "time_to_catch_s")}
        self._hud = hud


def write_scoreboard(folder: Path, pilot: str, scenario: str) -> dict[str, Any]:
    """``scoreboard.json``: the best SCOREBOARD_SIZE catches of the folder's episodes."""
    episodes = []
    for p in sorted(folder.glob("episode-*.json")):
        try:
            s = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if s.get("outcome") is not None:
            episodes.append(s)
    caught = [s for s in episodes if s["outcome"] == "caught" and s["time_to_catch_s"] is not None]
    caught.sort(key=lambda s: (s["time_to_catch_s"], s["episode"]))
    board = {
        "pilot": pilot,
        "scenario": scenario,
        "episodes": len(episodes),
        "caught": len(caught),
        "best": [{"episode": s["episode"], "time_to_catch_s": s["time_to_catch_s"],
                  "mode": s["mode"], "seed": s["seed"], "tlog": s["tlog"]}
                 for s in caught[:SCOREBOARD_SIZE]],
    }
    atomic_write_text(folder / "scoreboard.json", json.dumps(board, indent=1))
    return board

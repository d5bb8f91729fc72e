"""The browser pilot station: an aiohttp server for the page, its WebSocket and the video.

``/`` is the station (first-person camera on a canvas, HUD, sticks from the Gamepad API or the
keyboard), ``/calibrate`` maps an RC transmitter's axes, ``/ws`` carries camera frames (binary:
the 24-byte header of ``pack_frame`` + one JPEG) and HUD updates (JSON) to the page, and the
page's sticks and buttons (JSON) back, ``/video.mjpg`` is the camera as MJPEG (no JavaScript
needed), ``/api/status`` the station's counters.

Security: it binds 127.0.0.1 unless told otherwise; any other host needs the token printed in
the URL (query ``token`` or the cookie the first page load sets). Requests naming another Host
(DNS rebinding) or coming from another Origin are refused; every malformed, oversized,
out-of-range or misplaced message from a page is dropped and counted in ``rejected``, never
acted on. Static files come only from the package's ``static`` folder, by name.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import math
import secrets
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from aiohttp import WSMsgType, web

from autopilot_emulator.commander import hover_throttle_stick
from autopilot_emulator.params import Parameters
from scenarios.pilot_station.episodes import MODES, EpisodeRunner, StationConfig, VideoFrame
from scenarios.pilot_station.link import StationLink
from sim_bridge.scenario import Scenario

FRAME_MAGIC = b"CDV1"
FRAME_HEADER = struct.Struct("<4sIdHHI")
"""magic, frame sequence number, simulated time (s), width, height, JPEG length (bytes)."""
MAX_TEXT_BYTES = 1024
"""A page message longer than this is dropped (the longest valid one is ~80 bytes)."""
MAX_WS_MESSAGE_BYTES = 64 * 1024
"""aiohttp closes a WebSocket on a message beyond this."""
STICK_RATE_HZ = 66.0
STICK_BURST = 3.0
"""Sticks are forwarded within a token bucket: STICK_RATE_HZ on average, STICK_BURST at once
(the page sends at most 50 Hz with a burst of 2; the bucket's margin lets messages that the
network or a busy event loop bunched together through instead of dropping the newest)."""
STICKS_FRESH_S = 0.5
"""A pilot whose sticks are older than this is not flying (COM_RC_LOSS_T)."""
HUD_HZ = 10.0
TOKEN_COOKIE = "counterdrone_station"
LOOPBACK = ("127.0.0.1", "localhost", "::1")
STATIC_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}


def pack_frame(frame: VideoFrame) -> bytes:
    h, w = frame.rgb.shape[:2]
    return FRAME_HEADER.pack(FRAME_MAGIC, frame.seq, frame.sim_time_s, w, h,
                             len(frame.jpeg)) + frame.jpeg


def hover_sticks() -> dict[str, float]:
    """Throttle stick (0..1) that hovers in each mode, for the page's keyboard start value."""
    p = Parameters()
    return {name: round(hover_throttle_stick(state, p), 3) for name, state in MODES.items()}


@dataclass
class _Client:
    ws: web.WebSocketResponse
    frame: bytes | None = None
    texts: deque[str] = field(default_factory=lambda: deque(maxlen=16))
    wake: asyncio.Event = field(default_factory=asyncio.Event)


class PilotStation:
    """The station: its MAVLink link, the episode runner and the web server."""

    def __init__(self, config: StationConfig, resolver: Callable[[str], Scenario],
                 host: str = "127.0.0.1", port: int = 8765, token: str | None = None) -> None:
        self.config = config
        self.host = host
        self.port = port
        loopback = host in LOOPBACK
        self.token = token if token is not None else (None if loopback else
                                                      secrets.token_urlsafe(18))
        if not loopback and not self.token:
            raise ValueError(f"--host {host}: a station open beyond this machine needs a token")
        self.link = StationLink()
        self.runner = EpisodeRunner(config, self.link, resolver, on_frame=self._frame_from_sim)
        self.rejected: Counter[str] = Counter()
        """Page messages and requests refused, by cause."""
        self.frame_latency_ms: deque[float] = deque(maxlen=2000)
        """Frame rendered (and encoded) to frame drawn in the page, per frame drawn."""
        self.sticks_forwarded = 0
        self.rate_limited = 0
        self._clients: list[_Client] = []
        self._pilot: _Client | None = None
        self._last_sticks = -math.inf
        self._stick_tokens = STICK_BURST
        self._tokens_at = -math.inf
        self._sent_at: dict[int, float] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner_web: web.AppRunner | None = None
        self._mjpeg = asyncio.Condition()
        self._last_jpeg: bytes | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._static = self._load_static()
        self.recent_frames: deque[VideoFrame] = deque(maxlen=64)
        """The last frames sent (tests compare the page's canvas with them)."""
        self._thread: threading.Thread | None = None
        self._video: Any = None
        self._payload: Any = None

    # -- life cycle ------------------------------------------------------------------------------
    @staticmethod
    def _load_static() -> dict[str, tuple[bytes, str]]:
        files: dict[str, tuple[bytes, str]] = {}
        root = resources.files("scenarios.pilot_station") / "static"
        for entry in root.iterdir():
            suffix = "." + entry.name.rsplit(".", 1)[-1]
            if entry.is_file() and suffix in STATIC_TYPES:
                files[entry.name] = (entry.read_bytes(), STATIC_TYPES[suffix])
        return files

    def add_video(self, url: str) -> str:
        """Also send the camera as H.264 RTP to ``udp://HOST:PORT`` with a MAVLink camera
        component (and ADSB_VEHICLE traffic) towards the ground stations of ``urls``; needs
        the ``video`` extra. Call before ``start``. Returns a line saying so."""
        from sim_bridge.qgc_video import PayloadNode, RtpH264Stream, parse_udp_url

        host, port = parse_udp_url(url)
        w, h = self.runner.camera_size
        stream = RtpH264Stream(url, w, h, self.config.fps)
        gcs = []
        for u in self.config.urls:
            kind, _, address = u.partition(":")
            if kind == "udpout":
                ghost, _, gport = address.rpartition(":")
                gcs.append((ghost, int(gport)))
        payload = PayloadNode(gcs, port, w, h, self.config.fps)
        payload.drones = lambda: list(self.runner.traffic_snapshot)
        self._video, self._payload = stream, payload
        self.runner.frame_sinks.append(lambda f: stream.send(f.rgb))
        return (f"video: H.264 RTP to udp {host}:{port} ({w}x{h} at {self.config.fps:g} fps); "
                f"camera component 1/100 and ADS-B traffic towards "
                f"{', '.join(f'{a}:{b}' for a, b in gcs) or 'nobody'}")

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        tail = f"/?token={self.token}" if self.token else "/"
        return f"http://{host}:{self.port}{tail}"

    def allowed_hosts(self) -> set[str] | None:
        """Host headers accepted (None: any, for a wildcard bind behind the token)."""
        if self.host in ("0.0.0.0", "::"):
            return None
        names = {self.host, *LOOPBACK} if self.host in LOOPBACK else {self.host}
        return {f"{n}:{self.port}" if ":" not in n else f"[{n}]:{self.port}" for n in names}

    async def start(self) -> str:
        """Open the MAVLink link, start the simulation and serve; returns the URL."""
        self._loop = asyncio.get_running_loop()
        self.link.open()
        if self._payload is not None:
            self._payload.open()
        self.runner.start()
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._page("index.html"))
        app.router.add_get("/calibrate", self._page("calibrate.html"))
        app.router.add_get("/static/{name}", self._static_file)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/video.mjpg", self._mjpeg_stream)
        app.router.add_get("/api/status", self._status)
        self._runner_web = web.AppRunner(app, access_log=None)
        await self._runner_web.setup()
        site = web.TCPSite(self._runner_web, self.host, self.port)
        await site.start()
        if self.port == 0:
            server = site._server
            assert server is not None
            self.port = int(server.sockets[0].getsockname()[1])  # type: ignore[attr-defined]
        self._tasks.append(asyncio.create_task(self._hud_loop()))
        return self.url

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for c in list(self._clients):
            await c.ws.close()
        if self._runner_web is not None:
            await self._runner_web.cleanup()
        await asyncio.get_running_loop().run_in_executor(None, self.runner.close)
        self.link.close()
        if self._payload is not None:
            self._payload.close()
        if self._video is not None:
            self._video.close()

    def start_in_thread(self, timeout_s: float = 30.0) -> str:
        """Run the station's event loop in a thread of its own (tests, benchmarks)."""
        started: dict[str, Any] = {}
        ready = threading.Event()
        self._stop_event = threading.Event()

        def main() -> None:
            async def run() -> None:
                try:
                    started["url"] = await self.start()
                except BaseException as exc:  # noqa: BLE001 - handed to the caller
                    started["error"] = exc
                    ready.set()
                    return
                ready.set()
                while not self._stop_event.is_set():
                    await asyncio.sleep(0.05)
                await self.stop()

            asyncio.run(run())

        self._thread = threading.Thread(target=main, daemon=True, name="station-web")
        self._thread.start()
        if not ready.wait(timeout_s):
            raise TimeoutError("pilot station did not start")
        if "error" in started:
            raise started["error"]
        return str(started["url"])

    def stop_thread(self) -> None:
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout=15.0)

    # -- security --------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request,
                     handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
                     ) -> web.StreamResponse:
        host = request.headers.get("Host", "")
        allowed = self.allowed_hosts()
        if allowed is not None and host not in allowed:
            self.rejected["bad_host"] += 1
            return web.Response(status=403, text="forbidden: unknown Host")
        from_query = False
        if self.token:
            got = request.query.get("token")
            from_query = got is not None
            if got is None:
                got = request.cookies.get(TOKEN_COOKIE, "")
            if not hmac.compare_digest(got.encode(), self.token.encode()):
                self.rejected["bad_token"] += 1
                return web.Response(status=403, text="forbidden: token missing or wrong")
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"http://{host}":
            self.rejected["bad_origin"] += 1
            return web.Response(status=403, text="forbidden: cross-origin request")
        if request.path == "/ws" and origin is None:
            self.rejected["bad_origin"] += 1
            return web.Response(status=403, text="forbidden: WebSocket without Origin")
        resp = await handler(request)
        if self.token and from_query and isinstance(resp, web.Response):
            resp.set_cookie(TOKEN_COOKIE, self.token, httponly=True, samesite="Strict")
        if isinstance(resp, web.Response):
            resp.headers["Cache-Control"] = "no-store"
            resp.headers["X-Frame-Options"] = "DENY"
            resp.headers["Content-Security-Policy"] = (
                "default-src 'self'; img-src 'self' blob: data:; "
                f"connect-src 'self' ws://{host}; frame-ancestors 'none'")
        return resp

    # -- pages -------------------------------------------------------------------------------------
    def _page(self, name: str) -> Callable[[web.Request], Awaitable[web.Response]]:
        async def handler(request: web.Request) -> web.Response:
            body, ctype = self._static[name]
            return web.Response(body=body, content_type=ctype, charset="utf-8")
        return handler

    async def _static_file(self, request: web.Request) -> web.Response:
        item = self._static.get(request.match_info["name"])
        if item is None:
            raise web.HTTPNotFound()
        return web.Response(body=item[0], content_type=item[1], charset="utf-8")

    async def _status(self, request: web.Request) -> web.Response:
        return web.json_response(self.status())

    def status(self) -> dict[str, Any]:
        lat = sorted(self.frame_latency_ms)
        return {
            "scenario": self.config.scenario, "pilot": self.config.pilot,
            "phase": self.runner.phase, "mode": self.runner.mode,
            "rejected": dict(self.rejected), "rejected_total": sum(self.rejected.values()),
            "sticks_forwarded": self.sticks_forwarded, "rate_limited": self.rate_limited,
            "manual_control_sent": self.link.manual_sent,
            "pilot_connected": self._pilot is not None, "clients": len(self._clients),
            "frames_rendered": self.runner.frames_rendered,
            "frames_drawn": len(lat),
            "frame_latency_ms_median": lat[len(lat) // 2] if lat else None,
            "last_episode": self.runner.last_summary,
        }

    # -- frames from the simulation thread ----------------------------------------------------
    def _frame_from_sim(self, frame: VideoFrame) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closing under us
                loop.call_soon_threadsafe(self._broadcast, frame)

    def _broadcast(self, frame: VideoFrame) -> None:
        data = pack_frame(frame)
        self._sent_at[frame.seq] = frame.rendered_s
        if len(self._sent_at) > 256:
            for k in sorted(self._sent_at)[:128]:
                del self._sent_at[k]
        for c in self._clients:
            c.frame = data  # the newest frame wins: a slow page skips, never queues
            c.wake.set()
        self._last_jpeg = frame.jpeg
        self.recent_frames.append(frame)
        asyncio.ensure_future(self._notify_mjpeg())

    async def _notify_mjpeg(self) -> None:
        async with self._mjpeg:
            self._mjpeg.notify_all()

    async def _mjpeg_stream(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={
            "Content-Type": "multipart/x-mixed-replace; boundary=frame",
            "Cache-Control": "no-store"})
        await resp.prepare(request)
        try:
            while True:
                async with self._mjpeg:
                    await self._mjpeg.wait()
                jpeg = self._last_jpeg
                if jpeg is None:
                    continue
                await resp.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                 + str(len(jpeg)).encode() + b"\r\n\r\n" + jpeg + b"\r\n")
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        return resp

    # -- the WebSocket ---------------------------------------------------------------------------
    async def _websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(max_msg_size=MAX_WS_MESSAGE_BYTES, compress=False)
        await ws.prepare(request)
        client = _Client(ws)
        self._clients.append(client)
        role = "pilot" if self._pilot is None else "viewer"
        if role == "pilot":
            self._pilot = client
        client.texts.append(json.dumps({
            "t": "hello", "role": role, "pilot": self.config.pilot,
            "scenario": self.config.scenario, "mode": self.runner.mode, "modes": list(MODES),
            "hover_throttle": hover_sticks(), "fps": self.config.fps}))
        client.wake.set()
        sender = asyncio.create_task(self._sender(client))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self.handle_message(client, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    self.rejected["binary"] += 1
                elif msg.type == WSMsgType.ERROR:
                    self.rejected["ws_error"] += 1
                    break
        finally:
            sender.cancel()
            self._clients.remove(client)
            if self._pilot is client:
                self._pilot = None  # the sticks stop: the autopilot's RC-loss failsafe acts
        return ws

    async def _sender(self, client: _Client) -> None:
        ws = client.ws
        try:
            while not ws.closed:
                await client.wake.wait()
                client.wake.clear()
                while client.texts:
                    await ws.send_str(client.texts.popleft())
                frame, client.frame = client.frame, None
                if frame is not None:
                    await ws.send_bytes(frame)
        except (ConnectionResetError, RuntimeError):
            pass

    def _reject(self, cause: str) -> None:
        self.rejected[cause] += 1

    def handle_message(self, client: _Client, data: str) -> None:
        """One JSON message from a page: acted on when valid, else dropped and counted."""
        if len(data) > MAX_TEXT_BYTES:
            return self._reject("oversized")
        try:
            obj = json.loads(data)
        except ValueError:
            return self._reject("malformed")
        if not isinstance(obj, dict) or not isinstance(obj.get("t"), str):
            return self._reject("malformed")
        kind = obj["t"]
        if kind == "drawn":
            seq = obj.get("seq")
            if type(seq) is not int:
                return self._reject("malformed")
            sent = self._sent_at.pop(seq, None)
            if sent is not None:
                self.frame_latency_ms.append((time.monotonic() - sent) * 1e3)
            return None
        if kind not in ("sticks", "start", "mode", "arm", "disarm"):
            return self._reject("unknown_type")
        if client is not self._pilot:
            return self._reject("not_pilot")
        if kind == "sticks":
            vals = [obj.get(k) for k in ("x", "y", "z", "r")]
            if any(type(v) is not int for v in vals):
                return self._reject("malformed")
            x, y, z, r = (int(v) for v in vals)  # type: ignore[arg-type]
            if not (-1000 <= x <= 1000 and -1000 <= y <= 1000 and 0 <= z <= 1000
                    and -1000 <= r <= 1000):
                return self._reject("out_of_range")
            now = time.monotonic()
            self._stick_tokens = min(STICK_BURST, self._stick_tokens
                                     + (now - self._tokens_at) * STICK_RATE_HZ)
            self._tokens_at = now
            if self._stick_tokens < 1.0:
                self.rate_limited += 1
                return None
            self._stick_tokens -= 1.0
            self._last_sticks = now
            self.sticks_forwarded += 1
            self.link.send_manual(x, y, z, r)
            return None
        if kind == "mode":
            mode = obj.get("mode")
            if not isinstance(mode, str) or mode not in MODES:
                return self._reject("out_of_range")
            self.runner.set_mode(mode)
            return None
        if kind == "start":
            if time.monotonic() - self._last_sticks > STICKS_FRESH_S:
                client.texts.append(json.dumps({
                    "t": "notice", "text": "no sticks yet: move a stick or press a key, then "
                                           "start"}))
                client.wake.set()
                return None
            self.runner.request_start()
            return None
        self.link.arm(kind == "arm")
        return None

    async def _hud_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0 / HUD_HZ)
            t = self.link.telemetry
            hud = {"t": "hud", "mode": t.mode, "armed": t.armed,
                   "alt_m": round(t.rel_alt_m, 2), "alt_amsl_m": round(t.alt_m, 1),
                   "speed_m_s": round(t.groundspeed_m_s, 2), "climb_m_s": round(t.climb_m_s, 2),
                   "vel_ned_m_s": [round(v, 2) for v in t.vel_ned_m_s],
                   "heading_deg": t.heading_deg,
                   "battery_pct": t.battery_pct, "failsafe": t.failsafe_text,
                   "link_ok": t.last_heartbeat_s > 0
                   and time.monotonic() - t.last_heartbeat_s < 3.0,
                   "pilot_connected": self._pilot is not None,
                   "rejected_total": sum(self.rejected.values()),
                   "statustext": list(t.statustext)[-3:], **self.runner.hud()}
            text = json.dumps(hud)
            for c in self._clients:
                c.texts.append(text)
                c.wake.set()


def run_station(config: StationConfig, resolver: Callable[[str], Scenario],
                host: str = "127.0.0.1", port: int = 8765, open_browser: bool = False,
                video_url: str | None = None) -> int:
    """``counterdrone pilot``: serve until Ctrl-C."""
    station = PilotStation(config, resolver, host, port)
    extra_lines: list[str] = []
    if video_url is not None:
        extra_lines.append(station.add_video(video_url))

    async def main() -> None:
        url = await station.start()
        print(f"counterdrone pilot: scenario {config.scenario}, pilot {config.pilot}, mode "
              f"{config.mode}")
        print(f"  pilot station: {url}")
        print(f"  MAVLink: the vehicle (sysid 1) sends to {', '.join(config.urls) or 'nobody'}"
              f" and to the station (sysid 255) on udp {station.link.port}")
        for line in extra_lines or []:
            print(f"  {line}")
        print(f"  episodes: {station.runner.folder}/", flush=True)
        if open_browser:
            import webbrowser
            webbrowser.open(url)
        try:
            while True:
                await asyncio.sleep(3600)
        finally:
            await station.stop()

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(main())
    print(json.dumps(station.status()), flush=True)
    return 0

"""Latency of the pilot station (a benchmark, not a test: ``counterdrone bench --station``).

A real Chromium (Debian's, through Playwright) flies the station with a stubbed standard
gamepad on this machine's loopback:

- stick to endpoint: the stub's pitch axis changes in the page (the page's clock,
  ``performance.timeOrigin + performance.now()``, read as it sets the axis; the system clock
  on both sides) until the vehicle's endpoint hands a MANUAL_CONTROL with the new value to
  the commander (the page's 5 ms stick poll and its send rule, the WebSocket, the station's
  MAVLink UDP link and the endpoint's 50 Hz poll, all included). ``stick_to_endpoint_cdp``
  is the same from just before Playwright asks the page to set the axis (the DevTools
  protocol's trip into the page included: the figure before 2026-12-16's change);
- frame rendered to frame drawn: from the end of the render and JPEG encoding in the
  simulation thread to the page's report that the frame is on the canvas (the report's own
  trip back over the WebSocket included).

Median and 95th percentile of each, in milliseconds; goal p95 <= 50 ms each.
"""

from __future__ import annotations

import random
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from autopilot_emulator.messages import ManualControl, Result
from scenarios.pilot_station.episodes import StationConfig
from scenarios.pilot_station.server import PilotStation
from scenarios.presets import resolve

STUB_GAMEPAD = """
window.__pad = {id: "bench standard gamepad", index: 0, connected: true, mapping: "standard",
  axes: [0, 0, 0, 0], timestamp: 0,
  buttons: Array.from({length: 17}, () => ({pressed: false, touched: false, value: 0}))};
Object.defineProperty(Navigator.prototype, "getGamepads",
  {value: function () { return [window.__pad, null, null, null]; }, configurable: true});
"""


SET_PITCH = """v => { window.__pad.axes[3] = v;
  return performance.timeOrigin + performance.now(); }"""
"""Set the stub's pitch axis; the page's clock (epoch ms) as it did."""


def _stats(ms: list[float]) -> dict[str, Any]:
    if not ms:
        return {"n": 0, "median_ms": None, "p95_ms": None}
    a = np.asarray(ms)
    return {"n": len(ms), "median_ms": round(float(np.median(a)), 2),
            "p95_ms": round(float(np.percentile(a, 95)), 2),
            "max_ms": round(float(a.max()), 2)}


def bench_station(changes: int = 100, scenario: str = "thesis/ch7-3d-stationary",
                  chromium: str | None = None, seed: int = 0) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    exe = chromium or shutil.which("chromium") or shutil.which("chromium-headless-shell")
    if exe is None:
        raise RuntimeError("no chromium on PATH (apt-get install chromium)")
    rng = random.Random(seed)
    out_dir = Path(tempfile.mkdtemp(prefix="pilot_bench_"))
    st = PilotStation(StationConfig(scenario=scenario, out_dir=out_dir, urls=(),
                                    mode="altctl"), resolve, port=0)
    st.start_in_thread()
    seen: list[tuple[float, float, int]] = []
    try:
        bridge = st.runner.bridge
        assert bridge is not None and bridge.loop is not None
        cmd = bridge.loop.endpoint(1).commander
        original = cmd.set_manual_control

        def hooked(mc: ManualControl, now: float) -> Result:
            seen.append((time.perf_counter(), time.time(), mc.x))
            return original(mc, now)

        cmd.set_manual_control = hooked  # type: ignore[method-assign]
        stick_ms: list[float] = []
        cdp_ms: list[float] = []
        clock_misses = 0
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
            page = browser.new_page()
            page.add_init_script(STUB_GAMEPAD)
            page.goto(st.url)
            end = time.monotonic() + 30.0  # polled from here: the page's CSP forbids eval
            while not page.evaluate("window.station && window.station.framesDrawn > 10"):
                if time.monotonic() > end:
                    raise TimeoutError("the station page drew no frames")
                time.sleep(0.05)
            st.frame_latency_ms.clear()
            value = 0
            for _ in range(changes):
                value = 300 if value != 300 else -300
                time.sleep(rng.uniform(0.05, 0.12))  # out of step with the page's timer
                n0 = len(seen)
                t0, w0 = time.perf_counter(), time.time()
                # Right stick up = -1 = pitch forward: axis 3 = -value / 1000.
                set_ms = page.evaluate(SET_PITCH, -value / 1000.0)
                clock_misses += not w0 * 1e3 - 1.0 <= set_ms <= time.time() * 1e3 + 1.0
                end = t0 + 2.0
                while time.perf_counter() < end:
                    hit = next(((t, w) for t, w, x in seen[n0:] if x == value), None)
                    if hit is not None:
                        cdp_ms.append((hit[0] - t0) * 1e3)
                        stick_ms.append(hit[1] * 1e3 - set_ms)
                        break
                    time.sleep(0.0005)
            frames_drawn = page.evaluate("window.station.framesDrawn")
            browser.close()
        frame_ms = list(st.frame_latency_ms)
        status = st.status()
    finally:
        st.stop_thread()
        shutil.rmtree(out_dir, ignore_errors=True)
    return {"station": {
        "scenario": scenario, "browser": Path(exe).name, "changes": changes,
        "stick_to_endpoint": _stats(stick_ms),
        "stick_to_endpoint_cdp": _stats(cdp_ms),
        "page_clock_outside_the_call": clock_misses,
        "frame_rendered_to_drawn": _stats(frame_ms),
        "frames_rendered": status["frames_rendered"], "frames_drawn": frames_drawn,
        "fps": st.config.fps, "rejected_total": status["rejected_total"],
    }}

// The pilot station page: camera frames from the WebSocket onto the canvas, the HUD, and the
// sticks while a gamepad or the keyboard is active (as QGroundControl sends its joystick):
// unchanged every 25 ms (40 Hz), a change at the next 5 ms poll, within a token bucket of 50
// messages a second and a burst of 2 (so a change right after a keep-alive does not wait for
// a gap, and a moving stick streams at 50 Hz). Closing the page stops the sticks: the
// autopilot's RC-loss failsafe takes over.
"use strict";

const STICK_PERIOD_MS = 25;
const STICK_RATE_HZ = 50;
const STICK_BURST = 2;
const POLL_MS = 5;
const HEADER_BYTES = 24;  // "CDV1", seq u32, sim time f64, width u16, height u16, length u32

const station = {
  ws: null, role: null, lastSeq: 0, framesDrawn: 0, sticksSent: 0, source: "none",
  hello: null, hud: null, lastSticks: null,
};
window.station = station;

const canvas = document.getElementById("camera");
const ctx = canvas.getContext("2d");
const keyboard = new Keyboard(window);
const $ = (id) => document.getElementById(id);

function wsUrl() {
  const token = new URLSearchParams(location.search).get("token");
  return `ws://${location.host}/ws` + (token ? `?token=${encodeURIComponent(token)}` : "");
}

function send(obj) {
  if (station.ws && station.ws.readyState === WebSocket.OPEN) {
    station.ws.send(JSON.stringify(obj));
    return true;
  }
  return false;
}

async function drawFrame(buf) {
  if (buf.byteLength < HEADER_BYTES) return;
  const view = new DataView(buf);
  const magic = String.fromCharCode(view.getUint8(0), view.getUint8(1), view.getUint8(2),
                                    view.getUint8(3));
  if (magic !== "CDV1") return;
  const seq = view.getUint32(4, true);
  const w = view.getUint16(16, true), h = view.getUint16(18, true);
  const len = view.getUint32(20, true);
  const bitmap = await createImageBitmap(new Blob([buf.slice(HEADER_BYTES, HEADER_BYTES + len)],
                                                  {type: "image/jpeg"}));
  if (seq <= station.lastSeq) { bitmap.close(); return; }  // a newer one is on the canvas
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  ctx.drawImage(bitmap, 0, 0);
  bitmap.close();
  station.lastSeq = seq;
  station.framesDrawn += 1;
  send({t: "drawn", seq: seq});
}

function fmt(v, digits) {
  return typeof v === "number" ? v.toFixed(digits) : "-";
}

function showHud(h) {
  station.hud = h;
  $("hud-mode").textContent = h.mode;
  $("hud-armed").textContent = h.armed ? "ARMED" : "DISARMED";
  $("hud-phase").textContent = h.phase + (h.episode ? ` #${h.episode}` : "");
  $("hud-clock").textContent = h.phase === "ready" ? "press Start" :
    `${fmt(h.episode_clock_s, 1)} / ${fmt(h.time_limit_s, 0)} s`;
  $("hud-alt").textContent = fmt(h.alt_m, 1);
  $("hud-speed").textContent = fmt(h.speed_m_s, 1);
  $("hud-battery").textContent = h.battery_pct >= 0 ? `${h.battery_pct}%` : "-";
  $("hud-distance").textContent = fmt(h.target_distance_m, 1);
  $("hud-bearing").textContent = fmt(h.target_bearing_deg, 0);
  $("hud-elevation").textContent = fmt(h.target_elevation_deg, 0);
  $("hud-countdown").textContent = h.phase === "countdown" ? Math.ceil(h.countdown_s) : "";
  $("hud-failsafe").textContent = h.link_ok ? (h.failsafe || "") : "NO TELEMETRY";
  if (h.last) {
    const t = h.last.time_to_catch_s;
    $("last").textContent = `episode ${h.last.episode}: ${h.last.outcome}` +
      (t !== null ? ` in ${t.toFixed(2)} s` : (h.last.category ? ` (${h.last.category})` : ""));
  }
}

function onText(data) {
  let m;
  try { m = JSON.parse(data); } catch (e) { return; }
  if (m.t === "hud") showHud(m);
  else if (m.t === "hello") {
    station.hello = m;
    station.role = m.role;
    const sel = $("mode");
    sel.innerHTML = "";
    for (const mode of m.modes) {
      const o = document.createElement("option");
      o.value = mode; o.textContent = mode.toUpperCase(); o.selected = mode === m.mode;
      sel.appendChild(o);
    }
    keyboard.setHover(m.hover_throttle[m.mode]);
    if (m.role !== "pilot") $("hud-notice").textContent = "viewer: another page is flying";
  } else if (m.t === "notice") {
    $("hud-notice").textContent = m.text;
    setTimeout(() => { $("hud-notice").textContent = ""; }, 4000);
  }
}

function connect() {
  const ws = new WebSocket(wsUrl());
  ws.binaryType = "arraybuffer";
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onText(ev.data);
    else drawFrame(ev.data);
  };
  ws.onclose = () => { $("hud-failsafe").textContent = "station connection lost"; };
  station.ws = ws;
}

let startHeld = false;
let lastSentAt = -1e9;
let tokens = STICK_BURST;
let refilledAt = performance.now();
function tick() {
  const pad = firstPad();
  let s = null;
  if (pad) {
    s = padSticks(pad);
    station.source = `gamepad "${pad.id}" (${pad.mapping === "standard" ? "standard, Mode 2" :
      "RC calibration"})`;
    const start = pad.buttons && pad.buttons[9] && pad.buttons[9].pressed;
    if (start && !startHeld) send({t: "start"});
    startHeld = !!start;
  } else if (keyboard.active) {
    s = keyboard.sticks();
    station.source = "keyboard";
  }
  if (!s) return;
  const now = performance.now();
  const last = station.lastSticks;
  const changed = !last || last.x !== s.x || last.y !== s.y || last.z !== s.z || last.r !== s.r;
  tokens = Math.min(STICK_BURST, tokens + (now - refilledAt) * STICK_RATE_HZ / 1000);
  refilledAt = now;
  if (!(changed || now - lastSentAt >= STICK_PERIOD_MS) || tokens < 1) return;
  if (send({t: "sticks", x: s.x, y: s.y, z: s.z, r: s.r})) {
    tokens -= 1;
    lastSentAt = now;
    station.sticksSent += 1;
    station.lastSticks = s;
    $("sticks-source").textContent = `sticks: ${station.source}`;
    $("sticks-values").textContent = `x ${s.x} y ${s.y} z ${s.z} r ${s.r}`;
  }
}

$("start").onclick = () => send({t: "start"});
$("arm").onclick = () => send({t: "arm"});
$("disarm").onclick = () => send({t: "disarm"});
$("mode").onchange = (e) => {
  send({t: "mode", mode: e.target.value});
  if (station.hello) keyboard.setHover(station.hello.hover_throttle[e.target.value]);
};
window.addEventListener("keydown", (e) => { if (e.key === "Enter") send({t: "start"}); });
window.addEventListener("gamepadconnected", () => { $("sticks-source").textContent = "gamepad"; });
window.addEventListener("pagehide", () => { if (station.ws) station.ws.close(); });

connect();
setInterval(tick, POLL_MS);
document.body.focus();

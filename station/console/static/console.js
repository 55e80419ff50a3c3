// The operator's console page: one WebSocket to the station, plain JS, no build step.
//
// Driving: while a key, the touch pad or the gamepad (with its deadman button
// held) asks for motion, a drive message goes out every 1/SEND_HZ s; when it
// stops asking, one stop goes out and the page goes quiet. A page that is
// closed, hidden or asleep therefore stops sending, and the station (after
// 150 ms) and the robot's 0.5 s deadman stop the robot.
"use strict";

const $ = (id) => document.getElementById(id);
const LINEAR = 0.25; // m/s at 100 % (as station drive)
const ANGULAR = 1.0; // rad/s at 100 %
const DEADZONE = 0.12; // of a stick's travel
const DEADMAN_BUTTON = 4; // LB on the standard gamepad mapping
const TRAIL_MAX = 900; // points (90 s at 10 Hz)
const RELEASE_HOLD_MS = 1000; // the e-stop release must be held this long
const POSE_STALE_S = 1.0;

const state = {
  ws: null, page: null, hello: null, telemetry: null, driver: null, askedBy: null,
  pages: [], sendHz: 20, trail: [], scan: null, map: null, mapImg: null, keys: new Set(),
  touch: null, sending: false, estop: false, lastPose: null, poseHist: [],
  poseUpdates: 0, lastTelemetrySeq: -1, telemetryAt: 0, warnings: [],
};

// ---------------------------------------------------------------- link

function connect() {
  const q = new URLSearchParams(location.search);
  const token = q.get("token") || "";
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/ws?token=${encodeURIComponent(token)}`);
  state.ws = ws;
  document.body.dataset.ws = "connecting";
  ws.onopen = () => { document.body.dataset.ws = "open"; };
  ws.onclose = () => {
    document.body.dataset.ws = "closed";
    state.driver = null;
    showSeat();
    setPill($("link"), "station link lost: reconnecting", "bad");
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
}

function send(msg) {
  if (state.ws && state.ws.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify(msg));
}

function onMessage(m) {
  if (m.type === "telemetry" || m.type === "scan" || m.type === "hello") changed();
  switch (m.type) {
    case "hello": state.hello = m; state.page = m.page; state.sendHz = m.send_hz; setupHello(); break;
    case "seat": state.driver = m.driver; state.askedBy = m.asked_by; state.pages = m.pages; showSeat(); break;
    case "telemetry": onTelemetry(m.t); break;
    case "preview": onPreview(m); break;
    case "preview_off": $("no-preview").textContent = m.why; break;
    case "scan": state.scan = m; break;
    case "map": onMap(m); break;
    case "sessions": showSessions(m.result); break;
    case "session_start": note(`recording session ${m.result.id}`); send({ type: "sessions" }); break;
    case "session_stop": note(`stopped session ${m.result.id} (${m.result.records} records)`); break;
    case "pattern": onPattern(m); break;
    case "pull": onPull(m); break;
    case "refused":
      if (m.why === "estopped") note("the robot is e-stopped: release it to drive", "error");
      else if (m.what !== "drive" && m.what !== "stop") note(`${m.what}: only the driver may do that`, "error");
      break;
    case "estop": case "release": break;
    case "note": note(m.text, m.level); break;
  }
}

function note(text, level = "") {
  const d = document.createElement("div");
  d.textContent = text;
  d.className = level;
  $("notes").appendChild(d);
  setTimeout(() => d.remove(), 5000);
}

// DOM writes only when the value changes: each write makes the browser restyle the page,
// and at 10-20 updates a second that was most of the page's CPU
function setText(el, text) { if (el.textContent !== text) el.textContent = text; }
function setData(el, key, value) { if (el.dataset[key] !== value) el.dataset[key] = value; }
function setClass(el, cls) { if (el.className !== cls) el.className = cls; }
function setPill(el, text, cls) { setText(el, text); setClass(el, "pill " + (cls || "")); }

// ---------------------------------------------------------------- seat

function isDriver() { return state.page !== null && state.driver === state.page; }

function showSeat() {
  const me = isDriver();
  document.body.dataset.seat = me ? "driver" : "watcher";
  if (me) setPill($("seat"), `you drive (${state.page})`, "ok");
  else if (state.driver) setPill($("seat"), `${state.driver} drives: you watch`, "warn");
  else setPill($("seat"), "nobody drives", "");
  $("take").hidden = me;
  $("take").textContent = state.driver && !me ? "Ask to drive" : "Take control";
  $("handover").hidden = !me;
  const asked = $("asked");
  if (me && state.askedBy) {
    asked.hidden = false;
    asked.textContent = `${state.askedBy} asks to drive`;
    $("handover").textContent = `Hand over to ${state.askedBy}`;
  } else {
    asked.hidden = true;
    $("handover").textContent = "Hand over";
  }
  for (const id of ["start", "stop-session", "run", "release"]) $(id).disabled = !me;
}

$("take").onclick = () => send({ type: "take" });
$("handover").onclick = () => { stopInputs(); send({ type: "hand_over", to: state.askedBy }); };

// ---------------------------------------------------------------- telemetry

function fmt(v, d = 2) {
  if (v === null || v === undefined) return "–";
  const t = Math.abs(v).toFixed(d);
  return Number(t) === 0 ? t : (v > 0 ? "+" : "−") + t;
}

function onTelemetry(t) {
  state.telemetry = t;
  state.telemetryAt = performance.now();
  state.estop = t.drive.estop;
  state.warnings = t.warnings;
  setData(document.body, "estop", String(t.drive.estop));
  if ($("estop-state").hidden !== !t.drive.estop) $("estop-state").hidden = !t.drive.estop;
  const d = t.drive;
  setText($("cmd-lin"), fmt(d.cmd_linear)); setText($("cmd-ang"), fmt(d.cmd_angular));
  setText($("app-lin"), fmt(d.linear)); setText($("app-ang"), fmt(d.angular));
  const flags = [];
  if (d.estop) flags.push(["E-STOP latched", "bad"]);
  if (d.deadman) flags.push(["deadman stopped it", "warn"]);
  if (d.last_command_age_s !== null) flags.push([`last command ${ago(d.last_command_age_s)}`, ""]);
  const key = JSON.stringify(flags);
  if ($("drive-flags").dataset.key === key) return afterDrive(t);
  $("drive-flags").dataset.key = key;
  $("drive-flags").innerHTML = "";
  for (const [text, cls] of flags) {
    const s = document.createElement("span"); s.className = "pill " + cls; s.textContent = text;
    $("drive-flags").appendChild(s);
  }
  afterDrive(t);
}

function ago(s) { return s < 1 ? "< 1 s ago" : s < 60 ? `${s.toFixed(0)} s ago` : `${(s / 60).toFixed(0)} min ago`; }

function afterDrive(t) {
  if (t.pose) onPose(t.pose, t.t_ns);
  if (poseAge() > POSE_STALE_S) { setText($("meas-lin"), "–"); setText($("meas-ang"), "–"); }
  showHealth(t);
  const s = t.session;
  setText($("rec"), s.state === "recording"
    ? `● recording ${s.id} · ${s.records} records · ${s.duration_s.toFixed(1)} s · ${s.late_ticks} late`
    : "idle");
  setClass($("rec"), s.state === "recording" ? "bad" : "muted");
  showWarnings(t);
  setPill($("link"), "robot link ok", "ok");
}

function onPose(p, nowNs) {
  const last = state.lastPose;
  if (last && last.t_ns === p.t_ns) return;
  state.lastPose = { ...p, telemetry_t_ns: nowNs };
  state.poseUpdates += 1;
  const tr = state.trail;
  const prev = tr[tr.length - 1];
  if (!prev || Math.hypot(prev[0] - p.x, prev[1] - p.y) > 0.005) tr.push([p.x, p.y]);
  if (tr.length > TRAIL_MAX) tr.splice(0, tr.length - TRAIL_MAX);
  // measured speed from the camera's poses over the last ~0.5 s
  const h = state.poseHist;
  h.push(p);
  while (h.length > 2 && (p.t_ns - h[0].t_ns) / 1e9 > 0.5) h.shift();
  if (h.length >= 2) {
    const a = h[0], dt = (p.t_ns - a.t_ns) / 1e9;
    if (dt > 0.05) {
      const dx = p.x - a.x, dy = p.y - a.y;
      const lin = (dx * Math.cos(a.theta) + dy * Math.sin(a.theta)) / dt;
      let dth = p.theta - a.theta;
      dth = Math.atan2(Math.sin(dth), Math.cos(dth));
      setText($("meas-lin"), fmt(lin)); setText($("meas-ang"), fmt(dth / dt));
    }
  }
}

function showHealth(t) {
  const rows = [["device", "health", "rate"]];
  for (const [name, s] of Object.entries(t.sensors)) rows.push([name, s.health, `${s.rate_hz.toFixed(1)} Hz`]);
  const tb = $("health");
  const key = JSON.stringify(rows);
  if (tb.dataset.key !== key) {
  tb.dataset.key = key;
  tb.innerHTML = "";
  rows.forEach((r, i) => {
    const tr = document.createElement("tr");
    r.forEach((c, j) => {
      const td = document.createElement(i === 0 ? "th" : "td");
      td.textContent = c;
      if (i > 0 && j === 1) td.className = c === "ok" ? "ok" : (c.startsWith("degraded") ? "warn" : "bad");
      tr.appendChild(td);
    });
    tb.appendChild(tr);
  });
  }
  const gb = t.disk_free_mb / 1000;
  setText($("disk"), `disk: ${gb >= 1 ? gb.toFixed(1) + " GB" : t.disk_free_mb.toFixed(0) + " MB"} free on the robot`);
  setClass($("disk"), t.disk_free_mb < 500 ? "bad" : "muted");
}

function showWarnings(t) {
  const band = $("warnband");
  const view = t.warnings.filter((w) => w.includes("edge of the camera") || w.includes("marker not seen") || w.includes("live pose off"));
  const stale = poseAge() > POSE_STALE_S;
  const others = t.warnings.filter((w) => !view.includes(w) && !w.startsWith("deadman") && !w.startsWith("e-stop"));
  const lines = [...view, ...others];
  if (stale && t.pose && !view.some((w) => w.includes("marker not seen"))) lines.unshift(`robot pose ${poseAge().toFixed(1)} s old`);
  if (band.hidden !== (lines.length === 0)) band.hidden = lines.length === 0;
  setText(band, lines.join(" · "));
  setClass(band, view.some((w) => w.includes("marker not seen")) || stale ? "" : "edge");
  setData($("arena"), "warning", view.join(" | "));
}

function poseAge() {
  const t = state.telemetry, p = state.lastPose;
  return t && p ? (t.t_ns - p.t_ns) / 1e9 : Infinity;
}

// ---------------------------------------------------------------- preview, map

function onPreview(m) {
  const img = $("preview");
  $("no-preview").hidden = true;
  img.hidden = false;
  img.src = "data:image/jpeg;base64," + m.jpeg;
  img.dataset.frames = String(Number(img.dataset.frames) + 1);
  img.dataset.seq = String(m.seq);
  $("preview-info").textContent = `${m.width}×${m.height} #${m.seq}`;
}

function onMap(m) {
  const img = new Image();
  img.onload = () => { state.map = m; state.mapImg = img; changed(); };
  img.src = "data:image/png;base64," + m.png;
}

// ---------------------------------------------------------------- the arena

function setupHello() {
  const sel = $("pattern");
  sel.innerHTML = "";
  for (const p of state.hello.patterns) {
    const o = document.createElement("option"); o.value = p; o.textContent = p; sel.appendChild(o);
  }
  showSeat();
  send({ type: "sessions" });
}

function view(canvas) {
  const a = state.hello.arena;
  const margin = 0.25; // m around the arena
  const w = canvas.clientWidth;
  // on a wide screen the arena leaves room for the drive panel below it
  const maxH = window.innerWidth > 700 ? window.innerHeight * 0.52 : Infinity;
  const scale = Math.min(w / (a.width + 2 * margin), maxH / (a.height + 2 * margin));
  const h = Math.round((a.height + 2 * margin) * scale);
  const ox = (w - (a.width + 2 * margin) * scale) / 2 + margin * scale;
  return { scale, ox, oy: h - margin * scale, w, h };
}

// redrawn only when something new arrived or the page was resized (not 60 times a second:
// a laptop's fan and a phone's battery would pay for frames that show nothing new)
// at most DRAW_HZ: telemetry (10 Hz) and scans (~7 Hz) arrive apart, one frame shows both
const DRAW_HZ = 12;
let drawQueued = false, lastDraw = 0;
function changed() {
  if (drawQueued) return;
  drawQueued = true;
  const wait = Math.max(0, lastDraw + 1000 / DRAW_HZ - performance.now());
  setTimeout(() => requestAnimationFrame(() => { drawQueued = false; lastDraw = performance.now(); draw(); }), wait);
}
window.addEventListener("resize", changed);

// the static layers (map, arena, markers, camera view) live in a background canvas,
// repainted only when the map changes or the page is resized
const background = { canvas: document.createElement("canvas"), key: "" };

function draw() {
  const c = $("arena");
  if (!state.hello) return;
  const v = view(c);
  const dpr = window.devicePixelRatio || 1;
  if (c.width !== Math.round(v.w * dpr) || c.height !== Math.round(v.h * dpr)) {
    c.width = Math.round(v.w * dpr); c.height = Math.round(v.h * dpr); c.style.height = v.h + "px";
  }
  const X = (x) => v.ox + x * v.scale, Y = (y) => v.oy - y * v.scale;
  setData(c, "scale", String(v.scale)); setData(c, "ox", String(v.ox)); setData(c, "oy", String(v.oy));
  const key = `${c.width}x${c.height}:${state.map ? state.map.scans : -1}`;
  if (background.key !== key) {
    background.key = key;
    background.canvas.width = c.width; background.canvas.height = c.height;
    const b = background.canvas.getContext("2d");
    b.setTransform(dpr, 0, 0, dpr, 0, 0);
    drawBackground(b, X, Y, v);
  }
  const g = c.getContext("2d");
  g.setTransform(1, 0, 0, 1, 0, 0);
  g.clearRect(0, 0, c.width, c.height);
  g.drawImage(background.canvas, 0, 0);
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  drawScan(g, X, Y);
  drawTrail(g, X, Y);
  drawRobot(g, X, Y, v, c);
}

function drawBackground(g, X, Y, v) {
  const a = state.hello.arena;
  if (state.mapImg) { // the live occupancy map under everything
    const [x0, y0, x1, y1] = state.map.extent;
    g.drawImage(state.mapImg, X(x0), Y(y1), (x1 - x0) * v.scale, (y1 - y0) * v.scale);
  }
  g.strokeStyle = "#8a94a3"; g.lineWidth = 2;
  g.strokeRect(X(0), Y(a.height), a.width * v.scale, a.height * v.scale);
  g.font = "11px system-ui"; g.textAlign = "center"; g.textBaseline = "middle";
  for (const m of a.markers) {
    g.beginPath();
    m.corners.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
    g.closePath(); g.fillStyle = "#e6e6e6"; g.fill();
    const cx = m.corners.reduce((s, p) => s + p[0], 0) / 4, cy = m.corners.reduce((s, p) => s + p[1], 0) / 4;
    g.fillStyle = "#111"; g.fillText(String(m.id), X(cx), Y(cy));
  }
  drawFov(g, X, Y, v);
}

function drawFov(g, X, Y, v) {
  const fov = state.hello.fov;
  if (!fov) return;
  g.save();
  g.beginPath();
  fov.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
  g.closePath();
  // the edge zone: a band inside the outline, where the robot's marker nears the border
  g.clip();
  g.strokeStyle = "#f0b23238"; g.lineWidth = 2 * 0.2 * v.scale; g.stroke();
  g.restore();
  g.beginPath();
  fov.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
  g.closePath();
  g.setLineDash([6, 4]); g.strokeStyle = "#6fb4ff"; g.lineWidth = 1.5; g.stroke(); g.setLineDash([]);
}

function drawScan(g, X, Y) {
  const s = state.scan;
  if (!s) return;
  g.fillStyle = "#ff4fd8";
  g.beginPath(); // one path, one fill: 360 separate fills cost a software renderer dearly
  for (const [x, y] of s.points) g.rect(X(x) - 1.5, Y(y) - 1.5, 3, 3);
  g.fill();
}

function drawTrail(g, X, Y) {
  const tr = state.trail;
  if (tr.length < 2) return;
  g.beginPath();
  tr.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
  g.strokeStyle = "#4fe3c1"; g.lineWidth = 2; g.stroke();
}

function drawRobot(g, X, Y, v, c) {
  const p = state.lastPose;
  if (!p) { c.dataset.pose = "none"; return; }
  const stale = poseAge() > POSE_STALE_S;
  const [len, wid] = state.hello.robot_size;
  const px = X(p.x), py = Y(p.y);
  setData(c, "pose", stale ? "stale" : "live");
  setData(c, "poseX", p.x.toFixed(4)); setData(c, "poseY", p.y.toFixed(4));
  setData(c, "poseTheta", p.theta.toFixed(4));
  setData(c, "posePx", px.toFixed(2)); setData(c, "posePy", py.toFixed(2));
  setData(c, "poseUpdates", String(state.poseUpdates));
  g.save();
  g.translate(px, py); g.rotate(-p.theta);
  const L = len * v.scale, W = wid * v.scale;
  g.fillStyle = stale ? "#6b7280aa" : (state.estop ? "#d01818cc" : "#2f7cf6cc");
  g.strokeStyle = "#fff"; g.lineWidth = 1.5;
  g.fillRect(-L / 2, -W / 2, L, W); g.strokeRect(-L / 2, -W / 2, L, W);
  g.beginPath(); g.moveTo(L / 2 + 10, 0); g.lineTo(L / 2 - 4, -7); g.lineTo(L / 2 - 4, 7); g.closePath();
  g.fillStyle = "#fff"; g.fill();
  g.restore();
  if (stale) {
    g.fillStyle = "#ff5a5a"; g.font = "bold 13px system-ui";
    g.fillText("last seen", px, py - W / 2 - 10);
  }
}

$("clear-trail").onclick = () => { state.trail = []; changed(); };

// ---------------------------------------------------------------- driving

const KEYMAP = {
  w: [1, 0], arrowup: [1, 0], s: [-1, 0], arrowdown: [-1, 0],
  a: [0, 1], arrowleft: [0, 1], d: [0, -1], arrowright: [0, -1],
};

function typing(ev) { const t = ev.target; return t && (t.tagName === "INPUT" || t.tagName === "SELECT"); }

window.addEventListener("keydown", (ev) => {
  if (typing(ev)) return;
  const k = ev.key.toLowerCase();
  if (k in KEYMAP) { state.keys.add(k); ev.preventDefault(); }
  else if (k === " ") { stopInputs(); send({ type: "stop" }); ev.preventDefault(); }
});
window.addEventListener("keyup", (ev) => { state.keys.delete(ev.key.toLowerCase()); });
window.addEventListener("blur", stopInputs);
document.addEventListener("visibilitychange", () => { if (document.hidden) stopInputs(); });

function stopInputs() { state.keys.clear(); state.touch = null; resetKnob(); }

function speedScale() { return Number($("speed").value) / 100; }
$("speed").oninput = () => { $("speed-val").textContent = `${$("speed").value} %`; };

function keyboardCommand() {
  if (state.keys.size === 0) return null;
  let lin = 0, ang = 0;
  for (const k of state.keys) { lin += KEYMAP[k][0]; ang += KEYMAP[k][1]; }
  lin = Math.sign(lin); ang = Math.sign(ang);
  return { src: "keyboard", linear: lin * LINEAR * speedScale(), angular: ang * ANGULAR * speedScale() };
}

function shape(v) { return Math.abs(v) < DEADZONE ? 0 : Math.sign(v) * (Math.abs(v) - DEADZONE) / (1 - DEADZONE); }

function gamepadCommand() {
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  for (const gp of pads) {
    if (!gp || !gp.connected) continue;
    const held = gp.buttons[DEADMAN_BUTTON] && gp.buttons[DEADMAN_BUTTON].pressed;
    setText($("source"), `gamepad: ${held ? "LB held" : "hold LB to drive"}`);
    if (!held) return null;
    const lim = state.hello.limits;
    const turn = gp.axes.length >= 3 ? gp.axes[2] : gp.axes[0];
    return {
      src: "gamepad",
      linear: -shape(gp.axes[1] || 0) * Math.min(lim.linear, 2 * LINEAR) * speedScale(),
      angular: -shape(turn || 0) * Math.min(lim.angular, 2 * ANGULAR) * speedScale(),
    };
  }
  return null;
}

function touchCommand() {
  if (!state.touch) return null;
  const { nx, ny } = state.touch;
  return { src: "touch pad", linear: -shape(ny) * 2 * LINEAR * speedScale(), angular: -shape(nx) * 2 * ANGULAR * speedScale() };
}

function tick() {
  const cmd = touchCommand() || gamepadCommand() || keyboardCommand();
  if (cmd && isDriver() && !state.estop) {
    send({ type: "drive", linear: cmd.linear, angular: cmd.angular });
    state.sending = true;
    setText($("source"), `${cmd.src}: sending`);
  } else if (state.sending) {
    send({ type: "stop" }); // once, then quiet: the robot's deadman guards the rest
    state.sending = false;
    setText($("source"), "");
  } else if (cmd && !isDriver()) {
    setText($("source"), "watching: take control to drive");
  }
  setData(document.body, "sending", String(state.sending));
}

// the touch pad (pointer events: finger, pen or mouse)
const pad = $("pad");
function padMove(ev) {
  const r = pad.getBoundingClientRect();
  const rad = r.width / 2;
  let nx = (ev.clientX - r.left - rad) / rad, ny = (ev.clientY - r.top - rad) / rad;
  const n = Math.hypot(nx, ny);
  if (n > 1) { nx /= n; ny /= n; }
  state.touch = { nx, ny };
  const k = $("knob"), kr = k.offsetWidth / 2;
  k.style.left = `${rad - kr + nx * (rad - kr)}px`; k.style.top = `${rad - kr + ny * (rad - kr)}px`;
}
function resetKnob() {
  pad.classList.remove("active");
  const k = $("knob");
  k.style.left = ""; k.style.top = "";
}
pad.addEventListener("pointerdown", (ev) => { pad.setPointerCapture(ev.pointerId); pad.classList.add("active"); padMove(ev); });
pad.addEventListener("pointermove", (ev) => { if (state.touch) padMove(ev); });
for (const e of ["pointerup", "pointercancel", "lostpointercapture"]) pad.addEventListener(e, () => { state.touch = null; resetKnob(); });

// ---------------------------------------------------------------- e-stop

$("estop").onclick = () => { stopInputs(); send({ type: "estop" }); };

// release on purpose: held for RELEASE_HOLD_MS, by the driver
let releaseTimer = null, releaseStart = 0;
function releaseDown(ev) {
  ev.preventDefault();
  if (!isDriver()) { note("take control to release the e-stop", "error"); return; }
  releaseStart = performance.now();
  releaseTimer = setInterval(() => {
    const f = Math.min(1, (performance.now() - releaseStart) / RELEASE_HOLD_MS);
    $("release-fill").style.width = `${f * 100}%`;
    if (f >= 1) { releaseUp(); send({ type: "release" }); }
  }, 30);
}
function releaseUp() {
  clearInterval(releaseTimer); releaseTimer = null; $("release-fill").style.width = "0";
}
$("release").addEventListener("pointerdown", releaseDown);
for (const e of ["pointerup", "pointerleave", "pointercancel"]) $("release").addEventListener(e, releaseUp);

// ---------------------------------------------------------------- sessions, patterns, pulls

$("start").onclick = () => send({ type: "session_start", label: $("label").value });
$("stop-session").onclick = () => send({ type: "session_stop" });
$("run").onclick = () => send({ type: "pattern", name: $("pattern").value });
$("list").onclick = () => send({ type: "sessions" });

function onPattern(m) {
  const s = $("pattern-state");
  s.textContent = m.end ? `${m.name}: ${m.end}` : `${m.name}: ${m.t.toFixed(1)} / ${m.total.toFixed(1)} s`;
  s.dataset.state = m.end || "running";
}

function showSessions(rows) {
  const tb = $("sessions");
  tb.innerHTML = "";
  if (!rows) return;
  const head = document.createElement("tr");
  for (const h of ["session", "label", "state", "records", "MB", ""]) {
    const th = document.createElement("th"); th.textContent = h; head.appendChild(th);
  }
  tb.appendChild(head);
  for (const r of rows.slice().reverse()) {
    const tr = document.createElement("tr");
    tr.dataset.session = r.id;
    for (const c of [r.id, r.label, r.state, String(r.records), (r.bytes / 1e6).toFixed(1)]) {
      const td = document.createElement("td"); td.textContent = c; tr.appendChild(td);
    }
    const td = document.createElement("td");
    if (r.state !== "recording") {
      const b = document.createElement("button");
      b.className = "small pull"; b.textContent = "pull";
      b.onclick = () => send({ type: "pull", id: r.id });
      td.appendChild(b);
    }
    tr.appendChild(td);
    tb.appendChild(tr);
  }
}

function onPull(m) {
  const bar = $("pull-progress"), s = $("pull-state");
  bar.hidden = false;
  s.dataset.state = m.end || "running";
  if (m.end === "failed") { s.textContent = `${m.id}: failed: ${m.error}`; s.className = "bad"; return; }
  bar.max = Math.max(1, m.total); bar.value = m.done;
  bar.dataset.updates = String(Number(bar.dataset.updates || 0) + 1);
  const pct = m.total ? (100 * m.done / m.total).toFixed(0) : "0";
  if (m.end === "verified") {
    s.textContent = `${m.id}: verified (sha256 ${m.sha256.slice(0, 12)}…) in ${m.path}`;
    s.className = "ok";
  } else {
    s.textContent = `${m.id}: ${pct} % of ${(m.total / 1e6).toFixed(1)} MB`;
    s.className = "muted";
  }
}

// ---------------------------------------------------------------- start

setInterval(tick, 50); // SEND_HZ = 20, as station drive
setInterval(() => {
  if (state.telemetry && performance.now() - state.telemetryAt > 1500) setPill($("link"), "no telemetry from the robot", "bad");
}, 500);
connect();

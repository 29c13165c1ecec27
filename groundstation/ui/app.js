// sewerdrone ground station page: plain JS, no build step.
// Frames come as binary websocket messages ("GSF1" | u32 header length | JSON header | JPEG), state and
// detections as JSON. The newest frame wins everywhere; overlays are drawn from the detections whose
// stamp equals the shown frame's stamp (stamps travel as decimal strings: ns do not fit a JS number).
"use strict";

const $ = (id) => document.getElementById(id);
const gs = (window.gs = {
  draws: [],          // {stamp, stamp_ms, drawn_ms}: the latency hook read by tests and the bench
  clicks: [],         // {rtt_ms, accepted, reason}
  acks: [],           // command results
  frames: 0,
  lastOverlay: null,  // {stamp, candidates, manholes, confirmed}
  session: null,
  drone: null,
  state: null,
});
const nowMs = () => performance.timeOrigin + performance.now();

let ws = null;
let currentFrame = null;     // {hdr, bitmap}
let pendingFrame = null;     // newest undecoded {hdr, blob}
let decoding = false;
let tofFrame = null, pendingTof = null, decodingTof = false;
const detsByStamp = new Map();
let plan = null;
let target = null;           // last accepted TargetReply (goal)
let lastClick = null;        // {u, v, accepted|null}
let reconnectTimer = null;

// ------------------------------------------------------------------------------------------
// session, drones, websocket
// ------------------------------------------------------------------------------------------

async function api(path, opts = {}) {
  const r = await fetch(path, Object.assign({ credentials: "same-origin", headers: { "Content-Type": "application/json" } }, opts));
  let body = null;
  try { body = await r.json(); } catch (e) { body = { detail: r.statusText }; }
  return { status: r.status, ok: r.ok, body };
}

async function init() {
  const s = await api("/api/session");
  gs.session = s.body;
  if (s.body.role === "none") { location.href = "/login"; return; }
  $("role-badge").textContent = s.body.role;
  if (s.body.role !== "operator") document.querySelectorAll("button[data-cmd]").forEach((b) => (b.disabled = true));
  if (s.body.replay) {
    $("replay-badge").classList.remove("hidden");
    $("timeline-panel").hidden = false;
    document.querySelectorAll("button[data-cmd]").forEach((b) => { b.disabled = true; b.title = "replaying: commands are disabled"; });
    setupTimeline();
  }
  const params = new URLSearchParams(location.search);
  gs.drone = params.get("drone") || (s.body.drones.length ? s.body.drones[0] : null);
  setup3d();
  connect();
}

function connect() {
  if (ws) { ws.onclose = null; ws.close(); }
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const q = gs.drone ? "?drone=" + encodeURIComponent(gs.drone) : "";
  ws = new WebSocket(proto + "//" + location.host + "/ws/live" + q);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { $("ws-status").textContent = gs.session && gs.session.replay ? "connected (replay)" : "live"; };
  ws.onclose = (ev) => {
    $("ws-status").textContent = "disconnected (" + ev.code + ") – retrying";
    clearTimeout(reconnectTimer);
    reconnectTimer = setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onJson(JSON.parse(ev.data));
    else onBinary(ev.data);
  };
}

function selectDrone(id) {
  if (id === gs.drone) return;
  gs.drone = id;
  currentFrame = null; pendingFrame = null; tofFrame = null; plan = null; target = null; lastClick = null;
  held.length = 0; lastDetMs = -1e12;
  detsByStamp.clear();
  const u = new URL(location.href); u.searchParams.set("drone", id); history.replaceState(null, "", u);
  clearCanvas($("camera")); clearCanvas($("tof"));
  connect();
}

$("drone-select").addEventListener("change", (e) => selectDrone(e.target.value));

function onJson(msg) {
  switch (msg.type) {
    case "hello": if (!gs.drone && msg.drone) gs.drone = msg.drone; break;
    case "drones": onDrones(msg.drones); break;
    case "state": if (msg.drone === gs.drone) onState(msg); break;
    case "detections": if (msg.drone === gs.drone) onDetections(msg); break;
    case "plan": if (msg.drone === gs.drone) { plan = msg.data; drawTof(); showPlan(); } break;
    case "replay": onReplay(msg); break;
  }
}

function onDrones(list) {
  const sel = $("drone-select");
  const ids = list.map((d) => d.drone_id);
  sel.innerHTML = "";
  for (const d of list) {
    const o = document.createElement("option");
    o.value = d.drone_id;
    o.textContent = d.drone_id + (d.alive ? "" : " (lost)");
    sel.appendChild(o);
  }
  if (!gs.drone && ids.length) { selectDrone(ids[0]); return; }
  if (gs.drone) sel.value = gs.drone;
  const me = list.find((d) => d.drone_id === gs.drone);
  setLink(me ? me.alive : false, me);
}

function setLink(alive, d) {
  const b = $("link-badge");
  if (gs.session && gs.session.replay) { b.textContent = alive ? "LOG: LINK UP" : "LOG: NO LINK"; }
  else b.textContent = alive ? "LINK OK" : (d ? "LINK LOST" : "NO DRONE");
  b.className = "badge " + (alive ? "ok" : "bad");
  $("h-link").textContent = alive ? "alive (" + ((d && d.nodes) || []).join(", ") + ")" : "lost";
  $("h-link").className = alive ? "ok" : "bad";
}

// ------------------------------------------------------------------------------------------
// frames
// ------------------------------------------------------------------------------------------

function onBinary(buf) {
  const dv = new DataView(buf);
  if (buf.byteLength < 8 || dv.getUint8(0) !== 0x47 || dv.getUint8(1) !== 0x53) return;  // "GS"
  const n = dv.getUint32(4, true);
  const hdr = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, n)));
  if (hdr.drone !== gs.drone) return;
  const blob = new Blob([new Uint8Array(buf, 8 + n)], { type: "image/jpeg" });
  if (hdr.camera === "tracking") onTrackingFrame(hdr, blob);
  else if (hdr.camera === "tof") { pendingTof = { hdr, blob }; pumpTof(); }
}

// Frames wait (up to HOLD_MS) for the detections of the same stamp while a detector is publishing,
// so the overlay always belongs to the frame under it; a frame the detector skipped is dropped
// when a newer frame with detections is shown, or shown bare after HOLD_MS. With no detector
// running, frames are shown at once.
const HOLD_MS = 250, DETECTOR_IDLE_MS = 1000;
const held = [];
let lastDetMs = -1e12;

function onTrackingFrame(hdr, blob) {
  const f = { hdr, blob, t: nowMs() };
  if (detsByStamp.has(hdr.stamp) || f.t - lastDetMs > DETECTOR_IDLE_MS) {
    held.length = 0;  // anything still waiting is older than this frame
    show(f);
  } else {
    held.push(f);
    if (held.length > 16) held.shift();
  }
}

function isOlder(a, b) {
  // Live: never step back in time (a late frame); a jump back of more than 1 s is a restart.
  // Replay: seeks and steps go back on purpose, so frames are shown in the order they come.
  if (!b || (gs.session && gs.session.replay)) return false;
  const d = b.hdr.stamp_ms - a.hdr.stamp_ms;
  return d > 0 && d < 1000;
}

function show(f) {
  if (isOlder(f, currentFrame) || isOlder(f, pendingFrame)) return;
  pendingFrame = f;
  pumpFrames();
}

setInterval(() => {
  if (!held.length) return;
  const now = nowMs();
  if (now - lastDetMs > DETECTOR_IDLE_MS) { const f = held[held.length - 1]; held.length = 0; show(f); return; }
  let k = -1;
  for (let i = 0; i < held.length; i++) if (now - held[i].t > HOLD_MS) k = i;
  if (k >= 0) { const f = held[k]; held.splice(0, k + 1); show(f); }
}, 20);

async function pumpFrames() {
  if (decoding) return;
  decoding = true;
  try {
    while (pendingFrame) {
      const f = pendingFrame; pendingFrame = null;   // latest wins: anything older is dropped
      const bitmap = await createImageBitmap(f.blob);
      if (currentFrame && currentFrame.bitmap) currentFrame.bitmap.close();
      currentFrame = { hdr: f.hdr, bitmap };
      drawCamera();
      gs.frames++;
      gs.draws.push({ drone: f.hdr.drone, stamp: f.hdr.stamp, stamp_ms: f.hdr.stamp_ms, drawn_ms: nowMs() });
      if (gs.draws.length > 5000) gs.draws.splice(0, 1000);
    }
  } catch (e) { console.error(e); }
  finally { decoding = false; }
}

async function pumpTof() {
  if (decodingTof) return;
  decodingTof = true;
  try {
    while (pendingTof) {
      const f = pendingTof; pendingTof = null;
      const bitmap = await createImageBitmap(f.blob);
      if (tofFrame && tofFrame.bitmap) tofFrame.bitmap.close();
      tofFrame = { hdr: f.hdr, bitmap };
      drawTof();
    }
  } catch (e) { console.error(e); }
  finally { decodingTof = false; }
}

function clearCanvas(c) { const x = c.getContext("2d"); x.fillStyle = "#000"; x.fillRect(0, 0, c.width, c.height); }

function onDetections(msg) {
  lastDetMs = nowMs();
  detsByStamp.set(msg.stamp, msg.data);
  if (detsByStamp.size > 64) detsByStamp.delete(detsByStamp.keys().next().value);
  const i = held.findIndex((f) => f.hdr.stamp === msg.stamp);
  if (i >= 0) { const f = held[i]; held.splice(0, i + 1); show(f); }
  else if (currentFrame && currentFrame.hdr.stamp === msg.stamp) drawCamera();
}

function ellipsePath(x, e) {
  x.beginPath();
  x.ellipse(e.cx_px, e.cy_px, Math.max(e.a_px, 0.5), Math.max(e.b_px, 0.5), e.angle_rad, 0, 2 * Math.PI);
}

function drawCamera() {
  const c = $("camera"), x = c.getContext("2d");
  if (!currentFrame) return;
  const h = currentFrame.hdr;
  if (c.width !== h.w || c.height !== h.h) { c.width = h.w; c.height = h.h; }
  x.drawImage(currentFrame.bitmap, 0, 0);
  const det = detsByStamp.get(h.stamp);   // detections of THIS frame only
  let info = (h.undistorted ? "undistorted" : "raw (no camera info)") + " · seq " + (h.seq ?? "");
  if (det) {
    x.lineWidth = 1; x.strokeStyle = "rgba(0,220,255,0.8)";
    for (const e of det.candidates) { ellipsePath(x, e); x.stroke(); }
    const selected = det.selected_track_id || (target ? target.track_id : 0);
    let confirmed = 0;
    for (const mh of det.manholes) {
      const e = mh.ellipse;
      x.lineWidth = mh.confirmed ? 3 : 2;
      x.setLineDash(mh.confirmed ? [] : [6, 4]);
      x.strokeStyle = mh.track_id && mh.track_id === selected ? "#ff3030" : (mh.confirmed ? "#ff40d0" : "#ffd000");
      ellipsePath(x, e); x.stroke(); x.setLineDash([]);
      if (mh.confirmed) confirmed++;
      const label = "#" + mh.track_id + " ⌀" + Math.round(mh.diameter_m * 1000) + " mm " + Math.round(mh.confidence * 100) + "%";
      x.font = "bold 14px system-ui"; x.fillStyle = "#000"; x.fillText(label, e.cx_px - e.a_px + 1, e.cy_px - e.b_px - 5);
      x.fillStyle = mh.confirmed ? "#ff80e0" : "#ffe060"; x.fillText(label, e.cx_px - e.a_px, e.cy_px - e.b_px - 6);
      if (mh.track_id && mh.track_id === selected) drawGoal(x, mh.center_px[0], mh.center_px[1]);
    }
    gs.lastOverlay = { stamp: h.stamp, candidates: det.candidates.length, manholes: det.manholes.length, confirmed, selected };
    info += " · " + det.algorithm + " " + det.candidates.length + " candidates, " + det.manholes.length + " manholes";
    if (det.reason) info += " · " + det.reason;
  } else {
    info += nowMs() - lastDetMs > DETECTOR_IDLE_MS ? " · no detector publishing" : " · the detector skipped this frame";
  }
  if (lastClick) {
    x.strokeStyle = lastClick.accepted === null ? "#fff" : (lastClick.accepted ? "#3ccf6e" : "#ff4d4d");
    x.lineWidth = 2; x.beginPath(); x.arc(lastClick.u, lastClick.v, 6, 0, 2 * Math.PI); x.stroke();
  }
  $("cam-info").textContent = info;
}

function drawGoal(x, u, v) {
  x.strokeStyle = "#ff3030"; x.lineWidth = 2;
  x.beginPath(); x.moveTo(u - 12, v); x.lineTo(u + 12, v); x.moveTo(u, v - 12); x.lineTo(u, v + 12); x.stroke();
  x.font = "bold 13px system-ui"; x.fillStyle = "#ff3030"; x.fillText("GOAL", u + 8, v + 16);
}

function drawTof() {
  const c = $("tof"), x = c.getContext("2d");
  if (!tofFrame) return;
  const h = tofFrame.hdr, sx = c.width / h.w, sy = c.height / h.h;
  x.imageSmoothingEnabled = false;
  x.drawImage(tofFrame.bitmap, 0, 0, c.width, c.height);
  $("tof-info").textContent = h.w + "×" + h.h + " · " + h.depth_min_m + "–" + h.depth_max_m + " m";
  if (!plan) return;
  for (const iv of plan.intervals || []) {
    const [u, v] = iv.center_px;
    x.strokeStyle = iv.accepted ? "#3ccf6e" : "#ff4d4d"; x.lineWidth = 2;
    x.beginPath(); x.arc(u * sx, v * sy, Math.max(4, (iv.clearance_px || 0) * sx), 0, 2 * Math.PI); x.stroke();
    x.beginPath(); x.arc(u * sx, v * sy, 3, 0, 2 * Math.PI); x.fillStyle = x.strokeStyle; x.fill();
  }
}

function showPlan() {
  const el = $("plan-status");
  if (!plan) { el.textContent = "no descent plan"; el.className = "status dim"; return; }
  const n = (plan.intervals || []).filter((i) => i.accepted).length;
  el.textContent = (plan.ok ? "plan ok: " : "HOLD: ") + (plan.reason || "") + " · " + n + "/" + (plan.intervals || []).length +
    " free-area centres · invalid " + Math.round((plan.invalid_fraction || 0) * 100) + "%";
  el.className = "status " + (plan.ok ? "ok" : "warn");
}

// ------------------------------------------------------------------------------------------
// click → target request
// ------------------------------------------------------------------------------------------

$("camera").addEventListener("click", async (ev) => {
  if (!currentFrame || !gs.drone) return;
  const c = $("camera"), r = c.getBoundingClientRect();
  const u = (ev.clientX - r.left) * (c.width / r.width), v = (ev.clientY - r.top) * (c.height / r.height);
  const status = $("target-status");
  if (gs.session.replay) { status.textContent = "replaying: commands are disabled"; status.className = "status warn"; return; }
  const t0 = nowMs();
  lastClick = { u, v, accepted: null };
  status.textContent = "asking " + gs.drone + " to inspect (" + u.toFixed(0) + ", " + v.toFixed(0) + ")…";
  status.className = "status dim";
  drawCamera();
  const res = await api("/api/drones/" + encodeURIComponent(gs.drone) + "/targets", {
    method: "POST",
    body: JSON.stringify({ pixel_uv: [u, v], image_stamp_ns: currentFrame.hdr.stamp }),
  });
  const rtt = nowMs() - t0;
  if (res.ok && res.body.accepted) {
    target = res.body;
    lastClick.accepted = true;
    const g = res.body.goal_m;
    status.textContent = "Accepted: manhole #" + res.body.track_id + (g ? " · goal (" + g.map((z) => z.toFixed(2)).join(", ") + ") m" : "");
    status.className = "status ok";
  } else {
    lastClick.accepted = false;
    const reason = res.ok ? res.body.reason : (res.body.detail || ("HTTP " + res.status));
    status.textContent = "Rejected: " + reason;
    status.className = "status bad";
  }
  gs.clicks.push({ rtt_ms: rtt, accepted: !!(res.ok && res.body.accepted), reason: res.body.reason || res.body.detail, status: res.status });
  drawCamera();
});

// ------------------------------------------------------------------------------------------
// commands
// ------------------------------------------------------------------------------------------

let modalResolve = null;
function confirmModal(text) {
  $("modal-text").textContent = text;
  $("modal").classList.remove("hidden");
  $("modal-ok").focus();
  return new Promise((res) => { modalResolve = res; });
}
function closeModal(v) { $("modal").classList.add("hidden"); if (modalResolve) { const r = modalResolve; modalResolve = null; r(v); } }
$("modal-ok").addEventListener("click", () => closeModal(true));
$("modal-cancel").addEventListener("click", () => closeModal(false));

async function sendCommand(cmd) {
  if (!gs.drone) return;
  const el = $("last-ack");
  el.textContent = cmd.toUpperCase() + " sent…"; el.className = "status dim";
  const t0 = nowMs();
  const res = await api("/api/drones/" + encodeURIComponent(gs.drone) + "/commands", { method: "POST", body: JSON.stringify({ command: cmd }) });
  const b = res.body || {};
  let text, cls;
  if (res.ok) {
    text = cmd.toUpperCase() + (b.accepted ? " accepted" : " rejected: " + b.reason) + (b.state ? " (state " + b.state + ")" : "");
    cls = b.accepted ? "ok" : "bad";
  } else { text = cmd.toUpperCase() + " refused: " + (b.detail || res.status); cls = "bad"; }
  el.textContent = text; el.className = "status " + cls;
  const li = document.createElement("li"); li.textContent = new Date().toLocaleTimeString() + " " + text; li.className = cls;
  $("ack-list").prepend(li);
  while ($("ack-list").children.length > 30) $("ack-list").lastChild.remove();
  gs.acks.push({ command: cmd, status: res.status, accepted: !!b.accepted, reason: b.reason || b.detail, rtt_ms: nowMs() - t0 });
}

document.querySelectorAll("button[data-cmd]").forEach((btn) => {
  btn.addEventListener("click", async () => {
    const ask = btn.dataset.confirm;
    if (ask && !(await confirmModal(ask))) return;
    sendCommand(btn.dataset.cmd);
  });
});

document.addEventListener("keydown", (ev) => {
  const t = ev.target;
  if (t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA")) { if (ev.key !== "Escape") return; }
  if (!gs.session || gs.session.role !== "operator" || gs.session.replay) return;
  if (ev.key === "h" || ev.key === "H") { ev.preventDefault(); sendCommand("hold"); }
  else if (ev.key === "a" || ev.key === "A" || ev.key === "Escape") {
    ev.preventDefault(); if (modalResolve) closeModal(false); sendCommand("abort");
  }
});

// ------------------------------------------------------------------------------------------
// health and events
// ------------------------------------------------------------------------------------------

const fmt = (v, d = 1) => (v === null || v === undefined ? "—" : Number(v).toFixed(d));

function onState(s) {
  gs.state = s;
  const v = s.vehicle, mi = s.mission;
  setLink(s.link.alive, { nodes: s.link.nodes });
  if (v) {
    const hb = v.heartbeat_age_total_s;
    $("h-heartbeat").textContent = fmt(hb, 2) + " s" + (v.connected ? "" : " (autopilot disconnected)");
    $("h-heartbeat").className = hb > 2 || !v.connected ? "bad" : "ok";
    $("h-mode").textContent = v.mode; $("mode-badge").textContent = "mode " + v.mode;
    $("h-armed").textContent = v.armed ? "ARMED" : "disarmed"; $("h-armed").className = v.armed ? "warn" : "";
    $("h-battery").textContent = fmt(v.battery_pct, 0) + " %" + (v.battery_v ? " · " + fmt(v.battery_v, 2) + " V" : "");
    $("h-battery").className = v.battery_pct < 25 ? "bad" : "";
    $("h-position").textContent = v.position_m.map((z) => fmt(z, 2)).join(", ") + " m";
  }
  if (mi) {
    $("h-mission").textContent = mi.state + " (from " + mi.previous + ")";
    $("h-reason").textContent = mi.reason || "—";
    const mb = $("mission-badge"); mb.textContent = mi.state;
    mb.className = "badge " + (["ABORT", "FAILSAFE"].includes(mi.state) ? "bad" : ["HOLD"].includes(mi.state) ? "warn" : "ok");
  }
  if (s.target && !target) target = s.target;
  const sb = $("streams-table").querySelector("tbody"); sb.innerHTML = "";
  for (const [k, st] of Object.entries(s.streams || {})) {
    const tr = document.createElement("tr");
    tr.innerHTML = "<td></td><td>" + fmt(st.rate_hz) + "</td><td>" + fmt(st.latency_ms) + "</td><td>" + fmt(st.age_s, 2) + "</td>";
    tr.firstChild.textContent = k;
    sb.appendChild(tr);
  }
  const nb = $("nodes-table").querySelector("tbody"); nb.innerHTML = "";
  for (const [node, h] of Object.entries(s.health || {})) {
    const tr = document.createElement("tr");
    const c1 = document.createElement("td"); c1.textContent = node;
    const c2 = document.createElement("td"); c2.textContent = h.ok ? "ok" : "FAULT"; c2.className = h.ok ? "ok" : "bad";
    const c3 = document.createElement("td"); c3.textContent = h.detail + (h.streams && h.streams.length ? " · " + h.streams.map((x) => x.name + " " + fmt(x.rate_hz) + " Hz " + fmt(x.latency_ms) + " ms").join(", ") : "");
    tr.append(c1, c2, c3); nb.appendChild(tr);
  }
  const ll = $("log-list"); ll.innerHTML = "";
  for (const e of (s.log || []).slice().reverse()) {
    const li = document.createElement("li");
    li.textContent = "[" + e.level + "] " + e.node + ": " + e.event + " – " + e.message;
    li.className = e.level === "error" ? "bad" : e.level === "warning" ? "warn" : "";
    ll.appendChild(li);
  }
}

// ------------------------------------------------------------------------------------------
// 3D view and replay timeline
// ------------------------------------------------------------------------------------------

function setup3d() {
  const s = gs.session;
  if (!s.three_d) { $("scene-info").textContent = "(disabled)"; $("scene3d").remove(); $("scene-toggle").remove(); return; }
  if (s.role !== "operator") { $("scene-info").textContent = "(operator only)"; $("scene3d").remove(); $("scene-toggle").remove(); return; }
  $("scene-toggle").onclick = () => show3d(!gs.show3d);
  // ?3d=0 starts with the 3D view off (software-rendered WebGL is heavy on small machines)
  show3d(new URLSearchParams(location.search).get("3d") !== "0");
}

function show3d(on) {
  const f = $("scene3d");
  if (!f) return;
  gs.show3d = on;
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  f.hidden = !on;
  f.src = on ? "/viser/?websocket=" + encodeURIComponent(proto + "//" + location.host + "/viser-ws") : "about:blank";
  $("scene-toggle").textContent = on ? "Hide 3D" : "Show 3D";
  $("scene-info").textContent = on ? "viser " + (gs.session.viser_version || "") : "(hidden)";
}
window.gsShow3d = show3d;

let rpStatus = null;
function setupTimeline() {
  $("rp-play").onclick = () => api("/api/replay/play", { method: "POST" });
  $("rp-pause").onclick = () => api("/api/replay/pause", { method: "POST" });
  $("rp-back").onclick = () => api("/api/replay/step", { method: "POST", body: JSON.stringify({ n_frames: -1 }) });
  $("rp-fwd").onclick = () => api("/api/replay/step", { method: "POST", body: JSON.stringify({ n_frames: 1 }) });
  $("rp-speed").onchange = (e) => api("/api/replay/speed", { method: "POST", body: JSON.stringify({ speed: Number(e.target.value) }) });
  $("rp-slider").onchange = (e) => {
    if (!rpStatus) return;
    const lo = BigInt(rpStatus.start_ns), hi = BigInt(rpStatus.end_ns);
    const t = lo + ((hi - lo) * BigInt(e.target.value)) / 1000n;
    api("/api/replay/seek", { method: "POST", body: JSON.stringify({ t_ns: t.toString() }) });  // a string: ns exceed 2**53
  };
  api("/api/replay/events").then((r) => {
    if (!r.ok) return;
    gs.replayEvents = r.body.events;
    drawEvents();
  });
}

function drawEvents() {
  if (!rpStatus || !gs.replayEvents) return;
  const lo = Number(rpStatus.start_ns) / 1e6, hi = Number(rpStatus.end_ns) / 1e6, box = $("rp-events");
  box.innerHTML = "";
  for (const e of gs.replayEvents) {
    const s = document.createElement("span");
    s.style.left = ((Number(e.t_ns) / 1e6 - lo) / Math.max(hi - lo, 1)) * 100 + "%";
    s.title = e.kind + ": " + e.text;
    box.appendChild(s);
  }
}

function onReplay(msg) {
  if (!msg.status) return;
  const first = !rpStatus;
  rpStatus = msg.status;
  const lo = Number(rpStatus.start_ns) / 1e6, hi = Number(rpStatus.end_ns) / 1e6, pos = Number(rpStatus.position_ns) / 1e6;
  if (document.activeElement !== $("rp-slider")) $("rp-slider").value = Math.round(((pos - lo) / Math.max(hi - lo, 1)) * 1000);
  $("rp-pos").textContent = ((pos - lo) / 1000).toFixed(2) + " / " + ((hi - lo) / 1000).toFixed(2) + " s · " +
    (rpStatus.playing ? "playing" : "paused") + " ×" + rpStatus.speed;
  if (first) drawEvents();
}

init();

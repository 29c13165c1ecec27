// sewerdrone ground station page: plain JS, no build step.
// Frames come as binary websocket messages ("GSF1" | u32 header length | JSON header | JPEG), state and
// detections as JSON. The newest frame wins everywhere and is drawn at once: its overlay comes from
// the detections of the same stamp, or, until those arrive, from the latest detections, labelled with
// their age (stamps travel as decimal strings: ns do not fit a JS number).
// Link truth: when the websocket is down, silent, or the drone's link or heartbeat is stale, every live
// value is greyed, a red LINK LOST banner gives the age of what is shown, and the title says so.
"use strict";

const $ = (id) => document.getElementById(id);
const gs = (window.gs = {
  draws: [],          // {drone, stamp, stamp_ms, drawn_ms}: the latency hook read by tests and the bench
  clicks: [],         // {rtt_ms, accepted, reason}
  acks: [],           // command results
  frames: 0,          // tracking frames drawn
  received: 0,        // tracking frames received (more than drawn: the newest wins while one decodes)
  lastOverlay: null,  // {stamp, candidates, manholes, confirmed, selected, exact, age_ms}
  session: null,
  drone: null,
  state: null,
  link: { stale: true, why: "connecting", age_s: null },
  show3d: false,
});
const nowMs = () => performance.timeOrigin + performance.now();
// Capture stamps are the drone's wall clock: a frame's drawn time is read from the same clock (the page's
// monotonic clock drifts from it when the system clock is stepped)
const wallMs = () => Date.now();

const HEARTBEAT_LIMIT_S = 2.0;      // autopilot heartbeat older than this: stale
const SILENCE_LIMIT_MS = 3000;      // no websocket message for this long: stale (the server ticks at 1 Hz)
const DESCENT_STATES = ["ALIGN", "DESCEND", "AT_BOTTOM", "ASCEND"];
const BAD_STATES = ["ABORT", "FAILSAFE"];

let ws = null;
let wsOpen = false, wsCloseCode = null, wsClosedMs = null;
let lastMsgMs = 0;           // last websocket message of any kind
let lastDataMs = 0;          // last message carrying the drone's data (state/frame)
let currentFrame = null;     // {hdr, bitmap}
let pendingFrame = null;     // newest undecoded {hdr, blob}
let tofFrame = null, pendingTof = null, decodingTof = false;
const detsByStamp = new Map();
let latestDet = null;        // {stamp, stamp_ms, data}
let plan = null;
let target = null;           // last accepted TargetReply (goal)
let lastClick = null;        // {u, v, accepted|null, missionState}
let reconnectTimer = null;
let lastMissionState = null;
let summaryShownFor = null;

// ------------------------------------------------------------------------------------------
// session, drones, websocket
// ------------------------------------------------------------------------------------------

function toLogin() { if (!location.pathname.startsWith("/login")) location.href = "/login?expired=1"; }

async function api(path, opts = {}) {
  const r = await fetch(path, Object.assign({ credentials: "same-origin", headers: { "Content-Type": "application/json" } }, opts));
  let body = null;
  try { body = await r.json(); } catch (e) { body = { detail: r.statusText }; }
  if (r.status === 401) toLogin();   // the token was rejected (the ground station restarted with a new one)
  return { status: r.status, ok: r.ok, body };
}

async function init() {
  const s = await api("/api/session");
  gs.session = s.body;
  if (s.body.role === "none") { toLogin(); return; }
  $("role-badge").textContent = s.body.role;
  if (s.body.role !== "operator") document.querySelectorAll("button[data-cmd]").forEach((b) => (b.disabled = true));
  if (s.body.replay) {
    document.body.classList.add("replay");
    $("replay-badge").classList.remove("hidden");
    $("timeline-panel").hidden = false;
    document.querySelectorAll("button[data-cmd]").forEach((b) => { b.disabled = true; b.title = "replaying: commands are disabled"; });
    $("target-status").textContent = "Replay: the clicks of the recorded mission are in the Events panel.";
    setupTimeline();
  }
  const params = new URLSearchParams(location.search);
  gs.drone = params.get("drone") || (s.body.drones.length ? s.body.drones[0] : null);
  applyRights();
  setup3d();
  connect();
  setInterval(renderLink, 250);
}

function connect() {
  if (ws) { ws.onclose = null; ws.close(); }
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const q = gs.drone ? "?drone=" + encodeURIComponent(gs.drone) : "";
  ws = new WebSocket(proto + "//" + location.host + "/ws/live" + q);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => {
    wsOpen = true; wsCloseCode = null;
    $("ws-status").textContent = gs.session && gs.session.replay ? "connected (replay)" : "live";
    renderLink();
  };
  ws.onclose = (ev) => {
    if (wsOpen || wsClosedMs === null) wsClosedMs = nowMs();
    wsOpen = false; wsCloseCode = ev.code;
    $("ws-status").textContent = "disconnected (" + ev.code + ") – retrying";
    renderLink();
    clearTimeout(reconnectTimer);
    // A refused handshake looks like 1006 in the browser: ask whether the token still works.
    checkSession().finally(() => { reconnectTimer = setTimeout(connect, 1000); });
  };
  ws.onmessage = (ev) => {
    lastMsgMs = nowMs();
    if (typeof ev.data === "string") onJson(JSON.parse(ev.data));
    else onBinary(ev.data);
  };
}

async function checkSession() {
  try {
    const r = await fetch("/api/session", { credentials: "same-origin" });
    if (!r.ok) return;
    const b = await r.json();
    if (b.role === "none") toLogin();
  } catch (e) { /* the ground station is down: keep retrying */ }
}

function selectDrone(id) {
  if (id === gs.drone) return;
  gs.drone = id;
  currentFrame = null; pendingFrame = null; tofFrame = null; plan = null; target = null; lastClick = null;
  latestDet = null; lastDataMs = 0; gs.state = null;
  detsByStamp.clear();
  const u = new URL(location.href); u.searchParams.set("drone", id); history.replaceState(null, "", u);
  clearCanvas($("camera")); clearCanvas($("tof"));
  applyRights();
  connect();
}

// In a fleet (docs/deployment.md §8) the session names the drones this ground station may command
// (may_command); the others are watch-only here, and the router refuses their commands anyway.
function mayCommand(id) {
  const mc = gs.session ? gs.session.may_command : null;
  return mc === null || mc === undefined || mc.includes(id);
}

function applyRights() {
  const s = gs.session || {};
  const watchOnly = !!gs.drone && !mayCommand(gs.drone);
  if (s.role === "operator" && !s.replay) {
    document.querySelectorAll("button[data-cmd]").forEach((b) => {
      if (b.dataset.shortcut === undefined) b.dataset.shortcut = b.title || "";
      b.disabled = watchOnly;
      b.title = watchOnly ? "watch only: this ground station may not command " + gs.drone : b.dataset.shortcut;
    });
  }
  const el = $("rights-status");
  el.hidden = !watchOnly;
  el.textContent = watchOnly ? "Watch only: this ground station's certificate may not command " + gs.drone + "." : "";
  document.body.classList.toggle("watch-only", watchOnly);
}

$("drone-select").addEventListener("change", (e) => selectDrone(e.target.value));

function onJson(msg) {
  switch (msg.type) {
    case "hello": if (!gs.drone && msg.drone) gs.drone = msg.drone; break;
    case "drones": onDrones(msg.drones); break;
    case "state": if (msg.drone === gs.drone) { lastDataMs = nowMs(); onState(msg); } break;
    case "detections": if (msg.drone === gs.drone) onDetections(msg); break;
    case "plan": if (msg.drone === gs.drone) { plan = msg.data; drawTof(); showPlan(); } break;
    case "replay": onReplay(msg); break;
  }
}

let droneEntry = null;
function onDrones(list) {
  const sel = $("drone-select");
  const ids = list.map((d) => d.drone_id);
  sel.innerHTML = "";
  for (const d of list) {
    const o = document.createElement("option");
    o.value = d.drone_id;
    o.textContent = d.drone_id + (d.alive ? "" : " (lost)") + (mayCommand(d.drone_id) ? "" : " · watch only");
    sel.appendChild(o);
  }
  if (!gs.drone && ids.length) { selectDrone(ids[0]); return; }
  if (gs.drone) sel.value = gs.drone;
  droneEntry = list.find((d) => d.drone_id === gs.drone) || null;
  applyRights();
  renderLink();
}

// ------------------------------------------------------------------------------------------
// link truth
// ------------------------------------------------------------------------------------------

function linkProblem() {
  const now = nowMs();
  const replay = gs.session && gs.session.replay;
  const shownAge = () => (lastDataMs ? (now - lastDataMs) / 1000 : null);
  if (!wsOpen) return { why: "no connection to the ground station" + (wsCloseCode ? " (" + wsCloseCode + ")" : ""), age_s: shownAge() };
  if (now - lastMsgMs > SILENCE_LIMIT_MS) return { why: "the ground station went silent", age_s: (now - lastMsgMs) / 1000 };
  if (!gs.drone) return { why: "no drone on the link", age_s: null };
  const s = gs.state;
  const alive = s ? s.link.alive : (droneEntry ? droneEntry.alive : false);
  if (!alive) {
    const lost = s && s.link.lost_for_s !== null ? s.link.lost_for_s : (s ? s.link.last_message_age_s : null);
    return { why: droneEntry || s ? (replay ? "the log has no link here" : "drone link lost") : "no drone yet", age_s: lost };
  }
  const v = s && s.vehicle;
  if (v) {
    const hb = v.heartbeat_age_total_s;
    if (!v.connected) return { why: "autopilot disconnected", age_s: hb };
    if (hb !== null && hb > HEARTBEAT_LIMIT_S) return { why: "autopilot heartbeat stale", age_s: hb };
  }
  return null;
}

function renderLink() {
  const p = linkProblem();
  const stale = !!p;
  gs.link = { stale, why: p ? p.why : "", age_s: p ? p.age_s : null };
  document.body.classList.toggle("stale", stale);
  const banner = $("link-banner");
  const replay = gs.session && gs.session.replay;
  const b = $("link-badge");
  if (stale) {
    const age = p.age_s === null || p.age_s === undefined ? "" : " · shown values " + fmt(p.age_s, 1) + " s old";
    banner.textContent = (replay ? "LOG: LINK LOST — " : "LINK LOST — ") + p.why + age;
    banner.hidden = false;
    b.textContent = !gs.drone && wsOpen ? "NO DRONE" : (replay ? "LOG: NO LINK" : "LINK LOST");
    b.className = "badge bad";
    $("h-link").textContent = p.why; $("h-link").className = "bad";
    document.title = "LINK LOST " + (p.age_s !== null && p.age_s !== undefined ? fmt(p.age_s, 0) + " s " : "") + "· sewerdrone";
  } else {
    banner.hidden = true;
    b.textContent = replay ? "LOG: LINK UP" : "LINK OK";
    b.className = "badge ok";
    const nodes = (gs.state && gs.state.link.nodes) || (droneEntry && droneEntry.nodes) || [];
    $("h-link").textContent = "alive (" + nodes.join(", ") + ")"; $("h-link").className = "ok";
    const ms = gs.state && gs.state.mission ? gs.state.mission.state : "";
    document.title = (gs.drone || "") + (ms ? " " + ms : "") + " · sewerdrone";
  }
}

// ------------------------------------------------------------------------------------------
// frames
// ------------------------------------------------------------------------------------------

function onBinary(buf) {
  const dv = new DataView(buf);
  if (buf.byteLength < 8 || dv.getUint8(0) !== 0x47 || dv.getUint8(1) !== 0x53) return;  // "GS"
  const n = dv.getUint32(4, true);
  const hdr = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, n)));
  if (hdr.drone !== gs.drone) { if (hdr.camera === "tracking") ackFrame(); return; }
  lastDataMs = nowMs();
  const blob = new Blob([new Uint8Array(buf, 8 + n)], { type: "image/jpeg" });
  if (hdr.camera === "tracking") { gs.received++; show({ hdr, blob }); }
  else if (hdr.camera === "tof") { pendingTof = { hdr, blob }; pumpTof(); }
}

function isOlder(a, b) {
  // Live: never step back in time (a late frame); a jump back of more than 1 s is a restart.
  // Replay: seeks and steps go back on purpose, so frames are shown in the order they come.
  if (!b || (gs.session && gs.session.replay)) return false;
  const d = b.hdr.stamp_ms - a.hdr.stamp_ms;
  return d > 0 && d < 1000;
}

// Frames are decoded in parallel (up to MAX_DECODING at once: on a loaded machine each decode waits for
// a core, and one at a time would draw a fraction of the frames) and drawn in the order they arrived; a
// frame that finishes decoding after a newer one was drawn is dropped. Beyond MAX_DECODING the newest
// waiting frame wins.
const MAX_DECODING = 3;
let decodingN = 0, arrivals = 0;

// Each tracking frame is acknowledged once (drawn or dropped): the ground station sends the next ones
// only as fast as this page takes them, so no frame waits in a socket buffer to be drawn late.
function ackFrame() { if (ws && ws.readyState === 1) ws.send('{"type":"ack"}'); }

function show(f) {
  if (isOlder(f, currentFrame) || isOlder(f, pendingFrame)) { ackFrame(); return; }
  f.n = ++arrivals;
  if (decodingN >= MAX_DECODING) { if (pendingFrame) ackFrame(); pendingFrame = f; return; }
  decodeFrame(f);
}

async function decodeFrame(f) {
  decodingN++;
  try {
    const bitmap = await createImageBitmap(f.blob);
    if (f.hdr.drone !== gs.drone || (currentFrame && currentFrame.n > f.n)) { bitmap.close(); return; }
    if (currentFrame && currentFrame.bitmap) currentFrame.bitmap.close();
    currentFrame = { hdr: f.hdr, bitmap, n: f.n };
    drawCamera();
    gs.frames++;
    const rec = { drone: f.hdr.drone, stamp: f.hdr.stamp, stamp_ms: f.hdr.stamp_ms, drawn_ms: wallMs() };
    gs.draws.push(rec);
    // drawn = painted: the canvas reaches the screen with the next animation frame
    requestAnimationFrame(() => { rec.drawn_ms = wallMs(); });
    if (gs.draws.length > 5000) gs.draws.splice(0, 1000);
  } catch (e) { console.error(e); }
  finally {
    decodingN--;
    ackFrame();
    if (pendingFrame && decodingN < MAX_DECODING) { const p = pendingFrame; pendingFrame = null; decodeFrame(p); }
  }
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

function stampMs(stamp) { return Number(BigInt(stamp) / 1000n) / 1000; }

function onDetections(msg) {
  detsByStamp.set(msg.stamp, msg.data);
  if (detsByStamp.size > 64) detsByStamp.delete(detsByStamp.keys().next().value);
  const ms = stampMs(msg.stamp);
  if (!latestDet || ms >= latestDet.stamp_ms || (gs.session && gs.session.replay)) latestDet = { stamp: msg.stamp, stamp_ms: ms, data: msg.data };
  if (currentFrame && currentFrame.hdr.stamp === msg.stamp) drawCamera();   // the shown frame's own overlay arrived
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
  let det = detsByStamp.get(h.stamp), exact = !!det, ageMs = 0, detStamp = det ? h.stamp : null;
  if (!det && latestDet) {     // this frame's detections are not here (yet): the latest ones, with their age
    ageMs = h.stamp_ms - latestDet.stamp_ms;
    if (Math.abs(ageMs) <= 2000) { det = latestDet.data; detStamp = latestDet.stamp; } else ageMs = 0;
  }
  let info = h.undistorted ? "undistorted" : "raw (no camera info)";
  if (det) {
    x.save();
    if (!exact) x.globalAlpha = 0.75;
    x.lineWidth = 1; x.strokeStyle = "rgba(0,220,255,0.8)";
    for (const e of det.candidates) { ellipsePath(x, e); x.stroke(); }
    const selected = det.selected_track_id || (target ? target.track_id : 0);
    let confirmed = 0;
    const placed = [];
    for (const mh of det.manholes) {
      const e = mh.ellipse;
      x.lineWidth = mh.confirmed ? 3 : 2;
      x.setLineDash(mh.confirmed ? [] : [6, 4]);
      x.strokeStyle = mh.track_id && mh.track_id === selected ? "#ff3030" : (mh.confirmed ? "#ff40d0" : "#ffd000");
      ellipsePath(x, e); x.stroke(); x.setLineDash([]);
      if (mh.confirmed) confirmed++;
      const label = "#" + mh.track_id + " ⌀" + Math.round(mh.diameter_m * 1000) + " mm " + Math.round(mh.confidence * 100) + "%";
      let ly = e.cy_px - e.b_px - 6;
      const lx = e.cx_px - e.a_px;
      while (placed.some((p) => Math.abs(p[0] - lx) < 120 && Math.abs(p[1] - ly) < 16)) ly -= 16;
      placed.push([lx, ly]);
      x.font = "bold 14px system-ui"; x.fillStyle = "#000"; x.fillText(label, lx + 1, ly + 1);
      x.fillStyle = mh.confirmed ? "#ff80e0" : "#ffe060"; x.fillText(label, lx, ly);
      if (mh.track_id && mh.track_id === selected) drawGoal(x, mh.center_px[0], mh.center_px[1]);
    }
    x.restore();
    gs.lastOverlay = { stamp: h.stamp, det_stamp: detStamp, candidates: det.candidates.length, manholes: det.manholes.length, confirmed, selected, exact, age_ms: ageMs };
    info += " · " + det.algorithm + " " + det.candidates.length + " candidates, " + det.manholes.length + " manholes";
    if (!exact) {
      info += " · overlay of an earlier frame (ms old on the image)";
      x.font = "bold 12px system-ui"; x.fillStyle = "rgba(0,0,0,0.6)"; x.fillRect(4, 4, 210, 18);
      const age = ageMs >= 0 ? "overlay " + Math.round(ageMs) + " ms old" : "overlay of a frame " + Math.round(-ageMs) + " ms later";
      x.fillStyle = "#ffd000"; x.fillText(age, 8, 17);
    }
    if (det.reason) info += " · " + det.reason;
  } else {
    gs.lastOverlay = Object.assign({}, gs.lastOverlay || {}, { stamp: h.stamp, exact: false, none: true });
    info += " · no detections";
  }
  if (lastClick) {
    x.strokeStyle = lastClick.accepted === null ? "#fff" : (lastClick.accepted ? "#3ccf6e" : "#ff4d4d");
    x.lineWidth = 2; x.beginPath(); x.arc(lastClick.u, lastClick.v, 6, 0, 2 * Math.PI); x.stroke();
  }
  const ci = $("cam-info");
  if (ci.textContent !== info) { ci.textContent = info; ci.title = info; }   // no layout per frame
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

function inDescent() {
  const mi = gs.state && gs.state.mission;
  if (!mi) return false;
  return DESCENT_STATES.includes(mi.state) || (mi.state === "HOLD" && DESCENT_STATES.includes(mi.previous));
}

function showPlan() {
  const el = $("plan-status");
  if (!plan) { el.textContent = "no descent plan"; el.className = "status dim"; return; }
  const n = (plan.intervals || []).filter((i) => i.accepted).length;
  const tail = " · " + n + "/" + (plan.intervals || []).length + " free-area centres · invalid " + Math.round((plan.invalid_fraction || 0) * 100) + "%";
  if (!inDescent()) {
    // outside the shaft the planner has nothing to plan: that is not a fault, nor the mission's HOLD
    el.textContent = "standby (plans in the shaft)" + (plan.ok ? " · plan ok" : " · " + (plan.reason || "")) + tail;
    el.className = "status dim";
  } else {
    el.textContent = (plan.ok ? "plan ok: " : "no plan: ") + (plan.reason || "") + tail;
    el.className = "status " + (plan.ok ? "ok" : "warn");
  }
  el.title = el.textContent;
}

// ------------------------------------------------------------------------------------------
// click → target request
// ------------------------------------------------------------------------------------------

const CLICK_HINT = "Click a manhole to inspect it.";

function resetClick(text) {
  lastClick = null;
  const st = $("target-status");
  st.textContent = text || CLICK_HINT; st.className = "status dim";
  drawCamera();
}

$("camera").addEventListener("click", async (ev) => {
  if (!currentFrame || !gs.drone) return;
  const c = $("camera"), r = c.getBoundingClientRect();
  const u = (ev.clientX - r.left) * (c.width / r.width), v = (ev.clientY - r.top) * (c.height / r.height);
  const status = $("target-status");
  if (gs.session.replay) { status.textContent = "replaying: commands are disabled"; status.className = "status warn"; return; }
  if (!mayCommand(gs.drone)) { status.textContent = "watch only: this ground station may not command " + gs.drone; status.className = "status warn"; return; }
  const t0 = nowMs();
  const click = (lastClick = { u, v, accepted: null, missionState: gs.state && gs.state.mission ? gs.state.mission.state : null });
  status.textContent = "asking " + gs.drone + " to inspect (" + u.toFixed(0) + ", " + v.toFixed(0) + ")…";
  status.className = "status dim";
  drawCamera();
  const res = await api("/api/drones/" + encodeURIComponent(gs.drone) + "/targets", {
    method: "POST",
    body: JSON.stringify({ pixel_uv: [u, v], image_stamp_ns: currentFrame.hdr.stamp }),
  });
  const rtt = nowMs() - t0;
  const accepted = !!(res.ok && res.body.accepted);
  gs.clicks.push({ rtt_ms: rtt, accepted, reason: res.body.reason || res.body.detail, status: res.status,
                  // for bench latency's split of the round trip (page, ground station, drone)
                  start_ms: t0 - performance.timeOrigin, drone_ms: res.body.rtt_ms });
  if (lastClick !== click) return;   // a newer click, or the mission moved on meanwhile
  if (accepted) {
    click.settleUntil = nowMs() + 1500;  // the state change an accepted click causes is not "moving on"
    target = res.body;
    click.accepted = true;
    const g = res.body.goal_m;
    status.textContent = "Accepted: manhole #" + res.body.track_id + (g ? " · goal (" + g.map((z) => z.toFixed(2)).join(", ") + ") m" : "");
    status.className = "status ok";
  } else {
    click.accepted = false;
    const reason = res.ok ? res.body.reason : (res.body.detail || ("HTTP " + res.status));
    status.textContent = "Rejected: " + reason;
    status.className = "status bad";
  }
  status.title = status.textContent;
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
  if (!mayCommand(gs.drone)) {
    el.textContent = cmd.toUpperCase() + " not sent: this ground station may not command " + gs.drone; el.className = "status warn";
    return;
  }
  el.textContent = cmd.toUpperCase() + " sent…"; el.className = "status dim";
  const t0 = nowMs();
  const res = await api("/api/drones/" + encodeURIComponent(gs.drone) + "/commands", { method: "POST", body: JSON.stringify({ command: cmd }) });
  const b = res.body || {};
  let text, cls;
  if (res.ok) {
    text = cmd.toUpperCase() + (b.accepted ? " accepted" : " rejected: " + b.reason) + (b.state ? " (state " + b.state + ")" : "");
    cls = b.accepted ? "ok" : "bad";
  } else { text = cmd.toUpperCase() + " refused: " + (b.detail || res.status); cls = "bad"; }
  el.textContent = text; el.className = "status " + cls; el.title = text;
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

function cell(text, cls) { const td = document.createElement("td"); td.textContent = text; td.title = text; if (cls) td.className = cls; return td; }

const TABLES_PERIOD_MS = 250;   // the tables are rebuilt at most 4 times a second: the camera comes first
let tablesMs = 0, tablesTimer = null, logKey = "";

function onState(s) {
  gs.state = s;
  const mi = s.mission;
  if (mi) {
    if (lastMissionState !== null && mi.state !== lastMissionState) onMissionMoved(mi);
    lastMissionState = mi.state;
    if (mi.state === "LANDED") showSummary(s); else if (summaryShownFor !== null && mi.state !== "LANDED") { summaryShownFor = null; $("summary").hidden = true; }
  }
  if (s.target && !target) target = s.target;
  renderLink();
  const wait = tablesMs + TABLES_PERIOD_MS - nowMs();
  if (wait <= 0) renderTables();
  else if (tablesTimer === null) tablesTimer = setTimeout(renderTables, wait);
}

function renderTables() {
  tablesTimer = null; tablesMs = nowMs();
  const s = gs.state;
  if (!s) return;
  const v = s.vehicle, mi = s.mission;
  if (v) {
    const hb = v.heartbeat_age_total_s;
    $("h-heartbeat").textContent = fmt(hb, 2) + " s" + (v.connected ? "" : " (autopilot disconnected)");
    $("h-heartbeat").className = hb > HEARTBEAT_LIMIT_S || !v.connected ? "bad" : "ok";
    $("h-mode").textContent = v.mode; $("mode-badge").textContent = "mode " + v.mode;
    $("h-armed").textContent = v.armed ? "ARMED" : "disarmed"; $("h-armed").className = v.armed ? "warn" : "";
    $("h-battery").textContent = fmt(v.battery_pct, 0) + " %" + (v.battery_v ? " · " + fmt(v.battery_v, 2) + " V" : "");
    $("h-battery").className = v.battery_pct < 25 ? "bad" : "";
    $("h-position").textContent = v.position_m.map((z) => fmt(z, 2)).join(", ") + " m";
  }
  if (mi) {
    $("h-mission").textContent = mi.state + " (from " + mi.previous + ")";
    $("h-reason").textContent = mi.reason || "—"; $("h-reason").title = mi.reason || "";
    const mb = $("mission-badge"); mb.textContent = mi.state;
    mb.className = "badge live " + (BAD_STATES.includes(mi.state) ? "bad" : ["HOLD"].includes(mi.state) ? "warn" : "ok");
  }
  const sb = $("streams-table").querySelector("tbody"); sb.innerHTML = "";
  for (const [k, st] of Object.entries(s.streams || {})) {
    const tr = document.createElement("tr");
    // a camera the mission rests (on the ground, in the shaft, ...) runs at its standby rate: said, not alarming
    tr.append(cell(k), cell(fmt(st.rate_hz) + (st.standby ? " · standby" : "")), cell(fmt(st.latency_ms)), cell(fmt(st.age_s, 2)));
    if (st.standby) tr.title = "the mission does not need this camera now: it runs at its standby rate";
    sb.appendChild(tr);
  }
  const nb = $("nodes-table").querySelector("tbody"); nb.innerHTML = "";
  for (const [node, h] of Object.entries(s.health || {})) {
    const standby = h.ok && /^standby/.test(h.detail || "");
    const tr = document.createElement("tr");
    const detail = h.detail + (h.streams && h.streams.length ? " · " + h.streams.map((x) => x.name + " " + fmt(x.rate_hz) + " Hz " + fmt(x.latency_ms) + " ms").join(", ") : "");
    tr.append(cell(node), cell(standby ? "standby" : h.ok ? "ok" : "FAULT", standby ? "dim" : h.ok ? "ok" : "bad"), cell(detail));
    nb.appendChild(tr);
  }
  showPlan();
  const log = s.log || [];
  const key = log.length + ":" + (log.length ? log[log.length - 1].header.stamp_ns : "");
  if (!(gs.session && gs.session.replay) && key !== logKey) {
    logKey = key;
    const ll = $("log-list"); ll.innerHTML = "";
    for (const e of (s.log || []).slice().reverse()) {
      const li = document.createElement("li");
      li.textContent = "[" + e.level + "] " + e.node + ": " + e.event + " – " + e.message;
      li.title = li.textContent;
      li.className = e.level === "error" ? "bad" : e.level === "warning" ? "warn" : "";
      ll.appendChild(li);
    }
  }
}

function onMissionMoved(mi) {
  // the click marker and its message belong to the state they were made in (or that they caused)
  if (lastClick && lastClick.settleUntil && nowMs() < lastClick.settleUntil) { lastClick.missionState = mi.state; return; }
  if (lastClick && lastClick.missionState !== mi.state) resetClick();
  else if (!lastClick && $("target-status").className !== "status dim") resetClick();
}

function showSummary(s) {
  const mi = s.mission, box = $("summary");
  const key = String(mi.header && mi.header.stamp_ns);
  if (summaryShownFor === key) return;
  summaryShownFor = key;
  const sm = s.summary || {};
  const dev = sm.deviations || [];
  const outcome = sm.outcome || (mi.reason || "landed");
  $("summary-outcome").textContent = outcome;
  $("summary-outcome").className = sm.ok === false ? "bad" : "ok";
  $("summary-depth").textContent = sm.depth_reached_m === null || sm.depth_reached_m === undefined ? "—" :
    fmt(sm.depth_reached_m, 2) + " m below the street" + (sm.reached_bottom ? " (bottom reached)" : "");
  $("summary-deviations").textContent = dev.length ? dev.length + ": " + dev.map((d) => d.state + " (" + d.reason + ")").join("; ") : "none";
  $("summary-duration").textContent = sm.duration_s ? fmt(sm.duration_s, 0) + " s" : "—";
  const a = $("summary-report");
  if (sm.report_url) { a.href = sm.report_url; a.hidden = false; $("summary-noreport").hidden = true; }
  else { a.hidden = true; $("summary-noreport").hidden = false; $("summary-noreport").textContent = sm.report_reason || "no report (the ground station is not recording)"; }
  box.hidden = false;
}
$("summary-close").addEventListener("click", () => { $("summary").hidden = true; });

// ------------------------------------------------------------------------------------------
// 3D view and replay timeline
// ------------------------------------------------------------------------------------------

const SHOW3D_KEY = "sewerdrone.show3d";

function setup3d() {
  const s = gs.session;
  if (!s.three_d) { $("scene-info").textContent = "(off: the ground station runs with --no-3d)"; $("scene3d").remove(); $("scene-toggle").remove(); return; }
  if (s.role !== "operator") { $("scene-info").textContent = "(operator only)"; $("scene3d").remove(); $("scene-toggle").remove(); return; }
  $("scene-toggle").onclick = () => { show3d(!gs.show3d); try { localStorage.setItem(SHOW3D_KEY, gs.show3d ? "1" : "0"); } catch (e) {} };
  // ?3d=0 / ?3d=1 choose for this tab; otherwise the operator's last choice (remembered), on by default
  const q = new URLSearchParams(location.search).get("3d");
  let on = true;
  try { const mem = localStorage.getItem(SHOW3D_KEY); if (mem !== null) on = mem === "1"; } catch (e) {}
  if (q === "0" || q === "1") on = q === "1";
  show3d(on);
}

// The 3D view comes from the other name of this machine when there is one (127.0.0.1 ↔ localhost): a
// different site gets a renderer process of its own, so viser's loading and drawing never hold up this
// page's main thread (the camera). That frame has no cookie; it opens the 3D relay with a ticket.
function sceneHost() {
  const h = location.hostname;
  if (h === "127.0.0.1") return "localhost";
  if (h === "localhost") return "127.0.0.1";
  return null;   // another address: same site, same process
}

async function scene3dSrc() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const alt = sceneHost();
  if (!alt) return "/viser/?websocket=" + encodeURIComponent(proto + "//" + location.host + "/viser-ws");
  const r = await api("/api/scene/ticket", { method: "POST" });
  if (!r.ok) return "/viser/?websocket=" + encodeURIComponent(proto + "//" + location.host + "/viser-ws");
  const host = alt + (location.port ? ":" + location.port : "");
  return location.protocol + "//" + host + "/viser/?websocket=" +
    encodeURIComponent(proto + "//" + host + "/viser-ws?ticket=" + encodeURIComponent(r.body.ticket));
}

// Without a GPU (software WebGL: SwiftShader, llvmpipe) every 3D pixel is drawn by the CPU the camera
// and the ground station need: the 3D view then renders at half resolution (a quarter of the pixels).
const SOFTWARE_3D_DPR = 0.5;
let softwareGL = null;
function softwareWebGL() {
  if (softwareGL !== null) return softwareGL;
  softwareGL = false;
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (gl) {
      const info = gl.getExtension("WEBGL_debug_renderer_info");
      const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
      softwareGL = /swiftshader|llvmpipe|softpipe|software/i.test(name);
      const lose = gl.getExtension("WEBGL_lose_context");
      if (lose) lose.loseContext();
    }
  } catch (e) { /* no WebGL at all: the 3D view will say so itself */ }
  return softwareGL;
}

let scene3dUrl = null;
async function show3d(on) {
  const f = $("scene3d");
  if (!f) return;
  gs.show3d = on;
  f.hidden = !on;
  $("scene-toggle").textContent = on ? "Hide 3D" : "Show 3D";
  $("scene-info").textContent = on ? "viser " + (gs.session.viser_version || "") + " · renders on change" +
    (softwareWebGL() ? " · software WebGL: half resolution" : "") : "(hidden)";
  if (on && !scene3dUrl) scene3dUrl = (await scene3dSrc()) + (softwareWebGL() ? "&fixedDpr=" + SOFTWARE_3D_DPR : "");
  if (gs.show3d !== on) return;   // toggled again meanwhile
  const src = on ? scene3dUrl : "about:blank";
  if (f.getAttribute("src") !== src) f.src = src;
}
window.gsShow3d = show3d;

let rpStatus = null, rpLastPos = null;
function seekTo(tNs) {
  return api("/api/replay/seek", { method: "POST", body: JSON.stringify({ t_ns: String(tNs) }) });  // a string: ns exceed 2**53
}

function setupTimeline() {
  $("rp-play").onclick = () => api("/api/replay/play", { method: "POST" });
  $("rp-pause").onclick = () => api("/api/replay/pause", { method: "POST" });
  $("rp-back").onclick = () => api("/api/replay/step", { method: "POST", body: JSON.stringify({ n_frames: -1 }) });
  $("rp-fwd").onclick = () => api("/api/replay/step", { method: "POST", body: JSON.stringify({ n_frames: 1 }) });
  $("rp-speed").onchange = (e) => api("/api/replay/speed", { method: "POST", body: JSON.stringify({ speed: Number(e.target.value) }) });
  $("rp-slider").onchange = (e) => {
    if (!rpStatus) return;
    const lo = BigInt(rpStatus.start_ns), hi = BigInt(rpStatus.end_ns);
    seekTo(lo + ((hi - lo) * BigInt(e.target.value)) / 1000n);
  };
  loadReplayEvents();
  setInterval(loadReplayEvents, 5000);   // a log still being written grows
}

function loadReplayEvents() {
  api("/api/replay/events").then((r) => {
    if (!r.ok) return;
    gs.replayEvents = r.body.events;
    drawEvents();
    fillReplayEvents();
  });
}

function drawEvents() {
  if (!rpStatus || !gs.replayEvents) return;
  const lo = BigInt(rpStatus.start_ns), span = Number(BigInt(rpStatus.end_ns) - lo) || 1, box = $("rp-events");
  box.innerHTML = "";
  for (const e of gs.replayEvents) {
    const s = document.createElement("button");
    s.className = "mark " + (e.kind || "");
    s.style.left = (Number(BigInt(e.t_ns) - lo) / span) * 100 + "%";
    s.title = e.kind + ": " + e.text + " (click to jump here)";
    s.dataset.t = String(e.t_ns);
    s.onclick = (ev) => { ev.stopPropagation(); seekTo(e.t_ns); };
    box.appendChild(s);
  }
}

function fillReplayEvents() {
  // the Events panel plays along: the events up to the replay's position, newest first, each a jump
  if (!rpStatus || !gs.replayEvents) return;
  const pos = BigInt(rpStatus.position_ns), lo = BigInt(rpStatus.start_ns);
  const shown = gs.replayEvents.filter((e) => BigInt(e.t_ns) <= pos);
  const ll = $("log-list");
  if (ll.dataset.n === String(shown.length) && ll.dataset.total === String(gs.replayEvents.length)) return;
  ll.dataset.n = String(shown.length); ll.dataset.total = String(gs.replayEvents.length);
  ll.innerHTML = "";
  for (const e of shown.slice().reverse()) {
    const li = document.createElement("li");
    li.textContent = "+" + (Number(BigInt(e.t_ns) - lo) / 1e9).toFixed(1) + " s " + e.kind + ": " + e.text;
    li.title = "click to jump here";
    li.className = "jump " + (["abort", "collision", "error", "failsafe"].includes(e.kind) ? "bad" : e.kind === "hold" ? "warn" : "");
    li.onclick = () => seekTo(e.t_ns);
    ll.appendChild(li);
  }
}

function onReplay(msg) {
  if (!msg.status) return;
  const first = !rpStatus;
  rpStatus = msg.status;
  const lo = Number(rpStatus.start_ns) / 1e6, hi = Number(rpStatus.end_ns) / 1e6, pos = Number(rpStatus.position_ns) / 1e6;
  if (rpLastPos !== null && pos < rpLastPos - 1) {
    // a seek back: what the page drew later is not true at this moment
    target = null; lastClick = null; latestDet = null; detsByStamp.clear(); plan = null; showPlan();
  }
  rpLastPos = pos;
  if (document.activeElement !== $("rp-slider")) $("rp-slider").value = Math.round(((pos - lo) / Math.max(hi - lo, 1)) * 1000);
  $("rp-pos").textContent = ((pos - lo) / 1000).toFixed(2) + " / " + ((hi - lo) / 1000).toFixed(2) + " s · " +
    (rpStatus.playing ? "playing" : "paused") + " ×" + rpStatus.speed;
  if (first) drawEvents();
  fillReplayEvents();
}

init();

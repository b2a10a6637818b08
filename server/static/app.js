// ArmTrack live page: the WebSocket stream for the joints, REST polling for the rest.
// Plain JavaScript, no build step, nothing loaded from elsewhere.
"use strict";

const STREAM_RATE_HZ = 15;   // what the browser asks of /v1/stream (?max_rate_hz)
const POLL_MS = 1000;        // cameras, health, stats
const WINDOW_S = 10;         // plotted history, seconds of the poses' timestamps
const TOKEN_KEY = "armtrack_token";
const DRAW_MS = 200;         // plot refresh

const state = {
  token: sessionStorage.getItem(TOKEN_KEY) || "",
  info: null,
  ws: null,
  retryMs: 500,
  series: {},        // joint -> [{t, p: [x, y, z] mm, s: [sx, sy, sz] mm or null}]
  shown: 0,          // stream messages shown, for the rate
  rateT0: performance.now(),
  dirty: false,
  polling: null,
  drawing: null,
};

const $ = (id) => document.getElementById(id);

class AuthError extends Error {}

function headers() {
  return state.token ? { Authorization: "Bearer " + state.token } : {};
}

async function api(path, alsoOk = []) {
  const r = await fetch(path, { headers: headers(), cache: "no-store" });
  if (r.status === 401) throw new AuthError("wrong or missing token");
  if (!r.ok && !alsoOk.includes(r.status)) throw new Error(path + ": HTTP " + r.status);
  return r.json();
}

// base64url without padding: a WebSocket subprotocol must be an HTTP token
function b64url(text) {
  const bytes = new TextEncoder().encode(text);
  let bin = "";
  bytes.forEach((b) => { bin += String.fromCharCode(b); });
  return btoa(bin).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
}

// an address the server gives as 127.0.0.1 is this page's host when the page came from elsewhere
function sameHost(url) {
  const loop = /^(127\.0\.0\.1|localhost|\[::1\])$/;
  if (loop.test(location.hostname)) return url;
  return url.replace(/\/\/(127\.0\.0\.1|localhost)(?=[:/])/g, "//" + location.hostname);
}

function setConn(text, cls) {
  const el = $("conn");
  el.textContent = text;
  el.className = "pill " + cls;
}

function showError(e) { $("error").textContent = e ? "Error: " + String(e.message || e) : ""; }

// ------------------------------------------------------------------ start-up and token
async function boot() {
  try {
    state.info = await api("/v1/info");
  } catch (e) {
    if (e instanceof AuthError) return askToken(state.token ? "the token was refused" : "");
    setConn("server unreachable", "bad");
    showError(e);
    setTimeout(boot, 2000);
    return;
  }
  $("auth").hidden = true;
  $("main").hidden = false;
  $("window-s").textContent = WINDOW_S;
  showLinks(state.info);
  connect();
  poll();
  state.polling = setInterval(poll, POLL_MS);
  // a timer, not requestAnimationFrame: that one stops in hidden tabs and headless browsers
  if (!state.drawing) state.drawing = setInterval(redraw, DRAW_MS);
}

function askToken(msg) {
  setConn("token required", "warn");
  $("main").hidden = true;
  $("auth").hidden = false;
  $("auth-msg").textContent = msg || "";
  $("token").focus();
}

$("auth-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  state.token = $("token").value;
  sessionStorage.setItem(TOKEN_KEY, state.token);
  boot();
});

function showLinks(info) {
  const rr = info.rerun || { mode: "off" };
  const link = $("rerun-link");
  if (rr.viewer_url) {
    link.href = sameHost(rr.viewer_url);
    link.hidden = false;
    $("rerun-note").textContent = "";
  } else {
    link.hidden = true;
    $("rerun-note").textContent = rr.mode === "off" ? "" : "Rerun: " + rr.mode + (rr.grpc_url ? " " + rr.grpc_url : "");
  }
  // a link cannot carry the Authorization header: fetch it and show the text
  $("metrics-link").onclick = (ev) => {
    if (!state.token) return;
    ev.preventDefault();
    fetch("/metrics", { headers: headers() }).then((r) => r.text()).then((t) => {
      window.open(URL.createObjectURL(new Blob([t], { type: "text/plain" })), "_blank");
    });
  };
}

// ------------------------------------------------------------------ the stream
function connect() {
  const scheme = location.protocol === "https:" ? "wss://" : "ws://";
  const protocols = ["armtrack"];
  if (state.token) protocols.push("bearer." + b64url(state.token));
  const ws = new WebSocket(scheme + location.host + "/v1/stream?max_rate_hz=" + STREAM_RATE_HZ, protocols);
  state.ws = ws;
  let opened = false;
  ws.onopen = () => { opened = true; state.retryMs = 500; setConn("live", "ok"); };
  ws.onmessage = (ev) => onPoses(JSON.parse(ev.data));
  ws.onclose = () => {
    setConn(opened ? "stream closed, reconnecting" : "stream refused, retrying", "bad");
    setTimeout(connect, state.retryMs);
    state.retryMs = Math.min(state.retryMs * 2, 5000);
  };
}

function mm(v) { return (1000 * v).toFixed(2); }

function sigmasMm(cov) {
  if (!cov) return null;
  return [0, 1, 2].map((i) => 1000 * Math.sqrt(Math.max(cov[i][i], 0)));
}

function onPoses(p) {
  $("frame").textContent = p.frame;
  $("timestamp").textContent = p.timestamp.toFixed(3);
  $("missing").textContent = p.missing_cameras && p.missing_cameras.length
    ? "missing cameras: " + p.missing_cameras.join(", ") : "";
  const body = $("joints").tBodies[0];
  const seen = new Set();
  for (const j of p.joints) {
    seen.add(j.name);
    const s = sigmasMm(j.covariance_m2);
    const row = rowFor(body, "joint", j.name, 9);
    setCells(row, [j.name, j.tag_id, mm(j.position_m[0]), mm(j.position_m[1]), mm(j.position_m[2]),
      s ? s.map((v) => v.toFixed(3)).join(" ") : "-", j.views.join(", "), j.method,
      j.reprojection_error_px.toFixed(3)]);
    row.classList.toggle("mono", j.method === "mono");
    const series = (state.series[j.name] = state.series[j.name] || []);
    series.push({ t: p.timestamp, p: j.position_m.map((v) => 1000 * v), s });
    while (series.length && series[0].t < p.timestamp - WINDOW_S) series.shift();
  }
  for (const row of Array.from(body.rows)) {  // a joint no camera saw is not shown with old numbers
    if (!seen.has(row.dataset.joint)) setCells(row, [row.dataset.joint, "", "-", "-", "-", "-", "not seen", "", ""]);
  }
  state.shown += 1;
  state.dirty = true;
}

function rowFor(body, kind, name, ncells) {
  let row = body.querySelector(`tr[data-${kind}="${CSS.escape(name)}"]`);
  if (!row) {
    row = body.insertRow();
    row.dataset[kind] = name;
    for (let i = 0; i < ncells; i++) row.insertCell();
  }
  return row;
}

function setCells(row, values) {
  values.forEach((v, i) => { row.cells[i].textContent = v === null || v === undefined ? "-" : String(v); });
}

// ------------------------------------------------------------------ polled parts
async function poll() {
  try {
    const [cams, health, stats] = await Promise.all([api("/v1/cameras"), api("/v1/health", [503]), api("/v1/stats")]);
    renderCameras(cams);
    renderHealth(health);
    renderStats(stats);
    showError(null);
  } catch (e) {
    if (e instanceof AuthError) {
      clearInterval(state.polling);
      if (state.ws) { state.ws.onclose = null; state.ws.close(); }
      return askToken("the token was refused");
    }
    showError(e);
  }
}

function fmt(v, digits) { return v === null || v === undefined ? "-" : Number(v).toFixed(digits); }

function renderCameras(cams) {
  const body = $("cameras").tBodies[0];
  const calib = $("calib").tBodies[0];
  for (const c of cams) {
    const row = rowFor(body, "camera", c.name, 8);
    setCells(row, [c.name, c.state, fmt(c.fps, 1), c.frames, c.failures, fmt(c.detect_ms, 1),
      fmt(c.last_frame_age_s, 2), c.last_error || ""]);
    row.cells[1].className = c.state === "running" ? "ok" : "bad";
    const crow = rowFor(calib, "camera", c.name, 4);
    setCells(crow, [c.name, fmt(c.reprojection_error_px, 3), fmt(c.pair_agreement_px, 3),
      c.calibration_suspect ? "SUSPECT" : "no"]);
    crow.cells[3].className = c.calibration_suspect ? "bad" : "ok";
  }
}

function renderHealth(h) {
  const el = $("health-status");
  el.textContent = `${h.status} (${h.cameras_running}/${h.cameras_total} cameras running)`;
  el.className = h.status === "ok" ? "ok" : "bad";
  const ul = $("warnings");
  ul.replaceChildren(...(h.warnings.length ? h.warnings : ["no calibration warnings"]).map((w) => {
    const li = document.createElement("li");
    li.textContent = w;
    li.className = h.warnings.length ? "bad" : "ok";
    return li;
  }));
}

function renderStats(s) {
  const lat = (d) => ["p50_ms", "p90_ms", "p99_ms", "max_ms"].filter((k) => k in d)
    .map((k) => `${k.replace("_ms", "")} ${d[k].toFixed(1)}`).join(", ");
  const rows = [
    ["frame sets per second", fmt(s.fps, 1)],
    ["frame sets", s.frame_sets],
    [`latency capture → fused (ms, last ${s.latency_window_s} s)`, lat(s.latency_ms)],
    [`latency capture → detections (ms, last ${s.latency_window_s} s)`, lat(s.detect_latency_ms)],
    ["fusion (ms per frame set)", fmt(s.fuse_ms, 2)],
    ["dropped frames", s.dropped_frames],
    ["frame sets with a missing camera", s.sets_with_missing_cameras],
    ["WebSocket clients / skipped messages / dropped clients",
      `${s.ws_clients} / ${s.ws_skipped_messages} / ${s.ws_dropped_clients}`],
    ["uptime (s)", fmt(s.uptime_s, 0)],
  ];
  const body = $("stats").tBodies[0];
  rows.forEach(([k, v]) => setCells(rowFor(body, "stat", k, 2), [k, v]));
}

// ------------------------------------------------------------------ plots
function redraw() {
  const now = performance.now();
  if (now - state.rateT0 > 2000) {
    $("msg-rate").textContent = (1000 * state.shown / (now - state.rateT0)).toFixed(1);
    state.shown = 0;
    state.rateT0 = now;
  }
  if (state.dirty) {
    state.dirty = false;
    for (const name of Object.keys(state.series)) drawJoint(name, state.series[name]);
  }
}

const AXES = [["x", "#d33"], ["y", "#2a2"], ["z", "#36c"]];

function canvasFor(name) {
  let c = document.querySelector(`canvas[data-joint="${CSS.escape(name)}"]`);
  if (!c) {
    const fig = document.createElement("figure");
    const cap = document.createElement("figcaption");
    cap.textContent = name;
    c = document.createElement("canvas");
    c.dataset.joint = name;
    c.width = 420;
    c.height = 240;
    fig.append(cap, c);
    $("plots").append(fig);
  }
  return c;
}

// three lanes (x, y, z), each scaled to its own range; time axis: the last WINDOW_S seconds
function drawJoint(name, series) {
  const c = canvasFor(name);
  const g = c.getContext("2d");
  const W = c.width, H = c.height, left = 64, right = 6, lane = H / 3;
  g.clearRect(0, 0, W, H);
  c.dataset.points = series.length;
  if (!series.length) return;
  const tEnd = series[series.length - 1].t;
  const tx = (t) => left + (W - left - right) * (1 - (tEnd - t) / WINDOW_S);
  g.font = "11px sans-serif";
  AXES.forEach(([label, colour], k) => {
    const top = k * lane + 4, bottom = (k + 1) * lane - 4;
    let lo = Infinity, hi = -Infinity;
    for (const q of series) {
      const e = q.s ? q.s[k] : 0;
      lo = Math.min(lo, q.p[k] - e);
      hi = Math.max(hi, q.p[k] + e);
    }
    const pad = Math.max((hi - lo) * 0.1, 0.5);
    lo -= pad; hi += pad;
    const ty = (v) => bottom - (bottom - top) * (v - lo) / (hi - lo);
    g.strokeStyle = "#ccc";
    g.strokeRect(left, top, W - left - right, bottom - top);
    g.fillStyle = "#333";
    g.fillText(`${label} (mm)`, 4, top + 11);
    g.fillText(hi.toFixed(1), 4, top + 24);
    g.fillText(lo.toFixed(1), 4, bottom - 2);
    g.strokeStyle = colour;
    g.globalAlpha = 0.35;  // error bars: ±1 sigma
    g.beginPath();
    for (const q of series) {
      if (!q.s) continue;
      const x = tx(q.t);
      g.moveTo(x, ty(q.p[k] - q.s[k]));
      g.lineTo(x, ty(q.p[k] + q.s[k]));
    }
    g.stroke();
    g.globalAlpha = 1;
    g.beginPath();
    series.forEach((q, i) => { const x = tx(q.t), y = ty(q.p[k]); if (i) g.lineTo(x, y); else g.moveTo(x, y); });
    g.stroke();
  });
  g.fillStyle = "#666";
  g.fillText(`-${WINDOW_S} s`, left, H - 2);
}

boot();

// The omgs viewer: pick a session, watch it live (trajectory, keyframes, latest frame and a render from its pose,
// tracking state), look around with a free camera, and ask (point and text queries).

import * as api from "./api.js";
import { OrbitCamera } from "./geometry.js";
import { TrajectoryPlot } from "./plot.js";
import { decodeGray16 } from "./png16.js";

const $ = (id) => document.getElementById(id);

const MOVING_SCALE = 0.25; // renders while the camera moves are this fraction of full size
const STILL_MS = 250; // full-size render once the camera has been still this long
const REFRESH_MS = 3000; // trajectory, keyframes and the session list are re-read this often
const SCALE_LEVELS = 4; // the engine's default semantics.scale_levels (the server answers 422 beyond the session's)

const state = {
  sessions: [],
  sid: null,
  info: null,
  abort: null, // AbortController of the selected session's event stream and timers
  traj: [], // [{t, T}] from /trajectory
  tail: [], // poses from events newer than the last /trajectory
  keyframes: [],
  K: null,
  camera: null,
  view: { inflight: false, dirty: false, moving: false, stillTimer: null, shown: null },
  latest: { inflight: false, due: false, url: null, renderUrl: null },
  overlay: null, // what the overlay canvas shows: {kind, ...}
};

const plotTop = new TrajectoryPlot($("traj-top"), "top");
const plot3d = new TrajectoryPlot($("traj-3d"), "3d");

// ------------------------------------------------------------------------------------------------ API key

function askKey(message) {
  const dlg = $("key-dialog");
  $("key-error").hidden = !message;
  $("key-error").textContent = message || "";
  $("key-input").value = "";
  if (!dlg.open) dlg.showModal();
  $("key-input").focus();
}

$("key-form").addEventListener("submit", (e) => {
  e.preventDefault();
  api.setApiKey($("key-input").value.trim());
  $("key-dialog").close();
  refreshSessions();
});
$("change-key").addEventListener("click", () => askKey());

// ------------------------------------------------------------------------------------------------ sessions

async function refreshSessions() {
  try {
    state.sessions = await api.listSessions();
  } catch (err) {
    if (err.status === 401) {
      $("conn").textContent = "no valid API key";
      askKey(api.apiKey() ? "The server did not accept this key." : "");
    } else {
      $("conn").textContent = `server unreachable: ${err.message}`;
    }
    return;
  }
  $("conn").textContent = `connected · ${state.sessions.length} session(s)`;
  const tbody = $("sessions").querySelector("tbody");
  tbody.replaceChildren(...state.sessions.map((s) => {
    const tr = document.createElement("tr");
    tr.dataset.sessionId = s.session_id;
    if (s.session_id === state.sid) tr.classList.add("selected");
    const backends = Object.entries(s.backends || {}).map(([k, v]) => `${k}: ${v}`).join(", ");
    for (const text of [s.name || s.session_id.slice(0, 8), s.state, s.frames_tracked, s.keyframes, s.gaussians, backends]) {
      const td = document.createElement("td");
      td.textContent = String(text);
      tr.append(td);
    }
    tr.addEventListener("click", () => selectSession(s.session_id));
    return tr;
  }));
  $("sessions-empty").hidden = state.sessions.length > 0;
  if (!state.sid && location.hash.length > 1) {
    const sid = decodeURIComponent(location.hash.slice(1));
    if (state.sessions.some((s) => s.session_id === sid)) selectSession(sid);
  }
}

$("refresh-sessions").addEventListener("click", refreshSessions);

async function selectSession(sid) {
  if (state.abort) state.abort.abort();
  const abort = new AbortController();
  Object.assign(state, { sid, abort, traj: [], tail: [], keyframes: [], camera: null, overlay: null });
  history.replaceState(null, "", `#${encodeURIComponent(sid)}`);
  for (const tr of $("sessions").querySelectorAll("tbody tr")) tr.classList.toggle("selected", tr.dataset.sessionId === sid);
  $("session-panel").hidden = false;
  clearOverlay();
  $("ask-result").textContent = "Click the view to select what is under the pointer.";
  $("ask-result").className = "ask-result muted";
  try {
    state.info = await api.session(sid);
  } catch (err) {
    $("session-title").textContent = `session ${sid}: ${err.message}`;
    return;
  }
  const info = state.info;
  $("session-title").textContent = `${info.name || "session"} · ${info.session_id} · ${info.mode}`;
  state.K = info.intrinsics;
  if (state.K) $("view").style.aspectRatio = `${state.K.width} / ${state.K.height}`;
  showStatus({ ...info, fps: null, mapping_lag: Object.values(info.queue_depths || {}).reduce((a, b) => a + b, 0) });
  api.followEvents(sid, onEvent, (s) => { $("st-events").textContent = `events: ${s}`; }, abort.signal);
  const tick = async () => {
    if (abort.signal.aborted) return;
    await refreshMap();
    setTimeout(tick, REFRESH_MS);
  };
  await tick();
  scheduleLatest();
  if (!state.camera) await gotoLatestPose();
}

// ------------------------------------------------------------------------------------------------ live

function onEvent(kind, data) {
  if (kind === "status") {
    showStatus(data);
  } else if (kind === "pose") {
    $("st-tracking").textContent = data.status;
    const last = state.traj.length ? state.traj[state.traj.length - 1].t : -Infinity;
    if (data.T_wc && data.timestamp > last) {
      state.tail.push({ t: data.timestamp, T: data.T_wc });
      drawPaths();
    }
    scheduleLatest();
    if (!state.camera && data.T_wc) gotoLatestPose();
  } else if (kind === "keyframe") {
    refreshMap();
  }
}

function showStatus(s) {
  $("st-state").textContent = s.state;
  if (s.tracking_status) $("st-tracking").textContent = s.tracking_status;
  $("st-fps").textContent = s.fps == null ? "–" : s.fps.toFixed(1);
  $("st-lag").textContent = `${s.mapping_lag} queued`;
  $("st-frames").textContent = `${s.frames_tracked} tracked / ${s.frames_received}`;
  $("st-keyframes").textContent = s.keyframes;
  $("st-gaussians").textContent = s.gaussians;
}

let mapBusy = false;
async function refreshMap() {
  if (mapBusy || !state.sid) return;
  mapBusy = true;
  const sid = state.sid;
  try {
    const [traj, kfs, info] = await Promise.all([api.trajectory(sid), api.keyframes(sid), api.session(sid)]);
    if (sid !== state.sid) return;
    state.traj = traj;
    state.up = info.device?.gravity?.up ?? null; // the device's gravity, once frames carried it
    const last = traj.length ? traj[traj.length - 1].t : -Infinity;
    state.tail = state.tail.filter((p) => p.t > last);
    state.keyframes = kfs.keyframes;
    if (kfs.intrinsics) state.K = { ...state.K, ...kfs.intrinsics };
    drawPaths();
  } catch (err) {
    $("st-events").textContent = `map: ${err.message}`;
  } finally {
    mapBusy = false;
  }
}

function drawPaths() {
  const poses = state.traj.concat(state.tail);
  plotTop.set({ poses, keyframes: state.keyframes, K: state.K, up: state.up ?? null });
  plot3d.set({ poses, keyframes: state.keyframes, K: state.K, up: state.up ?? null });
}

/** The latest frame and a render from its pose: one request pair at a time, at most twice a second. */
function scheduleLatest() {
  const L = state.latest;
  if (L.inflight) { L.due = true; return; }
  L.inflight = true;
  L.due = false;
  const sid = state.sid;
  (async () => {
    try {
      const frame = await api.latestFrame(sid);
      if (sid !== state.sid) return URL.revokeObjectURL(frame.url);
      swapSrc($("latest-frame"), frame.url);
      $("latest-seq").textContent = `#${frame.seq}`;
      if (frame.T_wc && state.K) {
        const w = Math.min(state.K.width, 480), h = Math.round((state.K.height * w) / state.K.width);
        swapSrc($("latest-render"), await api.render(sid, frame.T_wc, w, h, "rgb"));
      }
    } catch (err) {
      $("latest-seq").textContent = err.status === 409 ? "(none yet)" : `(${err.message})`;
    } finally {
      await new Promise((r) => setTimeout(r, 500));
      L.inflight = false;
      if (L.due && sid === state.sid) scheduleLatest();
    }
  })();
}

function swapSrc(img, url) {
  const old = img.dataset.objectUrl;
  img.src = url;
  img.dataset.objectUrl = url;
  if (old) setTimeout(() => URL.revokeObjectURL(old), 1000);
}

// ------------------------------------------------------------------------------------------------ look around

let placing = false; // a camera placement is waiting for its orbit distance
async function gotoLatestPose() {
  const poses = state.traj.concat(state.tail);
  if (!poses.length || !state.K || placing) return;
  placing = true;
  try {
    const T = poses[poses.length - 1].T;
    const sid = state.sid;
    const distance = await orbitDistance(T);
    if (sid !== state.sid) return;
    state.camera = new OrbitCamera(T, distance);
  } finally {
    placing = false;
  }
  clearOverlay();
  requestView(false);
}

/** How far the free camera orbits: the median depth the map shows from pose T (1 when the map is empty there). */
async function orbitDistance(T) {
  try {
    const w = 64, h = Math.max(1, Math.round((64 * state.K.height) / state.K.width));
    const url = await api.render(state.sid, T, w, h, "depth");
    const buf = await (await fetch(url)).arrayBuffer();
    URL.revokeObjectURL(url);
    const { data } = await decodeGray16(buf);
    const d = Array.from(data).filter((v) => v > 0).sort((a, b) => a - b);
    return d.length ? d[d.length >> 1] / 1000 : 1;
  } catch (_) {
    return 1;
  }
}

$("to-latest").addEventListener("click", gotoLatestPose);
$("mode").addEventListener("change", () => requestView(false));
for (let i = 0; i < SCALE_LEVELS; i++) $("scale").append(new Option(String(i), String(i), false, i === SCALE_LEVELS - 1));

function viewSize(moving) {
  const s = moving ? MOVING_SCALE : 1;
  return [Math.max(16, Math.round(state.K.width * s)), Math.max(16, Math.round(state.K.height * s))];
}

/** Ask for a render of the free camera; while one is in flight only remember that another is needed. */
function requestView(moving) {
  const V = state.view;
  V.moving = moving;
  clearTimeout(V.stillTimer);
  if (moving) V.stillTimer = setTimeout(() => requestView(false), STILL_MS);
  if (V.inflight) { V.dirty = true; return; }
  if (!state.camera || !state.K) return;
  V.inflight = true;
  V.dirty = false;
  const T = state.camera.pose();
  const [w, h] = viewSize(moving);
  const mode = $("mode").value;
  const text = $("text-query").value.trim();
  (async () => {
    try {
      if (mode === "relevancy" && !text) throw new Error("relevancy needs a text query: type one and press ask");
      const url = await api.render(state.sid, T, w, h, mode, mode === "relevancy" ? text : null);
      const shown = mode === "depth" ? await colourDepth(url) : mode === "relevancy" ? await colourUnit(url) : url;
      await loadInto($("view-image"), shown);
      const img = $("view-image");
      Object.assign(img.dataset, { width: w, height: h, mode, full: moving ? "0" : "1" });
      img.dataset.renders = String(Number(img.dataset.renders || 0) + 1);
      V.shown = { T, w, h };
    } catch (err) {
      showAsk(err.message, true);
    } finally {
      V.inflight = false;
      if (V.dirty) requestView(V.moving);
    }
  })();
}

function loadInto(img, url) {
  return new Promise((resolve, reject) => {
    img.onload = () => resolve();
    img.onerror = () => reject(new Error("the render could not be shown"));
    swapSrc(img, url);
  });
}

async function toBlobUrl(canvas) {
  const blob = await new Promise((r) => canvas.toBlob(r, "image/png"));
  return URL.createObjectURL(blob);
}

/** 16-bit millimetre depth -> a colour image (near: yellow, far: dark blue; empty: black). */
async function colourDepth(url) {
  const buf = await (await fetch(url)).arrayBuffer();
  URL.revokeObjectURL(url);
  const { width, height, data } = await decodeGray16(buf);
  let lo = Infinity, hi = 0;
  for (const v of data) if (v > 0) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  const c = Object.assign(document.createElement("canvas"), { width, height });
  const ctx = c.getContext("2d");
  const img = ctx.createImageData(width, height);
  for (let i = 0; i < data.length; i++) {
    const v = data[i];
    const t = v > 0 ? 1 - (v - lo) / Math.max(1, hi - lo) : -1;
    const [r, g, b] = t < 0 ? [0, 0, 0] : ramp(t);
    img.data.set([r, g, b, 255], 4 * i);
  }
  ctx.putImageData(img, 0, 0);
  return toBlobUrl(c);
}

/** 8-bit relevancy in [0, 255] -> the same colour ramp. */
async function colourUnit(url, alpha = false) {
  const bmp = await createImageBitmap(await (await fetch(url)).blob());
  URL.revokeObjectURL(url);
  const c = Object.assign(document.createElement("canvas"), { width: bmp.width, height: bmp.height });
  const ctx = c.getContext("2d");
  ctx.drawImage(bmp, 0, 0);
  const img = ctx.getImageData(0, 0, c.width, c.height);
  for (let i = 0; i < img.data.length; i += 4) {
    const t = img.data[i] / 255;
    const [r, g, b] = ramp(t);
    img.data.set([r, g, b, alpha ? Math.round(200 * t) : 255], i);
  }
  ctx.putImageData(img, 0, 0);
  return alpha ? c : toBlobUrl(c);
}

function ramp(t) {
  // dark blue -> teal -> yellow
  const r = Math.round(255 * Math.min(1, Math.max(0, 2 * t - 0.6)));
  const g = Math.round(255 * Math.min(1, 0.15 + 0.85 * t));
  const b = Math.round(255 * Math.max(0, 0.55 - 0.55 * t));
  return [r, g, b];
}

// pointer input: one pointer orbits (right button or shift: pans), two pointers pinch-zoom and pan; a press that
// does not move is a click (a point query)
const view = $("view");
const pointers = new Map();
let press = null;
let pinch = null;

view.addEventListener("contextmenu", (e) => e.preventDefault());
view.addEventListener("pointerdown", (e) => {
  view.setPointerCapture(e.pointerId);
  pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
  press = pointers.size === 1 ? { x: e.clientX, y: e.clientY, moved: false, pan: e.button === 2 || e.shiftKey } : null;
});
view.addEventListener("pointermove", (e) => {
  const last = pointers.get(e.pointerId);
  if (!last || !state.camera) return;
  const now = { x: e.clientX, y: e.clientY };
  pointers.set(e.pointerId, now);
  const size = view.clientWidth || 1;
  if (pointers.size === 1 && press) {
    if (Math.hypot(now.x - press.x, now.y - press.y) > 4) press.moved = true;
    if (!press.moved) return;
    const dx = (now.x - last.x) / size, dy = (now.y - last.y) / size;
    if (press.pan) state.camera.pan(dx, dy); else state.camera.orbit(dx * 3, dy * 3);
  } else if (pointers.size === 2) {
    const [a, b] = [...pointers.values()];
    const d = Math.hypot(a.x - b.x, a.y - b.y);
    const mid = { x: (a.x + b.x) / 2, y: (a.y + b.y) / 2 };
    if (pinch) {
      state.camera.zoom(pinch.d / Math.max(1, d));
      state.camera.pan((mid.x - pinch.mid.x) / size, (mid.y - pinch.mid.y) / size);
    }
    pinch = { d, mid };
    if (press) press.moved = true;
  }
  view.classList.add("moving");
  clearOverlay();
  requestView(true);
});
function release(e) {
  pointers.delete(e.pointerId);
  if (pointers.size < 2) pinch = null;
  view.classList.remove("moving");
  if (e.type === "pointerup" && press && !press.moved && pointers.size === 0) pointQuery(e);
  if (pointers.size === 0) press = null;
}
view.addEventListener("pointerup", release);
view.addEventListener("pointercancel", release);
view.addEventListener("wheel", (e) => {
  e.preventDefault();
  if (!state.camera) return;
  state.camera.zoom(Math.exp(e.deltaY * 0.001));
  clearOverlay();
  requestView(true);
}, { passive: false });

// ------------------------------------------------------------------------------------------------ ask

function showAsk(message, error = false) {
  const box = $("ask-result");
  box.className = `ask-result${error ? " error" : ""}`;
  box.textContent = message;
}

function fmt(v) {
  return v ? `(${v.map((x) => x.toFixed(3)).join(", ")})` : "–";
}

function showResult(kind, res) {
  const box = $("ask-result");
  box.className = "ask-result";
  box.replaceChildren();
  const count = document.createElement("div");
  count.className = "count";
  count.id = "ask-count";
  count.dataset.count = String(res.count);
  count.textContent = `${res.count} Gaussians selected`;
  box.append(count, `${kind}\nmask: ${res.mask_pixels ?? 0} pixels\n3D box: ${fmt(res.bbox_min)} – ${fmt(res.bbox_max)}\n` +
    `centroid: ${fmt(res.centroid)}`);
  const boxArg = res.bbox_min && res.bbox_max ? [res.bbox_min, res.bbox_max] : null;
  plotTop.set({ box: boxArg });
  plot3d.set({ box: boxArg });
}

async function pointQuery(e) {
  if (!state.camera || !state.view.shown) return;
  const T = state.camera.pose();
  const [w, h] = viewSize(false);
  const r = $("view").getBoundingClientRect();
  const x = Math.min(w - 1, Math.max(0, Math.floor(((e.clientX - r.left) / r.width) * w)));
  const y = Math.min(h - 1, Math.max(0, Math.floor(((e.clientY - r.top) / r.height) * h)));
  const scale = Number($("scale").value);
  showAsk(`point query at (${x}, ${y}), scale ${scale}…`);
  try {
    const res = await api.query(state.sid, {
      point: { T_wc: T, x, y, scale }, view: { T_wc: T, width: w, height: h }, return_mask: true,
    });
    await drawMask(res.mask_png_base64, [255, 90, 30], { x: (x + 0.5) / w, y: (y + 0.5) / h });
    showResult(`point (${x}, ${y}) at scale ${scale}`, res);
  } catch (err) {
    showAsk(`${err.code}: ${err.message}`, true);
  }
}

$("text-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const text = $("text-query").value.trim();
  if (!text || !state.camera) return;
  const T = state.camera.pose();
  const [w, h] = viewSize(false);
  showAsk(`text query “${text}”…`);
  try {
    const res = await api.query(state.sid, { text, view: { T_wc: T, width: w, height: h }, return_mask: true });
    const rel = await colourUnit(await api.render(state.sid, T, w, h, "relevancy", text), true);
    clearOverlay();
    const ctx = overlayContext(w, h);
    ctx.drawImage(rel, 0, 0);
    $("view-overlay").dataset.kind = "relevancy";
    if (res.mask_png_base64) await drawMask(res.mask_png_base64, [255, 255, 255], null, false);
    showResult(`text “${text}”`, res);
  } catch (err) {
    clearOverlay();
    showAsk(err.status === 409 ? `The server cannot answer text queries: ${err.message}` : `${err.code}: ${err.message}`, true);
    $("ask-result").dataset.code = err.code || "";
  }
});

function overlayContext(w, h) {
  const c = $("view-overlay");
  if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
  return c.getContext("2d");
}

function clearOverlay() {
  const c = $("view-overlay");
  c.getContext("2d").clearRect(0, 0, c.width, c.height);
  delete c.dataset.kind;
  delete c.dataset.maskPixels;
}

/** Tint the mask (a white-on-black PNG) over the view; mark the clicked point. */
async function drawMask(b64, rgb, clicked, clear = true) {
  if (!b64) return;
  const bmp = await createImageBitmap(await (await fetch(`data:image/png;base64,${b64}`)).blob());
  const tmp = Object.assign(document.createElement("canvas"), { width: bmp.width, height: bmp.height });
  const tctx = tmp.getContext("2d");
  tctx.drawImage(bmp, 0, 0);
  const img = tctx.getImageData(0, 0, bmp.width, bmp.height);
  let n = 0;
  for (let i = 0; i < img.data.length; i += 4) {
    const on = img.data[i] > 127;
    n += on;
    img.data.set(on ? [...rgb, 150] : [0, 0, 0, 0], i);
  }
  tctx.putImageData(img, 0, 0);
  if (clear) clearOverlay();
  const ctx = overlayContext(bmp.width, bmp.height);
  ctx.drawImage(tmp, 0, 0);
  if (clicked) {
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = Math.max(1, bmp.width / 200);
    ctx.beginPath();
    ctx.arc(clicked.x * bmp.width, clicked.y * bmp.height, Math.max(3, bmp.width / 80), 0, 2 * Math.PI);
    ctx.stroke();
  }
  const c = $("view-overlay");
  c.dataset.kind = c.dataset.kind || "mask";
  c.dataset.maskPixels = String(n);
}

// ------------------------------------------------------------------------------------------------ downloads

$("dl-ply").addEventListener("click", () => state.sid && api.download(`/v1/sessions/${state.sid}/map?format=ply`, `${state.sid.slice(0, 8)}.ply`)
  .catch((err) => showAsk(`map: ${err.message}`, true)));
$("dl-tum").addEventListener("click", () => state.sid && api.download(`/v1/sessions/${state.sid}/trajectory?format=tum`, `${state.sid.slice(0, 8)}.tum`)
  .catch((err) => showAsk(`trajectory: ${err.message}`, true)));

// ------------------------------------------------------------------------------------------------ start

refreshSessions();
setInterval(refreshSessions, REFRESH_MS);

// The omgs REST and events API as the viewer uses it. The API key lives in sessionStorage (this tab only) and goes
// in the Authorization header of every request; it never appears in a URL.

const KEY_NAME = "omgs.apiKey";

export function apiKey() {
  return sessionStorage.getItem(KEY_NAME);
}

export function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY_NAME, key);
  else sessionStorage.removeItem(KEY_NAME);
}

export class ApiError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

function headers(extra = {}) {
  const h = { ...extra };
  const key = apiKey();
  if (key) h.Authorization = `Bearer ${key}`;
  return h;
}

async function failure(res) {
  let code = `http_${res.status}`;
  let message = res.statusText || `HTTP ${res.status}`;
  try {
    const body = await res.json();
    const d = body.detail;
    if (d && typeof d === "object" && !Array.isArray(d)) {
      code = d.code || code;
      message = d.message || message;
    } else if (typeof d === "string") {
      message = d;
    }
  } catch (_) {
    /* not JSON */
  }
  return new ApiError(res.status, code, message);
}

export async function request(method, path, { json, signal, accept } = {}) {
  const init = { method, headers: headers(accept ? { Accept: accept } : {}), signal };
  if (json !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(json);
  }
  const res = await fetch(path, init);
  if (!res.ok) throw await failure(res);
  return res;
}

export const getJSON = async (path, opts) => (await request("GET", path, opts)).json();
export const postJSON = async (path, json, opts) => (await request("POST", path, { ...opts, json })).json();

export async function listSessions() {
  return (await getJSON("/v1/sessions")).sessions;
}

export const session = (sid) => getJSON(`/v1/sessions/${encodeURIComponent(sid)}`);
export const keyframes = (sid) => getJSON(`/v1/sessions/${encodeURIComponent(sid)}/keyframes`);

/** The TUM trajectory as [{t, T}] with T a row-major 4x4 (16 numbers). */
export async function trajectory(sid) {
  const res = await request("GET", `/v1/sessions/${encodeURIComponent(sid)}/trajectory?format=tum`);
  return parseTum(await res.text());
}

export function parseTum(text) {
  const out = [];
  for (const line of text.split("\n")) {
    const v = line.trim().split(/\s+/).map(Number);
    if (v.length !== 8 || v.some((x) => !Number.isFinite(x))) continue;
    const [t, x, y, z, qx, qy, qz, qw] = v;
    out.push({ t, T: quatPose(x, y, z, qx, qy, qz, qw) });
  }
  return out;
}

function quatPose(x, y, z, qx, qy, qz, qw) {
  const n = Math.hypot(qx, qy, qz, qw) || 1;
  qx /= n; qy /= n; qz /= n; qw /= n;
  return [
    1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw), x,
    2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw), y,
    2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy), z,
    0, 0, 0, 1,
  ];
}

/** A render as an object URL (revoke it when done), with its size. */
export async function render(sid, T_wc, width, height, output = "rgb", text = null, signal = undefined) {
  const body = { T_wc, width, height, output };
  if (text) body.text = text;
  const res = await request("POST", `/v1/sessions/${encodeURIComponent(sid)}/render`, { json: body, signal });
  return URL.createObjectURL(await res.blob());
}

export const query = (sid, body) => postJSON(`/v1/sessions/${encodeURIComponent(sid)}/query`, body);

/** The newest tracked frame: {url (object URL), seq, T_wc (16 numbers or null)}. */
export async function latestFrame(sid) {
  const res = await request("GET", `/v1/sessions/${encodeURIComponent(sid)}/frames/latest`);
  const pose = res.headers.get("X-Omgs-T-Wc");
  return {
    url: URL.createObjectURL(await res.blob()),
    seq: Number(res.headers.get("X-Omgs-Seq")),
    T_wc: pose ? pose.split(",").map(Number) : null,
  };
}

/** Save a server file (PLY map, TUM trajectory) through the browser's download, with the key in a header. */
export async function download(path, filename) {
  const res = await request("GET", path);
  const url = URL.createObjectURL(await res.blob());
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

/**
 * Follow a session's server-sent events with fetch() (EventSource cannot send headers). Calls onEvent(kind, data)
 * for each event and onState("open" | "closed" | error message); reconnects after a drop until signal aborts.
 */
export async function followEvents(sid, onEvent, onState, signal) {
  while (!signal.aborted) {
    let retry = 2000;
    try {
      const res = await request("GET", `/v1/sessions/${encodeURIComponent(sid)}/events`, {
        signal, accept: "text/event-stream",
      });
      onState("open");
      const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
      let buf = "";
      let kind = "message";
      let data = [];
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += value;
        let nl;
        while ((nl = buf.indexOf("\n")) >= 0) {
          const line = buf.slice(0, nl).replace(/\r$/, "");
          buf = buf.slice(nl + 1);
          if (line === "") {
            if (data.length) onEvent(kind, JSON.parse(data.join("\n")));
            kind = "message";
            data = [];
          } else if (line.startsWith(":")) {
            continue;
          } else {
            const i = line.indexOf(":");
            const field = i < 0 ? line : line.slice(0, i);
            const val = i < 0 ? "" : line.slice(i + 1).replace(/^ /, "");
            if (field === "event") kind = val;
            else if (field === "data") data.push(val);
            else if (field === "retry" && Number(val) > 0) retry = Number(val);
          }
        }
      }
      onState("closed");
    } catch (err) {
      if (signal.aborted) return;
      onState(err.message || String(err));
      if (err instanceof ApiError && (err.status === 401 || err.status === 404)) return;
    }
    await new Promise((r) => setTimeout(r, retry));
  }
}

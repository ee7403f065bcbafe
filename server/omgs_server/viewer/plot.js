// The trajectory and the keyframe frusta on 2D canvases: a top view (looking down the world's "up": the device's
// gravity when the session has one, else -y of the OpenCV convention) and a 3D view with its own orbit (drag), zoom
// (wheel / pinch).

import { alignUp, frustum, position, sub, rotY, rotX, mul3, apply3 } from "./geometry.js";

const COLORS = { path: "#2b8cbe", latest: "#e34a33", frustum: "#31a354", box: "#d95f0e", grid: "#e6e6e6" };

function fitCanvas(canvas) {
  const r = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * r));
  const h = Math.max(1, Math.round(canvas.clientHeight * r));
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w;
    canvas.height = h;
  }
  return [w, h];
}

/** Bounds of the scene (every pose and frustum corner), as centre and radius. */
function bounds(points) {
  if (!points.length) return { centre: [0, 0, 0], radius: 1 };
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const p of points) for (let i = 0; i < 3; i++) { lo[i] = Math.min(lo[i], p[i]); hi[i] = Math.max(hi[i], p[i]); }
  const centre = lo.map((v, i) => (v + hi[i]) / 2);
  const radius = Math.max(1e-3, ...hi.map((v, i) => (v - lo[i]) / 2));
  return { centre, radius };
}

export class TrajectoryPlot {
  /** kind: "top" (orthographic, x to the right, z up the screen) or "3d" (perspective, orbitable). */
  constructor(canvas, kind) {
    this.canvas = canvas;
    this.kind = kind;
    this.poses = [];
    this.keyframes = [];
    this.K = null;
    this.box = null;
    this.up = null;
    this.align = alignUp(null); // world -> plot: the world's up onto the plots' -y
    this.yaw = 0.6;
    this.pitch = 0.5;
    this.zoom = 1;
    if (kind === "3d") this.#interact();
    new ResizeObserver(() => this.draw()).observe(canvas);
  }

  set({ poses, keyframes, K, box, up }) {
    if (up !== undefined) {
      this.up = up;
      this.align = alignUp(up);
      this.canvas.dataset.up = up ? up.map((v) => v.toFixed(3)).join(",") : "";
    }
    if (poses !== undefined) this.poses = poses;
    if (keyframes !== undefined) this.keyframes = keyframes;
    if (K !== undefined) this.K = K;
    if (box !== undefined) this.box = box;
    this.draw();
  }

  #interact() {
    const pointers = new Map();
    let pinch = null;
    this.canvas.addEventListener("pointerdown", (e) => {
      this.canvas.setPointerCapture(e.pointerId);
      pointers.set(e.pointerId, [e.clientX, e.clientY]);
    });
    this.canvas.addEventListener("pointermove", (e) => {
      const last = pointers.get(e.pointerId);
      if (!last) return;
      const now = [e.clientX, e.clientY];
      pointers.set(e.pointerId, now);
      if (pointers.size === 1) {
        this.yaw += (now[0] - last[0]) * 0.01;
        this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch + (now[1] - last[1]) * 0.01));
      } else if (pointers.size === 2) {
        const [a, b] = [...pointers.values()];
        const d = Math.hypot(a[0] - b[0], a[1] - b[1]);
        if (pinch) this.zoom = Math.max(0.1, Math.min(20, this.zoom * (d / pinch)));
        pinch = d;
      }
      this.draw();
    });
    const up = (e) => {
      pointers.delete(e.pointerId);
      if (pointers.size < 2) pinch = null;
    };
    this.canvas.addEventListener("pointerup", up);
    this.canvas.addEventListener("pointercancel", up);
    this.canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.zoom = Math.max(0.1, Math.min(20, this.zoom * Math.exp(-e.deltaY * 0.001)));
      this.draw();
    }, { passive: false });
  }

  /** world point -> [x, y] on the canvas, or null behind the plot camera. */
  #projector(w, h, centre, radius) {
    const s = (Math.min(w, h) / (2.4 * radius)) * this.zoom;
    if (this.kind === "top") {
      return (p) => [w / 2 + (p[0] - centre[0]) * s, h / 2 - (p[2] - centre[2]) * s];
    }
    // orbit camera around the centre; world "up" is -y (OpenCV)
    const R = mul3(rotX(-this.pitch), rotY(-this.yaw));
    const dist = 3 * radius;
    const f = Math.min(w, h) * 1.2 * this.zoom;
    return (p) => {
      const q = apply3(R, sub(p, centre));
      const z = dist - q[2];
      if (z <= 1e-6) return null;
      return [w / 2 + (f * q[0]) / z, h / 2 + (f * q[1]) / z];
    };
  }

  draw() {
    const [w, h] = fitCanvas(this.canvas);
    const ctx = this.canvas.getContext("2d");
    ctx.clearRect(0, 0, w, h);
    const A = (p) => apply3(this.align, p); // world -> plot coordinates (up is -y)
    const pts = this.poses.map((p) => A(position(p.T)));
    const kfPts = this.keyframes.map((k) => A(position(k.T_wc)));
    const { centre, radius } = bounds(pts.concat(kfPts));
    const size = radius * 0.15;
    const proj = this.#projector(w, h, centre, radius);
    const r = window.devicePixelRatio || 1;
    this.canvas.dataset.poses = String(this.poses.length);
    this.canvas.dataset.keyframes = String(this.keyframes.length);

    // a ground grid in the plane of the path (y = centre's y)
    ctx.strokeStyle = COLORS.grid;
    ctx.lineWidth = r;
    const step = Math.pow(10, Math.floor(Math.log10(radius)));
    for (let i = -5; i <= 5; i++) {
      for (const dir of [0, 2]) {
        const a = [...centre], b = [...centre];
        a[dir] += i * step; b[dir] += i * step;
        const other = dir === 0 ? 2 : 0;
        a[other] -= 5 * step; b[other] += 5 * step;
        line(ctx, proj(a), proj(b));
      }
    }
    // keyframe frusta
    if (this.K) {
      ctx.strokeStyle = COLORS.frustum;
      ctx.lineWidth = 1.2 * r;
      for (const kf of this.keyframes) {
        const { c, corners } = frustum(kf.T_wc, this.K, size);
        const pc = proj(A(c));
        const pk = corners.map((q) => proj(A(q)));
        for (let i = 0; i < 4; i++) {
          line(ctx, pc, pk[i]);
          line(ctx, pk[i], pk[(i + 1) % 4]);
        }
      }
    }
    // the path
    ctx.strokeStyle = COLORS.path;
    ctx.lineWidth = 2 * r;
    ctx.beginPath();
    let started = false;
    for (const p of pts) {
      const q = proj(p);
      if (!q) { started = false; continue; }
      if (started) ctx.lineTo(q[0], q[1]); else ctx.moveTo(q[0], q[1]);
      started = true;
    }
    ctx.stroke();
    ctx.fillStyle = COLORS.path;
    for (const p of pts) {
      const q = proj(p);
      if (q) ctx.fillRect(q[0] - r, q[1] - r, 2 * r, 2 * r);
    }
    if (pts.length) {
      const q = proj(pts[pts.length - 1]);
      if (q) {
        ctx.fillStyle = COLORS.latest;
        ctx.beginPath();
        ctx.arc(q[0], q[1], 4 * r, 0, 2 * Math.PI);
        ctx.fill();
      }
    }
    // the box of the last query
    if (this.box) {
      const [lo, hi] = this.box;
      const c = (i) => [i & 1 ? hi[0] : lo[0], i & 2 ? hi[1] : lo[1], i & 4 ? hi[2] : lo[2]];
      ctx.strokeStyle = COLORS.box;
      ctx.lineWidth = 2 * r;
      for (let i = 0; i < 8; i++) {
        for (const bit of [1, 2, 4]) if (!(i & bit)) line(ctx, proj(A(c(i))), proj(A(c(i | bit))));
      }
    }
    ctx.fillStyle = "#555";
    ctx.font = `${11 * r}px sans-serif`;
    const top = this.up ? "top view (looking down the device's gravity)" : "top view (x right, z up)";
    ctx.fillText(this.kind === "top" ? top : "3D (drag to orbit, wheel to zoom)", 6 * r, 14 * r);
  }
}

function line(ctx, a, b) {
  if (!a || !b) return;
  ctx.beginPath();
  ctx.moveTo(a[0], a[1]);
  ctx.lineTo(b[0], b[1]);
  ctx.stroke();
}


// Small 3D helpers. Poses are camera-to-world, row-major 4x4 arrays of 16 numbers, in the OpenCV camera convention
// the server uses (x right, y down, z forward).

export const position = (T) => [T[3], T[7], T[11]];
export const column = (T, j) => [T[j], T[4 + j], T[8 + j]];

export const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
export const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
export const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
export const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
export const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
export const norm = (a) => Math.hypot(a[0], a[1], a[2]);
export const unit = (a) => scale(a, 1 / (norm(a) || 1));

/** Rotation (3x3 row-major, 9 numbers) of a pose. */
export const rotation = (T) => [T[0], T[1], T[2], T[4], T[5], T[6], T[8], T[9], T[10]];

export function mul3(A, B) {
  const C = new Array(9).fill(0);
  for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) for (let k = 0; k < 3; k++) C[3 * i + j] += A[3 * i + k] * B[3 * k + j];
  return C;
}

export const apply3 = (R, v) => [
  R[0] * v[0] + R[1] * v[1] + R[2] * v[2],
  R[3] * v[0] + R[4] * v[1] + R[5] * v[2],
  R[6] * v[0] + R[7] * v[1] + R[8] * v[2],
];

export function rotX(a) {
  const c = Math.cos(a), s = Math.sin(a);
  return [1, 0, 0, 0, c, -s, 0, s, c];
}

export function rotY(a) {
  const c = Math.cos(a), s = Math.sin(a);
  return [c, 0, s, 0, 1, 0, -s, 0, c];
}

/**
 * The rotation (3x3 row-major) that turns the direction `up` into the plots' up, -y (the OpenCV world of a session
 * without a device). null or a zero vector: the identity.
 */
export function alignUp(up) {
  const n = up ? norm(up) : 0;
  if (!n) return [1, 0, 0, 0, 1, 0, 0, 0, 1];
  const u = scale(up, 1 / n), t = [0, -1, 0];
  const c = dot(u, t);
  if (c < -1 + 1e-9) return [1, 0, 0, 0, -1, 0, 0, 0, -1]; // up is +y: half a turn about x
  const v = cross(u, t);
  const K = [0, -v[2], v[1], v[2], 0, -v[0], -v[1], v[0], 0];
  const K2 = mul3(K, K);
  return [1, 0, 0, 0, 1, 0, 0, 0, 1].map((e, i) => e + K[i] + K2[i] / (1 + c));
}

export function pose(R, t) {
  return [R[0], R[1], R[2], t[0], R[3], R[4], R[5], t[1], R[6], R[7], R[8], t[2], 0, 0, 0, 1];
}

/** Camera corners of a frustum at depth d for intrinsics K ({fx, fy, cx, cy, width, height}), in the world. */
export function frustum(T, K, d) {
  const c = position(T);
  const R = rotation(T);
  const corners = [[0, 0], [K.width, 0], [K.width, K.height], [0, K.height]].map(([u, v]) =>
    add(c, apply3(R, [((u - K.cx) / K.fx) * d, ((v - K.cy) / K.fy) * d, d])));
  return { c, corners };
}

/**
 * A free camera that orbits a target: yaw about the start camera's up axis, pitch about its own right axis,
 * distance along its view axis; pan moves the target in the image plane. pose() is its camera-to-world.
 */
export class OrbitCamera {
  constructor(T_start, distance) {
    this.reset(T_start, distance);
  }

  reset(T_start, distance) {
    this.base = rotation(T_start);
    this.yaw = 0;
    this.pitch = 0;
    this.distance = distance;
    this.target = add(position(T_start), scale(column(T_start, 2), distance));
  }

  R() {
    return mul3(this.base, mul3(rotY(this.yaw), rotX(this.pitch)));
  }

  pose() {
    const R = this.R();
    const forward = [R[2], R[5], R[8]];
    return pose(R, sub(this.target, scale(forward, this.distance)));
  }

  orbit(dx, dy) {
    this.yaw += dx;
    this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch - dy));
  }

  pan(dx, dy) {
    const R = this.R();
    const s = this.distance;
    this.target = add(this.target, add(scale([R[0], R[3], R[6]], -dx * s), scale([R[1], R[4], R[7]], -dy * s)));
  }

  zoom(factor) {
    this.distance = Math.max(1e-3, this.distance * factor);
  }
}

// Pinhole camera in volume coordinates, as client/camera.py: the box [0,nx]x[0,ny]x[0,nz], z up.
// Also the geometry of Algorithm 1 shared with client/lighting.py (LightGeometry, major_axis).

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
export const unit = (a) => { const n = norm(a); return [a[0] / n, a[1] / n, a[2] / n]; };

/** Axis (0 x, 1 y, 2 z) with the largest |component|; ties go to z, then y, then x (lighting.py AXIS_PREFERENCE). */
export function majorAxis(v) {
  const m = v.map(Math.abs);
  const best = Math.max(...m);
  return [2, 1, 0].find((a) => m[a] === best);
}

export class Camera {
  constructor(eye, target, fovY = 45, near = 0.05, far = 10000) {
    this.eye = eye;
    this.target = target;
    this.up = [0, 0, 1];
    this.fovY = fovY;
    this.near = near;
    this.far = far;
  }

  /** Looking at `center` from `distance` at azimuth/elevation in degrees (azimuth 0: from +x). */
  static orbit(center, distance, azimuth, elevation, fovY = 45) {
    const az = (azimuth * Math.PI) / 180;
    const el = (elevation * Math.PI) / 180;
    const eye = [center[0] + distance * Math.cos(el) * Math.cos(az), center[1] + distance * Math.cos(el) * Math.sin(az),
      center[2] + distance * Math.sin(el)];
    return new Camera(eye, center.slice(), fovY);
  }

  get forward() { return unit(sub(this.target, this.eye)); }

  basis() {
    const f = this.forward;
    const right = unit(cross(f, this.up));
    return [right, cross(right, f), f];
  }

  /** Clip-from-volume matrix, column-major for uniformMatrix4fv (OpenGL conventions). */
  viewProjection(width, height) {
    const [r, u, f] = this.basis();
    const e = this.eye;
    const th = Math.tan((this.fovY * Math.PI) / 360);
    const n = this.near, fa = this.far;
    const view = [
      [r[0], r[1], r[2], -dot(r, e)],
      [u[0], u[1], u[2], -dot(u, e)],
      [-f[0], -f[1], -f[2], dot(f, e)],
      [0, 0, 0, 1],
    ];
    const proj = [
      [1 / ((th * width) / height), 0, 0, 0],
      [0, 1 / th, 0, 0],
      [0, 0, -(fa + n) / (fa - n), (-2 * fa * n) / (fa - n)],
      [0, 0, -1, 0],
    ];
    const out = new Float32Array(16);
    for (let i = 0; i < 4; i++) {
      for (let j = 0; j < 4; j++) {
        let s = 0;
        for (let k = 0; k < 4; k++) s += proj[i][k] * view[k][j];
        out[j * 4 + i] = s;                    // column-major
      }
    }
    return out;
  }
}

/** `orbit:AZ,EL[,DIST[,FOV]]` around the volume centre (DIST in volume diagonals), as Camera.parse; null if malformed. */
export function parseOrbit(text, n) {
  const m = /^orbit:(.*)$/.exec(text || '');
  if (!m) return null;
  const v = m[1].split(',').map(Number);
  if (v.length < 2 || v.length > 4 || !v.every(Number.isFinite)) return null;
  const centre = n.map((x) => x / 2);
  const diag = norm(n);
  return Camera.orbit(centre, (v.length > 2 ? v[2] : 1.6) * diag, v[0], v[1], v.length > 3 ? v[3] : 45);
}

/**
 * Where slices project into the light buffer (client/lighting.py LightGeometry.create):
 * n = [nx, ny, nz], l = unit direction toward the light.
 */
export function lightGeometry(n, l, lightScale) {
  const m = majorAxis(l);
  const others = [0, 1, 2].filter((a) => a !== m);
  const shift = others.map((a) => l[a] / Math.abs(l[m]));
  const span = n[m] - 1;
  const lo = shift.map((t) => Math.min(0, span * t));
  const hi = others.map((a, i) => n[a] + Math.max(0, span * shift[i]));
  const size = lo.map((o, i) => Math.max(1, Math.ceil((hi[i] - o) * lightScale - 1e-9)));
  const [first, step] = l[m] > 0 ? [n[m] - 1, -1] : [0, 1];
  return { axis: m, others, first, step, count: n[m], shift, lo, size, scale: lightScale, path: 1 / Math.abs(l[m]) };
}

export const MODES = ['unlit', 'shadows', 'forward', 'single'];
export const NORMALISATIONS = ['normalised', 'paper'];

/** What multiplies tau (the window's sum of transmittance) into I (LightSettings.scale_factor). */
export function scaleFactor(s) {
  if (s.mode === 'shadows') return 1;
  if (s.normalisation === 'paper') return (s.albedo * s.extinction) / (4 * Math.PI ** 2 * s.radius ** 2);
  return s.albedo / (2 * s.radius + 1) ** 2;
}

/** Checks a light setting the way LightSettings does; returns an error message or null. */
export function checkSettings(s) {
  if (!MODES.includes(s.mode)) return `unknown lighting mode ${s.mode}`;
  if (!NORMALISATIONS.includes(s.normalisation)) return `unknown normalisation ${s.normalisation}`;
  if (!s.direction.every(Number.isFinite) || norm(s.direction) === 0) return 'light direction must be 3 finite numbers, not all 0';
  if (!(s.extinction >= 0 && Number.isFinite(s.extinction))) return 'extinction must be finite and >= 0';
  if (!(s.albedo >= 0 && Number.isFinite(s.albedo))) return 'albedo must be finite and >= 0';
  if (s.normalisation === 'normalised' && s.albedo > 1) return 'albedo > 1 would add light in the normalised mode';
  if (!Number.isInteger(s.radius) || s.radius < 0 || s.radius > 64) return 'gather radius must be an integer 0..64';
  if (s.normalisation === 'paper' && s.radius === 0 && (s.mode === 'forward' || s.mode === 'single')) {
    return "the paper's normalisation is undefined for r = 0";
  }
  if (!(s.lightScale >= 0.125 && s.lightScale <= 8)) return 'light-buffer scale must be 0.125..8';
  return null;
}

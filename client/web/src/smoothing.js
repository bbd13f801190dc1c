// The integer smoothing of proto/smoothing.py, bit for bit: packed cld planes (cells.js, 32
// cells a word) to the integer space-time sums (one a cell, (nz, ny, nx) order), the quantised atlas texels and the raw
// atlas bytes, plus SmoothingHistory (the window of planes and, for spread smoothing, the
// two finished snapshots).  Every partial sum is at most the window's total weight (< 2^32 by
// the scene limits), so typed Uint32 arrays and JS numbers hold them exactly.  Pure, no DOM.

import { unpack } from './cells.js';

/** Integer weights of `taps` taps: box ones, gaussian binomial coefficients (the integer Gaussian). */
export function weights(kernel, taps) {
  if (kernel === 'box') return new Array(taps).fill(1);
  const out = [1];
  for (let t = 1; t < taps; t++) out.push((out[t - 1] * (taps - t)) / t);
  return out;
}

/** The space-time window of the density (proto/smoothing.py Smoothing). */
export class Smoothing {
  constructor(radius = 1, frames = 2, kernel = 'box', spread = 1) {
    this.radius = radius;
    this.frames = frames;
    this.kernel = kernel;
    this.spread = spread;
    this.spatial = weights(kernel, 2 * radius + 1);
    this.temporal = weights(kernel, frames);          // newest first
    const s = this.spatial.reduce((a, b) => a + b, 0);
    this.total = this.temporal.reduce((a, b) => a + b, 0) * s * s * s;
  }

  /** Ticks of cld the smoothing keeps: the window plus the ticks a spread job lasts. */
  get history() { return this.frames + this.spread - 1; }
}

/** The narrowest typed array that holds every partial sum of a window of `total` (each is at most the total). */
export function sumsArray(total) {
  return total <= 0xffff ? Uint16Array : total <= 0x7fffffff ? Int32Array : Uint32Array;
}

const scratch = new Map();
function scratchOf(T, n) {
  let a = scratch.get(T);
  if (!a || a.length !== n) scratch.set(T, (a = new T(n)));
  return a;
}

/**
 * The temporal sum of row `q` of the packed `planes` into `row` (zeroed first), set bits only;
 * false when the row is empty in every plane (its sums stay 0: clouds are sparse).
 */
function temporalRow(planes, wt, q, nxw, row) {
  row.fill(0);
  let any = false;
  for (let f = 0; f < planes.length; f++) {
    const p = planes[f], w = wt[f];
    for (let wi = 0, o = q * nxw; wi < nxw; wi++) {
      let x = p[o + wi];
      if (x === 0) continue;
      any = true;
      const i0 = wi << 5;
      while (x !== 0) {
        row[i0 + 31 - Math.clz32(x & -x)] += w;
        x &= x - 1;
      }
    }
  }
  return any;
}

/** The x pass of one row: dst[base + i] = Σ_o w[o + r] · row[i + o], zero outside the grid. */
function passXRow(row, dst, base, nx, w) {
  const r = (w.length - 1) >> 1;
  if (r === 0) {
    const wc = w[0];
    for (let i = 0; i < nx; i++) dst[base + i] = wc * row[i];
    return;
  }
  if (r === 1 && nx >= 2) {
    const a = w[0], b = w[1], c = w[2];
    dst[base] = b * row[0] + c * row[1];
    for (let i = 1; i < nx - 1; i++) dst[base + i] = a * row[i - 1] + b * row[i] + c * row[i + 1];
    dst[base + nx - 1] = a * row[nx - 2] + b * row[nx - 1];
    return;
  }
  for (let i = 0; i < nx; i++) {
    let acc = w[r] * row[i];
    for (let o = 1; o <= r; o++) {
      if (i + o < nx) acc += w[r + o] * row[i + o];
      if (i - o >= 0) acc += w[r - o] * row[i - o];
    }
    dst[base + i] = acc;
  }
}

/** One pass along an axis of `n` cells whose neighbours are `st` apart (y: st = nx, z: st = nx·ny). */
function passStrided(src, dst, n, st, blocks, w) {
  const r = (w.length - 1) >> 1;
  const wc = w[r];
  for (let b = 0; b < blocks; b++) {
    const base = b * n * st;
    for (let c = 0; c < n; c++) {
      const d = base + c * st;
      const lo = Math.max(-r, -c), hi = Math.min(r, n - 1 - c);
      if (r === 1 && lo === -1 && hi === 1) {          // the common interior case, one loop
        const wa = w[0], wb = w[2];
        for (let k = 0; k < st; k++) dst[d + k] = wa * src[d - st + k] + wc * src[d + k] + wb * src[d + st + k];
        continue;
      }
      for (let k = 0; k < st; k++) dst[d + k] = wc * src[d + k];
      for (let o = lo; o <= hi; o++) {
        if (o === 0) continue;
        const wo = w[r + o], p = d + o * st;
        for (let k = 0; k < st; k++) dst[d + k] += wo * src[p + k];
      }
    }
  }
}

/**
 * Integer space-time weighted sum of cld over `planes` (newest first, `frames` of them): the
 * temporal sum, then x, y and z passes, zero outside the grid (proto/smoothing.py smoothing_sums).
 * The temporal sum and the x pass run a row at a time; the result is a fresh typed array.
 * `planes` are packed (cells.js); `g` is the grid (cells.js gridOf).
 */
export function smoothingSums(planes, sm, g) {
  const { nx, ny, nz, cells } = g;
  const T = sumsArray(sm.total);
  const window = planes.slice(0, sm.frames);
  const row = scratchOf(Int32Array, g.nxw * 32);
  const a = scratchOf(T, cells);
  const out = new T(cells);
  for (let q = 0, base = 0; q < ny * nz; q++, base += nx) {
    if (temporalRow(window, sm.temporal, q, g.nxw, row)) passXRow(row, out, base, nx, sm.spatial);
  }
  passStrided(out, a, ny, nx, nz, sm.spatial);
  passStrided(a, out, nz, nx * ny, 1, sm.spatial);
  return out;
}

/**
 * The raw atlas bytes of integer `sums` out of `total`: texel = (sums·max + total/2) // total
 * (proto/smoothing.py quantise), laid out as the flat 3D texture (tiles past nz stay 0).
 */
export function atlasFromSums(sums, total, layout, sizes) {
  const { nx, ny, nz, cols } = layout;
  const { width, atlasBytes, bpt, max } = sizes;
  const bytes = new Uint8Array(atlasBytes);
  const texels = bpt === 1 ? bytes : new Uint16Array(bytes.buffer);
  const half = Math.floor(total / 2);
  // the quotient of exact integers below 2^53 whose floor is exact: q·total < 2^48 (q <= 65535, total < 2^32)
  const table = total <= (1 << 20) ? new (bpt === 1 ? Uint8Array : Uint16Array)(total + 1) : null;
  if (table) for (let v = 0; v <= total; v++) table[v] = Math.floor((v * max + half) / total);
  for (let z = 0; z < nz; z++) {
    const r0 = Math.floor(z / cols) * ny;
    const c0 = (z % cols) * nx;
    for (let j = 0; j < ny; j++) {
      const src = (z * ny + j) * nx;
      const dst = (r0 + j) * width + c0;
      if (table) for (let i = 0; i < nx; i++) texels[dst + i] = table[sums[src + i]];
      else for (let i = 0; i < nx; i++) texels[dst + i] = Math.floor((sums[src + i] * max + half) / total);
    }
  }
  return bytes;
}

/**
 * What the smoothed atlas of the current tick depends on (proto/smoothing.py SmoothingHistory).
 * `smoothing` null: no smoothing, the atlas is the cld plane itself.  Planes and sums are never
 * written in place, so copy() is cheap and a copy's pushes leave the original as it was.
 */
export class SmoothingHistory {
  constructor(smoothing, cld, tick, g) {
    this.smoothing = smoothing;
    this.g = g;
    this.planes = [];
    this.snapshots = null;
    this.tick = this.publishedTick = this.restartTick = tick;
    if (cld !== null) this.restart(cld, tick);
  }

  get spread() { return this.smoothing ? this.smoothing.spread : 1; }
  get keep() { return this.smoothing ? this.smoothing.history : 1; }

  /** Start over as if the packed `cld` had been the cloud plane at every past tick. */
  restart(cld, tick) {
    this.planes = new Array(this.keep).fill(cld);
    this.tick = this.restartTick = this.publishedTick = tick;
    this.snapshots = null;
    if (this.spread > 1) {
      const first = smoothingSums(this.planes.slice(0, this.smoothing.frames), this.smoothing, this.g);
      this.snapshots = [first, first];               // older, newer
    }
  }

  /** The packed cld plane of `tick` (the tick just reached); finishes a spread snapshot when one is due. */
  push(cld, tick) {
    this.planes = [cld, ...this.planes.slice(0, this.keep - 1)];
    this.tick = tick;
    if (this.spread === 1) return;
    const sm = this.smoothing;
    const start = tick - (sm.spread - 1);
    if (start > this.restartTick && start % sm.spread === 0) {
      const window = this.planes.slice(sm.spread - 1, sm.spread - 1 + sm.frames);
      this.snapshots = [this.snapshots[1], smoothingSums(window, sm, this.g)];
      this.publishedTick = tick;
    }
  }

  copy() {
    const out = Object.create(SmoothingHistory.prototype);
    Object.assign(out, this);
    out.planes = this.planes.slice();
    out.snapshots = this.snapshots && this.snapshots.slice();
    return out;
  }

  /** [integer sums of the current tick's density, the total they are out of]. */
  sums() {
    const sm = this.smoothing;
    if (!sm) return [unpack(this.planes[0], this.g), 1];
    if (sm.spread > 1) {
      const m = Math.min(this.tick - this.publishedTick, sm.spread - 1);
      const [older, newer] = this.snapshots;
      const a = sm.spread - 1 - m, b = m + 1;
      const out = new Uint32Array(older.length);
      for (let i = 0; i < out.length; i++) out[i] = older[i] * a + newer[i] * b;
      return [out, sm.total * sm.spread];
    }
    return [smoothingSums(this.planes.slice(0, sm.frames), sm, this.g), sm.total];
  }

  /** The raw atlas bytes of the current tick, exactly as the server's kernels write them. */
  atlas(layout, sizes) {
    const [sums, total] = this.sums();
    return atlasFromSums(sums, total, layout, sizes);
  }
}

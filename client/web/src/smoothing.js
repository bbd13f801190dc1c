// The integer smoothing of proto/smoothing.py, bit for bit: packed cld planes (cells.js, 32
// cells a word) to the integer space-time sums (one a cell, (nz, ny, nx) order), the quantised atlas texels and the raw
// atlas bytes, plus SmoothingHistory (the window of planes and, for spread smoothing, the
// two finished snapshots).  Every partial sum is at most the window's total weight (< 2^32 by
// the scene limits), so typed Uint32 arrays and JS numbers hold them exactly.  Pure, no DOM.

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

/** Cells of a slab: the smoothing and the atlas work about this many cells at a time (proto/smoothing.py SLAB_CELLS). */
export const SLAB_CELLS = 1 << 21;
/** The slab size in use (tests make it small, to run many slabs on a small grid). */
export const slabTuning = { cells: SLAB_CELLS };

/** The z ranges [z0, z1) the smoothing runs in: at least 2·radius layers each and about SLAB_CELLS cells (proto/smoothing.py slabs). */
export function slabs(g, radius) {
  const layers = Math.max(1, 2 * radius, Math.floor(slabTuning.cells / Math.max(1, g.ny * g.nx)));
  const out = [];
  for (let z0 = 0; z0 < g.nz; z0 += layers) out.push([z0, Math.min(g.nz, z0 + layers)]);
  return out;
}

/** A slab's scratch for `sm` on grid `g`: two buffers of its layers and halo, and its sums. */
function slabScratch(sm, g) {
  const T = sumsArray(sm.total);
  const layer = g.nx * g.ny;
  const [z0, z1] = slabs(g, sm.radius)[0];
  const depth = Math.min(g.nz, z1 - z0 + 2 * sm.radius);
  return { a: new T(depth * layer), b: new T(depth * layer), sums: new T((z1 - z0) * layer), row: new Int32Array(g.nxw * 32) };
}

/**
 * The sums of layers [z0, z1) of the window `planes` (newest first, `frames` of them) into `out` (from its start):
 * the temporal sum and the x pass a row at a time over the slab and its halo of radius layers, then the y pass,
 * then the z pass into the slab alone, zero outside the grid (proto/smoothing.py smoothing_sums, by slabs).
 */
function slabSums(planes, sm, g, z0, z1, scratch, out) {
  const { nx, ny, nz, nxw } = g;
  const r = sm.radius, w = sm.spatial, layer = nx * ny;
  const lo = Math.max(0, z0 - r), hi = Math.min(nz, z1 + r), depth = hi - lo;
  const { a, b, row } = scratch;
  a.fill(0, 0, depth * layer);
  for (let q = lo * ny, base = 0; q < hi * ny; q++, base += nx) {
    if (temporalRow(planes, sm.temporal, q, nxw, row)) passXRow(row, a, base, nx, w);
  }
  passStrided(a, b, ny, nx, depth, w);
  for (let z = z0; z < z1; z++) {
    const d = (z - z0) * layer, c = (z - lo) * layer;
    const from = Math.max(lo, z - r), to = Math.min(hi - 1, z + r);
    if (r === 1 && from === z - 1 && to === z + 1) {       // the common interior case, one loop
      const wa = w[0], wc = w[1], wb = w[2];
      for (let k = 0; k < layer; k++) out[d + k] = wa * b[c - layer + k] + wc * b[c + k] + wb * b[c + layer + k];
      continue;
    }
    const p0 = (from - lo) * layer, w0 = w[r + from - z];
    for (let k = 0; k < layer; k++) out[d + k] = w0 * b[p0 + k];
    for (let zz = from + 1; zz <= to; zz++) {
      const p = (zz - lo) * layer, wz = w[r + zz - z];
      for (let k = 0; k < layer; k++) out[d + k] += wz * b[p + k];
    }
  }
}

/**
 * Integer space-time weighted sum of cld over `planes` (newest first, `frames` of them) for the whole grid,
 * computed a slab at a time (its scratch is one slab's): what a spread snapshot holds.  A fresh typed array of
 * the narrowest type its values fit.  `planes` are packed (cells.js); `g` is the grid (cells.js gridOf).
 */
export function smoothingSums(planes, sm, g) {
  const layer = g.nx * g.ny;
  const out = new (sumsArray(sm.total))(g.cells);
  const scratch = slabScratch(sm, g);
  const window = planes.slice(0, sm.frames);
  for (const [z0, z1] of slabs(g, sm.radius)) slabSums(window, sm, g, z0, z1, scratch, out.subarray(z0 * layer, z1 * layer));
  return out;
}

/**
 * The quantisation q(v) = (v·max + total/2) // total (proto/smoothing.py quantise): {total, max, half, table},
 * `table` holding q of every v of 0..total when that is small, else null (then computed: exact, v·max < 2^48).
 */
function quantiser(total, max, bpt) {
  const half = Math.floor(total / 2);
  let table = null;
  if (total <= (1 << 20)) {
    table = new (bpt === 1 ? Uint8Array : Uint16Array)(total + 1);
    for (let v = 0; v <= total; v++) table[v] = Math.floor((v * max + half) / total);
  }
  return { total, max, half, table };
}

/** Layers [z0, z1) of the atlas `bytes` from `sums` (layer z0 first), quantised by `q`, as the flat 3D texture. */
function placeLayers(sums, q, layout, sizes, bytes, z0, z1) {
  const { nx, ny, cols } = layout;
  const { total, max, half, table } = q;
  const texels = sizes.bpt === 1 ? bytes : new Uint16Array(bytes.buffer, bytes.byteOffset, bytes.length >> 1);
  for (let z = z0; z < z1; z++) {
    const r0 = Math.floor(z / cols) * ny, c0 = (z % cols) * nx;
    for (let j = 0; j < ny; j++) {
      const src = ((z - z0) * ny + j) * nx, dst = (r0 + j) * sizes.width + c0;
      if (table) for (let i = 0; i < nx; i++) texels[dst + i] = table[sums[src + i]];
      else for (let i = 0; i < nx; i++) texels[dst + i] = Math.floor((sums[src + i] * max + half) / total);
    }
  }
}

/**
 * The raw atlas bytes of integer `sums` (the whole grid) out of `total`: texel = (sums·max + total/2) // total
 * (proto/smoothing.py quantise), laid out as the flat 3D texture (tiles past nz stay 0).
 */
export function atlasFromSums(sums, total, layout, sizes) {
  const bytes = new Uint8Array(sizes.atlasBytes);
  placeLayers(sums, quantiser(total, sizes.max, sizes.bpt), layout, sizes, bytes, 0, layout.nz);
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

  /**
   * The raw atlas bytes of the current tick, exactly as the server's kernels write them, computed a slab at a
   * time: the only whole-grid arrays are the atlas and (spread) the two snapshots (proto/README.md "Viewer memory").
   */
  atlas(layout, sizes) {
    const sm = this.smoothing, g = this.g;
    const bytes = new Uint8Array(sizes.atlasBytes);
    const layer = g.nx * g.ny;
    if (!sm) {                                            // the cld plane itself: 0 or max
      const texels = sizes.bpt === 1 ? bytes : new Uint16Array(bytes.buffer);
      const plane = this.planes[0], { nx, ny, nxw } = g, { cols } = layout;
      for (let z = 0; z < g.nz; z++) {
        const r0 = Math.floor(z / cols) * ny, c0 = (z % cols) * nx;
        for (let j = 0; j < ny; j++) {
          const w0 = (z * ny + j) * nxw, dst = (r0 + j) * sizes.width + c0;
          for (let i = 0; i < nx; i++) if ((plane[w0 + (i >>> 5)] >>> (i & 31)) & 1) texels[dst + i] = sizes.max;
        }
      }
      return bytes;
    }
    if (sm.spread > 1) {
      const m = Math.min(this.tick - this.publishedTick, sm.spread - 1);
      const [older, newer] = this.snapshots;
      const a = sm.spread - 1 - m, b = m + 1;
      const q = quantiser(sm.total * sm.spread, sizes.max, sizes.bpt);
      const [s0, s1] = slabs(g, sm.radius)[0];
      const blend = new Uint32Array((s1 - s0) * layer);
      for (const [z0, z1] of slabs(g, sm.radius)) {
        for (let k = 0, o = z0 * layer, n = (z1 - z0) * layer; k < n; k++) blend[k] = older[o + k] * a + newer[o + k] * b;
        placeLayers(blend, q, layout, sizes, bytes, z0, z1);
      }
      return bytes;
    }
    const q = quantiser(sm.total, sizes.max, sizes.bpt);
    const scratch = slabScratch(sm, g);
    const window = this.planes.slice(0, sm.frames);
    for (const [z0, z1] of slabs(g, sm.radius)) {
      slabSums(window, sm, g, z0, z1, scratch, scratch.sums);
      placeLayers(scratch.sums, q, layout, sizes, bytes, z0, z1);
    }
    return bytes;
  }
}

// Skipping what is empty, for the page: client/renderer.py's skip_empty in JS.
//
// * Occupancy: the max density per brick (BRICK x BRICK voxels in x and y, one tile in z),
//   recomputed only for the tiles an upload changed.
// * Light pass: the gather runs only over the voxels whose lit texel can reach an image (the
//   occupied bricks grown by one brick in all three axes; the rest of the lit atlas is cleared to
//   (0, 0, 0, 0), alpha 0 being every empty voxel's), as quads over their lit-atlas texels (one per
//   run of cells in a row, clipped to its tile; a whole tile one quad);
//   DrawSlice only over the buffer texels whose bilinear density can be > 0 (the slice's occupied
//   cells grown by one cell, one quad per run of cells in a row); an empty slice attenuates nothing.
// * View pass: each plane only where a trilinear fetch can see an occupied voxel (the occupied cells
//   of the two voxel slices it samples, grown by a cell): one quad over their box when they fill at
//   least half of it, else one quad per block of cells holding one (no T-junctions under the projection).
// What is left out contributes exactly nothing (alpha 0, or a blend by 1 - 0), so the picture is
// Algorithm 1's.  No DOM, no WebGL: node's test runner checks it against brute force.
export const BRICK = 2;
/** The view pass's quads, where a plane's box is sparse: blocks of this many voxels (multiples of the cells). */
export const VIEW_BLOCK = [8, 4];

/** Brick maxima of a layout's density, by tile. */
export class Occupancy {
  constructor(layout) {
    const { nx, ny, nz, cols, rows } = layout;
    Object.assign(this, { nx, ny, nz, cols, rows, bx: Math.ceil(nx / BRICK), by: Math.ceil(ny / BRICK) });
    this.max = new Float32Array(nz * this.by * this.bx);
    this.version = 0;                                   // bumped by every change: the plans' cache key
    this._mask = null;
  }

  /** Tile z's brick maxima from `src` (its row j at offset + j * stride, nx values). */
  setTile(z, src, offset = 0, stride = this.nx) {
    const { nx, ny, bx, by } = this;
    if (!(Number.isInteger(z) && z >= 0 && z < this.nz)) throw new RangeError(`tile ${z} outside 0..${this.nz - 1}`);
    const base = z * by * bx;
    const out = this.max;
    out.fill(0, base, base + by * bx);
    for (let j = 0; j < ny; j++) {
      const row = offset + j * stride;
      const b = base + Math.floor(j / BRICK) * bx;
      for (let i = 0; i < nx; i++) {
        const v = src[row + i];
        const q = b + Math.floor(i / BRICK);
        if (v > out[q]) out[q] = v;
      }
    }
    this.version++;
    this._mask = null;
  }

  /** Every tile from the whole atlas image (`width` texels a row). */
  setAtlas(density, width) {
    for (let z = 0; z < this.nz; z++) this.setTile(z, density, Math.floor(z / this.cols) * this.ny * width + (z % this.cols) * this.nx, width);
  }

  /** Occupied bricks, Uint8Array (nz, by, bx). */
  mask() {
    if (!this._mask) {
      const max = this.max;
      const mask = new Uint8Array(max.length);
      for (let i = 0; i < max.length; i++) mask[i] = max[i] > 0 ? 1 : 0;
      this._mask = mask;
    }
    return this._mask;
  }
}

/** `data` (a C-order array of `shape`) grown by one cell along `axes` (all of them: the full neighbourhood). */
export function dilate(data, shape, axes = shape.map((_, i) => i)) {
  let out = Uint8Array.from(data);
  for (const axis of axes) {
    const stride = shape.slice(axis + 1).reduce((a, b) => a * b, 1);
    const len = shape[axis];
    const span = len * stride;
    const grown = out.slice();
    // each line along the axis: a cell set makes its two neighbours set (rows of `stride` at a time)
    for (let base = 0; base < out.length; base += span) {
      for (let c = 0; c < len; c++) {
        const row = base + c * stride;
        if (c > 0) for (let i = 0; i < stride; i++) grown[row - stride + i] |= out[row + i];
        if (c < len - 1) for (let i = 0; i < stride; i++) grown[row + stride + i] |= out[row + i];
      }
    }
    out = grown;
  }
  return out;
}

/** dilate(src, [n1, n2]) into `out`, with `tmp` as scratch (all n1 * n2 long): no allocation, for the plans' slices. */
export function grow2(src, n1, n2, tmp, out) {
  tmp.set(src);
  for (let a = 0; a < n1; a++) {
    const row = a * n2;
    if (a > 0) for (let b = 0; b < n2; b++) tmp[row - n2 + b] |= src[row + b];
    if (a < n1 - 1) for (let b = 0; b < n2; b++) tmp[row + n2 + b] |= src[row + b];
  }
  out.set(tmp);
  for (let a = 0; a < n1; a++) {
    const row = a * n2;
    for (let b = 1; b < n2; b++) out[row + b - 1] |= tmp[row + b];
    for (let b = 0; b < n2 - 1; b++) out[row + b + 1] |= tmp[row + b];
  }
  return out;
}

/**
 * A brick mask (nz, by, bx) as voxel slices along axis m: {data (n_m, c1, c2), nm, c1, c2, size},
 * c1 and c2 the cells along the other two axes (increasing), size their sides in voxels.
 */
export function cellsAlong(mask, occ, m) {
  const { nx, ny, nz, bx, by } = occ;
  let nm, c1, c2, size;
  if (m === 2) [nm, c1, c2, size] = [nz, bx, by, [BRICK, BRICK]];
  else if (m === 0) [nm, c1, c2, size] = [nx, by, nz, [BRICK, 1]];
  else [nm, c1, c2, size] = [ny, bx, nz, [BRICK, 1]];
  const data = new Uint8Array(nm * c1 * c2);
  for (let k = 0; k < nm; k++) {
    const kb = Math.floor(k / BRICK);
    for (let a = 0; a < c1; a++) {
      const out = (k * c1 + a) * c2;
      // the mask's index of (k, a, b) is from + b * step
      let from, step;
      if (m === 2) [from, step] = [k * by * bx + a, bx];
      else if (m === 0) [from, step] = [a * bx + kb, by * bx];
      else [from, step] = [kb * bx + a, by * bx];
      for (let b = 0; b < c2; b++) data[out + b] = mask[from + b * step];
    }
  }
  return { data, nm, c1, c2, size };
}

/** Runs of set cells along c1 in each row b of one slice (c1, c2): [a0, a1, b] with a1 exclusive. */
function runs(slice, c1, c2) {
  const out = [];
  for (let b = 0; b < c2; b++) {
    let a = 0;
    while (a < c1) {
      if (!slice[a * c2 + b]) { a++; continue; }
      const a0 = a;
      while (a < c1 && slice[a * c2 + b]) a++;
      out.push([a0, a, b]);
    }
  }
  return out;
}

/** The lit-atlas texel rectangle [x0, x1) x [y0, y1) of cells a0..a1 in row b of slice k along m, inside its tile. */
function atlasRect(occ, m, k, a0, a1, b) {
  const { nx, ny, cols } = occ;
  const tile = m === 2 ? k : b;
  const [ox, oy] = [(tile % cols) * nx, Math.floor(tile / cols) * ny];
  let x0, x1, y0, y1;
  if (m === 2) [x0, x1, y0, y1] = [a0 * BRICK, Math.min(a1 * BRICK, nx), b * BRICK, Math.min((b + 1) * BRICK, ny)];
  else if (m === 0) [x0, x1, y0, y1] = [k, k + 1, a0 * BRICK, Math.min(a1 * BRICK, ny)];
  else [x0, x1, y0, y1] = [a0 * BRICK, Math.min(a1 * BRICK, nx), k, k + 1];
  return [ox + x0, ox + x1, oy + y0, oy + y1];
}

/** Two triangles' clip-space corners (12 numbers) of a rectangle of a `w` x `h` target. */
function quad(out, [x0, x1, y0, y1], w, h) {
  const [a, b, c, d] = [x0 / w * 2 - 1, x1 / w * 2 - 1, y0 / h * 2 - 1, y1 / h * 2 - 1];
  out.push(a, c, b, c, a, d, a, d, b, c, b, d);
  return (x1 - x0) * (y1 - y0);
}

/**
 * The light pass's work when skipping, for the geometry `g` (src/camera.js lightGeometry):
 * {gather (Float32Array: clip-space corners, 12 a quad, of the lit-atlas rectangles to gather: the
 * voxels whose lit texel can reach an image), gatherOffsets (n_m + 1, in quads, by slice k), voxels (how many),
 * quads (DrawSlice's clip-space corners in the light buffer), quadOffsets (n_m + 1, in quads)}.
 */
export function lightPlan(occ, g) {
  const mask = occ.mask();
  const shape = [occ.nz, occ.by, occ.bx];
  const cells = cellsAlong(mask, occ, g.axis);
  const reach = cellsAlong(dilate(mask, shape), occ, g.axis);
  const { nm, c1, c2, size } = cells;
  const per = c1 * c2;
  const [width, height] = [occ.cols * occ.nx, occ.rows * occ.ny];
  const gather = [];
  let voxels = 0;
  const gatherOffsets = new Int32Array(nm + 1);
  const corners = [];
  const quadOffsets = new Int32Array(nm + 1);
  const clip = (j, c, steps) => ((size[j] * c - g.lo[j] + steps * g.shift[j]) * g.scale) / g.size[j] * 2 - 1;
  const [p1, p2] = [c1 + 2, c2 + 2];
  const [padded, tmp, grown] = [new Uint8Array(p1 * p2), new Uint8Array(p1 * p2), new Uint8Array(p1 * p2)];
  for (let k = 0; k < nm; k++) {
    const r = reach.data.subarray(k * per, (k + 1) * per);
    let count = 0;
    for (let i = 0; i < per; i++) count += r[i];
    if (count === per && g.axis === 2) {               // the whole tile, one quad
      const [ox, oy] = [(k % occ.cols) * occ.nx, Math.floor(k / occ.cols) * occ.ny];
      voxels += quad(gather, [ox, ox + occ.nx, oy, oy + occ.ny], width, height);
    } else if (count) for (const [a0, a1, b] of runs(r, c1, c2)) voxels += quad(gather, atlasRect(occ, g.axis, k, a0, a1, b), width, height);
    gatherOffsets[k + 1] = gather.length / 12;
    // DrawSlice: the occupied cells grown by one (a cell past each edge of the slice too)
    const src = cells.data.subarray(k * per, (k + 1) * per);
    for (let a = 0; a < c1; a++) padded.set(src.subarray(a * c2, (a + 1) * c2), (a + 1) * p2 + 1);
    grow2(padded, p1, p2, tmp, grown);
    const steps = (k - g.first) * g.step;
    for (const [a0, a1, b] of runs(grown, p1, p2)) {
      const [lo1, hi1, lo2, hi2] = [clip(0, a0 - 1, steps), clip(0, a1 - 1, steps), clip(1, b - 1, steps), clip(1, b, steps)];
      corners.push(lo1, lo2, hi1, lo2, lo1, hi2, lo1, hi2, hi1, lo2, hi1, hi2);
    }
    quadOffsets[k + 1] = corners.length / 12;
  }
  return { gather: Float32Array.from(gather), gatherOffsets, voxels, quads: Float32Array.from(corners), quadOffsets };
}

/**
 * The view pass's quads when skipping, for `planes` (positions along m, any order): per plane, a
 * Float32Array of voxel rectangles (lo1, hi1, lo2, hi2) over the other two axes (increasing).
 */
export function viewQuads(occ, m, planes) {
  const n = [occ.nx, occ.ny, occ.nz];
  const others = [0, 1, 2].filter((a) => a !== m);
  const [n1, n2] = [n[others[0]], n[others[1]]];
  const cells = cellsAlong(occ.mask(), occ, m);
  const { nm, c1, c2, size: [s1, s2] } = cells;
  const per = c1 * c2;
  const memo = new Map();
  const [both, tmp, seen] = [new Uint8Array(per), new Uint8Array(per), new Uint8Array(per)];
  return planes.map((p) => {
    const k0 = Math.min(nm - 1, Math.max(0, Math.floor(p - 0.5)));
    const k1 = Math.min(k0 + 1, nm - 1);
    const key = k0 * nm + k1;
    if (memo.has(key)) return memo.get(key);
    for (let i = 0; i < per; i++) both[i] = cells.data[k0 * per + i] | cells.data[k1 * per + i];
    grow2(both, c1, c2, tmp, seen);
    let count = 0, a0 = c1, a1 = -1, b0 = c2, b1 = -1;
    for (let a = 0, i = 0; a < c1; a++) {
      for (let b = 0; b < c2; b++, i++) {
        if (!seen[i]) continue;
        count++;
        if (a < a0) a0 = a;
        a1 = a;
        if (b < b0) b0 = b;
        if (b > b1) b1 = b;
      }
    }
    let rects;
    if (!count) rects = new Float32Array(0);
    else if (2 * count >= (a1 - a0 + 1) * (b1 - b0 + 1)) {
      rects = Float32Array.of(a0 * s1, Math.min((a1 + 1) * s1, n1), b0 * s2, Math.min((b1 + 1) * s2, n2));
    } else {
      // one quad per block of VIEW_BLOCK cells that holds a seen one: neighbours share whole edges,
      // corner to corner (runs would meet in T-junctions, which a projected rasteriser may round to a
      // sliver drawn twice or missed); blocks, not cells: SwiftShader pays per quad (the sky's 103k
      // cell quads drew at 0.7 fps, against 4.6 for its runs)
      const [f1, f2] = [VIEW_BLOCK[0] / s1, VIEW_BLOCK[1] / s2];
      const [t1, t2] = [Math.ceil(c1 / f1), Math.ceil(c2 / f2)];
      const block = new Uint8Array(t1 * t2);
      for (let a = 0, i = 0; a < c1; a++) {
        const row = Math.floor(a / f1) * t2;
        for (let b = 0; b < c2; b++, i++) if (seen[i]) block[row + Math.floor(b / f2)] = 1;
      }
      const out = [];
      for (let i = 0; i < block.length; i++) {
        if (!block[i]) continue;
        const a = Math.floor(i / t2), b = i % t2;
        out.push(a * f1 * s1, Math.min((a + 1) * f1 * s1, n1), b * f2 * s2, Math.min((b + 1) * f2 * s2, n2));
      }
      rects = Float32Array.from(out);
    }
    memo.set(key, rects);
    return rects;
  });
}

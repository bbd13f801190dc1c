// The cell codec's payloads (proto/README.md, "Cell codec payloads"; proto/cells.py and
// proto/bitplanes.py): packed cld planes, the wind step on them, cell deltas (XOR,
// POSITIONS, RUNS, SPLIT) and cell keyframes.  Every count, length and zstd content size is
// checked against the known grid before anything is decompressed.  Pure functions, no DOM.
//
// A plane is a Uint32Array of nz·ny·nxw words, rows in (k, j) order, bit b of word w of a
// row is cell i = 32w + b; the padding bits past nx are always 0.
import { decompress } from 'fzstd';
import { CodecError, checkOneFrame, zstdContentSize } from './codec.js';

export const MAX_GRID_CELLS = 512 ** 3;
export const MAX_SMOOTHING_FRAMES = 16;
export const MAX_SMOOTHING_SPREAD = 16;
export const NO_JOB = 0xffffffff;
export const METHODS = ['XOR', 'POSITIONS', 'RUNS', 'SPLIT'];

/** The grid's sizes: {nx, ny, nz, nxw, rows, cells, words, mask} (mask: valid bits of a row's last word). */
export function gridOf(nx, ny, nz) {
  if (![nx, ny, nz].every((v) => Number.isInteger(v) && v >= 1) || nx * ny * nz > MAX_GRID_CELLS) {
    throw new CodecError('BAD_FRAME', `grid ${nx}x${ny}x${nz} is not a valid grid (1..${MAX_GRID_CELLS} cells)`);
  }
  const nxw = Math.ceil(nx / 32);
  const rem = nx % 32;
  return { nx, ny, nz, nxw, rows: ny * nz, cells: nx * ny * nz, words: nz * ny * nxw, mask: rem === 0 ? 0xffffffff : ((1 << rem) - 1) >>> 0 };
}

function popcount(x) {
  x -= (x >>> 1) & 0x55555555;
  x = (x & 0x33333333) + ((x >>> 2) & 0x33333333);
  return (Math.imul((x + (x >>> 4)) & 0x0f0f0f0f, 0x01010101) >>> 24);
}

/** Index (0..31) of the n-th (0-based) set bit of `x`. */
function nthBit(x, n) {
  for (let i = 0; i < n; i++) x &= x - 1;
  return 31 - Math.clz32(x & -x);
}

/** (nz·ny·nx) cells, one byte each (0/1), from a packed plane. */
export function unpack(plane, g) {
  const out = new Uint8Array(g.cells);
  const { nx, nxw, rows } = g;
  for (let r = 0, p = 0; r < rows; r++) {
    const w0 = r * nxw;
    for (let w = 0; w < nxw; w++) {
      let x = plane[w0 + w];
      if (x === 0) { p += w === nxw - 1 ? nx - 32 * w : 32; continue; }
      const n = w === nxw - 1 ? nx - 32 * w : 32;
      for (let b = 0; b < n; b++, p++) out[p] = (x >>> b) & 1;
    }
  }
  return out;
}

/** A packed plane from one byte per cell (nonzero: set). */
export function pack(cells, g) {
  const out = new Uint32Array(g.words);
  const { nx, nxw, rows } = g;
  for (let r = 0, p = 0; r < rows; r++) {
    for (let i = 0; i < nx; i++, p++) if (cells[p]) out[r * nxw + (i >>> 5)] |= 1 << (i & 31);
  }
  return out;
}

/**
 * The wind step on a packed plane: layer k moves `shifts[k]` cells along +x; cells that leave
 * are lost, cells that enter are 0 (proto/cells.py shift_plane).  Returns `plane` itself when no layer moves.
 */
export function shiftPlane(plane, shifts, g) {
  const { nx, ny, nz, nxw, mask } = g;
  if (shifts.length !== nz) throw new CodecError('BAD_FRAME', `${shifts.length} shifts for a plane of ${nz} layers`);
  if (shifts.every((s) => s === 0)) return plane;
  const out = plane.slice();
  for (let k = 0; k < nz; k++) {
    const s = shifts[k];
    if (s === 0) continue;
    for (let j = 0; j < ny; j++) {
      const r0 = (k * ny + j) * nxw;
      if (Math.abs(s) >= nx) {
        out.fill(0, r0, r0 + nxw);
        continue;
      }
      const ws = Math.abs(s) >>> 5;
      const bs = Math.abs(s) & 31;
      for (let w = 0; w < nxw; w++) {
        let v = 0;
        if (s > 0) {
          const a = w - ws;
          if (a >= 0) v = plane[r0 + a] << bs;
          if (bs && a - 1 >= 0) v |= plane[r0 + a - 1] >>> (32 - bs);
        } else {
          const a = w + ws;
          if (a < nxw) v = plane[r0 + a] >>> bs;
          if (bs && a + 1 < nxw) v |= plane[r0 + a + 1] << (32 - bs);
        }
        out[r0 + w] = v;
      }
      out[r0 + nxw - 1] &= mask;
    }
  }
  return out;
}

// -- reading payloads -------------------------------------------------------------------

class Reader {
  constructor(bytes, what) {
    this.bytes = bytes;
    this.view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    this.pos = 0;
    this.what = what;
  }

  take(n, what) {
    if (n > this.bytes.length - this.pos) {
      throw new CodecError('BAD_FRAME', `${this.what}: truncated in ${what} (${this.bytes.length - this.pos} bytes left, ${n} needed)`);
    }
    const out = this.bytes.subarray(this.pos, this.pos + n);
    this.pos += n;
    return out;
  }

  u8(what) { this.take(1, what); return this.view.getUint8(this.pos - 1); }
  u16(what) { this.take(2, what); return this.view.getUint16(this.pos - 2, true); }
  u32(what) { this.take(4, what); return this.view.getUint32(this.pos - 4, true); }

  end() {
    if (this.pos !== this.bytes.length) throw new CodecError('BAD_FRAME', `${this.what}: ${this.bytes.length - this.pos} bytes of trailing data`);
  }
}

/** One zstd frame whose declared content size must lie in [low, high]; checked before decompressing. */
export function decompressChecked(frame, low, high, what) {
  let declared;
  try {
    declared = zstdContentSize(frame);
  } catch (e) {
    throw new CodecError('BAD_FRAME', `${what}: ${e.message}`);
  }
  if (!(declared >= low && declared <= high)) {
    throw new CodecError(declared > high ? 'TOO_LARGE' : 'BAD_FRAME', `${what} declares ${declared} bytes, the grid allows ${low}..${high}`);
  }
  checkOneFrame(frame, what);
  let raw;
  try {
    raw = decompress(frame);
  } catch (e) {
    throw new CodecError('BAD_FRAME', `${what}: corrupt zstd data (${e.message})`);
  }
  if (raw.length !== declared) throw new CodecError('BAD_FRAME', `${what} decompressed to ${raw.length} bytes, it declares ${declared}`);
  return raw;
}

/** Bytes of the longest varint of a value < limit. */
export function maxVarintBytes(limit) {
  const top = Math.max(limit - 1, 1);
  return Math.max(1, Math.ceil(top.toString(2).length / 7));
}

/** Exactly `count` shortest-form LEB128 varints, each < `limit`, filling `raw`. */
function parseVarints(raw, count, limit, what) {
  const width = maxVarintBytes(limit);
  const out = new Float64Array(count);
  let n = 0;
  for (let i = 0; i < raw.length;) {
    if (n === count) throw new CodecError('BAD_FRAME', `${what}: holds more than the ${count} numbers it states`);
    let v = 0, scale = 1, len = 0, b;
    do {
      if (i >= raw.length) throw new CodecError('BAD_FRAME', `${what}: ends inside a number`);
      b = raw[i++];
      if (++len > width) throw new CodecError('BAD_FRAME', `${what}: a number longer than ${width} bytes, the most the grid allows`);
      v += (b & 0x7f) * scale;
      scale *= 128;
    } while (b & 0x80);
    if (len > 1 && b === 0) throw new CodecError('BAD_FRAME', `${what}: a number is not in its shortest form`);
    if (v >= limit) throw new CodecError('BAD_FRAME', `${what}: a value of ${v}, the grid allows less than ${limit}`);
    out[n++] = v;
  }
  if (n !== count) throw new CodecError('BAD_FRAME', `${what}: holds ${n} complete numbers, expected ${count}`);
  return out;
}

/**
 * A stream (proto/README.md "Cell delta"): a strictly increasing sequence of values < `universe`
 * (positions), or with `total` given, `count` raw run lengths whose sum is at most `total`.
 */
function decodeStream(r, universe, what, total = null) {
  const count = r.u32(`${what} count`);
  const bound = total === null ? universe : total + 1;
  const maxCount = total === null ? universe : 2 * universe;
  if (count > maxCount) throw new CodecError('TOO_LARGE', `${what}: ${count} entries, the grid has room for at most ${maxCount}`);
  if (count === 0) return new Float64Array(0);
  const frameBytes = r.u32(`${what} frame size`);
  const frame = r.take(frameBytes, `${what} frame`);
  const raw = decompressChecked(frame, count, count * maxVarintBytes(bound), what);
  const values = parseVarints(raw, count, bound, what);
  if (total !== null) {
    let sum = 0;
    for (const v of values) if ((sum += v) > total) throw new CodecError('BAD_FRAME', `${what}: runs cover more than the ${total} cells of the grid`);
    return values;
  }
  let p = -1;
  for (let i = 0; i < count; i++) {
    p += values[i] + 1;
    if (p >= universe) throw new CodecError('BAD_FRAME', `${what}: position ${p} lies outside the ${universe} cells it numbers`);
    values[i] = p;
  }
  return values;
}

function flip(out, g, pos) {
  const row = Math.floor(pos / g.nx);
  const i = pos - row * g.nx;
  out[row * g.nxw + (i >>> 5)] ^= 1 << (i & 31);
}

/**
 * The packed plane `shiftedBase XOR changes` a cell delta describes (proto/cells.py decode_changes):
 * `shiftedBase` is the plane of tick t after the step's wind shift; the result is the plane of t + 1.
 */
export function decodeChanges(payload, g, shiftedBase) {
  if (shiftedBase.length !== g.words) throw new CodecError('BAD_FRAME', `base plane of ${shiftedBase.length} words, the grid has ${g.words}`);
  const r = new Reader(payload, 'cell delta');
  const method = r.u8('method');
  if (method === 0) {                                    // XOR
    const need = 4 * g.words;
    const raw = decompressChecked(r.take(payload.length - r.pos, 'frame'), need, need, 'cell delta xor plane');
    const aligned = raw.byteOffset % 4 ? raw.slice() : raw;
    const changes = new Uint32Array(aligned.buffer, aligned.byteOffset, g.words);
    const out = new Uint32Array(g.words);
    const pad = ~g.mask;
    for (let row = 0, q = g.nxw - 1; row < g.rows; row++, q += g.nxw) {
      if (changes[q] & pad) throw new CodecError('BAD_FRAME', `cell delta xor plane sets padding bits past x = ${g.nx}`);
    }
    for (let i = 0; i < g.words; i++) out[i] = shiftedBase[i] ^ changes[i];
    r.end();
    return out;
  }
  if (method === 1) {                                    // POSITIONS
    const pos = decodeStream(r, g.cells, 'cell delta positions');
    r.end();
    const out = shiftedBase.slice();
    for (const p of pos) flip(out, g, p);
    return out;
  }
  if (method === 2) {                                    // RUNS
    const runs = decodeStream(r, g.cells, 'cell delta runs', g.cells);
    r.end();
    if (runs.length % 2) throw new CodecError('BAD_FRAME', `cell delta runs: ${runs.length} run lengths, expected zero-run/one-run pairs`);
    let covered = 0;
    for (let i = 0; i < runs.length; i++) covered += runs[i] + (i % 2);
    if (covered > g.cells) throw new CodecError('BAD_FRAME', `cell delta runs cover ${covered} cells, the grid has ${g.cells}`);
    const out = shiftedBase.slice();
    let p = 0;
    for (let i = 0; i < runs.length; i += 2) {
      p += runs[i];
      for (let n = runs[i + 1] + 1; n > 0; n--, p++) flip(out, g, p);
    }
    return out;
  }
  if (method === 3) {                                    // SPLIT
    let set = 0;
    for (let i = 0; i < g.words; i++) set += popcount(shiftedBase[i]);
    const deaths = decodeStream(r, set, 'cell delta deaths');
    const births = decodeStream(r, g.cells - set, 'cell delta births');
    r.end();
    const out = shiftedBase.slice();
    const { nxw, mask } = g;
    // walk the words once per list: both are sorted ranks among the base's set (clear) cells
    let d = 0, seen = 0;
    for (let q = 0; q < g.words && d < deaths.length; q++) {
      const x = shiftedBase[q];
      const c = popcount(x);
      while (d < deaths.length && deaths[d] < seen + c) out[q] &= ~(1 << nthBit(x, deaths[d++] - seen));
      seen += c;
    }
    let b = 0;
    seen = 0;
    for (let q = 0; q < g.words && b < births.length; q++) {
      const x = ~shiftedBase[q] & ((q % nxw) === nxw - 1 ? mask : 0xffffffff);
      const c = popcount(x);
      while (b < births.length && births[b] < seen + c) out[q] |= 1 << nthBit(x, births[b++] - seen);
      seen += c;
    }
    return out;
  }
  throw new CodecError('BAD_FRAME', `cell delta: unknown method ${method} (known: ${METHODS.map((m, i) => `${i} ${m}`).join(', ')})`);
}

/** The plane of tick t + 1 from the plane of t, the step's wind shifts and the step's cell delta. */
export function applyDelta(plane, g, shifts, payload) {
  return decodeChanges(payload, g, shiftPlane(plane, shifts, g));
}

// -- cell keyframes -------------------------------------------------------------------------

/** proto/cells.py check_spread_state: the states a spread smoothing can reach. */
export function checkSpreadState(s, spread) {
  let ok = s.published_age <= s.newer_age && s.newer_age <= s.older_age && s.older_age <= 3 * spread - 2;
  if (s.job_age !== null) ok = ok && s.job_age < Math.min(s.published_age, spread);
  if (!ok) throw new CodecError('BAD_FRAME', `cell keyframe: impossible spread state ${JSON.stringify(s)} for spread ${spread}`);
}

/**
 * A cell keyframe for grid `g` and the scene's `frames`/`spread` (no smoothing: 1 and 1):
 * {planes (newest first), spread: {older_age, newer_age, published_age, job_age} | null}.
 */
export function decodeKeyframe(payload, g, frames = 1, spread = 1) {
  if (!(frames >= 1 && frames <= MAX_SMOOTHING_FRAMES && spread >= 1 && spread <= MAX_SMOOTHING_SPREAD)) {
    throw new CodecError('BAD_FRAME', `smoothing frames ${frames} / spread ${spread} outside the scene limits`);
  }
  const r = new Reader(payload, 'cell keyframe');
  const flags = r.u8('header');
  const count = r.u16('header');
  if (flags !== 0 && flags !== 1) throw new CodecError('BAD_FRAME', `cell keyframe: unknown flags 0x${flags.toString(16)}`);
  if ((flags === 1) !== (spread > 1)) {
    throw new CodecError('BAD_FRAME', `cell keyframe ${flags ? 'carries' : 'lacks'} a spread state, the scene's spread is ${spread}`);
  }
  let state = null;
  if (flags) {
    const [older, newer, published, job] = [r.u32('spread state'), r.u32('spread state'), r.u32('spread state'), r.u32('spread state')];
    state = { older_age: older, newer_age: newer, published_age: published, job_age: job === NO_JOB ? null : job };
    checkSpreadState(state, spread);
  }
  const need = state === null ? frames : state.older_age + frames;
  if (count !== need) throw new CodecError('BAD_FRAME', `cell keyframe carries ${count} planes, the scene's smoothing needs ${need}`);
  const stepBytes = r.take(4 * g.nz * (count - 1), 'wind steps');
  const sv = new DataView(stepBytes.buffer, stepBytes.byteOffset, stepBytes.byteLength);
  let prev = new Uint32Array(g.words);
  const chron = [];
  for (let n = 0; n < count; n++) {
    const size = r.u32(`plane ${n} size`);
    const record = r.take(size, `plane ${n}`);
    let base = prev;
    if (n > 0) {
      const shifts = Array.from({ length: g.nz }, (_, k) => sv.getInt32(4 * ((n - 1) * g.nz + k), true));
      base = shiftPlane(prev, shifts, g);
    }
    prev = decodeChanges(record, g, base);
    chron.push(prev);
  }
  r.end();
  return { planes: chron.reverse(), spread: state };
}

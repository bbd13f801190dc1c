// The cell codec's payloads (proto/README.md, "Cell codec payloads"; proto/cells.py and
// proto/bitplanes.py): packed cld planes, the wind step on them, cell deltas (XOR,
// POSITIONS, RUNS, SPLIT) and cell keyframes.  Every count, length and zstd content size is
// checked against the known grid before anything is decompressed.  Pure functions, no DOM.
//
// A plane is a Uint32Array of nz·ny·nxw words, rows in (k, j) order, bit b of word w of a
// row is cell i = 32w + b; the padding bits past nx are always 0.
import { Decompress, decompress } from 'fzstd';
import { CodecError, checkOneFrame, zstdContentSize, zstdWindowSize } from './codec.js';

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

/** The content size one zstd frame declares, refused unless in [low, high] (read from its header only). */
function declaredIn(frame, low, high, what) {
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
  return declared;
}

/** One zstd frame whose declared content size must lie in [low, high], decompressed whole; checked before decompressing. */
export function decompressChecked(frame, low, high, what) {
  const declared = declaredIn(frame, low, high, what);
  let raw;
  try {
    raw = decompress(frame);
  } catch (e) {
    throw new CodecError('BAD_FRAME', `${what}: corrupt zstd data (${e.message})`);
  }
  if (raw.length !== declared) throw new CodecError('BAD_FRAME', `${what} decompressed to ${raw.length} bytes, it declares ${declared}`);
  return raw;
}

/** Values of a stream handed on at a time. */
export const STREAM_CHUNK_VALUES = 1 << 16;
/** The largest window a stream's zstd frame may have (proto/README.md; fzstd allocates it before the first block). */
export const MAX_STREAM_WINDOW_BYTES = 8 << 20;

/**
 * The content of one zstd frame (declared size in [low, high], one frame, a window of at most 8 MiB: all checked
 * before anything is allocated), handed to `onPiece` a block at a time (at most 128 KiB; fzstd's Decompress hands
 * on each block as it decodes it, beside its window): the stream is never held whole.
 */
export function decompressPieces(frame, low, high, what, onPiece) {
  const declared = declaredIn(frame, low, high, what);
  const window = zstdWindowSize(frame);
  if (window > MAX_STREAM_WINDOW_BYTES) {
    throw new CodecError('TOO_LARGE', `${what}: its zstd frame has a window of ${window} bytes, a stream may have at most ${MAX_STREAM_WINDOW_BYTES}`);
  }
  let got = 0;
  const d = new Decompress((piece) => {
    got += piece.length;
    if (got > declared) throw new CodecError('BAD_FRAME', `${what} decompresses past the ${declared} bytes it declares`);
    if (piece.length) onPiece(piece);
  });
  try {
    d.push(frame, true);
  } catch (e) {
    if (e instanceof CodecError) throw e;
    throw new CodecError('BAD_FRAME', `${what}: corrupt zstd data (${e.message})`);
  }
  if (got !== declared) throw new CodecError('BAD_FRAME', `${what} decompressed to ${got} bytes, it declares ${declared}`);
}

/** Bytes of the longest varint of a value < limit. */
export function maxVarintBytes(limit) {
  const top = Math.max(limit - 1, 1);
  return Math.max(1, Math.ceil(top.toString(2).length / 7));
}

/**
 * Exactly `count` shortest-form LEB128 varints, each < `limit`, from the frame's pieces (a varint may span two),
 * handed to `onValues(values, n)` at most STREAM_CHUNK_VALUES at a time (the array is reused).
 */
class VarintReader {
  constructor(count, limit, what, onValues) {
    Object.assign(this, { count, limit, what, onValues, width: maxVarintBytes(limit) });
    this.values = new Float64Array(Math.min(count, STREAM_CHUNK_VALUES));
    this.n = 0;                 // values in `values`
    this.total = 0;             // values read
    this.v = 0; this.scale = 1; this.len = 0;
  }

  feed(raw) {
    const { what, width, limit, values } = this;
    let { v, scale, len } = this;
    for (let i = 0; i < raw.length; i++) {
      const b = raw[i];
      if (this.total === this.count) throw new CodecError('BAD_FRAME', `${what}: holds more than the ${this.count} numbers it states`);
      if (++len > width) throw new CodecError('BAD_FRAME', `${what}: a number longer than ${width} bytes, the most the grid allows`);
      v += (b & 0x7f) * scale;
      scale *= 128;
      if (b & 0x80) continue;
      if (len > 1 && b === 0) throw new CodecError('BAD_FRAME', `${what}: a number is not in its shortest form`);
      if (v >= limit) throw new CodecError('BAD_FRAME', `${what}: a value of ${v}, the grid allows less than ${limit}`);
      values[this.n++] = v;
      this.total++;
      if (this.n === values.length) this.flush();
      v = 0; scale = 1; len = 0;
    }
    Object.assign(this, { v, scale, len });
  }

  flush() {
    if (this.n) this.onValues(this.values, this.n);
    this.n = 0;
  }

  finish() {
    if (this.len) throw new CodecError('BAD_FRAME', `${this.what}: ends inside a number`);
    this.flush();
    if (this.total !== this.count) throw new CodecError('BAD_FRAME', `${this.what}: holds ${this.total} complete numbers, expected ${this.count}`);
  }
}

/**
 * A stream (proto/README.md "Cell delta"), its values handed to `onValues(values, n)` a chunk at a time: the
 * gaps of a strictly increasing sequence of values < `universe` turned into the values (positions, ranks), or
 * with `total` given, `count` raw run lengths whose sum is at most `total`.  Returns the count.
 */
function decodeStream(r, universe, what, onValues, total = null) {
  const count = r.u32(`${what} count`);
  const bound = total === null ? universe : total + 1;
  const maxCount = total === null ? universe : 2 * universe;
  if (count > maxCount) throw new CodecError('TOO_LARGE', `${what}: ${count} entries, the grid has room for at most ${maxCount}`);
  if (count === 0) return 0;
  const frameBytes = r.u32(`${what} frame size`);
  const frame = r.take(frameBytes, `${what} frame`);
  let p = -1, sum = 0;
  const reader = new VarintReader(count, bound, what, (values, n) => {
    if (total !== null) {
      for (let i = 0; i < n; i++) if ((sum += values[i]) > total) throw new CodecError('BAD_FRAME', `${what}: runs cover more than the ${total} cells of the grid`);
    } else {
      for (let i = 0; i < n; i++) {
        p += values[i] + 1;
        if (p >= universe) throw new CodecError('BAD_FRAME', `${what}: position ${p} lies outside the ${universe} cells it numbers`);
        values[i] = p;
      }
    }
    onValues(values, n);
  });
  decompressPieces(frame, count, count * maxVarintBytes(bound), what, (piece) => reader.feed(piece));
  reader.finish();
  return count;
}

function flip(out, g, pos) {
  const row = Math.floor(pos / g.nx);
  const i = pos - row * g.nx;
  out[row * g.nxw + (i >>> 5)] ^= 1 << (i & 31);
}

/** Flip the `n` cells from flat index `p` on (rows of nx cells, a word at a time). */
function flipRange(out, g, p, n) {
  const { nx, nxw } = g;
  while (n > 0) {
    const row = Math.floor(p / nx), i = p - row * nx, take = Math.min(n, nx - i), base = row * nxw;
    for (let a = i, end = i + take; a < end;) {
      const w = a >>> 5, lo = a & 31, hi = Math.min(32, end - (w << 5));
      out[base + w] ^= hi - lo === 32 ? 0xffffffff : (((1 << (hi - lo)) - 1) << lo);
      a = (w << 5) + hi;
    }
    p += take;
    n -= take;
  }
}

/**
 * Sorted ranks among the set cells of `words` (set: true) or among its clear cells, turned into flips of the
 * plane `target()` gives: a cursor walks the words once, across the chunks of a stream.
 */
function rankFlipper(words, target, g, set) {
  const { nxw, mask } = g;
  let q = -1, seen = 0, x = 0, c = 0;
  return (ranks, n) => {
    const out = target();
    for (let k = 0; k < n; k++) {
      const rank = ranks[k];
      while (rank >= seen + c) {          // the universe check keeps rank below the count: q stays in the plane
        seen += c;
        q++;
        x = set ? words[q] : ~words[q] & ((q % nxw) === nxw - 1 ? mask : 0xffffffff);
        c = popcount(x);
      }
      out[q] ^= 1 << nthBit(x, rank - seen);
    }
  };
}

/**
 * The packed plane `shiftedBase XOR changes` a cell delta describes (proto/cells.py decode_changes):
 * `shiftedBase` is the plane of tick t after the step's wind shift; the result is the plane of t + 1.
 * Streams are decompressed and applied a piece at a time (proto/README.md "Viewer memory"); a refused payload
 * throws and leaves `shiftedBase` as it was (the changes go into a copy; with none, the result is `shiftedBase`).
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
    const pad = ~g.mask;
    for (let row = 0, q = g.nxw - 1; row < g.rows; row++, q += g.nxw) {
      if (changes[q] & pad) throw new CodecError('BAD_FRAME', `cell delta xor plane sets padding bits past x = ${g.nx}`);
    }
    for (let i = 0; i < g.words; i++) changes[i] ^= shiftedBase[i];
    r.end();
    return changes;
  }
  // the changes go into a copy made at the first change: a step that changes nothing shares its base (planes are
  // never written in place), so a keyframe of empty planes holds one plane's worth, not one per record
  let copy = null;
  const target = () => copy ?? (copy = shiftedBase.slice());
  if (method === 1) {                                    // POSITIONS
    decodeStream(r, g.cells, 'cell delta positions', (pos, n) => { const out = target(); for (let i = 0; i < n; i++) flip(out, g, pos[i]); });
    r.end();
    return copy ?? shiftedBase;
  }
  if (method === 2) {                                    // RUNS: zero-run, one-run - 1, ...
    let p = 0, k = 0;
    const count = decodeStream(r, g.cells, 'cell delta runs', (runs, n) => {
      const out = target();
      for (let i = 0; i < n; i++, k++) {
        if (k % 2 === 0) p += runs[i];
        else {
          const len = runs[i] + 1;
          if (p + len > g.cells) throw new CodecError('BAD_FRAME', `cell delta runs cover ${p + len} cells, the grid has ${g.cells}`);
          flipRange(out, g, p, len);
          p += len;
        }
      }
    }, g.cells);
    r.end();
    if (count % 2) throw new CodecError('BAD_FRAME', `cell delta runs: ${count} run lengths, expected zero-run/one-run pairs`);
    if (p > g.cells) throw new CodecError('BAD_FRAME', `cell delta runs cover ${p} cells, the grid has ${g.cells}`);
    return copy ?? shiftedBase;
  }
  if (method === 3) {                                    // SPLIT: deaths among the set cells, births among the clear
    let set = 0;
    for (let i = 0; i < g.words; i++) set += popcount(shiftedBase[i]);
    decodeStream(r, set, 'cell delta deaths', rankFlipper(shiftedBase, target, g, true));
    decodeStream(r, g.cells - set, 'cell delta births', rankFlipper(shiftedBase, target, g, false));
    r.end();
    return copy ?? shiftedBase;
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

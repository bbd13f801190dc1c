// The atlas codec of proto/README.md ("The atlas", "Keyframe", "Delta", "Hash"),
// for the page: zstd frames (fzstd), wrapping per-texel differences, BLAKE2b-128
// (hash-wasm: a real 16-byte-digest BLAKE2b, not a truncated BLAKE2b-512; WebAssembly
// embedded in the bundle, ~40x faster here than pure-JS blakejs, which took 190 ms
// for a 256x256x32 sky atlas).
// No DOM, no WebGL: node's test runner checks it against proto/vectors/frames.json.
import { decompress } from 'fzstd';
import { createBLAKE2b } from 'hash-wasm';

/** A payload the codec refuses; `code` is the protocol's ErrorCode name. */
export class CodecError extends Error {
  constructor(code, message) {
    super(message);
    this.code = code;
  }
}

const ZSTD_MAGIC = 0xfd2fb528;

/** Content size declared by a zstd frame header (RFC 8878, 3.1.1.1), or throws when absent. */
export function zstdContentSize(bytes) {
  if (bytes.length < 6) throw new CodecError('BAD_FRAME', `zstd frame of ${bytes.length} bytes is too short`);
  const magic = (bytes[0] | (bytes[1] << 8) | (bytes[2] << 16) | (bytes[3] << 24)) >>> 0;
  if (magic !== ZSTD_MAGIC) throw new CodecError('BAD_FRAME', 'not a zstd frame (bad magic number)');
  const fhd = bytes[4];
  const fcsFlag = fhd >> 6;
  const single = (fhd >> 5) & 1;
  const dictFlag = fhd & 3;
  let p = 5 + (single ? 0 : 1) + [0, 1, 2, 4][dictFlag];
  const fcsSize = [single ? 1 : 0, 2, 4, 8][fcsFlag];
  if (fcsSize === 0) throw new CodecError('BAD_FRAME', 'zstd frame does not declare its content size');
  if (bytes.length < p + fcsSize) throw new CodecError('BAD_FRAME', 'zstd frame header is cut short');
  let size = 0;
  for (let i = fcsSize - 1; i >= 0; i--) size = size * 256 + bytes[p + i];
  return fcsSize === 2 ? size + 256 : size;
}

/**
 * The window size of the zstd frame that starts `bytes` (RFC 8878 3.1.1.1.2): a single-segment frame's is its
 * content size.  A streaming decoder (fzstd's Decompress) allocates this much before the first block.
 */
export function zstdWindowSize(bytes) {
  const content = zstdContentSize(bytes);               // magic, a declared size, a whole header
  const fhd = bytes[4];
  if ((fhd >> 5) & 1) return content;
  const wd = bytes[5];
  const base = 2 ** (10 + (wd >> 3));
  return base + (base / 8) * (wd & 7);
}

/**
 * Bytes of the zstd frame that starts `bytes` (RFC 8878 3.1.1: its header, each block by its 3-byte header, the
 * checksum), read from the headers alone; throws when the frame is cut short or a block is malformed.
 */
export function zstdFrameLength(bytes) {
  zstdContentSize(bytes);                               // magic, and a declared size
  const fhd = bytes[4];
  if (fhd & 8) throw new CodecError('BAD_FRAME', 'zstd frame header sets its reserved bit');
  const single = (fhd >> 5) & 1;
  let p = 5 + (single ? 0 : 1) + [0, 1, 2, 4][fhd & 3] + [single ? 1 : 0, 2, 4, 8][fhd >> 6];
  for (;;) {
    if (bytes.length < p + 3) throw new CodecError('BAD_FRAME', 'zstd frame cut short in a block header');
    const head = bytes[p] | (bytes[p + 1] << 8) | (bytes[p + 2] << 16);
    const type = (head >> 1) & 3, size = head >>> 3;
    if (type === 3) throw new CodecError('BAD_FRAME', 'zstd frame holds a block of the reserved type');
    if (size > 1 << 17) throw new CodecError('BAD_FRAME', `zstd block of ${size} bytes, the most is 128 KiB`);
    p += 3 + (type === 1 ? 1 : size);
    if (head & 1) break;
  }
  p += (fhd >> 2) & 1 ? 4 : 0;                          // content checksum
  if (bytes.length < p) throw new CodecError('BAD_FRAME', 'zstd frame cut short');
  return p;
}

/**
 * One zstd frame filling `bytes` exactly (fzstd would go on to decode any frames after the first, allocating
 * what each declares): refused, naming `what`, before anything is allocated when other bytes follow it.
 */
export function checkOneFrame(bytes, what) {
  let n;
  try {
    n = zstdFrameLength(bytes);
  } catch (e) {
    throw new CodecError('BAD_FRAME', `${what}: ${e.message}`);
  }
  if (n !== bytes.length) throw new CodecError('BAD_FRAME', `${what}: ${bytes.length - n} trailing bytes after its zstd frame`);
}

/** Decompress one zstd frame that must hold exactly `expected` bytes; the size is checked before decompressing. */
export function decompressExact(bytes, expected, what) {
  const declared = zstdContentSize(bytes);
  if (declared !== expected) {
    throw new CodecError(declared > expected ? 'TOO_LARGE' : 'BAD_FRAME',
      `${what}: zstd frame declares ${declared} bytes, expected ${expected}`);
  }
  checkOneFrame(bytes, what);
  let out;
  try {
    out = decompress(bytes);
  } catch (e) {
    throw new CodecError('BAD_FRAME', `${what}: corrupt zstd frame (${e.message})`);
  }
  if (out.length !== expected) throw new CodecError('BAD_FRAME', `${what}: zstd data holds ${out.length} bytes, expected ${expected}`);
  return out;
}

/** Sizes of an atlas layout (Welcome.scene.atlas), checked like proto/atlas.py. */
export function layoutSizes(layout) {
  const { nx, ny, nz, bits, cols, rows } = layout;
  if (![nx, ny, nz, cols, rows].every((v) => Number.isInteger(v) && v > 0)) throw new CodecError('BAD_FRAME', 'atlas layout has a zero or missing side');
  if (bits !== 8 && bits !== 16) throw new CodecError('BAD_FRAME', `atlas bits must be 8 or 16, got ${bits}`);
  const wantRows = Math.floor(Math.sqrt(nz));
  if (rows !== wantRows || cols !== Math.ceil(nz / rows)) {
    throw new CodecError('BAD_FRAME', `atlas ${cols}x${rows} tiles does not match nz=${nz} (rows floor(sqrt(nz)), cols ceil(nz/rows))`);
  }
  const bpt = bits / 8;
  const width = cols * nx;
  const height = rows * ny;
  return { width, height, bpt, atlasBytes: width * height * bpt, tileBytes: nx * ny * bpt, max: bits === 8 ? 255 : 65535 };
}

let hasher = null;

/** Compiles the hash's WebAssembly (embedded in the bundle); await once before hashing. */
export async function ready() {
  if (!hasher) hasher = await createBLAKE2b(128);
}

/** BLAKE2b with a 16-byte digest, no key (RFC 7693). */
export function atlasHash(bytes) {
  if (!hasher) throw new Error('codec not ready: await ready() first');
  hasher.init();
  hasher.update(bytes);
  return hasher.digest('binary');
}

export function toHex(bytes) {
  let s = '';
  for (const b of bytes) s += b.toString(16).padStart(2, '0');
  return s;
}

function equalBytes(a, b) {
  if (a.length !== b.length) return false;
  for (let i = 0; i < a.length; i++) if (a[i] !== b[i]) return false;
  return true;
}

const littleEndian = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

/**
 * The page's copy of the atlas, raw bytes as on the wire.  `valid` is false until a
 * keyframe arrives and after any hash mismatch: the page shows a replica only while valid.
 */
export class AtlasReplica {
  constructor(layout) {
    this.layout = layout;
    this.sizes = layoutSizes(layout);
    this.atlas = new Uint8Array(this.sizes.atlasBytes);
    this.tick = null;
    this.valid = false;
    this.hash = null;
  }

  /**
   * Apply a Keyframe ({tick, atlas, atlas_hash}) or a Delta ({base_tick, tick, tiles, diffs, atlas_hash}).
   * Throws CodecError for a malformed payload (the replica is untouched) or a delta on another
   * baseline; returns {tick, kind, tiles, hashOk}.  On hashOk false the replica is invalid: ask for a keyframe.
   */
  apply(frame, kind) {
    const { nz } = this.layout;
    let tiles;
    if (kind === 'keyframe') {
      const atlas = decompressExact(frame.atlas, this.sizes.atlasBytes, 'keyframe atlas');
      this.atlas = atlas.byteOffset % 4 ? atlas.slice() : atlas;   // word views (16-bit texels, 8-bit deltas) need alignment
      tiles = null;                              // all of them
    } else {
      if (!this.valid || frame.base_tick !== this.tick) {
        throw new CodecError('UNEXPECTED_MESSAGE', `delta from tick ${frame.base_tick} does not apply to the replica at tick ${this.tick}`);
      }
      tiles = Array.from(frame.tiles);
      for (let i = 0; i < tiles.length; i++) {
        if (!(tiles[i] < nz) || (i > 0 && tiles[i] <= tiles[i - 1])) {
          throw new CodecError('BAD_FRAME', `delta tiles must be strictly increasing and < nz=${nz}`);
        }
      }
      const expected = tiles.length * this.sizes.tileBytes;
      if (expected && !frame.diffs.length) throw new CodecError('BAD_FRAME', 'delta lists tiles but carries no diffs');
      const diffs = frame.diffs.length ? decompressExact(frame.diffs, expected, 'delta diffs') : new Uint8Array(0);
      this.applyDiffs(tiles, diffs);
    }
    this.tick = frame.tick;
    this.hash = atlasHash(this.atlas);
    this.valid = equalBytes(this.hash, frame.atlas_hash);
    return { tick: frame.tick, kind, tiles, hashOk: this.valid };
  }

  applyDiffs(tiles, diffs) {
    const { nx, ny, cols } = this.layout;
    const { width, bpt } = this.sizes;
    if (bpt === 1 && nx % 4 === 0 && this.atlas.byteOffset % 4 === 0 && diffs.byteOffset % 4 === 0) {
      // four texels a word: per-byte wrapping add without carries across bytes (SWAR)
      const a = new Uint32Array(this.atlas.buffer, this.atlas.byteOffset, this.atlas.length >> 2);
      const d = new Uint32Array(diffs.buffer, diffs.byteOffset, diffs.length >> 2);
      const w4 = width >> 2, nx4 = nx >> 2;
      let p = 0;
      for (const z of tiles) {
        const r0 = Math.floor(z / cols) * ny;
        const c0 = ((z % cols) * nx) >> 2;
        for (let j = 0; j < ny; j++) {
          let q = (r0 + j) * w4 + c0;
          for (let i = 0; i < nx4; i++, q++, p++) {
            const x = a[q], y = d[p];
            a[q] = ((x & 0x7f7f7f7f) + (y & 0x7f7f7f7f)) ^ ((x ^ y) & 0x80808080);
          }
        }
      }
      return;
    }
    // one texel an element, 8 or 16 bits: the typed array's store wraps the sum
    if (bpt === 2 && !littleEndian) throw new CodecError('INTERNAL', '16-bit atlases need a little-endian host');
    const a = bpt === 1 ? this.atlas : new Uint16Array(this.atlas.buffer, this.atlas.byteOffset, this.atlas.length / 2);
    const d = bpt === 1 ? diffs : new Uint16Array(diffs.buffer.slice(diffs.byteOffset, diffs.byteOffset + diffs.length));
    let p = 0;
    for (const z of tiles) {
      const r0 = Math.floor(z / cols) * ny;
      const c0 = (z % cols) * nx;
      for (let j = 0; j < ny; j++) {
        let q = (r0 + j) * width + c0;
        for (let i = 0; i < nx; i++, q++, p++) a[q] += d[p];
      }
    }
  }

  /** Density in [0, 1] as float32, the whole atlas image (rows·ny × cols·nx) or one tile. */
  density(tile = null) {
    return densityOf(this.layout, this.sizes, this.atlas, tile);
  }
}

/** Density in [0, 1] as float32 of raw atlas bytes: the whole atlas image (rows·ny × cols·nx) or one tile. */
export function densityOf(layout, sizes, atlas, tile = null) {
  const { nx, ny, cols } = layout;
  const { width, height, bpt, max } = sizes;
  const src = bpt === 1 ? atlas : new Uint16Array(atlas.buffer, atlas.byteOffset, atlas.length / 2);
  if (tile === null) {
    const out = new Float32Array(width * height);
    for (let i = 0; i < out.length; i++) out[i] = src[i] / max;
    return out;
  }
  const out = new Float32Array(nx * ny);
  const r0 = Math.floor(tile / cols) * ny;
  const c0 = (tile % cols) * nx;
  for (let j = 0; j < ny; j++) {
    const q = (r0 + j) * width + c0;
    for (let i = 0; i < nx; i++) out[j * nx + i] = src[q + i] / max;
  }
  return out;
}

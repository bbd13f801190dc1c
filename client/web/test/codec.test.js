// The page's decoder against proto/vectors/frames.json: every frame both ways, then the
// keyframe and delta vectors applied to the vectors' atlas, hash included.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { AtlasReplica, CodecError, atlasHash, toHex, zstdContentSize, decompressExact } from '../src/codec.js';
import { vectors, codec, fromHex, byName, decode } from './vectors.js';

// The vectors write bytes fields as {hex} and leave out sub-messages that are not set;
// the decoder gives Uint8Array and null for an unset sub-message.
function plain(v) {
  if (v instanceof Uint8Array) return { hex: toHex(v) };
  if (Array.isArray(v)) return v.map(plain);
  if (v && typeof v === 'object') {
    return Object.fromEntries(Object.entries(v).filter(([, x]) => x !== null).map(([k, x]) => [k, plain(x)]));
  }
  return v;
}
function wire(v) {
  if (Array.isArray(v)) return v.map(wire);
  if (v && typeof v === 'object') {
    if (Object.keys(v).length === 1 && typeof v.hex === 'string') return fromHex(v.hex);
    return Object.fromEntries(Object.entries(v).map(([k, x]) => [k, wire(x)]));
  }
  return v;
}

for (const f of vectors.frames) {
  test(`vector ${f.name}: bytes decode to the message`, () => {
    const { body, message } = codec.decode(fromHex(f.hex));
    assert.equal(body, f.body);
    // float fields come back as float32 widened to double, as the vectors write them
    assert.deepEqual(plain(message), f.message);
  });
  test(`vector ${f.name}: the message encodes to the bytes`, () => {
    assert.equal(toHex(codec.encode(f.body, wire(f.message))), f.hex);
  });
}

test('BLAKE2b-128 of the vectors atlas is the keyframe hash (a 16-byte digest, not truncated BLAKE2b-512)', () => {
  assert.equal(toHex(atlasHash(fromHex(vectors.atlas.new_hex))), byName.keyframe.message.atlas_hash.hex);
});

test('keyframe, then delta and empty delta, give the vectors new atlas with a good hash', () => {
  const layout = vectors.atlas.layout;
  const r = new AtlasReplica(layout);
  const k = r.apply(decode('keyframe'), 'keyframe');
  assert.equal(k.hashOk, true);
  assert.equal(toHex(r.atlas), vectors.atlas.new_hex);
  const e = r.apply(decode('delta_empty'), 'delta');
  assert.deepEqual([e.tick, e.hashOk, e.tiles], [4, true, []]);

  const d = new AtlasReplica(layout);
  d.atlas = fromHex(vectors.atlas.base_hex);
  d.valid = true;
  d.tick = 2;
  const applied = d.apply(decode('delta'), 'delta');
  assert.deepEqual([applied.tick, applied.hashOk, applied.tiles], [3, true, [1]]);
  assert.equal(toHex(d.atlas), vectors.atlas.new_hex);
});

test('a delta on another baseline is refused and leaves the replica alone', () => {
  const r = new AtlasReplica(vectors.atlas.layout);
  r.apply(decode('keyframe'), 'keyframe');
  const before = toHex(r.atlas);
  assert.throws(() => r.apply({ ...decode('delta'), base_tick: 7 }, 'delta'), (e) => e instanceof CodecError && /does not apply/.test(e.message));
  assert.equal(toHex(r.atlas), before);
  assert.equal(r.tick, 3);
});

test('a wrong hash marks the replica invalid (never shown), and the next delta is refused', () => {
  const r = new AtlasReplica(vectors.atlas.layout);
  const kf = decode('keyframe');
  const bad = { ...kf, atlas_hash: new Uint8Array(16) };
  assert.equal(r.apply(bad, 'keyframe').hashOk, false);
  assert.equal(r.valid, false);
  assert.throws(() => r.apply(decode('delta_empty'), 'delta'), CodecError);
});

test('tiles out of order or past nz are refused before anything is applied', () => {
  const r = new AtlasReplica(vectors.atlas.layout);
  r.apply(decode('keyframe'), 'keyframe');
  for (const tiles of [[3], [1, 1], [2, 1]]) {
    assert.throws(() => r.apply({ ...decode('delta'), base_tick: 3, tiles }, 'delta'), /strictly increasing/);
  }
  assert.equal(toHex(r.atlas), vectors.atlas.new_hex);
});

test('zstd frames: the declared size is checked before decompressing', () => {
  const atlas = fromHex(byName.keyframe.message.atlas.hex);
  assert.equal(zstdContentSize(atlas), 24);
  assert.throws(() => decompressExact(atlas, 23, 'x'), (e) => e.code === 'TOO_LARGE');
  assert.throws(() => decompressExact(atlas, 25, 'x'), (e) => e.code === 'BAD_FRAME');
  const noSize = atlas.slice();
  noSize[4] = 0x00;                          // frame header: no single segment, no content size
  assert.throws(() => zstdContentSize(noSize), /does not declare/);
  assert.throws(() => zstdContentSize(fromHex('00112233445566')), /bad magic/);
  const trailing = new Uint8Array([...atlas, ...atlas]);
  assert.throws(() => decompressExact(trailing, 24, 'x'), /33 trailing bytes after its zstd frame/);   // before decoding the second
  const cut = atlas.slice(0, atlas.length - 3);
  assert.throws(() => decompressExact(cut, 24, 'x'), (e) => e.code === 'BAD_FRAME');
});

test('a 16-bit atlas: differences wrap at 2^16, little-endian', () => {
  const layout = { nx: 2, ny: 1, nz: 1, bits: 16, cols: 1, rows: 1 };
  const r = new AtlasReplica(layout);
  r.atlas = Uint8Array.from([0xff, 0xff, 0x01, 0x00]);  // 65535, 1
  r.applyDiffs([0], Uint8Array.from([0x02, 0x00, 0xff, 0xff]));  // +2, -1
  assert.deepEqual(Array.from(r.atlas), [0x01, 0x00, 0x00, 0x00]);
  assert.deepEqual(Array.from(r.density()), [Math.fround(1 / 65535), 0]);
});

for (const nx of [8, 5]) test(`8-bit differences wrap per byte as the README's formula (nx ${nx}: ${nx % 4 ? 'texel loop' : 'four texels a word'})`, () => {
  const layout = { nx, ny: 3, nz: 5, bits: 8, cols: 3, rows: 2 };
  const fast = new AtlasReplica(layout);
  const slow = new AtlasReplica({ ...layout });
  let seed = 7;
  const rnd = () => (seed = (seed * 1103515245 + 12345) >>> 0) >>> 24;
  for (let i = 0; i < fast.atlas.length; i++) fast.atlas[i] = slow.atlas[i] = rnd();
  const tiles = [0, 2, 4];
  const diffs = Uint8Array.from({ length: tiles.length * nx * 3 }, rnd);
  fast.applyDiffs(tiles, diffs);
  // the reference: texel by texel, by the README's formula
  const width = layout.cols * layout.nx;
  let p = 0;
  for (const z of tiles) {
    for (let j = 0; j < layout.ny; j++) {
      for (let i = 0; i < layout.nx; i++, p++) {
        const q = (Math.floor(z / layout.cols) * layout.ny + j) * width + (z % layout.cols) * layout.nx + i;
        slow.atlas[q] = (slow.atlas[q] + diffs[p]) % 256;
      }
    }
  }
  assert.deepEqual(Array.from(fast.atlas), Array.from(slow.atlas));
});

// The page's decoding off the main thread (src/decoder.js), over proto/vectors/frames.json: what
// the Decoder sends back is the density of the replica it built, only for frames whose hash matched;
// after a failure it drops deltas until a keyframe; refused payloads come back as the codec's errors.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { CellReplica } from '../src/cell_replica.js';
import { AtlasReplica, atlasHash, toHex } from '../src/codec.js';
import { Decoder, InlineDecoder } from '../src/decoder.js';
import { zstdCompress } from './zstd_helper.js';
import { vectors, codec, fromHex, decode } from './vectors.js';

// the atlas vectors' delta goes from their base atlas at tick 2: that base as a keyframe
const base = fromHex(vectors.atlas.base_hex);
const baseKeyframe = { tick: 2, atlas: zstdCompress(base), atlas_hash: atlasHash(base) };

for (const [codecName, welcome, keyframe, delta, Replica] of [
  ['CODEC_ATLAS', 'welcome', () => baseKeyframe, 'delta', AtlasReplica],
  ['CODEC_CELLS', 'welcome_cells_8bit', () => decode('cell_keyframe_8bit'), 'cell_delta_8bit', CellReplica],
]) {
  test(`${codecName}: densities of matching frames only, deltas dropped after a failure until a keyframe`, () => {
    const w = decode(welcome);
    const d = new Decoder();
    assert.deepEqual(d.handle({ op: 'reset', codec: codecName, layout: w.scene.atlas, scene: w.scene })[0], { ok: true });
    // a delta before any keyframe is dropped, not applied
    assert.deepEqual(d.handle({ op: 'frame', message: decode(delta), kind: 'delta' })[0], { dropped: true });
    const here = new Replica(w.scene.atlas, w.scene);     // the same frames applied on this thread
    const k = keyframe();
    here.apply(k, 'keyframe');
    const [kr, transfer] = d.handle({ op: 'frame', message: k, kind: 'keyframe' });
    assert.equal(kr.hashOk, true);
    assert.equal(toHex(kr.hash), toHex(k.atlas_hash));
    assert.deepEqual(transfer, [kr.density.buffer]);
    assert.deepEqual(kr.density, here.density());
    const good = decode(delta);
    here.apply(good, 'delta');
    const [dr] = d.handle({ op: 'frame', message: good, kind: 'delta' });
    assert.equal(dr.hashOk, true);
    assert.ok(dr.tiles.length > 0, 'a delta that changes nothing would prove little');
    const { nx, ny } = w.scene.atlas;
    const tiles = dr.tiles;
    assert.equal(dr.density.length, tiles.length * nx * ny);
    tiles.forEach((z, i) => assert.deepEqual(dr.density.subarray(i * nx * ny, (i + 1) * nx * ny), here.density(z)));
    // a wrong hash: no density comes back, and the deltas after it are dropped until a keyframe
    const bad = { ...decode(delta), atlas_hash: new Uint8Array(16) };
    const d2 = new Decoder();
    d2.handle({ op: 'reset', codec: codecName, layout: w.scene.atlas, scene: w.scene });
    d2.handle({ op: 'frame', message: keyframe(), kind: 'keyframe' });
    const [br, none] = d2.handle({ op: 'frame', message: bad, kind: 'delta' });
    assert.equal(br.hashOk, false);
    assert.equal(br.density, null);
    assert.deepEqual(none, []);
    assert.deepEqual(d2.handle({ op: 'frame', message: decode(delta), kind: 'delta' })[0], { dropped: true });
    assert.equal(d2.handle({ op: 'frame', message: keyframe(), kind: 'keyframe' })[0].hashOk, true);
  });
}

test('refused payloads come back as the codec errors, and the decoder waits for a keyframe after them', () => {
  const w = decode('welcome');
  const d = new Decoder();
  const [r] = d.handle({ op: 'reset', codec: 'CODEC_ATLAS', layout: { ...w.scene.atlas, bits: 12 }, scene: w.scene });
  assert.equal(r.error.code, 'BAD_FRAME');
  assert.match(r.error.message, /bits must be 8 or 16/);
  assert.equal(d.handle({ op: 'frame', message: decode('keyframe'), kind: 'keyframe' })[0].error.code, 'UNEXPECTED_MESSAGE');
  d.handle({ op: 'reset', codec: 'CODEC_ATLAS', layout: w.scene.atlas, scene: w.scene });
  const k = decode('keyframe');
  const [cut] = d.handle({ op: 'frame', message: { ...k, atlas: k.atlas.subarray(0, 5) }, kind: 'keyframe' });
  assert.equal(cut.error.code, 'BAD_FRAME');
  assert.deepEqual(d.handle({ op: 'frame', message: decode('delta'), kind: 'delta' })[0], { dropped: true });
});

test('the inline decoder answers in order, as the worker does', async () => {
  const w = decode('welcome');
  const d = new InlineDecoder();
  const replies = await Promise.all([
    d.request({ op: 'reset', codec: 'CODEC_ATLAS', layout: w.scene.atlas, scene: w.scene }),
    d.request({ op: 'frame', message: decode('keyframe'), kind: 'keyframe' }),
    d.request({ op: 'frame', message: decode('delta_empty'), kind: 'delta' }),
  ]);
  assert.deepEqual(replies[0], { ok: true });
  assert.equal(replies[1].kind, 'keyframe');
  assert.equal(replies[2].kind, 'delta');
  assert.equal(replies[2].hashOk, true);
});

// -- a decoder that cannot be blown up, and that recovers after any failure (issue 19, items 2 and 5) ------

/** A zstd frame declaring `n` bytes (a raw block of them is never sent: only the header matters). */
function declaring(n) {
  const head = [0x28, 0xb5, 0x2f, 0xfd, 0xa0, n & 255, (n >>> 8) & 255, (n >>> 16) & 255, n >>> 24];
  return Uint8Array.from([...head, 0x01, 0x00, 0x00]);   // one empty raw block, last
}

test('zstd frames followed by frames that each declare 1 GB are refused before anything is allocated', async () => {
  const { decompressExact, zstdFrameLength } = await import('../src/codec.js');
  const { decompressChecked } = await import('../src/cells.js');
  const good = zstdCompress(new Uint8Array(16));
  assert.equal(zstdFrameLength(good), good.length);
  const bomb = Uint8Array.from([...good, ...declaring(1 << 30), ...declaring(1 << 30)]);
  const before = process.memoryUsage().arrayBuffers;
  const t0 = performance.now();
  assert.throws(() => decompressExact(bomb, 16, 'keyframe atlas'), (e) => e.code === 'BAD_FRAME' && /trailing bytes/.test(e.message));
  assert.throws(() => decompressChecked(bomb, 16, 16, 'cell delta xor plane'), (e) => e.code === 'BAD_FRAME' && /trailing bytes/.test(e.message));
  assert.ok(performance.now() - t0 < 1000, 'refused from the headers, not by decoding');
  assert.ok(process.memoryUsage().arrayBuffers - before < 64 << 20, 'nothing near a gigabyte was allocated');
  // a frame cut short, or a block of the reserved type, is refused by its headers as well
  assert.throws(() => zstdFrameLength(good.subarray(0, good.length - 1)), /cut short/);
  const reserved = good.slice();
  reserved[9] |= 6;                                      // block type 3
  assert.throws(() => zstdFrameLength(reserved), /reserved type/);
});

test('a 4-byte SceneUpdate without a scene fails that request alone, on the main thread too, and the decoder goes on', async () => {
  const w = decode('welcome_cells_8bit');
  const d = new InlineDecoder();
  assert.deepEqual(await d.request({ op: 'reset', codec: 'CODEC_CELLS', layout: w.scene.atlas, scene: w.scene }), { ok: true });
  const bad = await d.request({ op: 'scene', tick: 3, scene: undefined });
  assert.equal(bad.error.code, 'BAD_FRAME');
  assert.match(bad.error.message, /without a scene/);
  const k = decode('cell_keyframe_8bit');
  const after = await d.request({ op: 'frame', message: k, kind: 'keyframe' });
  assert.equal(after.hashOk, true, 'the next keyframe decodes');
});

test('a fault inside the decoder (not a codec refusal) is an error reply; the next keyframe decodes, the deltas before it wait', async () => {
  const w = decode('welcome_cells_8bit');
  const d = new InlineDecoder();
  await d.request({ op: 'reset', codec: 'CODEC_CELLS', layout: w.scene.atlas, scene: w.scene });
  const replica = d.decoder.replica;
  const apply = replica.apply.bind(replica);
  replica.apply = () => { throw new TypeError("Cannot read properties of undefined (reading 'atlas')"); };
  const failed = await d.request({ op: 'frame', message: decode('cell_keyframe_8bit'), kind: 'keyframe' });
  assert.equal(failed.error.code, 'BAD_FRAME');
  assert.match(failed.error.message, /decoder failed/);
  replica.apply = apply;
  assert.deepEqual(await d.request({ op: 'frame', message: decode('cell_delta_8bit'), kind: 'delta' }), { dropped: true });
  const k = await d.request({ op: 'frame', message: decode('cell_keyframe_8bit'), kind: 'keyframe' });
  assert.equal(k.hashOk, true);
  assert.equal((await d.request({ op: 'frame', message: decode('cell_delta_8bit'), kind: 'delta' })).hashOk, true);
});

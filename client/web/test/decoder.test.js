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

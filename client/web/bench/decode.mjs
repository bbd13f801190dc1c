// Decode ms per tick in node (V8, as in Chromium) over captured frames: a file of
// u32-length-prefixed Frame bytes, the Welcome first, then a keyframe and that scene's deltas
// (and any SceneUpdates), of either codec.
//   node bench/decode.mjs FRAMES [--json]   (FRAMES from bench/capture_frames.py)
// Atlas codec: splits the time into zstd, difference apply and hash.  Cell codec: into the
// payload decode (zstd, wind shift, flips), the integer smoothing (atlas bytes) and the hash.
import { readFileSync } from 'node:fs';
import { decompress } from 'fzstd';
import { AtlasReplica, atlasHash, ready } from '../src/codec.js';
import { CellReplica } from '../src/cell_replica.js';
import { frameCodec } from '../src/wire.js';

await ready();
const [file, ...flags] = process.argv.slice(2);
const codec = frameCodec(readFileSync(new URL('../../../proto/flatcloud.proto', import.meta.url), 'utf8'));
const data = readFileSync(file);
const frames = [];
for (let p = 0; p < data.length;) {
  const n = data.readUInt32LE(p);
  frames.push({ ...codec.decode(new Uint8Array(data.buffer, data.byteOffset + p + 4, n)), bytes: n });
  p += 4 + n;
}
const [welcome, ...stream] = frames;
if (welcome.body !== 'welcome') throw new Error(`${file}: the first frame is ${welcome.body}, not the Welcome`);
const cells = welcome.message.codec === 'CODEC_CELLS';
const { scene } = welcome.message;
const KIND = { keyframe: 'keyframe', delta: 'delta', cell_keyframe: 'keyframe', cell_delta: 'delta' };
const times = { keyframe: [], delta: [], zstd: [], hash: [], decode: [], smooth: [] };
for (let rep = 0; rep < 5; rep++) {
  const r = cells ? new CellReplica(scene.atlas, scene) : new AtlasReplica(scene.atlas);
  for (const { body, message } of stream) {
    if (body === 'scene_update') {
      if (cells) r.sceneUpdate(message.tick, message.scene);
      continue;
    }
    const kind = KIND[body];
    const t0 = performance.now();
    const a = r.apply(message, kind);
    times[kind].push(performance.now() - t0);
    if (!a.hashOk) throw new Error(`hash mismatch at tick ${a.tick}`);
    if (cells) {
      if (kind === 'delta') for (const k of ['decode', 'smooth', 'hash']) times[k].push(r.times[k]);
      continue;
    }
    const t1 = performance.now();
    decompress(kind === 'keyframe' ? message.atlas : message.diffs);
    const t2 = performance.now();
    atlasHash(r.atlas);
    times.zstd.push(t2 - t1);
    times.hash.push(performance.now() - t2);
  }
}
const med = (a) => (a.length ? a.sort((x, y) => x - y)[a.length >> 1] : NaN);
const deltas = stream.filter((f) => KIND[f.body] === 'delta');
const layout = scene.atlas;
const out = {
  codec: cells ? 'cells' : 'atlas', grid: `${layout.nx}x${layout.ny}x${layout.nz}`, bits: layout.bits, frames: stream.length,
  keyframe_ms: med(times.keyframe), delta_ms: med(times.delta),
  delta_bytes: med(deltas.map((f) => f.bytes)), keyframe_bytes: stream.find((f) => KIND[f.body] === 'keyframe')?.bytes,
  parts_ms: cells ? { decode: med(times.decode), smooth: med(times.smooth), hash: med(times.hash) } : { zstd: med(times.zstd), hash: med(times.hash) },
};
if (flags.includes('--json')) console.log(JSON.stringify(out));
else {
  const parts = Object.entries(out.parts_ms).map(([k, v]) => `${k} ${v.toFixed(2)} ms`).join(', ');
  console.log(`${out.codec} ${out.grid} ${out.bits}-bit: frames ${out.frames}  keyframe ${out.keyframe_ms.toFixed(2)} ms  ` +
    `delta ${out.delta_ms.toFixed(2)} ms (of which ${parts})  delta ${out.delta_bytes} B, keyframe ${out.keyframe_bytes} B`);
}

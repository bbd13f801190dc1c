// Decode ms per frame in node (V8, as in Chromium) over captured frames: a file of
// u32-length-prefixed Frame bytes, the first a keyframe, after it that scene's deltas.
//   node bench/decode.mjs FRAMES LAYOUT_JSON   (both from bench/capture_frames.py)
// Splits the time into zstd, difference apply and hash.
import { readFileSync } from 'node:fs';
import { decompress } from 'fzstd';
import { AtlasReplica, atlasHash, ready } from '../src/codec.js';
import { frameCodec } from '../src/wire.js';

await ready();
const [file, layoutJson] = process.argv.slice(2);
const codec = frameCodec(readFileSync(new URL('../../../proto/flatcloud.proto', import.meta.url), 'utf8'));
const data = readFileSync(file);
const frames = [];
for (let p = 0; p < data.length;) {
  const n = data.readUInt32LE(p);
  frames.push(codec.decode(new Uint8Array(data.buffer, data.byteOffset + p + 4, n)));
  p += 4 + n;
}
const layout = JSON.parse(layoutJson);
const times = { keyframe: [], delta: [], zstd: [], hash: [] };
for (let rep = 0; rep < 5; rep++) {
  const r = new AtlasReplica(layout);
  for (const { body, message } of frames) {
    const t0 = performance.now();
    const a = r.apply(message, body);
    times[body].push(performance.now() - t0);
    if (!a.hashOk) throw new Error(`hash mismatch at tick ${a.tick}`);
    const t1 = performance.now();
    decompress(body === 'keyframe' ? message.atlas : message.diffs);
    const t2 = performance.now();
    atlasHash(r.atlas);
    times.zstd.push(t2 - t1);
    times.hash.push(performance.now() - t2);
  }
}
const med = (a) => a.sort((x, y) => x - y)[a.length >> 1].toFixed(2);
console.log(`frames ${frames.length}  keyframe ${med(times.keyframe)} ms  delta ${med(times.delta)} ms  (of which zstd ${med(times.zstd)} ms, hash ${med(times.hash)} ms)`);

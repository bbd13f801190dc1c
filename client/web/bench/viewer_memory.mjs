// The page's decoder's peak memory on one cell keyframe (flatcloud bench viewer-memory --viewer page runs it):
//   node --expose-gc bench/viewer_memory.mjs FRAMES
// FRAMES: u32-LE-length-prefixed Frame bytes: the Welcome, a first CellKeyframe (the steady state the
// decoder then holds) and a second one, measured.  The very Decoder the page's worker runs (src/decoder.js;
// the main thread runs the same one when #worker=0), with the frame parsed from its bytes as the page
// parses it (src/wire.js).  Prints one JSON line: the resident set's growth to its peak (Linux clear_refs
// and VmHWM, as the Python viewer's bench does), the peak itself, and the seconds the frame took.
import { readFileSync, writeFileSync } from 'node:fs';
import { ready } from '../src/codec.js';
import { Decoder } from '../src/decoder.js';
import { frameCodec } from '../src/wire.js';

function status(field) {
  const line = readFileSync('/proc/self/status', 'utf8').split('\n').find((l) => l.startsWith(`${field}:`));
  if (!line) throw new Error(`/proc/self/status has no ${field}`);
  return Number(line.split(/\s+/)[1]) * 1024;
}

await ready();
const codec = frameCodec(readFileSync(new URL('../../../proto/flatcloud.proto', import.meta.url), 'utf8'));
const data = readFileSync(process.argv[2]);
const raw = [];
for (let p = 0; p < data.length;) {
  const n = data.readUInt32LE(p);
  raw.push(new Uint8Array(data.buffer, data.byteOffset + p + 4, n).slice());
  p += 4 + n;
}
const [welcomeBytes, firstBytes, secondBytes] = raw;
const welcome = codec.decode(welcomeBytes).message;
const decoder = new Decoder();
const reset = decoder.handle({ op: 'reset', codec: welcome.codec, layout: welcome.scene.atlas, scene: welcome.scene })[0];
if (!reset.ok) throw new Error(`the Welcome was refused: ${JSON.stringify(reset)}`);
const first = decoder.handle({ op: 'frame', message: codec.decode(firstBytes).message, kind: 'keyframe' })[0];
if (!first.hashOk) throw new Error(`the first keyframe did not apply: ${JSON.stringify(first.error ?? first.hash)}`);
first.density = null;                                   // the page hands it to the renderer and lets it go
raw.length = 0;
globalThis.gc?.();
globalThis.gc?.();
writeFileSync('/proc/self/clear_refs', '5');             // VmHWM := VmRSS
const base = status('VmRSS');
const t0 = performance.now();
const second = decoder.handle({ op: 'frame', message: codec.decode(secondBytes).message, kind: 'keyframe' })[0];
const seconds = (performance.now() - t0) / 1000;
const peak = status('VmHWM');
if (!second.hashOk) throw new Error(`the second keyframe did not apply: ${JSON.stringify(second.error ?? second.hash)}`);
console.log(JSON.stringify({ rss_growth: peak - base, rss_peak: peak, rss_base: base, seconds, density_bytes: second.density.byteLength }));

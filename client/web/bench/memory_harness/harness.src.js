// The page's decoder on one cell keyframe, in Chromium (flatcloud bench viewer-memory --viewer page-worker|page-main):
// frames.bin beside this page holds u32-LE-length-prefixed Frame bytes (the Welcome, a first keyframe, a second).
// prepare(where) parses them, starts the decoder where the page runs it ('worker': src/decoder_worker.js as the
// page's own decoder.js bundle; 'main': the InlineDecoder on this thread) and applies the first keyframe;
// second() parses and applies the second, as the page does (src/stream.js parses, the decoder applies and
// hands back float32 densities).  The bench samples Chromium's resident set from outside meanwhile.
import schema from '../../../../proto/flatcloud.proto';
import { frameCodec } from '../../src/wire.js';
import { InlineDecoder, WorkerDecoder } from '../../src/decoder.js';

const codec = frameCodec(schema);
let decoder = null, second = null, kept = null;

window.prepare = async (where) => {
  const data = new Uint8Array(await (await fetch('frames.bin')).arrayBuffer());
  const view = new DataView(data.buffer);
  const frames = [];
  for (let p = 0; p < data.length;) {
    const n = view.getUint32(p, true);
    frames.push(data.slice(p + 4, p + 4 + n));
    p += 4 + n;
  }
  const welcome = codec.decode(frames[0]).message;
  decoder = where === 'worker' ? new WorkerDecoder('decoder.js') : new InlineDecoder();
  const reset = await decoder.request({ op: 'reset', codec: welcome.codec, layout: welcome.scene.atlas, scene: welcome.scene });
  if (!reset.ok) throw new Error(`reset refused: ${JSON.stringify(reset)}`);
  const first = await decoder.request({ op: 'frame', message: codec.decode(frames[1]).message, kind: 'keyframe' });
  if (!first.hashOk) throw new Error(`first keyframe: ${JSON.stringify(first.error ?? first.hash)}`);
  second = frames[2];
  return decoder.where;
};

window.second = async () => {
  const t0 = performance.now();
  const reply = await decoder.request({ op: 'frame', message: codec.decode(second).message, kind: 'keyframe' });
  if (!reply.hashOk) throw new Error(`second keyframe: ${JSON.stringify(reply.error ?? reply.hash)}`);
  kept = reply.density;                                  // the renderer would upload it now
  return { seconds: (performance.now() - t0) / 1000, density: kept.byteLength };
};

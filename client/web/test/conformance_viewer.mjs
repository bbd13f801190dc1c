// The page's cell-codec viewer under `flatcloud conformance` (proto/README.md, "Conformance"):
// frames on stdin (a 4-byte big-endian length, then the Frame bytes), one answer a frame on stdout:
// `welcome`, `scene TICK`, `TICK HASH` (the hex BLAKE2b-128 of the atlas this replica computed) or
// `refused REASON`.  The very modules the page runs (src/cell_replica.js, src/wire.js), under node.
import { readFileSync } from 'node:fs';
import { ready, toHex } from '../src/codec.js';
import { frameCodec } from '../src/wire.js';
import { CellReplica } from '../src/cell_replica.js';

const codec = frameCodec(readFileSync(new URL('../../../proto/flatcloud.proto', import.meta.url), 'utf8'));
await ready();

let replica = null;
function answer(bytes) {
  let frame;
  try {
    frame = codec.decode(bytes);
  } catch (e) {
    return `refused ${e.message}`;
  }
  const { body, message } = frame;
  if (body === 'welcome') {
    replica = new CellReplica(message.scene.atlas, message.scene);
    return 'welcome';
  }
  if (!replica) return `refused a ${body} before any Welcome`;
  try {
    if (body === 'scene_update') {
      replica.sceneUpdate(message.tick, message.scene);
      return `scene ${message.tick}`;
    }
    if (body === 'cell_keyframe' || body === 'cell_delta') {
      replica.apply(message, body === 'cell_keyframe' ? 'keyframe' : 'delta');
      return `${message.tick} ${toHex(replica.hash)}`;
    }
  } catch (e) {
    return `refused ${String(e.message).replace(/\s+/g, ' ').slice(0, 200)}`;
  }
  return 'ignored';
}

let pending = Buffer.alloc(0);
process.stdin.on('data', (chunk) => {
  pending = Buffer.concat([pending, chunk]);
  while (pending.length >= 4) {
    const size = pending.readUInt32BE(0);
    if (pending.length < 4 + size) break;
    const bytes = new Uint8Array(pending.subarray(4, 4 + size));
    pending = pending.subarray(4 + size);
    process.stdout.write(answer(bytes) + '\n');
  }
});

// The page plays a recording (src/recording.js): the built-in recording (flatcloud/testing/data/default.mcap, the
// built-in scene's 200 ticks of the cell stream) read with @mcap/core and fed to the page's Stream and decoder,
// every frame's hash checked, as fast as it goes; and files that are not recordings are refused by name.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync } from 'node:fs';
import { InlineDecoder } from '../src/decoder.js';
import { RecordingError, RecordingStream, readRecording } from '../src/recording.js';
import { codec } from './vectors.js';

const builtin = new Uint8Array(readFileSync(new URL('../../../flatcloud/testing/data/default.mcap', import.meta.url)));

function play(bytes, options = {}) {
  return new Promise((resolve, reject) => {
    const seen = { frames: [], welcomes: 0, scenes: 0, status: [] };
    const stream = new RecordingStream(bytes, codec, {
      status: (text, kind) => {
        seen.status.push([text, kind]);
        if (kind === 'refused') reject(new Error(text));
        if (text === 'end of the recording') resolve(seen);
      },
      welcome: () => { seen.welcomes++; },
      scene: () => { seen.scenes++; },
      frame: (f) => { seen.frames.push(f); },
    }, new InlineDecoder(), { loop: false, speed: 1e6, ...options });
    seen.stream = stream;
    stream.start();
  });
}

test('the built-in recording plays frame by frame with every hash matching', async () => {
  const seen = await play(builtin);
  // the status comes when the last frame was handed to the decoder: wait for its replies
  await new Promise((r) => setTimeout(r, 500));
  assert.equal(seen.welcomes, 1);
  assert.equal(seen.frames.length, 201);
  assert.ok(seen.frames.every((f) => f.hashOk), 'every frame hash-checked and matching');
  assert.deepEqual(seen.frames.map((f) => f.tick), Array.from({ length: 201 }, (_, i) => i));
  assert.equal(seen.frames[0].kind, 'keyframe');
  assert.equal(seen.stream.counts.mismatches, 0);
});

test('a cut-off recording plays up to its last complete chunk', async () => {
  const { entries, truncated } = readRecording(builtin.subarray(0, Math.floor(builtin.length * 0.6)));
  assert.equal(truncated, true);
  assert.ok(entries.length > 20 && entries.length < 201, `${entries.length} messages`);
});

test('files that are not flatcloud recordings are refused with a reason', () => {
  assert.throws(() => readRecording(new Uint8Array(0)), RecordingError);
  assert.throws(() => readRecording(new TextEncoder().encode('not a recording at all, just text')), RecordingError);
  const foreign = builtin.slice();
  const at = foreign.indexOf(0x66, 8);                   // the profile "flatcloud" in the header: "glatcloud"
  foreign[at] = 0x67;
  assert.throws(() => readRecording(foreign), /profile 'glatcloud'/);
  const flipped = builtin.slice();
  for (let i = 2000; i < 2064; i++) flipped[i] ^= 0x5a;   // inside the first chunk: its CRC fails
  assert.throws(() => readRecording(flipped), RecordingError);
});

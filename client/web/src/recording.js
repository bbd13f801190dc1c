// A recording (docs/recordings.md) played in the page: the stream a viewer received, read from an
// MCAP file with @mcap/core and fed to the page's Stream as if it came over the socket, at the pace
// it arrived (its log times), looping at the end.  Every frame goes through the same decoder and
// hash check as a live one; a recording cannot be asked for a keyframe, so after a failure the page
// waits for the next one the file holds (seek points every few seconds).  Nothing is sent anywhere.
import { McapStreamReader } from '@mcap/core';
import { decompress } from 'fzstd';
import { CODECS, Stream } from './stream.js';

export const PROFILE = 'flatcloud';
export const FORMAT_VERSION = '1';
export const STREAM_TOPIC = '/flatcloud/stream';
/** Largest chunk the page decompresses (a recorder's chunks are 1 MiB and one frame; a browser holds no more). */
export const MAX_CHUNK_BYTES = 64 << 20;
/** Longest pause between two frames played (a recorder that was away, a gap): the page does not wait longer. */
export const MAX_GAP_MS = 2000;

export class RecordingError extends Error {}

/**
 * The stream messages of an MCAP recording, in order: [{data: Uint8Array, logTimeNs: bigint}], and whether the file
 * ended mid-write (read up to its last complete record).  Throws RecordingError naming what is wrong.
 */
export function readRecording(bytes) {
  const reader = new McapStreamReader({
    validateCrcs: true,
    decompressHandlers: {
      zstd: (buffer, size) => {
        if (size > BigInt(MAX_CHUNK_BYTES)) throw new RecordingError(`a chunk of ${size} bytes decompressed; the page reads at most ${MAX_CHUNK_BYTES}`);
        return decompress(buffer, new Uint8Array(Number(size)));
      },
    },
  });
  reader.append(bytes);
  const channels = new Map();
  const entries = [];
  let header = null;
  let meta = null;
  for (;;) {
    let record;
    try {
      record = reader.nextRecord();
    } catch (e) {
      if (e instanceof RecordingError) throw e;
      throw new RecordingError(`not a readable MCAP file: ${e.message}`);
    }
    if (record === undefined) break;
    if (record.type === 'Header') {
      header = record;
      if (record.profile !== PROFILE) throw new RecordingError(`an MCAP file of profile '${record.profile.slice(0, 40)}', not a flatcloud recording`);
    } else if (record.type === 'Metadata' && record.name === PROFILE) {
      meta = record.metadata;
      if (meta.get('format') !== FORMAT_VERSION) throw new RecordingError(`recording format '${meta.get('format')}'; this page reads format ${FORMAT_VERSION}`);
    } else if (record.type === 'Channel') {
      channels.set(record.id, record.topic);
    } else if (record.type === 'Message' && channels.get(record.channelId) === STREAM_TOPIC) {
      if (!meta) throw new RecordingError('a message before the flatcloud metadata: not a flatcloud recording');
      entries.push({ data: record.data, logTimeNs: record.logTime });
    }
  }
  if (!header) throw new RecordingError('not an MCAP file (no header)');
  if (!meta) throw new RecordingError('no flatcloud metadata record: not a flatcloud recording');
  if (!entries.length) throw new RecordingError('the recording holds no frame');
  return { entries, truncated: !reader.done() };
}

/** The page's Stream, fed by a recording instead of a socket (same handlers, same decoder, same counts). */
export class RecordingStream extends Stream {
  constructor(bytes, codec, handlers, decoder, { loop = true, speed = 1 } = {}) {
    super('recording', codec, '', handlers, 'recording', [CODECS.cells, CODECS.atlas], decoder);
    const { entries, truncated } = readRecording(bytes);
    this.entries = entries;
    this.truncated = truncated;
    this.loop = loop;
    this.speed = speed;
    this.loops = 0;
  }

  _connect() {
    this.counts.connects++;
    this.session = { state: 'hello', refused: null, gotFrame: false };
    this._status(`playing a recording${this.truncated ? ' (cut off: played to its last complete chunk)' : ''}`, 'wait');
    this._play(0);
  }

  _play(i) {
    if (this.stopped) return;
    if (i >= this.entries.length) {
      if (!this.loop) return this._status('end of the recording', 'ok');
      this.loops++;
      return this._connect();                           // again from its Welcome: a new weather timeline, as after a restart
    }
    const { data, logTimeNs } = this.entries[i];
    if (i > 0 && this.session.state !== 'hello' && this.codec.decode(data).body === 'welcome') {
      this.session = { state: 'hello', refused: null, gotFrame: false };   // the recorded origin restarted: a new timeline
    }
    this._receive(data.slice().buffer);
    if (this.stopped) return;
    const next = this.entries[i + 1];
    const gap = next ? Number(next.logTimeNs - logTimeNs) / 1e6 / this.speed : 0;
    this.timer = setTimeout(() => this._play(i + 1), Math.max(0, Math.min(MAX_GAP_MS, gap)));
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
  }

  retry() { this.stop(); this.stopped = false; this._connect(); }

  _send() {}                                            // nobody to tell: a recording is read-only

  _violation(code, message) {
    this.stop();
    this._status(`the recording is corrupt (${code}): ${message}`, 'refused');
  }
}

// The page's connection to the server it came from (proto/README.md, "Session"):
// Hello, Welcome, a keyframe, deltas; every frame hash-checked; a keyframe asked
// for when one fails; reconnects with backoff; a refused token is final until the
// user gives another.  The browser answers WebSocket pings by itself.
import { AtlasReplica, CodecError } from './codec.js';
import { CellReplica } from './cell_replica.js';
import { PROTOCOL_VERSION } from './wire.js';

export const BACKOFF_FIRST_MS = 250;
export const BACKOFF_MAX_MS = 8000;
const FATAL = new Set(['UNAUTHORIZED', 'UNSUPPORTED_VERSION']);
/** Codecs by the names the page uses (`#codec=`), preferred first when none is forced. */
export const CODECS = { cells: 'CODEC_CELLS', atlas: 'CODEC_ATLAS' };
/** The frames of each codec: keyframe and delta bodies of Frame. */
const FRAMES = { CODEC_ATLAS: { keyframe: 'keyframe', delta: 'delta' }, CODEC_CELLS: { cell_keyframe: 'keyframe', cell_delta: 'delta' } };

/**
 * Events go to `handlers`: status(text, kind) with kind 'ok' | 'wait' | 'down' | 'refused',
 * welcome(welcome), scene(scene, tick), frame({kind, tick, tiles, wireBytes, decodeMs, hashOk, replica}).
 * `codecs` lists the codecs the page accepts, preferred first (Hello.codecs); the Welcome says which it got.
 */
export class Stream {
  constructor(url, codec, token, handlers, name = 'browser', codecs = [CODECS.cells, CODECS.atlas]) {
    this.url = url;
    this.codec = codec;
    this.codecs = codecs;
    this.atlasCodec = null;                             // the Welcome's pick
    this.token = token;
    this.handlers = handlers;
    this.name = name;
    this.backoff = BACKOFF_FIRST_MS;
    this.ws = null;
    this.replica = null;
    this.welcome = null;
    this.stopped = false;
    this.timer = null;
    this.counts = { connects: 0, keyframes: 0, deltas: 0, mismatches: 0, refusedFrames: 0, keyframeRequests: 0 };
  }

  start() {
    this.stopped = false;
    this._connect();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
  }

  /** Another token (after a refusal): connect again at once. */
  retry(token) {
    this.token = token;
    this.stop();
    this.backoff = BACKOFF_FIRST_MS;
    this.start();
  }

  _status(text, kind) { this.handlers.status?.(text, kind); }

  _send(body, message) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(this.codec.encode(body, message));
  }

  _connect() {
    const ws = new WebSocket(this.url);
    ws.binaryType = 'arraybuffer';
    this.ws = ws;
    this.counts.connects++;
    this.session = { state: 'hello', refused: null, gotFrame: false };
    ws.onopen = () => {
      this._status('connected, waiting for the weather', 'wait');
      this._send('hello', { protocol_version: PROTOCOL_VERSION, token: this.token, viewer_name: this.name, codecs: this.codecs });
    };
    ws.onmessage = (ev) => this._receive(ev.data);
    ws.onclose = (ev) => this._closed(ev);
  }

  _closed(ev) {
    if (this.ws && this.ws !== ev.target) return;      // an old socket (retry replaced it)
    this.ws = null;
    if (this.replica) this.replica.valid = false;      // a new connection starts from a keyframe
    const refused = this.session?.refused;
    if (refused && FATAL.has(refused.code)) {
      const what = refused.code === 'UNAUTHORIZED' ? 'the server refused the token' : 'the server speaks another protocol version';
      this._status(`${what}: ${refused.message}`, 'refused');
      return;
    }
    if (this.stopped) return;
    if (!this.session?.gotFrame && ev.code === 1008) {
      this._status('the server refused this viewer (policy)', 'refused');
      return;
    }
    const why = refused ? `${refused.code}: ${refused.message}` : (this.session?.state === 'hello' ? 'the server is not answering' : 'the connection was lost');
    const secs = (this.backoff / 1000).toFixed(1);
    this._status(`${why}; reconnecting in ${secs} s`, 'down');
    this.timer = setTimeout(() => this._connect(), this.backoff);
    this.backoff = Math.min(BACKOFF_MAX_MS, this.backoff * 2);
  }

  _violation(code, message) {
    try { this._send('error', { code, message }); } catch { /* closing anyway */ }
    this.ws?.close();
  }

  _receive(data) {
    if (typeof data === 'string') return this._violation('BAD_FRAME', 'text messages are not part of the protocol');
    const wireBytes = data.byteLength;
    let frame;
    try {
      frame = this.codec.decode(new Uint8Array(data));
    } catch (e) {
      return this._violation('BAD_FRAME', e.message);
    }
    const { body, message } = frame;
    const s = this.session;
    if (body === 'error') {
      s.refused = message;
      return;
    }
    if (body === 'ping') return this._send('pong', { nonce: message.nonce, sent_at_us: message.sent_at_us });
    if (body === 'pong' || body === 'change_result') return;
    if (s.state === 'hello') {
      if (body !== 'welcome') return this._violation('UNEXPECTED_MESSAGE', `expected Welcome, got ${body}`);
      if (message.protocol_version !== PROTOCOL_VERSION) return this._violation('UNSUPPORTED_VERSION', `server speaks version ${message.protocol_version}`);
      const layout = message.scene.atlas;
      // a Welcome without a codec is a server from before codecs: the atlas codec
      const picked = message.codec === 'CODEC_UNSPECIFIED' ? CODECS.atlas : message.codec;
      if (!this.codecs.includes(picked)) {
        return this._violation('UNEXPECTED_MESSAGE', `the server picked ${message.codec}, this page listed ${this.codecs.join(', ')}`);
      }
      try {
        if (picked === CODECS.cells) this.replica = new CellReplica(layout, message.scene);    // a new weather timeline
        else if (!(this.replica instanceof AtlasReplica) || JSON.stringify(this.replica.layout) !== JSON.stringify(layout)) {
          this.replica = new AtlasReplica(layout);
        }
      } catch (e) {
        return this._violation('BAD_FRAME', e.message);
      }
      this.atlasCodec = picked;
      this.replica.valid = false;
      this.welcome = message;
      s.state = 'keyframe';
      this.handlers.welcome?.(message);
      return;
    }
    if (body === 'scene_update') {
      if (this.replica instanceof CellReplica) {
        try {
          this.replica.sceneUpdate(message.tick, message.scene);    // governs the steps from message.tick on
        } catch (e) {
          if (!(e instanceof CodecError)) throw e;
          return this._violation(e.code, e.message);
        }
      }
      this.handlers.scene?.(message.scene, message.tick);
      return;
    }
    const kind = FRAMES[this.atlasCodec][body];
    if (!kind) return this._violation('UNEXPECTED_MESSAGE', `unexpected ${body} (codec ${this.atlasCodec})`);
    if (s.state === 'keyframe' && kind !== 'keyframe') return;   // waiting for the keyframe: deltas are dropped
    s.gotFrame = true;
    const t0 = performance.now();
    let applied;
    try {
      applied = this.replica.apply(message, kind);
    } catch (e) {
      if (!(e instanceof CodecError)) throw e;
      this.counts.refusedFrames++;
      this._askKeyframe(e.message);
      return;
    }
    const decodeMs = performance.now() - t0;
    this.counts[kind === 'keyframe' ? 'keyframes' : 'deltas']++;
    if (applied.hashOk) {
      s.state = 'streaming';
      this.backoff = BACKOFF_FIRST_MS;
    } else {
      this.counts.mismatches++;
      this._askKeyframe('hash mismatch');
    }
    this.handlers.frame?.({ ...applied, wireBytes, decodeMs, replica: this.replica });
  }

  _askKeyframe(reason) {
    this.session.state = 'keyframe';
    this.replica.valid = false;
    this.counts.keyframeRequests++;
    this._send('keyframe_request', { reason: reason.slice(0, 200) });
  }
}

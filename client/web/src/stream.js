// The page's connection to the server it came from (proto/README.md, "Session"):
// Hello, Welcome, a keyframe, deltas; every frame hash-checked; a keyframe asked
// for when one fails; reconnects with backoff; a refused token is final until the
// user gives another.  The browser answers WebSocket pings by itself.
// Decoding goes to a decoder (src/decoder.js: a Web Worker, or the same code inline), in order;
// the Stream posts frames as they come and follows the replies.
import { InlineDecoder, newReplica } from './decoder.js';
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
 * welcome(welcome), scene(scene, tick), frame({kind, tick, tiles, hashOk, hash, wireBytes, decodeMs, densityMs,
 * times, atlasBytes, density}): density (float32 in [0, 1]: the whole atlas image for a keyframe, else the
 * listed tiles one after another) only where the hash matched.
 * `codecs` lists the codecs the page accepts, preferred first (Hello.codecs); the Welcome says which it got.
 * `decoder`: where frames decode (src/decoder.js; inline by default).
 */
export class Stream {
  constructor(url, codec, token, handlers, name = 'browser', codecs = [CODECS.cells, CODECS.atlas], decoder = new InlineDecoder()) {
    this.url = url;
    this.codec = codec;
    this.codecs = codecs;
    this.atlasCodec = null;                             // the Welcome's pick
    this.token = token;
    this.handlers = handlers;
    this.name = name;
    this.backoff = BACKOFF_FIRST_MS;
    this.ws = null;
    this.decoder = decoder;
    this.generation = 0;                                // bumped by each Welcome: replies of an older one are stale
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
    this.ws = null;                                    // a new connection starts from a keyframe (its Welcome resets the decoder)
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
        newReplica(picked, layout, message.scene);      // checked here, at once; the decoder makes its own
      } catch (e) {
        return this._violation('BAD_FRAME', e.message);
      }
      this.generation++;
      this._decode({ op: 'reset', codec: picked, layout, scene: message.scene }, () => {});   // a new weather timeline
      this.atlasCodec = picked;
      this.welcome = message;
      s.state = 'keyframe';
      this.handlers.welcome?.(message);
      return;
    }
    if (body === 'scene_update') {
      if (!message.scene) return this._violation('BAD_FRAME', 'a SceneUpdate without a scene');
      // the cell codec's: governs the steps from message.tick on (in order with the frames)
      this._decode({ op: 'scene', tick: message.tick, scene: message.scene }, () => {});
      this.handlers.scene?.(message.scene, message.tick);
      return;
    }
    const kind = FRAMES[this.atlasCodec][body];
    if (!kind) return this._violation('UNEXPECTED_MESSAGE', `unexpected ${body} (codec ${this.atlasCodec})`);
    if (s.state === 'keyframe' && kind !== 'keyframe') return;   // waiting for the keyframe: deltas are dropped
    s.gotFrame = true;
    s.state = 'streaming';                               // the deltas after it go to the decoder too, which drops them after a failure
    this._decode({ op: 'frame', message, kind }, (applied) => {
      if (applied.dropped) return;
      this.counts[kind === 'keyframe' ? 'keyframes' : 'deltas']++;
      if (applied.hashOk) this.backoff = BACKOFF_FIRST_MS;
      else {
        this.counts.mismatches++;
        this._askKeyframe(s, 'hash mismatch');
      }
      this.handlers.frame?.({ ...applied, wireBytes });
    }, (e) => {
      this.counts.refusedFrames++;
      this._askKeyframe(s, e.message);
    });
  }

  /**
   * One request to the decoder; `done(reply)` runs if the connection that asked is still the one
   * (a Welcome since makes it stale).  A refused payload goes to `refused(error)`, by default a violation.
   */
  _decode(req, done, refused = (e) => this._violation(e.code, e.message)) {
    const generation = this.generation;
    const session = this.session;
    this.decoder.request(req).then((reply) => {
      if (generation !== this.generation || session !== this.session) return;
      if (reply.error) refused(reply.error);
      else done(reply);
    }, (e) => {
      this.handlers.status?.(`cannot decode the weather: ${e.message}`, 'down');
      this.handlers.error?.(e);
    });
  }

  _askKeyframe(session, reason) {
    if (session.state === 'keyframe') return;           // asked already: the decoder drops what was sent before
    session.state = 'keyframe';
    this.counts.keyframeRequests++;
    this._send('keyframe_request', { reason: reason.slice(0, 200) });
  }
}

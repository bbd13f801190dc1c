// The replica's decoding (zstd, BLAKE2b-128, the cell codec's smoothing) off the page's main
// thread: a Web Worker (src/decoder_worker.js) runs a Decoder, and the page asks it by messages,
// in order; drawing goes on while a tick decodes.  What comes back for a frame whose hash matched
// is the density of what changed, as float32 in [0, 1], its ArrayBuffer transferred (not copied);
// a frame whose hash failed brings back no density at all, so it can never be shown.  After a
// failure the Decoder drops deltas until a keyframe (those the page sent before it heard of it).
// InlineDecoder runs the same Decoder on the main thread (#worker=0, and where no worker starts).
import { AtlasReplica, CodecError, ready } from './codec.js';
import { CellReplica } from './cell_replica.js';

/** The codec names of Welcome.codec the page decodes, to their replicas. */
const REPLICAS = { CODEC_ATLAS: AtlasReplica, CODEC_CELLS: CellReplica };

/** A new replica for a Welcome: throws CodecError for a layout or scene the codec refuses. */
export function newReplica(codec, layout, scene) {
  const Replica = REPLICAS[codec];
  if (!Replica) throw new CodecError('UNEXPECTED_MESSAGE', `no decoder for ${codec}`);
  return new Replica(layout, scene);
}

export class Decoder {
  constructor() {
    this.replica = null;
    this.needKeyframe = true;
  }

  /**
   * One request: {op: 'reset', codec, layout, scene} | {op: 'scene', tick, scene} | {op: 'frame', message, kind}.
   * Returns [reply, transfer list].  A refused payload replies {error: {code, message}}; a frame
   * skipped while waiting for a keyframe {dropped: true}; an applied frame {tick, kind, tiles, hashOk,
   * hash, decodeMs, densityMs, times, atlasBytes, density} (density null unless hashOk).  Never throws: any
   * failure replies {error} and the decoder recovers at the next keyframe.
   */
  handle(req) {
    try {
      if (req.op === 'reset') {
        this.replica = newReplica(req.codec, req.layout, req.scene);
        this.needKeyframe = true;
        return [{ ok: true }, []];
      }
      if (!this.replica) throw new CodecError('UNEXPECTED_MESSAGE', `${req.op} before a Welcome`);
      if (req.op === 'scene') {
        if (this.replica instanceof CellReplica) this.replica.sceneUpdate(req.tick, req.scene);
        return [{ ok: true }, []];
      }
      if (req.op !== 'frame') throw new Error(`unknown decoder request ${req.op}`);
      if (req.kind !== 'keyframe' && this.needKeyframe) return [{ dropped: true }, []];
      const t0 = performance.now();
      let applied;
      try {
        applied = this.replica.apply(req.message, req.kind);
      } catch (e) {
        this.needKeyframe = true;
        throw e;
      }
      const t1 = performance.now();
      const r = this.replica;
      const reply = { ...applied, hash: r.hash, decodeMs: t1 - t0, densityMs: 0, times: r.times ? { ...r.times } : null,
        atlasBytes: r.sizes.atlasBytes, density: null };
      if (!applied.hashOk) {
        this.needKeyframe = true;
        return [reply, []];
      }
      this.needKeyframe = false;
      if (applied.tiles === null) reply.density = r.density();
      else {
        const { nx, ny } = r.layout;
        reply.density = new Float32Array(applied.tiles.length * nx * ny);
        applied.tiles.forEach((z, i) => reply.density.set(r.density(z), i * nx * ny));
      }
      reply.densityMs = performance.now() - t1;
      return [reply, [reply.density.buffer]];
    } catch (e) {
      // any failure, the codec's refusal or a fault of this code on a frame it did not foresee, fails that
      // frame alone: the replica waits for a keyframe, and the next request is served as if none had failed
      this.needKeyframe = true;
      if (e instanceof CodecError) return [{ error: { code: e.code, message: e.message } }, []];
      return [{ error: { code: 'BAD_FRAME', message: `the decoder failed on this ${req && req.op} (${e && e.message ? e.message : e})` } }, []];
    }
  }
}

/** The Decoder on this thread, with the worker's interface: request(req) -> Promise of the reply, in order. */
export class InlineDecoder {
  constructor() {
    this.decoder = new Decoder();
    this.queue = ready();
    this.where = 'main thread';
  }

  request(req) {
    const reply = this.queue.then(() => this.decoder.handle(req)[0]);
    this.queue = reply.catch(() => {});                 // one rejected request never stops the next
    return reply;
  }

  close() {}
}

/** The Decoder in a Web Worker at `url` (module worker); throws where the page cannot start one. */
export class WorkerDecoder {
  constructor(url) {
    this.worker = new Worker(url, { type: 'module', name: 'flatcloud-decoder' });
    this.pending = [];                                  // resolvers, in the order of the requests
    this.where = 'worker';
    this.failure = null;
    this.worker.onmessage = (ev) => {
      const p = this.pending.shift();
      if (ev.data.fatal) p.reject(new Error(`decoder worker: ${ev.data.fatal}`));
      else p.resolve(ev.data);
    };
    this.worker.onerror = (ev) => {
      this.failure = `decoder worker failed: ${ev.message || 'it could not start'}`;
      ev.preventDefault?.();
      for (const p of this.pending.splice(0)) p.reject(new Error(this.failure));
    };
  }

  request(req) {
    if (this.failure) return Promise.reject(new Error(this.failure));
    return new Promise((resolve, reject) => {
      this.pending.push({ resolve, reject });
      this.worker.postMessage(req);
    });
  }

  close() { this.worker.terminate(); }
}

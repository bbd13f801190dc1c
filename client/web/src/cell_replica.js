// The page's atlas rebuilt from the cell codec (proto/README.md, "Cell codec stream"), as
// client/cell_replica.py does it: the packed cld plane of its tick, the smoothing history,
// and the weather timeline it was told (the Welcome's scene, then each SceneUpdate(tick=U),
// which governs the step U - 1 -> U and those after).  A CellKeyframe rebuilds everything; a
// CellDelta walks its steps (each with the wind shifts of the scene in force, restarting the
// history where an update changed the smoothing), then the atlas is computed once and its
// BLAKE2b-128 checked.  The replica changes only when the whole frame applied and hashed
// right: a failed frame leaves the last good atlas, and `valid` false (never shown).
import { CodecError, atlasHash, densityOf, layoutSizes } from './codec.js';
import { MAX_SMOOTHING_FRAMES, MAX_SMOOTHING_SPREAD, applyDelta, decodeKeyframe, gridOf } from './cells.js';
import { Smoothing, SmoothingHistory, smoothingSums } from './smoothing.js';
import { layerFractions, shiftsFor } from './wind.js';

export const MAX_CELL_STEPS = 64;
export const MAX_SMOOTHING_RADIUS = 8;
export const MAX_SMOOTHING_WEIGHT = 2 ** 32;
const MAX_UPDATES_AHEAD = 1024;
const KERNELS = { KERNEL_BOX: 'box', KERNEL_GAUSSIAN: 'gaussian', box: 'box', gaussian: 'gaussian' };

/**
 * A scene's cell settings checked against the scene format's bounds (proto/messages.py
 * _cell_settings): {radius, frames, kernel ('box' | 'gaussian'), spread, wind}.
 */
export function checkCellSettings(cells, layout) {
  if (!cells) throw new CodecError('BAD_FRAME', 'the cell codec needs a scene summary with cell settings');
  const kernel = KERNELS[cells.kernel];
  if (!kernel) throw new CodecError('BAD_FRAME', `unknown smoothing kernel ${cells.kernel}`);
  const { radius, frames, spread } = cells;
  if (!(radius >= 0 && radius <= MAX_SMOOTHING_RADIUS && frames >= 1 && frames <= MAX_SMOOTHING_FRAMES && spread >= 1 && spread <= MAX_SMOOTHING_SPREAD)) {
    throw new CodecError('BAD_FRAME', `smoothing radius ${radius} / frames ${frames} / spread ${spread} outside the scene limits`);
  }
  const taps = 2 * radius + 1;
  const space = kernel === 'box' ? taps : 2 ** (taps - 1);
  const time = kernel === 'box' ? frames : 2 ** (frames - 1);
  if (space ** 3 * time * spread >= MAX_SMOOTHING_WEIGHT) throw new CodecError('BAD_FRAME', 'smoothing weights sum over the 32-bit limit');
  const wind = Array.from(cells.wind ?? []);
  if (!(wind.length >= 1 && wind.length <= layout.nz) || !wind.every((v) => Number.isFinite(v) && Math.abs(v) <= layout.nx)) {
    throw new CodecError('BAD_FRAME', `wind of ${wind.length} speeds: needs 1..${layout.nz} finite speeds of at most ${layout.nx} cells per tick`);
  }
  return { radius, frames, kernel, spread, wind };
}

/**
 * The settings of one scene a cell-codec viewer follows (proto/cell_stream.py StepRule):
 * smoothing (null: off), the layers' exact wind speeds (null: off), and the restart key.
 */
export function ruleOf(scene, layout) {
  const c = checkCellSettings(scene.cells, layout);
  const effects = new Set(scene.effects ?? []);
  const smoothing = effects.has('smoothing') ? new Smoothing(c.radius, c.frames, c.kernel, c.spread) : null;
  const fractions = effects.has('wind') ? layerFractions(c.wind, layout.nz) : null;
  return {
    smoothing,
    fractions,
    frames: smoothing ? smoothing.frames : 1,
    spread: smoothing ? smoothing.spread : 1,
    key: JSON.stringify([effects.has('smoothing'), c.radius, c.frames, c.kernel, c.spread]),
    shifts: (tick) => (fractions ? shiftsFor(fractions, tick) : new Int32Array(layout.nz)),
  };
}

/** Largest cell delta step a server may send for grid `g`: method byte plus zstd's bound on the xor plane. */
export function stepBound(g) {
  const n = 4 * g.words;
  return 1 + n + (n >> 7) + 1024;
}

/** Largest cell keyframe for grid `g` and the scene's window. */
export function keyframeBound(g, frames, spread) {
  const planes = spread === 1 ? frames : frames + 3 * spread - 2;
  return 3 + 16 + 4 * g.nz * (planes - 1) + planes * (4 + stepBound(g));
}

/** The viewer's smoothing history at `tick` from a decoded keyframe (proto/cell_stream.py history_from_keyframe). */
export function historyFromKeyframe(rule, key, tick, g) {
  const planes = key.planes;
  const history = new SmoothingHistory(rule.smoothing, null, tick, g);
  const keep = history.keep;
  const padded = planes.slice(0, keep);
  while (padded.length < keep) padded.push(planes[planes.length - 1]);   // planes past the window are never read
  history.planes = padded;
  if (rule.spread > 1) {
    const f = rule.smoothing.frames, s = key.spread;
    history.snapshots = [smoothingSums(planes.slice(s.older_age, s.older_age + f), rule.smoothing, g),
      smoothingSums(planes.slice(s.newer_age, s.newer_age + f), rule.smoothing, g)];
    history.publishedTick = tick - s.published_age;
    // a running job started after the restart; without one, no job may start at or before `tick`
    history.restartTick = s.job_age === null ? tick : tick - s.job_age - 1;
  }
  return history;
}

/** Slices whose texels differ between raw atlases `a` and `b` (for the GPU upload), compared a word at a time where rows allow. */
export function changedTiles(layout, sizes, a, b) {
  const { nx, ny, nz, cols } = layout;
  const { width, bpt } = sizes;
  const rowBytes = nx * bpt, stride = width * bpt;
  const words = rowBytes % 4 === 0 && a.byteOffset % 4 === 0 && b.byteOffset % 4 === 0;
  const [x, y, unit] = words ? [new Uint32Array(a.buffer, a.byteOffset, a.length >> 2), new Uint32Array(b.buffer, b.byteOffset, b.length >> 2), 4] : [a, b, 1];
  const out = [];
  for (let z = 0; z < nz; z++) {
    const r0 = Math.floor(z / cols) * ny, c0 = (z % cols) * rowBytes;
    let differ = false;
    for (let j = 0; j < ny && !differ; j++) {
      const p = ((r0 + j) * stride + c0) / unit;
      for (let i = 0, n = rowBytes / unit; i < n; i++) if (x[p + i] !== y[p + i]) { differ = true; break; }
    }
    if (differ) out.push(z);
  }
  return out;
}

function equalBytes(a, b) {
  if (a.length !== b.length) return false;
  for (let i = 0; i < a.length; i++) if (a[i] !== b[i]) return false;
  return true;
}

/**
 * The atlas at `tick` kept by the cell codec: the interface of AtlasReplica (apply, atlas, tick,
 * valid, hash, sizes, density) plus sceneUpdate for the weather timeline.
 */
export class CellReplica {
  constructor(layout, scene) {
    this.layout = layout;
    this.sizes = layoutSizes(layout);
    this.grid = gridOf(layout.nx, layout.ny, layout.nz);
    this.atlas = new Uint8Array(this.sizes.atlasBytes);
    this.tick = null;
    this.valid = false;
    this.hash = null;
    this.plane = null;                 // packed cld at `tick`
    this.history = null;
    this.rule = ruleOf(scene, layout); // in force up to the first update
    this.updates = new Map();          // tick -> rule
    this.times = { decode: 0, smooth: 0, hash: 0 };   // ms of the last frame's parts
  }

  /** `scene` (a SceneUpdate's) governs the step `tick` - 1 -> `tick` and later ones. */
  sceneUpdate(tick, scene) {
    if (!scene || typeof scene !== 'object' || !scene.atlas) throw new CodecError('BAD_FRAME', 'a scene update without a scene');
    if (!Number.isSafeInteger(tick) || tick < 0) throw new CodecError('BAD_FRAME', `a scene update at tick ${tick}`);
    if (JSON.stringify(scene.atlas) !== JSON.stringify(this.layout)) throw new CodecError('BAD_FRAME', 'a scene update changed the atlas layout');
    if (this.updates.size >= MAX_UPDATES_AHEAD) throw new CodecError('BAD_FRAME', `more than ${MAX_UPDATES_AHEAD} scene updates ahead of the replica`);
    this.updates.set(tick, ruleOf(scene, this.layout));
  }

  ruleAt(tick) {
    let best = null;
    for (const t of this.updates.keys()) if (t <= tick && (best === null || t > best)) best = t;
    return best === null ? this.rule : this.updates.get(best);
  }

  _forgetUntil(tick) {
    this.rule = this.ruleAt(tick);
    for (const t of [...this.updates.keys()]) if (t <= tick) this.updates.delete(t);
  }

  density(tile = null) {
    return densityOf(this.layout, this.sizes, this.atlas, tile);
  }

  /**
   * Apply a CellKeyframe ({tick, payload, atlas_hash}) or a CellDelta ({base_tick, tick, steps, atlas_hash}),
   * kind 'keyframe' or 'delta'.  Throws CodecError for a payload that does not fit the grid or a delta on
   * another baseline (the replica keeps its atlas, and is invalid until a keyframe); returns {tick, kind,
   * tiles, hashOk}: on hashOk false the last good atlas stays and the replica is invalid: ask for a keyframe.
   */
  apply(frame, kind) {
    let plane, history;
    const t0 = performance.now();
    try {
      [plane, history] = kind === 'keyframe' ? this._keyframe(frame) : this._delta(frame);
    } catch (e) {
      this.valid = false;
      throw e;
    }
    const t1 = performance.now();
    const atlas = history.atlas(this.layout, this.sizes);
    const t2 = performance.now();
    const hash = atlasHash(atlas);
    this.times = { decode: t1 - t0, smooth: t2 - t1, hash: performance.now() - t2 };
    this.hash = hash;
    if (!equalBytes(hash, frame.atlas_hash)) {
      this.valid = false;
      return { tick: frame.tick, kind, tiles: [], hashOk: false };
    }
    const tiles = kind === 'keyframe' ? null : changedTiles(this.layout, this.sizes, this.atlas, atlas);
    Object.assign(this, { atlas, plane, history, tick: frame.tick, valid: true });
    this._forgetUntil(frame.tick);
    return { tick: frame.tick, kind, tiles, hashOk: true };
  }

  _keyframe(frame) {
    const rule = this.ruleAt(frame.tick);
    const bound = keyframeBound(this.grid, rule.frames, rule.spread);
    if (frame.payload.length > bound) {
      throw new CodecError('TOO_LARGE', `cell keyframe of ${frame.payload.length} bytes, the grid and window need at most ${bound}`);
    }
    const key = decodeKeyframe(frame.payload, this.grid, rule.frames, rule.spread);
    return [key.planes[0], historyFromKeyframe(rule, key, frame.tick, this.grid)];
  }

  _delta(frame) {
    if (!this.valid || frame.base_tick !== this.tick || !this.plane || !this.history) {
      throw new CodecError('UNEXPECTED_MESSAGE', `cell delta from tick ${frame.base_tick} does not apply to the replica at tick ${this.tick}`);
    }
    const steps = frame.steps;
    if (steps.length !== frame.tick - frame.base_tick || steps.length > MAX_CELL_STEPS) {
      throw new CodecError('BAD_FRAME', `cell delta ${frame.base_tick} -> ${frame.tick} carries ${steps.length} steps (at most ${MAX_CELL_STEPS})`);
    }
    const bound = stepBound(this.grid);
    steps.forEach((s, n) => {                          // every size before anything is decompressed
      if (s.length > bound) throw new CodecError('TOO_LARGE', `cell delta step ${n} of ${s.length} bytes, a step of this grid needs at most ${bound}`);
    });
    let plane = this.plane;
    let history = this.history.copy();
    steps.forEach((step, n) => {
      const t = frame.base_tick + n;
      const before = this.ruleAt(t), rule = this.ruleAt(t + 1);
      const next = applyDelta(plane, this.grid, rule.shifts(t), step);
      if (before.key !== rule.key) history = new SmoothingHistory(rule.smoothing, plane, t, this.grid);
      history.push(next, t + 1);
      plane = next;
    });
    return [plane, history];
  }
}

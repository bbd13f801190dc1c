// When the page relights: a light pass costs the sky's page a few hundred ms on SwiftShader, and the
// ticks come every 50 ms, so a light pass for every tick left no frame for anything else (0.6 fps
// in docs/viewing.md's table: a camera drag answered a frame of 1.5 s later).  The RelightGate lets a new
// tick in only when the time since the last lit frame ended is at least RELIGHT_RATIO times what
// that frame took (its upload, light pass and view pass; and at least RELIGHT_MIN_MS): at most 1 / (1 + RELIGHT_RATIO) of the time goes to light passes, the frames
// between them redraw the view pass (camera moves at full rate).  Latest-only: the ticks that came
// meanwhile wait as one pending replica (the newest), which the next light pass shows lit; a tick is
// never shown on an old lit atlas (the view pass reads density from the lit atlas's alpha).  Where a
// lit frame is much shorter than a tick the gate is open when the next tick comes: nearly every
// tick is lit, as before.
// No DOM, no WebGL: node's test runner checks it.

/** Light passes leave at least this many times their own cost to the view pass. */
export const RELIGHT_RATIO = 1;
/** And at least this many ms between the end of one light pass and the start of the next. */
export const RELIGHT_MIN_MS = 0;

export class RelightGate {
  /** `ratio`: 0 and `minMs` 0 open the gate for every tick (the page's #relight=0). */
  constructor(ratio = RELIGHT_RATIO, minMs = RELIGHT_MIN_MS) {
    if (!(Number.isFinite(ratio) && ratio >= 0)) throw new RangeError(`relight ratio must be a number >= 0, got ${ratio}`);
    if (!(Number.isFinite(minMs) && minMs >= 0)) throw new RangeError(`relight interval must be a number of ms >= 0, got ${minMs}`);
    this.ratio = ratio;
    this.minMs = minMs;
    this.openAt = -Infinity;                            // performance.now() from which a new tick may be lit
    this.passes = 0;                                    // light passes for new ticks
    this.deferred = 0;                                  // frames that kept a new tick waiting
    this.lastCostMs = null;
  }

  /** Whether no tick is ever held back (ratio and interval 0). */
  get everyTick() { return this.ratio === 0 && this.minMs === 0; }

  /** What the gate does, in words (the page's HUD). */
  describe() {
    if (this.everyTick) return 'every tick';
    const parts = [];
    if (this.ratio) parts.push(`at most 1/${1 + this.ratio} of the time`);
    if (this.minMs) parts.push(`${this.minMs} ms apart at least`);
    return parts.join(', ');
  }

  /** Whether a new tick may be uploaded and lit at `now`; a false counts the frame as deferred. */
  open(now) {
    if (now >= this.openAt) return true;
    this.deferred++;
    return false;
  }

  /** A frame lit a new tick from `start` to `end` (ms): the gate closes for ratio x that (minMs at least). */
  ran(start, end) {
    const cost = Math.max(0, end - start);
    this.passes++;
    this.lastCostMs = cost;
    this.openAt = this.everyTick ? -Infinity : end + Math.max(this.minMs, this.ratio * cost);
  }
}

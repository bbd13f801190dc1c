// The wind-shift rule of proto/wind.py (proto/README.md, "The wind step"), in exact integers:
// a speed is read as Python's Fraction(v).limit_denominator(10**6) of the double v (BigInt
// continued fractions, never floats), and the step t -> t + 1 moves a layer at speed p/q by
// floor(p(t + 1)/q) - floor(pt/q) cells.  Pure functions, no DOM.
import { CodecError } from './codec.js';

export const WIND_DENOMINATOR = 1000000n;

/** floor(a / b) for BigInts with b > 0 (BigInt division truncates toward zero). */
function floorDiv(a, b) {
  const q = a / b;
  return a % b !== 0n && a < 0n ? q - 1n : q;
}

const absBig = (x) => (x < 0n ? -x : x);

/** The double `v` as an exact fraction [numerator, denominator] in lowest terms (Python's Fraction(v)). */
export function exactFraction(v) {
  const view = new DataView(new ArrayBuffer(8));
  view.setFloat64(0, v);
  const hi = view.getUint32(0);
  const lo = view.getUint32(4);
  const negative = hi >>> 31 === 1;
  const exponent = (hi >>> 20) & 0x7ff;
  let mantissa = (BigInt(hi & 0xfffff) << 32n) | BigInt(lo);
  let power;                                   // v = ±mantissa · 2^power
  if (exponent === 0) power = -1074;
  else {
    mantissa |= 1n << 52n;
    power = exponent - 1075;
  }
  if (mantissa === 0n) return [0n, 1n];
  while (power < 0 && (mantissa & 1n) === 0n) {
    mantissa >>= 1n;
    power++;
  }
  const num = negative ? -mantissa : mantissa;
  return power >= 0 ? [num << BigInt(power), 1n] : [num, 1n << BigInt(-power)];
}

/** Python's Fraction.limit_denominator (3.11's: ties go to the convergent p1/q1). */
export function limitDenominator([num, den], maxDen = WIND_DENOMINATOR) {
  if (den <= maxDen) return [num, den];
  let p0 = 0n, q0 = 1n, p1 = 1n, q1 = 0n;
  let n = num, d = den;
  for (;;) {
    const a = floorDiv(n, d);
    const q2 = q0 + a * q1;
    if (q2 > maxDen) break;
    [p0, q0, p1, q1] = [p1, q1, p0 + a * p1, q2];
    [n, d] = [d, n - a * d];
  }
  const k = floorDiv(maxDen - q0, q1);
  const b1 = [p0 + k * p1, q0 + k * q1];
  const b2 = [p1, q1];
  // |b2 - v| <= |b1 - v|, cross-multiplied (all denominators positive)
  const e2 = absBig(b2[0] * den - num * b2[1]) * b1[1];
  const e1 = absBig(b1[0] * den - num * b1[1]) * b2[1];
  return e2 <= e1 ? b2 : b1;
}

/** The exact speed the protocol uses for `speed`: [p, q] BigInts, q <= 10**6. */
export function speedFraction(speed) {
  if (!Number.isFinite(speed)) throw new CodecError('BAD_FRAME', `wind speed must be finite, got ${speed}`);
  return limitDenominator(exactFraction(speed));
}

/** The exact speed of each of `nz` layers (the last speed holds for the layers above). */
export function layerFractions(speeds, nz) {
  if (!speeds.length) throw new CodecError('BAD_FRAME', 'wind needs at least one speed');
  const exact = speeds.map(speedFraction);
  return Array.from({ length: nz }, (_, k) => exact[Math.min(k, exact.length - 1)]);
}

/** Cells a layer at exact speed [p, q] moves during the step from `tick` to `tick + 1`. */
export function stepShift([p, q], tick) {
  const t = BigInt(tick);
  return Number(floorDiv(p * (t + 1n), q) - floorDiv(p * t, q));
}

/** Shift along +x of each layer during the step `tick` -> `tick + 1` (Int32Array, one per layer). */
export function shiftsFor(fractions, tick) {
  const memo = new Map();
  const out = new Int32Array(fractions.length);
  fractions.forEach((f, k) => {
    const key = `${f[0]}/${f[1]}`;
    if (!memo.has(key)) memo.set(key, stepShift(f, tick));
    out[k] = memo.get(key);
  });
  return out;
}

/** proto/wind.py wind_shifts. */
export function windShifts(speeds, nz, tick) {
  return shiftsFor(layerFractions(speeds, nz), tick);
}

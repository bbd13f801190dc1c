// The page's cell codec against proto/vectors/frames.json: the cell keyframes and deltas of the
// tiny 8-bit (box) and 16-bit (gaussian, spread 2) streams give, tick by tick, the vectors' packed
// planes and raw atlases, byte for byte, with the frames' hashes; corrupt input is refused.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { CodecError, atlasHash, toHex } from '../src/codec.js';
import { CellReplica, changedTiles, checkCellSettings } from '../src/cell_replica.js';
import { decodeChanges, gridOf, pack, shiftPlane, unpack } from '../src/cells.js';
import { Smoothing, SmoothingHistory, weights } from '../src/smoothing.js';
import { exactFraction, limitDenominator, speedFraction, windShifts } from '../src/wind.js';
import { zstdCompress } from './zstd_helper.js';
import { vectors, codec, fromHex, decode } from './vectors.js';

const planeHex = (p) => toHex(new Uint8Array(p.buffer, p.byteOffset, p.byteLength));

// -- wind: Fraction(v).limit_denominator(10**6), exactly --------------------------------------
test('wind speeds read as Python reads them (exact fractions, limit_denominator(10**6))', () => {
  assert.deepEqual(exactFraction(0.5), [1n, 2n]);
  assert.deepEqual(exactFraction(-0.25), [-1n, 4n]);
  assert.deepEqual(exactFraction(3), [3n, 1n]);
  assert.deepEqual(speedFraction(1 / 3), [1n, 3n]);
  assert.deepEqual(speedFraction(0.1), [1n, 10n]);
  assert.deepEqual(speedFraction(Math.PI), [3126535n, 995207n]);       // Fraction(math.pi).limit_denominator(10**6)
  assert.deepEqual(speedFraction(1e-7), [0n, 1n]);
  assert.deepEqual(speedFraction(2.25), [9n, 4n]);
  assert.throws(() => speedFraction(Infinity), CodecError);
});

test('wind steps: the README examples (0.5, -0.25, 2.25)', () => {
  const seq = (v, n) => Array.from({ length: n }, (_, t) => windShifts([v], 1, t)[0]);
  assert.deepEqual(seq(0.5, 4), [0, 1, 0, 1]);
  assert.deepEqual(seq(-0.25, 5), [-1, 0, 0, 0, -1]);
  assert.deepEqual(seq(2.25, 4), [2, 2, 2, 3]);
  assert.deepEqual(Array.from(windShifts([0, 1, 0.5], 5, 3)), [0, 1, 1, 1, 1]);
  // a tick past 2^53 / 10^6 still steps exactly (BigInt arithmetic)
  assert.deepEqual(Array.from(windShifts([1 / 3], 1, 3 * 2 ** 40 + 2)), [1]);
});

// -- bit planes and the wind step -------------------------------------------------------
test('pack / unpack / shiftPlane keep padding clear and lose cells that leave the grid', () => {
  for (const nx of [5, 32, 40, 70]) {
    const g = gridOf(nx, 2, 3);
    let seed = nx;
    const rnd = () => ((seed = (seed * 1103515245 + 12345) >>> 0) >>> 16) & 1;
    const cells = Uint8Array.from({ length: g.cells }, rnd);
    const plane = pack(cells, g);
    assert.deepEqual(Array.from(unpack(plane, g)), Array.from(cells));
    for (const s of [1, -1, 3, -7, 33, -33, nx - 1, nx, -nx]) {
      const shifts = [s, 0, -s];
      const moved = unpack(shiftPlane(plane, shifts, g), g);
      for (let k = 0; k < 3; k++) for (let j = 0; j < 2; j++) for (let i = 0; i < nx; i++) {
        const src = i - shifts[k];
        const want = src >= 0 && src < nx ? cells[(k * 2 + j) * nx + src] : 0;
        assert.equal(moved[(k * 2 + j) * nx + i], want, `nx ${nx} shift ${shifts[k]} cell ${i},${j},${k}`);
      }
      const words = shiftPlane(plane, shifts, g);
      for (let r = 0; r < g.rows; r++) assert.equal(words[r * g.nxw + g.nxw - 1] & ~g.mask, 0);
    }
  }
});

test('integer weights: box ones, gaussian binomial', () => {
  assert.deepEqual(weights('box', 3), [1, 1, 1]);
  assert.deepEqual(weights('gaussian', 5), [1, 4, 6, 4, 1]);
  assert.equal(new Smoothing(1, 2, 'gaussian', 2).total, 2 * 4 ** 3);
});

// -- the vectors' streams ---------------------------------------------------------------
for (const bits of ['8bit', '16bit']) {
  const run = vectors.cells[bits];
  const welcome = decode(`welcome_cells_${bits}`);

  test(`${bits}: Welcome picks the cell codec and carries the cell settings`, () => {
    assert.equal(welcome.codec, 'CODEC_CELLS');
    const c = checkCellSettings(welcome.scene.cells, welcome.scene.atlas);
    assert.deepEqual(c.wind, [0, 1, 0.5]);
  });

  test(`${bits}: keyframe at 7, delta to 8, two steps to 10: each tick's plane and atlas, byte for byte`, () => {
    const r = new CellReplica(welcome.scene.atlas, welcome.scene);
    const steps = [['cell_keyframe_', 'keyframe', 7], ['cell_delta_', 'delta', 8], ['cell_delta_%_two_steps', 'delta', 10]];
    for (const [name, kind, tick] of steps) {
      const frame = decode(name.includes('%') ? name.replace('%', bits) : name + bits);
      const a = r.apply(frame, kind);
      assert.deepEqual([a.tick, a.hashOk, r.valid], [tick, true, true], `${name}: hash`);
      assert.equal(toHex(r.hash), toHex(frame.atlas_hash));
      assert.equal(toHex(r.atlas), run.atlases_hex[tick], `${name}: atlas at ${tick}`);
      assert.equal(planeHex(r.plane), run.planes_hex[tick], `${name}: plane at ${tick}`);
      if (kind === 'delta') {                           // the tiles listed for upload are exactly those that changed
        const before = fromHex(run.atlases_hex[tick === 8 ? 7 : 8]), after = fromHex(run.atlases_hex[tick]);
        const { nx, ny, cols, bits } = welcome.scene.atlas, b = bits / 8, width = cols * nx * b;
        const want = [];
        for (let z = 0; z < welcome.scene.atlas.nz; z++) {
          let d = false;
          for (let j = 0; j < ny; j++) for (let i = 0; i < nx * b; i++) {
            const q = (Math.floor(z / cols) * ny + j) * width + (z % cols) * nx * b + i;
            d ||= before[q] !== after[q];
          }
          if (d) want.push(z);
        }
        assert.deepEqual(a.tiles, want, `${name}: changed tiles`);
      }
    }
  });

  test(`${bits}: a smoothing history pushed from tick 0 gives every tick's atlas (no frames involved)`, () => {
    const layout = welcome.scene.atlas;
    const r = new CellReplica(layout, welcome.scene);
    const g = r.grid;
    const plane = (t) => new Uint32Array(fromHex(run.planes_hex[t]).buffer);
    const h = new SmoothingHistory(r.rule.smoothing, plane(0), 0, g);
    assert.equal(toHex(h.atlas(layout, r.sizes)), run.atlases_hex[0]);
    for (let t = 1; t < run.planes_hex.length; t++) {
      h.push(plane(t), t);
      assert.equal(toHex(h.atlas(layout, r.sizes)), run.atlases_hex[t], `tick ${t}`);
    }
  });

  test(`${bits}: a corrupt byte anywhere in a delta never yields a shown atlas; the replica keeps its last good one`, () => {
    const r = new CellReplica(welcome.scene.atlas, welcome.scene);
    r.apply(decode(`cell_keyframe_${bits}`), 'keyframe');
    const good = toHex(r.atlas);
    const frame = decode(`cell_delta_${bits}`);
    let refused = 0, mismatched = 0;
    for (let i = 0; i < frame.steps[0].length; i++) {
      for (const x of [0x01, 0x80]) {
        const step = frame.steps[0].slice();
        step[i] ^= x;
        const fresh = new CellReplica(welcome.scene.atlas, welcome.scene);
        fresh.apply(decode(`cell_keyframe_${bits}`), 'keyframe');
        try {
          const a = fresh.apply({ ...frame, steps: [step] }, 'delta');
          if (a.hashOk) continue;                        // a flip zstd's format ignores (a padding bit of a header) is fine
          mismatched++;
        } catch (e) {
          assert.ok(e instanceof CodecError, `byte ${i}: ${e}`);
          refused++;
        }
        assert.equal(fresh.valid, false);
        assert.equal(toHex(fresh.atlas), good, `byte ${i}: the last good atlas stays`);
        assert.equal(fresh.tick, 7);
      }
    }
    assert.ok(refused + mismatched > frame.steps[0].length, `${refused} refused, ${mismatched} hash failures`);
    // and a wrong hash with a good payload: computed, refused, never the replica's
    const wrong = { ...frame, atlas_hash: new Uint8Array(16) };
    assert.equal(r.apply(wrong, 'delta').hashOk, false);
    assert.equal(r.valid, false);
    assert.equal(toHex(r.atlas), good);
    assert.throws(() => r.apply(frame, 'delta'), /does not apply/);     // invalid: only a keyframe helps
    assert.equal(r.apply(decode(`cell_keyframe_${bits}`), 'keyframe').hashOk, true);
  });
}

test('scene update: the wind change of scene_update_cells governs the steps from its tick', () => {
  const welcome = decode('welcome_cells_16bit');
  const r = new CellReplica(welcome.scene.atlas, welcome.scene);
  const update = decode('scene_update_cells');
  r.sceneUpdate(update.tick, update.scene);
  assert.deepEqual(Array.from(r.ruleAt(update.tick - 1).shifts(update.tick - 2)), Array.from(windShifts([0, 1, 0.5], 5, update.tick - 2)));
  assert.deepEqual(Array.from(r.ruleAt(update.tick).shifts(update.tick - 1)), Array.from(windShifts([1, -0.5], 5, update.tick - 1)));
  assert.equal(r.ruleAt(update.tick).key, r.ruleAt(0).key, 'a wind change does not restart the smoothing');
  assert.throws(() => r.sceneUpdate(13, { ...update.scene, atlas: { ...update.scene.atlas, nz: 6 } }), /layout/);
});

test('a smoothing change restarts the history at U - 1 (as the server and client/cell_replica.py do)', () => {
  // the 8-bit stream, then an update at tick 9 that switches the kernel: the steps 8 -> 9 -> 10
  // must be smoothed with a history restarted at 8 from the plane of 8
  const welcome = decode('welcome_cells_8bit');
  const run = vectors.cells['8bit'];
  const r = new CellReplica(welcome.scene.atlas, welcome.scene);
  r.apply(decode('cell_keyframe_8bit'), 'keyframe');
  r.apply(decode('cell_delta_8bit'), 'delta');
  const scene = { ...welcome.scene, cells: { ...welcome.scene.cells, kernel: 'KERNEL_GAUSSIAN', frames: 3 } };
  r.sceneUpdate(9, scene);
  const g = r.grid;
  const plane = (t) => new Uint32Array(fromHex(run.planes_hex[t]).buffer);
  const expect = new SmoothingHistory(new Smoothing(1, 3, 'gaussian', 1), plane(8), 8, g);
  expect.push(plane(9), 9);
  expect.push(plane(10), 10);
  const atlas = expect.atlas(welcome.scene.atlas, r.sizes);
  const frame = decode('cell_delta_8bit_two_steps');
  const wrongHash = r.apply(frame, 'delta');              // the frame's hash is of the old smoothing
  assert.equal(wrongHash.hashOk, false);
  assert.notEqual(toHex(atlas), run.atlases_hex[10]);
  // the same steps with the hash of the restarted smoothing apply
  const r2 = new CellReplica(welcome.scene.atlas, welcome.scene);
  r2.apply(decode('cell_keyframe_8bit'), 'keyframe');
  r2.apply(decode('cell_delta_8bit'), 'delta');
  r2.sceneUpdate(9, scene);
  assert.equal(r2.apply({ ...frame, atlas_hash: atlasHash(atlas) }, 'delta').hashOk, true);
  assert.equal(toHex(r2.atlas), toHex(atlas));
  assert.equal(planeHex(r2.plane), run.planes_hex[10]);
});

test('cell settings outside the scene bounds are refused (BAD_FRAME)', () => {
  const { scene } = decode('welcome_cells_8bit');
  for (const bad of [{ radius: 9 }, { frames: 0 }, { frames: 17 }, { spread: 17 }, { kernel: 'KERNEL_UNSPECIFIED' }, { wind: [] },
    { wind: [1, 2, 3, 4, 5, 6] }, { wind: [NaN] }, { wind: [9] }, { kernel: 'KERNEL_GAUSSIAN', radius: 8, frames: 16 }]) {
    assert.throws(() => new CellReplica(scene.atlas, { ...scene, cells: { ...scene.cells, ...bad } }),
      (e) => e instanceof CodecError && e.code === 'BAD_FRAME', JSON.stringify(bad));
  }
  assert.throws(() => new CellReplica(scene.atlas, { ...scene, cells: null }), /cell settings/);
});

test('cell delta methods: XOR, POSITIONS, RUNS and SPLIT of the same changes give the same plane; bad ones are refused', () => {
  const g = gridOf(8, 3, 5);
  const base = pack(Uint8Array.from({ length: g.cells }, (_, i) => (i * 7) % 3 === 0), g);
  const changed = [1, 2, 3, 17, 40, 41, 119];
  const want = base.slice();
  for (const p of changed) want[Math.floor(p / 8)] ^= 1 << (p % 8);
  const u32 = (v) => [v & 255, (v >>> 8) & 255, (v >>> 16) & 255, v >>> 24];
  const varints = (vals) => vals.flatMap((v) => { const o = []; do { o.push((v & 127) | (v > 127 ? 128 : 0)); v >>>= 7; } while (v); return o; });
  const stream = (vals) => {
    if (!vals.length) return u32(0);
    const f = zstdCompress(Uint8Array.from(varints(vals)));
    return [...u32(vals.length), ...u32(f.length), ...f];
  };
  const gaps = (ps) => ps.map((p, i) => p - (i ? ps[i - 1] : -1) - 1);
  const xor = new Uint32Array(g.words);
  for (let i = 0; i < g.words; i++) xor[i] = base[i] ^ want[i];
  const payloads = {
    XOR: [0, ...zstdCompress(new Uint8Array(xor.buffer))],
    POSITIONS: [1, ...stream(gaps(changed))],
    RUNS: [2, ...stream([1, 2, 13, 0, 22, 1, 77, 0])],
  };
  const cells = unpack(base, g);
  const setCells = [...cells.keys()].filter((i) => cells[i]);
  const clearCells = [...cells.keys()].filter((i) => !cells[i]);
  const deaths = changed.filter((p) => cells[p]).map((p) => setCells.indexOf(p));
  const births = changed.filter((p) => !cells[p]).map((p) => clearCells.indexOf(p));
  payloads.SPLIT = [3, ...stream(gaps(deaths)), ...stream(gaps(births))];
  for (const [name, p] of Object.entries(payloads)) {
    assert.deepEqual(Array.from(decodeChanges(Uint8Array.from(p), g, base)), Array.from(want), name);
    assert.throws(() => decodeChanges(Uint8Array.from([...p, 0]), g, base), CodecError, `${name} with a trailing byte`);
  }
  assert.deepEqual(Array.from(decodeChanges(Uint8Array.from([1, 0, 0, 0, 0]), g, base)), Array.from(base), 'the empty delta');
  const refuse = (bytes, re) => assert.throws(() => decodeChanges(Uint8Array.from(bytes), g, base), (e) => e instanceof CodecError && re.test(e.message));
  refuse([9], /unknown method/);
  refuse([1, ...stream([120])], /less than 120/);
  refuse([1, ...stream([100, 30])], /outside the 120 cells/);
  refuse([1, ...u32(121), ...u32(0)], /room for at most 120/);
  const long = zstdCompress(Uint8Array.from([0x81, 0x00, 0x01]));              // 1 in two bytes: the size check refuses it first
  refuse([1, ...u32(2), ...u32(long.length), ...long], /declares 3 bytes, the grid allows 2\.\.2/);
  const big = gridOf(200, 1, 1);                                                // 200 cells: two-byte numbers are allowed
  const bigBase = new Uint32Array(big.words);
  const longer = zstdCompress(Uint8Array.from([0x81, 0x00, 0x01]));
  assert.throws(() => decodeChanges(Uint8Array.from([1, ...u32(2), ...u32(longer.length), ...longer]), big, bigBase), /shortest form/);
  refuse([1, ...u32(2), ...u32(99)], /truncated/);
  refuse([1, ...u32(3), ...u32(9), ...zstdCompress(Uint8Array.from([1, 2]))], /declares 2 bytes/);
  const pad = new Uint32Array(g.words);
  pad[0] = 1 << 9;                                        // cell 9 of a row of 8: a padding bit
  refuse([0, ...zstdCompress(new Uint8Array(pad.buffer))], /padding bits/);
  refuse([0, ...zstdCompress(new Uint8Array(4))], /declares 4 bytes/);
});

test('without the smoothing effect the atlas is the cld plane itself (0 or max), and a keyframe must carry one plane', () => {
  const welcome = decode('welcome_cells_16bit');
  const scene = { ...welcome.scene, effects: ['growth', 'wind'] };
  const r = new CellReplica(scene.atlas, scene);
  const run = vectors.cells['16bit'];
  const plane = new Uint32Array(fromHex(run.planes_hex[3]).buffer);
  const h = new SmoothingHistory(null, plane, 3, r.grid);
  const texels = new Uint16Array(h.atlas(scene.atlas, r.sizes).buffer);
  const cells = unpack(plane, r.grid);
  const { nx, ny, cols } = scene.atlas;
  for (let z = 0; z < scene.atlas.nz; z++) for (let j = 0; j < ny; j++) for (let i = 0; i < nx; i++) {
    const q = (Math.floor(z / cols) * ny + j) * cols * nx + (z % cols) * nx + i;
    assert.equal(texels[q], cells[(z * ny + j) * nx + i] * 65535);
  }
  assert.throws(() => r.apply(decode('cell_keyframe_16bit'), 'keyframe'), /spread state|planes/);   // a window of the smoothing's
  assert.equal(r.valid, false);
});

test('changed tiles: word-wise and byte-wise comparison agree (nx a multiple of 4 bytes or not)', () => {
  for (const [nx, bits] of [[8, 8], [5, 8], [3, 16], [4, 16]]) {
    const layout = { nx, ny: 2, nz: 5, bits, cols: 3, rows: 2 };
    const r = new CellReplica(layout, { atlas: layout, effects: [], cells: { radius: 1, frames: 1, kernel: 'KERNEL_BOX', spread: 1, wind: [0] } });
    const a = new Uint8Array(r.sizes.atlasBytes);
    for (const z of [0, 3, 4]) {
      const b = a.slice();
      const q = (Math.floor(z / 3) * 2 + 1) * r.sizes.width * (bits / 8) + (z % 3) * nx * (bits / 8) + nx * (bits / 8) - 1;
      b[q] = 1;                                            // the last byte of the tile's last row
      assert.deepEqual(changedTiles(layout, r.sizes, a, b), [z], `nx ${nx}, ${bits}-bit, tile ${z}`);
    }
  }
});

// -- every payload method, and the frames a viewer must refuse (proto/README.md, "A failed frame") -------
for (const bits of ['8bit', '16bit']) {
  test(`${bits}: the same step as XOR, POSITIONS, RUNS and SPLIT gives the documented atlas`, () => {
    const welcome = decode(`welcome_cells_${bits}`);
    const run = vectors.cells[bits];
    for (const [method, byte] of [['xor', 0], ['positions', 1], ['runs', 2], ['split', 3]]) {
      const frame = decode(`cell_delta_${bits}_${method}`);
      assert.equal(frame.steps[0][0], byte);
      const r = new CellReplica(welcome.scene.atlas, welcome.scene);
      r.apply(decode(`cell_keyframe_${bits}`), 'keyframe');
      const a = r.apply(frame, 'delta');
      assert.equal(a.hashOk, true, method);
      assert.equal(toHex(r.atlas), run.atlases_hex[8], `${method}: atlas`);
      assert.equal(planeHex(r.plane), run.planes_hex[8], `${method}: plane`);
    }
  });
}

test('every refused vector is refused, and the replica keeps its last good atlas', () => {
  const welcome = decode('welcome_cells_8bit');
  assert.ok(vectors.refused.length >= 8);
  for (const c of vectors.refused) {
    const r = new CellReplica(welcome.scene.atlas, welcome.scene);
    if (c.after) assert.equal(r.apply(decode(c.after), 'keyframe').hashOk, true);
    const good = toHex(r.atlas), tick = r.tick;
    const frame = codec.decode(fromHex(c.hex)).message;       // the message decodes: only its payload is refused
    assert.throws(() => r.apply(frame, c.body === 'cell_keyframe' ? 'keyframe' : 'delta'), CodecError, c.name);
    assert.equal(r.valid, false, c.name);
    assert.equal(toHex(r.atlas), good, `${c.name}: the last good atlas stays`);
    assert.equal(r.tick, tick, c.name);
  }
});

test('a restart inside a two-step delta, and a scene without the smoothing effect (flags 0, one plane)', () => {
  const welcome = decode('welcome_cells_8bit');
  const r = new CellReplica(welcome.scene.atlas, welcome.scene);
  r.apply(decode('cell_keyframe_8bit'), 'keyframe');
  r.apply(decode('cell_delta_8bit'), 'delta');
  const update = decode('scene_update_cells_restart');
  r.sceneUpdate(update.tick, update.scene);
  const a = r.apply(decode('cell_delta_8bit_restart_inside'), 'delta');
  assert.deepEqual([a.tick, a.hashOk], [10, true]);
  const off = decode('welcome_cells_no_smoothing');
  const s = new CellReplica(off.scene.atlas, off.scene);
  const key = decode('cell_keyframe_no_smoothing');
  assert.equal(key.payload[0], 0);
  assert.equal(s.apply(key, 'keyframe').hashOk, true);
  assert.equal(s.apply(decode('cell_delta_no_smoothing'), 'delta').hashOk, true);
});

for (const density of [0.4, 0.004]) test(`streams split across pieces, chunks and blocks decode as the whole (every method, ${density} of the cells change)`, () => {
  const g = gridOf(100, 64, 60);                         // 384,000 cells; rows of 100 cells: padding in each row's last word
  let seed = 7;
  const rnd = () => ((seed = (Math.imul(seed, 1103515245) + 12345) >>> 0) / 2 ** 32);
  const baseCells = Uint8Array.from({ length: g.cells }, () => (rnd() < 0.3 ? 1 : 0));
  const base = pack(baseCells, g);
  const changed = [];
  for (let i = 0; i < g.cells; i++) if (rnd() < density) changed.push(i);          // ~154,000 values: three chunks, two blocks
  const wantCells = baseCells.slice();
  for (const p of changed) wantCells[p] ^= 1;
  const want = pack(wantCells, g);
  const u32 = (v) => [v & 255, (v >>> 8) & 255, (v >>> 16) & 255, v >>> 24];
  const varints = (vals) => { const o = []; for (let v of vals) { do { o.push((v & 127) | (v > 127 ? 128 : 0)); v = Math.floor(v / 128); } while (v); } return o; };
  const stream = (vals) => {
    const f = zstdCompress(Uint8Array.from(varints(vals)), null, density > 0.1 ? 1 << 17 : 101);   // odd blocks split numbers
    return [...u32(vals.length), ...u32(f.length), ...f];
  };
  const gaps = (ps) => ps.map((p, i) => p - (i ? ps[i - 1] : -1) - 1);
  const runs = [];
  for (let i = 0, last = 0; i < changed.length;) {
    let j = i;
    while (j + 1 < changed.length && changed[j + 1] === changed[j] + 1) j++;
    runs.push(changed[i] - last, j - i);
    last = changed[j] + 1;
    i = j + 1;
  }
  const setRank = new Int32Array(g.cells), clearRank = new Int32Array(g.cells);
  for (let i = 0, s = 0, c = 0; i < g.cells; i++) if (baseCells[i]) setRank[i] = s++; else clearRank[i] = c++;
  const deaths = changed.filter((p) => baseCells[p]).map((p) => setRank[p]);
  const births = changed.filter((p) => !baseCells[p]).map((p) => clearRank[p]);
  if (density > 0.1) assert.ok(changed.length > 65536 && varints(gaps(changed)).length > 1 << 17);
  else assert.ok(varints(gaps(changed)).length > 1.5 * changed.length);    // mostly two-byte numbers, split across pieces
  for (const [name, p] of [['POSITIONS', [1, ...stream(gaps(changed))]], ['RUNS', [2, ...stream(runs)]],
    ['SPLIT', [3, ...stream(gaps(deaths)), ...stream(gaps(births))]]]) {
    assert.deepEqual(Array.from(decodeChanges(Uint8Array.from(p), g, base)), Array.from(want), name);
  }
});

test('a stream frame whose zstd window is over 8 MiB is refused before anything is allocated', () => {
  const g = gridOf(8, 3, 5);
  const base = new Uint32Array(g.words);
  const u32 = (v) => [v & 255, (v >>> 8) & 255, (v >>> 16) & 255, v >>> 24];
  const framed = (f) => Uint8Array.from([1, ...u32(1), ...u32(f.length), ...f]);
  const ok = zstdCompress(Uint8Array.from([5]), 13);                      // a declared window of 8 MiB: the most
  assert.equal(decodeChanges(framed(ok), g, base)[0], 1 << 5);
  for (const exponent of [14, 21]) {                                      // 16 MiB, 2 GiB: fzstd would allocate them
    assert.throws(() => decodeChanges(framed(zstdCompress(Uint8Array.from([5]), exponent)), g, base),
      (e) => e instanceof CodecError && e.code === 'TOO_LARGE' && /has a window of \d+ bytes, a stream may have at most 8388608/.test(e.message));
  }
});

test('the smoothing by slabs equals the whole-grid sums, for every slab size (radius, kernel, spread)', async () => {
  const { slabTuning, smoothingSums, slabs } = await import('../src/smoothing.js');
  const { layoutSizes } = await import('../src/codec.js');
  const g = gridOf(13, 11, 17);
  let seed = 3;
  const rnd = () => ((seed = (Math.imul(seed, 1103515245) + 12345) >>> 0) / 2 ** 32);
  const planes = Array.from({ length: 8 }, () => pack(Uint8Array.from({ length: g.cells }, () => (rnd() < 0.35 ? 1 : 0)), g));
  const cells = planes.map((p) => unpack(p, g));
  const at = (c, i, j, k) => (i < 0 || j < 0 || k < 0 || i >= g.nx || j >= g.ny || k >= g.nz ? 0 : c[(k * g.ny + j) * g.nx + i]);
  const rows = Math.floor(Math.sqrt(g.nz));
  const layout = { nx: g.nx, ny: g.ny, nz: g.nz, bits: 16, cols: Math.ceil(g.nz / rows), rows };
  const sizes = layoutSizes(layout);
  for (const [kernel, radius, frames, spread] of [['box', 1, 2, 1], ['gaussian', 2, 3, 1], ['box', 3, 1, 3], ['gaussian', 1, 2, 4]]) {
    const sm = new Smoothing(radius, frames, kernel, spread);
    const want = new Float64Array(g.cells);                // the definition, tap by tap
    for (let k = 0; k < g.nz; k++) for (let j = 0; j < g.ny; j++) for (let i = 0; i < g.nx; i++) {
      let acc = 0;
      for (let a = 0; a < frames; a++) for (let dz = -radius; dz <= radius; dz++) for (let dy = -radius; dy <= radius; dy++) {
        for (let dx = -radius; dx <= radius; dx++) {
          acc += sm.temporal[a] * sm.spatial[dx + radius] * sm.spatial[dy + radius] * sm.spatial[dz + radius] * at(cells[a], i + dx, j + dy, k + dz);
        }
      }
      want[(k * g.ny + j) * g.nx + i] = acc;
    }
    const atlases = [];
    for (const slabCells of [1 << 21, 200, 1]) {
      slabTuning.cells = slabCells;
      try {
        assert.deepEqual(Array.from(smoothingSums(planes, sm, g)), Array.from(want), `${kernel} r${radius}: sums with slabs of ${slabCells} cells`);
        const h = new SmoothingHistory(sm, planes[planes.length - 1], 0, g);
        planes.slice().reverse().forEach((p, t) => h.push(p, t + 1));
        atlases.push(Array.from(h.atlas(layout, sizes)));
        if (slabCells === 1) assert.ok(slabs(g, radius).length > 2);
      } finally {
        slabTuning.cells = 1 << 21;
      }
    }
    assert.deepEqual(atlases[1], atlases[0], `${kernel} r${radius} spread ${spread}: the atlas by slabs`);
    assert.deepEqual(atlases[2], atlases[0], `${kernel} r${radius} spread ${spread}: the atlas by the thinnest slabs`);
  }
});

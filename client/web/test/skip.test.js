// Skipping what is empty (src/skip.js) against brute force on small volumes with odd sides: the
// brick maxima, and that what the passes leave out is exactly what cannot contribute (the gather
// covers every voxel next to an occupied one, DrawSlice every buffer texel whose bilinear density
// can be > 0, the view quads every point whose trilinear fetch sees an occupied voxel, none twice).
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { BRICK, Occupancy, cellsAlong, dilate, grow2, lightPlan, viewQuads } from '../src/skip.js';
import { lightGeometry, unit } from '../src/camera.js';

const LAYOUT = { nx: 37, ny: 29, nz: 10, cols: 4, rows: 3 };      // rows floor(sqrt(10)), cols ceil(10 / 3)
const WIDTH = LAYOUT.cols * LAYOUT.nx;
const HEIGHT = LAYOUT.rows * LAYOUT.ny;

function random(seed) {
  let s = seed >>> 0;
  return () => ((s = (s * 1664525 + 1013904223) >>> 0) / 2 ** 32);
}

/** A sparse atlas image: a small blob and a dozen lone voxels; returns {atlas, vol(x, y, z)}. */
function sparse(seed) {
  const r = random(seed);
  const atlas = new Float32Array(WIDTH * HEIGHT);
  const at = (x, y, z) => (Math.floor(z / LAYOUT.cols) * LAYOUT.ny + y) * WIDTH + (z % LAYOUT.cols) * LAYOUT.nx + x;
  const put = (x, y, z) => { atlas[at(x, y, z)] = 0.01 + r(); };
  for (let i = 0; i < 12; i++) put(Math.floor(r() * LAYOUT.nx), Math.floor(r() * LAYOUT.ny), Math.floor(r() * LAYOUT.nz));
  for (let z = 1; z < 3; z++) for (let y = 2; y < 5; y++) for (let x = 3; x < 6; x++) put(x, y, z);
  put(LAYOUT.nx - 1, LAYOUT.ny - 1, LAYOUT.nz - 1);              // the far corner: the odd sides' last bricks
  return { atlas, vol: (x, y, z) => atlas[at(x, y, z)], at };
}

function occupancyOf(atlas) {
  const occ = new Occupancy(LAYOUT);
  occ.setAtlas(atlas, WIDTH);
  return occ;
}

test('brick maxima by tile, and a changed tile recomputed alone', () => {
  const { atlas, vol, at } = sparse(1);
  const occ = occupancyOf(atlas);
  const { bx, by } = occ;
  for (let z = 0; z < LAYOUT.nz; z++) {
    for (let b = 0; b < by; b++) {
      for (let a = 0; a < bx; a++) {
        let max = 0;
        for (let y = b * BRICK; y < Math.min((b + 1) * BRICK, LAYOUT.ny); y++) {
          for (let x = a * BRICK; x < Math.min((a + 1) * BRICK, LAYOUT.nx); x++) max = Math.max(max, vol(x, y, z));
        }
        assert.equal(occ.max[(z * by + b) * bx + a], Math.fround(max), `brick ${a},${b} of tile ${z}`);
      }
    }
  }
  const version = occ.version;
  const tile = new Float32Array(LAYOUT.nx * LAYOUT.ny);
  tile[LAYOUT.nx * 4 + 7] = 0.5;                              // tile 4 now: one voxel at (7, 4)
  occ.setTile(4, tile);
  assert.ok(occ.version > version);
  const mask = occ.mask();
  for (let b = 0; b < by; b++) for (let a = 0; a < bx; a++) assert.equal(mask[(4 * by + b) * bx + a], a === 3 && b === 2 ? 1 : 0);
  atlas[at(3, 2, 1)] = 0;                                     // the other tiles kept theirs
  assert.equal(occ.max[(1 * by + 1) * bx + 1] > 0, true);
  assert.throws(() => occ.setTile(LAYOUT.nz, tile), RangeError);
});

test('dilate grows by one cell along the axes asked for', () => {
  const d = dilate(Uint8Array.of(0, 0, 0, 0, 1, 0, 0, 0, 0), [3, 3]);
  assert.deepEqual([...d], [1, 1, 1, 1, 1, 1, 1, 1, 1]);
  assert.deepEqual([...dilate(Uint8Array.of(0, 0, 0, 0, 1, 0, 0, 0, 0), [3, 3], [1])], [0, 0, 0, 1, 1, 1, 0, 0, 0]);
});

test('grow2 is dilate over both axes, into reused buffers, on odd and thin shapes', () => {
  const r = random(7);
  for (const [n1, n2] of [[1, 1], [1, 9], [7, 1], [5, 13], [16, 3]]) {
    const tmp = new Uint8Array(n1 * n2), out = new Uint8Array(n1 * n2).fill(1);   // stale contents must not leak
    for (const density of [0, 0.05, 0.3, 1]) {
      const src = Uint8Array.from({ length: n1 * n2 }, () => (r() < density ? 1 : 0));
      assert.deepEqual([...grow2(src, n1, n2, tmp, out)], [...dilate(src, [n1, n2])], `${n1}x${n2} at ${density}`);
    }
  }
});

test('dilate by rows is the neighbourhood rule on a 3-D volume', () => {
  const r = random(8);
  const shape = [3, 5, 4];
  const src = Uint8Array.from({ length: 60 }, () => (r() < 0.1 ? 1 : 0));
  const at = (z, y, x) => (z * 5 + y) * 4 + x;
  const want = new Uint8Array(60);
  for (let z = 0; z < 3; z++) for (let y = 0; y < 5; y++) for (let x = 0; x < 4; x++) {
    for (let dz = -1; dz <= 1; dz++) for (let dy = -1; dy <= 1; dy++) for (let dx = -1; dx <= 1; dx++) {
      const [zz, yy, xx] = [z + dz, y + dy, x + dx];
      if (zz >= 0 && zz < 3 && yy >= 0 && yy < 5 && xx >= 0 && xx < 4 && src[at(zz, yy, xx)]) want[at(z, y, x)] = 1;
    }
  }
  assert.ok(src.some((v) => v) && want.some((v) => !v), 'neither empty nor full');
  assert.deepEqual([...dilate(src, shape)], [...want]);
});

const DIRECTIONS = [[0.4, 0.3, 0.87], [0.2, -0.3, -0.9], [0.9, 0.3, 0.2], [-0.8, 0.5, -0.1], [0.1, 0.95, 0.3], [0.3, -0.9, 0.2]];

for (const [i, dir] of DIRECTIONS.entries()) {
  test(`light plan ${i}: the gather covers every voxel next to an occupied one, DrawSlice every texel it can attenuate`, () => {
    const { atlas, vol } = sparse(10 + i);
    const occ = occupancyOf(atlas);
    const n = [LAYOUT.nx, LAYOUT.ny, LAYOUT.nz];
    const g = lightGeometry(n, unit(dir), i % 2 ? 1 : 1.5);
    const plan = lightPlan(occ, g);
    const [o1, o2] = g.others;
    const voxel = (k, a, b) => { const v = [0, 0, 0]; v[g.axis] = k; v[o1] = a; v[o2] = b; return v; };
    const inside = (v) => v.every((c, j) => c >= 0 && c < n[j]);
    const occupied = (v) => inside(v) && vol(...v) > 0;
    // the gather's quads back to lit-atlas texels, each texel to its voxel: in slice k, inside its tile, once
    const texels = (q) => {
      const x = [plan.gather[q], plan.gather[q + 2]].map((c) => Math.round((c + 1) / 2 * WIDTH));
      const y = [plan.gather[q + 1], plan.gather[q + 5]].map((c) => Math.round((c + 1) / 2 * HEIGHT));
      const out = [];
      for (let ty = y[0]; ty < y[1]; ty++) for (let tx = x[0]; tx < x[1]; tx++) out.push([tx, ty]);
      return out;
    };
    let gathered = 0;
    for (let k = 0; k < n[g.axis]; k++) {
      const set = new Set();
      for (let q = plan.gatherOffsets[k] * 12; q < plan.gatherOffsets[k + 1] * 12; q += 12) {
        for (const [tx, ty] of texels(q)) {
          const tile = Math.floor(ty / LAYOUT.ny) * LAYOUT.cols + Math.floor(tx / LAYOUT.nx);
          const v = [tx % LAYOUT.nx, ty % LAYOUT.ny, tile];
          assert.ok(tile < LAYOUT.nz && v[g.axis] === k, `texel ${tx},${ty} is voxel ${v}, not in slice ${k}`);
          const key = `${v[o1]},${v[o2]}`;
          assert.ok(!set.has(key), `voxel ${v} gathered twice`);
          set.add(key);
        }
      }
      gathered += set.size;
      for (let a = 0; a < n[o1]; a++) {
        for (let b = 0; b < n[o2]; b++) {
          let near = false;
          for (let d = 0; d < 27 && !near; d++) near = occupied(voxel(k + (d % 3) - 1, a + (Math.floor(d / 3) % 3) - 1, b + Math.floor(d / 9) - 1));
          if (near) assert.ok(set.has(`${a},${b}`), `voxel ${voxel(k, a, b)} next to the cloud is not gathered`);
        }
      }
      // DrawSlice: each buffer texel whose bilinear footprint holds an occupied voxel is under exactly one quad
      const steps = (k - g.first) * g.step;
      const quads = plan.quads.subarray(plan.quadOffsets[k] * 12, plan.quadOffsets[k + 1] * 12);
      for (let tx = 0; tx < g.size[0]; tx++) {
        for (let ty = 0; ty < g.size[1]; ty++) {
          const u = [0, 1].map((j) => g.lo[j] + ([tx, ty][j] + 0.5) / g.scale - steps * g.shift[j] - 0.5);
          const i0 = u.map(Math.floor);
          let seen = false;
          for (let d = 0; d < 4 && !seen; d++) seen = occupied(voxel(k, i0[0] + (d & 1), i0[1] + (d >> 1)));
          const c = [(tx + 0.5) / g.size[0] * 2 - 1, (ty + 0.5) / g.size[1] * 2 - 1];
          let under = 0;
          for (let q = 0; q < quads.length; q += 12) {
            if (c[0] >= quads[q] && c[0] < quads[q + 2] && c[1] >= quads[q + 1] && c[1] < quads[q + 5]) under++;
          }
          assert.ok(under <= 1, `texel ${tx},${ty} of slice ${k} under ${under} quads`);
          if (seen) assert.equal(under, 1, `texel ${tx},${ty} of slice ${k} sees the cloud but no quad covers it`);
        }
      }
    }
    assert.ok(gathered < n[0] * n[1] * n[2], 'the plan skipped nothing: the test would prove little');
    assert.equal(plan.voxels, gathered);
  });
}

for (const m of [0, 1, 2]) {
  test(`view quads along axis ${m}: every point whose trilinear fetch sees the cloud, once`, () => {
    const { atlas, vol } = sparse(20 + m);
    const occ = occupancyOf(atlas);
    const n = [LAYOUT.nx, LAYOUT.ny, LAYOUT.nz];
    const others = [0, 1, 2].filter((a) => a !== m);
    for (const slices of [n[m], 2 * n[m] + 1, 3]) {
      const planes = Array.from({ length: slices }, (_, i) => ((i + 0.5) * n[m]) / slices);
      const rects = viewQuads(occ, m, planes);
      let area = 0;
      planes.forEach((p, s) => {
        const r = rects[s];
        for (let q = 0; q < r.length; q += 4) area += (r[q + 1] - r[q]) * (r[q + 3] - r[q + 2]);
        const z = Math.min(Math.max(p - 0.5, 0), n[m] - 1);
        const k0 = Math.floor(z);
        const ks = [k0, Math.min(k0 + 1, n[m] - 1)];
        for (let x = 0.05; x < n[others[0]]; x += 0.25) {
          for (let y = 0.05; y < n[others[1]]; y += 0.25) {
            // sample_flat3d: the in-plane position clamped to the voxel centres, then a 2x2 footprint
            const q = [x, y].map((c, j) => Math.min(Math.max(c, 0.5), n[others[j]] - 0.5) - 0.5);
            const i0 = q.map(Math.floor);
            let seen = false;
            for (const k of ks) {
              for (let d = 0; d < 4; d++) {
                const v = [0, 0, 0];
                v[m] = k;
                v[others[0]] = Math.min(i0[0] + (d & 1), n[others[0]] - 1);
                v[others[1]] = Math.min(i0[1] + (d >> 1), n[others[1]] - 1);
                if (vol(...v) > 0) seen = true;
              }
            }
            let under = 0;
            for (let j = 0; j < r.length; j += 4) if (x >= r[j] && x < r[j + 1] && y >= r[j + 2] && y < r[j + 3]) under++;
            assert.ok(under <= 1, `point ${x},${y} of plane ${p} under ${under} quads`);
            if (seen) assert.equal(under, 1, `point ${x},${y} of plane ${p} (axis ${m}) sees the cloud but no quad covers it`);
          }
        }
      });
      assert.ok(area < slices * n[others[0]] * n[others[1]], 'the quads cover every plane whole: the test would prove little');
      assert.ok(rects.some((r) => r.length > 4), 'no plane drawn in blocks: the test would prove little');
    }
  });
}

test('cells along each axis are the brick mask seen slice by slice', () => {
  const occ = occupancyOf(sparse(30).atlas);
  const mask = occ.mask();
  for (const m of [0, 1, 2]) {
    const c = cellsAlong(mask, occ, m);
    const n = [LAYOUT.nx, LAYOUT.ny, LAYOUT.nz];
    assert.equal(c.nm, n[m]);
    for (let k = 0; k < c.nm; k++) {
      for (let a = 0; a < c.c1; a++) {
        for (let b = 0; b < c.c2; b++) {
          const v = [0, 0, 0];
          v[m] = k;
          const others = [0, 1, 2].filter((x) => x !== m);
          v[others[0]] = a * c.size[0];
          v[others[1]] = b * c.size[1];
          const brick = mask[(v[2] * occ.by + Math.floor(v[1] / BRICK)) * occ.bx + Math.floor(v[0] / BRICK)];
          assert.equal(c.data[(k * c.c1 + a) * c.c2 + b], brick);
        }
      }
    }
  }
});

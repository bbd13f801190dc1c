// The light and view plans of src/skip.js on a sky-sized synthetic volume (256 x 256 x 32, blobs
// filling about a third of the bricks), in node: ms per plan, median of --repeats.
//     node client/web/bench/skip_plan.mjs [--repeats 7]
import { Occupancy, lightPlan, viewQuads } from '../src/skip.js';
import { lightGeometry, unit } from '../src/camera.js';

const repeats = Number(process.argv[process.argv.indexOf('--repeats') + 1] || 7) || 7;
const layout = { nx: 256, ny: 256, nz: 32, cols: 8, rows: 4 };
const width = layout.cols * layout.nx;
const atlas = new Float32Array(width * layout.rows * layout.ny);
let s = 12345;
const r = () => ((s = (s * 1664525 + 1013904223) >>> 0) / 2 ** 32);
const blobs = Array.from({ length: 60 }, () => [r() * 256, r() * 256, r() * 32, 8 + r() * 20, 2 + r() * 6]);
for (let z = 0; z < layout.nz; z++) {
  const ox = (z % layout.cols) * layout.nx, oy = Math.floor(z / layout.cols) * layout.ny;
  for (let y = 0; y < layout.ny; y++) for (let x = 0; x < layout.nx; x++) {
    let v = 0;
    for (const [cx, cy, cz, rr, rz] of blobs) if (((x - cx) / rr) ** 2 + ((y - cy) / rr) ** 2 + ((z - cz) / rz) ** 2 < 1) v = 0.5;
    atlas[(oy + y) * width + ox + x] = v;
  }
}
const occ = new Occupancy(layout);
const time = (f) => {
  const ms = [];
  for (let i = 0; i < repeats; i++) { occ.setAtlas(atlas, width); const t = performance.now(); f(); ms.push(performance.now() - t); }
  return ms.sort((a, b) => a - b)[ms.length >> 1];
};
const n = [layout.nx, layout.ny, layout.nz];
const planes = Array.from({ length: 256 }, (_, i) => ((i + 0.5) * 256) / 256);
let t = performance.now();
for (let i = 0; i < repeats; i++) occ.setAtlas(atlas, width);
console.log(`brick maxima, 32 tiles: ${((performance.now() - t) / repeats).toFixed(1)} ms`);
for (const dir of [[0.4, 0.3, 0.87], [0.9, 0.3, 0.2]]) {
  const g = lightGeometry(n, unit(dir), 1);
  console.log(`lightPlan axis ${g.axis}: ${time(() => lightPlan(occ, g)).toFixed(1)} ms`);
}
console.log(`viewQuads axis 0, 256 planes: ${time(() => viewQuads(occ, 0, planes)).toFixed(1)} ms`);

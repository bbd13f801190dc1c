// Bundles the page into dist/ (package data of flatcloud.client): app.js with every
// dependency, the schema and the shaders inside, decoder.js (its Web Worker), index.html and style.css beside it.
// Nothing is fetched at run time.  `npm run build` (make web runs npm ci first).
import { build } from 'esbuild';
import { copyFileSync, mkdirSync, rmSync } from 'node:fs';

const here = new URL('.', import.meta.url).pathname;
rmSync(`${here}dist`, { recursive: true, force: true });
mkdirSync(`${here}dist`);
await build({
  entryPoints: { app: `${here}src/main.js`, decoder: `${here}src/decoder_worker.js` },   // the page, its decoding worker
  bundle: true,
  format: 'esm',
  target: 'es2022',
  minify: true,
  sourcemap: false,
  legalComments: 'none',
  loader: { '.proto': 'text', '.glsl': 'text' },
  outdir: `${here}dist`,
  logLevel: 'warning',
});
for (const f of ['index.html', 'style.css']) copyFileSync(`${here}src/${f}`, `${here}dist/${f}`);

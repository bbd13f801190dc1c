// Bundles the page into dist/ (package data of flatcloud.client): app.js with every
// dependency, the schema and the shaders inside, index.html and style.css beside it.
// Nothing is fetched at run time.  `npm run build` (make web runs npm ci first).
import { build } from 'esbuild';
import { copyFileSync, mkdirSync, rmSync } from 'node:fs';

const here = new URL('.', import.meta.url).pathname;
rmSync(`${here}dist`, { recursive: true, force: true });
mkdirSync(`${here}dist`);
await build({
  entryPoints: [`${here}src/main.js`],
  bundle: true,
  format: 'esm',
  target: 'es2022',
  minify: true,
  sourcemap: false,
  legalComments: 'none',
  loader: { '.proto': 'text', '.glsl': 'text' },
  outfile: `${here}dist/app.js`,
  logLevel: 'warning',
});
for (const f of ['index.html', 'style.css']) copyFileSync(`${here}src/${f}`, `${here}dist/${f}`);

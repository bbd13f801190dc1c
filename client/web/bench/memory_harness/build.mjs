// Bundles the memory harness into OUT (argv[2]): harness.js, index.html, and the page's own worker bundle.
import { build } from 'esbuild';
import { copyFileSync, mkdirSync } from 'node:fs';

const here = new URL('.', import.meta.url).pathname;
const out = process.argv[2];
mkdirSync(out, { recursive: true });
await build({ entryPoints: { harness: `${here}harness.src.js`, decoder: `${here}../../src/decoder_worker.js` }, bundle: true,
  format: 'esm', target: 'es2022', loader: { '.proto': 'text' }, outdir: out, logLevel: 'warning' });
copyFileSync(`${here}index.html`, `${out}/index.html`);

// proto/vectors/frames.json and the schema, read as every node test reads them (after the hash's wasm is ready).
import { readFileSync } from 'node:fs';
import { ready } from '../src/codec.js';
import { frameCodec } from '../src/wire.js';

export const root = new URL('../../../proto/', import.meta.url);
export const vectors = JSON.parse(readFileSync(new URL('vectors/frames.json', root), 'utf8'));
export const codec = frameCodec(readFileSync(new URL('flatcloud.proto', root), 'utf8'));
export const fromHex = (h) => Uint8Array.from(h.match(/../g) ?? [], (b) => parseInt(b, 16));
export const byName = Object.fromEntries(vectors.frames.map((f) => [f.name, f]));
export const decode = (name) => codec.decode(fromHex(byName[name].hex)).message;
await ready();

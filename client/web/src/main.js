// The page: the weather of the server it was loaded from, in a WebGL2 canvas.
//
// URL fragment (never sent to the server): #token=SECRET&camera=ground|flight|orbit:AZ,EL[,DIST[,FOV]]
// &mode=forward&normalisation=normalised&slices=N&light=X,Y,Z&background=R,G,B&codec=cells|atlas&skip=0&worker=0
// &relight=R&relight_ms=MS&profile=1
// (codec: force one; by default the page asks for the cell codec, then the atlas codec; skip=0:
// draw every slice whole, as before empty space was skipped; worker=0: decode on the main thread,
// as before the decoding worker; both for comparisons; relight: light passes leave R times their
// cost to the view pass, 0 lights every tick, and relight_ms at least MS between them (src/relight.js);
// profile=1: ms by part per frame).
// The weather's light (Welcome and SceneUpdate) is followed unless light/albedo/extinction are given.
// Without a token the page connects without one and asks for it if the server refuses.
// State for tests and people: window.flatcloud (tick, hash, hashOk, shownTick, shownHash, fps, ...).
import schema from '../../../proto/flatcloud.proto';
import { frameCodec } from './wire.js';
import { ready, toHex } from './codec.js';
import { InlineDecoder, WorkerDecoder } from './decoder.js';
import { RecordingStream } from './recording.js';
import { CODECS, Stream } from './stream.js';
import { Renderer } from './renderer.js';
import { RELIGHT_MIN_MS, RELIGHT_RATIO, RelightGate } from './relight.js';
import { Camera, MODES, NORMALISATIONS, checkSettings, majorAxis, parseCamera, unit } from './camera.js';

const DEFAULT_CAMERA = 'orbit:-60,20';                 // flatcloud render/view's default
const DEFAULT_BACKGROUND = [0.35, 0.55, 0.85];         // flatcloud render/view's default sky
const HASH_HISTORY = 512;

const params = new URLSearchParams(location.hash.slice(1));
// a #token= the user gave is read once, then taken out of the address bar and this history entry
if (params.has('token')) {
  const rest = new URLSearchParams(location.hash.slice(1));
  rest.delete('token');
  const fragment = rest.toString();
  history.replaceState(null, '', `${location.pathname}${location.search}${fragment ? `#${fragment}` : ''}`);
}
const $ = (id) => document.getElementById(id);
const canvas = $('view');
const hud = $('hud');

const numbers = (text, n) => {
  if (!text) return null;
  const v = text.split(',').map(Number);
  return v.length === n && v.every(Number.isFinite) ? v : null;
};

const state = {
  status: 'connecting', message: '',
  tick: null, epoch: null, hash: null, hashOk: null, shownTick: null, shownHash: null,
  hashes: {}, fps: 0, bytesPerS: 0, ratio: 0, decodeMs: { keyframe: [], delta: [] },
  frames: 0, mismatches: 0, settings: null, slices: null, error: null, stats: null, counts: null,
  codec: null, light: null, sceneUpdates: 0, cellMs: null,   // the Welcome's codec, the weather's light, cell decode parts
  decoder: null, densityMs: [],                         // where frames decode (worker or main thread); ms of the density conversion
  hold: false,                                          // true: keep drawing the tick shown now (tests, screenshots)
  skip: params.get('skip') !== '0',                     // skip what is empty (client/web/src/skip.js)
  profile: params.get('profile') === '1' ? [] : null,   // #profile=1: per frame, ms by part with the GPU waited for
  relight: null,                                        // {ratio, passes, deferred, perS, lastMs}: src/relight.js
  litTick: null,                                        // the tick shown when the lit atlas was last computed
  recording: null,                                      // the name of the recording played, if one was opened
};
window.flatcloud = state;

function show(text, kind) {
  state.status = kind;
  state.message = text;
  const box = $('message');
  box.hidden = kind === 'ok' || kind === 'wait';
  $('message-text').textContent = text;
  $('token-form').hidden = kind !== 'refused';
  if (kind === 'refused') $('token-input').focus();
}

// -- the stream ---------------------------------------------------------------
const codec = frameCodec(schema);
const wsUrl = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/`;
let renderer = null;
// what the decoder sent for frames whose hash matched, not drawn yet: {tick, hash, all (the whole
// atlas image) or null, tiles (z -> that tile's density)}
let pending = null;
const traffic = [];                                     // [time ms, wire bytes, raw bytes]

function codecsWanted() {
  const forced = params.get('codec');
  if (forced === null) return [CODECS.cells, CODECS.atlas];
  if (CODECS[forced]) return [CODECS[forced]];
  state.error = `fragment settings: codec must be ${Object.keys(CODECS).join(' or ')}, got ${forced}`;
  return [CODECS.cells, CODECS.atlas];
}

/** The weather's light (Welcome or SceneUpdate), where the fragment does not set its own. */
function followLight(light) {
  state.light = light ?? null;
  if (!light || !state.settings) return;
  const s = { ...state.settings };
  if (!params.get('light')) s.direction = unit([light.dir_x, light.dir_y, light.dir_z]);
  if (!params.get('albedo')) s.albedo = light.albedo;
  if (!params.get('extinction')) s.extinction = light.extinction;
  if (checkSettings(s)) return;                       // a light the renderer cannot use: keep the last good one
  state.settings = s;
  if (renderer) renderer.litValid = false;
}

function relightGate() {
  const ratio = Number(params.get('relight') ?? RELIGHT_RATIO);
  const minMs = Number(params.get('relight_ms') ?? RELIGHT_MIN_MS);
  try {
    return new RelightGate(ratio, minMs);
  } catch (e) {
    state.error = `fragment settings: ${e.message}`;
    return new RelightGate();
  }
}
const gate = relightGate();

function decoder() {
  if (params.get('worker') !== '0') {
    try {
      return new WorkerDecoder(new URL('decoder.js', import.meta.url));
    } catch (e) {
      state.error = `no decoding worker here (${e.message}): decoding on the main thread`;
    }
  }
  return new InlineDecoder();
}

const handlers = {
  status: (text, kind) => show(text, kind),
  welcome: (welcome) => {
    state.epoch = welcome.epoch;
    pending = null;                                     // a new timeline (maybe another layout) starts from its keyframe
    const gl = canvas.getContext('webgl2', { antialias: false, preserveDrawingBuffer: true, alpha: false });
    try {
      if (!gl) throw new Error('this browser has no WebGL2');
      if (!renderer || JSON.stringify(renderer.layout) !== JSON.stringify(welcome.scene.atlas)) renderer = new Renderer(gl, welcome.scene.atlas);
      renderer.skip = state.skip;
      renderer.profile = state.profile !== null;
    } catch (e) {
      state.error = e.message;
      show(`cannot draw the weather here: ${e.message}`, 'down');
      stream.stop();
      return;
    }
    if (!state.settings) state.settings = initialSettings(welcome.scene.light);
    else followLight(welcome.scene.light);
    state.light = welcome.scene.light ?? null;
    state.codec = welcome.codec === 'CODEC_UNSPECIFIED' ? CODECS.atlas : welcome.codec;
    show('connected, waiting for the keyframe', 'wait');
  },
  scene: (scene) => {
    state.sceneUpdates++;
    followLight(scene.light);
  },
  frame: (f) => {
    state.tick = f.tick;
    state.hash = toHex(f.hash);
    state.hashOk = f.hashOk;
    state.counts = { ...stream.counts };
    traffic.push([performance.now(), f.wireBytes, f.atlasBytes]);
    const ms = state.decodeMs[f.kind];
    ms.push(f.decodeMs);
    if (ms.length > 100) ms.shift();
    if (f.times) state.cellMs = { ...f.times };
    if (!f.hashOk) {
      state.mismatches++;
      return;                                           // never shown (no density came): a keyframe was asked for
    }
    state.densityMs.push(f.densityMs);
    if (state.densityMs.length > 100) state.densityMs.shift();
    state.hashes[f.tick] = state.hash;
    const keys = Object.keys(state.hashes);
    if (keys.length > HASH_HISTORY) delete state.hashes[keys[0]];
    if (f.kind === 'keyframe') pending = { all: f.density, tiles: new Map() };
    else {
      pending = pending ?? { all: null, tiles: new Map() };
      const { nx, ny } = stream.welcome.scene.atlas;
      f.tiles.forEach((z, i) => {
        const tile = f.density.subarray(i * nx * ny, (i + 1) * nx * ny);
        if (pending.all) writeTile(pending.all, z, tile);
        else pending.tiles.set(z, tile);
      });
    }
    pending.tick = f.tick;
    pending.hash = state.hash;
    if (state.status !== 'ok') show('', 'ok');
  },
};
let stream = new Stream(wsUrl, codec, params.get('token') ?? '', handlers, 'browser', codecsWanted(), decoder());
state.decoder = stream.decoder.where;

/** Text for the HUD's HTML. */
const escape = (t) => String(t).replace(/[&<>"]/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;' })[c]);

/** A recording chosen or dropped here (docs/recordings.md): played in place of the server's stream, looping. */
async function openRecording(file) {
  let source;
  try {
    source = new RecordingStream(new Uint8Array(await file.arrayBuffer()), codec, handlers, decoder());
  } catch (e) {
    state.error = `cannot play ${file.name}: ${e.message}`;     // kept (and in the HUD): what plays now goes on
    show(state.error, 'refused');
    return;
  }
  state.error = null;
  stream.stop();
  stream = source;
  state.recording = file.name;
  state.decoder = stream.decoder.where;
  stream.start();
}
$('recording-input').addEventListener('change', (e) => { if (e.target.files[0]) openRecording(e.target.files[0]); });
window.addEventListener('dragover', (e) => e.preventDefault());
window.addEventListener('drop', (e) => {
  e.preventDefault();
  if (e.dataTransfer?.files[0]) openRecording(e.dataTransfer.files[0]);
});

/** A tile's density into the whole atlas image not uploaded yet. */
function writeTile(all, z, tile) {
  const { nx, ny, cols } = stream.welcome.scene.atlas;
  const width = cols * nx;
  const r0 = Math.floor(z / cols) * ny, c0 = (z % cols) * nx;
  for (let j = 0; j < ny; j++) all.set(tile.subarray(j * nx, (j + 1) * nx), (r0 + j) * width + c0);
}

function initialSettings(light) {
  const dir = numbers(params.get('light'), 3) ?? (light ? [light.dir_x, light.dir_y, light.dir_z] : [0.4, 0.3, 0.87]);
  const s = {
    direction: unit(dir), color: [1, 1, 1],
    albedo: Number(params.get('albedo') ?? light?.albedo ?? 0.9),
    extinction: Number(params.get('extinction') ?? light?.extinction ?? 4),
    radius: Number(params.get('radius') ?? 1),
    normalisation: params.get('normalisation') ?? 'normalised',
    mode: params.get('mode') ?? 'forward',
    lightScale: Number(params.get('light_scale') ?? 1),
  };
  const err = checkSettings(s);
  if (err) {
    state.error = `fragment settings: ${err}`;
    return { ...s, normalisation: 'normalised', mode: 'forward', radius: 1, lightScale: 1, albedo: Math.min(1, s.albedo) };
  }
  return s;
}

// -- camera and controls (as flatcloud view) -----------------------------------
let orbit = null;                                       // {az, el, dist, target, fov}
const background = numbers(params.get('background'), 3) ?? DEFAULT_BACKGROUND;
const fixedSlices = params.get('slices') ? Math.max(1, Math.min(4096, Number(params.get('slices')) | 0)) : null;
state.slices = fixedSlices;

function startOrbit(n) {
  const cam = parseCamera(params.get('camera') ?? DEFAULT_CAMERA, n) ?? parseCamera(DEFAULT_CAMERA, n);
  const off = cam.eye.map((e, i) => e - cam.target[i]);
  const dist = Math.hypot(...off);
  orbit = { az: (Math.atan2(off[1], off[0]) * 180) / Math.PI, el: (Math.asin(off[2] / dist) * 180) / Math.PI, dist, target: cam.target, fov: cam.fovY };
}
const camera = () => Camera.orbit(orbit.target, orbit.dist, orbit.az, orbit.el, orbit.fov);

let drag = null;
canvas.addEventListener('pointerdown', (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
canvas.addEventListener('pointerup', () => { drag = null; });
canvas.addEventListener('pointermove', (e) => {
  if (!drag || !orbit) return;
  orbit.az -= (e.clientX - drag[0]) * 0.3;
  orbit.el = Math.max(-89, Math.min(89, orbit.el + (e.clientY - drag[1]) * 0.3));
  drag = [e.clientX, e.clientY];
});
canvas.addEventListener('wheel', (e) => {
  e.preventDefault();
  if (orbit) orbit.dist = Math.max(1, orbit.dist * (e.deltaY < 0 ? 0.9 : 1.1));
}, { passive: false });
window.addEventListener('keydown', (e) => {
  if (!orbit || !state.settings || e.target instanceof HTMLInputElement) return;
  const s = state.settings;
  const relight = (next) => { state.settings = next; if (renderer) renderer.litValid = false; };
  const k = e.key;
  if (k === '+' || k === '=') state.slices = Math.min(4096, (state.slices ?? currentSlices()) * 2);
  else if (k === '-' || k === '_') state.slices = Math.max(2, Math.floor((state.slices ?? currentSlices()) / 2));
  else if (k === 'm' || k === 'M') relight({ ...s, mode: MODES[(MODES.indexOf(s.mode) + 1) % MODES.length] });
  else if (k === 'n' || k === 'N') {
    const next = { ...s, normalisation: NORMALISATIONS[(NORMALISATIONS.indexOf(s.normalisation) + 1) % NORMALISATIONS.length] };
    if (!checkSettings(next)) relight(next);
  } else if (k.startsWith('Arrow')) {
    const d = s.direction;
    let az = Math.atan2(d[1], d[0]);
    let el = Math.asin(Math.max(-1, Math.min(1, d[2])));
    az += { ArrowLeft: -0.1, ArrowRight: 0.1 }[k] ?? 0;
    el = Math.max(-1.5, Math.min(1.5, el + ({ ArrowUp: 0.1, ArrowDown: -0.1 }[k] ?? 0)));
    relight({ ...s, direction: [Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el)] });
  } else {
    const [right, up, fwd] = camera().basis();
    const move = { w: fwd, s: fwd.map((x) => -x), d: right, a: right.map((x) => -x), e: up, q: up.map((x) => -x) }[k.toLowerCase()];
    if (!move) return;
    const step = Math.max(1, orbit.dist * 0.05);
    orbit.target = orbit.target.map((t, i) => t + move[i] * step);
  }
  e.preventDefault();
});
$('token-form').addEventListener('submit', (e) => {
  e.preventDefault();
  const token = $('token-input').value;                  // kept in this page only: never written into the URL
  $('token-input').value = '';
  show('connecting', 'wait');
  stream.retry(token);
});

function currentSlices() {
  const lay = renderer.layout;
  return [lay.nx, lay.ny, lay.nz][majorAxis(camera().forward)];
}

// -- drawing --------------------------------------------------------------------
let fpsCount = 0;
let fpsStart = performance.now();
let passesStart = 0;

function draw(now) {
  requestAnimationFrame(draw);
  if (!renderer) return;
  const t0 = performance.now();
  const lightPasses = renderer.stats.lightPasses;
  const lit = state.settings.mode !== 'unlit';
  // only what a matching hash brought is shown; lit, a new tick waits for the gate (the newest wins)
  // unless a light pass runs anyway (new settings)
  const newTick = !!pending && !state.hold && (!lit || !renderer.litValid || gate.open(t0));
  if (newTick) {
    if (pending.all) renderer.uploadAtlas(pending.all);
    for (const [z, tile] of pending.tiles) renderer.uploadTile(z, tile);
    state.shownTick = pending.tick;
    state.shownHash = pending.hash;
    pending = null;
  }
  if (state.shownTick === null) return;
  if (renderer.skip !== state.skip) { renderer.skip = state.skip; renderer.litValid = false; }
  if (!orbit) startOrbit([renderer.layout.nx, renderer.layout.ny, renderer.layout.nz]);
  const w = Math.max(1, Math.round(canvas.clientWidth * devicePixelRatio));
  const h = Math.max(1, Math.round(canvas.clientHeight * devicePixelRatio));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  renderer.frame(camera(), w, h, state.slices ?? currentSlices(), state.settings, background);
  const relit = renderer.stats.lightPasses > lightPasses;
  if (relit && newTick) gate.ran(t0, performance.now());
  if (relit) state.litTick = state.shownTick;
  if (state.profile) {
    state.profile.push({ ...renderer.takeSplit(), frame: performance.now() - t0, lit: relit });
    if (state.profile.length > 200) state.profile.shift();
  }
  state.frames++;
  state.stats = { ...renderer.stats, formats: renderer.formats };
  fpsCount++;
  if (now - fpsStart >= 500) {
    state.fps = (fpsCount * 1000) / (now - fpsStart);
    state.relight = { ratio: gate.ratio, passes: gate.passes, deferred: gate.deferred, lastMs: gate.lastCostMs,
      perS: ((renderer.stats.lightPasses - passesStart) * 1000) / (now - fpsStart) };
    passesStart = renderer.stats.lightPasses;
    fpsCount = 0;
    fpsStart = now;
    updateHud(now);
  }
}

function mean(a) { return a.length ? a.reduce((x, y) => x + y, 0) / a.length : NaN; }

function updateHud(now) {
  while (traffic.length && traffic[0][0] < now - 2000) traffic.shift();
  const span = traffic.length > 1 ? (traffic[traffic.length - 1][0] - traffic[0][0]) / 1000 : 0;
  const wire = traffic.reduce((s, t) => s + t[1], 0);
  const raw = traffic.reduce((s, t) => s + t[2], 0);
  state.bytesPerS = span > 0 ? wire / span : 0;
  state.ratio = wire ? raw / wire : 0;
  const s = state.settings;
  const hash = state.hashOk === null ? 'waiting' : state.hashOk ? 'ok' : 'MISMATCH (keyframe asked)';
  const cls = state.hashOk === false ? ' class="bad"' : '';
  const lines = [
    `tick ${state.tick}   epoch ${state.epoch}   ${state.codec === CODECS.cells ? 'cell' : 'atlas'} codec`,
    `${(state.bytesPerS / 1024).toFixed(1)} KiB/s   compression ${state.ratio.toFixed(1)}x`,
    `hash <span${cls}>${hash}</span>   mismatches ${state.mismatches}`,
    `${state.fps.toFixed(1)} fps   relit ${state.relight.perS.toFixed(1)}/s (${gate.describe()})   decode ${mean(state.decodeMs.delta).toFixed(2)} ms/delta, ${mean(state.decodeMs.keyframe).toFixed(2)} ms/keyframe (${state.decoder})`,
    `${s.mode} / ${s.normalisation}   ${state.slices ?? currentSlices()} slices`,
    ...(state.recording ? [`recording ${escape(state.recording)}`] : []),
    ...(state.error ? [`<span class="bad">${escape(state.error)}</span>`] : []),
  ];
  hud.innerHTML = lines.join('\n');
}

show('connecting', 'wait');
await ready();
stream.start();
requestAnimationFrame(draw);

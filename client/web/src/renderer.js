// The WebGL2 renderer: the light model of client/renderer.py, by render-to-texture.
//
// * Density atlas: one float texture, tiles uploaded as deltas change them.
// * Light pass (Algorithm 1): the light buffer (transmittance, filled with 1) and, per
//   slice from the light on, the gather (src/glsl/light_gather_rtt.glsl: one point per
//   voxel onto its texel of the lit atlas), then DrawSlice (kernels/glsl/light_draw_slice.glsl,
//   the moderngl renderer's own shader) blending ZERO, ONE_MINUS_SRC_ALPHA into the buffer.
// * View pass (kernels/glsl/view_pass.glsl, again the same shader): the object-aligned stack most
//   aligned with the view, back to front, opacity corrected for the spacing, clipped at the
//   near plane by the projection; then the image over the sky colour, sRGB (present.glsl).
// * Skipping what is empty (src/skip.js, as client/renderer.py skip_empty): per-brick occupancy
//   kept for the uploaded tiles; both passes leave out what contributes exactly nothing.
import flat3d from '../../../kernels/glsl/flat3d.glsl';
import viewPass from '../../../kernels/glsl/view_pass.glsl';
import drawSlice from '../../../kernels/glsl/light_draw_slice.glsl';
import gatherRtt from './glsl/light_gather_rtt.glsl';
import present from './glsl/present.glsl';
import { lightGeometry, majorAxis, scaleFactor } from './camera.js';
import { Occupancy, lightPlan, viewQuads } from './skip.js';

const FILES = { 'flat3d.glsl': flat3d, 'view_pass.glsl': viewPass, 'light_draw_slice.glsl': drawSlice,
  'light_gather_rtt.glsl': gatherRtt, 'present.glsl': present };
const HEADER = '#version 300 es\nprecision highp float;\nprecision highp int;\nprecision highp sampler2D;\n';

/** GLSL ES for one stage of a file, with `#include` resolved as client/shaders.py does. */
export function shaderSource(name, stage, defines = {}) {
  const expand = (text, seen) => text.replace(/^\s*#include\s+"([^"]+)"\s*$/gm, (_, inc) => {
    if (seen.includes(inc)) throw new Error(`recursive #include of ${inc}`);
    if (!(inc in FILES)) throw new Error(`unknown #include ${inc}`);
    return expand(FILES[inc], [...seen, inc]);
  });
  const defs = Object.entries(defines).sort().map(([k, v]) => `#define ${k} ${v}\n`).join('');
  return `${HEADER}#define ${stage}_SHADER\n${defs}${expand(FILES[name], [name])}`;
}

export class RendererError extends Error {}

function compile(gl, name, defines = {}) {
  const prog = gl.createProgram();
  for (const [stage, type] of [['VERTEX', gl.VERTEX_SHADER], ['FRAGMENT', gl.FRAGMENT_SHADER]]) {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, shaderSource(name, stage, defines));
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new RendererError(`${name} ${stage}: ${gl.getShaderInfoLog(sh)}`);
    gl.attachShader(prog, sh);
  }
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new RendererError(`${name}: ${gl.getProgramInfoLog(prog)}`);
  // uniforms by name and type, set only when the compiled program kept them
  const uniforms = {};
  for (let i = 0; i < gl.getProgramParameter(prog, gl.ACTIVE_UNIFORMS); i++) {
    const info = gl.getActiveUniform(prog, i);
    uniforms[info.name] = { loc: gl.getUniformLocation(prog, info.name), type: info.type };
  }
  return { prog, uniforms };
}

function set(gl, program, name, value) {
  const u = program.uniforms[name];
  if (!u) return;
  const v = typeof value === 'boolean' ? (value ? 1 : 0) : value;
  switch (u.type) {
    case gl.FLOAT: gl.uniform1f(u.loc, v); break;
    case gl.FLOAT_VEC2: gl.uniform2fv(u.loc, v); break;
    case gl.FLOAT_VEC3: gl.uniform3fv(u.loc, v); break;
    case gl.FLOAT_MAT4: gl.uniformMatrix4fv(u.loc, false, v); break;
    case gl.INT: case gl.BOOL: case gl.SAMPLER_2D: gl.uniform1i(u.loc, v); break;
    case gl.INT_VEC2: gl.uniform2iv(u.loc, v); break;
    case gl.INT_VEC3: gl.uniform3iv(u.loc, v); break;
    default: throw new RendererError(`uniform ${name} of unhandled type 0x${u.type.toString(16)}`);
  }
}

const newSplit = () => ({ upload: 0, maxima: 0, plan: 0, light: 0, viewPlan: 0, view: 0 });

export class Renderer {
  /** `layout`: Welcome.scene.atlas. Throws RendererError without WebGL2 float render targets. */
  constructor(gl, layout) {
    this.gl = gl;
    this.layout = layout;
    if (!gl.getExtension('EXT_color_buffer_float')) throw new RendererError('this browser cannot render to float textures (EXT_color_buffer_float)');
    const floatLinear = !!gl.getExtension('OES_texture_float_linear');
    const floatBlend = !!gl.getExtension('EXT_float_blend');
    // float32 wherever the browser filters and blends it; float16 otherwise (DESIGN.md: it loses
    // attenuations below ~2.4e-4 per slice)
    this.formats = {
      density: floatLinear ? gl.R32F : gl.R16F,
      lit: floatLinear ? gl.RGBA32F : gl.RGBA16F,
      buffer: floatBlend ? gl.R32F : gl.R16F,
    };
    this.width = layout.cols * layout.nx;
    this.height = layout.rows * layout.ny;
    const max = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    if (this.width > max || this.height > max) throw new RendererError(`atlas ${this.width}x${this.height} is over this browser's texture limit ${max}`);
    this.density = this._texture(this.formats.density, gl.RED, this.width, this.height, gl.LINEAR);
    this.lit = this._texture(this.formats.lit, gl.RGBA, this.width, this.height, gl.LINEAR);
    this.litFbo = this._framebuffer(this.lit);
    this.litValid = false;
    this.gather = compile(gl, 'light_gather_rtt.glsl');
    this.drawSlice = compile(gl, 'light_draw_slice.glsl');
    this.views = {
      lit: compile(gl, 'view_pass.glsl'),
      unlit: compile(gl, 'view_pass.glsl', { UNLIT: 1 }),
      single: compile(gl, 'view_pass.glsl', { SINGLE_SCATTERING: 1 }),
    };
    this.present = compile(gl, 'present.glsl');
    const grid = [layout.nx, layout.ny, layout.nz];
    for (const p of [this.gather, this.drawSlice, ...Object.values(this.views)]) {
      gl.useProgram(p.prog);
      set(gl, p, 'u_grid', grid);
      set(gl, p, 'u_cols', layout.cols);
    }
    this.quad = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, this.quad);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, -1, 1, 1, -1, 1, 1]), gl.STATIC_DRAW);
    this.quadVaos = new Map();
    this.pointsVao = gl.createVertexArray();           // the gather's points need no attribute
    this.sliceVbo = gl.createBuffer();
    this.sliceVao = new Map();
    this.buffer = null;                                  // light buffer {size, tex, fbo}
    this.target = null;                                  // view target {w, h, tex, fbo}
    this.skip = true;                                    // skip what is empty (false: every slice whole)
    this.occupancy = new Occupancy(layout);
    this.plan = null;                                    // the light pass's skipping work {key, ...}
    this.views_ = null;                                  // the view pass's quads {key, rects}
    this.corners_ = null;                                // their corners in drawing order {key, order, out}
    this.sliceCorners = null;                            // the corners in sliceVbo now
    this.gatherVbo = gl.createBuffer();                  // the gather's quads when skipping
    this.gatherVao = this._vao(this.gatherVbo, this.gather, 'in_corner', 2);
    this.drawVbo = gl.createBuffer();                    // DrawSlice's quads when skipping
    this.drawVao = this._vao(this.drawVbo, this.drawSlice, 'in_corner', 2);
    gl.bindVertexArray(null);
    this.stats = { lightPasses: 0, lightSlices: 0, viewPasses: 0, uploads: 0, tileUploads: 0, gatherPoints: 0, gatherQuads: 0, viewQuads: 0, last: {} };
    this.profile = false;                                // true: wait for the GPU after each part (page #profile=1)
    this.ms = newSplit();                                // ms spent by part since the last takeSplit()
  }

  /** With `profile` on, wait until the GPU has done what was asked (a one-texel read of the lit atlas). */
  _sync(part, t0) {
    if (this.profile) {
      const gl = this.gl;
      const bound = gl.getParameter(gl.FRAMEBUFFER_BINDING);
      gl.bindFramebuffer(gl.FRAMEBUFFER, this.litFbo);
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.FLOAT, this._texel ??= new Float32Array(4));
      gl.bindFramebuffer(gl.FRAMEBUFFER, bound);
    }
    const t = performance.now();
    this.ms[part] += t - t0;
    return t;
  }

  /** The ms spent by part since the last call (upload, maxima, plan, light, viewPlan, view), then zeroed. */
  takeSplit() {
    const out = this.ms;
    this.ms = newSplit();
    return out;
  }

  _texture(internal, format, w, h, filter) {
    const gl = this.gl;
    const tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.texStorage2D(gl.TEXTURE_2D, 1, internal, w, h);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, filter);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, filter);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    return tex;
  }

  _framebuffer(tex) {
    const gl = this.gl;
    const fbo = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
    const status = gl.checkFramebufferStatus(gl.FRAMEBUFFER);
    if (status !== gl.FRAMEBUFFER_COMPLETE) throw new RendererError(`float render target incomplete (0x${status.toString(16)})`);
    return fbo;
  }

  /** A vertex array (left bound) feeding `program`'s `attribute` with `size` floats a vertex from `buffer`. */
  _vao(buffer, program, attribute, size) {
    const gl = this.gl;
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    const loc = gl.getAttribLocation(program.prog, attribute);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, size, gl.FLOAT, false, 0, 0);
    return vao;
  }

  /** `cache`'s vertex array for `program`, made by `_vao` on first use. */
  _cachedVao(cache, program, buffer, attribute, size) {
    if (!cache.has(program)) cache.set(program, this._vao(buffer, program, attribute, size));
    return cache.get(program);
  }

  _quadVao(program) {
    return this._cachedVao(this.quadVaos, program, this.quad, 'in_corner', 2);
  }

  // -- the atlas ------------------------------------------------------------
  /** Upload the whole replica (`density`: Float32Array of the atlas image, row 0 first). */
  uploadAtlas(density) {
    const gl = this.gl;
    let t = performance.now();
    gl.bindTexture(gl.TEXTURE_2D, this.density);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, this.width, this.height, gl.RED, gl.FLOAT, density);
    t = this._sync('upload', t);
    this.occupancy.setAtlas(density, this.width);
    this.ms.maxima += performance.now() - t;
    this.stats.uploads++;
    this.litValid = false;
  }

  /** Upload one slice's tile after a delta. */
  uploadTile(z, density) {
    const gl = this.gl;
    const { nx, ny, cols } = this.layout;
    let t = performance.now();
    gl.bindTexture(gl.TEXTURE_2D, this.density);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texSubImage2D(gl.TEXTURE_2D, 0, (z % cols) * nx, Math.floor(z / cols) * ny, nx, ny, gl.RED, gl.FLOAT, density);
    t = this._sync('upload', t);
    this.occupancy.setTile(z, density);
    this.ms.maxima += performance.now() - t;
    this.stats.tileUploads++;
    this.litValid = false;
  }

  // -- light pass: Algorithm 1 --------------------------------------------------
  _lightBuffer(size) {
    if (!this.buffer || this.buffer.size[0] !== size[0] || this.buffer.size[1] !== size[1]) {
      const gl = this.gl;
      if (this.buffer) { gl.deleteFramebuffer(this.buffer.fbo); gl.deleteTexture(this.buffer.tex); }
      const tex = this._texture(this.formats.buffer, gl.RED, size[0], size[1], gl.NEAREST);
      this.buffer = { size, tex, fbo: this._framebuffer(tex) };
    }
    return this.buffer;
  }

  /** Fill the lit atlas (rgb = light reaching each voxel, a = opacity per voxel length). */
  lightPass(s) {
    const gl = this.gl;
    const lay = this.layout;
    const n = [lay.nx, lay.ny, lay.nz];
    const g = lightGeometry(n, s.direction, s.lightScale);
    const buf = this._lightBuffer(g.size);
    const skip = this.skip;
    let plan = null;
    let t = performance.now();
    if (skip) {
      const key = JSON.stringify([this.occupancy.version, g]);
      if (!this.plan || this.plan.key !== key) {
        this.plan = { key, ...lightPlan(this.occupancy, g) };
        gl.bindBuffer(gl.ARRAY_BUFFER, this.gatherVbo);
        gl.bufferData(gl.ARRAY_BUFFER, this.plan.gather.length ? this.plan.gather : new Float32Array(2), gl.STATIC_DRAW);
        gl.bindBuffer(gl.ARRAY_BUFFER, this.drawVbo);
        gl.bufferData(gl.ARRAY_BUFFER, this.plan.quads.length ? this.plan.quads : new Float32Array(2), gl.STATIC_DRAW);
      }
      plan = this.plan;
      t = this._sync('plan', t);
      gl.bindFramebuffer(gl.FRAMEBUFFER, this.litFbo);   // what is not gathered stays (0, 0, 0, 0)
      gl.viewport(0, 0, this.width, this.height);
      gl.clearColor(0, 0, 0, 0);
      gl.clear(gl.COLOR_BUFFER_BIT);
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, buf.fbo);
    gl.viewport(0, 0, g.size[0], g.size[1]);
    gl.clearColor(1, 1, 1, 1);                           // CreateAndFillBuffer(b, c): transmittance 1
    gl.clear(gl.COLOR_BUFFER_BIT);
    const { gather, drawSlice } = this;
    const common = { u_axis: g.axis, u_others: g.others, u_shift: g.shift, u_lo: g.lo, u_scale: g.scale, u_extinction: s.extinction };
    for (const p of [gather, drawSlice]) {
      gl.useProgram(p.prog);
      for (const [k, v] of Object.entries(common)) set(gl, p, k, v);
    }
    gl.useProgram(gather.prog);
    set(gl, gather, 'u_atlas_size', [this.width, this.height]);
    set(gl, gather, 'u_buffer_size', g.size);
    set(gl, gather, 'u_radius', s.radius);
    set(gl, gather, 'u_factor', scaleFactor(s));
    set(gl, gather, 'u_color', s.color);
    set(gl, gather, 'u_shadows_only', s.mode === 'shadows');
    set(gl, gather, 'u_density', 0);
    set(gl, gather, 'u_light_buffer', 1);
    set(gl, gather, 'u_quads', !!plan);
    gl.useProgram(drawSlice.prog);
    set(gl, drawSlice, 'u_density', 0);
    set(gl, drawSlice, 'u_path', g.path);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.density);
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, buf.tex);
    const points = n[g.others[0]] * n[g.others[1]];
    const quad = this._quadVao(drawSlice);
    gl.blendFunc(gl.ZERO, gl.ONE_MINUS_SRC_ALPHA);
    let drawn = 0;
    const points0 = this.stats.gatherPoints, quads0 = this.stats.gatherQuads;
    for (let step = 0; step < g.count; step++) {
      const k = g.first + step * g.step;
      // lines 4-10: ProjectPixel, gather, SetPixelColor into the lit atlas (skipping: only where
      // the lit texel can reach an image; the transmittance it reads is the same)
      const [first, count] = plan ? [plan.gatherOffsets[k] * 6, (plan.gatherOffsets[k + 1] - plan.gatherOffsets[k]) * 6] : [0, points];
      if (count > 0) {
        gl.bindFramebuffer(gl.FRAMEBUFFER, this.litFbo);
        gl.viewport(0, 0, this.width, this.height);
        gl.useProgram(gather.prog);
        set(gl, gather, 'u_slice', k);
        set(gl, gather, 'u_step', step);
        if (plan) {
          gl.bindVertexArray(this.gatherVao);
          gl.drawArrays(gl.TRIANGLES, first, count);
          this.stats.gatherQuads += count / 6;
        } else {
          gl.bindVertexArray(this.pointsVao);
          gl.drawArrays(gl.POINTS, 0, points);
          this.stats.gatherPoints += points;
        }
      }
      // line 11: DrawSlice(b, s), attenuating the buffer by blending (skipping: over the texels
      // whose bilinear density can be > 0; an empty slice attenuates nothing)
      let quads = [0, 1];
      if (plan) {
        quads = [plan.quadOffsets[k], plan.quadOffsets[k + 1] - plan.quadOffsets[k]];
        if (!quads[1]) continue;
      }
      gl.bindFramebuffer(gl.FRAMEBUFFER, buf.fbo);
      gl.viewport(0, 0, g.size[0], g.size[1]);
      gl.useProgram(drawSlice.prog);
      set(gl, drawSlice, 'u_slice', k);
      set(gl, drawSlice, 'u_step', step);
      gl.bindVertexArray(plan ? this.drawVao : quad);
      gl.enable(gl.BLEND);
      gl.drawArrays(gl.TRIANGLES, quads[0] * 6, quads[1] * 6);
      gl.disable(gl.BLEND);
      drawn++;
    }
    gl.bindVertexArray(null);
    this._sync('light', t);
    this.stats.lightPasses++;
    this.stats.lightSlices += drawn;
    this.stats.last = { ...this.stats.last, gatherPoints: this.stats.gatherPoints - points0,
      gatherQuads: this.stats.gatherQuads - quads0, gatherVoxels: plan ? plan.voxels : points * g.count, lightSlices: drawn };
    this.litValid = true;
  }

  // -- view pass ----------------------------------------------------------------
  _target(w, h) {
    if (!this.target || this.target.w !== w || this.target.h !== h) {
      const gl = this.gl;
      if (this.target) { gl.deleteFramebuffer(this.target.fbo); gl.deleteTexture(this.target.tex); }
      const tex = this._texture(this.formats.lit, gl.RGBA, w, h, gl.NEAREST);
      this.target = { w, h, tex, fbo: this._framebuffer(tex) };
    }
    return this.target;
  }

  /** Slices of the stack most aligned with the view, back to front (client/renderer.py draw_view). */
  _sliceCorners(camera, slices) {
    const lay = this.layout;
    const n = [lay.nx, lay.ny, lay.nz];
    const m = majorAxis(camera.forward);
    const others = [0, 1, 2].filter((a) => a !== m);
    const planes = Array.from({ length: slices }, (_, i) => ((i + 0.5) * n[m]) / slices);
    const order = planes.map((p, i) => [-Math.abs(p - camera.eye[m]), i]).sort((a, b) => a[0] - b[0] || a[1] - b[1]).map((x) => x[1]);
    let rects;                                          // per plane: voxel rectangles lo1, hi1, lo2, hi2
    const key = this.skip ? `${this.occupancy.version}/${m}/${slices}` : `whole/${m}/${slices}`;
    const last = this.corners_;                         // the same quads in the same order: the same corners
    if (last && last.key === key && last.order.length === order.length && last.order.every((x, i) => x === order[i])) return last.out;
    if (this.skip) {
      if (!this.views_ || this.views_.key !== key) this.views_ = { key, rects: viewQuads(this.occupancy, m, planes) };
      rects = this.views_.rects;
    } else {
      const all = Float32Array.of(0, n[others[0]], 0, n[others[1]]);
      rects = planes.map(() => all);
    }
    const quads = order.reduce((q, idx) => q + rects[idx].length / 4, 0);
    const corners = new Float32Array(quads * 18);
    const square = [[0, 0], [1, 0], [0, 1], [0, 1], [1, 0], [1, 1]];
    let s = 0;
    for (const idx of order) {
      const r = rects[idx];
      for (let q = 0; q < r.length; q += 4, s++) {
        square.forEach(([c1, c2], v) => {
          const o = s * 18 + v * 3;
          corners[o + m] = planes[idx];
          corners[o + others[0]] = r[q + c1];
          corners[o + others[1]] = r[q + 2 + c2];
        });
      }
    }
    const out = { corners, quads, m, spacing: n[m] / slices };
    this.corners_ = { key, order, out };
    return out;
  }

  /** Draw one frame onto the canvas: light pass when needed, view pass, sky colour, sRGB. */
  frame(camera, width, height, slices, s, background) {
    const gl = this.gl;
    if (s.mode !== 'unlit' && !this.litValid) this.lightPass(s);
    const target = this._target(width, height);
    gl.bindFramebuffer(gl.FRAMEBUFFER, target.fbo);
    gl.viewport(0, 0, width, height);
    gl.clearColor(0, 0, 0, 0);
    gl.clear(gl.COLOR_BUFFER_BIT);
    let t = performance.now();
    const { corners, quads, m, spacing } = this._sliceCorners(camera, slices);
    t = this._sync('viewPlan', t);
    const prog = this.views[s.mode === 'unlit' ? 'unlit' : s.mode === 'single' ? 'single' : 'lit'];
    gl.useProgram(prog.prog);
    gl.bindVertexArray(this._cachedVao(this.sliceVao, prog, this.sliceVbo, 'in_position', 3));
    gl.bindBuffer(gl.ARRAY_BUFFER, this.sliceVbo);
    if (this.sliceCorners !== corners) {                // uploaded once for as long as they hold
      gl.bufferData(gl.ARRAY_BUFFER, corners, gl.STATIC_DRAW);
      this.sliceCorners = corners;
    }
    set(gl, prog, 'u_view_projection', camera.viewProjection(width, height));
    set(gl, prog, 'u_eye', camera.eye);
    set(gl, prog, 'u_axis', m);
    set(gl, prog, 'u_spacing', spacing);
    set(gl, prog, 'u_light_dir', s.direction);
    set(gl, prog, 'u_extinction', s.extinction);
    set(gl, prog, 'u_volume', 0);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, s.mode === 'unlit' ? this.density : this.lit);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
    if (quads) gl.drawArrays(gl.TRIANGLES, 0, quads * 6);
    gl.disable(gl.BLEND);
    this.stats.viewPasses++;
    this.stats.viewQuads += quads;
    this.stats.last = { ...this.stats.last, viewQuads: quads };
    // the image over the sky, onto the canvas
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.viewport(0, 0, width, height);
    gl.useProgram(this.present.prog);
    set(gl, this.present, 'u_image', 0);
    set(gl, this.present, 'u_background', background);
    gl.bindTexture(gl.TEXTURE_2D, target.tex);
    gl.bindVertexArray(this._quadVao(this.present));
    gl.drawArrays(gl.TRIANGLES, 0, 6);
    gl.bindVertexArray(null);
    this._sync('view', t);
  }
}

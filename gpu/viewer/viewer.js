// btfbench browser viewer (btfbench.gpu.webgl): fitted BTF models rendered with WebGL2 through the GLSL ES 3.00
// variant of the shared shading program (gpu/shaders/btf.frag.glsl + the model's hook), derived when the page
// was built.  Up to four fits side by side with one synchronised camera, a heat map of the sRGB difference
// against one of them, an fps readout.  No third-party code.
//
// Data: window.BTFBENCH_MANIFEST (data/manifest.js) and binary blobs (little-endian float32 / float16 / uint32,
// C order), embedded as base64 in window.BTFBENCH_BLOBS (a page opened from disk) or fetched from data/NAME.bin.
// Frames as in btfbench.gpu.scene: world z up, directions (theta, phi) in degrees, theta from +z, phi from +x;
// the camera looks at the origin from distance d (plane: rectified orthographic, view direction only).
//
// Test and screenshot hook: window.btfViewer.frame(state) renders one frame and resolves to its PNG data URL;
// window.btfViewer.ready resolves when the page is ready and rejects with {kind, message} when it cannot be.
'use strict';

(function () {
  const M = window.BTFBENCH_MANIFEST;
  const BLOBS = window.BTFBENCH_BLOBS || {};
  const api = {};
  window.btfViewer = api;

  class ViewerError extends Error {
    // kind: 'webgl' (no WebGL2), 'limit' (beyond this browser's limits), 'data' (page data missing or damaged),
    // 'shader' (compile/link failure: a bug), 'state' (a bad frame description)
    constructor(kind, message) { super(message); this.kind = kind; }
  }

  const $ = (id) => document.getElementById(id);
  const clamp = (x, lo, hi) => Math.min(hi, Math.max(lo, x));
  const wrap360 = (x) => ((x % 360) + 360) % 360;

  // ---------------------------------------------------------------------------------------------------------
  // camera and lights: the JavaScript form of btfbench.gpu.scene (Camera.view_projection, Light.packed)
  function sphToVec(theta, phi) {
    const t = theta * Math.PI / 180, p = phi * Math.PI / 180, s = Math.sin(t);
    return [s * Math.cos(p), s * Math.sin(p), Math.cos(t)];
  }
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const scale3 = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
  const normalize = (a) => scale3(a, 1 / Math.hypot(a[0], a[1], a[2]));

  function matmul(a, b) {            // row-major 4x4
    const out = [];
    for (let i = 0; i < 4; i++) {
      out.push([0, 0, 0, 0]);
      for (let j = 0; j < 4; j++) for (let k = 0; k < 4; k++) out[i][j] += a[i][k] * b[k][j];
    }
    return out;
  }

  function viewProjection(state, aspect) {
    if (state.scene === 'plane') {   // renderer.plane_view_projection: the unit square fills clip space
      return [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]];
    }
    const dir = sphToVec(state.view[0], state.view[1]);
    const eye = scale3(dir, state.distance);
    const fwd = scale3(dir, -1);
    const ref = Math.abs(fwd[2]) < 0.999 ? [0, 0, 1] : [0, 1, 0];
    const right = normalize(cross(fwd, ref));
    const up = cross(right, fwd);
    const back = scale3(fwd, -1);
    const view = [[...right, -dot(right, eye)], [...up, -dot(up, eye)], [...back, -dot(back, eye)], [0, 0, 0, 1]];
    const near = 0.05, far = 100.0, fov = 36.0;
    const f = 1 / Math.tan(fov * Math.PI / 360);
    const proj = [[f / aspect, 0, 0, 0], [0, f, 0, 0],
                  [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]];
    return matmul(proj, view);
  }

  function columnMajor(m) {
    const out = new Float32Array(16);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) out[4 * c + r] = m[r][c];
    return out;
  }

  function packedLights(state) {     // Light.directional / parse_lights(point=True): (xyzw, rgb)
    const n = state.lights.length, pos = new Float32Array(4 * n), rgb = new Float32Array(3 * n);
    state.lights.forEach(([t, p], i) => {
      const d = sphToVec(t, p);
      if (state.point) { pos.set([3 * d[0], 3 * d[1], 3 * d[2], 1], 4 * i); rgb.set([9, 9, 9], 3 * i); }
      else { pos.set([d[0], d[1], d[2], 0], 4 * i); rgb.set([1, 1, 1], 3 * i); }
    });
    return { pos, rgb };
  }

  // ---------------------------------------------------------------------------------------------------------
  // state: ViewState of btfbench.gpu.webgl, also the URL hash (#scene=sphere&view=45,0&lights=30,60;...)
  const TARGETS = ['auto', 'float32', 'float16', 'rgba8'];

  function checkState(s, nFits) {
    const bad = (msg) => { throw new ViewerError('state', msg); };
    const num = (x, what) => { const v = Number(x); if (!Number.isFinite(v)) bad(`${what} ${x} is not a number`); return v; };
    const out = Object.assign({}, s);
    if (!['plane', 'sphere', 'torus'].includes(out.scene)) bad(`unknown scene ${out.scene}`);
    out.view = [clamp(num(out.view[0], 'view theta'), 0, 89.99), wrap360(num(out.view[1], 'view phi'))];
    if (!Array.isArray(out.lights) || out.lights.length < 1 || out.lights.length > M.max_lights) {
      bad(`need 1..${M.max_lights} lights`);
    }
    out.lights = out.lights.map(([t, p]) => [clamp(num(t, 'light theta'), 0, 90), wrap360(num(p, 'light phi'))]);
    out.size = Math.round(num(out.size, 'size'));
    if (out.size < 1) bad(`size ${out.size} < 1`);
    out.panels = out.panels.map((p) => Math.round(num(p, 'panel')));
    if (out.panels.length < 1 || out.panels.length > M.max_panels) bad(`1..${M.max_panels} panels`);
    if (out.panels.some((p) => p < 0 || p >= nFits)) bad(`panel fit index outside 0..${nFits - 1}`);
    if (out.diff !== null && out.diff !== undefined) {
      out.diff = Math.round(num(out.diff, 'diff'));
      if (out.diff < 0 || out.diff >= nFits) bad(`difference reference outside 0..${nFits - 1}`);
    } else out.diff = null;
    out.exposure = num(out.exposure, 'exposure');
    out.heat_range = num(out.heat_range, 'heat range');
    out.tiling = num(out.tiling, 'tiling');
    out.distance = clamp(num(out.distance, 'distance'), 1.2, 50);
    if (!TARGETS.includes(out.target)) bad(`render target ${out.target} is not one of ${TARGETS}`);
    out.scale = num(out.scale, 'scale');
    if (![1, 0.5, 0.25].includes(out.scale)) bad(`render scale ${out.scale} is not 1, 0.5 or 0.25`);
    out.point = !!out.point;
    out.animate = !!out.animate;
    return out;
  }

  function encodeHash(s) {
    const parts = [`scene=${s.scene}`, `view=${s.view.map((x) => +x.toFixed(2)).join(',')}`,
      `lights=${s.lights.map((l) => l.map((x) => +x.toFixed(2)).join(',')).join(';')}`, `size=${s.size}`,
      `panels=${s.panels.join(',')}`, `exposure=${+s.exposure.toFixed(4)}`, `distance=${+s.distance.toFixed(3)}`];
    if (s.diff !== null) parts.push(`diff=${s.diff}`, `heat=${s.heat_range}`);
    if (s.point) parts.push('point=1');
    if (s.tiling !== 1) parts.push(`tiling=${s.tiling}`);
    if (s.scale !== 1) parts.push(`scale=${s.scale}`);
    if (s.target !== 'auto') parts.push(`target=${s.target}`);
    if (s.animate) parts.push('animate=1');
    return parts.join('&');
  }

  function decodeHash(hash) {
    const out = {};
    for (const part of hash.replace(/^#/, '').split('&')) {
      if (!part) continue;
      const [k, raw] = part.split('=');
      const v = decodeURIComponent(raw || '');
      const pair = (t) => t.split(',').map(Number);
      if (k === 'scene' || k === 'target') out[k] = v;
      else if (k === 'view') out.view = pair(v);
      else if (k === 'lights') out.lights = v.split(';').map(pair);
      else if (k === 'panels') out.panels = pair(v);
      else if (k === 'diff') out.diff = v === '' || v === 'none' ? null : Number(v);
      else if (k === 'heat') out.heat_range = Number(v);
      else if (k === 'point' || k === 'animate') out[k] = v === '1';
      else if (['size', 'exposure', 'distance', 'tiling', 'scale'].includes(k)) out[k] = Number(v);
    }
    return out;
  }

  // ---------------------------------------------------------------------------------------------------------
  // data
  function decodeBase64(text) {
    const bin = atob(text);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return bytes.buffer;
  }

  const TYPED = { f32: Float32Array, f16: Uint16Array, u32: Uint32Array, u8: Uint8Array };
  const blobCache = new Map();

  async function blob(name) {
    if (blobCache.has(name)) return blobCache.get(name);
    const spec = M.blobs[name];
    if (!spec) throw new ViewerError('data', `the manifest names no blob ${name}`);
    let buffer;
    if (name in BLOBS) {
      buffer = decodeBase64(BLOBS[name]);
      delete BLOBS[name];
    } else if (M.embedded) {
      throw new ViewerError('data', `${spec.file.replace(/\.bin$/, '.js')} did not load (a file of the page is missing)`);
    } else {
      let resp;
      try { resp = await fetch(spec.file); } catch (e) {
        throw new ViewerError('data', `cannot fetch ${spec.file} (${e.message}); a page opened from disk needs ` +
                                      'the embedded data of btfbench view --out');
      }
      if (!resp.ok) throw new ViewerError('data', `${spec.file}: HTTP ${resp.status}`);
      buffer = await resp.arrayBuffer();
    }
    if (buffer.byteLength !== spec.bytes) {
      throw new ViewerError('data', `${spec.file}: ${buffer.byteLength} bytes, the manifest says ${spec.bytes}`);
    }
    const array = new TYPED[spec.dtype](buffer);
    blobCache.set(name, array);
    return array;
  }

  // ---------------------------------------------------------------------------------------------------------
  // WebGL
  let gl = null, canvas = null, caps = null, displayProgram = null, emptyVao = null;
  const meshes = {};
  const fits = [];                 // {entry, textures: {name: {target, tex}}, programs: Map(nLights -> program)}
  const frameTargets = new Map();  // fit index -> {format, w, h, tex, fbo, depth}
  let targetFormat = null;         // the format in use: 'float32' | 'float16' | 'rgba8'
  let state = null;

  function limit(value, max, what) {
    if (value > max) throw new ViewerError('limit', `${what} ${value} exceeds this browser's limit ${max}`);
  }

  function makeTexture(spec, data, mapIndex) {
    const f16 = spec.dtype === 'f16', u8 = spec.dtype === 'u8';   // u8: UNORM, read as code / 255
    const type = f16 ? gl.HALF_FLOAT : u8 ? gl.UNSIGNED_BYTE : gl.FLOAT;
    const formats = [null, gl.RED, gl.RG, gl.RGB, gl.RGBA];
    const internals = f16 ? [null, gl.R16F, gl.RG16F, gl.RGB16F, gl.RGBA16F]
      : u8 ? [null, gl.R8, gl.RG8, gl.RGB8, gl.RGBA8] : [null, gl.R32F, gl.RG32F, gl.RGB32F, gl.RGBA32F];
    const tex = gl.createTexture();
    let target;
    if (spec.kind === 'array') {     // [layers, h, w, C]
      const [layers, h, w, c] = spec.shape;
      limit(Math.max(w, h), caps.maxTexture, 'texture side');
      limit(layers, caps.maxLayers, 'texture array layers');
      target = gl.TEXTURE_2D_ARRAY;
      gl.bindTexture(target, tex);
      gl.texImage3D(target, 0, internals[c], w, h, layers, 0, formats[c], type, data);
    } else if (spec.kind === '2d') { // [rows, L, C]
      const [h, w, c] = spec.shape;
      limit(Math.max(w, h), caps.maxTexture, 'texture side');
      target = gl.TEXTURE_2D;
      gl.bindTexture(target, tex);
      gl.texImage2D(target, 0, internals[c], w, h, 0, formats[c], type, data);
    } else if (spec.kind === 'cube') { // [2, 6, R, R, 4] float32, map 0 or 1
      const r = spec.shape[2], face = r * r * 4;
      limit(r, caps.maxCube, 'cube map side');
      target = gl.TEXTURE_CUBE_MAP;
      gl.bindTexture(target, tex);
      for (let f = 0; f < 6; f++) {
        const off = (mapIndex * 6 + f) * face;
        gl.texImage2D(gl.TEXTURE_CUBE_MAP_POSITIVE_X + f, 0, gl.RGBA32F, r, r, 0, gl.RGBA, gl.FLOAT,
                      data.subarray(off, off + face));
      }
    } else throw new ViewerError('data', `unknown texture kind ${spec.kind}`);
    // NEAREST everywhere, as on the desktop: ids and texel parameters must not be blended
    gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    for (const p of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T]) gl.texParameteri(target, p, gl.CLAMP_TO_EDGE);
    const err = gl.getError();
    if (err !== gl.NO_ERROR) throw new ViewerError('limit', `texture upload failed (WebGL error 0x${err.toString(16)}; out of memory?)`);
    return { target, tex };
  }

  function compile(type, source, label) {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, source);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) {
      throw new ViewerError('shader', `${label}: ${gl.getShaderInfoLog(sh)}`);
    }
    return sh;
  }

  function link(vertex, fragment, label) {
    const p = gl.createProgram();
    gl.attachShader(p, compile(gl.VERTEX_SHADER, vertex, `${label} (vertex)`));
    gl.attachShader(p, compile(gl.FRAGMENT_SHADER, fragment, `${label} (fragment)`));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new ViewerError('shader', `${label}: ${gl.getProgramInfoLog(p)}`);
    return p;
  }

  function withDefine(source, name, value) {   // after the #version line, as btfbench.gpu.program does
    const nl = source.indexOf('\n');
    return `${source.slice(0, nl + 1)}#define ${name} ${value}\n${source.slice(nl + 1)}`;
  }

  function shadingProgram(fit, nLights) {
    if (fit.programs.has(nLights)) return fit.programs.get(nLights);
    const e = fit.entry;
    const program = link(e.vertex, withDefine(e.fragment, 'N_LIGHTS', nLights), `shader of ${e.label}`);
    const uniforms = {}, samplers = [];
    const n = gl.getProgramParameter(program, gl.ACTIVE_UNIFORMS);
    const samplerTypes = [gl.SAMPLER_2D, gl.SAMPLER_2D_ARRAY, gl.SAMPLER_CUBE, gl.INT_SAMPLER_2D];
    for (let i = 0; i < n; i++) {
      const info = gl.getActiveUniform(program, i);
      const name = info.name.replace(/\[0\]$/, '');
      uniforms[name] = { loc: gl.getUniformLocation(program, info.name), size: info.size };
      if (samplerTypes.includes(info.type)) samplers.push(name);
    }
    gl.useProgram(program);
    const units = [];
    samplers.forEach((name, unit) => {
      if (!(name in fit.textures)) {
        throw new ViewerError('shader', `${e.label}: the shader reads ${name}, the page has no texture for it`);
      }
      gl.uniform1i(uniforms[name].loc, unit);
      units.push([unit, fit.textures[name]]);
    });
    if (uniforms.u_texels) gl.uniform2i(uniforms.u_texels.loc, e.texels[1], e.texels[0]);
    const prog = { program, uniforms, units };
    fit.programs.set(nLights, prog);
    return prog;
  }

  function makeMesh(spec, vertices, indices) {
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const vbo = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, vbo);
    gl.bufferData(gl.ARRAY_BUFFER, vertices, gl.STATIC_DRAW);
    // btf.vert.glsl: layout(location = 0..3) position, normal, tangent, uv; rows of 11 floats (Mesh.interleaved)
    [[0, 3, 0], [1, 3, 3], [2, 3, 6], [3, 2, 9]].forEach(([loc, n, off]) => {
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, n, gl.FLOAT, false, 44, off * 4);
    });
    const ibo = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ibo);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, indices, gl.STATIC_DRAW);
    gl.bindVertexArray(null);
    return { vao, count: spec.count };
  }

  // Render targets: linear radiance in RGBA32F (EXT_color_buffer_float) or RGBA16F (EXT_color_buffer_float or
  // EXT_color_buffer_half_float); without either, RGBA8 holding exposure-scaled sRGB (epilogue.frag.glsl).
  const FORMATS = {
    float32: () => caps.colorFloat && [gl.RGBA32F, gl.RGBA, gl.FLOAT],
    float16: () => (caps.colorFloat || caps.colorHalf) && [gl.RGBA16F, gl.RGBA, gl.HALF_FLOAT],
    rgba8: () => [gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE],
  };

  function createTarget(format, w, h) {
    const f = FORMATS[format]();
    if (!f) return null;
    const tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.texImage2D(gl.TEXTURE_2D, 0, f[0], w, h, 0, f[1], f[2], null);
    const linear = state.scale !== 1 && (format !== 'float32' || caps.floatLinear);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, linear ? gl.LINEAR : gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, linear ? gl.LINEAR : gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    const depth = gl.createRenderbuffer();
    gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
    gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, w, h);
    const fbo = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
    gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
    const complete = gl.checkFramebufferStatus(gl.FRAMEBUFFER) === gl.FRAMEBUFFER_COMPLETE;
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    if (!complete) {
      gl.deleteFramebuffer(fbo); gl.deleteTexture(tex); gl.deleteRenderbuffer(depth);
      return null;
    }
    return { format, w, h, tex, fbo, depth, linear };
  }

  function releaseTarget(t) {
    gl.deleteFramebuffer(t.fbo); gl.deleteTexture(t.tex); gl.deleteRenderbuffer(t.depth);
  }

  function chooseFormat(wanted) {
    const order = wanted === 'auto' ? ['float32', 'float16', 'rgba8'] : [wanted];
    for (const format of order) {
      const t = createTarget(format, 4, 4);
      if (t) { releaseTarget(t); return format; }
    }
    throw new ViewerError('limit', `this browser cannot render into ${wanted} (EXT_color_buffer_float: ` +
                                   `${caps.colorFloat}, EXT_color_buffer_half_float: ${caps.colorHalf})`);
  }

  function targetFor(fitIndex, w, h) {
    let t = frameTargets.get(fitIndex);
    // linear up-scaling of a reduced render: float32 targets only with OES_texture_float_linear
    const linear = state.scale !== 1 && (targetFormat !== 'float32' || caps.floatLinear);
    if (t && (t.format !== targetFormat || t.w !== w || t.h !== h || t.linear !== linear)) {
      releaseTarget(t);
      t = null;
    }
    if (!t) {
      t = createTarget(targetFormat, w, h);
      if (!t) throw new ViewerError('limit', `cannot create a ${w}x${h} ${targetFormat} render target`);
      frameTargets.set(fitIndex, t);
    }
    return t;
  }

  function shade(fitIndex, target) {
    const fit = fits[fitIndex];
    const prog = shadingProgram(fit, state.lights.length);
    const u = prog.uniforms;
    gl.useProgram(prog.program);
    gl.bindFramebuffer(gl.FRAMEBUFFER, target.fbo);
    gl.viewport(0, 0, target.w, target.h);
    gl.clearColor(0, 0, 0, 0);
    gl.clearDepth(1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.depthFunc(gl.LESS);
    const vp = viewProjection(state, target.w / target.h);
    if (u.u_view_projection) gl.uniformMatrix4fv(u.u_view_projection.loc, false, columnMajor(vp));
    const dir = sphToVec(state.view[0], state.view[1]);
    if (u.u_orthographic) gl.uniform1i(u.u_orthographic.loc, state.scene === 'plane' ? 1 : 0);
    if (u.u_view_dir) gl.uniform3fv(u.u_view_dir.loc, dir);
    if (u.u_eye) gl.uniform3fv(u.u_eye.loc, scale3(dir, state.distance));
    if (u.u_tiling) gl.uniform2f(u.u_tiling.loc, state.tiling, state.tiling);
    if (u.u_encode_exposure) gl.uniform1f(u.u_encode_exposure.loc, targetFormat === 'rgba8' ? state.exposure : 0);
    const lights = packedLights(state);
    // the compiler may trim unused trailing array elements: write only the active ones
    if (u.u_light_pos) gl.uniform4fv(u.u_light_pos.loc, lights.pos.subarray(0, 4 * u.u_light_pos.size));
    if (u.u_light_rgb) gl.uniform3fv(u.u_light_rgb.loc, lights.rgb.subarray(0, 3 * u.u_light_rgb.size));
    for (const [unit, t] of prog.units) {
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(t.target, t.tex);
    }
    const mesh = meshes[state.scene];
    gl.bindVertexArray(mesh.vao);
    gl.drawElements(gl.TRIANGLES, mesh.count, gl.UNSIGNED_INT, 0);
    gl.bindVertexArray(null);
  }

  function composite(panel, image, reference) {
    const p = displayProgram;
    gl.useProgram(p.program);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.disable(gl.DEPTH_TEST);
    gl.viewport(panel * state.size, 0, state.size, state.size);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, image.tex);
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, (reference || image).tex);
    gl.uniform1i(p.u.u_image, 0);
    gl.uniform1i(p.u.u_reference, 1);
    gl.uniform1i(p.u.u_encoded, targetFormat === 'rgba8' ? 1 : 0);
    gl.uniform1i(p.u.u_heat, reference ? 1 : 0);
    gl.uniform1f(p.u.u_exposure, state.exposure);
    gl.uniform1f(p.u.u_heat_range, state.heat_range);
    gl.bindVertexArray(emptyVao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.bindVertexArray(null);
  }

  const timing = { frames: 0, since: performance.now(), fps: 0, ms: 0 };

  function draw() {
    const n = state.panels.length;
    if (canvas.width !== n * state.size || canvas.height !== state.size) {
      canvas.width = n * state.size;
      canvas.height = state.size;
    }
    if (gl.drawingBufferWidth !== canvas.width || gl.drawingBufferHeight !== canvas.height) {
      throw new ViewerError('limit', `a ${canvas.width}x${canvas.height} canvas exceeds this browser's limit ` +
                                     `(got ${gl.drawingBufferWidth}x${gl.drawingBufferHeight})`);
    }
    const t0 = performance.now();
    const w = Math.max(1, Math.round(state.size * state.scale));
    const needed = new Set(state.panels);
    if (state.diff !== null) needed.add(state.diff);
    const rendered = new Map();
    for (const fitIndex of needed) {
      const t = targetFor(fitIndex, w, w);
      shade(fitIndex, t);
      rendered.set(fitIndex, t);
    }
    for (const fitIndex of [...frameTargets.keys()]) {
      if (!needed.has(fitIndex)) { releaseTarget(frameTargets.get(fitIndex)); frameTargets.delete(fitIndex); }
    }
    state.panels.forEach((fitIndex, panel) => {
      const ref = state.diff !== null && fitIndex !== state.diff ? rendered.get(state.diff) : null;
      composite(panel, rendered.get(fitIndex), ref);
    });
    const px = new Uint8Array(4);   // a one-pixel read-back waits for the frame: ms/frame is draw + GPU time
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const err = gl.getError();
    if (err !== gl.NO_ERROR) throw new ViewerError('shader', `WebGL error 0x${err.toString(16)} while drawing`);
    const now = performance.now();
    timing.ms = now - t0;
    timing.frames += 1;
    if (now - timing.since >= 1000) {
      timing.fps = timing.frames * 1000 / (now - timing.since);
      timing.frames = 0;
      timing.since = now;
    }
  }

  // ---------------------------------------------------------------------------------------------------------
  // page
  let dirty = true, framesDrawn = 0;
  const frameWaiters = [];

  function showError(e) {
    const box = $('error');
    if (box) { box.hidden = false; box.textContent = `${e.kind || 'error'}: ${e.message}`; }
    if ($('fps')) $('fps').textContent = 'stopped';
  }

  function fitOptions(select, withNone) {
    select.innerHTML = '';
    if (withNone) select.add(new Option('off (images)', ''));
    M.fits.forEach((f, i) => select.add(new Option(`${i}: ${f.label}`, String(i))));
  }

  function syncUI() {
    $('scene').value = state.scene;
    $('panel-count').value = String(state.panels.length);
    const box = $('panel-fits');
    if (box.children.length !== state.panels.length) {
      box.innerHTML = '';
      state.panels.forEach((_, i) => {
        const label = document.createElement('label');
        label.textContent = `Panel ${i + 1} `;
        const sel = document.createElement('select');
        fitOptions(sel, false);
        sel.addEventListener('change', () => { state.panels[i] = Number(sel.value); changed(); });
        label.appendChild(sel);
        box.appendChild(label);
      });
    }
    [...box.querySelectorAll('select')].forEach((sel, i) => { sel.value = String(state.panels[i]); });
    const set = (id, value, text) => { $(id).value = value; $(`${id}-out`).textContent = text; };
    set('view-theta', state.view[0], `${state.view[0].toFixed(1)}°`);
    set('view-phi', state.view[1], `${state.view[1].toFixed(0)}°`);
    set('light-theta', state.lights[0][0], `${state.lights[0][0].toFixed(1)}°`);
    set('light-phi', state.lights[0][1], `${state.lights[0][1].toFixed(0)}°`);
    set('exposure', Math.log2(state.exposure), `×${state.exposure.toPrecision(3)}`);
    set('heat-range', Math.log2(state.heat_range), state.heat_range.toPrecision(2));
    $('diff').value = state.diff === null ? '' : String(state.diff);
    if (![...$('size').options].some((o) => o.value === String(state.size))) $('size').add(new Option(String(state.size)));
    $('size').value = String(state.size);
    $('scale').value = String(state.scale);
    $('animate').checked = state.animate;
    const labels = $('labels');
    labels.innerHTML = '';
    state.panels.forEach((fitIndex) => {
      const div = document.createElement('div');
      const heat = state.diff !== null && fitIndex !== state.diff;
      div.textContent = heat ? `|${M.fits[fitIndex].label} − ${M.fits[state.diff].label}|` : M.fits[fitIndex].label;
      labels.appendChild(div);
    });
  }

  function showStatus() {
    const yes = (flag) => (flag ? 'yes' : 'no');
    $('status').textContent = [caps.renderer, `render target ${targetFormat}`,
      `EXT_color_buffer_float ${yes(caps.colorFloat)}`, `OES_texture_float_linear ${yes(caps.floatLinear)}`,
      `${M.fits.length} fit(s), ${M.embedded ? 'embedded' : 'served'} data`].join(' · ');
  }

  function changed() {
    state = checkState(state, M.fits.length);
    dirty = true;
    if (!api.headless) {
      syncUI();
      history.replaceState(null, '', `#${encodeHash(state)}`);
    }
  }

  function bindUI() {
    const count = $('panel-count');
    for (let k = 1; k <= Math.min(M.max_panels, Math.max(M.fits.length, 2)); k++) count.add(new Option(String(k)));
    fitOptions($('diff'), true);
    $('scene').addEventListener('change', (e) => { state.scene = e.target.value; changed(); });
    count.addEventListener('change', (e) => {
      const k = Number(e.target.value);
      const panels = state.panels.slice(0, k);
      while (panels.length < k) panels.push(panels.length % M.fits.length);
      state.panels = panels;
      changed();
    });
    const slider = (id, apply) => $(id).addEventListener('input', (e) => { apply(Number(e.target.value)); changed(); });
    slider('view-theta', (v) => { state.view = [v, state.view[1]]; });
    slider('view-phi', (v) => { state.view = [state.view[0], v]; });
    slider('light-theta', (v) => { state.lights[0] = [v, state.lights[0][1]]; });
    slider('light-phi', (v) => { state.lights[0] = [state.lights[0][0], v]; });
    slider('exposure', (v) => { state.exposure = 2 ** v; });
    slider('heat-range', (v) => { state.heat_range = 2 ** v; });
    $('diff').addEventListener('change', (e) => { state.diff = e.target.value === '' ? null : Number(e.target.value); changed(); });
    $('size').addEventListener('change', (e) => { state.size = Number(e.target.value); changed(); });
    $('scale').addEventListener('change', (e) => { state.scale = Number(e.target.value); changed(); });
    $('animate').addEventListener('change', (e) => { state.animate = e.target.checked; changed(); });

    // drag: orbit the camera; shift-drag or right-drag: the light (light 0); wheel: camera distance
    let drag = null;
    canvas.addEventListener('contextmenu', (e) => e.preventDefault());
    canvas.addEventListener('pointerdown', (e) => {
      drag = { x: e.clientX, y: e.clientY, light: e.shiftKey || e.button === 2,
               view: state.view.slice(), light0: state.lights[0].slice() };
      canvas.setPointerCapture(e.pointerId);
      e.preventDefault();
    });
    canvas.addEventListener('pointermove', (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y, k = 0.4;   // degrees per CSS pixel
      if (drag.light) state.lights[0] = [clamp(drag.light0[0] + dy * k, 0, 90), wrap360(drag.light0[1] - dx * k)];
      else state.view = [clamp(drag.view[0] - dy * k, 0, 89.5), wrap360(drag.view[1] - dx * k)];
      changed();
    });
    const end = () => { drag = null; };
    canvas.addEventListener('pointerup', end);
    canvas.addEventListener('pointercancel', end);
    canvas.addEventListener('wheel', (e) => {
      e.preventDefault();
      state.distance = clamp(state.distance * Math.exp(e.deltaY * 0.001), 1.2, 50);
      changed();
    }, { passive: false });
  }

  function loop() {
    try {
      if (dirty || state.animate) {
        draw();
        dirty = false;
        framesDrawn += 1;
        if (!api.headless) {
          $('fps').textContent = state.animate
            ? `${timing.fps.toFixed(1)} fps · ${timing.ms.toFixed(1)} ms/frame`
            : `${timing.ms.toFixed(1)} ms/frame (tick “continuous rendering” for fps)`;
        }
        while (frameWaiters.length) frameWaiters.shift()();
      }
    } catch (e) {
      showError(e);
      api.error = { kind: e.kind || 'internal', message: e.message };
      while (frameWaiters.length) frameWaiters.shift()();
      return;
    }
    requestAnimationFrame(loop);
  }

  async function init() {
    if (!M || M.format !== 'btfbench-viewer') {
      throw new ViewerError('data', 'data/manifest.js did not load (a file of the page is missing)');
    }
    canvas = $('btf-canvas');
    gl = canvas.getContext('webgl2', { antialias: false, alpha: false, depth: false, stencil: false,
                                       premultipliedAlpha: false, preserveDrawingBuffer: true });
    if (!gl) throw new ViewerError('webgl', 'this browser offers no WebGL2 context (enable hardware acceleration, or use Chromium)');
    caps = {
      colorFloat: !!gl.getExtension('EXT_color_buffer_float'),
      colorHalf: !!gl.getExtension('EXT_color_buffer_half_float'),
      floatLinear: !!gl.getExtension('OES_texture_float_linear'),
      maxTexture: gl.getParameter(gl.MAX_TEXTURE_SIZE),
      maxLayers: gl.getParameter(gl.MAX_ARRAY_TEXTURE_LAYERS),
      maxCube: gl.getParameter(gl.MAX_CUBE_MAP_TEXTURE_SIZE),
    };
    const dbg = gl.getExtension('WEBGL_debug_renderer_info');
    caps.renderer = dbg ? gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    state = checkState(Object.assign({}, M.state, decodeHash(location.hash)), M.fits.length);
    for (const [scene, spec] of Object.entries(M.meshes)) {
      meshes[scene] = makeMesh(spec, await blob(spec.vertices), await blob(spec.indices));
    }
    const shared = new Map();     // one GPU texture per (blob, map): fits of one data set share the cube maps
    for (const entry of M.fits) {
      const textures = {};
      for (const [name, t] of Object.entries(entry.textures)) {
        const key = `${t.blob}/${t.map || 0}`;
        if (!shared.has(key)) {
          const spec = Object.assign({ kind: t.kind }, M.blobs[t.blob]);
          shared.set(key, makeTexture(spec, await blob(t.blob), t.map || 0));
        }
        textures[name] = shared.get(key);
      }
      fits.push({ entry, textures, programs: new Map() });
    }
    blobCache.clear();
    const d = M.display;
    const program = link(d.vertex, d.fragment, 'display shader');
    const u = {};
    for (const name of ['u_image', 'u_reference', 'u_encoded', 'u_heat', 'u_exposure', 'u_heat_range']) {
      u[name] = gl.getUniformLocation(program, name);
    }
    displayProgram = { program, u };
    emptyVao = gl.createVertexArray();
    targetFormat = chooseFormat(state.target);
    for (const fit of fits) shadingProgram(fit, state.lights.length);   // compile errors show up now
    api.info = Object.assign({ target: targetFormat }, caps);
    if (!api.headless) {
      showStatus();
      bindUI();
      syncUI();
      requestAnimationFrame(loop);
    }
  }

  // ---------------------------------------------------------------------------------------------------------
  // the API of tests and screenshots (btfbench.gpu.browser)
  api.headless = /(^|&)headless=1(&|$)/.test(location.hash.replace(/^#/, ''));
  api.error = null;
  api.ready = new Promise((resolve, reject) => {
    window.addEventListener('load', () => {
      init().then(resolve, (e) => {
        showError(e);
        api.error = { kind: e.kind || 'internal', message: e.message };
        reject(api.error);
      });
    });
  });
  api.ready.catch(() => {});          // reported through api.error and on the page
  api.getState = () => JSON.parse(JSON.stringify(state));
  api.setState = (partial) => {
    const next = checkState(Object.assign({}, state, partial), M.fits.length);
    if (next.target !== state.target) {
      targetFormat = chooseFormat(next.target);
      api.info.target = targetFormat;
      if (!api.headless) showStatus();
    }
    state = next;
    changed();
  };
  // Render one frame of `partial` (a ViewState, merged into the current state) now; its PNG data URL.
  api.frame = async (partial) => {
    await api.ready;
    api.setState(partial || {});
    draw();
    dirty = false;
    return canvas.toDataURL('image/png');
  };
  // The canvas as it is (after the page's own drawing: see nextFrame).
  api.snapshot = () => canvas.toDataURL('image/png');
  // Resolves when the canvas shows the current state (at once when nothing is waiting to be drawn).
  api.nextFrame = () => (dirty && !api.error ? new Promise((resolve) => { frameWaiters.push(resolve); }) : Promise.resolve());
  api.framesDrawn = () => framesDrawn;
  api.decodeHash = decodeHash;
  api.encodeHash = (s) => encodeHash(checkState(Object.assign({}, state, s), M.fits.length));
}());

// Wedgelight's web edition: a relightable virtual tablet in WebGL2.
//
// Reads tablet.json (written by `wedgelight publish`), draws each side from
// its two Deep Zoom pyramids (albedo, and normals packed 12 bits per
// component), and relights it per pixel with the kiosk's model
// (processing::relight, app/src/relight.wgsl): up to four lights with colour
// and intensity; dry, wet, shaded, exaggerated, curvature, specular
// enhancement, normals. The view lives in the URL fragment, so a view can be
// cited. Plain JavaScript, no build step, no third-party code.
'use strict';

(() => {
  const MAX_LIGHTS = 4;
  const CACHE_TILES = 400;
  const FLAG = { UNIFORM: 1, SPECULAR: 2, CURVATURE: 4, NORMALS: 8, ENHANCEMENT: 16, SHADING: 32 };
  const $ = (id) => document.getElementById(id);

  const state = {
    side: 0,
    all: false,
    view: null, // { cx, cy, zoom }: centre in full-resolution pixels, CSS px per pixel
    lights: [],
    ambient: [0, 0, 0],
    style: 'dry',
    ui: true,
    selected: 0,
    showAnnotations: true,
    annotation: -1,
  };
  let site = null;
  let gl = null;
  let program = null;
  let uniforms = {};
  let annotations = []; // { side, text, region: { box } | { polygon } }
  const cache = new Map(); // key -> { alb, nrm, size, state, used }
  let frameNo = 0;
  let drawQueued = false;
  let failed = 0;

  // ---------- the model's inputs, as the CLI spells them ----------

  function parseStyle(name) {
    const s = { uniform: false, exaggeration: 1, specular: false, curvature: false,
      normals: false, enhancement: false, shading: false };
    let lit = false;
    for (const raw of String(name).split('+')) {
      const part = raw.trim();
      const colon = part.indexOf(':');
      const head = (colon < 0 ? part : part.slice(0, colon)).toLowerCase();
      const arg = colon < 0 ? undefined : part.slice(colon + 1);
      if (head !== 'exaggerated' && arg !== undefined) return null;
      switch (head) {
        case 'dry': lit = true; break;
        case 'wet': lit = true; s.specular = true; break;
        case 'shaded': lit = true; s.uniform = true; break;
        case 'exaggerated': {
          const v = Number(arg === undefined ? '4' : arg);
          if (!(v >= 1) || !Number.isFinite(v)) return null;
          lit = true; s.uniform = true; s.exaggeration = v; break;
        }
        case 'curvature': s.curvature = true; break;
        case 'normals': s.normals = true; break;
        case 'specular-enhancement': lit = true; s.enhancement = true; break;
        default: return null;
      }
    }
    s.shading = lit || (!s.curvature && !s.normals);
    return s;
  }

  function numbers(text, n) {
    const v = String(text).split(',').map(Number);
    return v.length === n && v.every(Number.isFinite) ? v : null;
  }

  // x,y,z[:r,g,b[:intensity]], toward the light, image frame (y up).
  function parseLight(text) {
    const parts = String(text).split(':');
    const d = numbers(parts[0], 3);
    if (!d || parts.length > 3) return null;
    const len = Math.hypot(d[0], d[1], d[2]);
    if (!(len > 0)) return null;
    const colour = parts.length > 1 ? numbers(parts[1], 3) : [1, 1, 1];
    const intensity = parts.length > 2 ? Number(parts[2]) : 1;
    if (!colour || !(intensity >= 0)) return null;
    return { dir: d.map((c) => c / len), colour, intensity };
  }

  const fmt = (v, k) => String(Number(v.toFixed(k)));
  const lightText = (l) => `${l.dir.map((c) => fmt(c, 4)).join(',')}:${l.colour.map((c) => fmt(c, 3)).join(',')}:${fmt(l.intensity, 3)}`;

  function readFragment() {
    const p = new URLSearchParams(location.hash.replace(/^#/, ''));
    const side = p.get('side');
    if (side !== null) {
      const i = site.sides.findIndex((s) => s.path === side || s.name === side);
      if (i >= 0) state.side = i;
    }
    state.all = p.get('view') === 'all';
    // URLSearchParams reads '+' as a space; styles hold no spaces.
    const style = p.get('style');
    if (style !== null && parseStyle(style.replace(/ /g, '+'))) state.style = style.replace(/ /g, '+');
    const lights = p.getAll('light').map(parseLight).filter(Boolean).slice(0, MAX_LIGHTS);
    if (lights.length) state.lights = lights;
    const amb = p.get('ambient');
    if (amb !== null) {
      const a = numbers(amb, 3) || (Number.isFinite(Number(amb)) ? [1, 1, 1].map(() => Number(amb)) : null);
      if (a) state.ambient = a;
    }
    const zoom = Number(p.get('zoom'));
    const x = Number(p.get('x'));
    const y = Number(p.get('y'));
    if (zoom > 0 && p.get('x') !== null && p.get('y') !== null && Number.isFinite(x) && Number.isFinite(y)) {
      state.view = { cx: x, cy: y, zoom };
    }
    state.ui = p.get('ui') !== '0';
    state.selected = Math.max(0, Math.min(state.selected, state.lights.length - 1));
    state.snapshot = p.get('snapshot') === '1';
  }

  function fragment() {
    const p = [];
    p.push('side=' + encodeURIComponent(site.sides[state.side].path));
    if (state.all) p.push('view=all');
    if (state.view) {
      p.push('zoom=' + fmt(state.view.zoom, 5), 'x=' + fmt(state.view.cx, 2), 'y=' + fmt(state.view.cy, 2));
    }
    p.push('style=' + encodeURIComponent(state.style));
    for (const l of state.lights) p.push('light=' + lightText(l));
    const base = (site.setup && site.setup.ambient) || [0, 0, 0];
    if (state.ambient.some((c, i) => c !== base[i])) p.push('ambient=' + state.ambient.map((c) => fmt(c, 3)).join(','));
    if (!state.ui) p.push('ui=0');
    return p.join('&');
  }

  let fragmentTimer = 0;
  function saveFragment() {
    clearTimeout(fragmentTimer);
    fragmentTimer = setTimeout(() => history.replaceState(null, '', '#' + fragment()), 150);
  }

  // ---------- WebGL ----------

  const VERTEX = `#version 300 es
in vec2 a_unit;
uniform vec4 u_rect;
uniform float u_lscale;
uniform mat3 u_toScreen;
uniform vec2 u_vp;
void main() {
  vec2 lp = mix(u_rect.xy, u_rect.zw, a_unit);
  vec2 s = (u_toScreen * vec3(lp / u_lscale, 1.0)).xy;
  gl_Position = vec4(s.x / u_vp.x * 2.0 - 1.0, 1.0 - s.y / u_vp.y * 2.0, 0.0, 1.0);
}`;

  // The per-pixel model of processing::relight::render_into.
  const FRAGMENT = `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2D;
uniform sampler2D u_alb;
uniform sampler2D u_nrm;
uniform vec2 u_origin;
uniform ivec2 u_tex;
uniform ivec2 u_level;
uniform float u_lscale;
uniform mat3 u_toLocal;
uniform vec2 u_vp;
uniform mat2 u_rot;
uniform vec4 u_dir[4];
uniform vec4 u_col[4];
uniform int u_nl;
uniform vec3 u_amb;
uniform int u_flags;
uniform vec4 u_a;
uniform vec4 u_b;
uniform float u_albScale;
uniform vec2 u_size;
out vec4 o;
const float PI = 3.14159265358979;

vec3 unpackNormal(ivec2 t, out bool ok) {
  ivec3 q = ivec3(round(texelFetch(u_nrm, clamp(t, ivec2(0), u_tex - 1), 0).rgb * 255.0));
  int qx = q.r * 16 + (q.b >> 4);
  int qy = q.g * 16 + (q.b & 15);
  ok = qx != 0;
  float x = float(qx - 1) / 4094.0 * 2.0 - 1.0;
  float y = float(qy - 1) / 4094.0 * 2.0 - 1.0;
  return vec3(x, y, sqrt(max(0.0, 1.0 - x * x - y * y)));
}

float toLinear(float c) {
  return c <= 0.04045 ? c / 12.92 : pow((c + 0.055) / 1.055, 2.4);
}
float toSrgb(float c) {
  c = clamp(c, 0.0, 1.0);
  return c <= 0.0031308 ? 12.92 * c : 1.055 * pow(c, 1.0 / 2.4) - 0.055;
}
vec3 albedoAt(ivec2 t) {
  vec3 c = texelFetch(u_alb, clamp(t, ivec2(0), u_tex - 1), 0).rgb;
  return vec3(toLinear(c.r), toLinear(c.g), toLinear(c.b)) / u_albScale;
}
vec3 diverging(float t0) {
  float t = clamp(t0, -1.0, 1.0);
  if (t >= 0.0) return vec3(1.0, 1.0 - 0.85 * t, 1.0 - 0.85 * t);
  return vec3(1.0 + 0.85 * t, 1.0 + 0.55 * t, 1.0);
}
float torranceSparrow(vec3 n, vec3 l, float nl, float roughness) {
  float nv = n.z;
  if (nl <= 0.0 || nv <= 0.0) return 0.0;
  vec3 h = normalize(vec3(l.x, l.y, l.z + 1.0));
  float vh = max(h.z, 1e-6);
  float f = 0.04 + 0.96 * pow(1.0 - vh, 5.0);
  float m2 = max(roughness * roughness, 1e-6);
  float nh = max(dot(n, h), 1e-6);
  float cos2 = nh * nh;
  float tan2 = (1.0 - cos2) / cos2;
  float d = exp(-tan2 / m2) / (PI * m2 * cos2 * cos2);
  float g = min(min(2.0 * nh * nv / vh, 2.0 * nh * nl / vh), 1.0);
  return f * d * g / (4.0 * nv);
}

void main() {
  vec2 screen = vec2(gl_FragCoord.x, u_vp.y - gl_FragCoord.y);
  vec2 full = (u_toLocal * vec3(screen, 1.0)).xy;
  // A coarse level's last texel reaches past the side's edge.
  if (full.x < 0.0 || full.y < 0.0 || full.x >= u_size.x || full.y >= u_size.y) discard;
  vec2 t = full * u_lscale - u_origin - 0.5;
  ivec2 tn = clamp(ivec2(floor(t + 0.5)), ivec2(0), u_tex - 1);
  bool okc;
  vec3 nc = unpackNormal(tn, okc);
  if (!okc) { o = vec4(0.0, 0.0, 0.0, 1.0); return; }
  // Bilinear between texels when zoomed in; exactly the texel at 1:1.
  vec2 f0 = floor(t);
  vec2 f = t - f0;
  ivec2 i0 = ivec2(f0);
  vec3 nsum = vec3(0.0);
  float nw = 0.0;
  vec3 a = vec3(0.0);
  for (int k = 0; k < 4; k++) {
    ivec2 d = ivec2(k & 1, k >> 1);
    float w = (d.x == 1 ? f.x : 1.0 - f.x) * (d.y == 1 ? f.y : 1.0 - f.y);
    bool ok;
    vec3 n = unpackNormal(i0 + d, ok);
    if (ok) { nsum += w * n; nw += w; }
    a += w * albedoAt(i0 + d);
  }
  vec3 n0 = normalize(nw > 0.0 ? nsum : nc);
  n0 = vec3(u_rot * n0.xy, n0.z);
  vec3 n = n0;
  if (u_a.x > 1.0) {
    vec3 e = vec3(n0.x, n0.y, n0.z / u_a.x);
    if (length(e) > 0.0) n = normalize(e);
  }
  if ((u_flags & 1) != 0) a = vec3(u_a.w);
  bool shading = (u_flags & 32) != 0;
  bool showNormals = (u_flags & 8) != 0;
  vec3 c = vec3(1.0);
  if (showNormals && !shading) {
    c = (n + vec3(1.0)) * 0.5;
  } else if (shading) {
    vec3 acc = u_amb * a;
    for (int i = 0; i < 4; i++) {
      if (i >= u_nl) break;
      vec3 l = u_dir[i].xyz;
      vec3 e = u_col[i].xyz;
      float nl = max(dot(n, l), 0.0);
      if ((u_flags & 16) != 0) {
        vec3 hh = normalize(vec3(l.x, l.y, l.z + 1.0));
        float spec = u_b.z * pow(max(dot(n, hh), 1e-30), u_b.w);
        acc += e * (u_b.y * a * nl + vec3(spec));
      } else {
        float spec = 0.0;
        if ((u_flags & 2) != 0) spec = u_a.z * torranceSparrow(n, l, nl, u_a.y);
        acc += e * (a * nl + vec3(spec));
      }
    }
    c = acc;
  }
  if (showNormals && shading) c = c * ((n + vec3(1.0)) * 0.5);
  if ((u_flags & 4) != 0) {
    // Mean curvature at the texel, as relight::mean_curvature takes it
    // (neighbours clamped at the image's edge), per full-resolution pixel.
    ivec2 org = ivec2(round(u_origin));
    ivec2 p = tn + org;
    ivec2 x0 = ivec2(max(p.x - 1, 0), p.y);
    ivec2 x1 = ivec2(min(p.x + 1, u_level.x - 1), p.y);
    ivec2 y0 = ivec2(p.x, max(p.y - 1, 0));
    ivec2 y1 = ivec2(p.x, min(p.y + 1, u_level.y - 1));
    bool ka, kb, kc, kd;
    vec3 nr = unpackNormal(x1 - org, ka);
    vec3 nlf = unpackNormal(x0 - org, kb);
    vec3 nu = unpackNormal(y0 - org, kc);
    vec3 nd = unpackNormal(y1 - org, kd);
    float hcurv = 0.0;
    if (ka && kb && kc && kd) {
      float dx = (nr.x - nlf.x) / float(max(x1.x - x0.x, 1));
      float dy = (nu.y - nd.y) / float(max(y1.y - y0.y, 1));
      hcurv = 0.5 * (dx + dy) * u_lscale;
    }
    c = c * diverging(hcurv / u_b.x);
  }
  o = vec4(toSrgb(c.r), toSrgb(c.g), toSrgb(c.b), 1.0);
}`;

  function compile(type, text) {
    const s = gl.createShader(type);
    gl.shaderSource(s, text);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error('shader: ' + gl.getShaderInfoLog(s));
    return s;
  }

  function setupGl() {
    const canvas = $('view');
    gl = canvas.getContext('webgl2', { antialias: false, alpha: false, preserveDrawingBuffer: true });
    if (!gl) throw new Error('this browser has no WebGL2; the relightable view needs it');
    program = gl.createProgram();
    gl.attachShader(program, compile(gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(program, compile(gl.FRAGMENT_SHADER, FRAGMENT));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error('shader: ' + gl.getProgramInfoLog(program));
    gl.useProgram(program);
    const count = gl.getProgramParameter(program, gl.ACTIVE_UNIFORMS);
    for (let i = 0; i < count; i++) {
      const name = gl.getActiveUniform(program, i).name.replace(/\[0\]$/, '');
      uniforms[name] = gl.getUniformLocation(program, name);
    }
    const buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([0, 0, 1, 0, 0, 1, 1, 1]), gl.STATIC_DRAW);
    const loc = gl.getAttribLocation(program, 'a_unit');
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 2, gl.FLOAT, false, 0, 0);
    gl.uniform1i(uniforms.u_alb, 0);
    gl.uniform1i(uniforms.u_nrm, 1);
    canvas.addEventListener('webglcontextlost', (e) => { e.preventDefault(); showMessage('The graphics context was lost; reload the page.'); });
  }

  // ---------- tiles ----------

  const maxLevel = (s) => s.levels - 1;
  function levelSize(s, level) {
    let w = s.width;
    let h = s.height;
    for (let k = maxLevel(s); k > level; k--) { w = Math.ceil(w / 2); h = Math.ceil(h / 2); }
    return [w, h];
  }
  // The level that has at least one texel per device pixel.
  function levelFor(s, devicePxPerPixel) {
    const l = maxLevel(s) + Math.ceil(Math.log2(Math.max(devicePxPerPixel, 1e-9)) - 1e-9);
    return Math.max(0, Math.min(maxLevel(s), l));
  }
  function rootLevel(s) {
    let l = maxLevel(s);
    while (l > 0) {
      const [w, h] = levelSize(s, l);
      if (w <= s.tile_size && h <= s.tile_size) break;
      l--;
    }
    return l;
  }

  // An <img> rather than fetch + createImageBitmap: its load is network
  // activity to the end, so a headless browser's virtual time waits for it.
  function image(url) {
    return new Promise((resolve, reject) => {
      const img = new Image();
      img.onload = () => resolve(img);
      img.onerror = () => reject(new Error(`${url} could not be loaded`));
      img.src = url;
    });
  }

  async function texture(url) {
    const bmp = await image(url);
    const tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
    gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, bmp);
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_2D, p, gl.NEAREST);
    for (const p of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T]) gl.texParameteri(gl.TEXTURE_2D, p, gl.CLAMP_TO_EDGE);
    return { tex, size: [bmp.naturalWidth, bmp.naturalHeight] };
  }

  function tile(si, level, col, row) {
    const key = `${si}/${level}/${col}_${row}`;
    let t = cache.get(key);
    if (!t) {
      const s = site.sides[si];
      const url = (kind) => `${s.path}/${kind}_files/${level}/${col}_${row}.png`;
      t = { state: 'loading', used: frameNo };
      cache.set(key, t);
      Promise.allSettled([texture(url('albedo')), texture(url('normals'))]).then(([a, n]) => {
        if (a.status === 'fulfilled' && n.status === 'fulfilled') {
          t.alb = a.value.tex;
          t.nrm = n.value.tex;
          t.size = a.value.size;
          t.state = 'ready';
        } else {
          for (const r of [a, n]) if (r.status === 'fulfilled') gl.deleteTexture(r.value.tex);
          t.state = 'failed';
          failed++;
          const why = [a, n].find((r) => r.status === 'rejected').reason;
          showMessage(`Some tiles could not be loaded (${why.message}).`);
        }
        requestDraw();
      });
    }
    t.used = frameNo;
    return t;
  }

  // After a frame: the least recently drawn tiles go, never one this frame
  // used, and the cache always holds at least twice what a frame needs.
  function evict(usedNow) {
    const limit = Math.max(CACHE_TILES, 2 * usedNow);
    if (cache.size <= limit) return;
    const old = [...cache.entries()].filter(([, t]) => t.state === 'ready' && t.used < frameNo)
      .sort((a, b) => a[1].used - b[1].used);
    for (const [key, t] of old.slice(0, cache.size - limit)) {
      if (t.alb) gl.deleteTexture(t.alb);
      if (t.nrm) gl.deleteTexture(t.nrm);
      cache.delete(key);
    }
  }

  // ---------- placements: where a side goes on the screen ----------

  // An affine map [a, b, c, d, e, f]: X = a x + c y + e, Y = b x + d y + f.
  const apply = (m, x, y) => [m[0] * x + m[2] * y + m[4], m[1] * x + m[3] * y + m[5]];
  function invert(m) {
    const det = m[0] * m[3] - m[1] * m[2];
    const a = m[3] / det, b = -m[1] / det, c = -m[2] / det, d = m[0] / det;
    return [a, b, c, d, -(a * m[4] + c * m[5]), -(b * m[4] + d * m[5])];
  }
  const mat3 = (m) => new Float32Array([m[0], m[1], 0, m[2], m[3], 0, m[4], m[5], 1]);

  function stageSize() {
    const st = $('stage');
    return [st.clientWidth, st.clientHeight];
  }

  function fitView(s) {
    const [vw, vh] = stageSize();
    return { cx: s.width / 2, cy: s.height / 2, zoom: Math.min(vw / s.width, vh / s.height) * 0.96 };
  }

  // A side placed at (ox, oy), `scale` CSS px per pixel, turned `quarter`
  // quarter turns counter-clockwise (1) or clockwise (3).
  function placed(si, ox, oy, scale, quarter) {
    const s = site.sides[si];
    let m;
    let rot;
    if (quarter === 1) {
      m = [0, -scale, scale, 0, ox, oy + scale * s.width];
      rot = [0, 1, -1, 0];
    } else if (quarter === 3) {
      m = [0, scale, -scale, 0, ox + scale * s.height, oy];
      rot = [0, -1, 1, 0];
    } else {
      m = [scale, 0, 0, scale, ox, oy];
      rot = [1, 0, 0, 1];
    }
    return { si, m, rot, scale };
  }

  function singlePlacement() {
    const s = site.sides[state.side];
    if (!state.view) state.view = fitView(s);
    const [vw, vh] = stageSize();
    const v = state.view;
    // Whole device pixels: at 1:1 each texel is then exactly one pixel.
    const dpr = window.devicePixelRatio || 1;
    const snap = (x) => Math.round(x * dpr) / dpr;
    return placed(state.side, snap(vw / 2 - v.cx * v.zoom), snap(vh / 2 - v.cy * v.zoom), v.zoom, 0);
  }

  function role(name) {
    const n = name.toLowerCase();
    for (const r of ['obverse', 'reverse', 'top', 'bottom', 'left', 'right']) {
      if (n.startsWith(r.slice(0, 3))) return r;
    }
    return null;
  }

  // Every side in the CDLI fatcross: obverse in the middle, top above,
  // bottom below, reverse below the bottom, left and right beside the
  // obverse turned outwards; others in a row beneath.
  function allPlacements() {
    const sides = site.sides;
    const mms = sides.map((s) => s.mm_per_pixel);
    const common = mms.every((m) => m > 0) ? Math.min(...mms) : null;
    const k = sides.map((s, i) => (common ? mms[i] / common : 1));
    const roles = {};
    const others = [];
    sides.forEach((s, i) => {
      const r = role(s.name);
      if (r && roles[r] === undefined) roles[r] = i; else others.push(i);
    });
    if (roles.obverse === undefined) roles.obverse = others.length ? others.shift() : 0;
    const box = (i, q) => {
      const w = sides[i].width * k[i];
      const h = sides[i].height * k[i];
      return q === 1 || q === 3 ? [h, w] : [w, h];
    };
    const o = roles.obverse;
    const [ow, oh] = box(o, 0);
    const gap = Math.max(ow, oh) * 0.03;
    const items = [{ i: o, x: 0, y: 0, q: 0 }];
    if (roles.top !== undefined) { const [w, h] = box(roles.top, 0); items.push({ i: roles.top, x: (ow - w) / 2, y: -gap - h, q: 0 }); }
    let below = oh + gap;
    if (roles.bottom !== undefined) { const [w, h] = box(roles.bottom, 0); items.push({ i: roles.bottom, x: (ow - w) / 2, y: below, q: 0 }); below += h + gap; }
    if (roles.reverse !== undefined) { const [w, h] = box(roles.reverse, 0); items.push({ i: roles.reverse, x: (ow - w) / 2, y: below, q: 0 }); below += h + gap; }
    if (roles.left !== undefined) { const [w, h] = box(roles.left, 1); items.push({ i: roles.left, x: -gap - w, y: (oh - h) / 2, q: 1 }); }
    if (roles.right !== undefined) { const [, h] = box(roles.right, 3); items.push({ i: roles.right, x: ow + gap, y: (oh - h) / 2, q: 3 }); }
    let x = 0;
    for (const i of others) { const [w, h] = box(i, 0); items.push({ i, x, y: below, q: 0 }); x += w + gap; }
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (const it of items) {
      const [w, h] = box(it.i, it.q);
      x0 = Math.min(x0, it.x); y0 = Math.min(y0, it.y); x1 = Math.max(x1, it.x + w); y1 = Math.max(y1, it.y + h + gap);
    }
    const [vw, vh] = stageSize();
    const s = Math.min(vw / (x1 - x0), vh / (y1 - y0)) * 0.94;
    const ox = (vw - (x1 - x0) * s) / 2 - x0 * s;
    const oy = (vh - (y1 - y0) * s) / 2 - y0 * s;
    return items.map((it) => placed(it.i, ox + it.x * s, oy + it.y * s, s * k[it.i], it.q));
  }

  const placements = () => (state.all ? allPlacements() : [singlePlacement()]);

  // ---------- drawing ----------

  function requestDraw() {
    if (drawQueued) return;
    drawQueued = true;
    requestAnimationFrame(() => { drawQueued = false; draw(); });
  }

  function setFrameUniforms() {
    const style = parseStyle(state.style) || parseStyle('dry');
    const opt = site.options || {};
    let flags = 0;
    if (style.uniform) flags |= FLAG.UNIFORM;
    if (style.specular) flags |= FLAG.SPECULAR;
    if (style.curvature) flags |= FLAG.CURVATURE;
    if (style.normals) flags |= FLAG.NORMALS;
    if (style.enhancement) flags |= FLAG.ENHANCEMENT;
    if (style.shading) flags |= FLAG.SHADING;
    const dirs = new Float32Array(16);
    const cols = new Float32Array(16);
    state.lights.slice(0, MAX_LIGHTS).forEach((l, i) => {
      dirs.set([...l.dir, 0], i * 4);
      cols.set([...l.colour.map((c) => c * l.intensity), 0], i * 4);
    });
    gl.uniform4fv(uniforms.u_dir, dirs);
    gl.uniform4fv(uniforms.u_col, cols);
    gl.uniform1i(uniforms.u_nl, Math.min(state.lights.length, MAX_LIGHTS));
    gl.uniform3fv(uniforms.u_amb, state.ambient);
    gl.uniform1i(uniforms.u_flags, flags);
    gl.uniform4f(uniforms.u_a, style.exaggeration, opt.roughness ?? 0.3, opt.strength ?? 1, opt.shaded_albedo ?? 0.8);
    gl.uniform2f(uniforms.u_vp, gl.drawingBufferWidth, gl.drawingBufferHeight);
  }

  // Draws one side; true when every tile it needs at its level is in.
  function drawSide(p, dpr) {
    const s = site.sides[p.si];
    const dev = p.m.map((v) => v * dpr);
    const inv = invert(dev);
    gl.uniformMatrix3fv(uniforms.u_toScreen, false, mat3(dev));
    gl.uniformMatrix3fv(uniforms.u_toLocal, false, mat3(inv));
    gl.uniformMatrix2fv(uniforms.u_rot, false, new Float32Array(p.rot));
    gl.uniform1f(uniforms.u_albScale, s.albedo_scale > 0 ? s.albedo_scale : 1);
    gl.uniform2f(uniforms.u_size, s.width, s.height);
    const curv = s.curvature_scale > 0 ? s.curvature_scale : 1;
    const opt = site.options || {};
    gl.uniform4f(uniforms.u_b, opt.curvature_scale > 0 ? opt.curvature_scale : curv,
      opt.enhancement_kd ?? 0.4, opt.enhancement_ks ?? 0.7, opt.enhancement_exponent ?? 60);
    // The side's pixels that are on the screen.
    const W = gl.drawingBufferWidth;
    const H = gl.drawingBufferHeight;
    const corners = [[0, 0], [W, 0], [0, H], [W, H]].map(([x, y]) => apply(inv, x, y));
    const px0 = Math.max(0, Math.min(...corners.map((c) => c[0])));
    const py0 = Math.max(0, Math.min(...corners.map((c) => c[1])));
    const px1 = Math.min(s.width, Math.max(...corners.map((c) => c[0])));
    const py1 = Math.min(s.height, Math.max(...corners.map((c) => c[1])));
    if (px1 <= px0 || py1 <= py0) return true;
    const target = levelFor(s, p.scale * dpr);
    const root = Math.min(rootLevel(s), target);
    let complete = true;
    for (let level = root; level <= target; level++) {
      const ls = Math.pow(2, level - maxLevel(s));
      const [lw, lh] = levelSize(s, level);
      const T = s.tile_size;
      const c0 = Math.floor(px0 * ls / T), c1 = Math.min(Math.ceil(lw / T) - 1, Math.floor((px1 * ls - 1e-6) / T));
      const r0 = Math.floor(py0 * ls / T), r1 = Math.min(Math.ceil(lh / T) - 1, Math.floor((py1 * ls - 1e-6) / T));
      gl.uniform1f(uniforms.u_lscale, ls);
      gl.uniform2i(uniforms.u_level, lw, lh);
      for (let r = r0; r <= r1; r++) {
        for (let c = c0; c <= c1; c++) {
          // Only the target level and the root are fetched; the levels
          // between are drawn while they are still in the cache.
          const key = `${p.si}/${level}/${c}_${r}`;
          const t = level === target || level === root ? tile(p.si, level, c, r) : cache.get(key);
          if (!t || t.state !== 'ready') {
            if (level === target && (!t || t.state === 'loading')) complete = false;
            continue;
          }
          t.used = frameNo;
          const ox = c * T - (c > 0 ? s.overlap : 0);
          const oy = r * T - (r > 0 ? s.overlap : 0);
          gl.uniform4f(uniforms.u_rect, c * T, r * T, Math.min((c + 1) * T, lw), Math.min((r + 1) * T, lh));
          gl.uniform2f(uniforms.u_origin, ox, oy);
          gl.uniform2i(uniforms.u_tex, t.size[0], t.size[1]);
          gl.activeTexture(gl.TEXTURE0);
          gl.bindTexture(gl.TEXTURE_2D, t.alb);
          gl.activeTexture(gl.TEXTURE1);
          gl.bindTexture(gl.TEXTURE_2D, t.nrm);
          gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
        }
      }
    }
    return complete;
  }

  function resize() {
    const canvas = $('view');
    const dpr = window.devicePixelRatio || 1;
    const [vw, vh] = stageSize();
    const w = Math.max(1, Math.round(vw * dpr));
    const h = Math.max(1, Math.round(vh * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    return dpr;
  }

  function draw() {
    frameNo++;
    const dpr = resize();
    gl.viewport(0, 0, gl.drawingBufferWidth, gl.drawingBufferHeight);
    gl.clearColor(0, 0, 0, 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    setFrameUniforms();
    let complete = true;
    const ps = placements();
    for (const p of ps) complete = drawSide(p, dpr) && complete;
    drawOverlay(ps);
    let usedNow = 0;
    for (const t of cache.values()) if (t.used === frameNo) usedNow++;
    evict(usedNow);
    document.body.dataset.state = complete ? 'ready' : 'loading';
    // `snapshot=1`: the finished frame as a PNG data URL in the page, for
    // tests that read the page back (the canvas itself, not a screenshot).
    if (complete && state.snapshot && !$('snapshot')) {
      const pre = document.createElement('pre');
      pre.id = 'snapshot';
      pre.hidden = true;
      pre.textContent = $('view').toDataURL('image/png');
      document.body.appendChild(pre);
    }
  }

  // ---------- annotations, labels and the scale bar ----------

  function regionOf(selector) {
    const list = Array.isArray(selector) ? selector : [selector];
    for (const sel of list) {
      if (!sel) continue;
      const value = String(sel.value || '');
      if (sel.type === 'FragmentSelector') {
        const m = value.match(/xywh=(?:pixel:)?\s*([-\d.]+),([-\d.]+),([-\d.]+),([-\d.]+)/);
        if (m) return { box: m.slice(1, 5).map(Number) };
      } else if (sel.type === 'SvgSelector') {
        const poly = value.match(/points\s*=\s*["']([^"']*)["']/);
        if (poly) {
          const v = poly[1].trim().split(/[\s,]+/).map(Number);
          const pts = [];
          for (let i = 0; i + 1 < v.length; i += 2) pts.push([v[i], v[i + 1]]);
          if (pts.length >= 3 && pts.every((q) => q.every(Number.isFinite))) return { polygon: pts };
        }
        const rect = value.match(/<rect[^>]*>/);
        if (rect) {
          const at = (n) => Number((rect[0].match(new RegExp(`(?:^|\\s)${n}\\s*=\\s*["']([-\\d.]+)`)) || [])[1]);
          const b = ['x', 'y', 'width', 'height'].map(at);
          if (b.every(Number.isFinite)) return { box: b };
        }
      }
    }
    return null;
  }

  function ownRegion(r) {
    if (!r) return null;
    if (Array.isArray(r.box) && r.box.length === 4 && r.box.every(Number.isFinite)) return { box: r.box };
    if (Array.isArray(r.polygon) && r.polygon.length >= 3 && r.polygon.every((q) => Array.isArray(q) && q.length === 2 && q.every(Number.isFinite))) return { polygon: r.polygon };
    return null;
  }

  function bodyText(a) {
    const bodies = Array.isArray(a.body) ? a.body : a.body ? [a.body] : [];
    const texts = bodies.map((b) => (typeof b === 'string' ? b : b.value || '')).filter(Boolean);
    if (a.bodyValue) texts.push(a.bodyValue);
    return texts.join(' — ');
  }

  function loadAnnotations(doc) {
    const items = doc && Array.isArray(doc.items) ? doc.items : Array.isArray(doc) ? doc : [];
    annotations = [];
    for (const a of items) {
      const targets = Array.isArray(a.target) ? a.target : [a.target];
      for (const t of targets) {
        if (!t) continue;
        const source = typeof t === 'string' ? t.split('#')[0] : t.source;
        const side = site.sides.findIndex((s) => s.source === source || s.path + '/albedo.dzi' === source);
        // publish puts the database's own region beside the selector.
        const own = a.wedgelight && a.wedgelight.region;
        const region = ownRegion(own) || (typeof t === 'string' ? regionOf({ type: 'FragmentSelector', value: t.split('#')[1] || '' }) : regionOf(t.selector));
        if (side >= 0 && region) annotations.push({ side, region, text: bodyText(a) });
      }
    }
  }

  const SVG = 'http://www.w3.org/2000/svg';
  function svg(name, attrs, parent) {
    const e = document.createElementNS(SVG, name);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    parent.appendChild(e);
    return e;
  }

  function drawOverlay(ps) {
    const layer = $('overlay');
    layer.replaceChildren();
    for (const p of ps) {
      if (state.all) {
        // The side's name under its lowest corner.
        const s = site.sides[p.si];
        const pts = [[0, 0], [s.width, 0], [0, s.height], [s.width, s.height]].map(([u, v]) => apply(p.m, u, v));
        const bx = Math.min(...pts.map((q) => q[0]));
        const by = Math.max(...pts.map((q) => q[1]));
        svg('text', { x: bx.toFixed(1), y: (by + 15).toFixed(1) }, layer).textContent = s.name;
      }
      if (!state.showAnnotations) continue;
      annotations.forEach((a, i) => {
        if (a.side !== p.si) return;
        const r = a.region;
        const pts = r.box ? [[r.box[0], r.box[1]], [r.box[0] + r.box[2], r.box[1]], [r.box[0] + r.box[2], r.box[1] + r.box[3]], [r.box[0], r.box[1] + r.box[3]]] : r.polygon;
        const screen = pts.map(([x, y]) => apply(p.m, x, y));
        const shape = svg('polygon', {
          class: 'region' + (i === state.annotation ? ' selected' : ''),
          points: screen.map((q) => q.map((v) => v.toFixed(1)).join(',')).join(' '),
          'data-annotation': String(i),
        }, layer);
        svg('title', {}, shape).textContent = a.text;
        if (a.text) {
          const top = screen.reduce((m, q) => (q[1] < m[1] ? q : m), screen[0]);
          const label = svg('text', { x: top[0].toFixed(1), y: (top[1] - 5).toFixed(1) }, layer);
          label.textContent = a.text.length > 48 ? a.text.slice(0, 47) + '…' : a.text;
        }
      });
    }
    drawScaleBar();
  }

  function drawScaleBar() {
    const bar = $('scalebar');
    const s = site.sides[state.side];
    if (state.all || !(s.mm_per_pixel > 0) || !state.view) { bar.hidden = true; return; }
    const pxPerMm = state.view.zoom / s.mm_per_pixel;
    const mm = [0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200].find((m) => m * pxPerMm >= 80) || 200;
    bar.hidden = false;
    bar.querySelector('.bar').style.width = `${mm * pxPerMm}px`;
    bar.querySelector('span').textContent = mm >= 10 ? `${mm / 10} cm` : `${mm} mm`;
  }

  function selectAnnotation(i) {
    state.annotation = i;
    const a = annotations[i];
    if (!a) return;
    state.all = false;
    state.side = a.side;
    const r = a.region;
    const pts = r.box ? [[r.box[0], r.box[1]], [r.box[0] + r.box[2], r.box[1] + r.box[3]]] : r.polygon;
    const xs = pts.map((q) => q[0]);
    const ys = pts.map((q) => q[1]);
    const [vw, vh] = stageSize();
    const w = Math.max(...xs) - Math.min(...xs);
    const h = Math.max(...ys) - Math.min(...ys);
    const zoom = Math.min(vw / Math.max(w, 1), vh / Math.max(h, 1)) * 0.5;
    state.view = { cx: (Math.max(...xs) + Math.min(...xs)) / 2, cy: (Math.max(...ys) + Math.min(...ys)) / 2, zoom: Math.min(zoom, 8) };
    changed();
  }

  function showMessage(text) {
    const m = $('message');
    m.hidden = false;
    m.textContent = text;
    console.error('wedgelight viewer: ' + text);
  }

  // ---------- the panel ----------

  function hex(c) {
    return '#' + c.map((v) => Math.round(Math.max(0, Math.min(1, v)) * 255).toString(16).padStart(2, '0')).join('');
  }
  function fromHex(h) {
    return [1, 3, 5].map((i) => parseInt(h.slice(i, i + 2), 16) / 255);
  }

  function renderPanel() {
    const sides = $('sides');
    sides.replaceChildren();
    site.sides.forEach((s, i) => {
      const b = document.createElement('button');
      b.type = 'button';
      b.textContent = s.name;
      b.className = !state.all && i === state.side ? 'active' : '';
      b.addEventListener('click', () => { state.all = false; if (state.side !== i) { state.side = i; state.view = null; } changed(); });
      sides.appendChild(b);
    });
    if (site.sides.length > 1) {
      const b = document.createElement('button');
      b.type = 'button';
      b.textContent = 'All sides';
      b.className = state.all ? 'active' : '';
      b.addEventListener('click', () => { state.all = true; changed(); });
      sides.appendChild(b);
    }
    const style = $('style');
    const base = state.style.startsWith('exaggerated') ? 'exaggerated' : state.style;
    if (![...style.options].some((o) => o.value === base)) {
      const o = document.createElement('option');
      o.value = state.style;
      o.textContent = state.style;
      style.appendChild(o);
    }
    style.value = base;
    const ex = parseStyle(state.style);
    $('exaggeration-row').hidden = !(ex && ex.exaggeration > 1);
    if (ex && ex.exaggeration > 1) { $('exaggeration').value = ex.exaggeration; $('exaggeration-value').textContent = ex.exaggeration; }
    const lights = $('lights');
    lights.replaceChildren();
    state.lights.forEach((l, i) => {
      const row = document.createElement('div');
      row.className = 'light' + (i === state.selected ? ' selected' : '');
      const name = document.createElement('span');
      name.className = 'name';
      name.textContent = String(i + 1);
      name.addEventListener('click', () => { state.selected = i; changed(); });
      const colour = document.createElement('input');
      colour.type = 'color';
      colour.value = hex(l.colour);
      colour.title = 'Colour of light ' + (i + 1);
      colour.addEventListener('input', () => { l.colour = fromHex(colour.value); changed(false); });
      const power = document.createElement('input');
      power.type = 'range';
      power.min = '0';
      power.max = '3';
      power.step = '0.05';
      power.value = String(l.intensity);
      power.title = 'Intensity of light ' + (i + 1);
      power.addEventListener('input', () => { l.intensity = Number(power.value); changed(false); });
      row.append(name, colour, power);
      if (state.lights.length > 1) {
        const remove = document.createElement('button');
        remove.type = 'button';
        remove.textContent = '×';
        remove.title = 'Remove light ' + (i + 1);
        remove.addEventListener('click', () => { state.lights.splice(i, 1); state.selected = 0; changed(); });
        row.appendChild(remove);
      }
      lights.appendChild(row);
    });
    $('add-light').disabled = state.lights.length >= MAX_LIGHTS;
    $('ambient').value = String(state.ambient[0]);
    $('show-annotations').checked = state.showAnnotations;
    const list = $('annotations');
    list.replaceChildren();
    annotations.forEach((a, i) => {
      const li = document.createElement('li');
      li.textContent = `${site.sides[a.side].name}: ${a.text || '(no text)'}`;
      li.className = i === state.annotation ? 'selected' : '';
      li.addEventListener('click', () => selectAnnotation(i));
      list.appendChild(li);
    });
    $('annotations-section').hidden = annotations.length === 0;
    drawDial();
  }

  function drawDial() {
    const c = $('dial');
    const g = c.getContext('2d');
    const R = c.width / 2 - 8;
    const cx = c.width / 2;
    const cy = c.height / 2;
    g.clearRect(0, 0, c.width, c.height);
    g.fillStyle = '#25231f';
    g.beginPath(); g.arc(cx, cy, R, 0, 2 * Math.PI); g.fill();
    g.strokeStyle = '#4a463e';
    for (const el of [15, 45, 75]) { g.beginPath(); g.arc(cx, cy, R * Math.cos(el * Math.PI / 180), 0, 2 * Math.PI); g.stroke(); }
    g.beginPath(); g.moveTo(cx - R, cy); g.lineTo(cx + R, cy); g.moveTo(cx, cy - R); g.lineTo(cx, cy + R); g.stroke();
    state.lights.forEach((l, i) => {
      const x = cx + l.dir[0] * R;
      const y = cy - l.dir[1] * R;
      g.fillStyle = hex(l.colour);
      g.strokeStyle = i === state.selected ? '#ff9a60' : '#000';
      g.lineWidth = i === state.selected ? 3 : 1.5;
      g.beginPath(); g.arc(x, y, 9, 0, 2 * Math.PI); g.fill(); g.stroke();
      g.fillStyle = '#000';
      g.font = '11px sans-serif';
      g.textAlign = 'center';
      g.fillText(String(i + 1), x, y + 4);
    });
    g.lineWidth = 1;
  }

  function setLightFrom(i, x, y) {
    const r = Math.hypot(x, y);
    const k = r > 1 ? 1 / r : 1;
    const dx = x * k;
    const dy = y * k;
    state.lights[i].dir = [dx, dy, Math.sqrt(Math.max(0, 1 - dx * dx - dy * dy))];
  }

  // Redraws, and keeps the address up to date; `panel` re-makes the panel too.
  function changed(panel = true) {
    if (panel) renderPanel(); else drawDial();
    requestDraw();
    saveFragment();
  }

  function wirePanel() {
    $('style').addEventListener('change', (e) => {
      const v = e.target.value;
      state.style = v === 'exaggerated' ? 'exaggerated:' + $('exaggeration').value : v;
      changed();
    });
    $('exaggeration').addEventListener('input', (e) => {
      // Only the relief changes: `+curvature` and the like stay.
      const parts = state.style.split('+').map((s) => (s.trim().startsWith('exaggerated') ? 'exaggerated:' + e.target.value : s));
      state.style = parts.some((s) => s.startsWith('exaggerated')) ? parts.join('+') : 'exaggerated:' + e.target.value;
      $('exaggeration-value').textContent = e.target.value;
      changed(false);
    });
    $('add-light').addEventListener('click', () => {
      if (state.lights.length >= MAX_LIGHTS) return;
      const a = Math.PI / 4 + state.lights.length * Math.PI / 2;
      state.lights.push({ dir: [Math.cos(a) * 0.7, Math.sin(a) * 0.7, Math.sqrt(1 - 0.49)], colour: [1, 1, 1], intensity: 1 });
      state.selected = state.lights.length - 1;
      changed();
    });
    $('reset').addEventListener('click', () => {
      state.view = null;
      state.lights = initialLights();
      state.ambient = [0, 0, 0];
      state.selected = 0;
      changed();
    });
    $('ambient').addEventListener('input', (e) => { const v = Number(e.target.value); state.ambient = [v, v, v]; changed(false); });
    $('show-annotations').addEventListener('change', (e) => { state.showAnnotations = e.target.checked; changed(false); });
    $('copy-link').addEventListener('click', () => {
      history.replaceState(null, '', '#' + fragment());
      const done = () => { $('copy-link').textContent = 'Link copied'; };
      if (navigator.clipboard) navigator.clipboard.writeText(location.href).then(done, () => {});
    });
    const dial = $('dial');
    let dragging = false;
    const dialPoint = (e) => {
      const r = dial.getBoundingClientRect();
      const R = dial.width / 2 - 8;
      return [((e.clientX - r.left) * dial.width / r.width - dial.width / 2) / R, -((e.clientY - r.top) * dial.height / r.height - dial.height / 2) / R];
    };
    dial.addEventListener('pointerdown', (e) => {
      const [x, y] = dialPoint(e);
      let best = state.selected;
      let bestD = Infinity;
      state.lights.forEach((l, i) => { const d = Math.hypot(l.dir[0] - x, l.dir[1] - y); if (d < bestD) { bestD = d; best = i; } });
      if (!state.lights.length) return;
      state.selected = best;
      dragging = true;
      dial.setPointerCapture(e.pointerId);
      setLightFrom(best, x, y);
      changed();
    });
    dial.addEventListener('pointermove', (e) => { if (!dragging) return; const [x, y] = dialPoint(e); setLightFrom(state.selected, x, y); changed(false); });
    for (const end of ['pointerup', 'pointercancel', 'lostpointercapture']) dial.addEventListener(end, () => { dragging = false; });
  }

  // Pan with a drag, zoom with the wheel or two fingers, light with Shift-drag.
  function wireStage() {
    const canvas = $('view');
    const stage = $('stage');
    const pointers = new Map();
    let pinch = null;
    let moved = 0;
    const local = (e) => { const r = canvas.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; };
    stage.addEventListener('pointerdown', (e) => {
      stage.setPointerCapture(e.pointerId);
      pointers.set(e.pointerId, local(e));
      moved = 0;
      canvas.classList.add('dragging');
      if (state.all && pointers.size === 1) {
        const [x, y] = local(e);
        for (const p of allPlacements()) {
          const [u, v] = apply(invert(p.m), x, y);
          const s = site.sides[p.si];
          if (u >= 0 && v >= 0 && u < s.width && v < s.height) { state.all = false; state.side = p.si; state.view = null; changed(); break; }
        }
      }
    });
    stage.addEventListener('pointermove', (e) => {
      if (!pointers.has(e.pointerId)) return;
      const prev = pointers.get(e.pointerId);
      const now = local(e);
      pointers.set(e.pointerId, now);
      moved += Math.hypot(now[0] - prev[0], now[1] - prev[1]);
      if (state.all) return;
      const [vw, vh] = stageSize();
      if (e.shiftKey && state.lights.length) {
        const R = Math.min(vw, vh) / 2;
        setLightFrom(state.selected, (now[0] - vw / 2) / R, -(now[1] - vh / 2) / R);
        changed(false);
        return;
      }
      if (!state.view) state.view = fitView(site.sides[state.side]);
      const v = state.view;
      if (pointers.size === 2) {
        const [a, b] = [...pointers.values()];
        const d = Math.hypot(a[0] - b[0], a[1] - b[1]);
        if (pinch) zoomAt((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, d / pinch);
        pinch = d;
        return;
      }
      v.cx -= (now[0] - prev[0]) / v.zoom;
      v.cy -= (now[1] - prev[1]) / v.zoom;
      changed(false);
    });
    const up = (e) => {
      const at = pointers.get(e.pointerId);
      pointers.delete(e.pointerId);
      pinch = null;
      if (!pointers.size) canvas.classList.remove('dragging');
      // A click (no drag) on an annotation selects it.
      if (e.type === 'pointerup' && at && moved < 4 && !state.all && state.showAnnotations) {
        const p = singlePlacement();
        const [u, v] = apply(invert(p.m), at[0], at[1]);
        const hit = annotations.findIndex((a) => a.side === state.side && inside(a.region, u, v));
        if (hit >= 0) selectAnnotation(hit);
      }
    };
    stage.addEventListener('pointerup', up);
    stage.addEventListener('pointercancel', up);
    stage.addEventListener('wheel', (e) => {
      e.preventDefault();
      if (state.all) return;
      const [x, y] = local(e);
      zoomAt(x, y, Math.exp(-e.deltaY * 0.0015));
    }, { passive: false });
    stage.addEventListener('dblclick', (e) => { if (!state.all) { const [x, y] = local(e); zoomAt(x, y, 2); } });
    new ResizeObserver(() => requestDraw()).observe($('stage'));
  }

  function inside(r, x, y) {
    if (r.box) return x >= r.box[0] && y >= r.box[1] && x <= r.box[0] + r.box[2] && y <= r.box[1] + r.box[3];
    let hit = false;
    const p = r.polygon;
    for (let i = 0, j = p.length - 1; i < p.length; j = i++) {
      if ((p[i][1] > y) !== (p[j][1] > y) && x < (p[j][0] - p[i][0]) * (y - p[i][1]) / (p[j][1] - p[i][1]) + p[i][0]) hit = !hit;
    }
    return hit;
  }

  function zoomAt(x, y, factor) {
    if (!state.view) state.view = fitView(site.sides[state.side]);
    const v = state.view;
    const [vw, vh] = stageSize();
    const s = site.sides[state.side];
    const zoom = Math.max(fitView(s).zoom / 4, Math.min(32, v.zoom * factor));
    const px = v.cx + (x - vw / 2) / v.zoom;
    const py = v.cy + (y - vh / 2) / v.zoom;
    v.zoom = zoom;
    v.cx = px - (x - vw / 2) / zoom;
    v.cy = py - (y - vh / 2) / zoom;
    changed(false);
  }

  function initialLights() {
    const setup = site.setup && Array.isArray(site.setup.lights) ? site.setup.lights : [];
    const lights = setup.map((l) => parseLight(`${l.direction.join(',')}:${(l.colour || [1, 1, 1]).join(',')}:${l.intensity ?? 1}`)).filter(Boolean);
    return lights.length ? lights : [parseLight('-0.5,0.5,0.7071')];
  }

  async function main() {
    const resp = await fetch('tablet.json');
    if (!resp.ok) throw new Error(`tablet.json: HTTP ${resp.status}`);
    site = await resp.json();
    if (!site || !Array.isArray(site.sides) || !site.sides.length) throw new Error('tablet.json lists no sides');
    state.lights = initialLights();
    state.ambient = (site.setup && site.setup.ambient) || [0, 0, 0];
    readFragment();
    document.body.classList.toggle('bare', !state.ui);
    if (site.annotations) {
      const a = await fetch(site.annotations);
      if (a.ok) loadAnnotations(await a.json());
    }
    setupGl();
    wirePanel();
    wireStage();
    renderPanel();
    window.addEventListener('hashchange', () => { readFragment(); document.body.classList.toggle('bare', !state.ui); renderPanel(); requestDraw(); });
    requestDraw();
  }

  main().catch((e) => showMessage(e.message || String(e)));
})();

// Relighting on the GPU: the model of processing::relight::render_into,
// one invocation per pixel. Orthographic view along +z.

struct Params {
    dirs: array<vec4<f32>, 4>,
    colours: array<vec4<f32>, 4>,
    ambient: vec4<f32>,
    // width, height, light count, style flags
    dims: vec4<u32>,
    // exaggeration, roughness, strength, shaded albedo
    a: vec4<f32>,
    // curvature scale, enhancement kd, ks, exponent
    b: vec4<f32>,
};

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> normals: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> albedo: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> curvature: array<f32>;
@group(0) @binding(4) var<storage, read_write> outp: array<vec4<f32>>;

const PI: f32 = 3.14159265358979;
const UNIFORM: u32 = 1u;
const SPECULAR: u32 = 2u;
const CURVATURE: u32 = 4u;
const NORMALS: u32 = 8u;
const ENHANCEMENT: u32 = 16u;
const SHADING: u32 = 32u;

fn diverging(t0: f32) -> vec3<f32> {
    let t = clamp(t0, -1.0, 1.0);
    if (t >= 0.0) {
        return vec3<f32>(1.0, 1.0 - 0.85 * t, 1.0 - 0.85 * t);
    }
    return vec3<f32>(1.0 + 0.85 * t, 1.0 + 0.55 * t, 1.0);
}

// Torrance-Sparrow (Beckmann, Schlick, Cook-Torrance masking), per unit irradiance.
fn torrance_sparrow(n: vec3<f32>, l: vec3<f32>, nl: f32, roughness: f32) -> f32 {
    let nv = n.z;
    if (nl <= 0.0 || nv <= 0.0) {
        return 0.0;
    }
    let h = normalize(vec3<f32>(l.x, l.y, l.z + 1.0));
    let vh = max(h.z, 1e-6);
    let f = 0.04 + 0.96 * pow(1.0 - vh, 5.0);
    let m2 = max(roughness * roughness, 1e-6);
    let nh = max(dot(n, h), 1e-6);
    let cos2 = nh * nh;
    let tan2 = (1.0 - cos2) / cos2;
    let d = exp(-tan2 / m2) / (PI * m2 * cos2 * cos2);
    let g = min(min(2.0 * nh * nv / vh, 2.0 * nh * nl / vh), 1.0);
    return f * d * g / (4.0 * nv);
}

@compute @workgroup_size(16, 16)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let w = P.dims.x;
    let h = P.dims.y;
    if (id.x >= w || id.y >= h) {
        return;
    }
    let p = id.y * w + id.x;
    let raw = normals[p].xyz;
    let len = length(raw);
    if (!(len > 0.0)) {
        outp[p] = vec4<f32>(0.0, 0.0, 0.0, 1.0);
        return;
    }
    let n0 = raw / len;
    var n = n0;
    if (P.a.x > 1.0) {
        let e = vec3<f32>(n0.x, n0.y, n0.z / P.a.x);
        let el = length(e);
        if (el > 0.0) {
            n = e / el;
        }
    }
    let flags = P.dims.w;
    var a = albedo[p].xyz;
    if ((flags & UNIFORM) != 0u) {
        a = vec3<f32>(P.a.w);
    }
    let shading = (flags & SHADING) != 0u;
    let show_normals = (flags & NORMALS) != 0u;
    var c = vec3<f32>(1.0);
    if (show_normals && !shading) {
        c = (n + vec3<f32>(1.0)) * 0.5;
    } else if (shading) {
        var acc = P.ambient.xyz * a;
        for (var i = 0u; i < P.dims.z; i = i + 1u) {
            let l = P.dirs[i].xyz;
            let e = P.colours[i].xyz;
            let nl = max(dot(n, l), 0.0);
            if ((flags & ENHANCEMENT) != 0u) {
                let hh = normalize(vec3<f32>(l.x, l.y, l.z + 1.0));
                let spec = P.b.z * pow(max(dot(n, hh), 1e-30), P.b.w);
                acc = acc + e * (P.b.y * a * nl + vec3<f32>(spec));
            } else {
                var spec = 0.0;
                if ((flags & SPECULAR) != 0u) {
                    spec = P.a.z * torrance_sparrow(n, l, nl, P.a.y);
                }
                acc = acc + e * (a * nl + vec3<f32>(spec));
            }
        }
        c = acc;
    }
    if (show_normals && shading) {
        c = c * ((n + vec3<f32>(1.0)) * 0.5);
    }
    if ((flags & CURVATURE) != 0u) {
        c = c * diverging(curvature[p] / P.b.x);
    }
    outp[p] = vec4<f32>(c, 1.0);
}

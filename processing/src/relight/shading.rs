//! Shading: the reflectance models and the per-frame constants worked out
//! once, then applied a block of pixels at a time (the vectorised kernel).

use super::*;

pub(super) fn normalize(v: [f32; 3]) -> Option<[f32; 3]> {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n > 0.0 && n.is_finite()).then(|| [v[0] / n, v[1] / n, v[2] / n])
}

pub(super) fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Torrance-Sparrow reflected radiance per unit irradiance, view +z.
#[must_use]
pub fn torrance_sparrow(n: [f32; 3], l: [f32; 3], roughness: f32) -> f32 {
    let v = [0.0, 0.0, 1.0];
    let nl = dot(n, l);
    let nv = n[2];
    if nl <= 0.0 || nv <= 0.0 {
        return 0.0;
    }
    let Some(h) = normalize([l[0], l[1], l[2] + 1.0]) else {
        return 0.0;
    };
    let nh = dot(n, h).max(1e-6);
    let vh = dot(v, h).max(1e-6);
    let m2 = (roughness * roughness).max(1e-6);
    let cos2 = nh * nh;
    let tan2 = (1.0 - cos2) / cos2;
    let d = (-tan2 / m2).exp() / (std::f32::consts::PI * m2 * cos2 * cos2);
    let g = (2.0 * nh * nv / vh).min(2.0 * nh * nl / vh).min(1.0);
    let f0 = 0.04;
    let f = f0 + (1.0 - f0) * (1.0 - vh).powi(5);
    // BRDF x cos(theta_l): F D G / (4 (n.l)(n.v)) x (n.l).
    f * d * g / (4.0 * nv)
}

/// [`torrance_sparrow`] with the per-light constants taken out of the pixel loop.
#[derive(Debug, Clone, Copy)]
pub(super) struct SpecularLight {
    h: [f32; 3],
    /// 2 / (v.h), for the masking term.
    two_over_vh: f32,
    /// 1 / m².
    inv_m2: f32,
    /// F / (4 pi m²): every per-light constant of the term.
    k: f32,
}

impl SpecularLight {
    pub(super) fn new(l: [f32; 3], roughness: f32) -> Option<Self> {
        let h = normalize([l[0], l[1], l[2] + 1.0])?;
        let vh = h[2].max(1e-6);
        let f0 = 0.04;
        let fresnel = f0 + (1.0 - f0) * (1.0 - vh).powi(5);
        let m2 = (roughness * roughness).max(1e-6);
        Some(Self {
            h,
            two_over_vh: 2.0 / vh,
            inv_m2: 1.0 / m2,
            k: fresnel / (4.0 * std::f32::consts::PI * m2),
        })
    }

    /// Same value as `torrance_sparrow(n, l, roughness)`, given n.l, with
    /// two divisions instead of five.
    pub(super) fn eval(&self, n: [f32; 3], nl: f32) -> f32 {
        let nv = n[2];
        if nl <= 0.0 || nv <= 0.0 {
            return 0.0;
        }
        let nh = dot(n, self.h).max(1e-6);
        let cos2 = nh * nh;
        let r = 1.0 / cos2;
        // D = exp(-tan²/m²) / (pi m² cos⁴), tan² = (1 - cos²) / cos².
        let e = (-(1.0 - cos2) * r * self.inv_m2).exp();
        let g = (self.two_over_vh * nh * nv)
            .min(self.two_over_vh * nh * nl)
            .min(1.0);
        self.k * e * g * r * r / nv
    }
}

/// A frame's inputs with everything that is constant over its pixels
/// worked out once: normalised lights, specular constants, the sharpened
/// normals and the curvature map.
pub(super) struct Frame<'a> {
    normals: Cow<'a, [[f32; 3]]>,
    albedo: &'a [[f32; 3]],
    setup: &'a LightSetup,
    style: &'a Style,
    options: &'a StyleOptions,
    lights: Vec<([f32; 3], [f32; 3])>,
    specular: Vec<Option<SpecularLight>>,
    curvature: Option<(Vec<f32>, f32)>,
}

impl<'a> Frame<'a> {
    pub(super) fn new(
        maps: MapsRef<'a>,
        setup: &'a LightSetup,
        style: &'a Style,
        options: &'a StyleOptions,
        out_pixels: usize,
    ) -> Result<Self, RelightError> {
        let MapsRef {
            width,
            height,
            normals,
            albedo,
        } = maps;
        let pixels = width * height;
        if normals.len() != pixels || albedo.len() != pixels || out_pixels != pixels {
            return Err(RelightError::SizeMismatch {
                normals: normals.len(),
                albedo: albedo.len(),
                expected: pixels,
            });
        }
        if setup.lights.len() > MAX_LIGHTS {
            return Err(RelightError::TooManyLights(setup.lights.len()));
        }
        let lights: Vec<([f32; 3], [f32; 3])> = setup
            .lights
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let d = normalize(l.direction).ok_or(RelightError::BadLight(i))?;
                Ok((d, l.colour.map(|c| c * l.intensity)))
            })
            .collect::<Result<_, RelightError>>()?;
        // The view is fixed (+z) and the lights directional, so each light's
        // half vector and Fresnel term are constants of the frame.
        let specular: Vec<Option<SpecularLight>> = lights
            .iter()
            .map(|(l, _)| {
                style
                    .specular
                    .then(|| SpecularLight::new(*l, options.roughness))
                    .flatten()
            })
            .collect();
        let normals = sharpened(normals, width, height, style, options);
        let curvature = style
            .curvature
            .then(|| curvature_map(&normals, width, height, options));
        Ok(Self {
            normals,
            albedo,
            setup,
            style,
            options,
            lights,
            specular,
            curvature,
        })
    }

    /// Shades pixels `p0 .. p0 + out.len()`, at most [`BLOCK`] of them.
    pub(super) fn shade_block(&self, p0: usize, out: &mut [[f32; 3]]) {
        let style = self.style;
        if style.shading && !style.enhancement && !style.normals {
            // dry, wet, shaded, exaggerated (and times curvature): the live
            // view's styles, in the vectorised block kernel.
            Kernel {
                lights: &self.lights,
                specular: &self.specular,
                strength: self.options.strength,
                ambient: self.setup.ambient,
                inv_exaggeration: 1.0 / style.exaggeration.max(1.0),
                uniform_albedo: style.uniform_albedo.then_some(self.options.shaded_albedo),
                curvature: self.curvature.as_ref().map(|(h, scale)| (&h[..], *scale)),
            }
            .shade(&self.normals, self.albedo, p0, out);
        } else {
            for (i, o) in out.iter_mut().enumerate() {
                *o = self.shade_pixel(p0 + i);
            }
        }
    }

    pub(super) fn shade_pixel(&self, p: usize) -> [f32; 3] {
        let Some(n0) = normalize(self.normals[p]) else {
            return [0.0; 3];
        };
        let n = if self.style.exaggeration > 1.0 {
            normalize([n0[0], n0[1], n0[2] / self.style.exaggeration]).unwrap_or(n0)
        } else {
            n0
        };
        let a = if self.style.uniform_albedo {
            [self.options.shaded_albedo; 3]
        } else {
            self.albedo[p]
        };
        let mut c = if self.style.normals && !self.style.shading {
            [(n[0] + 1.0) / 2.0, (n[1] + 1.0) / 2.0, (n[2] + 1.0) / 2.0]
        } else if self.style.shading {
            let mut acc = [
                self.setup.ambient[0] * a[0],
                self.setup.ambient[1] * a[1],
                self.setup.ambient[2] * a[2],
            ];
            for (li, (l, e)) in self.lights.iter().enumerate() {
                let nl = dot(n, *l).max(0.0);
                if self.style.enhancement {
                    let h = normalize([l[0], l[1], l[2] + 1.0]).unwrap_or(*l);
                    let spec = self.options.enhancement_ks
                        * dot(n, h).max(0.0).powf(self.options.enhancement_exponent);
                    for k in 0..3 {
                        acc[k] += e[k] * (self.options.enhancement_kd * a[k] * nl + spec);
                    }
                } else {
                    let spec = match &self.specular[li] {
                        Some(sl) => self.options.strength * sl.eval(n, nl),
                        None => 0.0,
                    };
                    for k in 0..3 {
                        acc[k] += e[k] * (a[k] * nl + spec);
                    }
                }
            }
            acc
        } else {
            [1.0; 3]
        };
        if self.style.normals && self.style.shading {
            // Normals combined with shading: tint the shading by the normal colour.
            let t = [(n[0] + 1.0) / 2.0, (n[1] + 1.0) / 2.0, (n[2] + 1.0) / 2.0];
            c = [c[0] * t[0], c[1] * t[1], c[2] * t[2]];
        }
        if let Some((h, scale)) = &self.curvature {
            let m = diverging(h[p] / scale);
            c = [c[0] * m[0], c[1] * m[1], c[2] * m[2]];
        }
        c
    }
}

/// Entries of the linear-to-sRGB table of [`render_rgba8_into`]: fine
/// enough that the darkest steps (slope 12.92) are well under a level.
pub const SRGB_TABLE_SIZE: usize = 1 << 14;

pub(super) fn srgb_table() -> &'static [u8; SRGB_TABLE_SIZE] {
    static TABLE: std::sync::OnceLock<Box<[u8; SRGB_TABLE_SIZE]>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = Box::new([0u8; SRGB_TABLE_SIZE]);
        for (i, v) in t.iter_mut().enumerate() {
            *v = crate::maps::srgb8(i as f32 / (SRGB_TABLE_SIZE - 1) as f32);
        }
        t
    })
}

/// Blocks per rayon task: big enough that scheduling costs nothing.
pub(super) const BLOCKS_PER_TASK: usize = 16;

/// Pixels per block of the kernel: small enough for the block's
/// structure-of-arrays scratch to stay in L1.
pub(super) const BLOCK: usize = 64;

/// The per-frame constants of the lit styles without enhancement or normal
/// tinting, applied a block of pixels at a time in structure-of-arrays form
/// so that the compiler vectorises the per-light loops (the exponential of
/// the Beckmann term included, see [`exp_nonpositive`]).
pub(super) struct Kernel<'a> {
    lights: &'a [([f32; 3], [f32; 3])],
    specular: &'a [Option<SpecularLight>],
    strength: f32,
    ambient: [f32; 3],
    inv_exaggeration: f32,
    uniform_albedo: Option<f32>,
    curvature: Option<(&'a [f32], f32)>,
}

impl Kernel<'_> {
    /// Shades pixels `p0 .. p0 + out.len()` (at most [`BLOCK`]). The
    /// per-light loops always run over the whole block (the tail is zeros)
    /// so that they have a constant trip count and no bounds checks.
    pub(super) fn shade(
        &self,
        normals: &[[f32; 3]],
        albedo: &[[f32; 3]],
        p0: usize,
        out: &mut [[f32; 3]],
    ) {
        let m = out.len().min(BLOCK);
        let normals = &normals[p0..p0 + m];
        let albedo = &albedo[p0..p0 + m];
        let (mut nx, mut ny, mut nz) = ([0f32; BLOCK], [0f32; BLOCK], [0f32; BLOCK]);
        let mut valid = [false; BLOCK];
        for (i, n) in normals.iter().enumerate() {
            let [x, y, z] = *n;
            // normalize(nx, ny, nz / S) of the normalised normal is the same
            // as of the raw one, so one normalisation does both.
            let z = z * self.inv_exaggeration;
            let len2 = x * x + y * y + z * z;
            let ok = len2 > 0.0 && len2.is_finite();
            let inv = if ok { 1.0 / len2.sqrt() } else { 0.0 };
            nx[i] = if ok { x * inv } else { 0.0 };
            ny[i] = if ok { y * inv } else { 0.0 };
            nz[i] = if ok { z * inv } else { 0.0 };
            valid[i] = ok;
        }
        let mut inv_nz = [0f32; BLOCK];
        for i in 0..BLOCK {
            inv_nz[i] = 1.0 / nz[i].max(1e-6);
        }
        let (mut ar, mut ag, mut ab) = ([0f32; BLOCK], [0f32; BLOCK], [0f32; BLOCK]);
        for (i, a) in albedo.iter().enumerate() {
            let a = match self.uniform_albedo {
                Some(s) => [s; 3],
                None => *a,
            };
            ar[i] = a[0];
            ag[i] = a[1];
            ab[i] = a[2];
        }
        let mut r = [0f32; BLOCK];
        let mut g = [0f32; BLOCK];
        let mut b = [0f32; BLOCK];
        for i in 0..BLOCK {
            r[i] = self.ambient[0] * ar[i];
            g[i] = self.ambient[1] * ag[i];
            b[i] = self.ambient[2] * ab[i];
        }
        for (li, (l, e)) in self.lights.iter().enumerate() {
            match &self.specular[li] {
                Some(sl) => {
                    let k = self.strength * sl.k;
                    for i in 0..BLOCK {
                        let nl = (nx[i] * l[0] + ny[i] * l[1] + nz[i] * l[2]).max(0.0);
                        let nh = (nx[i] * sl.h[0] + ny[i] * sl.h[1] + nz[i] * sl.h[2]).max(1e-6);
                        let cos2 = nh * nh;
                        let rc = 1.0 / cos2;
                        let d = exp_nonpositive(-(1.0 - cos2) * rc * sl.inv_m2);
                        let masking = (sl.two_over_vh * nh * nz[i].min(nl)).min(1.0);
                        let spec = k * d * masking * rc * rc * inv_nz[i];
                        // Non-short-circuit `&`: a select, not a branch.
                        let spec = if (nl > 0.0) & (nz[i] > 0.0) {
                            spec
                        } else {
                            0.0
                        };
                        r[i] += e[0] * (ar[i] * nl + spec);
                        g[i] += e[1] * (ag[i] * nl + spec);
                        b[i] += e[2] * (ab[i] * nl + spec);
                    }
                }
                None => {
                    for i in 0..BLOCK {
                        let nl = (nx[i] * l[0] + ny[i] * l[1] + nz[i] * l[2]).max(0.0);
                        r[i] += e[0] * ar[i] * nl;
                        g[i] += e[1] * ag[i] * nl;
                        b[i] += e[2] * ab[i] * nl;
                    }
                }
            }
        }
        for (i, o) in out.iter_mut().enumerate().take(m) {
            let mut c = if valid[i] {
                [r[i], g[i], b[i]]
            } else {
                [0.0; 3]
            };
            if let Some((h, scale)) = self.curvature {
                let t = diverging(h[p0 + i] / scale);
                c = [c[0] * t[0], c[1] * t[1], c[2] * t[2]];
            }
            *o = c;
        }
    }
}

/// e^x for x <= 0, to 1e-6 relative for x > -10 (a few 1e-6 below), in plain arithmetic that the
/// compiler vectorises (`f32::exp` is a libm call per lane): 2^t =
/// 2^round(t) · 2^frac, the fraction by its Taylor series to the 7th term.
#[inline(always)]
pub(super) fn exp_nonpositive(x: f32) -> f32 {
    // Below 2^-126 the answer is 0 for our purposes (no subnormals).
    let t = (x * std::f32::consts::LOG2_E).clamp(-126.0, 0.0);
    // Round to nearest by the 1.5·2^23 trick (no SSE4.1 `round` needed).
    const MAGIC: f32 = 12_582_912.0;
    let n = (t + MAGIC) - MAGIC;
    let f = t - n;
    const LN2: f32 = std::f32::consts::LN_2;
    const C2: f32 = LN2 * LN2 / 2.0;
    const C3: f32 = C2 * LN2 / 3.0;
    const C4: f32 = C3 * LN2 / 4.0;
    const C5: f32 = C4 * LN2 / 5.0;
    const C6: f32 = C5 * LN2 / 6.0;
    let p = 1.0 + f * (LN2 + f * (C2 + f * (C3 + f * (C4 + f * (C5 + f * C6)))));
    // 2^n from the bits of n + MAGIC, whose low mantissa bits hold n + 2^22
    // (integer arithmetic on bits vectorises; a float-to-int cast does not).
    let n_bits = (n + MAGIC).to_bits().wrapping_sub(MAGIC.to_bits());
    let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
    p * scale
}

//! The CPU reference renderer: a tablet relit from its normal and albedo
//! maps under up to four lights, in the photorealistic and
//! non-photorealistic styles of the Portable Light Dome's viewer.
//!
//! Output is linear RGB (1 = the brightness of a white Lambertian surface
//! facing a light of intensity 1). Camera: orthographic, looking down -z, so
//! the view direction is +z.
//!
//! Styles (combine with `+`, e.g. `exaggerated:4+curvature`):
//! - `dry`: diffuse, Σ colour·intensity·albedo·max(0, n·l) + ambient·albedo;
//! - `wet`: dry plus Torrance-Sparrow specular (Beckmann facets, Schlick
//!   Fresnel, Cook-Torrance masking), `roughness` and `strength`;
//! - `shaded`: uniform albedo ([`StyleOptions::shaded_albedo`]);
//! - `exaggerated:S`: n* = normalize(nx, ny, nz / S), S >= 1, on shading
//!   with uniform albedo;
//! - `curvature`: mean curvature of the normal field on a diverging map
//!   (blue concave, white flat, red convex); alone, or multiplying shading;
//! - `normals`: (n + 1) / 2;
//! - `specular-enhancement`: RTIViewer's kd·albedo·(n·l) + ks·(n·h)^exponent;
//! - `unsharp`: unsharp masking of the normals before shading.

use std::borrow::Cow;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::maps::MapsRef;

/// Most lights a setup may hold.
pub const MAX_LIGHTS: usize = 4;

/// One virtual light.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Light {
    /// Toward the light, image frame; normalised on use.
    pub direction: [f32; 3],
    #[serde(default = "white")]
    pub colour: [f32; 3],
    #[serde(default = "one")]
    pub intensity: f32,
}

fn white() -> [f32; 3] {
    [1.0; 3]
}

fn one() -> f32 {
    1.0
}

/// Lights and ambient: what a view is lit by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LightSetup {
    pub lights: Vec<Light>,
    #[serde(default)]
    pub ambient: [f32; 3],
}

impl Default for LightSetup {
    /// The classic: one white light from the upper left, 45° up.
    fn default() -> Self {
        Self {
            lights: vec![light_at(135.0, 45.0)],
            ambient: [0.0; 3],
        }
    }
}

/// Tunables of the styles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StyleOptions {
    /// Beckmann RMS slope of `wet`.
    pub roughness: f32,
    /// Multiplies the specular term of `wet`.
    pub strength: f32,
    /// The albedo of `shaded` and `exaggerated`.
    pub shaded_albedo: f32,
    /// |mean curvature| (1/pixel) that reaches the ends of the colour map;
    /// 0 = the 98th percentile of the image's own.
    pub curvature_scale: f32,
    pub enhancement_kd: f32,
    pub enhancement_ks: f32,
    pub enhancement_exponent: f32,
    /// Box radius (pixels) of the unsharp mask, and its amount.
    pub unsharp_radius: usize,
    pub unsharp_amount: f32,
}

impl Default for StyleOptions {
    fn default() -> Self {
        Self {
            roughness: 0.3,
            strength: 1.0,
            shaded_albedo: 0.8,
            curvature_scale: 0.0,
            enhancement_kd: 0.4,
            enhancement_ks: 0.7,
            enhancement_exponent: 60.0,
            unsharp_radius: 4,
            unsharp_amount: 2.0,
        }
    }
}

/// A parsed style.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Style {
    pub uniform_albedo: bool,
    /// 1 = none.
    pub exaggeration: f32,
    pub specular: bool,
    pub curvature: bool,
    pub normals: bool,
    pub enhancement: bool,
    pub unsharp: bool,
    /// Whether anything is lit (curvature or normals alone are not).
    pub shading: bool,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RelightError {
    #[error("style {0:?} is not known; the styles are dry, wet, shaded, exaggerated:S, curvature, normals, specular-enhancement, unsharp, and combinations with +")]
    UnknownStyle(String),
    #[error("exaggeration {0:?} is not a number of at least 1 (as in exaggerated:4)")]
    BadExaggeration(String),
    #[error("{0} lights were given; at most {MAX_LIGHTS} are allowed")]
    TooManyLights(usize),
    #[error("light {0} has no direction (a zero or non-finite vector)")]
    BadLight(usize),
    #[error("the normal map has {normals} pixels, the albedo {albedo}, and the image {expected}")]
    SizeMismatch {
        normals: usize,
        albedo: usize,
        expected: usize,
    },
}

impl Style {
    /// Parses `dry`, `wet`, ..., and `+` combinations.
    pub fn parse(name: &str) -> Result<Self, RelightError> {
        let mut s = Self {
            uniform_albedo: false,
            exaggeration: 1.0,
            specular: false,
            curvature: false,
            normals: false,
            enhancement: false,
            unsharp: false,
            shading: false,
        };
        let mut lit = false;
        for part in name.split('+').map(str::trim) {
            let (head, arg) = part
                .split_once(':')
                .map_or((part, None), |(h, a)| (h, Some(a)));
            match (head.to_ascii_lowercase().as_str(), arg) {
                ("dry", None) => lit = true,
                ("wet", None) => {
                    lit = true;
                    s.specular = true;
                }
                ("shaded", None) => {
                    lit = true;
                    s.uniform_albedo = true;
                }
                ("exaggerated", a) => {
                    let text = a.unwrap_or("4");
                    let v: f32 = text
                        .parse()
                        .map_err(|_| RelightError::BadExaggeration(text.into()))?;
                    if !(v >= 1.0) || !v.is_finite() {
                        return Err(RelightError::BadExaggeration(text.into()));
                    }
                    lit = true;
                    s.uniform_albedo = true;
                    s.exaggeration = v;
                }
                ("curvature", None) => s.curvature = true,
                ("normals", None) => s.normals = true,
                ("specular-enhancement", None) => {
                    lit = true;
                    s.enhancement = true;
                }
                ("unsharp", None) => s.unsharp = true,
                _ => return Err(RelightError::UnknownStyle(name.into())),
            }
        }
        // `unsharp` alone sharpens a dry view.
        s.shading = lit || (!s.curvature && !s.normals);
        Ok(s)
    }
}

fn normalize(v: [f32; 3]) -> Option<[f32; 3]> {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n > 0.0 && n.is_finite()).then(|| [v[0] / n, v[1] / n, v[2] / n])
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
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
struct SpecularLight {
    h: [f32; 3],
    /// 2 / (v.h), for the masking term.
    two_over_vh: f32,
    /// 1 / m².
    inv_m2: f32,
    /// F / (4 pi m²): every per-light constant of the term.
    k: f32,
}

impl SpecularLight {
    fn new(l: [f32; 3], roughness: f32) -> Option<Self> {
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
    fn eval(&self, n: [f32; 3], nl: f32) -> f32 {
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

/// Mean curvature (1/pixel) of the surface whose normals these are: half
/// the divergence of the normals' (x, y) components, y up. Positive convex.
#[must_use]
pub fn mean_curvature(normals: &[[f32; 3]], width: usize, height: usize) -> Vec<f32> {
    let at = |x: usize, y: usize| normals[y * width + x];
    (0..width * height)
        .into_par_iter()
        .map(|p| {
            let (x, y) = (p % width, p / width);
            let (x0, x1) = (x.saturating_sub(1), (x + 1).min(width - 1));
            let (y0, y1) = (y.saturating_sub(1), (y + 1).min(height - 1));
            let dx = (at(x1, y)[0] - at(x0, y)[0]) / (x1 - x0).max(1) as f32;
            // Rows run down, y runs up.
            let dy = (at(x, y0)[1] - at(x, y1)[1]) / (y1 - y0).max(1) as f32;
            let h = 0.5 * (dx + dy);
            if h.is_finite() {
                h
            } else {
                0.0
            }
        })
        .collect()
}

/// The mean curvature and the magnitude that reaches the colour map's ends
/// ([`StyleOptions::curvature_scale`], or the 98th percentile of |H|).
#[must_use]
pub fn curvature_map(
    normals: &[[f32; 3]],
    width: usize,
    height: usize,
    options: &StyleOptions,
) -> (Vec<f32>, f32) {
    let h = mean_curvature(normals, width, height);
    let scale = if options.curvature_scale > 0.0 {
        options.curvature_scale
    } else {
        let mut mags: Vec<f32> = h.iter().map(|v| v.abs()).filter(|v| *v > 0.0).collect();
        mags.sort_by(f32::total_cmp);
        mags.get(mags.len() * 98 / 100)
            .copied()
            .unwrap_or(1.0)
            .max(1e-6)
    };
    (h, scale)
}

/// The normals as the style shades them: unsharp-masked when it asks.
fn sharpened<'a>(
    normals: &'a [[f32; 3]],
    width: usize,
    height: usize,
    style: &Style,
    options: &StyleOptions,
) -> Cow<'a, [[f32; 3]]> {
    if style.unsharp && options.unsharp_radius > 0 {
        let blurred = box_blur_normals(normals, width, height, options.unsharp_radius);
        let k = options.unsharp_amount;
        Cow::Owned(
            normals
                .par_iter()
                .zip(&blurred)
                .map(|(n, b)| {
                    normalize([
                        n[0] + k * (n[0] - b[0]),
                        n[1] + k * (n[1] - b[1]),
                        n[2] + k * (n[2] - b[2]),
                    ])
                    .unwrap_or(*n)
                })
                .collect::<Vec<_>>(),
        )
    } else {
        Cow::Borrowed(normals)
    }
}

/// How to render a view in bands of rows and get the whole view's pixels:
/// the options with every whole-image statistic fixed (the curvature
/// colour scale), and the rows of neighbours a band needs on each side.
#[must_use]
pub fn band_options(
    normals: &[[f32; 3]],
    width: usize,
    height: usize,
    style: &Style,
    options: &StyleOptions,
) -> (StyleOptions, usize) {
    let mut fixed = *options;
    if style.curvature && !(options.curvature_scale > 0.0) {
        let n = sharpened(normals, width, height, style, options);
        fixed.curvature_scale = curvature_map(&n, width, height, options).1;
    }
    // Curvature reads one neighbour; the unsharp mask its box radius.
    let halo = 1 + if style.unsharp {
        options.unsharp_radius
    } else {
        0
    };
    (fixed, halo)
}

/// Diverging colour map: -1 blue, 0 white, +1 red.
#[must_use]
pub fn diverging(t: f32) -> [f32; 3] {
    let t = t.clamp(-1.0, 1.0);
    if t >= 0.0 {
        [1.0, 1.0 - 0.85 * t, 1.0 - 0.85 * t]
    } else {
        [1.0 + 0.85 * t, 1.0 + 0.55 * t, 1.0]
    }
}

fn box_blur_normals(normals: &[[f32; 3]], width: usize, height: usize, r: usize) -> Vec<[f32; 3]> {
    let r = r as isize;
    (0..width * height)
        .into_par_iter()
        .map(|p| {
            let (x, y) = ((p % width) as isize, (p / width) as isize);
            let mut acc = [0.0f32; 3];
            let mut k = 0.0f32;
            for yy in (y - r).max(0)..=(y + r).min(height as isize - 1) {
                for xx in (x - r).max(0)..=(x + r).min(width as isize - 1) {
                    let n = normals[yy as usize * width + xx as usize];
                    if n[0].is_finite() {
                        acc = [acc[0] + n[0], acc[1] + n[1], acc[2] + n[2]];
                        k += 1.0;
                    }
                }
            }
            if k > 0.0 {
                acc.map(|c| c / k)
            } else {
                normals[p]
            }
        })
        .collect()
}

/// A frame's inputs with everything that is constant over its pixels
/// worked out once: normalised lights, specular constants, the sharpened
/// normals and the curvature map.
struct Frame<'a> {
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
    fn new(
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
    fn shade_block(&self, p0: usize, out: &mut [[f32; 3]]) {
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

    fn shade_pixel(&self, p: usize) -> [f32; 3] {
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

/// Renders the view into `out` (`width * height`, linear RGB). Undefined
/// pixels (NaN normals) come out black.
pub fn render_into(
    maps: MapsRef<'_>,
    setup: &LightSetup,
    style: &Style,
    options: &StyleOptions,
    out: &mut [[f32; 3]],
) -> Result<(), RelightError> {
    let frame = Frame::new(maps, setup, style, options, out.len())?;
    out.par_chunks_mut(BLOCK * BLOCKS_PER_TASK)
        .enumerate()
        .for_each(|(c, chunk)| {
            for (b, block) in chunk.chunks_mut(BLOCK).enumerate() {
                frame.shade_block((c * BLOCKS_PER_TASK + b) * BLOCK, block);
            }
        });
    Ok(())
}

/// Renders the view straight to 8-bit sRGB RGBA (alpha 255), `4 * width *
/// height` bytes: what a screen texture or a PNG wants, in one pass and
/// without a linear frame in memory. The encoding is a table of
/// [`SRGB_TABLE_SIZE`] entries, within one level of [`crate::maps::srgb8`].
pub fn render_rgba8_into(
    maps: MapsRef<'_>,
    setup: &LightSetup,
    style: &Style,
    options: &StyleOptions,
    out: &mut [u8],
) -> Result<(), RelightError> {
    if !out.len().is_multiple_of(4) {
        return Err(RelightError::SizeMismatch {
            normals: maps.normals.len(),
            albedo: maps.albedo.len(),
            expected: maps.width * maps.height,
        });
    }
    let frame = Frame::new(maps, setup, style, options, out.len() / 4)?;
    let table = srgb_table();
    out.par_chunks_mut(4 * BLOCK * BLOCKS_PER_TASK)
        .enumerate()
        .for_each(|(c, chunk)| {
            let mut linear = [[0f32; 3]; BLOCK];
            for (b, bytes) in chunk.chunks_mut(4 * BLOCK).enumerate() {
                let block = &mut linear[..bytes.len() / 4];
                frame.shade_block((c * BLOCKS_PER_TASK + b) * BLOCK, block);
                for (px, rgb) in bytes.chunks_exact_mut(4).zip(block.iter()) {
                    for k in 0..3 {
                        // `as usize` saturates and maps NaN to 0.
                        let i =
                            (rgb[k].clamp(0.0, 1.0) * (SRGB_TABLE_SIZE - 1) as f32 + 0.5) as usize;
                        px[k] = table[i.min(SRGB_TABLE_SIZE - 1)];
                    }
                    px[3] = 255;
                }
            }
        });
    Ok(())
}

/// Entries of the linear-to-sRGB table of [`render_rgba8_into`]: fine
/// enough that the darkest steps (slope 12.92) are well under a level.
pub const SRGB_TABLE_SIZE: usize = 1 << 14;

fn srgb_table() -> &'static [u8; SRGB_TABLE_SIZE] {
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
const BLOCKS_PER_TASK: usize = 16;

/// Pixels per block of the kernel: small enough for the block's
/// structure-of-arrays scratch to stay in L1.
const BLOCK: usize = 64;

/// The per-frame constants of the lit styles without enhancement or normal
/// tinting, applied a block of pixels at a time in structure-of-arrays form
/// so that the compiler vectorises the per-light loops (the exponential of
/// the Beckmann term included, see [`exp_nonpositive`]).
struct Kernel<'a> {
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
    fn shade(&self, normals: &[[f32; 3]], albedo: &[[f32; 3]], p0: usize, out: &mut [[f32; 3]]) {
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
fn exp_nonpositive(x: f32) -> f32 {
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

/// Renders the view (see [`render_into`]).
pub fn render(
    maps: MapsRef<'_>,
    setup: &LightSetup,
    style: &Style,
    options: &StyleOptions,
) -> Result<Vec<[f32; 3]>, RelightError> {
    let mut out = vec![[0.0; 3]; maps.width * maps.height];
    render_into(maps, setup, style, options, &mut out)?;
    Ok(out)
}

#[cfg(test)]
mod band_tests {
    use super::*;

    #[test]
    fn every_style_rendered_in_bands_equals_the_whole_view() {
        let (w, h) = (37, 29);
        let normals: Vec<[f32; 3]> = (0..w * h)
            .map(|p| {
                let (x, y) = ((p % w) as f32 - 18.0, (p / w) as f32 - 14.0);
                normalize([0.03 * x + 0.2 * (0.4 * y).sin(), 0.04 * y, 1.0])
                    .unwrap_or([0.0, 0.0, 1.0])
            })
            .collect();
        let albedo: Vec<[f32; 3]> = (0..w * h)
            .map(|p| [0.3 + (p % 7) as f32 * 0.05, 0.5, 0.6])
            .collect();
        let setup = LightSetup {
            lights: vec![Light {
                direction: [0.5, 0.3, 0.8],
                colour: [1.0, 0.9, 0.8],
                intensity: 1.5,
            }],
            ambient: [0.05; 3],
        };
        let options = StyleOptions::default();
        for name in [
            "dry",
            "wet",
            "shaded",
            "exaggerated:4",
            "curvature",
            "exaggerated:3+curvature",
            "normals",
            "specular-enhancement",
            "unsharp",
            "unsharp+curvature",
        ] {
            let style = Style::parse(name).unwrap();
            let whole = render(
                MapsRef::new(&normals, &albedo, w, h),
                &setup,
                &style,
                &options,
            )
            .unwrap();
            let (fixed, halo) = band_options(&normals, w, h, &style, &options);
            for rows in [1, 4, 10] {
                let mut y = 0;
                while y < h {
                    let end = (y + rows).min(h);
                    let (r0, r1) = (y.saturating_sub(halo), (end + halo).min(h));
                    let band = render(
                        MapsRef::new(
                            &normals[r0 * w..r1 * w],
                            &albedo[r0 * w..r1 * w],
                            w,
                            r1 - r0,
                        ),
                        &setup,
                        &style,
                        &fixed,
                    )
                    .unwrap();
                    for yy in y..end {
                        for x in 0..w {
                            let a = whole[yy * w + x];
                            let b = band[(yy - r0) * w + x];
                            for c in 0..3 {
                                assert!(
                                    (a[c] - b[c]).abs() <= 1e-6 * a[c].abs().max(1.0),
                                    "{name}, bands of {rows}: pixel ({x}, {yy}) {a:?} vs {b:?}"
                                );
                            }
                        }
                    }
                    y = end;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_light(d: [f32; 3]) -> LightSetup {
        LightSetup {
            lights: vec![Light {
                direction: d,
                colour: [1.0, 0.5, 0.25],
                intensity: 2.0,
            }],
            ambient: [0.0; 3],
        }
    }

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    const N: [[f32; 3]; 2] = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]];
    const A: [[f32; 3]; 2] = [[0.5, 0.5, 0.5], [0.2, 0.4, 0.8]];

    #[test]
    fn dry_is_colour_intensity_albedo_cosine_plus_ambient() {
        let mut setup = one_light([0.6, 0.0, 0.8]);
        setup.ambient = [0.1, 0.1, 0.1];
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &setup,
            &Style::parse("dry").expect("style"),
            &StyleOptions::default(),
        )
        .expect("render");
        // pixel 0: n.l = 0.8; pixel 1: n.l = 0.36 + 0.64 = 1.
        assert!(
            close(
                out[0],
                [
                    2.0 * 0.5 * 0.8 + 0.05,
                    1.0 * 0.5 * 0.8 + 0.05,
                    0.5 * 0.5 * 0.8 + 0.05
                ]
            ),
            "{:?}",
            out[0]
        );
        assert!(
            close(
                out[1],
                [2.0 * 0.2 + 0.02, 1.0 * 0.4 + 0.04, 0.5 * 0.8 + 0.08]
            ),
            "{:?}",
            out[1]
        );
    }

    #[test]
    fn light_behind_the_surface_gives_only_ambient() {
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &one_light([-0.6, 0.0, -0.8]),
            &Style::parse("dry").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        assert_eq!(out, vec![[0.0; 3]; 2]);
    }

    #[test]
    fn shaded_uses_uniform_albedo() {
        let setup = LightSetup {
            lights: vec![Light {
                direction: [0.0, 0.0, 1.0],
                colour: [1.0; 3],
                intensity: 1.0,
            }],
            ambient: [0.0; 3],
        };
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &setup,
            &Style::parse("shaded").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        assert!(
            close(out[0], [0.8; 3]) && close(out[1], [0.8 * 0.8; 3]),
            "{out:?}"
        );
    }

    #[test]
    fn exaggeration_divides_nz() {
        let setup = LightSetup {
            lights: vec![Light {
                direction: [1.0, 0.0, 0.0],
                colour: [1.0; 3],
                intensity: 1.0,
            }],
            ambient: [0.0; 3],
        };
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &setup,
            &Style::parse("exaggerated:4").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        // n* = normalize(0.6, 0, 0.2): x = 0.6 / sqrt(0.4) = 0.9487.
        let x = 0.6 / (0.36f32 + 0.04).sqrt();
        assert!(close(out[1], [0.8 * x; 3]), "{:?}", out[1]);
        assert!(close(out[0], [0.0; 3]), "a flat pixel stays flat");
        assert!(Style::parse("exaggerated:0.5").is_err());
    }

    #[test]
    fn the_fast_exponential_matches_the_library_one() {
        // Near 0, where the Beckmann term matters, to 1e-6; further out the
        // rounding of x·log2(e) itself costs a few 1e-6.
        let (mut near, mut far) = (0f32, 0f32);
        for k in 0..=200_000 {
            let x = -90.0 * k as f32 / 200_000.0;
            let (fast, exact) = (exp_nonpositive(x), x.exp());
            if exact > 1e-30 {
                let e = (fast - exact).abs() / exact;
                if x > -10.0 {
                    near = near.max(e);
                } else {
                    far = far.max(e);
                }
            } else {
                assert!(fast < 1e-29, "{x}: {fast}");
            }
        }
        assert!(
            near < 1e-6 && far < 1e-5,
            "worst relative errors {near}, {far}"
        );
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    /// The block kernel against the per-pixel formula written out with
    /// [`torrance_sparrow`], on an image whose size is not a multiple of
    /// the block, with undefined pixels and normals facing away.
    #[test]
    fn the_block_kernel_matches_the_formula_on_every_pixel() {
        let (w, h) = (67, 3);
        let mut normals = Vec::new();
        let mut albedo = Vec::new();
        for p in 0..w * h {
            let t = p as f32 * 0.37;
            let n = [
                0.9 * t.sin(),
                0.9 * (1.3 * t).cos(),
                0.2 + (0.7 * t).cos().abs(),
            ];
            normals.push(match p % 29 {
                5 => [f32::NAN; 3],
                11 => [0.0; 3],
                17 => [0.3, 0.2, -0.5],
                _ => n,
            });
            albedo.push([
                0.2 + 0.5 * (p % 7) as f32 / 7.0,
                0.6,
                0.3 + 0.1 * (p % 3) as f32,
            ]);
        }
        let setup = LightSetup {
            lights: vec![
                Light {
                    direction: [-0.6, 0.5, 0.62],
                    colour: [1.0, 0.9, 0.8],
                    intensity: 0.7,
                },
                Light {
                    direction: [0.6, 0.5, 0.62],
                    colour: [0.8, 0.9, 1.0],
                    intensity: 0.5,
                },
                Light {
                    direction: [0.1, -0.9, 0.2],
                    colour: [1.0, 0.8, 0.7],
                    intensity: 1.5,
                },
                Light {
                    direction: [0.0, 0.0, 1.0],
                    colour: [1.0; 3],
                    intensity: 0.3,
                },
            ],
            ambient: [0.05, 0.04, 0.03],
        };
        let opts = StyleOptions {
            roughness: 0.25,
            strength: 1.7,
            ..StyleOptions::default()
        };
        for name in ["wet", "dry", "exaggerated:3", "shaded+wet"] {
            let style = Style::parse(name).expect("style");
            let out = render(MapsRef::new(&normals, &albedo, w, h), &setup, &style, &opts)
                .expect("render");
            for p in 0..w * h {
                let expected = match normalize(normals[p]) {
                    None => [0.0; 3],
                    Some(n) => {
                        let n = normalize([n[0], n[1], n[2] / style.exaggeration]).expect("n");
                        let a = if style.uniform_albedo {
                            [opts.shaded_albedo; 3]
                        } else {
                            albedo[p]
                        };
                        let mut c = [0.0; 3];
                        for k in 0..3 {
                            c[k] = setup.ambient[k] * a[k];
                        }
                        for l in &setup.lights {
                            let d = normalize(l.direction).expect("l");
                            let nl = dot(n, d).max(0.0);
                            let spec = if style.specular {
                                opts.strength * torrance_sparrow(n, d, opts.roughness)
                            } else {
                                0.0
                            };
                            for k in 0..3 {
                                c[k] += l.colour[k] * l.intensity * (a[k] * nl + spec);
                            }
                        }
                        c
                    }
                };
                for k in 0..3 {
                    let tol = 1e-5 * (1.0 + expected[k].abs());
                    assert!(
                        (out[p][k] - expected[k]).abs() <= tol,
                        "{name}, pixel {p}, channel {k}: {} vs {}",
                        out[p][k],
                        expected[k]
                    );
                }
            }
            // The 8-bit path is the same frame, encoded within one level.
            let mut rgba = vec![0u8; 4 * w * h];
            render_rgba8_into(
                MapsRef::new(&normals, &albedo, w, h),
                &setup,
                &style,
                &opts,
                &mut rgba,
            )
            .expect("rgba");
            for p in 0..w * h {
                for k in 0..3 {
                    let exact = crate::maps::srgb8(out[p][k]);
                    assert!(
                        rgba[4 * p + k].abs_diff(exact) <= 1,
                        "{name}, pixel {p}: {} vs {exact}",
                        rgba[4 * p + k]
                    );
                }
                assert_eq!(rgba[4 * p + 3], 255);
            }
        }
    }

    #[test]
    fn the_8_bit_path_checks_its_buffer() {
        let style = Style::parse("normals").expect("style");
        let mut short = vec![0u8; 7];
        assert!(render_rgba8_into(
            MapsRef::new(&N, &A, 2, 1),
            &LightSetup::default(),
            &style,
            &StyleOptions::default(),
            &mut short
        )
        .is_err());
        let mut rgba = vec![0u8; 8];
        render_rgba8_into(
            MapsRef::new(&N, &A, 2, 1),
            &LightSetup::default(),
            &style,
            &StyleOptions::default(),
            &mut rgba,
        )
        .expect("normals");
        // (n + 1) / 2 of +z is (0.5, 0.5, 1): sRGB 188, 188, 255.
        assert_eq!(&rgba[..4], &[188, 188, 255, 255]);
    }

    #[test]
    fn wet_adds_the_torrance_sparrow_term() {
        let setup = LightSetup {
            lights: vec![Light {
                direction: [0.0, 0.0, 1.0],
                colour: [1.0; 3],
                intensity: 1.0,
            }],
            ambient: [0.0; 3],
        };
        let opts = StyleOptions {
            roughness: 0.3,
            strength: 1.0,
            ..StyleOptions::default()
        };
        let out = render(
            MapsRef::new(&N[..1], &A[..1], 1, 1),
            &setup,
            &Style::parse("wet").expect("s"),
            &opts,
        )
        .expect("r");
        // Mirror geometry: h = n = v = l; D = 1/(pi m^2), G = 1, F = 0.04; / (4 n.v).
        let spec = 0.04 / (std::f32::consts::PI * 0.09) / 4.0;
        assert!(
            close(out[0], [0.5 + spec; 3]),
            "{:?} vs {}",
            out[0],
            0.5 + spec
        );
    }

    #[test]
    fn normals_style_maps_to_half_plus_half() {
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &LightSetup::default(),
            &Style::parse("normals").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        assert!(
            close(out[0], [0.5, 0.5, 1.0]) && close(out[1], [0.8, 0.5, 0.9]),
            "{out:?}"
        );
    }

    #[test]
    fn curvature_is_red_on_a_dome_and_blue_in_a_pit() {
        let (w, h) = (21usize, 21usize);
        let sphere = |sign: f32| -> Vec<[f32; 3]> {
            (0..w * h)
                .map(|p| {
                    let (x, y) = ((p % w) as f32 - 10.0, 10.0 - (p / w) as f32);
                    let r = 30.0f32;
                    let z = (r * r - x * x - y * y).sqrt();
                    [sign * x / r, sign * y / r, z / r]
                })
                .collect()
        };
        let albedo = vec![[1.0; 3]; w * h];
        let style = Style::parse("curvature").expect("s");
        let dome = render(
            MapsRef::new(&sphere(1.0), &albedo, w, h),
            &LightSetup::default(),
            &style,
            &StyleOptions {
                curvature_scale: 1.0 / 30.0,
                ..StyleOptions::default()
            },
        )
        .expect("r");
        let pit = render(
            MapsRef::new(&sphere(-1.0), &albedo, w, h),
            &LightSetup::default(),
            &style,
            &StyleOptions {
                curvature_scale: 1.0 / 30.0,
                ..StyleOptions::default()
            },
        )
        .expect("r");
        let c = 10 * w + 10;
        // Mean curvature of a sphere of radius 30 is 1/30: the end of the map.
        assert!(close(dome[c], diverging(1.0)), "{:?}", dome[c]);
        assert!(close(pit[c], diverging(-1.0)), "{:?}", pit[c]);
    }

    #[test]
    fn combinations_multiply() {
        let style = Style::parse("exaggerated:2+curvature").expect("s");
        assert!(style.curvature && style.shading && style.exaggeration == 2.0);
        assert!(Style::parse("dry+glitter").is_err());
        assert!(Style::parse("").is_err());
    }

    #[test]
    fn undefined_pixels_are_black_and_sizes_are_checked() {
        let n = [[f32::NAN; 3]];
        let out = render(
            MapsRef::new(&n, &A[..1], 1, 1),
            &LightSetup::default(),
            &Style::parse("dry").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        assert_eq!(out[0], [0.0; 3]);
        assert!(render(
            MapsRef::new(&N, &A[..1], 2, 1),
            &LightSetup::default(),
            &Style::parse("dry").expect("s"),
            &StyleOptions::default()
        )
        .is_err());
        let five = LightSetup {
            lights: vec![LightSetup::default().lights[0]; 5],
            ambient: [0.0; 3],
        };
        assert_eq!(
            render(
                MapsRef::new(&N, &A, 2, 1),
                &five,
                &Style::parse("dry").expect("s"),
                &StyleOptions::default()
            ),
            Err(RelightError::TooManyLights(5))
        );
    }
}

/// A named, reusable light setup (JSON), as the kiosk saves them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preset {
    /// `"wedgelight-light-preset"`.
    pub format: String,
    pub version: u32,
    pub name: String,
    pub setup: LightSetup,
}

pub const PRESET_FORMAT: &str = "wedgelight-light-preset";

impl Preset {
    #[must_use]
    pub fn new(name: &str, setup: LightSetup) -> Self {
        Self {
            format: PRESET_FORMAT.into(),
            version: 1,
            name: name.into(),
            setup,
        }
    }

    /// Parses a preset file's text; the message says what is wrong.
    pub fn from_json(text: &str) -> Result<Self, String> {
        let p: Self =
            serde_json::from_str(text).map_err(|e| format!("it is not a light preset ({e})"))?;
        if p.format != PRESET_FORMAT || p.version != 1 {
            return Err(format!(
                "it is a {:?} version {} file, not a {PRESET_FORMAT} version 1",
                p.format, p.version
            ));
        }
        if p.setup.lights.len() > MAX_LIGHTS {
            return Err(format!(
                "it has {} lights; at most {MAX_LIGHTS} are allowed",
                p.setup.lights.len()
            ));
        }
        if let Some(i) = p
            .setup
            .lights
            .iter()
            .position(|l| normalize(l.direction).is_none())
        {
            return Err(format!("its light {i} has no direction"));
        }
        Ok(p)
    }

    #[must_use]
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

fn light_at(azimuth_deg: f32, elevation_deg: f32) -> Light {
    let (a, e) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    Light {
        direction: [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()],
        colour: [1.0; 3],
        intensity: 1.0,
    }
}

/// The built-in presets: raking light (15° up) from each quadrant, overhead,
/// and the classic upper-left light (45° up).
#[must_use]
pub fn builtin_presets() -> Vec<Preset> {
    let one = |name: &str, l: Light| {
        Preset::new(
            name,
            LightSetup {
                lights: vec![l],
                ambient: [0.0; 3],
            },
        )
    };
    vec![
        one("upper-left", light_at(135.0, 45.0)),
        one("overhead", light_at(0.0, 90.0)),
        one("raking-upper-left", light_at(135.0, 15.0)),
        one("raking-upper-right", light_at(45.0, 15.0)),
        one("raking-lower-left", light_at(225.0, 15.0)),
        one("raking-lower-right", light_at(315.0, 15.0)),
    ]
}

#[cfg(test)]
mod preset_tests {
    use super::*;

    #[test]
    fn presets_round_trip_and_bad_ones_are_refused() {
        for p in builtin_presets() {
            assert_eq!(Preset::from_json(&p.to_json()).as_ref(), Ok(&p));
        }
        let upper_left = &builtin_presets()[0].setup.lights[0].direction;
        assert!(
            upper_left[0] < 0.0 && upper_left[1] > 0.0,
            "upper left: -x, +y"
        );
        assert!(Preset::from_json("{}").is_err());
        let mut p = builtin_presets()[0].clone();
        p.setup.lights = vec![p.setup.lights[0]; 5];
        assert!(Preset::from_json(&p.to_json())
            .expect_err("five")
            .contains("at most 4"));
    }
}

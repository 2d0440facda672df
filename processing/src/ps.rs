//! Photometric stereo: per-pixel normal and albedo from one image per light.
//!
//! Model (Lambertian, directional lights): `I_jc = e_jc f_j(x, y) rho_c (l_j . n)`,
//! with `e_jc` the light's calibrated RGB intensity and `f_j` its spatial
//! fall-off. Dividing by `e_jc f_j` and averaging the channels gives one
//! grey measurement per light, `g_j = l_j . G` with `G = rho n`, solved by
//! least squares; the albedo is then fitted per channel along the normal.
//!
//! Two solvers, with the ids the CLI and plugins use:
//! - [`SolverId::L2`] (`ps-l2`): ordinary least squares over every
//!   measurement that is not saturated (the Woodham baseline).
//! - [`SolverId::Robust`] (`ps-robust`): the Portable Light Dome's method. A
//!   window keeps measurements between a shadow floor and the saturation
//!   level; least squares; residuals; keep the small-residual lights;
//!   re-solve; until the inlier set stops changing. The window follows each
//!   pixel's own data (a fraction of its bright lights), not fixed 10..240
//!   levels, so dark 16-bit captures and any exposure work unchanged.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::calibration::LightCalibration;
use crate::geometry::Vec3;
use crate::progress::Progress;
use crate::stack::{ImageStack, StackData, TILE_PIXELS};

/// A solver id, as given to `--solver`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SolverId {
    #[serde(rename = "ps-l2")]
    L2,
    #[serde(rename = "ps-robust")]
    Robust,
}

impl SolverId {
    #[must_use]
    pub fn id(self) -> &'static str {
        match self {
            Self::L2 => "ps-l2",
            Self::Robust => "ps-robust",
        }
    }

    #[must_use]
    pub fn from_id(id: &str) -> Option<Self> {
        match id {
            "ps-l2" => Some(Self::L2),
            "ps-robust" => Some(Self::Robust),
            _ => None,
        }
    }
}

/// Tuning of the robust solver. The defaults suit domes of 30 to 300 LEDs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RobustOptions {
    /// Shadow floor as a fraction of the pixel's bright level (its 90th
    /// percentile over lights). Plays the role of the paper's I_low = 10/255.
    pub shadow_fraction: f32,
    /// Inliers have |residual| <= `residual_sigmas` x the robust residual scale.
    pub residual_sigmas: f32,
    /// The residual scale never drops below this fraction of |G|, so that
    /// near-perfect data does not reject its own quantisation noise.
    pub min_scale_fraction: f32,
    pub max_iterations: u32,
}

impl Default for RobustOptions {
    fn default() -> Self {
        Self {
            shadow_fraction: 0.05,
            residual_sigmas: 3.0,
            min_scale_fraction: 0.004,
            max_iterations: 10,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PsOptions {
    pub solver: SolverId,
    pub robust: RobustOptions,
}

impl Default for PsOptions {
    fn default() -> Self {
        Self {
            solver: SolverId::Robust,
            robust: RobustOptions::default(),
        }
    }
}

/// What goes into a solve.
#[derive(Debug, Clone, Copy)]
pub struct PsInput<'a> {
    pub stack: &'a ImageStack,
    /// One unit direction per image, image frame.
    pub directions: &'a [Vec3],
    /// Per-light intensities and fall-off; `None` treats all lights as equal.
    pub calibration: Option<&'a LightCalibration>,
    /// Row-major, `true` = solve this pixel; `None` solves every pixel.
    pub mask: Option<&'a [bool]>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PsError {
    #[error("there are {lights} light directions for {images} images; each image needs exactly one light")]
    LightCountMismatch { lights: usize, images: usize },
    #[error("photometric stereo needs at least 3 lights, got {0}")]
    TooFewLights(usize),
    #[error("the mask is {found} pixels but the images are {expected}")]
    MaskSize { found: usize, expected: usize },
    #[error("the calibration has {calibrated} lights but there are {lights} images")]
    CalibrationCount { calibrated: usize, lights: usize },
    #[error("cancelled")]
    Cancelled,
}

/// Per-pixel results, row-major. Undefined pixels hold NaN normals and albedo.
#[derive(Debug, Clone)]
pub struct PsResult {
    pub width: usize,
    pub height: usize,
    pub solver: SolverId,
    /// Unit normals, image frame; NaN where undefined.
    pub normals: Vec<[f32; 3]>,
    /// Linear albedo per channel (grey stacks repeat it); NaN where undefined.
    pub albedo: Vec<[f32; 3]>,
    /// Lights used in the final fit.
    pub inliers: Vec<u16>,
    /// RMS residual of the inliers relative to |G| (dimensionless); NaN where undefined.
    pub residual: Vec<f32>,
    pub stats: PsStats,
}

/// Summary for `report.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PsStats {
    pub pixels: usize,
    /// Pixels outside the mask (not attempted).
    pub masked_out: usize,
    pub solved: usize,
    /// Inside the mask, but fewer than three usable lights or an ill-posed fit.
    pub undefined: usize,
    pub inliers_mean: f64,
    pub inliers_min: u32,
    pub inliers_max: u32,
    /// Share of solved pixels whose inlier fraction falls in each tenth [0,0.1), ..., [0.9,1.0].
    pub inlier_fraction_histogram: [f64; 10],
    pub residual_median: f64,
    /// Lights rejected as saturated, summed over solved pixels.
    pub saturated_samples: u64,
}

impl PsResult {
    #[must_use]
    pub fn is_defined(&self, pixel: usize) -> bool {
        !self.normals[pixel][0].is_nan()
    }

    /// Mask of solved pixels, row-major.
    #[must_use]
    pub fn defined_mask(&self) -> Vec<bool> {
        self.normals.iter().map(|n| !n[0].is_nan()).collect()
    }
}

/// Everything about the lights a pixel needs, laid out for the inner loop.
struct Lighting {
    lx: Vec<f32>,
    ly: Vec<f32>,
    lz: Vec<f32>,
    /// 1 / e_jc, `[light * channels + c]`.
    inv_rgb: Vec<f32>,
    /// Fall-off polynomial coefficients, `[light * 6 + k]`, or empty.
    falloff: Vec<f32>,
}

#[derive(Default)]
struct Scratch {
    /// Calibrated per-channel values `[light * C + c]`.
    v: Vec<f32>,
    /// Calibrated grey value per light.
    g: Vec<f32>,
    usable: Vec<bool>,
    inlier: Vec<bool>,
    /// The inlier set of the last successful fit.
    saved: Vec<bool>,
    tmp: Vec<f32>,
}

struct PixelOut {
    normal: [f32; 3],
    albedo: [f32; 3],
    inliers: u16,
    residual: f32,
    saturated: u32,
}

const UNDEFINED: PixelOut = PixelOut {
    normal: [f32::NAN; 3],
    albedo: [f32::NAN; 3],
    inliers: 0,
    residual: f32::NAN,
    saturated: 0,
};

/// Solves every pixel of the stack. Pure and deterministic: the same input
/// gives bit-identical output for any thread count.
pub fn solve(input: &PsInput<'_>, options: &PsOptions, progress: &Progress<'_>) -> Result<PsResult, PsError> {
    let stack = input.stack;
    let n_lights = stack.len();
    if input.directions.len() != n_lights {
        return Err(PsError::LightCountMismatch {
            lights: input.directions.len(),
            images: n_lights,
        });
    }
    if n_lights < 3 {
        return Err(PsError::TooFewLights(n_lights));
    }
    let (w, h) = (stack.width(), stack.height());
    let pixels = w * h;
    if let Some(m) = input.mask {
        if m.len() != pixels {
            return Err(PsError::MaskSize {
                found: m.len(),
                expected: pixels,
            });
        }
    }
    let lighting = build_lighting(input, stack.channels())?;
    let sat = stack.saturation_level();

    let mut normals = vec![[f32::NAN; 3]; pixels];
    let mut albedo = vec![[f32::NAN; 3]; pixels];
    let mut inliers = vec![0u16; pixels];
    let mut residual = vec![f32::NAN; pixels];

    let tiles = stack.tile_count();
    progress.start("solve", tiles);
    let tile_len = stack.tile_len();
    let ctx = Ctx {
        lighting: &lighting,
        channels: stack.channels(),
        n_lights,
        sat,
        options,
        width: w,
        height: h,
    };
    let saturated_total: u64 = normals
        .par_chunks_mut(TILE_PIXELS)
        .zip(albedo.par_chunks_mut(TILE_PIXELS))
        .zip(inliers.par_chunks_mut(TILE_PIXELS))
        .zip(residual.par_chunks_mut(TILE_PIXELS))
        .enumerate()
        .map_init(Scratch::default, |scratch, (t, (((n_out, a_out), i_out), r_out))| {
            if progress.is_cancelled() {
                return 0;
            }
            let range = t * tile_len..(t + 1) * tile_len;
            let mut sat_count = 0u64;
            for k in 0..n_out.len() {
                let p = t * TILE_PIXELS + k;
                if input.mask.is_some_and(|m| !m[p]) {
                    continue;
                }
                let out = match stack.data() {
                    StackData::U8(d) => ctx.pixel(&d[range.clone()], k, p, scratch),
                    StackData::U16(d) => ctx.pixel(&d[range.clone()], k, p, scratch),
                    StackData::F32(d) => ctx.pixel(&d[range.clone()], k, p, scratch),
                };
                n_out[k] = out.normal;
                a_out[k] = out.albedo;
                i_out[k] = out.inliers;
                r_out[k] = out.residual;
                sat_count += u64::from(out.saturated);
            }
            progress.advance("solve", 1, tiles);
            sat_count
        })
        .sum();
    if progress.is_cancelled() {
        return Err(PsError::Cancelled);
    }
    let stats = summarize(&normals, &inliers, &residual, input.mask, n_lights, saturated_total);
    Ok(PsResult {
        width: w,
        height: h,
        solver: options.solver,
        normals,
        albedo,
        inliers,
        residual,
        stats,
    })
}

fn build_lighting(input: &PsInput<'_>, channels: usize) -> Result<Lighting, PsError> {
    let n = input.directions.len();
    let mut inv_rgb = vec![1.0; n * channels];
    let mut falloff = Vec::new();
    if let Some(cal) = input.calibration {
        if cal.lights.len() != n {
            return Err(PsError::CalibrationCount {
                calibrated: cal.lights.len(),
                lights: n,
            });
        }
        for (j, l) in cal.lights.iter().enumerate() {
            for c in 0..channels {
                let e = if channels == 1 {
                    (l.rgb[0] + l.rgb[1] + l.rgb[2]) / 3.0
                } else {
                    l.rgb[c]
                };
                inv_rgb[j * channels + c] = if e > 0.0 && e.is_finite() { 1.0 / e } else { 0.0 };
            }
        }
        if cal.lights.iter().any(|l| l.falloff.is_some()) {
            falloff = cal
                .lights
                .iter()
                .flat_map(|l| l.falloff.unwrap_or([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
                .collect();
        }
    }
    Ok(Lighting {
        lx: input.directions.iter().map(|d| d.x).collect(),
        ly: input.directions.iter().map(|d| d.y).collect(),
        lz: input.directions.iter().map(|d| d.z).collect(),
        inv_rgb,
        falloff,
    })
}

/// Samples convertible to f32.
trait Sample: Copy {
    fn to_f32(self) -> f32;
}
impl Sample for u8 {
    fn to_f32(self) -> f32 {
        f32::from(self)
    }
}
impl Sample for u16 {
    fn to_f32(self) -> f32 {
        f32::from(self)
    }
}
impl Sample for f32 {
    fn to_f32(self) -> f32 {
        self
    }
}

struct Ctx<'a> {
    lighting: &'a Lighting,
    channels: usize,
    n_lights: usize,
    sat: f32,
    options: &'a PsOptions,
    width: usize,
    height: usize,
}

/// Normalised image coordinates of pixel `p` for the fall-off polynomial:
/// u right, v up, both in [-1, 1] across the image.
#[must_use]
pub fn falloff_coords(p: usize, width: usize, height: usize) -> (f32, f32) {
    let (x, y) = (p % width, p / width);
    let u = (x as f32 + 0.5) / width as f32 * 2.0 - 1.0;
    let v = 1.0 - (y as f32 + 0.5) / height as f32 * 2.0;
    (u, v)
}

/// Evaluates a fall-off polynomial `c0 + c1 u + c2 v + c3 u^2 + c4 uv + c5 v^2`.
#[must_use]
pub fn falloff_eval(c: &[f32], u: f32, v: f32) -> f32 {
    c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v
}

/// Accumulated normal equations `A g = b` over a set of lights.
#[derive(Default, Clone, Copy)]
struct Normal3 {
    a: [f64; 6], // xx xy xz yy yz zz
    b: [f64; 3],
}

impl Normal3 {
    fn solve(&self) -> Option<[f64; 3]> {
        let [xx, xy, xz, yy, yz, zz] = self.a;
        let c00 = yy * zz - yz * yz;
        let c01 = xz * yz - xy * zz;
        let c02 = xy * yz - xz * yy;
        let det = xx * c00 + xy * c01 + xz * c02;
        // Refuse near-degenerate light sets (e.g. three almost coplanar lights).
        let trace = xx + yy + zz;
        if !(det > 1e-6 * trace * trace * trace) {
            return None;
        }
        let c11 = xx * zz - xz * xz;
        let c12 = xy * xz - xx * yz;
        let c22 = xx * yy - xy * xy;
        let [b0, b1, b2] = self.b;
        let inv = 1.0 / det;
        Some([
            (c00 * b0 + c01 * b1 + c02 * b2) * inv,
            (c01 * b0 + c11 * b1 + c12 * b2) * inv,
            (c02 * b0 + c12 * b1 + c22 * b2) * inv,
        ])
    }
}

impl Ctx<'_> {
    fn pixel<T: Sample>(&self, tile: &[T], k: usize, p: usize, s: &mut Scratch) -> PixelOut {
        let (nl, ch) = (self.n_lights, self.channels);
        let li = self.lighting;
        s.v.resize(nl * ch, 0.0);
        s.g.resize(nl, 0.0);
        s.usable.resize(nl, false);
        s.inlier.resize(nl, false);

        // Per-pixel fall-off monomials.
        let (u, v) = falloff_coords(p, self.width, self.height);
        let mono = [1.0, u, v, u * u, u * v, v * v];
        let stride = TILE_PIXELS * ch;
        let mut saturated = 0u32;
        let inv_ch = 1.0 / ch as f32;
        for j in 0..nl {
            let base = j * stride + k * ch;
            let f = if li.falloff.is_empty() {
                1.0
            } else {
                let c = &li.falloff[j * 6..j * 6 + 6];
                c[0] * mono[0] + c[1] * mono[1] + c[2] * mono[2] + c[3] * mono[3] + c[4] * mono[4] + c[5] * mono[5]
            };
            let inv_f = if f > 0.0 { 1.0 / f } else { 0.0 };
            let mut sum = 0.0;
            let mut ok = inv_f > 0.0;
            for c in 0..ch {
                let raw = tile[base + c].to_f32();
                ok &= raw.is_finite() && raw < self.sat;
                let val = raw * li.inv_rgb[j * ch + c] * inv_f;
                s.v[j * ch + c] = val;
                sum += val;
            }
            if !ok && inv_f > 0.0 {
                saturated += 1;
            }
            s.usable[j] = ok;
            s.g[j] = sum * inv_ch;
        }

        let (mut g, count) = match self.options.solver {
            SolverId::L2 => {
                s.inlier.copy_from_slice(&s.usable);
                match self.fit(s) {
                    Some(g) => g,
                    None => return UNDEFINED,
                }
            }
            SolverId::Robust => match self.robust(s) {
                Some(g) => g,
                None => return UNDEFINED,
            },
        };
        let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        if !(norm > 0.0) || !norm.is_finite() {
            return UNDEFINED;
        }
        for c in &mut g {
            *c /= norm;
        }
        // Albedo per channel along the normal, and the relative residual.
        let (mut num, mut den, mut res2) = ([0.0f64; 3], 0.0f64, 0.0f64);
        for j in 0..nl {
            if !s.inlier[j] {
                continue;
            }
            let shade = f64::from(li.lx[j]) * g[0] + f64::from(li.ly[j]) * g[1] + f64::from(li.lz[j]) * g[2];
            den += shade * shade;
            for c in 0..ch {
                num[c] += f64::from(s.v[j * ch + c]) * shade;
            }
            let r = f64::from(s.g[j]) - norm * shade;
            res2 += r * r;
        }
        if !(den > 0.0) {
            return UNDEFINED;
        }
        let albedo = if ch == 1 {
            let a = (num[0] / den) as f32;
            [a; 3]
        } else {
            [(num[0] / den) as f32, (num[1] / den) as f32, (num[2] / den) as f32]
        };
        PixelOut {
            normal: [g[0] as f32, g[1] as f32, g[2] as f32],
            albedo,
            inliers: count.min(u16::MAX as usize) as u16,
            residual: ((res2 / count as f64).sqrt() / norm) as f32,
            saturated,
        }
    }

    /// Least squares over the lights marked in `s.inlier`: (G, count).
    fn fit(&self, s: &Scratch) -> Option<([f64; 3], usize)> {
        let li = self.lighting;
        let mut acc = [0.0f32; 9];
        let mut count = 0usize;
        for j in 0..self.n_lights {
            if s.inlier[j] {
                let (x, y, z, g) = (li.lx[j], li.ly[j], li.lz[j], s.g[j]);
                acc[0] += x * x;
                acc[1] += x * y;
                acc[2] += x * z;
                acc[3] += y * y;
                acc[4] += y * z;
                acc[5] += z * z;
                acc[6] += g * x;
                acc[7] += g * y;
                acc[8] += g * z;
                count += 1;
            }
        }
        if count < 3 {
            return None;
        }
        let ne = Normal3 {
            a: [acc[0], acc[1], acc[2], acc[3], acc[4], acc[5]].map(f64::from),
            b: [acc[6], acc[7], acc[8]].map(f64::from),
        };
        ne.solve().map(|g| (g, count))
    }

    fn robust(&self, s: &mut Scratch) -> Option<([f64; 3], usize)> {
        let opt = &self.options.robust;
        let li = self.lighting;
        let nl = self.n_lights;
        // The pixel's bright level: its 90th percentile over usable lights,
        // so that a few specular spikes do not set it.
        s.tmp.clear();
        s.tmp.extend((0..nl).filter(|&j| s.usable[j]).map(|j| s.g[j]));
        if s.tmp.len() < 3 {
            return None;
        }
        let rank = ((s.tmp.len() as f32 * 0.9) as usize).min(s.tmp.len() - 1);
        let bright = *s.tmp.select_nth_unstable_by(rank, f32::total_cmp).1;
        if !(bright > 0.0) {
            return None;
        }
        let floor = opt.shadow_fraction * bright;
        for j in 0..nl {
            s.usable[j] &= s.g[j] > floor;
            s.inlier[j] = s.usable[j];
        }
        let mut best = self.fit(s)?;
        for _ in 0..opt.max_iterations {
            let g = best.0;
            let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt() as f32;
            // Residuals over the window; the scale is their median absolute
            // value (MAD about zero), robust to up to half the lights.
            s.tmp.clear();
            for j in 0..nl {
                if s.inlier[j] {
                    let pred = li.lx[j] * g[0] as f32 + li.ly[j] * g[1] as f32 + li.lz[j] * g[2] as f32;
                    s.tmp.push((s.g[j] - pred).abs());
                }
            }
            let mid = s.tmp.len() / 2;
            let mad = *s.tmp.select_nth_unstable_by(mid, f32::total_cmp).1;
            let scale = (1.4826 * mad).max(opt.min_scale_fraction * norm);
            let limit = opt.residual_sigmas * scale;
            s.saved.clear();
            s.saved.extend_from_slice(&s.inlier);
            let mut changed = false;
            for j in 0..nl {
                let keep = s.usable[j] && {
                    let pred = li.lx[j] * g[0] as f32 + li.ly[j] * g[1] as f32 + li.lz[j] * g[2] as f32;
                    // A light facing away from the normal cannot light the pixel.
                    pred > 0.0 && (s.g[j] - pred).abs() <= limit
                };
                changed |= keep != s.inlier[j];
                s.inlier[j] = keep;
            }
            if !changed {
                break;
            }
            match self.fit(s) {
                Some(next) => best = next,
                None => {
                    // Too few or degenerate inliers: keep the last good fit and its set.
                    s.inlier.copy_from_slice(&s.saved);
                    break;
                }
            }
        }
        Some(best)
    }
}

fn summarize(
    normals: &[[f32; 3]],
    inliers: &[u16],
    residual: &[f32],
    mask: Option<&[bool]>,
    n_lights: usize,
    saturated_samples: u64,
) -> PsStats {
    let pixels = normals.len();
    let masked_out = mask.map_or(0, |m| m.iter().filter(|&&x| !x).count());
    let mut solved = 0usize;
    let mut sum = 0u64;
    let (mut min, mut max) = (u32::MAX, 0u32);
    let mut hist = [0u64; 10];
    let mut res: Vec<f32> = Vec::new();
    for p in 0..pixels {
        if normals[p][0].is_nan() {
            continue;
        }
        solved += 1;
        let c = u32::from(inliers[p]);
        sum += u64::from(c);
        min = min.min(c);
        max = max.max(c);
        let frac = c as f64 / n_lights as f64;
        hist[((frac * 10.0) as usize).min(9)] += 1;
        if p % 7 == 0 {
            res.push(residual[p]);
        }
    }
    let residual_median = if res.is_empty() {
        f64::NAN
    } else {
        let mid = res.len() / 2;
        f64::from(*res.select_nth_unstable_by(mid, f32::total_cmp).1)
    };
    PsStats {
        pixels,
        masked_out,
        solved,
        undefined: pixels - masked_out - solved,
        inliers_mean: if solved > 0 { sum as f64 / solved as f64 } else { 0.0 },
        inliers_min: if solved > 0 { min } else { 0 },
        inliers_max: max,
        inlier_fraction_histogram: hist.map(|h| if solved > 0 { h as f64 / solved as f64 } else { 0.0 }),
        residual_median,
        saturated_samples,
    }
}

/// Mean and maximum angular error in degrees against ground-truth normals,
/// over pixels defined in both and selected by `mask` (if any).
#[must_use]
pub fn angular_error_deg(normals: &[[f32; 3]], truth: &[Vec3], mask: Option<&[bool]>) -> (f64, f64, usize) {
    let mut sum = 0.0f64;
    let mut max = 0.0f64;
    let mut n = 0usize;
    for (p, (a, t)) in normals.iter().zip(truth).enumerate() {
        if a[0].is_nan() || mask.is_some_and(|m| !m[p]) {
            continue;
        }
        let e = f64::from(crate::geometry::angle_deg(Vec3::new(a[0], a[1], a[2]), *t));
        sum += e;
        max = max.max(e);
        n += 1;
    }
    (if n > 0 { sum / n as f64 } else { f64::NAN }, max, n)
}

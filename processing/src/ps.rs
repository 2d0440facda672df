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
//!   re-solve; until the inlier set stops changing, the normal stops moving
//!   or `max_iterations` passes. The window follows each pixel's own data
//!   (a fraction of its own mean level), not fixed 10..240 levels, so dark
//!   16-bit captures and any exposure work unchanged.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::calibration::LightCalibration;
use crate::dome::NearGeometry;
use crate::geometry::Vec3;
use crate::progress::Progress;
use crate::stack::{Samples, StackView, TILE_PIXELS};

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
    /// Shadow floor as a fraction of the pixel's own level: twice its mean
    /// calibrated value over unsaturated lights (about |G| for lights spread
    /// over the hemisphere). Plays the role of the paper's I_low = 10/255,
    /// whatever the bit depth or exposure.
    pub shadow_fraction: f32,
    /// Inliers have residual >= -`residual_sigmas` x the robust residual scale
    /// (measurements darker than the model: shadow edges)...
    pub residual_sigmas: f32,
    /// ...and residual <= `highlight_sigmas` x the scale (brighter: highlights).
    pub highlight_sigmas: f32,
    /// The residual scale never drops below this fraction of |G|, so that
    /// near-perfect data does not reject its own quantisation noise.
    pub min_scale_fraction: f32,
    pub max_iterations: u32,
    /// The iteration stops when an update turns the normal by less than this.
    /// The default (0.29 degrees) meets the 3 s bar on 256 images of
    /// 1600x1200; [`RobustOptions::PRECISE_CONVERGENCE_RAD`] iterates further
    /// (about 30 % slower; 0.21 -> 0.14 degrees on the glossy simulated tablet).
    pub convergence_rad: f64,
}

impl RobustOptions {
    /// A tight convergence threshold, for `process --precise`.
    pub const PRECISE_CONVERGENCE_RAD: f64 = 2e-4;
}

impl Default for RobustOptions {
    fn default() -> Self {
        Self {
            shadow_fraction: 0.05,
            residual_sigmas: 2.5,
            highlight_sigmas: 1.5,
            min_scale_fraction: 0.004,
            max_iterations: 4,
            convergence_rad: 5e-3,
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
    pub stack: StackView<'a>,
    /// One unit direction per image, image frame.
    pub directions: &'a [Vec3],
    /// Per-light intensities and fall-off; `None` treats all lights as equal.
    pub calibration: Option<&'a LightCalibration>,
    /// Row-major, `true` = solve this pixel; `None` solves every pixel.
    pub mask: Option<&'a [bool]>,
    /// LEDs as near point sources: per-pixel directions and irradiance
    /// replace `directions` (which must still be given, for the checks).
    pub near: Option<NearField<'a>>,
    /// Frames demosaiced from a colour filter array: each pixel's normal
    /// from the colour its photosite measured.
    pub cfa: Option<CfaField<'a>>,
}

/// A colour filter array over a stack that may be a band of a larger image.
#[derive(Debug, Clone, Copy)]
pub struct CfaField<'a> {
    pub pattern: &'a crate::raw::CfaPattern,
    /// The stack's first row in the whole image.
    pub row0: usize,
}

impl CfaField<'_> {
    fn colour_at(&self, x: usize, y: usize) -> usize {
        self.pattern.colour_at(x, y + self.row0)
    }
}

/// The near-light model over a stack that may be a band of a larger image.
#[derive(Debug, Clone, Copy)]
pub struct NearField<'a> {
    pub geometry: &'a NearGeometry,
    /// The whole image's size in pixels.
    pub image_width: usize,
    pub image_height: usize,
    /// The stack's first row in the whole image.
    pub row0: usize,
    /// Surface height in mm above the object plane, per pixel of the stack;
    /// `None`: the object plane.
    pub heights_mm: Option<&'a [f32]>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PsError {
    #[error("there are {lights} light directions for {images} images; each image needs exactly one light")]
    LightCountMismatch { lights: usize, images: usize },
    #[error("photometric stereo needs at least 3 lights, got {0}")]
    TooFewLights(usize),
    #[error("light {0} has no valid direction (zero or not finite)")]
    BadDirection(usize),
    #[error("the mask is {found} pixels but the images are {expected}")]
    MaskSize { found: usize, expected: usize },
    #[error("the output buffers hold {found} pixels but the images have {expected}")]
    OutputSize { found: usize, expected: usize },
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
    /// Linear albedo per channel (grey stacks repeat it), relative to the
    /// stack's full scale: 1 is a surface that reads full scale facing a
    /// light of calibrated intensity 1. NaN where undefined.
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
    /// Median relative residual of the solved pixels; 0 when none is solved.
    pub residual_median: f64,
    /// Lights rejected as saturated, summed over solved pixels.
    pub saturated_samples: u64,
}

impl PsResult {
    /// The normal and albedo maps, borrowed with their size.
    #[must_use]
    pub fn maps(&self) -> crate::maps::MapsRef<'_> {
        crate::maps::MapsRef::new(&self.normals, &self.albedo, self.width, self.height)
    }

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

/// Lanes of the hand-vectorised passes; light arrays are padded to a
/// multiple of this with zero weight, so loops need no remainder. Measured
/// on the benchmark stack (same solver otherwise): 4 lanes 7.0 s, 8 lanes
/// 5.2 s, 16 lanes 4.9 s, 32 lanes slower again (wider arrays give LLVM
/// independent chains to overlap; an AVX2 copy of the kernel was no faster
/// than this portable one).
const LANES: usize = 16;

/// Everything about the lights a pixel needs, laid out for the inner loop.
struct Lighting {
    /// Lights, and lights padded to a multiple of [`LANES`].
    n: usize,
    padded: usize,
    lx: Vec<f32>,
    ly: Vec<f32>,
    lz: Vec<f32>,
    /// 1 / e_jc, `[light * channels + c]`.
    inv_rgb: Vec<f32>,
    /// Whether the light emits in every channel (else it is never usable).
    emits: Vec<bool>,
    /// Fall-off polynomial coefficients, planar `[k * padded + light]`, or empty.
    falloff: Vec<f32>,
    /// Under near lights: the LEDs, laid out once for every pixel's lanes.
    near: Option<NearLeds>,
}

/// Near LEDs, planar and padded to [`LANES`]: what every pixel shares, so
/// that a pixel's directions and irradiances are a few lane operations.
struct NearLeds {
    /// Positions in mm, image frame.
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    /// Emission axes: unit vectors from the field's centre to each LED.
    ax: Vec<f32>,
    ay: Vec<f32>,
    az: Vec<f32>,
    /// Squared distance to the field's centre (where the irradiance is 1);
    /// 0 for padding and for lights the geometry does not place.
    r0_sq: Vec<f32>,
    /// 1 for a placed LED, 0 for padding: zeroes those lanes' directions.
    valid: Vec<f32>,
}

impl NearLeds {
    fn new(geometry: &NearGeometry, n: usize, padded: usize) -> Self {
        let mut t = Self {
            // Padding sits 1 m up: finite arithmetic, then zeroed.
            x: vec![0.0; padded],
            y: vec![0.0; padded],
            z: vec![1000.0; padded],
            ax: vec![0.0; padded],
            ay: vec![0.0; padded],
            az: vec![1.0; padded],
            r0_sq: vec![0.0; padded],
            valid: vec![0.0; padded],
        };
        for (j, led) in geometry.leds_mm.iter().enumerate().take(n) {
            let r0 = led.norm();
            if !(r0 > 0.0 && r0.is_finite()) {
                continue;
            }
            (t.x[j], t.y[j], t.z[j]) = (led.x, led.y, led.z);
            (t.ax[j], t.ay[j], t.az[j]) = (led.x / r0, led.y / r0, led.z / r0);
            t.r0_sq[j] = r0 * r0;
            t.valid[j] = 1.0;
        }
        t
    }
}

/// One pixel's light directions, planar and padded: the shared ones of
/// distant lights, or the pixel's own under near lights.
#[derive(Clone, Copy)]
struct Dirs<'a> {
    x: &'a [f32],
    y: &'a [f32],
    z: &'a [f32],
}

impl<'a> Dirs<'a> {
    /// Groups of LANES lights: directions x, y, z and two per-light arrays.
    #[inline(always)]
    fn groups(self, a: &'a [f32], b: &'a [f32]) -> impl Iterator<Item = [&'a [f32]; 5]> + 'a {
        self.x
            .chunks_exact(LANES)
            .zip(self.y.chunks_exact(LANES))
            .zip(self.z.chunks_exact(LANES))
            .zip(a.chunks_exact(LANES))
            .zip(b.chunks_exact(LANES))
            .map(|((((x, y), z), a), b)| [x, y, z, a, b])
    }
}

/// Per-pixel lighting under near lights: directions and 1 / irradiance.
#[derive(Default)]
struct NearScratch {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    inv_irradiance: Vec<f32>,
}

impl Lighting {
    fn dirs(&self) -> Dirs<'_> {
        Dirs {
            x: &self.lx,
            y: &self.ly,
            z: &self.lz,
        }
    }
}

#[derive(Default)]
struct Scratch {
    /// Calibrated per-channel values, planar `[c * padded + light]`.
    v: Vec<f32>,
    /// Calibrated grey value per light (padded).
    g: Vec<f32>,
    /// 1 where the measurement is usable at all (finite, unsaturated, in the window).
    usable: Vec<f32>,
    /// 1 for the lights of the current fit.
    w: Vec<f32>,
    /// Residual (measured - predicted) per light; +inf where the light faces
    /// away from the normal.
    resid: Vec<f32>,
    /// Lights that changed side in the current iteration.
    flipped: Vec<u32>,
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
pub fn solve(
    input: &PsInput<'_>,
    options: &PsOptions,
    progress: &Progress<'_>,
) -> Result<PsResult, PsError> {
    let pixels = input.stack.width() * input.stack.height();
    let mut normals = vec![[f32::NAN; 3]; pixels];
    let mut albedo = vec![[f32::NAN; 3]; pixels];
    let mut inliers = vec![0u16; pixels];
    let mut residual = vec![f32::NAN; pixels];
    let out = PsOutputs {
        normals: &mut normals,
        albedo: &mut albedo,
        inliers: &mut inliers,
        residual: &mut residual,
    };
    let stats = solve_into(input, options, progress, out)?;
    Ok(PsResult {
        width: input.stack.width(),
        height: input.stack.height(),
        solver: options.solver,
        normals,
        albedo,
        inliers,
        residual,
        stats,
    })
}

/// Where [`solve_into`] writes: one entry per pixel, row-major.
#[derive(Debug)]
pub struct PsOutputs<'a> {
    pub normals: &'a mut [[f32; 3]],
    pub albedo: &'a mut [[f32; 3]],
    pub inliers: &'a mut [u16],
    pub residual: &'a mut [f32],
}

/// [`solve`] into buffers the caller owns (a plugin writes straight into
/// the host's). Every entry is overwritten.
pub fn solve_into(
    input: &PsInput<'_>,
    options: &PsOptions,
    progress: &Progress<'_>,
    out: PsOutputs<'_>,
) -> Result<PsStats, PsError> {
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
    if let Some(j) = input
        .directions
        .iter()
        .position(|d| !d.is_finite() || d.normalized().is_none())
    {
        return Err(PsError::BadDirection(j));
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

    if out.normals.len() != pixels
        || out.albedo.len() != pixels
        || out.inliers.len() != pixels
        || out.residual.len() != pixels
    {
        return Err(PsError::OutputSize {
            found: out.normals.len(),
            expected: pixels,
        });
    }
    let PsOutputs {
        normals,
        albedo,
        inliers,
        residual,
    } = out;
    normals.fill([f32::NAN; 3]);
    albedo.fill([f32::NAN; 3]);
    inliers.fill(0);
    residual.fill(f32::NAN);

    let tiles = stack.tile_count();
    progress.start("solve", tiles);
    let tile_len = stack.tile_len();
    let full = stack.linear_full_scale();
    let ctx = Ctx {
        lighting: &lighting,
        channels: stack.channels(),
        sat,
        albedo_unit: if full.is_finite() && full > 0.0 {
            1.0 / full
        } else {
            1.0
        },
        options,
        width: w,
        height: h,
        near: input.near,
        cfa: input.cfa.filter(|_| stack.channels() == 3),
    };
    let saturated_total: u64 = normals
        .par_chunks_mut(TILE_PIXELS)
        .zip(albedo.par_chunks_mut(TILE_PIXELS))
        .zip(inliers.par_chunks_mut(TILE_PIXELS))
        .zip(residual.par_chunks_mut(TILE_PIXELS))
        .enumerate()
        .map_init(
            || (Scratch::default(), NearScratch::default(), Vec::new()),
            |(scratch, near, linear), (t, (((n_out, a_out), i_out), r_out))| {
                if progress.is_cancelled() {
                    return 0;
                }
                let range = t * tile_len..(t + 1) * tile_len;
                let outs = TileOut {
                    normals: n_out,
                    albedo: a_out,
                    inliers: i_out,
                    residual: r_out,
                };
                let sat_count = match (stack.samples(), stack.table()) {
                    // Codes of non-linear frames: the tile's linear values
                    // first (one lookup a sample, in cache), then the f32
                    // path, so the normals equal a 16-bit linearised stack's.
                    (Samples::U8(d), Some(table)) => {
                        linear_tile(&d[range], table, ctx.channels, linear);
                        ctx.tile(linear.as_slice(), t, input.mask, outs, scratch, near)
                    }
                    (Samples::U8(d), None) => {
                        ctx.tile(&d[range], t, input.mask, outs, scratch, near)
                    }
                    (Samples::U16(d), _) => ctx.tile(&d[range], t, input.mask, outs, scratch, near),
                    (Samples::F32(d), _) => ctx.tile(&d[range], t, input.mask, outs, scratch, near),
                };
                progress.advance("solve", 1, tiles);
                sat_count
            },
        )
        .sum();
    if progress.is_cancelled() {
        return Err(PsError::Cancelled);
    }
    Ok(summarize(
        normals,
        inliers,
        residual,
        input.mask,
        n_lights,
        saturated_total,
    ))
}

/// A tile of 8-bit codes as the linear values `table` gives them, into `out`.
fn linear_tile(
    codes: &[u8],
    table: &crate::transfer::CodeTable,
    channels: usize,
    out: &mut Vec<f32>,
) {
    out.clear();
    out.reserve(codes.len());
    match table.channels() {
        [grey] if channels == 1 => out.extend(codes.iter().map(|&x| grey[usize::from(x)])),
        [r, g, b] if channels == 3 => {
            for px in codes.chunks_exact(3) {
                out.extend([
                    r[usize::from(px[0])],
                    g[usize::from(px[1])],
                    b[usize::from(px[2])],
                ]);
            }
        }
        // `StackView::with_table` pairs a table with its channels.
        _ => out.extend(codes.iter().map(|&x| f32::from(x))),
    }
}

/// 1 / the calibrated intensity of a light in channel `c` (grey stacks take
/// the mean of its RGB); 0 marks "does not emit", also for intensities so
/// small that their reciprocal overflows.
pub(crate) fn inverse_intensity(rgb: [f32; 3], channels: usize, c: usize) -> f32 {
    let e = if channels == 1 {
        (rgb[0] + rgb[1] + rgb[2]) / 3.0
    } else {
        rgb[c]
    };
    let inv = 1.0 / e;
    if e > 0.0 && inv.is_finite() {
        inv
    } else {
        0.0
    }
}

fn build_lighting(input: &PsInput<'_>, channels: usize) -> Result<Lighting, PsError> {
    let n = input.directions.len();
    let padded = n.div_ceil(LANES) * LANES;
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
                inv_rgb[j * channels + c] = inverse_intensity(l.rgb, channels, c);
            }
        }
        if cal.lights.iter().any(|l| l.falloff.is_some()) {
            // Padded lights get a field of 1 (and weight 0 anyway).
            falloff = vec![0.0; 6 * padded];
            for j in 0..padded {
                let c = cal
                    .lights
                    .get(j)
                    .and_then(|l| l.falloff)
                    .unwrap_or([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
                for m in 0..6 {
                    falloff[m * padded + j] = c[m];
                }
            }
        }
    }
    let pad = |f: fn(&Vec3) -> f32| -> Vec<f32> {
        let mut v: Vec<f32> = input.directions.iter().map(f).collect();
        v.resize(padded, 0.0);
        v
    };
    Ok(Lighting {
        n,
        padded,
        lx: pad(|d| d.x),
        ly: pad(|d| d.y),
        lz: pad(|d| d.z),
        emits: inv_rgb
            .chunks_exact(channels)
            .map(|c| c.iter().all(|&x| x > 0.0))
            .collect(),
        inv_rgb,
        falloff,
        near: input.near.map(|f| NearLeds::new(f.geometry, n, padded)),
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
    sat: f32,
    /// 1 / full scale: albedo comes out relative to full scale.
    albedo_unit: f32,
    options: &'a PsOptions,
    width: usize,
    height: usize,
    near: Option<NearField<'a>>,
    cfa: Option<CfaField<'a>>,
}

/// Solves the 3x3 normal equations `A g = b` (A symmetric: xx xy xz yy yz zz).
#[inline(always)]
pub(crate) fn solve3(a: [f64; 6], b: [f64; 3]) -> Option<[f64; 3]> {
    let [xx, xy, xz, yy, yz, zz] = a;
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
    let [b0, b1, b2] = b;
    let inv = 1.0 / det;
    Some([
        (c00 * b0 + c01 * b1 + c02 * b2) * inv,
        (c01 * b0 + c11 * b1 + c12 * b2) * inv,
        (c02 * b0 + c12 * b1 + c22 * b2) * inv,
    ])
}

/// Normal equations `A g = b` of a least-squares fit, and its light count.
#[derive(Clone, Copy)]
struct NormalEquations {
    /// xx xy xz yy yz zz
    a: [f64; 6],
    b: [f64; 3],
    count: f64,
}

impl NormalEquations {
    #[inline(always)]
    fn solve(&self) -> Option<[f64; 3]> {
        if self.count < 2.5 {
            return None;
        }
        solve3(self.a, self.b)
    }

    /// Adds light `j` with measurement `g` and weight `w` (negative removes it).
    #[inline(always)]
    fn add(&mut self, d: Dirs<'_>, j: usize, g: f32, w: f32) {
        let (x, y, z) = (f64::from(d.x[j]), f64::from(d.y[j]), f64::from(d.z[j]));
        let (w, g) = (f64::from(w), f64::from(g));
        self.a[0] += w * x * x;
        self.a[1] += w * x * y;
        self.a[2] += w * x * z;
        self.a[3] += w * y * y;
        self.a[4] += w * y * z;
        self.a[5] += w * z * z;
        self.b[0] += w * g * x;
        self.b[1] += w * g * y;
        self.b[2] += w * g * z;
        self.count += w;
    }
}

/// Angle in radians between two (unnormalised) vectors.
#[inline(always)]
fn angle_between(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ];
    (cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2])
        .sqrt()
        .atan2(dot)
}

/// f32 lanes with element-wise arithmetic, which LLVM maps onto SIMD
/// registers: the portable stand-in for explicit intrinsics.
#[derive(Clone, Copy)]
struct Lanes([f32; LANES]);

impl Lanes {
    const ZERO: Self = Self([0.0; LANES]);

    #[inline(always)]
    fn load(s: &[f32]) -> Self {
        let mut a = [0.0; LANES];
        a.copy_from_slice(&s[..LANES]);
        Self(a)
    }

    #[inline(always)]
    fn splat(v: f32) -> Self {
        Self([v; LANES])
    }

    #[inline(always)]
    fn store(self, out: &mut [f32]) {
        out[..LANES].copy_from_slice(&self.0);
    }

    #[inline(always)]
    fn zip(self, o: Self, f: impl Fn(f32, f32) -> f32) -> Self {
        let mut out = self.0;
        for i in 0..LANES {
            out[i] = f(self.0[i], o.0[i]);
        }
        Self(out)
    }

    #[inline(always)]
    fn abs(self) -> Self {
        Self(self.0.map(f32::abs))
    }

    /// Lane-wise `if cond > 0 { self } else { 0 }`.
    #[inline(always)]
    fn where_positive(self, cond: Self) -> Self {
        self.zip(cond, |x, c| if c > 0.0 { x } else { 0.0 })
    }

    /// Lane-wise `1 / x` where `x > 0`, else 0.
    #[inline(always)]
    fn recip_or_zero(self) -> Self {
        Self(self.0.map(|x| if x > 0.0 { 1.0 / x } else { 0.0 }))
    }

    /// Lane-wise `if cond > 0 { self } else { +inf }`.
    #[inline(always)]
    fn positive_or_inf(self, cond: Self) -> Self {
        self.zip(cond, |x, c| if c > 0.0 { x } else { f32::INFINITY })
    }

    /// Lane-wise `if a <= b { self } else { 0 }`.
    #[inline(always)]
    fn where_le(self, a: Self, b: Self) -> Self {
        let mut out = self.0;
        for i in 0..LANES {
            out[i] = if a.0[i] <= b.0[i] { self.0[i] } else { 0.0 };
        }
        Self(out)
    }

    /// Bitwise equality of all lanes, as one vectorisable reduction.
    #[inline(always)]
    fn same(self, o: Self) -> bool {
        let mut diff = 0u32;
        for i in 0..LANES {
            diff |= self.0[i].to_bits() ^ o.0[i].to_bits();
        }
        diff == 0
    }

    #[inline(always)]
    fn sum(self) -> f64 {
        self.0.iter().map(|&x| f64::from(x)).sum()
    }
}

impl std::ops::Sub for Lanes {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        self.zip(o, |a, b| a - b)
    }
}

impl std::ops::Add for Lanes {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        self.zip(o, |a, b| a + b)
    }
}

impl std::ops::Mul for Lanes {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        self.zip(o, |a, b| a * b)
    }
}

/// One tile's slices of the outputs.
struct TileOut<'a> {
    normals: &'a mut [[f32; 3]],
    albedo: &'a mut [[f32; 3]],
    inliers: &'a mut [u16],
    residual: &'a mut [f32],
}

impl Ctx<'_> {
    /// Solves the pixels of tile `t`; returns its saturated-sample count.
    fn tile<T: Sample>(
        &self,
        tile: &[T],
        t: usize,
        mask: Option<&[bool]>,
        out: TileOut<'_>,
        s: &mut Scratch,
        ns: &mut NearScratch,
    ) -> u64 {
        let mut sat_count = 0u64;
        for k in 0..out.normals.len() {
            let p = t * TILE_PIXELS + k;
            if mask.is_some_and(|m| !m[p]) {
                continue;
            }
            let px = self.pixel(tile, k, p, s, ns);
            out.normals[k] = px.normal;
            out.albedo[k] = px.albedo.map(|a| a * self.albedo_unit);
            out.inliers[k] = px.inliers;
            out.residual[k] = px.residual;
            sat_count += u64::from(px.saturated);
        }
        sat_count
    }

    #[inline(always)]
    fn pixel<T: Sample>(
        &self,
        tile: &[T],
        k: usize,
        p: usize,
        s: &mut Scratch,
        ns: &mut NearScratch,
    ) -> PixelOut {
        match self.channels {
            1 => self.pixel_c::<T, 1>(tile, k, p, s, ns),
            _ => self.pixel_c::<T, 3>(tile, k, p, s, ns),
        }
    }

    /// Fills `ns` with pixel `p`'s directions and 1 / irradiance under near lights.
    fn near_lights(&self, near: &NearField<'_>, p: usize, ns: &mut NearScratch) {
        let li = self.lighting;
        let np = li.padded;
        let Some(leds) = &li.near else {
            return;
        };
        // Sized once a thread; every lane is rewritten below for each pixel.
        for v in [&mut ns.x, &mut ns.y, &mut ns.z, &mut ns.inv_irradiance] {
            v.resize(np, 0.0);
        }
        let (x, y) = (p % self.width, p / self.width + near.row0);
        let h_mm = near
            .heights_mm
            .and_then(|h| h.get(p))
            .copied()
            .filter(|h| h.is_finite())
            .unwrap_or(0.0);
        let point = near
            .geometry
            .point_mm(x, y, near.image_width, near.image_height, h_mm);
        // `NearGeometry::light_at`, LANES lights at a time: the unit vector
        // to each LED, and 1 / (inverse square times emission cosine).
        let [px, py, pz] = [point.x, point.y, point.z].map(Lanes::splat);
        for j in (0..np).step_by(LANES) {
            let at = |v: &[f32]| Lanes::load(&v[j..j + LANES]);
            let (dx, dy, dz) = (at(&leds.x) - px, at(&leds.y) - py, at(&leds.z) - pz);
            let d2 = dx * dx + dy * dy + dz * dz;
            let inv_r = Lanes(d2.0.map(|x| if x > 0.0 { 1.0 / x.sqrt() } else { 0.0 }));
            let s = inv_r * at(&leds.valid);
            let (ux, uy, uz) = (dx * s, dy * s, dz * s);
            let cos = ux * at(&leds.ax) + uy * at(&leds.ay) + uz * at(&leds.az);
            let irradiance = at(&leds.r0_sq) * inv_r * inv_r * Lanes(cos.0.map(|c| c.max(0.0)));
            let inv = Lanes(irradiance.0.map(|e| if e > 1e-6 { 1.0 / e } else { 0.0 }));
            ux.store(&mut ns.x[j..]);
            uy.store(&mut ns.y[j..]);
            uz.store(&mut ns.z[j..]);
            inv.store(&mut ns.inv_irradiance[j..]);
        }
    }

    #[inline(always)]
    fn pixel_c<T: Sample, const C: usize>(
        &self,
        tile: &[T],
        k: usize,
        p: usize,
        s: &mut Scratch,
        ns: &mut NearScratch,
    ) -> PixelOut {
        let li = self.lighting;
        let (nl, np) = (li.n, li.padded);
        if let Some(near) = &self.near {
            self.near_lights(near, p, ns);
        }
        s.v.resize(C * np, 0.0);
        s.g.resize(np, 0.0);
        s.usable.resize(np, 0.0);
        s.w.resize(np, 0.0);
        s.resid.resize(np, 0.0);

        // Gather this pixel's samples into planar, intensity-calibrated
        // values `v[c * np + j]`; count saturated ones (NaN is unusable but
        // not counted as saturated).
        let mut saturated = 0u32;
        let block = &tile[k * nl * C..(k + 1) * nl * C];
        // Usable unless saturated, non-finite, or from a channel this LED
        // does not emit. Non-short-circuit `&` and `|` keep it branch-free.
        let flags = s.usable[..nl]
            .iter_mut()
            .zip(block.chunks_exact(C))
            .zip(&li.emits);
        for ((u, px), &emits) in flags {
            let (mut ok, mut clipped) = (emits, false);
            for &x in px {
                let raw = x.to_f32();
                clipped |= raw >= self.sat;
                ok &= (raw < self.sat) & (raw > -f32::INFINITY);
            }
            saturated += u32::from(clipped);
            *u = if ok { 1.0 } else { 0.0 };
        }
        s.usable[nl..].fill(0.0);
        // Planar values `v[c * np + j]`, zero (not NaN) where unusable: they
        // are summed with weight 0.
        for (c, plane) in s.v.chunks_exact_mut(np).enumerate() {
            let (used, pad) = plane.split_at_mut(nl);
            let vals = used
                .iter_mut()
                .zip(block.chunks_exact(C))
                .zip(li.inv_rgb.chunks_exact(C))
                .zip(&s.usable);
            for (((dst, px), inv), &u) in vals {
                let x = px[c].to_f32() * inv[c];
                *dst = if u > 0.0 { x } else { 0.0 };
            }
            pad.fill(0.0);
        }
        if self.near.is_some() {
            // Irradiance of each near LED at this point (inverse square,
            // emission cosine): divided out like the fall-off field; where
            // it is 0 (1 / irradiance stored as 0) the light is unusable.
            for j in (0..np).step_by(LANES) {
                let inv = Lanes::load(&ns.inv_irradiance[j..j + LANES]);
                let usable = Lanes::load(&s.usable[j..j + LANES]).where_positive(inv);
                usable.store(&mut s.usable[j..j + LANES]);
                for c in 0..C {
                    let v = &mut s.v[c * np + j..c * np + j + LANES];
                    // Zero where unusable (the gather left finite values).
                    (Lanes::load(v) * inv).where_positive(usable).store(v);
                }
            }
        }
        // Packed: divide by the fall-off field, average the channels.
        let (u, v) = crate::falloff::coords(p, self.width, self.height);
        let mono = [1.0, u, v, u * u, u * v, v * v].map(Lanes::splat);
        let third = Lanes::splat(1.0 / C as f32);
        if li.falloff.is_empty() {
            let mut planes: [std::slice::ChunksExact<'_, f32>; C] =
                std::array::from_fn(|c| s.v[c * np..(c + 1) * np].chunks_exact(LANES));
            for (g, usable) in
                s.g.chunks_exact_mut(LANES)
                    .zip(s.usable.chunks_exact(LANES))
            {
                let mut sum = Lanes::ZERO;
                for plane in &mut planes {
                    sum = sum + plane.next().map_or(Lanes::ZERO, Lanes::load);
                }
                (Lanes::load(usable) * sum * third).store(g);
            }
        } else {
            let mut j = 0;
            while j < np {
                let mut sum = Lanes::ZERO;
                let usable = Lanes::load(&s.usable[j..j + LANES]);
                let mut f = Lanes::ZERO;
                for (m, mono_m) in mono.iter().enumerate() {
                    f = f + Lanes::load(&li.falloff[m * np + j..m * np + j + LANES]) * *mono_m;
                }
                let inv_f = f.recip_or_zero();
                for c in 0..C {
                    let vc = Lanes::load(&s.v[c * np + j..c * np + j + LANES]) * inv_f;
                    vc.store(&mut s.v[c * np + j..c * np + j + LANES]);
                    sum = sum + vc;
                }
                // A non-positive field value makes the light unusable here.
                let usable = usable.where_positive(f);
                usable.store(&mut s.usable[j..j + LANES]);
                (usable * sum * third).store(&mut s.g[j..j + LANES]);
                j += LANES;
            }
        }
        if let (Some(cfa), 3) = (&self.cfa, C) {
            // A RAW frame measured one colour here; the other two were
            // interpolated from neighbours whose normals differ. The normal
            // comes from the measured one alone, calibrated like the rest.
            let own = cfa.colour_at(p % self.width, p / self.width);
            let plane = &s.v[own * np..(own + 1) * np];
            for ((g, &u), &v) in s.g.iter_mut().zip(&s.usable).zip(plane) {
                *g = u * v;
            }
        }

        s.w.copy_from_slice(&s.usable);
        let d = if self.near.is_some() {
            Dirs {
                x: &ns.x,
                y: &ns.y,
                z: &ns.z,
            }
        } else {
            li.dirs()
        };
        let g = match self.options.solver {
            SolverId::L2 => self.fit(s, d),
            SolverId::Robust => self.robust(s, d),
        };
        match g {
            Some(g) => self.finish::<C>(s, d, g, saturated),
            None => UNDEFINED,
        }
    }

    /// Least squares over the lights weighted by `s.w` (0 or 1).
    #[inline(always)]
    fn fit(&self, s: &Scratch, d: Dirs<'_>) -> Option<[f64; 3]> {
        self.accumulate(s, d).solve()
    }

    /// The normal equations over the lights weighted by `s.w`.
    #[inline(always)]
    fn accumulate(&self, s: &Scratch, d: Dirs<'_>) -> NormalEquations {
        // Ten independent sums of LANES lanes; written on `Lanes` so that
        // they compile to packed arithmetic rather than serial scalar chains.
        let mut acc = [Lanes::ZERO; 10];
        for [x, y, z, g, w] in d.groups(&s.g, &s.w) {
            let (x, y, z, g, w) = (
                Lanes::load(x),
                Lanes::load(y),
                Lanes::load(z),
                Lanes::load(g),
                Lanes::load(w),
            );
            let (wx, wy, wz) = (w * x, w * y, w * z);
            acc[0] = acc[0] + wx * x;
            acc[1] = acc[1] + wx * y;
            acc[2] = acc[2] + wx * z;
            acc[3] = acc[3] + wy * y;
            acc[4] = acc[4] + wy * z;
            acc[5] = acc[5] + wz * z;
            acc[6] = acc[6] + wx * g;
            acc[7] = acc[7] + wy * g;
            acc[8] = acc[8] + wz * g;
            acc[9] = acc[9] + w;
        }
        NormalEquations {
            a: [0, 1, 2, 3, 4, 5].map(|i| acc[i].sum()),
            b: [6, 7, 8].map(|i| acc[i].sum()),
            count: acc[9].sum(),
        }
    }

    /// Residuals of one group of lights for the fit `g`: (residual, +inf
    /// for lights facing away from the normal, which cannot light the pixel;
    /// |residual|).
    #[inline(always)]
    fn residual_lanes(
        x: &[f32],
        y: &[f32],
        z: &[f32],
        meas: &[f32],
        g: [Lanes; 3],
    ) -> (Lanes, Lanes) {
        let pred = Lanes::load(x) * g[0] + Lanes::load(y) * g[1] + Lanes::load(z) * g[2];
        let signed = Lanes::load(meas) - pred;
        (signed.positive_or_inf(pred), signed.abs())
    }

    /// Fills `s.resid` for the fit `g`; returns the mean |residual| of the
    /// current fit set, or `None` if it has fewer than three lights.
    #[inline(always)]
    fn residual_mean_abs(&self, s: &mut Scratch, d: Dirs<'_>, g: [f64; 3]) -> Option<f32> {
        let (gx4, gy4, gz4) = (
            Lanes::splat(g[0] as f32),
            Lanes::splat(g[1] as f32),
            Lanes::splat(g[2] as f32),
        );
        let (mut sum, mut count) = (Lanes::ZERO, Lanes::ZERO);
        let groups =
            d.x.chunks_exact(LANES)
                .zip(d.y.chunks_exact(LANES))
                .zip(d.z.chunks_exact(LANES))
                .zip(s.g.chunks_exact(LANES))
                .zip(s.resid.chunks_exact_mut(LANES))
                .zip(s.w.chunks_exact(LANES));
        for (((((x, y), z), meas), resid), w) in groups {
            let (signed, r) = Self::residual_lanes(x, y, z, meas, [gx4, gy4, gz4]);
            signed.store(resid);
            let w = Lanes::load(w);
            sum = sum + w * r;
            count = count + w;
        }
        let n = count.sum();
        (n >= 3.0).then(|| (sum.sum() / n) as f32)
    }

    /// Mean |residual| (from `s.resid`) of the fit set's lights within `limit`.
    #[inline(always)]
    fn trimmed_mean_abs(&self, s: &Scratch, limit: f32) -> f32 {
        let lim = Lanes::splat(limit);
        let (mut sum, mut count) = (Lanes::ZERO, Lanes::ZERO);
        for (r, w) in s.resid.chunks_exact(LANES).zip(s.w.chunks_exact(LANES)) {
            let r = Lanes::load(r).abs();
            let w = Lanes::load(w).where_le(r, lim);
            sum = sum + w * r.where_le(r, lim);
            count = count + w;
        }
        let n = count.sum();
        if n > 0.0 {
            (sum.sum() / n) as f32
        } else {
            limit
        }
    }

    /// The paper's iteration: residuals, keep the small ones, re-solve.
    #[inline(always)]
    fn robust(&self, s: &mut Scratch, d: Dirs<'_>) -> Option<[f64; 3]> {
        let opt = &self.options.robust;
        let li = self.lighting;
        // The window: drop shadows and grazing lights, below a fraction of
        // this pixel's own level, whatever the bit depth or exposure. The
        // level is twice the mean over its unsaturated lights: about |G| for
        // lights spread over the hemisphere, and one cheap pass.
        let (mut sum, mut count) = (Lanes::ZERO, Lanes::ZERO);
        let mut j = 0;
        while j < li.padded {
            let u = Lanes::load(&s.usable[j..j + LANES]);
            sum = sum + u * Lanes::load(&s.g[j..j + LANES]);
            count = count + u;
            j += LANES;
        }
        let n = count.sum();
        if n < 3.0 {
            return None;
        }
        let level = (2.0 * sum.sum() / n) as f32;
        if !(level > 0.0) {
            return None;
        }
        let floor = opt.shadow_fraction * level;
        // In lanes: the scalar loop with its branch was 2 % of the solve.
        for (u, g) in s
            .usable
            .chunks_exact_mut(LANES)
            .zip(s.g.chunks_exact(LANES))
        {
            Lanes::load(u)
                .zip(Lanes::load(g), |u, g| if g <= floor { 0.0 } else { u })
                .store(u);
        }
        s.w.copy_from_slice(&s.usable);
        let mut ne = self.accumulate(s, d);
        let mut g = ne.solve()?;
        for it in 0..opt.max_iterations {
            let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt() as f32;
            // The residual scale: the mean |residual| of the fit set, which
            // keeps shrinking while outliers leave; on the first pass, over
            // the window's lights within twice that mean, so that a few
            // gross outliers (shadows, a highlight's peak) do not set it.
            let sigma = if it == 0 {
                // Robust start without sorting: the mean |residual| of the
                // lights within twice the plain mean |residual|.
                let m1 = self.residual_mean_abs(s, d, g)?;
                1.2533 * self.trimmed_mean_abs(s, 2.0 * m1)
            } else {
                1.2533 * self.residual_mean_abs(s, d, g)?
            };
            let scale = sigma.max(opt.min_scale_fraction * norm);
            // Asymmetric: a highlight (brighter than the model) is cut sooner
            // than a shadow-edge darkening; Lambertian noise is symmetric.
            let (below4, above4) = (
                Lanes::splat(-opt.residual_sigmas * scale),
                Lanes::splat(opt.highlight_sigmas * scale),
            );
            // Update the normal equations by the lights that changed side
            // only: after the first passes, few do.
            s.flipped.clear();
            let groups = s
                .resid
                .chunks_exact(LANES)
                .zip(s.usable.chunks_exact(LANES))
                .zip(s.w.chunks_exact_mut(LANES))
                .enumerate();
            for (group, ((r, usable), w)) in groups {
                let r = Lanes::load(r);
                let keep = Lanes::load(usable).where_le(r, above4).where_le(below4, r);
                let old = Lanes::load(w);
                if !keep.same(old) {
                    for (i, (new_w, old_w)) in keep.0.iter().zip(old.0).enumerate() {
                        let delta = new_w - old_w;
                        if delta != 0.0 {
                            let light = group * LANES + i;
                            ne.add(d, light, s.g[light], delta);
                            s.flipped.push(light as u32);
                        }
                    }
                    keep.store(w);
                }
            }
            if s.flipped.is_empty() {
                break;
            }
            match ne.solve() {
                Some(next) => {
                    // Settled: lights flipping at the threshold no longer move the normal.
                    let moved = angle_between(g, next);
                    g = next;
                    if moved < opt.convergence_rad {
                        break;
                    }
                }
                None => {
                    // Too few or degenerate inliers: keep the last good fit.
                    // `ne` keeps the failed updates; harmless, as the loop ends.
                    for &j in &s.flipped {
                        s.w[j as usize] = 1.0 - s.w[j as usize];
                    }
                    break;
                }
            }
        }
        Some(g)
    }

    /// Normal, per-channel albedo and residual from the final fit set.
    #[inline(always)]
    fn finish<const C: usize>(
        &self,
        s: &Scratch,
        d: Dirs<'_>,
        g: [f64; 3],
        saturated: u32,
    ) -> PixelOut {
        let li = self.lighting;
        let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        if !(norm > 0.0) || !norm.is_finite() {
            return UNDEFINED;
        }
        let n = g.map(|c| c / norm);
        let (nx, ny, nz) = (n[0] as f32, n[1] as f32, n[2] as f32);
        let normf = Lanes::splat(norm as f32);
        let (nx4, ny4, nz4) = (Lanes::splat(nx), Lanes::splat(ny), Lanes::splat(nz));
        let (mut num, mut den, mut res2, mut cnt) =
            ([Lanes::ZERO; 3], Lanes::ZERO, Lanes::ZERO, Lanes::ZERO);
        let np = li.padded;
        let mut planes: [std::slice::ChunksExact<'_, f32>; C] =
            std::array::from_fn(|c| s.v[c * np..(c + 1) * np].chunks_exact(LANES));
        for [x, y, z, g, w] in d.groups(&s.g, &s.w) {
            let w = Lanes::load(w);
            let shade = w * (Lanes::load(x) * nx4 + Lanes::load(y) * ny4 + Lanes::load(z) * nz4);
            den = den + shade * shade;
            for (acc, plane) in num.iter_mut().zip(&mut planes) {
                *acc = *acc + plane.next().map_or(Lanes::ZERO, Lanes::load) * shade;
            }
            let r = w * Lanes::load(g) - normf * shade;
            res2 = res2 + r * r;
            cnt = cnt + w;
        }
        let (num, den, res2, count) = (
            num.map(Lanes::sum),
            den.sum(),
            res2.sum(),
            cnt.sum() as usize,
        );
        if !(den > 0.0) || count < 3 {
            return UNDEFINED;
        }
        let albedo = if C == 1 {
            [(num[0] / den) as f32; 3]
        } else {
            [
                (num[0] / den) as f32,
                (num[1] / den) as f32,
                (num[2] / den) as f32,
            ]
        };
        PixelOut {
            normal: [nx, ny, nz],
            albedo,
            inliers: count.min(u16::MAX as usize) as u16,
            residual: ((res2 / count as f64).sqrt() / norm) as f32,
            saturated,
        }
    }
}

/// The statistics of a solved image (all bands together), from its outputs.
#[must_use]
pub fn summarize(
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
        // Every 7th solved pixel, the first included: enough for a median.
        if (solved - 1).is_multiple_of(7) {
            res.push(residual[p]);
        }
    }
    // 0, not NaN, when nothing is solved (`solved` says so): JSON has no
    // NaN, and serde would write null, which no reader takes as a number.
    let residual_median = crate::stats::median_in_place(&mut res).map_or(0.0, f64::from);
    PsStats {
        pixels,
        masked_out,
        solved,
        undefined: pixels - masked_out - solved,
        inliers_mean: if solved > 0 {
            sum as f64 / solved as f64
        } else {
            0.0
        },
        inliers_min: if solved > 0 { min } else { 0 },
        inliers_max: max,
        inlier_fraction_histogram: hist.map(|h| {
            if solved > 0 {
                h as f64 / solved as f64
            } else {
                0.0
            }
        }),
        residual_median,
        saturated_samples,
    }
}

/// Mean and maximum angular error in degrees against ground-truth normals,
/// over pixels defined in both and selected by `mask` (if any).
#[must_use]
pub fn angular_error_deg(
    normals: &[[f32; 3]],
    truth: &[Vec3],
    mask: Option<&[bool]>,
) -> (f64, f64, usize) {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_of_an_unsolved_image_are_plain_json_numbers() {
        // A light file whose directions are all one way solves nothing.
        let nan = [f32::NAN; 3];
        let stats = summarize(&[nan; 4], &[0; 4], &[f32::NAN; 4], None, 8, 0);
        assert_eq!((stats.solved, stats.undefined), (0, 4));
        let json = serde_json::to_string(&stats).unwrap();
        assert!(!json.contains("null"), "{json}");
        let back: PsStats = serde_json::from_str(&json).unwrap();
        assert_eq!(back, stats);
    }

    /// The lane-wise near lights agree with `NearGeometry::light_at`: a
    /// Lambertian stack rendered with it (37 lights, so padded lanes too,
    /// a band starting at row 3, heights per pixel) solves to its normals.
    #[test]
    fn near_lights_in_lanes_match_light_at() {
        let dirs = crate::geometry::fibonacci_hemisphere(37, 35.0);
        let geometry = NearGeometry::on_sphere(&dirs, 250.0, 100.0);
        let (w, h, row0, image_h) = (20, 9, 3, 16);
        let pixels = w * h;
        let normal = |p: usize| {
            let (x, y) = (
                (p % w) as f32 / w as f32 - 0.5,
                (p / w) as f32 / h as f32 - 0.5,
            );
            Vec3::new(0.6 * x, -0.5 * y, 1.0).normalized().unwrap()
        };
        let heights: Vec<f32> = (0..pixels).map(|p| (p % 11) as f32).collect();
        let tiles = pixels.div_ceil(TILE_PIXELS);
        let mut samples = vec![0.0f32; tiles * TILE_PIXELS * dirs.len()];
        for p in 0..pixels {
            let point = geometry.point_mm(p % w, p / w + row0, w, image_h, heights[p]);
            for j in 0..dirs.len() {
                let (l, e) = geometry.light_at(j, point);
                samples[p * dirs.len() + j] = 0.5 * normal(p).dot(l).max(0.0) * e;
            }
        }
        let view = StackView::new(
            w,
            h,
            1,
            dirs.len(),
            crate::stack::Samples::F32(&samples),
            4.0,
        )
        .unwrap();
        let solve_with = |near: Option<NearField<'_>>| {
            let input = PsInput {
                stack: view,
                directions: &dirs,
                calibration: None,
                mask: None,
                near,
                cfa: None,
            };
            let options = PsOptions {
                solver: SolverId::L2,
                ..PsOptions::default()
            };
            solve(&input, &options, &Progress::none()).unwrap()
        };
        let worst = |r: &PsResult| {
            (0..pixels)
                .map(|p| {
                    let n = r.normals[p];
                    angle_between(
                        [n[0], n[1], n[2]].map(f64::from),
                        normal(p).to_array().map(f64::from),
                    )
                    .to_degrees()
                })
                .fold(0.0, f64::max)
        };
        let near = solve_with(Some(NearField {
            geometry: &geometry,
            image_width: w,
            image_height: image_h,
            row0,
            heights_mm: Some(&heights),
        }));
        let distant = solve_with(None);
        assert!(worst(&near) < 0.01, "near {}", worst(&near));
        assert!(worst(&distant) > 1.0, "distant {}", worst(&distant));
        // The irradiance divided out: one albedo everywhere (in the units
        // of the stack's full scale).
        let a0 = near.albedo[0][0];
        for p in 0..pixels {
            assert!(
                (near.albedo[p][0] / a0 - 1.0).abs() < 1e-3,
                "{:?} vs {a0}",
                near.albedo[p]
            );
        }
    }
}

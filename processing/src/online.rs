//! Online photometric stereo: the solve done frame by frame, as frames
//! arrive, without holding the stack.
//!
//! Each pixel keeps the weighted normal equations of its grey measurements
//! (`A` 6 sums, `b` 3), the sums a residual and per-channel albedo need, and
//! a running estimate `G = rho n` with its residual scale. A frame is
//! calibrated exactly as [`crate::ps`] calibrates a sample (RGB intensity,
//! fall-off field, near-light direction and irradiance), tested (saturation,
//! the shadow floor and the residual window of [`RobustOptions`] against the
//! running estimate) and added. The estimate is refreshed from the sums
//! every [`OnlineOptions::refresh_every`] frames.
//!
//! - The first [`OnlineOptions::warmup_frames`] frames of a row have no
//!   estimate to be tested against: they give the first estimate, then the
//!   sums restart and those lights become *pending* ([`OnlineSolver::pending_lights`]);
//!   feeding them again tests them like the rest. A caller that cannot read
//!   them again simply never does (the maps then lack those lights).
//! - [`OnlineSolver::maps`] solves the sums at any time: the *first* maps.
//! - [`OnlineSolver::into_final_pass`] freezes the estimate (optionally with
//!   new surface heights for near lights), restarts the sums and makes every
//!   light pending: feeding every frame again gives the *final* robust maps,
//!   each sample tested against the converged estimate.
//!
//! Frames come whole or as bands of whole rows, in any light order, as u8,
//! u16 or f32 samples (8-bit codes through a [`CodeTable`]). Rows are
//! independent and worked in parallel: the same frames in the same order
//! give bit-identical results for any thread count.
//!
//! Memory: [`OnlineSolver::bytes_per_pixel`] (72 bytes a pixel for RGB, 60
//! for grey), plus the maps when asked for.

use rayon::prelude::*;

use crate::calibration::LightCalibration;
use crate::dome::NearGeometry;
use crate::geometry::Vec3;
use crate::ps::{PsResult, RobustOptions, SolverId};
use crate::raw::CfaPattern;
use crate::transfer::CodeTable;

/// Tuning of the online solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OnlineOptions {
    /// The inlier test: shadow floor, residual window, minimum scale (the
    /// iteration fields are not used).
    pub robust: RobustOptions,
    /// Frames a row takes untested before its first estimate.
    pub warmup_frames: usize,
    /// A row's estimate is refreshed after this many more frames.
    pub refresh_every: usize,
}

impl Default for OnlineOptions {
    fn default() -> Self {
        Self {
            robust: RobustOptions::default(),
            warmup_frames: 32,
            refresh_every: 8,
        }
    }
}

/// What the solver needs to know before the first frame.
#[derive(Debug, Clone)]
pub struct OnlineSetup {
    /// The whole image's size in pixels (fall-off and near-light geometry
    /// are over the whole image).
    pub width: usize,
    pub height: usize,
    /// The rows this solver solves (`0..height` for all): a band, for a
    /// caller whose memory holds the state of a band only.
    pub rows: std::ops::Range<usize>,
    /// 1 or 3.
    pub channels: usize,
    /// One unit direction per light, image frame (used where `near` is `None`).
    pub directions: Vec<Vec3>,
    /// Per-light RGB intensity and fall-off, as [`crate::ps::PsInput::calibration`].
    pub calibration: Option<LightCalibration>,
    /// LEDs as near point sources, as [`crate::ps::NearField`].
    pub near: Option<NearGeometry>,
    /// Surface heights in mm for the near-light model, one per pixel of
    /// `rows`; `None`: the object plane. See [`OnlineSolver::set_heights_mm`].
    pub heights_mm: Option<Vec<f32>>,
    /// Row-major over `rows`, `true` = solve this pixel.
    pub mask: Option<Vec<bool>>,
    /// Frames demosaiced from a colour filter array (normals from the
    /// measured colour), as [`crate::ps::PsInput::cfa`]; whole-image coordinates.
    pub cfa: Option<CfaPattern>,
    /// Samples at or above this are saturated, in linear units (after the
    /// code table): the whole stack's level, as `StackView::saturation_level`.
    pub saturation_level: f32,
    /// The samples' full scale (albedo comes out relative to it): 255,
    /// 65535 (also for 8-bit codes through a table), or 1 for f32.
    pub full_scale: f32,
    pub options: OnlineOptions,
}

/// One frame's samples, or a band of its rows: pixel-interleaved,
/// row-major, `channels` samples a pixel.
#[derive(Debug, Clone, Copy)]
pub enum FrameSamples<'a> {
    U8(&'a [u8]),
    U16(&'a [u16]),
    F32(&'a [f32]),
}

impl FrameSamples<'_> {
    fn len(&self) -> usize {
        match self {
            Self::U8(v) => v.len(),
            Self::U16(v) => v.len(),
            Self::F32(v) => v.len(),
        }
    }
}

/// A frame (or a band of whole rows of it) for [`OnlineSolver::add`].
#[derive(Debug, Clone, Copy)]
pub struct FrameRows<'a> {
    /// The light (index into `directions`) that lit the frame.
    pub light: usize,
    /// The whole-image row of the first row of `samples`.
    pub row0: usize,
    pub samples: FrameSamples<'a>,
    /// For 8-bit codes: each code's linear value, per channel.
    pub codes: Option<&'a CodeTable>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OnlineError {
    #[error("photometric stereo needs at least 3 lights, got {0}")]
    TooFewLights(usize),
    #[error("light {0} has no valid direction (zero or not finite)")]
    BadDirection(usize),
    #[error("the calibration has {calibrated} lights but there are {lights}")]
    CalibrationCount { calibrated: usize, lights: usize },
    #[error("the dome places {found} LEDs but there are {lights} lights")]
    NearCount { found: usize, lights: usize },
    #[error("the setup is inconsistent: {0}")]
    Setup(String),
    #[error("light {light} is not one of the {lights} lights")]
    NoSuchLight { light: usize, lights: usize },
    #[error("the frame of light {light} has {found} samples, not a whole number of {width}-pixel rows of {channels} channels inside rows {rows:?}")]
    FrameShape {
        light: usize,
        found: usize,
        width: usize,
        channels: usize,
        rows: std::ops::Range<usize>,
    },
    #[error("light {light} was already added to row {row} in this pass")]
    Duplicate { light: usize, row: usize },
    #[error("the heights are {found} values but the band has {expected} pixels")]
    HeightsSize { found: usize, expected: usize },
}

/// Accumulator planes, each `width` long in a row's state.
const XX: usize = 0;
const XY: usize = 1;
const XZ: usize = 2;
const YY: usize = 3;
const YZ: usize = 4;
const ZZ: usize = 5;
const BX: usize = 6;
const BY: usize = 7;
const BZ: usize = 8;
/// Sum of weights (the inlier count).
const CNT: usize = 9;
/// Sum of g^2 (for the residual).
const G2: usize = 10;
/// Per-channel sums of calibrated values (RGB only): the albedo's colour.
const S0: usize = 11;
/// Estimate planes: G x y z and the residual scale (0: no estimate).
const EST: usize = 4;

/// Bits of lights.
#[derive(Debug, Clone, Default)]
struct LightSet(Vec<u64>);

impl LightSet {
    fn new(n: usize) -> Self {
        Self(vec![0; n.div_ceil(64)])
    }
    fn contains(&self, j: usize) -> bool {
        self.0[j / 64] >> (j % 64) & 1 == 1
    }
    fn insert(&mut self, j: usize) {
        self.0[j / 64] |= 1 << (j % 64);
    }
    fn remove(&mut self, j: usize) {
        self.0[j / 64] &= !(1 << (j % 64));
    }
    fn count(&self) -> usize {
        self.0.iter().map(|w| w.count_ones() as usize).sum()
    }
}

/// One row's state.
#[derive(Debug, Clone)]
struct RowState {
    /// Accumulator planes `[plane * width + x]`.
    acc: Vec<f32>,
    /// Estimate planes `[plane * width + x]`.
    est: Vec<f32>,
    /// Lights added in this pass (pending ones included).
    added: LightSet,
    /// Lights to be fed again (tested against the estimate).
    pending: LightSet,
    since_refresh: usize,
    estimated: bool,
    /// Saturated samples (pixels with a clipped channel) seen in the sums.
    saturated: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Running,
    Final,
}

/// The lights, laid out for the row loops.
#[derive(Debug, Clone)]
struct Lights {
    n: usize,
    dirs: Vec<[f32; 3]>,
    /// 1 / e_jc, `[light * channels + c]` (0: does not emit).
    inv_rgb: Vec<f32>,
    emits: Vec<bool>,
    falloff: Vec<Option<[f32; 6]>>,
}

/// The online solver over a band of rows; see the module doc.
#[derive(Debug, Clone)]
pub struct OnlineSolver {
    setup: OnlineSetup,
    lights: Lights,
    rows: Vec<RowState>,
    phase: Phase,
    planes: usize,
}

/// Per-thread scratch of one row: values per channel, directions, weights.
#[derive(Default)]
struct RowScratch {
    v: [Vec<f32>; 3],
    g: Vec<f32>,
    usable: Vec<f32>,
    dx: Vec<f32>,
    dy: Vec<f32>,
    dz: Vec<f32>,
}

impl OnlineSolver {
    /// State bytes a pixel for `channels` channels (1 or 3).
    #[must_use]
    pub fn bytes_per_pixel(channels: usize) -> usize {
        (Self::planes_for(channels) + EST) * std::mem::size_of::<f32>()
    }

    fn planes_for(channels: usize) -> usize {
        if channels == 3 {
            S0 + 3
        } else {
            S0
        }
    }

    /// A solver with empty sums.
    pub fn new(setup: OnlineSetup) -> Result<Self, OnlineError> {
        let n = setup.directions.len();
        if n < 3 {
            return Err(OnlineError::TooFewLights(n));
        }
        if let Some(j) = setup
            .directions
            .iter()
            .position(|d| !d.is_finite() || d.normalized().is_none())
        {
            return Err(OnlineError::BadDirection(j));
        }
        if !matches!(setup.channels, 1 | 3) {
            return Err(OnlineError::Setup(format!(
                "{} channels (1 or 3 are solved)",
                setup.channels
            )));
        }
        if setup.width == 0 || setup.rows.end > setup.height || setup.rows.is_empty() {
            return Err(OnlineError::Setup(format!(
                "rows {:?} of an image {}x{}",
                setup.rows, setup.width, setup.height
            )));
        }
        if setup.saturation_level.is_nan() {
            return Err(OnlineError::Setup("saturation level is NaN".to_owned()));
        }
        let band = setup.width * setup.rows.len();
        if let Some(m) = &setup.mask {
            if m.len() != band {
                return Err(OnlineError::Setup(format!(
                    "the mask is {} pixels but the band has {band}",
                    m.len()
                )));
            }
        }
        if let Some(h) = &setup.heights_mm {
            if h.len() != band {
                return Err(OnlineError::HeightsSize {
                    found: h.len(),
                    expected: band,
                });
            }
        }
        if let Some(near) = &setup.near {
            if near.leds_mm.len() < n {
                return Err(OnlineError::NearCount {
                    found: near.leds_mm.len(),
                    lights: n,
                });
            }
        }
        let lights = build_lights(&setup)?;
        let planes = Self::planes_for(setup.channels);
        let w = setup.width;
        let row = RowState {
            acc: vec![0.0; planes * w],
            est: vec![0.0; EST * w],
            added: LightSet::new(n),
            pending: LightSet::new(n),
            since_refresh: 0,
            estimated: false,
            saturated: 0,
        };
        Ok(Self {
            rows: vec![row; setup.rows.len()],
            setup,
            lights,
            phase: Phase::Running,
            planes,
        })
    }

    /// The setup given to [`OnlineSolver::new`] (heights as last set).
    #[must_use]
    pub fn setup(&self) -> &OnlineSetup {
        &self.setup
    }

    /// Adds a frame, or a band of its rows. Rows outside this solver's band
    /// are skipped. In the final pass, and for pending lights, only rows
    /// where the light is pending take it (others skip it silently: feed
    /// whole frames again without bookkeeping); elsewhere a light given
    /// twice to a row is an error, and nothing is added.
    pub fn add(&mut self, frame: &FrameRows<'_>) -> Result<(), OnlineError> {
        let (w, c) = (self.setup.width, self.setup.channels);
        let n = self.lights.n;
        if frame.light >= n {
            return Err(OnlineError::NoSuchLight {
                light: frame.light,
                lights: n,
            });
        }
        let len = frame.samples.len();
        let row_len = w * c;
        let frame_rows = len / row_len.max(1);
        if !len.is_multiple_of(row_len) || frame.row0 + frame_rows > self.setup.height {
            return Err(OnlineError::FrameShape {
                light: frame.light,
                found: len,
                width: w,
                channels: c,
                rows: frame.row0..frame.row0 + frame_rows,
            });
        }
        let band = self.setup.rows.clone();
        let lo = frame.row0.max(band.start);
        let hi = (frame.row0 + frame_rows).min(band.end);
        if lo >= hi {
            return Ok(());
        }
        let j = frame.light;
        if self.phase == Phase::Running {
            for y in lo..hi {
                let r = &self.rows[y - band.start];
                if r.added.contains(j) && !r.pending.contains(j) {
                    return Err(OnlineError::Duplicate { light: j, row: y });
                }
            }
        }
        let ctx = RowCtx {
            setup: &self.setup,
            lights: &self.lights,
            planes: self.planes,
            phase: self.phase,
        };
        let skip = lo - band.start;
        self.rows[skip..hi - band.start]
            .par_iter_mut()
            .enumerate()
            .for_each_init(RowScratch::default, |s, (k, row)| {
                let y = lo + k;
                let start = (y - frame.row0) * row_len;
                ctx.row(
                    row,
                    y,
                    j,
                    &frame.samples,
                    start..start + row_len,
                    frame.codes,
                    s,
                );
            });
        Ok(())
    }

    /// Replaces the surface heights (mm, one per pixel of the band) used by
    /// the near-light model for the frames added from now on.
    pub fn set_heights_mm(&mut self, heights_mm: Option<Vec<f32>>) -> Result<(), OnlineError> {
        let band = self.setup.width * self.setup.rows.len();
        if let Some(h) = &heights_mm {
            if h.len() != band {
                return Err(OnlineError::HeightsSize {
                    found: h.len(),
                    expected: band,
                });
            }
        }
        self.setup.heights_mm = heights_mm;
        Ok(())
    }

    /// Lights that some row wants fed again, ascending.
    #[must_use]
    pub fn pending_lights(&self) -> Vec<usize> {
        (0..self.lights.n)
            .filter(|&j| self.rows.iter().any(|r| r.pending.contains(j)))
            .collect()
    }

    /// Lights added to every row of the band in this pass, pending ones
    /// not counted.
    #[must_use]
    pub fn lights_complete(&self) -> usize {
        (0..self.lights.n)
            .filter(|&j| {
                self.rows
                    .iter()
                    .all(|r| r.added.contains(j) && !r.pending.contains(j))
            })
            .count()
    }

    /// Whether this is the final pass ([`OnlineSolver::into_final_pass`]).
    #[must_use]
    pub fn is_final_pass(&self) -> bool {
        self.phase == Phase::Final
    }

    /// The maps from the sums so far (the band's pixels, row-major). In
    /// the final pass, once every pending light is fed, the final maps.
    #[must_use]
    pub fn maps(&self) -> PsResult {
        let w = self.setup.width;
        let band = w * self.setup.rows.len();
        let mut normals = vec![[f32::NAN; 3]; band];
        let mut albedo = vec![[f32::NAN; 3]; band];
        let mut inliers = vec![0u16; band];
        let mut residual = vec![f32::NAN; band];
        let unit = if self.setup.full_scale.is_finite() && self.setup.full_scale > 0.0 {
            1.0 / self.setup.full_scale
        } else {
            1.0
        };
        let (planes, channels) = (self.planes, self.setup.channels);
        let mask = self.setup.mask.as_deref();
        normals
            .par_chunks_mut(w)
            .zip(albedo.par_chunks_mut(w))
            .zip(inliers.par_chunks_mut(w))
            .zip(residual.par_chunks_mut(w))
            .zip(self.rows.par_iter())
            .enumerate()
            .for_each(|(k, ((((n, a), i), r), row))| {
                for x in 0..w {
                    if mask.is_some_and(|m| !m[k * w + x]) {
                        continue;
                    }
                    let acc = |p: usize| f64::from(row.acc[p * w + x]);
                    let Some(px) = pixel_maps(&acc, planes, channels) else {
                        continue;
                    };
                    n[x] = px.normal;
                    a[x] = px.albedo.map(|v| v * unit);
                    i[x] = px.inliers;
                    r[x] = px.residual;
                }
            });
        let saturated = self.rows.iter().map(|r| r.saturated).sum();
        let stats = crate::ps::summarize(
            &normals,
            &inliers,
            &residual,
            mask,
            self.lights.n,
            saturated,
        );
        PsResult {
            width: w,
            height: self.setup.rows.len(),
            solver: SolverId::Robust,
            normals,
            albedo,
            inliers,
            residual,
            stats,
        }
    }

    /// Starts the final pass: every row's estimate is refreshed from its
    /// sums and frozen, the sums restart, and every light added so far is
    /// pending; `heights_mm` (if given) replaces the near-light heights.
    /// Feed every pending light again, then [`OnlineSolver::maps`].
    pub fn into_final_pass(mut self, heights_mm: Option<Vec<f32>>) -> Result<Self, OnlineError> {
        if heights_mm.is_some() {
            self.set_heights_mm(heights_mm)?;
        }
        let w = self.setup.width;
        let opt = self.setup.options;
        self.rows.par_iter_mut().for_each(|row| {
            let tested = row.estimated;
            refresh_row(row, w, tested, &opt);
            row.acc.fill(0.0);
            row.pending = row.added.clone();
            row.saturated = 0;
            row.estimated = true;
        });
        self.phase = Phase::Final;
        Ok(self)
    }
}

fn build_lights(setup: &OnlineSetup) -> Result<Lights, OnlineError> {
    let n = setup.directions.len();
    let ch = setup.channels;
    let mut inv_rgb = vec![1.0; n * ch];
    let mut falloff = vec![None; n];
    if let Some(cal) = &setup.calibration {
        if cal.lights.len() != n {
            return Err(OnlineError::CalibrationCount {
                calibrated: cal.lights.len(),
                lights: n,
            });
        }
        for (j, l) in cal.lights.iter().enumerate() {
            for c in 0..ch {
                inv_rgb[j * ch + c] = crate::ps::inverse_intensity(l.rgb, ch, c);
            }
            falloff[j] = l.falloff;
        }
    }
    Ok(Lights {
        n,
        dirs: setup.directions.iter().map(|d| [d.x, d.y, d.z]).collect(),
        emits: inv_rgb
            .chunks_exact(ch)
            .map(|c| c.iter().all(|&x| x > 0.0))
            .collect(),
        inv_rgb,
        falloff,
    })
}

/// One pixel's maps from its sums.
struct PixelMaps {
    normal: [f32; 3],
    albedo: [f32; 3],
    inliers: u16,
    residual: f32,
}

/// Whether a pixel's lights span the directions well enough to replace
/// its estimate: `det A / trace^3`, 1/27 for lights all round, at least a
/// tenth of that.
fn well_spread(acc: &impl Fn(usize) -> f64) -> bool {
    let [xx, xy, xz, yy, yz, zz] = [acc(XX), acc(XY), acc(XZ), acc(YY), acc(YZ), acc(ZZ)];
    let det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz);
    let trace = xx + yy + zz;
    det > trace * trace * trace / 270.0
}

/// The fit `G` of a pixel's sums, `|G|` and its RMS residual (absolute).
fn pixel_fit(acc: &impl Fn(usize) -> f64) -> Option<([f64; 3], f64, f64)> {
    let count = acc(CNT);
    if count < 2.5 {
        return None;
    }
    let a = [acc(XX), acc(XY), acc(XZ), acc(YY), acc(YZ), acc(ZZ)];
    let b = [acc(BX), acc(BY), acc(BZ)];
    let g = crate::ps::solve3(a, b)?;
    let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
    if !(norm > 0.0) || !norm.is_finite() {
        return None;
    }
    // sum (g_j - l_j.G)^2 = sum g^2 - 2 G.b + G'AG; clamped at 0 against rounding.
    let gb = g[0] * b[0] + g[1] * b[1] + g[2] * b[2];
    let aga = g[0] * (a[0] * g[0] + a[1] * g[1] + a[2] * g[2])
        + g[1] * (a[1] * g[0] + a[3] * g[1] + a[4] * g[2])
        + g[2] * (a[2] * g[0] + a[4] * g[1] + a[5] * g[2]);
    let rss = (acc(G2) - 2.0 * gb + aga).max(0.0);
    Some((g, norm, (rss / count).sqrt()))
}

fn pixel_maps(acc: &impl Fn(usize) -> f64, planes: usize, channels: usize) -> Option<PixelMaps> {
    let (g, norm, rms) = pixel_fit(acc)?;
    let albedo = if channels == 3 && planes > S0 {
        // The colour of the inliers' values: exact for Lambertian data,
        // whose channels are proportional light by light.
        let s = [acc(S0), acc(S0 + 1), acc(S0 + 2)];
        let mean = (s[0] + s[1] + s[2]) / 3.0;
        if mean > 0.0 {
            s.map(|v| (norm * v / mean) as f32)
        } else {
            [norm as f32; 3]
        }
    } else {
        [norm as f32; 3]
    };
    Some(PixelMaps {
        normal: g.map(|v| (v / norm) as f32),
        albedo,
        inliers: acc(CNT).min(f64::from(u16::MAX)) as u16,
        residual: (rms / norm) as f32,
    })
}

/// The RMS of a standard normal variable kept within `[-below, above]`:
/// the sums of tested samples see their noise through that window, so
/// their RMS divided by this is the noise's scale again (without it, each
/// refresh would narrow the window further).
fn truncated_rms(below: f64, above: f64) -> f64 {
    let pdf = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let cdf = |x: f64| 0.5 * (1.0 + erf(x / std::f64::consts::SQRT_2));
    let kept = cdf(above) - cdf(-below);
    let second = kept - above * pdf(above) - below * pdf(below);
    if kept > 0.0 && second > 0.0 {
        (second / kept).sqrt()
    } else {
        1.0
    }
}

/// The error function (Abramowitz and Stegun 7.1.26, |error| < 1.5e-7).
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let y = 1.0 - poly * (-x * x).exp();
    if x < 0.0 {
        -y
    } else {
        y
    }
}

/// Refreshes a row's estimate from its sums (pixels whose sums do not
/// solve keep the estimate they had); `tested`: the sums hold tested
/// samples only.
fn refresh_row(row: &mut RowState, w: usize, tested: bool, opt: &OnlineOptions) {
    let min_count = opt.warmup_frames.max(3) as f64;
    let opt = &opt.robust;
    let window = if tested {
        truncated_rms(
            f64::from(opt.residual_sigmas),
            f64::from(opt.highlight_sigmas),
        )
    } else {
        1.0
    };
    for x in 0..w {
        let acc = |p: usize| f64::from(row.acc[p * w + x]);
        // A good estimate is kept until the tested samples alone are as
        // many and as well spread: a few lights of one ring would pull it
        // off, and it would then test the rest against itself.
        if tested && (acc(CNT) < min_count || !well_spread(&acc)) {
            continue;
        }
        if let Some((g, norm, rms)) = pixel_fit(&acc) {
            // ps.rs's scale is 1.2533 x the mean |residual| of the fit set,
            // about the RMS for normal noise.
            let scale = (rms / window).max(f64::from(opt.min_scale_fraction) * norm);
            row.est[x] = g[0] as f32;
            row.est[w + x] = g[1] as f32;
            row.est[2 * w + x] = g[2] as f32;
            row.est[3 * w + x] = scale as f32;
        }
    }
}

/// What a row update needs, shared by the threads.
struct RowCtx<'a> {
    setup: &'a OnlineSetup,
    lights: &'a Lights,
    planes: usize,
    phase: Phase,
}

impl RowCtx<'_> {
    /// Adds light `j`'s samples of image row `y` to `row`, as the phase and
    /// the row's bookkeeping say.
    #[allow(clippy::too_many_arguments)]
    fn row(
        &self,
        row: &mut RowState,
        y: usize,
        j: usize,
        samples: &FrameSamples<'_>,
        range: std::ops::Range<usize>,
        codes: Option<&CodeTable>,
        s: &mut RowScratch,
    ) {
        let pending = row.pending.contains(j);
        match self.phase {
            Phase::Final if !pending => return,
            Phase::Running if row.added.contains(j) && !pending => return,
            _ => {}
        }
        self.values(y, j, samples, range, codes, s, row);
        self.accumulate(row, y, s);
        if pending {
            row.pending.remove(j);
        } else {
            row.added.insert(j);
        }
        if self.phase == Phase::Final {
            return;
        }
        row.since_refresh += 1;
        let opt = &self.setup.options;
        let w = self.setup.width;
        if !row.estimated {
            if row.added.count() >= opt.warmup_frames.max(3) {
                refresh_row(row, w, false, opt);
                // Warm-up lights were untested: they start again, tested.
                row.acc.fill(0.0);
                row.saturated = 0;
                row.pending = row.added.clone();
                row.estimated = true;
                row.since_refresh = 0;
            }
        } else if row.since_refresh >= opt.refresh_every.max(1) {
            refresh_row(row, w, true, opt);
            row.since_refresh = 0;
        }
    }

    /// Fills `s` with row `y`'s calibrated values, grey measurements,
    /// usable flags and light directions under light `j`; counts saturated
    /// pixels into `row`.
    #[allow(clippy::too_many_arguments)]
    fn values(
        &self,
        y: usize,
        j: usize,
        samples: &FrameSamples<'_>,
        range: std::ops::Range<usize>,
        codes: Option<&CodeTable>,
        s: &mut RowScratch,
        row: &mut RowState,
    ) {
        let (w, ch) = (self.setup.width, self.setup.channels);
        for v in s.v.iter_mut().take(ch) {
            v.resize(w, 0.0);
        }
        for v in [&mut s.g, &mut s.usable, &mut s.dx, &mut s.dy, &mut s.dz] {
            v.resize(w, 0.0);
        }
        // Linear samples, planar.
        match samples {
            FrameSamples::U8(d) => {
                let d = &d[range];
                for c in 0..ch {
                    let table = codes.and_then(|t| t.channels().get(c.min(t.channels().len() - 1)));
                    let out = &mut s.v[c];
                    match table {
                        Some(t) => {
                            for (o, px) in out.iter_mut().zip(d.chunks_exact(ch)) {
                                *o = t[usize::from(px[c])];
                            }
                        }
                        None => {
                            for (o, px) in out.iter_mut().zip(d.chunks_exact(ch)) {
                                *o = f32::from(px[c]);
                            }
                        }
                    }
                }
            }
            FrameSamples::U16(d) => {
                let d = &d[range];
                for c in 0..ch {
                    for (o, px) in s.v[c].iter_mut().zip(d.chunks_exact(ch)) {
                        *o = f32::from(px[c]);
                    }
                }
            }
            FrameSamples::F32(d) => {
                let d = &d[range];
                for c in 0..ch {
                    for (o, px) in s.v[c].iter_mut().zip(d.chunks_exact(ch)) {
                        *o = px[c];
                    }
                }
            }
        }
        let sat = self.setup.saturation_level;
        let emits = self.lights.emits[j];
        let mut saturated = 0u64;
        for x in 0..w {
            let (mut ok, mut clipped) = (emits, false);
            for c in 0..ch {
                let raw = s.v[c][x];
                clipped |= raw >= sat;
                ok &= (raw < sat) & (raw > -f32::INFINITY);
            }
            saturated += u64::from(clipped);
            s.usable[x] = if ok { 1.0 } else { 0.0 };
        }
        row.saturated += saturated;
        for c in 0..ch {
            let inv = self.lights.inv_rgb[j * ch + c];
            for (v, &u) in s.v[c].iter_mut().zip(&s.usable) {
                let x = *v * inv;
                *v = if u > 0.0 { x } else { 0.0 };
            }
        }
        let d = self.lights.dirs[j];
        match &self.setup.near {
            Some(near) => self.near_row(near, y, j, s),
            None => {
                s.dx.fill(d[0]);
                s.dy.fill(d[1]);
                s.dz.fill(d[2]);
            }
        }
        let third = 1.0 / ch as f32;
        let falloff = self.lights.falloff[j];
        let (height, band_w) = (self.setup.height, w);
        for x in 0..w {
            let mut usable = s.usable[x];
            let mut sum = 0.0f32;
            if let Some(f) = &falloff {
                let (u, v) = crate::falloff::coords(y * band_w + x, band_w, height);
                let field =
                    f[0] + f[1] * u + f[2] * v + f[3] * (u * u) + f[4] * (u * v) + f[5] * (v * v);
                let inv_f = if field > 0.0 { 1.0 / field } else { 0.0 };
                for c in 0..ch {
                    let vc = s.v[c][x] * inv_f;
                    s.v[c][x] = vc;
                    sum += vc;
                }
                if !(field > 0.0) {
                    usable = 0.0;
                }
            } else {
                for c in 0..ch {
                    sum += s.v[c][x];
                }
            }
            s.usable[x] = usable;
            s.g[x] = usable * sum * third;
        }
        if let (Some(cfa), 3) = (&self.setup.cfa, ch) {
            for x in 0..w {
                let own = cfa.colour_at(x, y);
                s.g[x] = s.usable[x] * s.v[own][x];
            }
        }
    }

    /// Near lights: row `y`'s directions to LED `j` and its irradiance,
    /// divided out of the values (as ps.rs's near_lights and gather).
    fn near_row(&self, near: &NearGeometry, y: usize, j: usize, s: &mut RowScratch) {
        let (w, h, ch) = (self.setup.width, self.setup.height, self.setup.channels);
        let band_row = y - self.setup.rows.start;
        let heights = self
            .setup
            .heights_mm
            .as_deref()
            .map(|hs| &hs[band_row * w..(band_row + 1) * w]);
        for x in 0..w {
            let h_mm = heights
                .map(|hs| hs[x])
                .filter(|h| h.is_finite())
                .unwrap_or(0.0);
            let point = near.point_mm(x, y, w, h, h_mm);
            let (d, irradiance) = near.light_at(j, point);
            s.dx[x] = d.x;
            s.dy[x] = d.y;
            s.dz[x] = d.z;
            let inv = if irradiance > 1e-6 {
                1.0 / irradiance
            } else {
                0.0
            };
            if inv > 0.0 {
                for c in 0..ch {
                    s.v[c][x] *= inv;
                }
            } else {
                s.usable[x] = 0.0;
                for c in 0..ch {
                    s.v[c][x] = 0.0;
                }
            }
        }
    }

    /// Tests row `y`'s measurements in `s` against the row's estimate and
    /// adds the inliers to its sums.
    fn accumulate(&self, row: &mut RowState, y: usize, s: &RowScratch) {
        let w = self.setup.width;
        let ch = self.setup.channels;
        let opt = &self.setup.options.robust;
        let band_row = y - self.setup.rows.start;
        let mask = self
            .setup
            .mask
            .as_deref()
            .map(|m| &m[band_row * w..(band_row + 1) * w]);
        let tested = row.estimated;
        let (below, above, floor_f) = (
            opt.residual_sigmas,
            opt.highlight_sigmas,
            opt.shadow_fraction,
        );
        let planes = self.planes;
        let (acc, est) = (&mut row.acc, &row.est);
        for x in 0..w {
            let mut wgt = s.usable[x];
            if mask.is_some_and(|m| !m[x]) {
                wgt = 0.0;
            }
            let (lx, ly, lz, g) = (s.dx[x], s.dy[x], s.dz[x], s.g[x]);
            let scale = est[3 * w + x];
            if tested && scale > 0.0 {
                let (gx, gy, gz) = (est[x], est[w + x], est[2 * w + x]);
                let norm = (gx * gx + gy * gy + gz * gz).sqrt();
                let pred = lx * gx + ly * gy + lz * gz;
                let r = g - pred;
                let keep =
                    pred > 0.0 && g > floor_f * norm && r >= -below * scale && r <= above * scale;
                if !keep {
                    wgt = 0.0;
                }
            }
            if wgt == 0.0 {
                continue;
            }
            let (wx, wy, wz) = (lx, ly, lz);
            acc[XX * w + x] += wx * lx;
            acc[XY * w + x] += wx * ly;
            acc[XZ * w + x] += wx * lz;
            acc[YY * w + x] += wy * ly;
            acc[YZ * w + x] += wy * lz;
            acc[ZZ * w + x] += wz * lz;
            acc[BX * w + x] += wx * g;
            acc[BY * w + x] += wy * g;
            acc[BZ * w + x] += wz * g;
            acc[CNT * w + x] += 1.0;
            acc[G2 * w + x] += g * g;
            if ch == 3 && planes > S0 {
                for c in 0..3 {
                    acc[(S0 + c) * w + x] += s.v[c][x];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
    use super::*;
    use crate::geometry::fibonacci_hemisphere;
    use crate::progress::Progress;
    use crate::ps::{angular_error_deg, PsInput, PsOptions};
    use crate::sim::{CaptureOptions, SimLight, TabletSpec, VirtualTablet};
    use crate::stack::{ImageStack, SampleDepth};

    fn tablet(w: usize, h: usize) -> VirtualTablet {
        VirtualTablet::generate(&TabletSpec {
            width: w,
            height: h,
            seed: 11,
            lines: 4,
        })
    }

    /// Frames as 16-bit RGB samples, and the stack of them.
    fn frames(
        t: &VirtualTablet,
        dirs: &[Vec3],
        opt: &CaptureOptions,
    ) -> (Vec<Vec<u16>>, ImageStack) {
        let imgs: Vec<_> = SimLight::white(dirs)
            .iter()
            .enumerate()
            .map(|(j, l)| t.render(l, opt, j as u64))
            .collect();
        let raw = imgs.iter().map(|i| i.to_rgb16().into_raw()).collect();
        (raw, ImageStack::from_images(imgs, &[]).unwrap())
    }

    fn setup(t: &VirtualTablet, dirs: &[Vec3], stack: &ImageStack) -> OnlineSetup {
        OnlineSetup {
            width: t.width,
            height: t.height,
            rows: 0..t.height,
            channels: 3,
            directions: dirs.to_vec(),
            calibration: None,
            near: None,
            heights_mm: None,
            mask: None,
            cfa: None,
            saturation_level: stack.saturation_level(),
            full_scale: stack.depth().full_scale(),
            options: OnlineOptions::default(),
        }
    }

    /// Feeds every frame in order, each pending light again as soon as it
    /// is pending (as the kiosk does from its band store).
    fn feed(s: &mut OnlineSolver, raw: &[Vec<u16>], order: &[usize]) {
        for &j in order {
            s.add(&frame(raw, j)).unwrap();
            for p in s.pending_lights() {
                s.add(&frame(raw, p)).unwrap();
            }
        }
    }

    fn frame(raw: &[Vec<u16>], j: usize) -> FrameRows<'_> {
        FrameRows {
            light: j,
            row0: 0,
            samples: FrameSamples::U16(&raw[j]),
            codes: None,
        }
    }

    fn final_pass(s: OnlineSolver, raw: &[Vec<u16>], heights: Option<Vec<f32>>) -> OnlineSolver {
        let mut s = s.into_final_pass(heights).unwrap();
        for j in 0..raw.len() {
            s.add(&frame(raw, j)).unwrap();
        }
        assert!(s.pending_lights().is_empty());
        s
    }

    fn err(t: &VirtualTablet, r: &PsResult) -> (f64, f64) {
        let (mean, max, _) = angular_error_deg(&r.normals, &t.normals, Some(&t.tablet_mask));
        (mean, max)
    }

    /// Heights in mm from normals, as the pipeline integrates them.
    fn heights(r: &PsResult, mm_per_px: f32) -> Vec<f32> {
        let z = crate::depth::integrate_poisson(&r.normals, r.width, r.height).unwrap();
        let mut sorted: Vec<f32> = z.iter().copied().filter(|v| v.is_finite()).collect();
        let k = sorted.len() / 50;
        let floor = *sorted.select_nth_unstable_by(k, f32::total_cmp).1;
        z.iter()
            .map(|&v| {
                if v.is_finite() {
                    ((v - floor) * mm_per_px).max(0.0)
                } else {
                    0.0
                }
            })
            .collect()
    }

    #[test]
    fn distant_lights_match_the_robust_solve() {
        let t = tablet(160, 120);
        let dirs = fibonacci_hemisphere(96, 12.0);
        let mut opt = CaptureOptions::realistic(SampleDepth::U16);
        opt.near_lights = None;
        opt.vignetting = 0.0;
        let (raw, stack) = frames(&t, &dirs, &opt);
        let input = PsInput {
            stack: stack.view(),
            directions: &dirs,
            calibration: None,
            mask: None,
            near: None,
            cfa: None,
        };
        let ps = crate::ps::solve(&input, &PsOptions::default(), &Progress::none()).unwrap();
        let mut s = OnlineSolver::new(setup(&t, &dirs, &stack)).unwrap();
        // A dome's order: by ring, not spread over the hemisphere.
        let order: Vec<usize> = (0..dirs.len()).collect();
        feed(&mut s, &raw, &order);
        assert_eq!(s.lights_complete(), dirs.len());
        let first = s.maps();
        let one = final_pass(s, &raw, None);
        let two = final_pass(one.clone(), &raw, None).maps();
        let last = one.maps();
        let (e_ps, e_first, e_final, e_two) =
            (err(&t, &ps), err(&t, &first), err(&t, &last), err(&t, &two));
        eprintln!("distant: ps robust {e_ps:?}, online first {e_first:?}, one final pass {e_final:?}, two {e_two:?} (mean, max deg)");
        // Measured: ps 0.21, first 0.98, one pass 0.58, two 0.34.
        assert!(e_first.0 < 1.5, "{e_first:?}");
        assert!(e_final.0 < 0.8, "{e_final:?}");
        assert!(e_two.0 < 2.0 * e_ps.0, "{e_two:?} vs {e_ps:?}");
        // Albedo agrees with the solver's.
        let (mut sum, mut n) = (0.0f64, 0usize);
        for p in 0..t.width * t.height {
            if t.tablet_mask[p] && ps.is_defined(p) && last.is_defined(p) {
                for c in 0..3 {
                    sum += f64::from((last.albedo[p][c] / ps.albedo[p][c] - 1.0).abs());
                    n += 1;
                }
            }
        }
        eprintln!("albedo: mean relative difference {:.4}", sum / n as f64);
        assert!(sum / (n as f64) < 0.05);
        assert!(last.stats.solved >= ps.stats.solved * 99 / 100);
    }

    #[test]
    fn near_lights_match_the_robust_solve_at_the_same_heights() {
        let t = tablet(160, 120);
        let dirs = fibonacci_hemisphere(96, 12.0);
        let mut opt = CaptureOptions::realistic(SampleDepth::U16);
        opt.vignetting = 0.0;
        let near = opt.near_lights.unwrap();
        let geometry = near.geometry(&dirs);
        let mm = near.field_width_mm / t.width as f32;
        let (raw, stack) = frames(&t, &dirs, &opt);
        let mut st = setup(&t, &dirs, &stack);
        st.near = Some(geometry.clone());
        let mut s = OnlineSolver::new(st).unwrap();
        let order: Vec<usize> = (0..dirs.len()).collect();
        feed(&mut s, &raw, &order);
        let first = s.maps();
        // Heights from the first maps, one final pass at them.
        let h1 = heights(&first, mm);
        let one = final_pass(s, &raw, Some(h1.clone()));
        let h2 = heights(&one.maps(), mm);
        let two = final_pass(one.clone(), &raw, Some(h2)).maps();
        let last = one.maps();
        let ps_at = |h: &[f32]| {
            let input = PsInput {
                stack: stack.view(),
                directions: &dirs,
                calibration: None,
                mask: None,
                near: Some(crate::ps::NearField {
                    geometry: &geometry,
                    image_width: t.width,
                    image_height: t.height,
                    row0: 0,
                    heights_mm: Some(h),
                }),
                cfa: None,
            };
            crate::ps::solve(&input, &PsOptions::default(), &Progress::none()).unwrap()
        };
        let ps = ps_at(&h1);
        let (e_ps, e_first, e_final, e_two) =
            (err(&t, &ps), err(&t, &first), err(&t, &last), err(&t, &two));
        eprintln!("near: ps robust {e_ps:?}, online first {e_first:?}, one final pass {e_final:?}, two {e_two:?} (mean, max deg)");
        assert!(e_first.0 < 1.5, "{e_first:?}");
        assert!(e_final.0 < 0.8, "{e_final:?}");
        assert!(e_two.0 < 2.0 * e_ps.0, "{e_two:?} vs {e_ps:?}");
    }

    fn bits(r: &PsResult) -> Vec<u32> {
        r.normals
            .iter()
            .chain(&r.albedo)
            .flat_map(|v| v.map(f32::to_bits))
            .chain(r.residual.iter().map(|v| v.to_bits()))
            .chain(r.inliers.iter().map(|&v| u32::from(v)))
            .collect()
    }

    #[test]
    fn threads_and_row_bands_do_not_change_a_bit() {
        let t = tablet(48, 37);
        let dirs = fibonacci_hemisphere(30, 15.0);
        let opt = CaptureOptions::realistic(SampleDepth::U16);
        let (raw, stack) = frames(&t, &dirs, &opt);
        let mut st = setup(&t, &dirs, &stack);
        st.near = Some(opt.near_lights.unwrap().geometry(&dirs));
        let order: Vec<usize> = (0..dirs.len()).rev().collect();
        let run = |threads: usize, band_rows: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut s = OnlineSolver::new(st.clone()).unwrap();
                let w3 = t.width * 3;
                let add = |s: &mut OnlineSolver, j: usize| {
                    for (k, rows) in raw[j].chunks(band_rows * w3).enumerate() {
                        s.add(&FrameRows {
                            light: j,
                            row0: k * band_rows,
                            samples: FrameSamples::U16(rows),
                            codes: None,
                        })
                        .unwrap();
                    }
                };
                for &j in &order {
                    add(&mut s, j);
                    for p in s.pending_lights() {
                        add(&mut s, p);
                    }
                }
                let first = s.maps();
                let mut s = s.into_final_pass(None).unwrap();
                for j in 0..dirs.len() {
                    add(&mut s, j);
                }
                (bits(&first), bits(&s.maps()))
            })
        };
        let a = run(1, t.height);
        let b = run(3, 7);
        assert!(a.0 == b.0, "first maps differ");
        assert!(a.1 == b.1, "final maps differ");
    }

    #[test]
    fn a_band_solver_solves_its_rows_as_the_whole_image_does() {
        let t = tablet(40, 30);
        let dirs = fibonacci_hemisphere(24, 15.0);
        let opt = CaptureOptions::realistic(SampleDepth::U16);
        let (raw, stack) = frames(&t, &dirs, &opt);
        let mut st = setup(&t, &dirs, &stack);
        st.near = Some(opt.near_lights.unwrap().geometry(&dirs));
        let order: Vec<usize> = (0..dirs.len()).collect();
        let mut whole = OnlineSolver::new(st.clone()).unwrap();
        feed(&mut whole, &raw, &order);
        st.rows = 11..23;
        let mut band = OnlineSolver::new(st).unwrap();
        feed(&mut band, &raw, &order);
        let (a, b) = (whole.maps(), band.maps());
        let px = 11 * t.width..23 * t.width;
        assert_eq!(b.normals.len(), px.len());
        for (p, q) in px.zip(0..) {
            assert_eq!(
                a.normals[p].map(f32::to_bits),
                b.normals[q].map(f32::to_bits)
            );
        }
    }

    #[test]
    fn codes_through_a_table_solve_as_their_linear_values() {
        let t = tablet(40, 30);
        let dirs = fibonacci_hemisphere(24, 15.0);
        let mut opt = CaptureOptions::realistic(SampleDepth::U8);
        opt.near_lights = None;
        let table = CodeTable::new(&crate::transfer::Transfer::Srgb, 3);
        let codes: Vec<Vec<u8>> = SimLight::white(&dirs)
            .iter()
            .enumerate()
            .map(|(j, l)| t.render(l, &opt, j as u64).to_rgb8().into_raw())
            .collect();
        let linear: Vec<Vec<f32>> = codes
            .iter()
            .map(|f| {
                f.iter()
                    .enumerate()
                    .map(|(i, &c)| table.get(i % 3, c))
                    .collect()
            })
            .collect();
        let st = OnlineSetup {
            width: t.width,
            height: t.height,
            rows: 0..t.height,
            channels: 3,
            directions: dirs.clone(),
            calibration: None,
            near: None,
            heights_mm: None,
            mask: None,
            cfa: None,
            saturation_level: 64000.0,
            full_scale: 65535.0,
            options: OnlineOptions::default(),
        };
        let (mut a, mut b) = (
            OnlineSolver::new(st.clone()).unwrap(),
            OnlineSolver::new(st).unwrap(),
        );
        for j in 0..dirs.len() {
            a.add(&FrameRows {
                light: j,
                row0: 0,
                samples: FrameSamples::U8(&codes[j]),
                codes: Some(&table),
            })
            .unwrap();
            b.add(&FrameRows {
                light: j,
                row0: 0,
                samples: FrameSamples::F32(&linear[j]),
                codes: None,
            })
            .unwrap();
        }
        assert!(bits(&a.maps()) == bits(&b.maps()));
        assert!(a.maps().stats.solved > 0);
    }

    #[test]
    fn a_light_given_twice_is_refused_and_adds_nothing() {
        let t = tablet(16, 12);
        let dirs = fibonacci_hemisphere(8, 15.0);
        let (raw, stack) = frames(&t, &dirs, &CaptureOptions::ideal(SampleDepth::U16));
        let mut s = OnlineSolver::new(setup(&t, &dirs, &stack)).unwrap();
        s.add(&frame(&raw, 3)).unwrap();
        let before = bits(&s.maps());
        assert_eq!(
            s.add(&frame(&raw, 3)),
            Err(OnlineError::Duplicate { light: 3, row: 0 })
        );
        assert!(bits(&s.maps()) == before);
        let short = FrameRows {
            light: 1,
            row0: 0,
            samples: FrameSamples::U16(&raw[1][..7]),
            codes: None,
        };
        assert!(matches!(s.add(&short), Err(OnlineError::FrameShape { .. })));
    }
}

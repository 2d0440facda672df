//! The solve stage, with the PTM and HSH fits: one pass over the stack's
//! bands, each solved (plugin or built-in) and fitted into the whole
//! image's buffers.

use std::ops::Range;

use wedgelight_plugin_api::LoadedPlugin;
use wedgelight_processing::bands::Source;
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::dome::NearGeometry;
use wedgelight_processing::hsh::{self, HshFit};
use wedgelight_processing::ps::{self, PsOptions, PsResult};
use wedgelight_processing::ptm::{self, PtmFit, PtmFormat};
use wedgelight_processing::raw::CfaPattern;
use wedgelight_processing::stack::{ImageStack, StackView, TILE_PIXELS};
use wedgelight_processing::transfer::DisplayEncoder;
use wedgelight_processing::{Progress, Vec3};

use crate::Error;

/// Which solver runs: a plugin, or the built-in one standing in for it.
#[derive(Clone, Copy)]
pub(crate) enum SolverChoice<'a> {
    Plugin(&'a LoadedPlugin),
    Builtin,
}

/// What the pass produces besides the photometric-stereo result.
pub(crate) struct Fits {
    pub(crate) ptm: Option<PtmFit>,
    pub(crate) hsh: Option<HshFit>,
    /// Seconds spent in the PTM fitter, over all bands.
    pub(crate) ptm_fit_s: f64,
}

pub(crate) struct FitRequest<'a> {
    /// The PTM's layout and its fitter plugin (`None`: built-in).
    pub(crate) ptm: Option<(PtmFormat, Option<&'a LoadedPlugin>)>,
    /// The HSH fitter plugin (`None`: built-in), when an RTI is wanted.
    pub(crate) hsh: Option<Option<&'a LoadedPlugin>>,
    /// For linearised frames: back to the codes the files held, as PTM and
    /// HSH viewers expect their fits to be.
    pub(crate) display: Option<&'a DisplayEncoder>,
}

/// The near-light model for a pass: the LEDs, and the surface heights (mm,
/// whole image) found by the previous pass, if any.
#[derive(Clone, Copy)]
pub(crate) struct Near<'a> {
    pub(crate) geometry: &'a NearGeometry,
    pub(crate) heights_mm: Option<&'a [f32]>,
}

/// What every pass of the solve reads: the stack, its lights and their
/// calibration, the solver and its options. `lp_name` names the input in errors.
#[derive(Clone, Copy)]
pub(crate) struct Pass<'a> {
    pub(crate) source: &'a Source,
    pub(crate) directions: &'a [Vec3],
    pub(crate) calibration: Option<&'a LightCalibration>,
    pub(crate) mask: Option<&'a [bool]>,
    pub(crate) solver: SolverChoice<'a>,
    pub(crate) options: &'a PsOptions,
    pub(crate) cfa: Option<&'a CfaPattern>,
    pub(crate) lp_name: &'a str,
}

/// One band's share of a pass: its rows of the calibration, mask, near
/// field and filter pattern.
struct BandInputs<'a> {
    calibration: Option<&'a LightCalibration>,
    mask: Option<&'a [bool]>,
    near: Option<ps::NearField<'a>>,
    cfa: Option<ps::CfaField<'a>>,
}

/// Solves and fits every band of the pass's source.
/// Under near lights the built-in solver runs (plugins take distant lights).
pub(crate) fn run(
    pass: &Pass<'_>,
    fits: &FitRequest<'_>,
    near: Option<Near<'_>>,
    progress: &Progress<'_>,
) -> Result<(PsResult, Fits), Error> {
    let Pass {
        source,
        directions,
        calibration,
        mask,
        solver: _,
        options,
        cfa,
        lp_name,
    } = *pass;
    let info = source.info();
    let (w, h) = (info.width, info.height);
    let pixels = w * h;
    let mut result = PsResult {
        width: w,
        height: h,
        solver: options.solver,
        normals: vec![[f32::NAN; 3]; pixels],
        albedo: vec![[f32::NAN; 3]; pixels],
        inliers: vec![0; pixels],
        residual: vec![f32::NAN; pixels],
        stats: Default::default(),
    };
    let mut ptm_fit = fits.ptm.map(|(format, _)| PtmFit {
        width: w,
        height: h,
        format,
        coefficients: vec![0.0; pixels * if format == PtmFormat::Lrgb { 6 } else { 18 }],
        rgb: if format == PtmFormat::Lrgb {
            vec![[0.0; 3]; pixels]
        } else {
            Vec::new()
        },
    });
    let mut hsh_fit = fits.hsh.map(|_| HshFit {
        width: w,
        height: h,
        coefficients: vec![0.0; pixels * 3 * hsh::TERMS],
    });
    let bands = source.band_count();
    // One band: the stages report their own progress; many: one step a band.
    let none = Progress::none();
    let inner = if bands == 1 { progress } else { &none };
    if bands > 1 {
        progress.start("solve", bands);
    }
    // Per band: a streamed source may solve a band again, replacing its count.
    let mut saturated = vec![0u64; bands];
    let mut ptm_fit_s = 0.0;
    source.for_each_band(
        |b, rows: Range<usize>, band: &ImageStack| -> Result<(), Error> {
            if progress.is_cancelled() {
                return Err(Error::new("processing was cancelled"));
            }
            let px = rows.start * w..rows.end * w;
            let (chunks, copy) = plugin_chunks(band, pass, near.is_some());
            for sub in &chunks {
                let rows = rows.start + sub.start..rows.start + sub.end;
                let px = rows.start * w..rows.end * w;
                // A solver plugin takes linear samples (the C ABI says
                // so): codes read through a table go over as a 16-bit
                // copy of a few rows; the built-in solver reads the codes.
                let linear = copy
                    .then(|| band.view().linearised_rows(sub.clone()))
                    .flatten();
                let view = match &linear {
                    Some(v) => v.view(),
                    None => band.view(),
                };
                let cal = calibration.map(|c| c.for_rows(rows.clone(), h));
                let part = solve_band(
                    view,
                    pass,
                    BandInputs {
                        calibration: cal.as_ref(),
                        mask: mask.map(|m| &m[px.clone()]),
                        near: near.map(|n| ps::NearField {
                            geometry: n.geometry,
                            image_width: w,
                            image_height: h,
                            row0: rows.start,
                            heights_mm: n.heights_mm.map(|z| &z[px.clone()]),
                        }),
                        cfa: cfa.map(|pattern| ps::CfaField {
                            pattern,
                            row0: rows.start,
                        }),
                    },
                    if chunks.len() > 1 { &none } else { inner },
                )?;
                result.normals[px.clone()].copy_from_slice(&part.normals);
                result.albedo[px.clone()].copy_from_slice(&part.albedo);
                result.inliers[px.clone()].copy_from_slice(&part.inliers);
                result.residual[px.clone()].copy_from_slice(&part.residual);
                saturated[b] = part.stats.saturated_samples;
            }
            let shown = match fits.display {
                Some(d) if fits.ptm.is_some() || fits.hsh.is_some() => d.encode(&band.view()),
                _ => None,
            };
            let fit_view = shown.as_ref().map_or_else(|| band.view(), |s| s.view());
            if let (Some(fit), Some((format, plugin))) = (&mut ptm_fit, fits.ptm) {
                let t_fit = std::time::Instant::now();
                let part = match plugin {
                    Some(p) => crate::plugins::fit_ptm(p, fit_view, directions, format, inner)?,
                    None => ptm::fit(fit_view, directions, format, inner).map_err(|e| {
                        Error::new(format!("the PTM of {lp_name} cannot be fitted: {e}"))
                    })?,
                };
                let per = part.coefficients.len() / px.len().max(1);
                fit.coefficients[px.start * per..px.end * per].copy_from_slice(&part.coefficients);
                if !fit.rgb.is_empty() {
                    fit.rgb[px.clone()].copy_from_slice(&part.rgb);
                }
                ptm_fit_s += t_fit.elapsed().as_secs_f64();
            }
            if let (Some(fit), Some(plugin)) = (&mut hsh_fit, fits.hsh) {
                let part = match plugin {
                    Some(p) => crate::plugins::fit_hsh(p, fit_view, directions)?,
                    None => hsh::fit(fit_view, directions).map_err(|e| {
                        Error::new(format!("the RTI of {lp_name} cannot be fitted: {e}"))
                    })?,
                };
                let per = 3 * hsh::TERMS;
                fit.coefficients[px.start * per..px.end * per].copy_from_slice(&part.coefficients);
            }
            if bands > 1 {
                progress.advance("solve", 1, bands);
            }
            Ok(())
        },
    )?;
    result.stats = ps::summarize(
        &result.normals,
        &result.inliers,
        &result.residual,
        mask,
        source.len(),
        saturated.iter().sum(),
    );
    Ok((
        result,
        Fits {
            ptm: ptm_fit,
            hsh: hsh_fit,
            ptm_fit_s,
        },
    ))
}

/// Row ranges of `band` to solve one at a time: the whole band, except
/// where a solver plugin must take codes read through a table, linearised:
/// then slices of whole tiles of at most [`PLUGIN_COPY_BYTES`] each.
/// The flag says whether they are to be linearised.
fn plugin_chunks(band: &ImageStack, pass: &Pass<'_>, near: bool) -> (Vec<Range<usize>>, bool) {
    let all = 0..band.height();
    let plugin = matches!(pass.solver, SolverChoice::Plugin(_)) && !near && pass.cfa.is_none();
    if !plugin || band.table().is_none() {
        return (vec![all], false);
    }
    let w = band.width();
    // Rows whose pixel count is a whole number of tiles.
    let step = TILE_PIXELS / gcd(w, TILE_PIXELS);
    let row_bytes = (w * band.len() * band.channels() * 2).max(1);
    let rows = (PLUGIN_COPY_BYTES / row_bytes / step).max(1) * step;
    let chunks = (0..band.height())
        .step_by(rows)
        .map(|r| r..(r + rows).min(band.height()))
        .collect();
    (chunks, true)
}

/// The most bytes of linearised samples a plugin solve of codes copies at once.
const PLUGIN_COPY_BYTES: usize = 32 << 20;

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

fn solve_band(
    view: StackView<'_>,
    pass: &Pass<'_>,
    part: BandInputs<'_>,
    progress: &Progress<'_>,
) -> Result<PsResult, Error> {
    let BandInputs {
        calibration,
        mask,
        near,
        cfa,
    } = part;
    let (directions, solver, options) = (pass.directions, pass.solver, pass.options);
    match solver {
        SolverChoice::Plugin(p) if near.is_none() && cfa.is_none() => crate::plugins::solve_with(
            p,
            &crate::plugins::SolveCall {
                solver: options.solver,
                view,
                directions,
                calibration,
                mask,
                robust: &options.robust,
            },
            progress,
        ),
        SolverChoice::Plugin(_) | SolverChoice::Builtin => {
            let input = ps::PsInput {
                stack: view,
                directions,
                calibration,
                mask,
                near,
                cfa,
            };
            ps::solve(&input, options, progress).map_err(Error::from)
        }
    }
}

//! The processing pipeline, in typed stages, shared by every front end
//! (`process`, `demo`, `bench`, the kiosk): lights → calibration → decode
//! (in memory or in bands) → solve with PTM/HSH fits → depth and mesh →
//! the staged write. Outputs appear only when all are complete.
//!
//! One file a stage: `input` and `inputs` (the light file, the capture's
//! record, the light model), `calibrate` (white sheet and intensities),
//! `decode` (memory, band store, or `stream`ed rows), `settle` (near lights'
//! reduced passes, with `near`), `solve` (the full-resolution pass with the
//! fits), `depth`, `write`, and `finished`/`report` (report.json); `plugins`
//! holds the solver and fitters a run asked for. This file runs them in order.
mod calibrate;
mod decode;
mod depth;
mod finished;
mod input;
mod inputs;
pub mod near;
pub mod options;
mod plugins;
pub mod report;
mod settle;
mod solve;
mod stream;
mod write;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use wedgelight_plugin_api::{Kind, LoadedPlugin, PluginHost};
use wedgelight_processing::bands::{self, Budget, Layout};
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::dome::NearGeometry;
use wedgelight_processing::lp::LightFile;
use wedgelight_processing::maps;
use wedgelight_processing::ps::{self, PsOptions, PsResult, SolverId};
use wedgelight_processing::ptm::PtmFormat;
use wedgelight_processing::raw::CfaPattern;
use wedgelight_processing::stack::{self, StackError};
use wedgelight_processing::transfer::{self, DisplayEncoder, TransferSummary};
use wedgelight_processing::{Progress, Vec3};

pub use input::resolve_lp;
pub use options::{
    CalibrationSource, DepthSolver, MeshRequest, ProcessOptions, PtmRequest, Solver,
};
pub use report::{compare_normals, peak_memory_bytes, Report};
use report::{CalibrationSummary, InputTransfer, LightModel, MemorySummary, Timings};

use crate::outputs::Staged;
use crate::{Error, Setting};
use decode::{DecodeRequest, DecodedInfo};
use finished::Finished;
use inputs::{calibrate_lights, Inputs, Lit};
use plugins::Plugins;
use settle::{settle_near, Settled};

/// Where a run reports how far it is. The pipeline draws nothing itself:
/// the CLI gives a terminal bar (`term::Bar`), the kiosk its progress line,
/// and a run without one reports to no one. Any `Fn(stage, done, total)`
/// is one.
pub trait ProgressSink: Send + Sync {
    /// `done` of `total` steps of the named stage (`decode`, `solve`, ...).
    fn update(&self, stage: &str, done: usize, total: usize);

    /// The long part (decode and solve, or a batch's units) is over; what
    /// follows (the outputs written, a summary) reports nothing more.
    fn solved(&self) {}

    /// A line to show beside the progress (a failed unit of a batch).
    fn note(&self, line: &str) {
        let _ = line;
    }
}

impl<F: Fn(&str, usize, usize) + Send + Sync> ProgressSink for F {
    fn update(&self, stage: &str, done: usize, total: usize) {
        self(stage, done, total);
    }
}

/// Above this many vertices a mesh is decimated unless a step is given:
/// a 24 MP mesh at one vertex a pixel is a 1.3 GB PLY that few tools open.
pub const MESH_VERTEX_BUDGET: usize = 4_000_000;

/// Reduced passes under near lights, at most: the first on the object
/// plane, then at the heights each pass integrates; each solves a
/// sixteenth of the pixels ([`near::Grid`]), and one full-resolution pass
/// at the last heights follows. On the simulated tablets the third moves
/// the normals by 0.005 deg or less.
pub const NEAR_MAX_PASSES: usize = 3;
/// The normals have settled when a pass moves them by less than this on
/// average (a twentieth of the first correction on the simulated tablets).
pub const NEAR_SETTLED_DEG: f64 = 0.02;

/// Everything a run of the pipeline takes.
#[derive(Clone, Default)]
pub struct Options {
    /// A capture folder (its manifest.json), a .lp light file, or a folder holding exactly one.
    pub input: PathBuf,
    pub out: PathBuf,
    /// What the run is asked to do.
    pub process: ProcessOptions,
    /// Where progress goes; `None`: nowhere.
    pub progress: Option<Arc<dyn ProgressSink>>,
    /// From `wedgelight batch`: recorded in `report.json`.
    pub batch: Option<report::BatchStamp>,
}

impl Options {
    /// A run of `process` from `input` into `out`, reporting to no one.
    #[must_use]
    pub fn new(input: &Path, out: &Path, process: ProcessOptions) -> Self {
        Self {
            input: input.to_path_buf(),
            out: out.to_path_buf(),
            process,
            progress: None,
            batch: None,
        }
    }
}

impl std::fmt::Debug for Options {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Options")
            .field("input", &self.input)
            .field("out", &self.out)
            .field("process", &self.process)
            .finish_non_exhaustive()
    }
}

/// What a finished run produced.
#[derive(Debug)]
pub struct Outcome {
    pub result: PsResult,
    pub report: Report,
    pub outputs: Vec<PathBuf>,
}

/// Half the machine's memory, at most 3 GiB (2 GiB when it is unknown):
/// a kiosk PC also runs the viewer, and larger bands are no faster.
#[must_use]
pub fn default_memory_limit() -> u64 {
    stack::total_memory().map_or(2 << 30, |m| (m / 2).min(3 << 30))
}

/// Bytes per pixel held for the whole image besides the stack: the solver's
/// outputs, the maps being written, and the fits and depth asked for.
#[must_use]
pub fn per_pixel_bytes(opts: &Options) -> u64 {
    // normals, albedo (f32 x 3 each), inliers, residual, defined mask, and
    // the 16-bit normals PNG and EXR buffers while writing.
    let mut b = 12 + 12 + 2 + 4 + 1 + 6 + 12;
    if let Some(ptm) = opts.process.ptm {
        b += match ptm.format() {
            PtmFormat::Lrgb => 9 * 4 + 9 + 12,
            PtmFormat::Rgb => 18 * 4 + 18 + 12,
        };
    }
    if opts.process.rti {
        b += 27 * 4 + 27;
    }
    if opts.process.integrates() {
        // Measured at 24 MP (`bench --depth`): the Poisson solver's work
        // arrays take about 28 bytes a pixel, the masked solver's graph and
        // conjugate-gradient vectors about 97.
        let masked = opts.process.masked_depth();
        b += if masked { 100 } else { 32 };
    }
    b
}

/// A plan or a caller may hold any number; JPEG's quality is 1 to 100.
fn check_jpeg_quality(process: &ProcessOptions) -> Result<(), Error> {
    match process.ptm {
        Some(PtmRequest::JpegLrgb { quality, .. }) if !(1..=100).contains(&quality) => {
            Err(Error::options(crate::sentence!(
                "the quality of ",
                Setting::PtmJpeg,
                format!(" is {quality}, and JPEG's runs from 1 to 100"),
            )))
        }
        _ => Ok(()),
    }
}

/// Runs the whole pipeline; outputs appear only when all are complete.
pub fn run(opts: &Options) -> Result<Outcome, Error> {
    run_with_head_start(opts, HeadStart::default())
}

/// What a caller worked out before the run: the kiosk, during its capture.
#[derive(Debug, Default)]
pub struct HeadStart {
    /// The frames, decoded into a band store as the capture saved them:
    /// nothing is read back from disk (nor hashed again) when the store
    /// holds every image of the input, in their files' names. Otherwise the
    /// store is dropped and the images are decoded and checked as usual.
    pub stack: Option<bands::BandStore>,
    /// Under near lights, the surface's heights in mm (one per pixel, row
    /// major), integrated from normals the caller already has (the kiosk's
    /// online solve): the reduced passes that would find them are skipped.
    /// Ignored under distant lights or at another size.
    pub heights_mm: Option<Vec<f32>>,
}

/// [`run`], with a [`HeadStart`].
pub fn run_with_head_start(opts: &Options, start: HeadStart) -> Result<Outcome, Error> {
    let HeadStart {
        stack: preloaded,
        heights_mm: given_heights,
    } = start;
    let t_start = Instant::now();
    check_jpeg_quality(&opts.process)?;
    // The solver is a plugin; the built-in ones stand in when their plugin is missing.
    let host = opts.process.plugins.host();
    let plugins = Plugins::find(opts, &host)?;
    let check = if preloaded.is_some() {
        input::FrameCheck::SizesOnly
    } else {
        input::FrameCheck::Hash
    };
    let mut input = Inputs::read(opts, check)?;
    // Check the destination before the long part, not after it.
    let guard = crate::outputs::Guard {
        names: write::planned_names(opts),
        inputs: input::files_read(opts, &input.lp_path, &input.lights, input.capture.as_ref()),
        force: opts.process.force,
    };
    let mut staged = Staged::new(&opts.out, guard)?;
    let scratch_dir = scratch_folder(opts)?;
    let mut timings = Timings {
        read_lights_s: t_start.elapsed().as_secs_f64(),
        calibrate_s: 0.0,
        decode_s: 0.0,
        solve_s: 0.0,
        ptm_s: None,
        write_s: 0.0,
        total_s: 0.0,
    };

    let callback = |stage: &str, done: usize, total: usize| {
        if let Some(sink) = &opts.progress {
            sink.update(stage, done, total);
        }
    };
    let progress = Progress::new(&callback);
    let mut warnings = input.excluded_warnings();

    let t_cal = Instant::now();
    let lit = calibrate_lights(opts, &mut input, &mut warnings, &progress)?;
    timings.calibrate_s = t_cal.elapsed().as_secs_f64();

    let t_decode = Instant::now();
    let decode = DecodeRequest {
        opts,
        input: &input,
        lit: &lit,
        scratch_dir: &scratch_dir,
        check,
    };
    let decoded = decode.run(preloaded, &mut warnings, &progress)?;
    timings.decode_s = t_decode.elapsed().as_secs_f64();
    decoded.check_calibration_size(lit.calibration.as_ref(), &mut warnings);
    let mask = opts
        .process
        .mask
        .as_ref()
        .map(|path| maps::read_mask(path, decoded.info.width, decoded.info.height))
        .transpose()?;

    // Solve, and fit the PTM and HSH in the same pass over the bands.
    let t_solve = Instant::now();
    let options = plugins.ps_options(opts);
    let lp_name = input.lp_path.display().to_string();
    let pass = solve::Pass {
        source: &decoded.source,
        directions: &lit.directions,
        calibration: lit.calibration.as_ref(),
        mask: mask.as_deref(),
        solver: plugins.choice(&host, &mut warnings),
        options: &options,
        cfa: decoded.cfa.as_ref(),
        lp_name: &lp_name,
    };
    let fit_request = plugins.fit_request(opts, decoded.display.as_ref(), &mut warnings);
    plugins.warn_built_in_takes_over(&pass, lit.near.as_ref(), &mut warnings);
    // Near lights: the surface's height changes each LED's direction and
    // distance. Found by reduced passes first; the one full-resolution pass
    // (with the fits) then solves at those heights.
    let pixels = decoded.info.width * decoded.info.height;
    let settled = match (lit.near.as_ref(), given_heights) {
        (Some((g, from)), Some(h)) if h.len() == pixels => Some(Settled::given(h, g, from)),
        (Some((g, from)), _) => Some(settle_near(&pass, g, from, &progress)?),
        (None, _) => None,
    };
    let (result, fits) = solve::run(
        &pass,
        &fit_request,
        lit.near.as_ref().map(|(g, _)| solve::Near {
            geometry: g,
            heights_mm: settled.as_ref().map(|s| s.heights_mm.as_slice()),
        }),
        &progress,
    )?;
    let light_model = settled.map_or_else(LightModel::directional, |s| s.finish(&result));
    timings.solve_s = t_solve.elapsed().as_secs_f64();
    let memory = decoded.memory_summary();
    let (stack_bytes, light_count) = (decoded.source.stack_bytes(), decoded.source.len());
    // The band store is done with: remove it before the long writes.
    let decoded = decoded.without_source();
    if let Some(sink) = &opts.progress {
        sink.solved();
    }
    if result.stats.solved == 0 {
        return Err(Error::new(format!(
            "no pixel of the capture in {} could be solved: every pixel had fewer than three usable lights (over- or under-exposed, or a wrong mask)",
            input.lp_path.display()
        )));
    }
    warnings.extend(report::solution_warnings(&result.stats, light_count));

    // PTM and RTI files.
    let (ptm, rti) = encode_fits(opts, &plugins, &result, fits, &mut timings)?;

    // Depth and mesh, from the float normals.
    let mm = opts
        .process
        .mm_per_pixel
        .or(input.capture.as_ref().and_then(|c| c.mm_per_pixel));
    let surface = depth::run(opts, &result, mask.as_deref(), mm, &lp_name)?;

    // Write.
    let t_write = Instant::now();
    let written = write::stage_all(
        &mut staged,
        opts,
        &result,
        lit.calibration.as_ref(),
        surface.as_ref(),
        ptm.as_ref(),
        rti.as_deref(),
    )?;
    timings.write_s = t_write.elapsed().as_secs_f64();
    timings.total_s = t_start.elapsed().as_secs_f64();

    let report = Finished {
        input,
        plugins: &plugins,
        lit,
        decoded,
        light_model,
        memory,
        timings,
        stack_bytes,
        light_count,
        mm,
        ptm: ptm.map(|p| p.summary),
        depth: surface.map(|s| s.summary),
        warnings,
        written,
        batch: opts.batch.clone(),
    }
    .report(&result);
    let mut report = report;
    // report.json goes last, recording what this run wrote: its presence
    // means the run is complete, and its record which files are ours.
    let outputs = staged.commit_with_report(|provenance| {
        report.provenance = Some(provenance);
        serde_json::to_string_pretty(&report)
            .map_err(|e| Error::new(format!("the report cannot be encoded: {e}")))
    })?;
    Ok(Outcome {
        result,
        report,
        outputs,
    })
}

/// The scratch folder for a band store (created when it is given); a killed
/// earlier run's band store left there is removed.
fn scratch_folder(opts: &Options) -> Result<std::path::PathBuf, Error> {
    let scratch_dir = opts
        .process
        .scratch_dir
        .clone()
        .unwrap_or_else(|| opts.out.clone());
    if opts.process.scratch_dir.is_some() {
        std::fs::create_dir_all(&scratch_dir).map_err(|e| {
            Error::new(crate::sentence!(
                format!(
                    "the scratch folder {} cannot be created ({e}); point ",
                    scratch_dir.display()
                ),
                Setting::ScratchDir,
                " at a folder that can be written",
            ))
        })?;
    }
    bands::remove_stale(&scratch_dir);
    Ok(scratch_dir)
}

/// The PTM file and the RTI (HSH) file's bytes from the fits made in the
/// solve pass; `timings.ptm_s` gets the fit's time and the file's encoding.
fn encode_fits(
    opts: &Options,
    plugins: &Plugins,
    result: &PsResult,
    fits: solve::Fits,
    timings: &mut Timings,
) -> Result<(Option<write::EncodedPtm>, Option<Vec<u8>>), Error> {
    let t_ptm = Instant::now();
    let ptm = match fits.ptm {
        Some(fit) => Some(write::encode_ptm(
            &fit,
            opts,
            plugins.ptm,
            result,
            fits.ptm_fit_s,
        )?),
        None => None,
    };
    // The fit runs inside the solve pass (band by band); add the file's encoding.
    timings.ptm_s = ptm
        .as_ref()
        .map(|_| fits.ptm_fit_s + t_ptm.elapsed().as_secs_f64());
    let rti = fits.hsh.as_ref().map(wedgelight_processing::hsh::encode);
    Ok((ptm, rti))
}

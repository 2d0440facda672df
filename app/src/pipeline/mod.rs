//! The processing pipeline, in typed stages, shared by every front end
//! (`process`, `demo`, `bench`, the kiosk): lights → calibration → decode
//! (in memory or in bands) → solve with PTM/HSH fits → depth and mesh →
//! the staged write. Outputs appear only when all are complete.

mod calibrate;
mod depth;
mod input;
pub(crate) mod near;
pub mod report;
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
use wedgelight_processing::transfer::{self, DisplayEncoder, TransferRequest, TransferSummary};
use wedgelight_processing::{Progress, Vec3};

pub use input::resolve_lp;
pub use report::{compare_normals, peak_memory_bytes, Report};
use report::{CalibrationSummary, InputTransfer, LightModel, MemorySummary, Timings};

use crate::outputs::Staged;
use crate::CliError;

/// A function given `(stage, done, total)`.
pub type ProgressFn = dyn Fn(&str, usize, usize) + Send + Sync;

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
    pub white: Option<PathBuf>,
    pub calibration: Option<PathBuf>,
    pub light_intensities: Option<PathBuf>,
    pub mask: Option<PathBuf>,
    pub solver: Option<String>,
    pub dome_model: Option<String>,
    pub no_falloff: bool,
    pub precise: bool,
    pub ptm: bool,
    pub ptm_format: PtmFormat,
    pub ptm_jpeg: Option<u8>,
    /// `--ptm-references`: the JPEG PTM in HP's full form, with reference planes.
    pub ptm_references: bool,
    pub rti: bool,
    pub depth: bool,
    /// `auto`, `poisson` or `masked`.
    pub depth_solver: String,
    pub mm_per_pixel: Option<f64>,
    pub mesh: bool,
    pub obj: bool,
    /// One mesh vertex every N pixels; `None` picks 1, or more above [`MESH_VERTEX_BUDGET`].
    pub mesh_step: Option<u32>,
    /// The most memory to plan for; `None`: [`default_memory_limit`].
    pub memory_limit_bytes: Option<u64>,
    /// Where the band store goes; `None`: the output folder.
    pub scratch_dir: Option<PathBuf>,
    /// `--scratch-limit`: a band store larger than this is avoided by reading
    /// PNG frames a band at a time; `None`: [`stream::DEFAULT_SCRATCH_LIMIT_BYTES`].
    pub scratch_limit_bytes: Option<u64>,
    /// `--input-transfer`: how samples relate to light (frames and white sheet).
    pub input_transfer: TransferRequest,
    /// `--dome-geometry`: a `.dome` file placing the LEDs (near lights).
    pub dome_geometry: Option<PathBuf>,
    /// `--raw-half`: camera RAW frames binned 2x2 instead of demosaiced.
    pub raw_half: bool,
    pub plugins: crate::plugins::PluginArgs,
    /// No progress bar on the terminal.
    pub quiet: bool,
    /// `(stage, done, total)` for a caller that shows progress.
    pub progress: Option<Arc<ProgressFn>>,
    /// From `wedgelight batch`: recorded in `report.json`.
    pub batch: Option<report::BatchStamp>,
    /// `--force`: files in the output folder of an output's name that
    /// Wedgelight did not write are replaced (never an input).
    pub force: bool,
}

impl std::fmt::Debug for Options {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Options")
            .field("input", &self.input)
            .field("out", &self.out)
            .field("solver", &self.solver)
            .field("memory_limit_bytes", &self.memory_limit_bytes)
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
    if opts.ptm {
        b += match opts.ptm_format {
            PtmFormat::Lrgb => 9 * 4 + 9 + 12,
            PtmFormat::Rgb => 18 * 4 + 18 + 12,
        };
    }
    if opts.rti {
        b += 27 * 4 + 27;
    }
    if opts.depth || opts.mesh {
        // Measured at 24 MP (`bench --depth`): the Poisson solver's work
        // arrays take about 28 bytes a pixel, the masked solver's graph and
        // conjugate-gradient vectors about 97.
        let masked = opts.depth_solver == "masked"
            || (opts.depth_solver != "poisson" && opts.mask.is_some());
        b += if masked { 100 } else { 32 };
    }
    b
}

/// Runs the whole pipeline; outputs appear only when all are complete.
pub fn run(opts: &Options) -> Result<Outcome, CliError> {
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
pub fn run_with_head_start(opts: &Options, start: HeadStart) -> Result<Outcome, CliError> {
    let HeadStart {
        stack: preloaded,
        heights_mm: given_heights,
    } = start;
    let t_start = Instant::now();
    check_ptm_flags(opts)?;
    // The solver is a plugin; the built-in ones stand in when their plugin is missing.
    let host = opts.plugins.host();
    let plugins = Plugins::find(opts, &host)?;
    check_calibration_flags(opts)?;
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
        force: opts.force,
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

    let bar = crate::term::Bar::new(opts.quiet);
    let callback = |stage: &str, done: usize, total: usize| {
        bar.update(stage, done, total);
        if let Some(hook) = &opts.progress {
            hook(stage, done, total);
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
    bar.finish();
    if result.stats.solved == 0 {
        return Err(CliError::new(format!(
            "no pixel of the capture in {} could be solved: every pixel had fewer than three usable lights (over- or under-exposed, or a wrong mask)",
            input.lp_path.display()
        )));
    }
    warnings.extend(report::solution_warnings(&result.stats, light_count));

    // PTM and RTI files.
    let (ptm, rti) = encode_fits(opts, &plugins, &result, fits, &mut timings)?;

    // Depth and mesh, from the float normals.
    let mm = opts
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
            .map_err(|e| CliError::new(format!("the report cannot be encoded: {e}")))
    })?;
    Ok(Outcome {
        result,
        report,
        outputs,
    })
}

/// The scratch folder for a band store (created when it is given); a killed
/// earlier run's band store left there is removed.
fn scratch_folder(opts: &Options) -> Result<std::path::PathBuf, CliError> {
    let scratch_dir = opts.scratch_dir.clone().unwrap_or_else(|| opts.out.clone());
    if opts.scratch_dir.is_some() {
        std::fs::create_dir_all(&scratch_dir).map_err(|e| {
            CliError::new(format!(
                "the scratch folder {} cannot be created ({e}); point --scratch-dir at a folder that can be written",
                scratch_dir.display()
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
) -> Result<(Option<write::EncodedPtm>, Option<Vec<u8>>), CliError> {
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

/// The PTM flags that need each other.
fn check_ptm_flags(opts: &Options) -> Result<(), CliError> {
    if opts.ptm_jpeg.is_some() && (!opts.ptm || opts.ptm_format == PtmFormat::Rgb) {
        return Err(CliError::usage(
            "--ptm-jpeg writes a JPEG_LRGB PTM: it needs --ptm and the lrgb format",
        ));
    }
    if opts.ptm_references && opts.ptm_jpeg.is_none() {
        return Err(CliError::usage(
            "--ptm-references lays out a JPEG_LRGB PTM: it needs --ptm and --ptm-jpeg Q",
        ));
    }
    Ok(())
}

/// At most one source of the light calibration.
fn check_calibration_flags(opts: &Options) -> Result<(), CliError> {
    let given = [&opts.white, &opts.calibration, &opts.light_intensities]
        .iter()
        .filter(|o| o.is_some())
        .count();
    if given > 1 {
        return Err(CliError::usage(
            "--white, --calibration and --light-intensities each give the light calibration; use only one",
        ));
    }
    Ok(())
}

/// The solver and fitters asked for, as plugins where they were found.
struct Plugins<'h> {
    solver_id: String,
    solver: Option<&'h LoadedPlugin>,
    /// The built-in solver of that id, standing in for a missing plugin.
    builtin: SolverId,
    ptm: Option<&'h LoadedPlugin>,
    hsh: Option<&'h LoadedPlugin>,
}

impl<'h> Plugins<'h> {
    /// Looks up the solver (refusing an id neither a plugin nor built in)
    /// and the PTM and HSH fitters.
    fn find(opts: &Options, host: &'h PluginHost) -> Result<Self, CliError> {
        let solver_id = opts
            .solver
            .clone()
            .unwrap_or_else(|| SolverId::Robust.id().to_owned());
        let solver = host.find(Kind::Solver, &solver_id);
        let builtin = SolverId::from_id(&solver_id);
        if solver.is_none() && builtin.is_none() {
            return Err(unknown_solver(host, &solver_id));
        }
        Ok(Self {
            solver,
            builtin: builtin.unwrap_or(SolverId::Robust),
            ptm: host.find(Kind::PtmFitter, "ptm"),
            hsh: host.find(Kind::PtmFitter, "hsh"),
            solver_id,
        })
    }

    fn ps_options(&self, opts: &Options) -> PsOptions {
        let mut options = PsOptions {
            solver: self.builtin,
            ..PsOptions::default()
        };
        if opts.precise {
            options.robust.convergence_rad = ps::RobustOptions::PRECISE_CONVERGENCE_RAD;
        }
        options
    }

    /// The solver plugin, or the built-in solver with a warning naming
    /// where the plugin was looked for.
    fn choice(&self, host: &PluginHost, warnings: &mut Vec<String>) -> solve::SolverChoice<'h> {
        match self.solver {
            Some(p) => solve::SolverChoice::Plugin(p),
            None => {
                warnings.push(format!(
                    "solver plugin {} was not found (searched {}); the built-in solver was used",
                    self.solver_id,
                    host.searched
                        .iter()
                        .map(|(d, _)| d.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
                solve::SolverChoice::Builtin
            }
        }
    }

    /// The PTM and HSH fits asked for, by plugin or built in.
    fn fit_request<'a>(
        &self,
        opts: &Options,
        display: Option<&'a DisplayEncoder>,
        warnings: &mut Vec<String>,
    ) -> solve::FitRequest<'a>
    where
        'h: 'a,
    {
        if opts.ptm && self.ptm.is_none() {
            warnings.push(
                "the PTM fitter plugin was not found; the built-in fitter was used".to_owned(),
            );
        }
        if opts.rti && self.hsh.is_none() {
            warnings.push(
                "the HSH fitter plugin was not found; the built-in fitter was used".to_owned(),
            );
        }
        solve::FitRequest {
            ptm: opts.ptm.then_some((opts.ptm_format, self.ptm)),
            hsh: opts.rti.then_some(self.hsh),
            display,
        }
    }

    /// Near lights and demosaiced RAW frames are the built-in solver's:
    /// says so when a solver plugin was asked for.
    fn warn_built_in_takes_over(
        &self,
        pass: &solve::Pass<'_>,
        near: Option<&(NearGeometry, String)>,
        warnings: &mut Vec<String>,
    ) {
        let solver_id = &self.solver_id;
        if let (Some((_, from)), solve::SolverChoice::Plugin(p)) = (near, &pass.solver) {
            warnings.push(format!(
                "near lights ({from}) are solved by the built-in {solver_id} solver; the solver plugin {} takes distant lights only",
                p.path.display()
            ));
        } else if let (Some(_), solve::SolverChoice::Plugin(p)) = (&pass.cfa, &pass.solver) {
            warnings.push(format!(
                "demosaiced RAW frames are solved by the built-in {solver_id} solver, from each pixel's own photosite; the solver plugin {} takes full RGB only",
                p.path.display()
            ));
        }
    }
}

/// The input resolved: the light file, a capture folder's record, and the
/// light model (near point sources where the geometry is known).
struct Inputs {
    /// Names the input in messages and the report.
    lp_path: PathBuf,
    lights: LightFile,
    capture: Option<input::CaptureInput>,
    near: Option<(NearGeometry, String)>,
    /// What the dome file says that is not used, for the warnings.
    near_notes: Vec<String>,
}

impl Inputs {
    fn read(opts: &Options, check: input::FrameCheck) -> Result<Self, CliError> {
        let input::Input {
            path: lp_path,
            lights,
            capture,
        } = input::resolve_input(&opts.input, check)?;
        // Directions that cannot give a normal are refused before anything is solved.
        lights.check_spread().map_err(|mut e| {
            e.path = Some(lp_path.clone());
            CliError::from(e)
        })?;
        let model = near::light_model(
            opts.dome_geometry.as_deref(),
            &lights.directions(),
            &lp_path,
            capture.as_ref(),
        )?;
        Ok(Self {
            lp_path,
            lights,
            capture,
            near: model.near,
            near_notes: model.notes,
        })
    }

    /// One warning for each LED the capture left out, and for what the
    /// dome file gives that is not used.
    fn excluded_warnings(&self) -> Vec<String> {
        let mut warnings = self.capture.as_ref().map_or_else(Vec::new, |c| {
            c.excluded
                .iter()
                .map(|e| format!("LED {} is left out: {}", e.led, e.reason))
                .collect()
        });
        warnings.extend(self.near_notes.iter().cloned());
        warnings
    }
}

/// The lights once calibrated, and the light model the calibration allows.
struct Lit {
    calibration: Option<LightCalibration>,
    white_transfer: Option<TransferSummary>,
    /// LEDs left out because the calibration lacks them.
    excluded: Vec<report::ExcludedLed>,
    directions: Vec<Vec3>,
    near: Option<(NearGeometry, String)>,
}

/// Calibrates the lights under the same light model; lights the
/// calibration drops leave `input`'s lights and geometry too.
fn calibrate_lights(
    opts: &Options,
    input: &mut Inputs,
    warnings: &mut Vec<String>,
    progress: &Progress<'_>,
) -> Result<Lit, CliError> {
    let calibrated = calibrate::run(
        opts,
        &mut input.lights,
        input.capture.as_ref(),
        input.near.as_ref().map(|(g, _)| g),
        warnings,
        progress,
    )?;
    let near = match (&calibrated.kept, input.near.take()) {
        (Some(kept), Some((g, from))) => g.subset(kept).map(|g| (g, from)),
        (_, near) => near,
    };
    let near = near::reconcile(
        near,
        calibrated.calibration.as_ref(),
        opts.dome_geometry.is_some(),
        warnings,
    );
    Ok(Lit {
        calibration: calibrated.calibration,
        white_transfer: calibrated.white_transfer,
        excluded: calibrated.excluded,
        directions: input.lights.directions(),
        near,
    })
}

/// What the decode stage reads.
struct DecodeRequest<'a> {
    opts: &'a Options,
    input: &'a Inputs,
    lit: &'a Lit,
    scratch_dir: &'a Path,
    /// How the capture folder's frames were checked: unhashed frames (a
    /// preloaded store was offered) are hashed after all if they are decoded.
    check: input::FrameCheck,
}

/// The frames decoded: each one's transfer undone, in memory or into bands
/// within the memory budget.
struct Decoded {
    source: bands::Source,
    layout: Layout,
    /// The frames came decoded from the capture (the kiosk).
    preloaded: bool,
    limit_bytes: u64,
    /// The frames as stored.
    source_info: stack::ImageInfo,
    /// The frames as decoded (16 bits where they were linearised).
    info: stack::ImageInfo,
    /// For demosaiced RAW frames: the filter pattern.
    cfa: Option<CfaPattern>,
    /// Back to the files' codes, for fits of linearised frames.
    display: Option<DisplayEncoder>,
    transfer: TransferSummary,
}

/// [`Decoded`] once its band store is removed: what the report needs.
struct DecodedInfo {
    source_info: stack::ImageInfo,
    info: stack::ImageInfo,
    transfer: TransferSummary,
}

impl DecodeRequest<'_> {
    /// Surveys the frames' transfers, checks the sizes, plans the layout and
    /// decodes (or takes the preloaded store when it holds these frames).
    fn run(
        &self,
        preloaded: Option<bands::BandStore>,
        warnings: &mut Vec<String>,
        progress: &Progress<'_>,
    ) -> Result<Decoded, CliError> {
        let (opts, lp_path) = (self.opts, &self.input.lp_path);
        let paths = self.input.lights.images();
        let first = paths.first().ok_or(StackError::Empty)?;
        let limit_bytes = opts.memory_limit_bytes.unwrap_or_else(default_memory_limit);
        // No single frame may need more than the whole budget to decode;
        // every header is checked (plausible, within it, the first one's
        // size) before a pixel is allocated.
        let limits = stack::DecodeLimits::new(limit_bytes);
        stack::check_headers(&paths, &limits)?;
        let (request, forced_by) =
            input::frames_transfer(opts.input_transfer, self.input.capture.as_ref(), lp_path)?;
        let mut survey = transfer::survey(&paths, request, &forced_by, "the frames")?;
        survey.decoding = survey
            .decoding
            .with_raw_half(opts.raw_half)
            .with_limits(limits);
        warnings.extend(survey.warnings.iter().cloned());
        // The frames as stored, and for demosaiced RAW frames the filter
        // pattern, each pixel's normal then coming from its own photosite (one
        // decode of the first RAW frame gives both).
        let (source_info, cfa) = if wedgelight_processing::raw::is_raw(first) {
            wedgelight_processing::raw::probe_limited(first, opts.raw_half, &limits)?
        } else {
            (stack::probe_limited(first, &limits)?, None)
        };
        let info = stack::ImageInfo {
            depth: survey.decoding.storage(source_info.depth),
            ..source_info
        };
        // 8-bit frames kept as codes give the fits their codes as they are.
        let display = survey
            .decoding
            .code_table(info.depth, info.channels)
            .is_none()
            .then(|| {
                survey
                    .decoding
                    .display_encoder(source_info.depth, info.channels)
            })
            .flatten();
        let directions = &self.lit.directions;
        if directions.len() < 3 {
            return Err(CliError::new(format!(
                "light file {} lists only {} lights, and photometric stereo needs at least 3",
                lp_path.display(),
                directions.len()
            )));
        }
        if opts.ptm && opts.ptm_jpeg.is_some() && !info.width.is_multiple_of(8) {
            return Err(CliError::usage(format!(
                "--ptm-jpeg needs an image width that is a multiple of 8, and these images are {} wide; leave out --ptm-jpeg to write LRGB",
                info.width
            )));
        }
        let preloaded = preloaded
            .filter(|s| s.plan().info == info)
            .and_then(|s| s.slots_of(&paths).and_then(|slots| s.select(&slots)));
        let (layout, source, preloaded) = match preloaded {
            Some(store) => (
                Layout::Banded(*store.plan()),
                bands::Source::Banded(store),
                true,
            ),
            None => {
                // The store could not be used: the files are read after all,
                // so they are hashed first as for any capture folder.
                if self.check == input::FrameCheck::SizesOnly && self.input.capture.is_some() {
                    input::verify_capture_frames(&opts.input)?;
                }
                let budget = self.budget(limit_bytes);
                let layout =
                    bands::plan(&info, paths.len(), &budget, rayon::current_num_threads())?;
                // A band store over the scratch limit, or without room: PNG
                // frames are read a band at a time instead (or refused).
                let scratch_limit = opts
                    .scratch_limit_bytes
                    .unwrap_or(stream::DEFAULT_SCRATCH_LIMIT_BYTES);
                let streamed = stream::choose(
                    layout,
                    &paths,
                    &survey.decoding,
                    self.scratch_dir,
                    scratch_limit,
                )?;
                let source = match streamed {
                    Some(streams) => bands::Source::Streamed(streams),
                    None => {
                        bands::load(&paths, layout, self.scratch_dir, &survey.decoding, progress)
                            .map_err(|e| match e {
                                bands::BandError::Stack(StackError::TooLarge(..)) => CliError::new(
                                    format!("the images of light file {}: {e}", lp_path.display()),
                                ),
                                other => other.into(),
                            })?
                    }
                };
                (layout, source, false)
            }
        };
        Ok(Decoded {
            source,
            layout,
            preloaded,
            limit_bytes,
            source_info,
            info,
            cfa,
            display,
            transfer: survey.summary,
        })
    }

    /// The memory budget: the limit, and what each pixel needs besides the stack.
    fn budget(&self, limit_bytes: u64) -> Budget {
        Budget {
            limit_bytes,
            per_pixel_bytes: per_pixel_bytes(self.opts)
                + if self.lit.near.is_some() {
                    // A pass's whole PsResult beside the last one (30 bytes a
                    // pixel), the heights (4) and the Poisson solver's arrays (32).
                    30 + 4 + 32
                } else {
                    0
                },
            force_bands: false,
        }
    }
}

impl Decoded {
    /// Warns when the calibration was made at another aspect ratio.
    fn check_calibration_size(
        &self,
        calibration: Option<&LightCalibration>,
        warnings: &mut Vec<String>,
    ) {
        let (w, h) = (self.info.width, self.info.height);
        if let Some([cw, ch]) = calibration.and_then(|c| c.image_size) {
            if cw * h != ch * w {
                warnings.push(format!(
                    "the calibration was made on {cw}x{ch} images but these are {w}x{h}: its fall-off field is stretched to fit"
                ));
            }
        }
    }

    /// How the stack was held, for the report.
    fn memory_summary(&self) -> MemorySummary {
        let source = &self.source;
        MemorySummary {
            limit_bytes: self.limit_bytes,
            layout: match (self.layout, source) {
                (_, bands::Source::Streamed(_)) => "streamed",
                (Layout::InMemory, _) => "in-memory",
                (Layout::Banded(_), _) => "banded",
            }
            .to_owned(),
            bands: source.band_count(),
            rows_per_band: match self.layout {
                Layout::InMemory => self.info.height,
                Layout::Banded(p) => p.rows_per_band,
            },
            band_bytes: match self.layout {
                Layout::InMemory => source.stack_bytes(),
                Layout::Banded(p) => p.band_bytes(0),
            },
            scratch_bytes: match source {
                bands::Source::Banded(s) => s.scratch_bytes(),
                bands::Source::Memory(_) | bands::Source::Streamed(_) => 0,
            },
            scratch_dir: match source {
                bands::Source::Banded(s) => {
                    s.scratch_path().parent().map(|d| d.display().to_string())
                }
                bands::Source::Memory(_) | bands::Source::Streamed(_) => None,
            },
            // Reads of the frames, over every solve pass (near lights: one each).
            passes: match source {
                bands::Source::Streamed(s) => Some(s.stats().passes),
                bands::Source::Memory(_) | bands::Source::Banded(_) => None,
            },
            frames_preloaded: self.preloaded,
        }
    }

    /// Drops the stack (and removes its band store), keeping what the report needs.
    fn without_source(self) -> DecodedInfo {
        DecodedInfo {
            source_info: self.source_info,
            info: self.info,
            transfer: self.transfer,
        }
    }
}

/// What the report says of heights brought by the caller.
const HEIGHTS_GIVEN: &str = "integrated from the online solve's normals during the capture";

/// Under near lights, what the reduced passes found: the heights for the
/// full-resolution pass, the model so far, and the last reduced normals.
struct Settled {
    heights_mm: Vec<f32>,
    model: LightModel,
    /// The grid's normals of the last reduced pass (empty: no reduced pass).
    normals: Vec<[f32; 3]>,
    grid: near::Grid,
}

impl Settled {
    /// Heights the caller brought ([`HeadStart::heights_mm`]): no reduced pass.
    fn given(heights_mm: Vec<f32>, geometry: &NearGeometry, from: &str) -> Self {
        Self {
            heights_mm,
            model: LightModel {
                model: "near".to_owned(),
                source: Some(from.to_owned()),
                image_width_mm: Some(geometry.image_width_mm),
                passes: 0,
                reduced_passes: 0,
                reduced_stride: 0,
                normal_change_deg: Vec::new(),
                heights_from: Some(HEIGHTS_GIVEN.to_owned()),
            },
            normals: Vec::new(),
            grid: near::Grid::new(1, 1),
        }
    }

    /// The model once the full-resolution pass has solved `result`: one
    /// pass more, and how far it moved the grid's normals.
    fn finish(mut self, result: &PsResult) -> LightModel {
        self.model.passes += 1;
        if !self.normals.is_empty() {
            let on_grid = self.grid.sample(&result.normals, [f32::NAN; 3]);
            let change = near::mean_change_deg(&self.normals, &on_grid);
            self.model.normal_change_deg.push(change);
        }
        self.model
    }
}

/// Under near lights: reduced passes (the pixels of a [`near::Grid`],
/// copied out of the stack in one read) on the object plane, then at the
/// heights each integrates, until a pass moves the normals by less than
/// [`NEAR_SETTLED_DEG`] or [`NEAR_MAX_PASSES`] are done; the heights of
/// the last one, upsampled.
fn settle_near(
    pass: &solve::Pass<'_>,
    geometry: &NearGeometry,
    from: &str,
    progress: &Progress<'_>,
) -> Result<Settled, CliError> {
    use wedgelight_processing::ps;
    const STAGE: &str = "near-light heights";
    let info = pass.source.info();
    let grid = near::Grid::for_stack(info.width, info.height, pass.source.stack_bytes());
    progress.start(STAGE, NEAR_MAX_PASSES + 1);
    let stack = near::GridStack::gather(pass.source, grid)?;
    progress.advance(STAGE, 1, NEAR_MAX_PASSES + 1);
    let view = stack.view()?;
    let mask = pass.mask.map(|m| grid.sample(m, false));
    let on_grid = grid.geometry(geometry);
    let mut model = LightModel {
        model: "near".to_owned(),
        source: Some(from.to_owned()),
        image_width_mm: Some(geometry.image_width_mm),
        passes: 0,
        reduced_passes: 0,
        reduced_stride: grid.stride,
        normal_change_deg: Vec::new(),
        heights_from: None,
    };
    let mm = geometry.mm_per_px(info.width);
    let (mut heights, mut last): (Option<Vec<f32>>, Option<Vec<[f32; 3]>>) = (None, None);
    for k in 0..NEAR_MAX_PASSES {
        let input = ps::PsInput {
            stack: view,
            directions: pass.directions,
            calibration: pass.calibration,
            mask: mask.as_deref(),
            near: Some(ps::NearField {
                geometry: &on_grid,
                image_width: view.width(),
                image_height: view.height(),
                row0: 0,
                heights_mm: heights.as_deref(),
            }),
            // The grid's cells are not the filter's photosites: their
            // normals (for the heights alone) from all three colours.
            cfa: None,
        };
        let next = ps::solve(&input, pass.options, &Progress::none())?;
        heights = Some(grid.cell_heights_mm(&next.normals, mm)?);
        model.passes += 1;
        model.reduced_passes += 1;
        progress.advance(STAGE, 1, NEAR_MAX_PASSES + 1);
        let settled = last.as_ref().is_some_and(|prev| {
            let change = near::mean_change_deg(prev, &next.normals);
            model.normal_change_deg.push(change);
            change < NEAR_SETTLED_DEG
        });
        last = Some(next.normals);
        if settled || progress.is_cancelled() {
            progress.advance(STAGE, NEAR_MAX_PASSES - 1 - k, NEAR_MAX_PASSES + 1);
            break;
        }
    }
    Ok(Settled {
        heights_mm: grid.upsample(&heights.unwrap_or_default()),
        model,
        normals: last.unwrap_or_default(),
        grid,
    })
}

/// Everything the report is made of, once the outputs are staged.
struct Finished<'p> {
    input: Inputs,
    plugins: &'p Plugins<'p>,
    lit: Lit,
    decoded: DecodedInfo,
    light_model: LightModel,
    memory: MemorySummary,
    timings: Timings,
    stack_bytes: u64,
    light_count: usize,
    mm: Option<f64>,
    ptm: Option<report::PtmSummary>,
    depth: Option<report::DepthSummary>,
    warnings: Vec<String>,
    written: write::Written,
    batch: Option<report::BatchStamp>,
}

impl Finished<'_> {
    /// The contents of `report.json`.
    fn report(self, result: &PsResult) -> Report {
        let stats = result.stats.clone();
        let calibration = self.lit.calibration.as_ref();
        Report {
            wedgelight_version: env!("CARGO_PKG_VERSION"),
            created: wedgelight_processing::time::now_rfc3339(),
            input: self.input.lp_path.display().to_string(),
            solver: self.plugins.solver_id.clone(),
            solver_plugin: self.plugins.solver.map(|p| p.path.display().to_string()),
            lights: self.light_count,
            light_directions: self.lit.directions.iter().map(|d| d.to_array()).collect(),
            width: result.width,
            height: result.height,
            mm_per_pixel: self.mm,
            channels: self.decoded.info.channels,
            bit_depth: self.decoded.source_info.depth.bits(),
            lights_model: self.light_model,
            input_transfer: InputTransfer {
                frames: self.decoded.transfer,
                white_sheet: self.lit.white_transfer.clone(),
            },
            calibration: calibration.map(|c| CalibrationSummary {
                method: c.method,
                source: c.source.clone(),
                dome: c.dome.clone(),
                created: c.created.clone(),
                falloff: c.lights.iter().any(|l| l.falloff.is_some()),
            }),
            memory: self.memory,
            solve_s: self.timings.solve_s,
            total_s: self.timings.total_s,
            timings: self.timings,
            inlier_fraction_mean: stats.inliers_mean / self.light_count as f64,
            pixels: stats,
            albedo_png_scale: self.written.albedo_png_scale,
            stack_bytes: self.stack_bytes as usize,
            peak_memory_bytes: peak_memory_bytes(),
            excluded_leds: self
                .input
                .capture
                .map(|c| c.excluded)
                .unwrap_or_default()
                .into_iter()
                .chain(self.lit.excluded)
                .collect(),
            ptm: self.ptm,
            depth: self.depth,
            warnings: self.warnings,
            outputs: self.written.names,
            batch: self.batch,
            provenance: None,
        }
    }
}

fn unknown_solver(host: &wedgelight_plugin_api::PluginHost, solver_id: &str) -> CliError {
    let refused: Vec<String> = host
        .refused
        .iter()
        .map(|r| format!("{} ({})", r.path.display(), r.reason))
        .collect();
    let mut ids = crate::plugins::solver_ids(host);
    for b in wedgelight_plugin_api::BUILTIN_SOLVERS {
        if !ids.contains(&b) {
            ids.push(b);
        }
    }
    CliError::usage(format!(
        "solver {solver_id:?} is not known; the solvers are {}{}",
        ids.join(", "),
        if refused.is_empty() {
            String::new()
        } else {
            format!("; plugins refused: {}", refused.join("; "))
        }
    ))
}

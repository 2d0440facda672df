//! `wedgelight process INPUT --out DIR`: images and lights to normal and albedo maps.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;
use wedgelight_plugin_api::Kind;
use wedgelight_processing::calibration::{self, DomeIdentity, LightCalibration, WhiteSheetOptions};
use wedgelight_processing::capture::{CaptureState, FrameState, Manifest};
use wedgelight_processing::geometry::angle_deg;
use wedgelight_processing::lp::LightFile;
use wedgelight_processing::maps;
use wedgelight_processing::ps::{self, PsInput, PsOptions, PsResult, PsStats, SolverId};
use wedgelight_processing::stack::{ImageStack, StackError};
use wedgelight_processing::{Progress, Vec3};

use crate::outputs::Staged;
use crate::term::Bar;
use crate::CliError;

/// Everything `process` takes: the CLI's flags (clap reads them straight
/// into this struct), and what the demo fills in directly.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ProcessArgs {
    /// A capture folder (its manifest.json), a .lp light file, or a folder holding exactly one.
    pub input: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// White-sheet folder (same lights, its own .lp) to calibrate from.
    #[arg(long)]
    pub white: Option<PathBuf>,
    /// A calibration file written by an earlier run (calibration.json).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Light intensities: N lines `r g b`, in the order of the lights.
    #[arg(long = "light-intensities")]
    pub light_intensities: Option<PathBuf>,
    /// Mask image, non-zero = inside; only those pixels are solved.
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// Solver id: ps-robust (default) or ps-l2.
    #[arg(long)]
    pub solver: Option<String>,
    /// Dome model to record in a white-sheet calibration.
    #[arg(long = "dome-model")]
    pub dome_model: Option<String>,
    /// Calibrate light intensities only, without the spatial fall-off field.
    #[arg(long = "no-falloff")]
    pub no_falloff: bool,
    /// Iterate ps-robust to a tight convergence: about 30 % slower, a little more accurate.
    #[arg(long)]
    pub precise: bool,
    /// Also fit a Polynomial Texture Map: writes tablet.ptm and normals_ptm.exr.
    #[arg(long)]
    pub ptm: bool,
    /// The PTM's layout: lrgb (default) or rgb.
    #[arg(long = "ptm-format", value_parser = parse_ptm_format, default_value = "lrgb")]
    pub ptm_format: wedgelight_processing::ptm::PtmFormat,
    /// Write the PTM as JPEG_LRGB at this quality (1 to 100; the width must be a multiple of 8).
    #[arg(long = "ptm-jpeg", value_parser = clap::value_parser!(u8).range(1..=100))]
    pub ptm_jpeg: Option<u8>,
    /// Also fit a hemispherical-harmonics RTI: writes tablet.rti (RTIBuilder's HSH format).
    #[arg(long)]
    pub rti: bool,
    /// Integrate the normals: writes depth.exr (height toward the camera).
    #[arg(long)]
    pub depth: bool,
    /// auto (masked with --mask, else poisson), poisson (whole rectangle, DCT) or masked.
    #[arg(long = "depth-solver", default_value = "auto", value_parser = ["auto", "poisson", "masked"])]
    pub depth_solver: String,
    /// Pixel size on the tablet: heights and meshes in millimetres (default: pixels;
    /// a capture folder's `--set mm-per-pixel=X` is used when given).
    #[arg(long = "mm-per-pixel")]
    pub mm_per_pixel: Option<f64>,
    /// Write the surface as a mesh: mesh.ply (binary, normals and albedo colours).
    #[arg(long)]
    pub mesh: bool,
    /// Also write mesh.obj.
    #[arg(long)]
    pub obj: bool,
    /// One mesh vertex every N pixels (default 1).
    #[arg(long = "mesh-step", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub mesh_step: u32,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    #[command(flatten)]
    pub plugins: crate::plugins::PluginArgs,
    /// Progress for a caller other than the terminal (the kiosk's bar).
    #[arg(skip)]
    pub progress_hook: ProgressHook,
}

/// A function given `(stage, done, total)`.
pub type ProgressFn = dyn Fn(&str, usize, usize) + Send + Sync;

/// `(stage, done, total)` updates, shared with a thread that shows them.
#[derive(Clone, Default)]
pub struct ProgressHook(pub Option<std::sync::Arc<ProgressFn>>);

impl std::fmt::Debug for ProgressHook {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "ProgressHook(set)"
        } else {
            "ProgressHook(none)"
        })
    }
}

fn parse_ptm_format(s: &str) -> Result<wedgelight_processing::ptm::PtmFormat, String> {
    match s.to_ascii_lowercase().as_str() {
        "lrgb" => Ok(wedgelight_processing::ptm::PtmFormat::Lrgb),
        "rgb" => Ok(wedgelight_processing::ptm::PtmFormat::Rgb),
        _ => Err(format!("{s:?} is not lrgb or rgb")),
    }
}

/// The depth part of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DepthSummary {
    pub solver: String,
    pub unit: String,
    pub mm_per_pixel: Option<f64>,
    pub integrate_s: f64,
    /// Lowest and highest height, in `unit`.
    pub range: [f32; 2],
    pub mesh_vertices: Option<usize>,
    pub mesh_triangles: Option<usize>,
}

/// The PTM part of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct PtmSummary {
    pub file: String,
    pub format: String,
    pub fitter_plugin: Option<String>,
    pub fit_s: f64,
    /// Angle between the PTM-derived normals (Malzbender) and the
    /// photometric-stereo normals, over pixels where both are defined.
    pub normals_vs_ps_mean_deg: f64,
    pub normals_vs_ps_median_deg: f64,
    pub pixels_compared: usize,
}

/// Mean and median angle (degrees) between two normal maps where both are defined.
#[must_use]
pub fn compare_normals(a: &[[f32; 3]], b: &[[f32; 3]]) -> (f64, f64, usize) {
    let mut angles: Vec<f64> = a
        .iter()
        .zip(b)
        .filter(|(x, y)| x[0].is_finite() && y[0].is_finite())
        .map(|(x, y)| {
            let d = f64::from(x[0] * y[0] + x[1] * y[1] + x[2] * y[2]);
            d.clamp(-1.0, 1.0).acos().to_degrees()
        })
        .collect();
    if angles.is_empty() {
        return (f64::NAN, f64::NAN, 0);
    }
    let mean = angles.iter().sum::<f64>() / angles.len() as f64;
    angles.sort_by(f64::total_cmp);
    (mean, angles[angles.len() / 2], angles.len())
}

/// What a finished run produced.
#[derive(Debug)]
pub struct ProcessOutcome {
    pub result: PsResult,
    pub report: Report,
    pub outputs: Vec<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Timings {
    pub read_lights_s: f64,
    pub calibrate_s: f64,
    pub decode_s: f64,
    pub solve_s: f64,
    /// With `--ptm`.
    pub ptm_s: Option<f64>,
    pub write_s: f64,
    pub total_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CalibrationSummary {
    pub method: calibration::CalibrationMethod,
    pub source: String,
    pub dome: DomeIdentity,
    pub created: String,
    pub falloff: bool,
}

/// The contents of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub wedgelight_version: &'static str,
    pub created: String,
    pub input: String,
    pub solver: String,
    /// The plugin library that solved; `None` when the built-in solver stood in.
    pub solver_plugin: Option<String>,
    pub lights: usize,
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub bit_depth: u32,
    pub calibration: Option<CalibrationSummary>,
    /// Stage timings in seconds.
    pub timings: Timings,
    /// The solve stage alone, repeated at the top level for scripts.
    pub solve_s: f64,
    pub total_s: f64,
    /// Pixel counts and per-pixel inlier statistics.
    pub pixels: PsStats,
    /// Inlier count as a share of the lights, averaged over solved pixels.
    pub inlier_fraction_mean: f64,
    /// Multiplier applied to the linear albedo before sRGB encoding in `albedo.png`.
    pub albedo_png_scale: f32,
    pub stack_bytes: usize,
    /// Peak resident memory of this process (Linux).
    pub peak_memory_bytes: Option<u64>,
    /// LEDs of a capture folder left out, with the reason (dead or faulty LEDs).
    pub excluded_leds: Vec<ExcludedLed>,
    /// With `--ptm`.
    pub ptm: Option<PtmSummary>,
    /// With `--depth` or `--mesh`.
    pub depth: Option<DepthSummary>,
    pub warnings: Vec<String>,
    pub outputs: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ExcludedLed {
    pub led: usize,
    pub reason: String,
}

/// What INPUT resolved to.
struct Input {
    /// Names the input in messages and the report.
    path: PathBuf,
    lights: LightFile,
    /// For a capture folder: the LEDs used, in order, and the folder's own calibration.
    capture: Option<CaptureInput>,
}

struct CaptureInput {
    leds: Vec<usize>,
    /// From the manifest's `mm-per-pixel` detail.
    mm_per_pixel: Option<f64>,
    calibration: Option<PathBuf>,
    excluded: Vec<ExcludedLed>,
}

/// A capture folder through its manifest: complete, each usable frame
/// present at its recorded size (the PNG decoder checks the rest).
fn read_capture_folder(dir: &Path) -> Result<Input, CliError> {
    let manifest = Manifest::read(dir)?;
    let (ok, dark, faulty, pending) = manifest.counts();
    if manifest.state != CaptureState::Complete || pending > 0 {
        return Err(CliError::new(format!(
            "capture folder {} is incomplete ({} of {} frames); finish it with `wedgelight capture ... --out {} --resume`",
            dir.display(),
            ok + dark + faulty,
            manifest.frames.len(),
            dir.display()
        )));
    }
    for f in manifest.frames.iter().filter(|f| f.state == FrameState::Ok) {
        let path = dir.join(&f.file);
        let len = std::fs::metadata(&path).map(|m| m.len()).map_err(|e| {
            CliError::new(format!(
                "capture folder {}: frame {} is missing ({e})",
                dir.display(),
                path.display()
            ))
        })?;
        if Some(len) != f.bytes {
            return Err(CliError::new(format!(
                "capture folder {}: frame {} has {len} bytes but the manifest recorded {:?}; it was changed or damaged after capture",
                dir.display(),
                path.display(),
                f.bytes.unwrap_or(0)
            )));
        }
    }
    let excluded = manifest
        .frames
        .iter()
        .filter(|f| f.state != FrameState::Ok)
        .map(|f| ExcludedLed {
            led: f.led,
            reason: match f.state {
                FrameState::Dark => "the LED gave no light during capture".to_owned(),
                FrameState::Faulty => "the dome reported the LED faulty".to_owned(),
                _ => "not captured".to_owned(),
            },
        })
        .collect();
    let calibration = manifest.calibration.as_ref().map(|c| dir.join(&c.file));
    Ok(Input {
        path: dir.join(wedgelight_processing::capture::MANIFEST_NAME),
        lights: manifest.light_file(dir),
        capture: Some(CaptureInput {
            leds: manifest.usable_leds(),
            mm_per_pixel: manifest
                .metadata
                .get("mm-per-pixel")
                .and_then(|v| v.trim().parse::<f64>().ok())
                .filter(|v| *v > 0.0 && v.is_finite()),
            calibration,
            excluded,
        }),
    })
}

fn resolve_input(input: &Path) -> Result<Input, CliError> {
    if input.is_dir() && Manifest::exists_in(input) {
        return read_capture_folder(input);
    }
    let lp_path = resolve_lp(input, "input")?;
    let lights = LightFile::read(&lp_path)?;
    Ok(Input {
        path: lp_path,
        lights,
        capture: None,
    })
}

/// Finds the `.lp` file for INPUT: the file itself or the only one in a folder.
pub fn resolve_lp(input: &Path, what: &str) -> Result<PathBuf, CliError> {
    if input.is_file() {
        return Ok(input.to_path_buf());
    }
    if !input.exists() {
        return Err(CliError::new(format!(
            "{what} {} does not exist",
            input.display()
        )));
    }
    let entries = std::fs::read_dir(input)
        .map_err(|e| CliError::new(format!("{what} {} cannot be read: {e}", input.display())))?;
    let mut lps: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x.eq_ignore_ascii_case("lp")))
        .collect();
    lps.sort();
    match lps.len() {
        1 => Ok(lps.remove(0)),
        0 => Err(CliError::new(format!(
            "{what} {} holds no .lp light file",
            input.display()
        ))),
        n => Err(CliError::new(format!(
            "{what} {} holds {n} .lp light files ({}); name the one to use",
            input.display(),
            lps.iter()
                .filter_map(|p| p.file_name().map(|f| f.to_string_lossy().into_owned()))
                .collect::<Vec<_>>()
                .join(", ")
        ))),
    }
}

/// Peak resident set size of this process, from `/proc/self/status`.
#[must_use]
pub fn peak_memory_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn check_same_lights(white: &[Vec3], capture: &[Vec3], white_lp: &Path) -> Result<(), CliError> {
    if white.len() != capture.len() {
        return Err(CliError::new(format!(
            "white-sheet light file {} has {} lights but the capture has {}",
            white_lp.display(),
            white.len(),
            capture.len()
        )));
    }
    for (j, (a, b)) in white.iter().zip(capture).enumerate() {
        let angle = angle_deg(*a, *b);
        if angle > calibration::DIRECTION_TOLERANCE_DEG {
            return Err(CliError::new(format!(
                "white-sheet light file {} differs from the capture's at light {j} by {angle:.1} degrees; use a white sheet taken with the same dome",
                white_lp.display()
            )));
        }
    }
    Ok(())
}

/// Runs the whole pipeline; outputs appear only when all are complete.
pub fn run(args: &ProcessArgs) -> Result<ProcessOutcome, CliError> {
    let t_start = Instant::now();
    if args.ptm_jpeg.is_some()
        && (!args.ptm || args.ptm_format == wedgelight_processing::ptm::PtmFormat::Rgb)
    {
        return Err(CliError::usage(
            "--ptm-jpeg writes a JPEG_LRGB PTM: it needs --ptm and the lrgb format",
        ));
    }
    // The solver is a plugin; the built-in ones stand in when their plugin is missing.
    let solver_id = args
        .solver
        .clone()
        .unwrap_or_else(|| SolverId::Robust.id().to_owned());
    let host = args.plugins.host();
    let plugin = host.find(Kind::Solver, &solver_id);
    let builtin = SolverId::from_id(&solver_id);
    if plugin.is_none() && builtin.is_none() {
        let refused: Vec<String> = host
            .refused
            .iter()
            .map(|r| format!("{} ({})", r.path.display(), r.reason))
            .collect();
        return Err(CliError::usage(format!(
            "solver {solver_id:?} is not known; the solvers are {}{}",
            {
                let mut ids = crate::plugins::solver_ids(&host);
                for b in wedgelight_plugin_api::BUILTIN_SOLVERS {
                    if !ids.contains(&b) {
                        ids.push(b);
                    }
                }
                ids.join(", ")
            },
            if refused.is_empty() {
                String::new()
            } else {
                format!("; plugins refused: {}", refused.join("; "))
            }
        )));
    }
    let solver = builtin.unwrap_or(SolverId::Robust);
    let given = [&args.white, &args.calibration, &args.light_intensities]
        .iter()
        .filter(|o| o.is_some())
        .count();
    if given > 1 {
        return Err(CliError::usage(
            "--white, --calibration and --light-intensities each give the light calibration; use only one",
        ));
    }

    let Input {
        path: lp_path,
        lights,
        capture,
    } = resolve_input(&args.input)?;
    let mut lights = lights;
    let mut directions = lights.directions();
    // Check the destination before the long part, not after it.
    let mut staged = Staged::new(&args.out)?;
    let read_lights_s = t_start.elapsed().as_secs_f64();

    let bar = Bar::new(args.quiet);
    let callback = |stage: &str, done: usize, total: usize| {
        bar.update(stage, done, total);
        if let Some(hook) = &args.progress_hook.0 {
            hook(stage, done, total);
        }
    };
    let progress = Progress::new(&callback);
    let mut warnings = Vec::new();
    let mut excluded_extra: Vec<ExcludedLed> = Vec::new();
    if let Some(c) = &capture {
        for e in &c.excluded {
            warnings.push(format!("LED {} is left out: {}", e.led, e.reason));
        }
    }

    // Light calibration.
    let t_cal = Instant::now();
    let dome = DomeIdentity {
        model: args
            .dome_model
            .clone()
            .unwrap_or_else(|| "unknown".to_owned()),
        firmware: String::new(),
        led_count: directions.len(),
    };
    let calibration: Option<LightCalibration> = if let Some(white) = &args.white {
        let white_lp = resolve_lp(white, "white-sheet folder")?;
        let white_lights = LightFile::read(&white_lp)?;
        check_same_lights(&white_lights.directions(), &directions, &white_lp)?;
        let sheet = ImageStack::load(&white_lights.images(), &progress)?;
        let options = WhiteSheetOptions {
            falloff: !args.no_falloff,
            ..WhiteSheetOptions::default()
        };
        let cal = LightCalibration::from_white_sheet(
            &sheet,
            &white_lights.directions(),
            dome,
            &white.display().to_string(),
            &options,
        )
        .map_err(|e| match e {
            calibration::CalibrationError::DarkLight(j)
            | calibration::CalibrationError::OverExposed(j) => {
                let image = white_lights
                    .entries
                    .get(j)
                    .map_or_else(String::new, |e| e.image.display().to_string());
                CliError::new(format!("{image}: {e}"))
            }
            other => CliError::new(format!("white-sheet folder {}: {other}", white.display())),
        })?;
        Some(cal)
    } else if let Some(path) = args
        .calibration
        .as_ref()
        .or(capture.as_ref().and_then(|c| c.calibration.as_ref()))
    {
        let cal = LightCalibration::load(path)?;
        match &capture {
            None => {
                cal.check_lights(&directions, path)?;
                Some(cal)
            }
            // A capture and its calibration may each lack LEDs that failed:
            // pair them by direction and use the LEDs both have.
            Some(c) => {
                let matched = cal.match_lights(&directions);
                let keep: Vec<usize> = (0..directions.len())
                    .filter(|&i| matched[i].is_some())
                    .collect();
                if keep.len() < directions.len() {
                    let missing: Vec<usize> = (0..directions.len())
                        .filter(|&i| matched[i].is_none())
                        .map(|i| c.leds[i])
                        .collect();
                    if keep.is_empty() {
                        return Err(CliError::new(format!(
                            "calibration {} matches none of the capture's LEDs; it belongs to another dome",
                            path.display()
                        )));
                    }
                    warnings.push(format!(
                        "calibration {} has no entry for LEDs {missing:?}; they are left out",
                        path.display()
                    ));
                    lights.entries = keep.iter().map(|&i| lights.entries[i].clone()).collect();
                    directions = lights.directions();
                    excluded_extra.extend(missing.into_iter().map(|led| ExcludedLed {
                        led,
                        reason: "no entry in the light calibration".to_owned(),
                    }));
                }
                let picked: Vec<usize> = keep.iter().filter_map(|&i| matched[i]).collect();
                cal.subset(&picked)
            }
        }
    } else if let Some(path) = &args.light_intensities {
        let rgb = calibration::read_intensities(path, directions.len())?;
        Some(LightCalibration::from_intensities(
            &rgb,
            &directions,
            dome,
            &path.display().to_string(),
        ))
    } else {
        warnings.push("no light calibration was given (--white, --calibration or --light-intensities): all lights are assumed equally bright".to_owned());
        None
    };
    if let Some(cal) = &calibration {
        warnings.extend(cal.warnings.iter().cloned());
    }
    let calibrate_s = t_cal.elapsed().as_secs_f64();

    // Decode.
    let t_decode = Instant::now();
    let stack = ImageStack::load(&lights.images(), &progress).map_err(|e| match e {
        StackError::TooLarge(..) => CliError::new(format!(
            "the images of light file {}: {e}",
            lp_path.display()
        )),
        other => other.into(),
    })?;
    let decode_s = t_decode.elapsed().as_secs_f64();
    if args.ptm && args.ptm_jpeg.is_some() && stack.width() % 8 != 0 {
        return Err(CliError::usage(format!(
            "--ptm-jpeg needs an image width that is a multiple of 8, and these images are {} wide; leave out --ptm-jpeg to write LRGB",
            stack.width()
        )));
    }
    if let (Some(cal), Some([cw, ch])) = (
        &calibration,
        calibration.as_ref().and_then(|c| c.image_size),
    ) {
        let _ = cal;
        if cw * stack.height() != ch * stack.width() {
            warnings.push(format!(
                "the calibration was made on {cw}x{ch} images but these are {}x{}: its fall-off field is stretched to fit",
                stack.width(),
                stack.height()
            ));
        }
    }
    let mask = match &args.mask {
        Some(path) => Some(maps::read_mask(path, stack.width(), stack.height())?),
        None => None,
    };

    // Solve.
    let t_solve = Instant::now();
    let input = PsInput {
        stack: stack.view(),
        directions: &directions,
        calibration: calibration.as_ref(),
        mask: mask.as_deref(),
    };
    let mut options = PsOptions {
        solver,
        ..PsOptions::default()
    };
    if args.precise {
        options.robust.convergence_rad = ps::RobustOptions::PRECISE_CONVERGENCE_RAD;
    }
    if stack.len() < 3 {
        return Err(CliError::new(format!(
            "light file {} lists only {} lights, and photometric stereo needs at least 3",
            lp_path.display(),
            stack.len()
        )));
    }
    let result = match plugin {
        Some(p) => crate::plugins::solve(
            p,
            solver,
            input.stack,
            input.directions,
            input.calibration,
            input.mask,
            &options.robust,
            &progress,
        )?,
        None => {
            warnings.push(format!(
                "solver plugin {solver_id} was not found (searched {}); the built-in solver was used",
                host.searched
                    .iter()
                    .map(|(d, _)| d.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
            ps::solve(&input, &options, &progress).map_err(CliError::from)?
        }
    };
    let solve_s = t_solve.elapsed().as_secs_f64();
    bar.finish();
    if result.stats.solved == 0 {
        return Err(CliError::new(format!(
            "no pixel of the capture in {} could be solved: every pixel had fewer than three usable lights (over- or under-exposed, or a wrong mask)",
            lp_path.display()
        )));
    }
    warnings.extend(solution_warnings(&result.stats, stack.len()));

    // PTM, through the fitter plugin.
    let t_ptm = Instant::now();
    let ptm = if args.ptm {
        let fitter = host.find(Kind::PtmFitter, "ptm");
        let fit = match fitter {
            Some(p) => {
                crate::plugins::fit_ptm(p, stack.view(), &directions, args.ptm_format, &progress)?
            }
            None => {
                warnings.push(
                    "the PTM fitter plugin was not found; the built-in fitter was used".to_owned(),
                );
                wedgelight_processing::ptm::fit(
                    stack.view(),
                    &directions,
                    args.ptm_format,
                    &progress,
                )
                .map_err(|e| {
                    CliError::new(format!(
                        "the PTM of {} cannot be fitted: {e}",
                        lp_path.display()
                    ))
                })?
            }
        };
        let bytes = wedgelight_processing::ptm_file::encode(&fit, args.ptm_jpeg)
            .map_err(|m| CliError::new(format!("tablet.ptm cannot be written: {m}")))?;
        let ptm_normals = fit.normals();
        let (mean, median, n) = compare_normals(&ptm_normals, &result.normals);
        let summary = PtmSummary {
            file: "tablet.ptm".into(),
            format: match (args.ptm_format, args.ptm_jpeg) {
                (_, Some(_)) => "PTM_FORMAT_JPEG_LRGB",
                (wedgelight_processing::ptm::PtmFormat::Lrgb, None) => "PTM_FORMAT_LRGB",
                (wedgelight_processing::ptm::PtmFormat::Rgb, None) => "PTM_FORMAT_RGB",
            }
            .into(),
            fitter_plugin: fitter.map(|p| p.path.display().to_string()),
            fit_s: t_ptm.elapsed().as_secs_f64(),
            normals_vs_ps_mean_deg: mean,
            normals_vs_ps_median_deg: median,
            pixels_compared: n,
        };
        Some((bytes, ptm_normals, summary))
    } else {
        None
    };
    let ptm_s = ptm.as_ref().map(|_| t_ptm.elapsed().as_secs_f64());
    let rti = if args.rti {
        let fit = match host.find(Kind::PtmFitter, "hsh") {
            Some(p) => crate::plugins::fit_hsh(p, stack.view(), &directions)?,
            None => {
                warnings.push(
                    "the HSH fitter plugin was not found; the built-in fitter was used".to_owned(),
                );
                wedgelight_processing::hsh::fit(stack.view(), &directions).map_err(|e| {
                    CliError::new(format!(
                        "the RTI of {} cannot be fitted: {e}",
                        lp_path.display()
                    ))
                })?
            }
        };
        Some(wedgelight_processing::hsh::encode(&fit))
    } else {
        None
    };

    // Depth and mesh, from the float normals.
    let (w, h) = (result.width, result.height);
    let t_depth = Instant::now();
    let defined = result.defined_mask();
    let mm = args
        .mm_per_pixel
        .or(capture.as_ref().and_then(|c| c.mm_per_pixel));
    let depth = if args.depth || args.mesh {
        let solver = match (args.depth_solver.as_str(), &mask) {
            ("poisson", _) | ("auto", None) => "poisson",
            _ => "masked",
        };
        let mut z = match solver {
            "poisson" => wedgelight_processing::depth::integrate_poisson(&result.normals, w, h),
            _ => {
                let region: Vec<bool> = match &mask {
                    Some(m) => m.iter().zip(&defined).map(|(a, b)| *a && *b).collect(),
                    None => defined.clone(),
                };
                wedgelight_processing::depth::integrate_masked(
                    &result.normals,
                    &region,
                    w,
                    h,
                    &Default::default(),
                )
            }
        }
        .map_err(|e| {
            CliError::new(format!(
                "the normals of {} cannot be integrated: {e}",
                lp_path.display()
            ))
        })?;
        let scale = mm.unwrap_or(1.0) as f32;
        for (v, &d) in z.iter_mut().zip(&defined) {
            *v = if d { *v * scale } else { f32::NAN };
        }
        let finite = z.iter().copied().filter(|v| v.is_finite());
        let range = finite.fold([f32::INFINITY, f32::NEG_INFINITY], |r, v| {
            [r[0].min(v), r[1].max(v)]
        });
        Some((z, solver, range))
    } else {
        None
    };
    let mesh = match (&depth, args.mesh) {
        (Some((z, _, _)), true) => Some(wedgelight_processing::mesh::from_depth(
            z,
            &result.normals,
            &result.albedo,
            w,
            h,
            args.mesh_step as usize,
            mm.unwrap_or(1.0) as f32,
            maps::albedo_display_scale(&result.albedo),
            if mm.is_some() { "mm" } else { "pixels" },
        )),
        _ => None,
    };
    let depth_summary = depth.as_ref().map(|(_, solver, range)| DepthSummary {
        solver: (*solver).to_owned(),
        unit: if mm.is_some() {
            "mm".into()
        } else {
            "pixels".into()
        },
        mm_per_pixel: mm,
        integrate_s: t_depth.elapsed().as_secs_f64(),
        range: *range,
        mesh_vertices: mesh.as_ref().map(|m| m.positions.len()),
        mesh_triangles: mesh.as_ref().map(|m| m.triangles.len()),
    });

    // Write.
    let t_write = Instant::now();
    let scale = maps::albedo_display_scale(&result.albedo);
    staged.stage("normals.exr", |p| {
        maps::write_exr_rgb(p, w, h, &result.normals)
    })?;
    staged.stage("normals.png", |p| {
        maps::save_image(p, &maps::normals_png16(w, h, &result.normals))
    })?;
    staged.stage("albedo.exr", |p| {
        maps::write_exr_rgb(p, w, h, &result.albedo)
    })?;
    staged.stage("albedo.png", |p| {
        maps::save_image(p, &maps::albedo_png8(w, h, &result.albedo, scale))
    })?;
    staged.stage("mask.png", |p| {
        maps::save_image(p, &maps::mask_png(w, h, &defined))
    })?;
    if let (Some(cal), true) = (&calibration, args.white.is_some()) {
        staged.stage_text("calibration.json", &cal.to_json())?;
    }
    if let (Some((z, _, _)), true) = (&depth, args.depth) {
        staged.stage("depth.exr", |p| maps::write_exr_grey(p, w, h, z))?;
    }
    if let Some(m) = &mesh {
        staged.stage("mesh.ply", |p| {
            let mut f = std::io::BufWriter::new(std::fs::File::create(p)?);
            m.write_ply(&mut f)?;
            std::io::Write::flush(&mut f)
        })?;
        if args.obj {
            staged.stage("mesh.obj", |p| {
                let mut f = std::io::BufWriter::new(std::fs::File::create(p)?);
                m.write_obj(&mut f)?;
                std::io::Write::flush(&mut f)
            })?;
        }
    }
    if let Some(bytes) = &rti {
        staged.stage("tablet.rti", |p| std::fs::write(p, bytes))?;
    }
    if let Some((bytes, ptm_normals, _)) = &ptm {
        staged.stage("tablet.ptm", |p| std::fs::write(p, bytes))?;
        staged.stage("normals_ptm.exr", |p| {
            maps::write_exr_rgb(p, w, h, ptm_normals)
        })?;
    }
    let write_s = t_write.elapsed().as_secs_f64();
    let total_s = t_start.elapsed().as_secs_f64();

    let mut output_names = vec![
        "normals.exr",
        "normals.png",
        "albedo.exr",
        "albedo.png",
        "mask.png",
    ];
    if calibration.is_some() && args.white.is_some() {
        output_names.push("calibration.json");
    }
    if depth.is_some() && args.depth {
        output_names.push("depth.exr");
    }
    if mesh.is_some() {
        output_names.push("mesh.ply");
        if args.obj {
            output_names.push("mesh.obj");
        }
    }
    if ptm.is_some() {
        output_names.extend(["tablet.ptm", "normals_ptm.exr"]);
    }
    if rti.is_some() {
        output_names.push("tablet.rti");
    }
    output_names.push("report.json");
    let stats = result.stats.clone();
    let report = Report {
        wedgelight_version: env!("CARGO_PKG_VERSION"),
        created: wedgelight_processing::time::now_rfc3339(),
        input: lp_path.display().to_string(),
        solver: solver_id.clone(),
        solver_plugin: plugin.map(|p| p.path.display().to_string()),
        lights: stack.len(),
        width: w,
        height: h,
        channels: stack.channels(),
        bit_depth: stack.depth().bits(),
        calibration: calibration.as_ref().map(|c| CalibrationSummary {
            method: c.method,
            source: c.source.clone(),
            dome: c.dome.clone(),
            created: c.created.clone(),
            falloff: c.lights.iter().any(|l| l.falloff.is_some()),
        }),
        timings: Timings {
            read_lights_s,
            calibrate_s,
            decode_s,
            solve_s,
            ptm_s,
            write_s,
            total_s,
        },
        solve_s,
        total_s,
        inlier_fraction_mean: stats.inliers_mean / stack.len() as f64,
        pixels: stats,
        albedo_png_scale: scale,
        stack_bytes: stack.size_bytes(),
        peak_memory_bytes: peak_memory_bytes(),
        excluded_leds: capture
            .map(|c| c.excluded)
            .unwrap_or_default()
            .into_iter()
            .chain(excluded_extra)
            .collect(),
        ptm: ptm.map(|(_, _, summary)| summary),
        depth: depth_summary,
        warnings,
        outputs: output_names.iter().map(|s| (*s).to_owned()).collect(),
    };
    let json = serde_json::to_string_pretty(&report)
        .map_err(|e| CliError::new(format!("the report cannot be encoded: {e}")))?;
    // report.json goes last: its presence means the run is complete.
    staged.stage_text("report.json", &json)?;
    let outputs = staged.commit()?;
    Ok(ProcessOutcome {
        result,
        report,
        outputs,
    })
}

fn solution_warnings(stats: &PsStats, lights: usize) -> Vec<String> {
    let mut out = Vec::new();
    let attempted = stats.pixels - stats.masked_out;
    if attempted > 0 && stats.undefined * 100 > attempted {
        out.push(format!(
            "{} of {attempted} pixels ({:.1} %) had fewer than three usable lights and are left undefined",
            stats.undefined,
            100.0 * stats.undefined as f64 / attempted as f64
        ));
    }
    if stats.solved > 0 {
        let sat = stats.saturated_samples as f64 / (stats.solved as f64 * lights as f64);
        if sat > 0.02 {
            out.push(format!(
                "{:.1} % of measurements are saturated: a shorter exposure would keep more of the highlights",
                100.0 * sat
            ));
        }
        if stats.inliers_mean < 0.5 * lights as f64 {
            out.push(format!(
                "on average only {:.0} of {lights} lights fit the model at a pixel: check the light directions and the calibration",
                stats.inliers_mean
            ));
        }
    }
    if lights < 6 {
        out.push(format!("only {lights} lights: the robust solver needs several more than three to reject shadows and highlights"));
    }
    out
}

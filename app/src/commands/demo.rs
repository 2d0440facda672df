//! `wedgelight demo --out DIR`: the field workflow, headless, on simulated
//! hardware.
//!
//! Runs what a user runs, through the same library calls: a white-sheet
//! calibration and a capture with the simulated dome and camera (the HAL's
//! bench: the virtual clay tablet under uneven, tinted LEDs 50 cm away, with
//! shadows, highlights, vignetting and sensor noise), then `process` on the
//! capture folder, and reports the accuracy against the tablet's ground truth.

use std::path::{Path, PathBuf};

use image::DynamicImage;
use rayon::prelude::*;
use serde::Serialize;
use wedgelight_processing::lp::{LightFile, LpEntry};
use wedgelight_processing::maps;
use wedgelight_processing::ps::angular_error_deg;
use wedgelight_processing::sim::{CaptureOptions, SimLight, VirtualTablet};
use wedgelight_processing::stack::SampleDepth;

use wedgelight_hal::PixelFormat;
use wedgelight_processing::capture::{Manifest, Subject};

use crate::term::Bar;
use crate::CliError;
use wedgelight_core::capture::bench::TabletScene;
use wedgelight_core::capture::session::{self, Control, Event, SessionOptions};
use wedgelight_core::capture::{hal_subject, open_devices};
use wedgelight_core::pipeline::{self, Options, ProcessOptions, Solver};

#[derive(Debug, Clone)]
pub struct DemoArgs {
    pub out: PathBuf,
    pub width: usize,
    pub height: usize,
    /// LEDs of the simulated dome: 256 is the paper's geodesic dome.
    pub lights: usize,
    pub depth: SampleDepth,
    /// Seed of the simulated sensor noise.
    pub seed: u64,
    pub quiet: bool,
}

impl Default for DemoArgs {
    fn default() -> Self {
        Self {
            out: PathBuf::from("wedgelight-demo"),
            width: 640,
            height: 480,
            lights: 256,
            depth: SampleDepth::U8,
            seed: 7,
            quiet: false,
        }
    }
}

/// Mean, median and maximum angular error in degrees, over the tablet.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Accuracy {
    pub mean_deg: f64,
    pub max_deg: f64,
    pub pixels: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    pub robust: Accuracy,
    pub least_squares: Accuracy,
    pub capture: String,
    pub white: String,
    pub calibration: String,
    pub results: String,
    pub results_least_squares: String,
    pub ground_truth: String,
}

/// Encodes one image of linear data as PNG, with a gAMA chunk of 1.0 so
/// that other tools read it as linear too. `fast` trades file size for speed.
pub fn write_png(path: &Path, img: &DynamicImage, fast: bool) -> Result<(), CliError> {
    let bytes = wedgelight_processing::transfer::linear_png_bytes(img, fast)
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", path.display())))?;
    std::fs::write(path, bytes)
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", path.display())))
}

/// How simulated frames are saved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFormat {
    /// Linear PNG at the capture's depth, with a gAMA of 1.0 (what our
    /// cameras write); `fast` trades file size for speed.
    Png { fast: bool },
    /// As a camera saves it: the linear rendering sRGB-encoded to 8 bits,
    /// then JPEG at this quality, with no colour tag (as most cameras write).
    CameraJpeg { quality: u8 },
    /// As a camera's RAW: an RGGB Bayer mosaic of 14-bit counts (black 512)
    /// in an uncompressed DNG.
    Dng,
}

/// Encodes linear samples in [0, 1] (grey or RGB) as a camera's sRGB JPEG.
pub fn camera_jpeg_bytes(
    linear: &[f32],
    width: usize,
    height: usize,
    grey: bool,
    quality: u8,
) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let codes: Vec<u8> = linear
        .iter()
        .map(|&v| (wedgelight_processing::transfer::linear_to_srgb(v) * 255.0).round() as u8)
        .collect();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .write_image(
            &codes,
            width as u32,
            height as u32,
            if grey {
                image::ExtendedColorType::L8
            } else {
                image::ExtendedColorType::Rgb8
            },
        )
        .map_err(|e| e.to_string())?;
    Ok(out)
}

pub fn write_capture_folder(
    dir: &Path,
    prefix: &str,
    tablet: &VirtualTablet,
    lights: &[SimLight],
    options: &CaptureOptions,
    white_sheet: bool,
    format: FrameFormat,
) -> Result<PathBuf, CliError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| CliError::new(format!("folder {} cannot be created: {e}", dir.display())))?;
    let ext = match format {
        FrameFormat::Png { .. } => "png",
        FrameFormat::CameraJpeg { .. } => "jpg",
        FrameFormat::Dng => "dng",
    };
    let names: Vec<String> = (0..lights.len())
        .map(|j| format!("{prefix}_{j:03}.{ext}"))
        .collect();
    lights.par_iter().enumerate().try_for_each(|(j, light)| {
        let path = dir.join(&names[j]);
        match format {
            FrameFormat::Png { fast } => {
                let img = if white_sheet {
                    tablet.render_white_sheet(light, options, j as u64)
                } else {
                    tablet.render(light, options, j as u64)
                };
                write_png(&path, &img, fast)
            }
            FrameFormat::Dng => {
                use wedgelight_processing::raw::{dng_bytes, rggb_mosaic, DngSensor};
                let linear = if white_sheet {
                    tablet.render_white_sheet_linear(light, options, j as u64)
                } else {
                    tablet.render_linear(light, options, j as u64)
                };
                let sensor = DngSensor::default();
                let rgb: Vec<f32> = if options.grey {
                    linear.iter().flat_map(|&v| [v; 3]).collect()
                } else {
                    linear
                };
                let mosaic = rggb_mosaic(&rgb, tablet.width, tablet.height, &sensor);
                std::fs::write(
                    &path,
                    dng_bytes(&mosaic, tablet.width, tablet.height, &sensor),
                )
                .map_err(|e| CliError::new(format!("{} cannot be written: {e}", path.display())))
            }
            FrameFormat::CameraJpeg { quality } => {
                let linear = if white_sheet {
                    tablet.render_white_sheet_linear(light, options, j as u64)
                } else {
                    tablet.render_linear(light, options, j as u64)
                };
                let bytes =
                    camera_jpeg_bytes(&linear, tablet.width, tablet.height, options.grey, quality)
                        .and_then(|b| std::fs::write(&path, b).map_err(|e| e.to_string()));
                bytes.map_err(|e| {
                    CliError::new(format!("{} cannot be written: {e}", path.display()))
                })
            }
        }
    })?;
    let lp = LightFile {
        entries: lights
            .iter()
            .zip(&names)
            .map(|(l, n)| LpEntry {
                image: dir.join(n),
                direction: l.direction,
            })
            .collect(),
    };
    let lp_path = dir.join(format!("{prefix}.lp"));
    lp.write(&lp_path)
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", lp_path.display())))?;
    Ok(lp_path)
}

/// Writes the tablet's ground truth (normals, heights, mask, true light intensities).
fn write_ground_truth(dir: &Path, t: &VirtualTablet, lights: &[SimLight]) -> Result<(), CliError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| CliError::new(format!("folder {} cannot be created: {e}", dir.display())))?;
    let normals: Vec<[f32; 3]> = t.normals.iter().map(|n| n.to_array()).collect();
    maps::write_exr_rgb(&dir.join("normals.exr"), t.width, t.height, &normals)?;
    maps::write_exr_grey(&dir.join("height.exr"), t.width, t.height, &t.height_px)?;
    maps::save_image(
        &dir.join("tablet_mask.png"),
        &maps::mask_png(t.width, t.height, &t.tablet_mask),
    )?;
    let rgb: Vec<[f32; 3]> = lights.iter().map(|l| l.rgb).collect();
    let text = wedgelight_processing::calibration::intensities_text(&rgb);
    let p = dir.join("light_intensities.txt");
    wedgelight_processing::capture::write_atomic(&p, text.as_bytes())
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", p.display())))
}

/// Clears a capture folder an earlier demo left: only one of ours, a
/// capture of the simulated bench holding nothing but what a capture
/// writes (a real capture, or any file of the user's, is refused).
pub(crate) fn clear_previous(dir: &Path) -> Result<(), CliError> {
    if !dir.exists() {
        return Ok(());
    }
    let not_ours = |why: String| {
        CliError::new(format!(
            "{} exists and is not a capture folder of an earlier demo ({why}); choose another --out",
            dir.display()
        ))
    };
    let manifest = Manifest::read(dir).map_err(|e| not_ours(e.to_string()))?;
    if !(manifest.dome.spec.starts_with("mock") && manifest.camera.spec.starts_with("mock:")) {
        return Err(not_ours(format!(
            "it was captured with the dome {} and the camera {}",
            manifest.dome.spec, manifest.camera.spec
        )));
    }
    let entries = std::fs::read_dir(dir)
        .map_err(|e| CliError::new(format!("cannot clear {}: {e}", dir.display())))?;
    for e in entries.filter_map(Result::ok) {
        let name = e.file_name().to_string_lossy().into_owned();
        let written = [
            wedgelight_processing::capture::MANIFEST_NAME,
            wedgelight_processing::capture::LP_NAME,
            wedgelight_processing::capture::CALIBRATION_NAME,
        ]
        .contains(&name.as_str())
            || manifest.frames.iter().any(|f| f.file == name)
            || (name.starts_with('.') && name.ends_with(".tmp"));
        if !written || e.file_type().is_ok_and(|t| t.is_dir()) {
            return Err(not_ours(format!("it holds {name}")));
        }
    }
    std::fs::remove_dir_all(dir)
        .map_err(|e| CliError::new(format!("cannot clear {}: {e}", dir.display())))
}

/// The simulated bench the demo captures with: the devices' specs.
struct Bench {
    dome_spec: String,
    camera_spec: String,
    pixel_format: PixelFormat,
}

impl Bench {
    fn new(args: &DemoArgs) -> Self {
        Self {
            dome_spec: if args.lights == 256 {
                "mock".to_owned()
            } else {
                format!("mock,leds={}", args.lights)
            },
            camera_spec: format!("mock:{}x{},seed={}", args.width, args.height, args.seed),
            pixel_format: match args.depth {
                SampleDepth::U8 => PixelFormat::Rgb8,
                _ => PixelFormat::Rgb16,
            },
        }
    }

    /// A session of `subject` into `dir` on this bench.
    fn session(&self, dir: &Path, subject: Subject) -> SessionOptions {
        SessionOptions {
            out: dir.to_path_buf(),
            subject,
            pixel_format: Some(self.pixel_format),
            dome_spec: self.dome_spec.clone(),
            camera_spec: self.camera_spec.clone(),
            ..SessionOptions::default()
        }
    }

    /// Runs one capture session, its progress on `bar` under `stage`.
    fn capture(&self, opts: &SessionOptions, stage: &str, bar: &Bar) -> Result<(), CliError> {
        let mut devices = open_devices(
            &self.dome_spec,
            &self.camera_spec,
            hal_subject(opts.subject),
        )?;
        let mut events = |e: Event| match e {
            Event::Started { total, done } | Event::Saved { done, total, .. } => {
                bar.update(stage, done, total)
            }
            Event::Warning(w) => bar.println(&format!("warning: {w}")),
            _ => {}
        };
        session::run(
            &mut devices.camera,
            &mut devices.dome,
            opts,
            &Control::default(),
            &mut events,
        )?;
        bar.finish();
        Ok(())
    }
}

/// Where the demo puts each part, inside `--out`.
struct Folders {
    white: PathBuf,
    capture: PathBuf,
    truth: PathBuf,
    calibration: PathBuf,
    results: PathBuf,
    results_l2: PathBuf,
    relit: PathBuf,
    accuracy: PathBuf,
}

impl Folders {
    fn new(out: &Path) -> Self {
        Self {
            white: out.join("white"),
            capture: out.join("capture"),
            truth: out.join("ground_truth"),
            calibration: out.join("calibration.json"),
            results: out.join("results"),
            results_l2: out.join("results-ps-l2"),
            relit: out.join("relit"),
            accuracy: out.join("accuracy.json"),
        }
    }
}

/// The demo's two results, from the robust and the least-squares solver.
struct Processed {
    robust: pipeline::Outcome,
    l2: pipeline::Outcome,
}

pub fn run(args: &DemoArgs) -> Result<DemoReport, CliError> {
    if args.lights < 3 {
        return Err(CliError::usage("the demo needs at least 3 lights"));
    }
    if args.width < 16 || args.height < 16 {
        return Err(CliError::usage(
            "the demo needs images of at least 16x16 pixels",
        ));
    }
    let say = |s: String| {
        if !args.quiet {
            eprintln!("{s}");
        }
    };
    // The demo's own files beside its capture and result folders: replaced
    // only where an earlier demo wrote them.
    let loose: Vec<String> = LOOSE_FILES.iter().map(|n| (*n).to_owned()).collect();
    let foreign = wedgelight_core::outputs::foreign_among(&args.out, &loose);
    if !foreign.is_empty() {
        return Err(CliError::usage(format!(
            "--out {} holds {}, which the demo did not write; choose a new or empty folder",
            args.out.display(),
            foreign.join(", ")
        )));
    }
    let bench = Bench::new(args);
    say(format!(
        "Simulated bench: dome `{}` ({} LEDs), camera `{}` ({}).",
        bench.dome_spec,
        args.lights,
        bench.camera_spec,
        bench.pixel_format.name()
    ));
    let folders = Folders::new(&args.out);
    clear_previous(&folders.white)?;
    clear_previous(&folders.capture)?;
    std::fs::create_dir_all(&args.out).map_err(|e| {
        CliError::new(format!(
            "folder {} cannot be created: {e}",
            args.out.display()
        ))
    })?;
    let bar = Bar::new(args.quiet);
    say("1. White-sheet calibration: the sheet under every LED...".to_owned());
    let lights = calibrate(&bench, &folders, &bar, args.quiet)?;
    // Recorded as each step ends, so a demo stopped part-way knows its own.
    wedgelight_core::outputs::record_files(&args.out, &loose)?;
    say(format!(
        "   calibration of {lights} LEDs: {}",
        folders.calibration.display()
    ));
    say("2. Capture: the tablet under every LED...".to_owned());
    capture_tablet(&bench, &folders, &bar)?;
    say(format!("   capture folder: {}", folders.capture.display()));
    let scene = ground_truth(&folders, args)?;
    wedgelight_core::outputs::record_files(&args.out, &loose)?;
    let processed = process(&folders, args.quiet, &say)?;
    let report = accuracy_report(&folders, &processed, &scene.tablet);
    let relit = relight_views(&folders)?;
    wedgelight_core::outputs::record_files(&args.out, &loose)?;
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    wedgelight_processing::capture::write_atomic(&folders.accuracy, json.as_bytes()).map_err(
        |e| {
            CliError::new(format!(
                "{} cannot be written: {e}",
                folders.accuracy.display()
            ))
        },
    )?;
    wedgelight_core::outputs::record_files(&args.out, &loose)?;
    print_summary(&report, &processed, &relit, &folders.accuracy);
    Ok(report)
}

/// Every file the demo writes outside its capture and result folders
/// (those keep their own records), relative to `--out`.
const LOOSE_FILES: &[&str] = &[
    "calibration.json",
    "accuracy.json",
    "ground_truth/normals.exr",
    "ground_truth/height.exr",
    "ground_truth/tablet_mask.png",
    "ground_truth/light_intensities.txt",
    "relit/upper-left-dry.png",
    "relit/upper-left-dry.png.json",
    "relit/two-lights-wet.png",
    "relit/two-lights-wet.png.json",
    "relit/raking-exaggerated-curvature.png",
    "relit/raking-exaggerated-curvature.png.json",
];

/// Step 1: the white sheet under every LED, and the calibration made from
/// it; returns how many LEDs it calibrates.
fn calibrate(bench: &Bench, folders: &Folders, bar: &Bar, quiet: bool) -> Result<usize, CliError> {
    bench.capture(
        &bench.session(&folders.white, Subject::WhiteSheet),
        "white sheet",
        bar,
    )?;
    let cal = super::capture::calibration_from_folder(
        &folders.white,
        true,
        (!quiet).then_some(bar as &dyn wedgelight_core::pipeline::ProgressSink),
    )?;
    let cal_path = &folders.calibration;
    wedgelight_processing::capture::write_atomic(cal_path, cal.to_json().as_bytes())
        .map_err(|e| CliError::new(format!("cannot write {}: {e}", cal_path.display())))?;
    Ok(cal.lights.len())
}

/// Step 2: the tablet under every LED, with the calibration recorded.
fn capture_tablet(bench: &Bench, folders: &Folders, bar: &Bar) -> Result<(), CliError> {
    let mut capture_opts = bench.session(&folders.capture, Subject::Tablet);
    capture_opts.calibration = Some(folders.calibration.clone());
    capture_opts
        .metadata
        .insert("museum-number".into(), "SIM 1 (simulated tablet)".into());
    capture_opts
        .metadata
        .insert("side".into(), "obverse".into());
    bench.capture(&capture_opts, "capture", bar)
}

/// Ground truth: the very scene the simulated camera photographed.
fn ground_truth(folders: &Folders, args: &DemoArgs) -> Result<TabletScene, CliError> {
    let manifest = Manifest::read(&folders.capture)?;
    let directions: Vec<[f64; 3]> = manifest.frames.iter().map(|f| f.direction).collect();
    let scene = TabletScene::new(args.width as u32, args.height as u32, &directions);
    write_ground_truth(&folders.truth, &scene.tablet, &scene.lights)?;
    Ok(scene)
}

/// Step 3: the capture folder processed with ps-robust, then ps-l2.
fn process(folders: &Folders, quiet: bool, say: &dyn Fn(String)) -> Result<Processed, CliError> {
    let run_one = |dir: &Path, solver: &str| {
        let bar = std::sync::Arc::new(Bar::new(quiet));
        let mut options = Options::new(
            &folders.capture,
            dir,
            ProcessOptions {
                solver: Solver::from(solver.to_owned()),
                ..ProcessOptions::default()
            },
        );
        options.progress = Some(bar.clone());
        let outcome = pipeline::run(&options);
        bar.finish();
        outcome
    };
    say("3. Processing the capture folder (ps-robust)...".to_owned());
    let robust = run_one(&folders.results, "ps-robust")?;
    say("   and again with plain least squares (ps-l2) for comparison...".to_owned());
    let l2 = run_one(&folders.results_l2, "ps-l2")?;
    Ok(Processed { robust, l2 })
}

/// Both results' angular error against the tablet's true normals.
fn accuracy_report(folders: &Folders, processed: &Processed, tablet: &VirtualTablet) -> DemoReport {
    let acc = |r: &pipeline::Outcome| {
        let (mean_deg, max_deg, pixels) = angular_error_deg(
            &r.result.normals,
            &tablet.normals,
            Some(&tablet.tablet_mask),
        );
        Accuracy {
            mean_deg,
            max_deg,
            pixels,
        }
    };
    DemoReport {
        robust: acc(&processed.robust),
        least_squares: acc(&processed.l2),
        capture: folders.capture.display().to_string(),
        white: folders.white.display().to_string(),
        calibration: folders.calibration.display().to_string(),
        results: folders.results.display().to_string(),
        results_least_squares: folders.results_l2.display().to_string(),
        ground_truth: folders.truth.display().to_string(),
    }
}

/// A few relit views of the robust result, the way `wedgelight relight`
/// makes them; returns their files.
fn relight_views(folders: &Folders) -> Result<Vec<PathBuf>, CliError> {
    let relit_dir = &folders.relit;
    std::fs::create_dir_all(relit_dir).map_err(|e| {
        CliError::new(format!(
            "folder {} cannot be created: {e}",
            relit_dir.display()
        ))
    })?;
    let views: [(&str, &str, Option<&str>, Vec<&str>); 3] = [
        ("upper-left-dry.png", "dry", Some("upper-left"), vec![]),
        (
            "two-lights-wet.png",
            "wet",
            None,
            vec![
                "-0.6,0.5,0.62:1,0.95,0.85:1.1",
                "0.7,-0.3,0.64:0.55,0.65,1:0.5",
            ],
        ),
        (
            "raking-exaggerated-curvature.png",
            "exaggerated:2+curvature",
            Some("raking-upper-left"),
            vec![],
        ),
    ];
    let mut relit = Vec::new();
    for (name, style, preset, lights) in views {
        let args = super::relight::RelightArgs {
            results: folders.results.clone(),
            out: relit_dir.join(name),
            view: super::relight::ViewArgs {
                lights: lights
                    .iter()
                    .map(|l| super::relight::parse_light(l).map_err(CliError::usage))
                    .collect::<Result<_, _>>()?,
                ambient: None,
                style: style.to_owned(),
                preset: preset.map(str::to_owned),
                roughness: 0.3,
                strength: 1.0,
            },
            save_preset: None,
            linear: false,
            gpu: false,
            plugins: crate::cli::PluginArgs::default(),
        };
        super::relight::run(&args)?;
        relit.push(args.out);
    }
    Ok(relit)
}

/// What the demo made, and how accurate it was, on stdout.
fn print_summary(report: &DemoReport, processed: &Processed, relit: &[PathBuf], acc_path: &Path) {
    let robust = &processed.robust;
    println!("Wedgelight demo finished.");
    println!("  white sheet (frames, .lp, manifest): {}", report.white);
    println!(
        "  light calibration:                   {}",
        report.calibration
    );
    println!("  capture (frames, .lp, manifest):     {}", report.capture);
    println!(
        "  ground truth:                        {}",
        report.ground_truth
    );
    println!("  results (ps-robust):                 {}", report.results);
    for f in &robust.outputs {
        println!("    {}", f.display());
    }
    println!(
        "  results (ps-l2):                     {}",
        report.results_least_squares
    );
    println!(
        "  accuracy over the tablet ({} px): ps-robust mean {:.3} deg (max {:.2}), ps-l2 mean {:.3} deg (max {:.2})",
        report.robust.pixels, report.robust.mean_deg, report.robust.max_deg, report.least_squares.mean_deg, report.least_squares.max_deg
    );
    println!(
        "  timings (ps-robust): decode {:.2} s, solve {:.2} s, total {:.2} s",
        robust.report.timings.decode_s,
        robust.report.timings.solve_s,
        robust.report.timings.total_s
    );
    println!("  relit views (and their light setups, IMAGE.json):");
    for r in relit {
        println!("    {}", r.display());
    }
    println!("  accuracy report: {}", acc_path.display());
}

#[cfg(test)]
mod tests {
    use super::clear_previous;

    const MANIFEST: &str =
        include_str!("../../../tests/fuzz-corpus/capture_manifest/complete_3_leds.json");

    #[test]
    fn only_a_demo_capture_of_nothing_but_its_own_files_is_cleared() {
        let dir = tempfile::tempdir().unwrap();
        let capture = dir.path().join("capture");
        std::fs::create_dir(&capture).unwrap();
        let manifest = capture.join("manifest.json");
        // A real capture (a real dome and camera): kept.
        let real = MANIFEST
            .replace("mock,leds=3", "serial:/dev/ttyUSB0")
            .replace("mock:16x12", "uvc:0");
        std::fs::write(&manifest, real).unwrap();
        let e = clear_previous(&capture).unwrap_err().to_string();
        assert!(e.contains("serial:/dev/ttyUSB0"), "{e}");
        assert!(manifest.is_file());
        // A demo's, but with a file of the user's in it: kept.
        std::fs::write(&manifest, MANIFEST).unwrap();
        std::fs::write(capture.join("led_000.png"), "frame").unwrap();
        std::fs::write(capture.join("notes.txt"), "the user's").unwrap();
        let e = clear_previous(&capture).unwrap_err().to_string();
        assert!(e.contains("it holds notes.txt"), "{e}");
        assert!(capture.join("notes.txt").is_file());
        std::fs::remove_file(capture.join("notes.txt")).unwrap();
        clear_previous(&capture).unwrap();
        assert!(!capture.exists());
    }
}

//! `wedgelight capture`, `wedgelight calibrate` and `wedgelight devices`.

use std::path::{Path, PathBuf};

use wedgelight_hal::PixelFormat;
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::capture::{Manifest, Subject};

use crate::term::Bar;
use crate::CliError;
use wedgelight_core::capture::session::{self, Control, Event, SessionOptions, Summary};
use wedgelight_core::capture::{hal_subject, open_devices};

/// The options `capture` and `calibrate` share. With `--resume`, every one
/// of them comes from the capture's manifest; a setting given must agree
/// with it, and a device spec given says where the same device is now.
#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// The dome: mock, serial:PATH or usb:VID:PID.
    #[arg(long)]
    pub dome: Option<String>,
    /// The camera: mock[:WIDTHxHEIGHT], uvc:INDEX, genicam:ID or gphoto2:MODEL.
    #[arg(long)]
    pub camera: Option<String>,
    /// Exposure time; 0 (the default) leaves the camera's automatic exposure on.
    #[arg(long = "exposure-ms")]
    pub exposure_ms: Option<f64>,
    /// Analogue gain (1 = unity; for a DSLR, its lowest ISO). Default 1.
    #[arg(long)]
    pub gain: Option<f64>,
    /// grey8, rgb8, grey16 or rgb16; default: the camera's preferred format.
    #[arg(long = "pixel-format", value_parser = parse_format)]
    pub pixel_format: Option<PixelFormat>,
    /// Lens aperture, for cameras that set it (DSLRs); default: as it is.
    #[arg(long = "f-number")]
    pub f_number: Option<f64>,
    /// LED drive level, 1 to 255 (default 255).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..))]
    pub level: Option<u8>,
    /// Wait after lighting an LED before exposing, in ms; default 0 for the
    /// simulated dome, 50 for real ones.
    #[arg(long = "settle-ms")]
    pub settle_ms: Option<u64>,
    /// Continue the interrupted capture in the output folder, with the
    /// devices and settings its manifest records.
    #[arg(long)]
    pub resume: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

fn parse_format(s: &str) -> Result<PixelFormat, String> {
    PixelFormat::parse(s).ok_or_else(|| format!("{s:?} is not grey8, rgb8, grey16 or rgb16"))
}

#[derive(Debug, Clone, clap::Args)]
pub struct CaptureArgs {
    #[command(flatten)]
    pub devices: DeviceArgs,
    /// Light calibration to record with the capture (copied into it).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// The capture folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Details for the manifest, KEY=VALUE (museum-number=BM 12345, side=obverse).
    #[arg(long = "set", value_parser = parse_kv)]
    pub metadata: Vec<(String, String)>,
}

fn parse_kv(s: &str) -> Result<(String, String), String> {
    let (k, v) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?} is not KEY=VALUE"))?;
    if k.trim().is_empty() {
        return Err(format!("{s:?} has an empty key"));
    }
    Ok((k.trim().to_owned(), v.to_owned()))
}

#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub devices: DeviceArgs,
    /// Where to write the calibration (JSON).
    #[arg(long)]
    pub out: PathBuf,
    /// Folder for the white-sheet frames; default: beside FILE, named FILE.white.
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// Calibrate intensities only, without the spatial fall-off field.
    #[arg(long = "no-falloff")]
    pub no_falloff: bool,
}

/// A setting given on the command line against the one a resumed capture
/// was taken with: the same, or one sentence naming both and the fix.
fn agree<T: PartialEq + std::fmt::Display>(
    flag: &str,
    given: Option<T>,
    recorded: T,
    out: &Path,
) -> Result<(), CliError> {
    match given {
        Some(g) if g != recorded => Err(CliError::usage(format!(
            "{flag} {g} differs from the {recorded} that the capture in {} was taken with; leave {flag} out to continue with the capture's own, or give {flag} {recorded}",
            out.display()
        ))),
        _ => Ok(()),
    }
}

/// The session's devices and settings: from the flags for a new capture,
/// from the manifest (checked against any flags given) for a resumed one.
fn session_options(
    d: &DeviceArgs,
    out: &Path,
    subject: Subject,
) -> Result<SessionOptions, CliError> {
    if let Some(ms) = d.exposure_ms.filter(|ms| !ms.is_finite() || *ms < 0.0) {
        return Err(CliError::usage(format!(
            "--exposure-ms {ms} is not a duration; give milliseconds, or 0 for automatic exposure"
        )));
    }
    if let Some(g) = d.gain.filter(|g| !g.is_finite() || *g <= 0.0) {
        return Err(CliError::usage(format!(
            "--gain {g} is not a gain; give a factor above 0, such as 1 (unity)"
        )));
    }
    if let Some(f) = d.f_number.filter(|f| !f.is_finite() || *f <= 0.0) {
        return Err(CliError::usage(format!(
            "--f-number {f} is not an aperture; give an f-number such as 8"
        )));
    }
    let defaults = |dome: &str| if dome.starts_with("mock") { 0 } else { 50 };
    let mut opts = SessionOptions {
        out: out.to_path_buf(),
        subject,
        resume: d.resume,
        frame_attempts: 5,
        ..SessionOptions::default()
    };
    if d.resume && Manifest::exists_in(out) {
        let m = Manifest::read(out)?;
        let c = &m.camera;
        let gain = c.gain_requested.unwrap_or(c.gain);
        let fmt = |f: Option<PixelFormat>| f.map(|f| f.name().to_owned());
        agree(
            "--exposure-ms",
            d.exposure_ms,
            c.exposure_ms_requested.unwrap_or(0.0),
            out,
        )?;
        agree("--gain", d.gain, gain, out)?;
        agree(
            "--pixel-format",
            fmt(d.pixel_format),
            c.pixel_format.clone(),
            out,
        )?;
        if let Some(f) = c.f_number_requested {
            agree("--f-number", d.f_number, f, out)?;
        }
        agree("--level", d.level, m.level, out)?;
        agree("--settle-ms", d.settle_ms, m.settle_ms, out)?;
        opts.dome_spec = d.dome.clone().unwrap_or_else(|| m.dome.spec.clone());
        opts.camera_spec = d.camera.clone().unwrap_or_else(|| c.spec.clone());
        opts.exposure_ms = c.exposure_ms_requested;
        opts.gain = gain;
        opts.pixel_format = PixelFormat::parse(&c.pixel_format);
        // What was asked, not what the lens reported: a camera that only
        // reports its aperture is not asked to set one.
        opts.f_number = c.f_number_requested;
        opts.level = m.level;
        opts.settle_ms = m.settle_ms;
        return Ok(opts);
    }
    let (Some(dome), Some(camera)) = (&d.dome, &d.camera) else {
        return Err(CliError::usage(if d.resume {
            format!(
                "{} holds no capture to resume; to start one there, give --dome and --camera (see `wedgelight devices`)",
                out.display()
            )
        } else {
            "a capture needs --dome and --camera (see `wedgelight devices`), or --resume to continue an interrupted one".to_owned()
        }));
    };
    opts.exposure_ms = d.exposure_ms.filter(|&ms| ms > 0.0);
    opts.gain = d.gain.unwrap_or(1.0);
    opts.pixel_format = d.pixel_format;
    opts.f_number = d.f_number;
    opts.level = d.level.unwrap_or(255);
    opts.settle_ms = d.settle_ms.unwrap_or_else(|| defaults(dome));
    opts.dome_spec.clone_from(dome);
    opts.camera_spec.clone_from(camera);
    Ok(opts)
}

/// Runs a session with a progress bar; warnings go to stderr.
fn run_session(d: &DeviceArgs, opts: &SessionOptions) -> Result<Summary, CliError> {
    let mut devices = open_devices(
        &opts.dome_spec,
        &opts.camera_spec,
        hal_subject(opts.subject),
    )?;
    let bar = Bar::new(d.quiet);
    let stage = match opts.subject {
        Subject::Tablet => "capture",
        Subject::WhiteSheet => "white sheet",
    };
    let mut events = |e: Event| match e {
        Event::Started { total, done } => bar.update(stage, done, total),
        Event::Saved { done, total, .. } => bar.update(stage, done, total),
        Event::Warning(w) => bar.println(&format!("warning: {w}")),
        _ => {}
    };
    let control = Control::new();
    let result = session::run(
        &mut devices.camera,
        &mut devices.dome,
        opts,
        &control,
        &mut events,
    );
    bar.finish();
    Ok(result?)
}

fn print_summary(s: &Summary, what: &str) {
    println!(
        "{what}: {} frames in {} ({} taken now, {} kept from before) in {:.1} s.",
        s.total,
        s.folder.display(),
        s.taken,
        s.kept,
        s.elapsed_s
    );
    if !s.dark_leds.is_empty() {
        println!("  LEDs that gave no light (left out): {:?}", s.dark_leds);
    }
    if !s.faulty_leds.is_empty() {
        println!(
            "  LEDs the dome reports faulty (left out): {:?}",
            s.faulty_leds
        );
    }
}

pub fn capture(args: &CaptureArgs) -> Result<Summary, CliError> {
    let mut opts = session_options(&args.devices, &args.out, Subject::Tablet)?;
    opts.calibration.clone_from(&args.calibration);
    opts.metadata = args.metadata.iter().cloned().collect();
    let summary = run_session(&args.devices, &opts)?;
    print_summary(&summary, "Captured");
    Ok(summary)
}

/// Default white-sheet folder for calibration file `out`.
#[must_use]
pub fn default_frames_dir(out: &Path) -> PathBuf {
    let stem = out.file_stem().map_or_else(
        || "calibration".to_owned(),
        |s| s.to_string_lossy().into_owned(),
    );
    out.with_file_name(format!("{stem}.white"))
}

/// The calibration of a complete white-sheet capture folder (see
/// [`wedgelight_core::calibration::from_folder`]).
pub use wedgelight_core::calibration::from_folder as calibration_from_folder;

/// Every file in the white-sheet folder `frames` (its frames and manifest).
fn white_sheet_files(frames: &Path) -> Vec<wedgelight_core::outputs::InputFile> {
    std::fs::read_dir(frames)
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| wedgelight_core::outputs::InputFile {
                    path: e.path(),
                    what: format!("the white-sheet capture in {}", frames.display()).into(),
                })
                .collect()
        })
        .unwrap_or_default()
}

pub fn calibrate(args: &CalibrateArgs) -> Result<LightCalibration, CliError> {
    if args.out.is_dir() {
        return Err(CliError::usage(format!(
            "--out {} is a folder; give the calibration file to write, such as calibration.json",
            args.out.display()
        )));
    }
    let frames = args
        .frames
        .clone()
        .unwrap_or_else(|| default_frames_dir(&args.out));
    // Before the frames are taken, and again with those taken: never a
    // file of the white-sheet folder.
    wedgelight_core::outputs::check_named(&args.out, &white_sheet_files(&frames))?;
    let opts = session_options(&args.devices, &frames, Subject::WhiteSheet)?;
    let summary = run_session(&args.devices, &opts)?;
    print_summary(&summary, "White sheet");
    let bar = crate::term::Bar::new(args.devices.quiet);
    let cal = calibration_from_folder(&frames, !args.no_falloff, Some(&bar));
    bar.finish();
    let cal = cal?;
    let text = cal.to_json();
    wedgelight_core::outputs::write_named(&args.out, &white_sheet_files(&frames), |p| {
        std::fs::write(p, &text)
    })?;
    for w in &cal.warnings {
        eprintln!("warning: {w}");
    }
    println!(
        "Calibration of {} LEDs written to {}.",
        cal.lights.len(),
        args.out.display()
    );
    Ok(cal)
}

/// `wedgelight devices`: what is attached; an empty list is not an error.
pub fn devices(json: bool) -> Result<(), CliError> {
    let found = wedgelight_hal::discover();
    if json {
        let text = serde_json::to_string_pretty(&found)
            .map_err(|e| CliError::new(format!("cannot list devices: {e}")))?;
        println!("{text}");
        return Ok(());
    }
    println!("Backends of this binary:");
    for b in &found.backends {
        let state = match (&b.missing, b.link) {
            (Some(why), _) => format!("not available: {why}"),
            (None, wedgelight_hal::spec::BackendLink::Runtime { library, .. }) => {
                format!("ready ({library}, loaded at run time)")
            }
            (None, _) => "built in".to_owned(),
        };
        println!("  {:<8} {} — {state}", b.name, b.drives);
    }
    println!("Cameras:");
    for c in &found.cameras {
        println!("  {}  {} ({})", c.spec, c.name, c.description);
    }
    if found.cameras.is_empty() {
        println!("  (none)");
    }
    println!("Domes:");
    for d in &found.usb_domes {
        println!(
            "  {}  {} (bus {} address {})",
            d.spec, d.name, d.bus, d.address
        );
    }
    for p in &found.serial_ports {
        let usb = p
            .usb
            .as_deref()
            .map(|u| format!(" (USB {u})"))
            .unwrap_or_default();
        println!("  serial:{}{usb}", p.path);
    }
    if found.usb_domes.is_empty() && found.serial_ports.is_empty() {
        println!("  (none)");
    }
    println!("The simulated dome and camera are always available as --dome mock --camera mock.");
    Ok(())
}

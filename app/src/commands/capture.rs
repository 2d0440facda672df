//! `wedgelight capture`, `wedgelight calibrate` and `wedgelight devices`.

use std::path::{Path, PathBuf};

use wedgelight_hal::PixelFormat;
use wedgelight_processing::calibration::{LightCalibration, WhiteSheetOptions};
use wedgelight_processing::capture::{self, Manifest, Subject};
use wedgelight_processing::Progress;

use crate::capture::session::{self, Control, Event, SessionOptions, Summary};
use crate::capture::{hal_subject, open_devices};
use crate::term::Bar;
use crate::CliError;

/// The options `capture` and `calibrate` share.
#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// The dome: mock, serial:PATH or usb:VID:PID.
    #[arg(long)]
    pub dome: String,
    /// The camera: mock[:WIDTHxHEIGHT] or uvc:INDEX.
    #[arg(long)]
    pub camera: String,
    /// Exposure time; 0 (the default) leaves the camera's automatic exposure on.
    #[arg(long = "exposure-ms", default_value_t = 0.0)]
    pub exposure_ms: f64,
    /// Analogue gain (1 = unity).
    #[arg(long, default_value_t = 1.0)]
    pub gain: f64,
    /// grey8, rgb8, grey16 or rgb16; default: the camera's preferred format.
    #[arg(long = "pixel-format", value_parser = parse_format)]
    pub pixel_format: Option<PixelFormat>,
    /// LED drive level, 1 to 255.
    #[arg(long, default_value_t = 255, value_parser = clap::value_parser!(u8).range(1..))]
    pub level: u8,
    /// Wait after lighting an LED before exposing, in ms; default 0 for the
    /// simulated dome, 50 for real ones.
    #[arg(long = "settle-ms")]
    pub settle_ms: Option<u64>,
    /// Continue the interrupted capture in the output folder.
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

fn session_options(
    d: &DeviceArgs,
    out: &Path,
    subject: Subject,
    dome_is_mock: bool,
) -> SessionOptions {
    SessionOptions {
        out: out.to_path_buf(),
        subject,
        exposure_ms: (d.exposure_ms > 0.0).then_some(d.exposure_ms),
        gain: d.gain,
        pixel_format: d.pixel_format,
        level: d.level,
        settle_ms: d.settle_ms.unwrap_or(if dome_is_mock { 0 } else { 50 }),
        resume: d.resume,
        calibration: None,
        dome_spec: d.dome.clone(),
        camera_spec: d.camera.clone(),
        metadata: std::collections::BTreeMap::new(),
        frame_attempts: 3,
    }
}

/// Runs a session with a progress bar; warnings go to stderr.
fn run_session(d: &DeviceArgs, opts: &SessionOptions) -> Result<Summary, CliError> {
    if !d.exposure_ms.is_finite() || d.exposure_ms < 0.0 {
        return Err(CliError::usage(format!(
            "--exposure-ms {} is not a duration; give milliseconds, or 0 for automatic exposure",
            d.exposure_ms
        )));
    }
    let mut devices = open_devices(&d.dome, &d.camera, hal_subject(opts.subject))?;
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
    let mut opts = session_options(
        &args.devices,
        &args.out,
        Subject::Tablet,
        args.devices.dome.starts_with("mock"),
    );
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

/// The calibration of a complete white-sheet capture folder.
pub fn calibration_from_folder(
    dir: &Path,
    falloff: bool,
    quiet: bool,
) -> Result<LightCalibration, CliError> {
    let manifest = Manifest::read(dir)?;
    let lights = manifest.light_file(dir);
    let bar = Bar::new(quiet);
    let callback = |stage: &str, done: usize, total: usize| bar.update(stage, done, total);
    let progress = Progress::new(&callback);
    let dome = wedgelight_processing::calibration::DomeIdentity {
        model: manifest.dome.model.clone(),
        firmware: manifest.dome.firmware.clone(),
        led_count: manifest.dome.led_count,
    };
    // Under the near-light model when the dome and camera recorded where
    // the LEDs are (the usable ones, in the light file's order).
    let near = manifest
        .dome
        .geometry
        .as_ref()
        .and_then(|g| g.subset(&manifest.usable_leds()));
    let options = WhiteSheetOptions {
        falloff,
        near: near.as_ref(),
        ..WhiteSheetOptions::default()
    };
    // Image by image: a white sheet of any size fits.
    let mut cal = LightCalibration::from_white_sheet_files(
        &lights.images(),
        &lights.directions(),
        dome,
        &dir.display().to_string(),
        &options,
        // Our own dome's white sheet: linear frames, as the capture wrote them.
        &wedgelight_processing::transfer::Decoding::as_stored(),
        &progress,
    )
    .map_err(|e| match e {
        wedgelight_processing::calibration::WhiteSheetError::Image(e) => CliError::from(e),
        other => CliError::new(format!("white-sheet capture {}: {other}", dir.display())),
    })?;
    bar.finish();
    let (_, dark, faulty, _) = manifest.counts();
    if dark + faulty > 0 {
        cal.warnings.push(format!(
            "{} LEDs gave no frame during calibration and have no entry: LEDs {:?}",
            dark + faulty,
            manifest
                .frames
                .iter()
                .filter(|f| f.state != capture::FrameState::Ok)
                .map(|f| f.led)
                .collect::<Vec<_>>()
        ));
    }
    Ok(cal)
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
    let opts = session_options(
        &args.devices,
        &frames,
        Subject::WhiteSheet,
        args.devices.dome.starts_with("mock"),
    );
    let summary = run_session(&args.devices, &opts)?;
    print_summary(&summary, "White sheet");
    let cal = calibration_from_folder(&frames, !args.no_falloff, args.devices.quiet)?;
    capture::write_atomic(&args.out, cal.to_json().as_bytes())
        .map_err(|e| CliError::new(format!("cannot write {}: {e}", args.out.display())))?;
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

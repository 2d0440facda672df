//! The capture session: one LED at a time, light, settle, capture, switch
//! off, hand the frame to a writer thread, and record it in the manifest.
//! The CLI's `capture` and `calibrate` and the kiosk all run this.
//!
//! Nothing is lost: each frame file is written to a temporary name, synced
//! and renamed before the manifest (rewritten atomically after every frame)
//! calls it done, so after a crash, a pulled cable or an abort, `resume`
//! re-verifies what is on disk and retakes only what is missing.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use image::{DynamicImage, ImageBuffer, Luma, Rgb};
use rayon::prelude::*;
use wedgelight_hal::{
    Camera, CameraSettings, CaptureRequest, DeviceError, Dome, ErrorKind, Frame, FrameData,
    PixelFormat,
};
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::capture::{
    self, CalibrationRecord, CameraRecord, CaptureState, DomeRecord, FrameState, Manifest, Subject,
};
use wedgelight_processing::Vec3;

/// What to capture and how.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    pub out: PathBuf,
    pub subject: Subject,
    /// `None`: the camera's automatic exposure.
    pub exposure_ms: Option<f64>,
    pub gain: f64,
    /// `None`: the camera's preferred format.
    pub pixel_format: Option<PixelFormat>,
    /// Lens aperture, for cameras that set it; `None` leaves it.
    pub f_number: Option<f64>,
    /// LED drive level.
    pub level: u8,
    /// Wait after lighting an LED before exposing.
    pub settle_ms: u64,
    /// Continue the capture already in `out`.
    pub resume: bool,
    /// A light calibration to record with (and copy into) the capture.
    pub calibration: Option<PathBuf>,
    /// The specs the devices were opened with, for the manifest.
    pub dome_spec: String,
    pub camera_spec: String,
    /// Free-form details for the manifest (museum number, side, operator).
    pub metadata: std::collections::BTreeMap<String, String>,
    /// Tries per frame when the camera hands back a corrupt one, or fails
    /// in a way that a retry may mend (lost packets, a timeout).
    pub frame_attempts: u32,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            out: PathBuf::from("capture"),
            subject: Subject::Tablet,
            exposure_ms: None,
            gain: 1.0,
            pixel_format: None,
            f_number: None,
            level: 255,
            settle_ms: 0,
            resume: false,
            calibration: None,
            dome_spec: "mock".into(),
            camera_spec: "mock".into(),
            metadata: std::collections::BTreeMap::new(),
            frame_attempts: 5,
        }
    }
}

/// Pause and abort, shared with whoever drives the session.
#[derive(Debug, Default)]
pub struct Control {
    paused: AtomicBool,
    aborted: AtomicBool,
}

impl Control {
    #[must_use]
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }
    pub fn pause(&self) {
        self.paused.store(true, Ordering::SeqCst);
    }
    pub fn resume(&self) {
        self.paused.store(false, Ordering::SeqCst);
    }
    pub fn abort(&self) {
        self.aborted.store(true, Ordering::SeqCst);
    }
    #[must_use]
    pub fn is_paused(&self) -> bool {
        self.paused.load(Ordering::SeqCst)
    }
    #[must_use]
    pub fn is_aborted(&self) -> bool {
        self.aborted.load(Ordering::SeqCst)
    }
}

/// Progress, for a bar or the kiosk's dome diagram.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// `done` of `total` frames are already complete (on a resume).
    Started {
        total: usize,
        done: usize,
    },
    /// LED `led` is lit now.
    Lit {
        led: usize,
    },
    /// Frame of `led` is saved; `done` of `total` are complete.
    Saved {
        led: usize,
        state: FrameState,
        done: usize,
        total: usize,
        eta_s: Option<f64>,
    },
    Warning(String),
    Paused,
    Resumed,
}

/// How a session ended well.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub folder: PathBuf,
    pub total: usize,
    /// Frames taken in this run.
    pub taken: usize,
    /// Frames kept from before (verified).
    pub kept: usize,
    pub dark_leds: Vec<usize>,
    pub faulty_leds: Vec<usize>,
    pub warnings: Vec<String>,
    pub elapsed_s: f64,
}

/// Why a session stopped. The message is one sentence; what was saved stays saved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionError {
    /// The device error kind when a device failed, to choose "retry" or "reconnect".
    pub kind: Option<ErrorKind>,
    pub aborted: bool,
    pub message: String,
}

impl std::fmt::Display for SessionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for SessionError {}

impl From<SessionError> for crate::CliError {
    fn from(e: SessionError) -> Self {
        Self::new(e.message)
    }
}

fn folder_err(message: impl Into<String>) -> SessionError {
    SessionError {
        kind: None,
        aborted: false,
        message: message.into(),
    }
}

/// A frame is "dark" (the LED gave no light) when its signal above the
/// dark frame is below this share of the typical lit frame's.
const DARK_SHARE: f64 = 0.05;
/// Before there is a typical frame: an absolute signal floor, of full scale.
const DARK_FLOOR: f64 = 0.002;

/// Why the LED loop stopped early.
enum Stop {
    Device(DeviceError),
    Session(SessionError),
    Aborted,
}

/// What the writer thread is asked to do.
enum Job {
    Frame {
        led: usize,
        frame: Frame,
        /// Mean sample as a fraction of full scale, measured once by the capture loop.
        mean_level: f64,
        state: FrameState,
        note: Option<String>,
    },
    Faulty {
        led: usize,
        note: String,
    },
}

/// The writer's answer: LED saved, or the failure that stops the session.
type Ack = Result<(usize, FrameState), String>;

fn encode_png(frame: &Frame, srgb: bool) -> Result<Vec<u8>, String> {
    let (w, h) = (frame.width, frame.height);
    let img = match (&frame.data, frame.format) {
        (FrameData::U8(v), PixelFormat::Rgb8) => {
            ImageBuffer::<Rgb<u8>, _>::from_raw(w, h, v.clone()).map(DynamicImage::ImageRgb8)
        }
        (FrameData::U8(v), PixelFormat::Grey8) => {
            ImageBuffer::<Luma<u8>, _>::from_raw(w, h, v.clone()).map(DynamicImage::ImageLuma8)
        }
        (FrameData::U16(v), PixelFormat::Rgb16) => {
            ImageBuffer::<Rgb<u16>, _>::from_raw(w, h, v.clone()).map(DynamicImage::ImageRgb16)
        }
        (FrameData::U16(v), PixelFormat::Grey16) => {
            ImageBuffer::<Luma<u16>, _>::from_raw(w, h, v.clone()).map(DynamicImage::ImageLuma16)
        }
        _ => None,
    }
    .ok_or("the frame's samples do not match its size and format")?;
    // Fast compression: the writer must keep up with the camera. A gAMA of
    // 1.0 (or the sRGB chunk, for a webcam) tells every reader what the
    // samples are.
    use wedgelight_processing::transfer::{png_bytes, FrameTransfer};
    let transfer = if srgb {
        FrameTransfer::Srgb
    } else {
        FrameTransfer::Linear
    };
    png_bytes(&img, true, transfer).map_err(|e| format!("PNG encoding failed: {e}"))
}

/// Saves frames and keeps the manifest; runs on its own thread so that
/// encoding and syncing do not slow the capture.
fn writer(
    dir: &Path,
    mut manifest: Manifest,
    jobs: mpsc::Receiver<Job>,
    acks: mpsc::Sender<Ack>,
) -> Manifest {
    for job in jobs {
        let result = (|| -> Result<(usize, FrameState), String> {
            match job {
                Job::Frame {
                    led,
                    frame,
                    mean_level,
                    state,
                    note,
                } => {
                    let srgb = manifest.camera.transfer.as_deref() == Some("srgb");
                    let bytes = encode_png(&frame, srgb)?;
                    let rec = &mut manifest.frames[led];
                    let path = dir.join(&rec.file);
                    capture::write_atomic(&path, &bytes)
                        .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
                    rec.state = state;
                    rec.sha256 = Some(capture::sha256_hex(&bytes));
                    rec.bytes = Some(bytes.len() as u64);
                    rec.captured = Some(rfc3339(frame.meta.timestamp));
                    rec.exposure_ms = frame.meta.exposure_ms;
                    rec.sequence = Some(frame.meta.sequence);
                    rec.mean_level = Some(mean_level);
                    rec.note = note;
                    rec.camera_frame_id = frame.meta.camera_frame_id;
                    rec.camera_timestamp_ns = frame.meta.camera_timestamp_ns;
                    manifest
                        .write(dir)
                        .map_err(|e| format!("cannot save the manifest: {e}"))?;
                    Ok((led, state))
                }
                Job::Faulty { led, note } => {
                    let rec = &mut manifest.frames[led];
                    rec.state = FrameState::Faulty;
                    rec.note = Some(note);
                    manifest
                        .write(dir)
                        .map_err(|e| format!("cannot save the manifest: {e}"))?;
                    Ok((led, FrameState::Faulty))
                }
            }
        })();
        let failed = result.is_err();
        if acks.send(result).is_err() || failed {
            break;
        }
    }
    manifest
}

fn rfc3339(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64);
    wedgelight_processing::time::rfc3339_from_unix(secs)
}

fn device_error(e: &DeviceError, out: &Path, done: usize, total: usize) -> SessionError {
    let resume = if e.kind == ErrorKind::InvalidConfiguration {
        "fix the settings and run the same command with --resume".to_owned()
    } else {
        format!(
            "{}, then run the same command with --resume",
            e.kind.advice()
        )
    };
    SessionError {
        kind: Some(e.kind),
        aborted: false,
        message: format!(
            "{e}; {done} of {total} frames are saved in {}; {resume}",
            out.display()
        ),
    }
}

/// Removes temporary files a crash may have left: only those of the files
/// a capture writes (`.NAME.tmp`), never another's (a `process` writing
/// into the capture folder, a file of the user's).
fn clean_temporaries(dir: &Path, m: &Manifest) {
    let ours = |name: &str| {
        [
            capture::MANIFEST_NAME,
            capture::LP_NAME,
            capture::CALIBRATION_NAME,
        ]
        .contains(&name)
            || m.frames.iter().any(|f| f.file == name)
    };
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let written = name
                .strip_prefix('.')
                .and_then(|n| n.strip_suffix(".tmp"))
                .is_some_and(ours);
            if written {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Opens or creates the capture folder's manifest. On a resume, checks that
/// the devices are the ones the capture began with and re-verifies every
/// saved frame, marking for retake any that does not verify.
fn prepare(
    opts: &SessionOptions,
    devices: &Devices,
    events: &mut dyn FnMut(Event),
) -> Result<(Manifest, usize), SessionError> {
    let out = &opts.out;
    let has_manifest = Manifest::exists_in(out);
    if has_manifest && !opts.resume {
        return Err(folder_err(format!(
            "{} already holds a capture; add --resume to continue it, or choose another --out",
            out.display()
        )));
    }
    if !has_manifest {
        return new_capture(opts, devices).map(|m| (m, 0));
    }
    let mut m = Manifest::read(out).map_err(|e| folder_err(e.to_string()))?;
    clean_temporaries(out, &m);
    let resume = Resume {
        out,
        manifest: &m,
        opts,
    };
    resume.check_dome(&devices.dome, &devices.directions)?;
    resume.check_camera(&devices.camera)?;
    if m.level != opts.level {
        return Err(resume.refuse(
            format!(
                "its LEDs were driven at level {}, not {}",
                m.level, opts.level
            ),
            &format!("give --level {}, or {SAME_SETTINGS}", m.level),
        ));
    }
    // The same devices: they may have been found at another port this time.
    m.dome.spec.clone_from(&devices.dome.spec);
    m.camera.spec.clone_from(&devices.camera.spec);
    let kept = reverify(&mut m, out, events);
    Ok((m, kept))
}

/// A fresh manifest in a new or empty folder, every frame pending.
fn new_capture(opts: &SessionOptions, devices: &Devices) -> Result<Manifest, SessionError> {
    let out = &opts.out;
    if out.exists() && std::fs::read_dir(out).map_or(true, |mut d| d.next().is_some()) {
        return Err(folder_err(format!(
            "{} exists and is not a capture folder; choose an empty or new --out",
            out.display()
        )));
    }
    std::fs::create_dir_all(out)
        .map_err(|e| folder_err(format!("cannot create {}: {e}", out.display())))?;
    Ok(Manifest::new(
        opts.subject,
        devices.dome.clone(),
        devices.camera.clone(),
        &devices.directions,
        opts.level,
        opts.settle_ms,
    ))
}

/// How to resume with the capture's own settings, named in refusals.
const SAME_SETTINGS: &str = "resume without setting flags, to take the capture's own";

/// A capture to resume, checked against the devices and settings of now.
/// Each difference is named with how to match it: the devices, or the
/// settings (which `--resume` alone takes from the manifest).
struct Resume<'a> {
    out: &'a Path,
    manifest: &'a Manifest,
    opts: &'a SessionOptions,
}

impl Resume<'_> {
    fn refuse(&self, what: String, fix: &str) -> SessionError {
        folder_err(format!(
            "cannot resume the capture in {}: {what}; {fix}",
            self.out.display()
        ))
    }

    /// The subject, the dome and its LEDs' directions.
    fn check_dome(&self, dome: &DomeRecord, directions: &[[f64; 3]]) -> Result<(), SessionError> {
        let m = self.manifest;
        if m.subject != self.opts.subject {
            return Err(self.refuse(
                format!(
                    "it is a {:?} capture, not a {:?} one",
                    m.subject, self.opts.subject
                ),
                "resume it with the command that began it (capture or calibrate)",
            ));
        }
        if m.dome.led_count != dome.led_count || m.dome.model != dome.model {
            return Err(self.refuse(
                format!(
                    "it was taken with the dome {} ({} LEDs), and the dome now is {} ({} LEDs)",
                    m.dome.model, m.dome.led_count, dome.model, dome.led_count
                ),
                &format!("connect the dome it was taken with ({})", m.dome.spec),
            ));
        }
        for (f, d) in m.frames.iter().zip(directions) {
            let a = Vec3::new(
                f.direction[0] as f32,
                f.direction[1] as f32,
                f.direction[2] as f32,
            );
            let b = Vec3::new(d[0] as f32, d[1] as f32, d[2] as f32);
            if wedgelight_processing::geometry::angle_deg(a, b) > 0.5 {
                return Err(self.refuse(
                    format!("the dome reports another direction for LED {}", f.led),
                    &format!(
                        "connect the dome it was taken with ({}), or recalibrate its geometry",
                        m.dome.spec
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The camera, its frames' size and format, exposure, gain and aperture.
    fn check_camera(&self, camera: &CameraRecord) -> Result<(), SessionError> {
        let c = &self.manifest.camera;
        if c.name != camera.name {
            return Err(self.refuse(
                format!(
                    "it was taken with the camera {} ({}), and the camera now is {}",
                    c.name, c.spec, camera.name
                ),
                &format!("connect the camera it was taken with ({})", c.spec),
            ));
        }
        if (c.width, c.height) != (camera.width, camera.height) {
            return Err(self.refuse(
                format!(
                    "its frames are {}x{}, and the camera now gives {}x{}",
                    c.width, c.height, camera.width, camera.height
                ),
                "set the camera back to the resolution the capture began with",
            ));
        }
        if (c.pixel_format.as_str(), c.bits) != (camera.pixel_format.as_str(), camera.bits) {
            return Err(self.refuse(
                format!(
                    "its frames are {} ({} bits), and the camera now gives {} ({} bits)",
                    c.pixel_format, c.bits, camera.pixel_format, camera.bits
                ),
                &format!("give --pixel-format {}, or {SAME_SETTINGS}", c.pixel_format),
            ));
        }
        self.check_exposure(camera)
    }

    /// Exposure, gain and aperture. When the same request now gives another
    /// value, no flag helps: the camera itself was changed (its shutter
    /// dial, its own gain setting).
    fn check_exposure(&self, camera: &CameraRecord) -> Result<(), SessionError> {
        let c = &self.manifest.camera;
        let ms = |v: Option<f64>| v.map_or_else(|| "automatic".to_owned(), |v| format!("{v} ms"));
        if c.exposure_ms_applied != camera.exposure_ms_applied {
            let fix = if c.exposure_ms_requested == camera.exposure_ms_requested {
                format!(
                    "set the camera back so that it applies {} (its exposure mode or shutter)",
                    ms(c.exposure_ms_applied)
                )
            } else {
                let flag = c
                    .exposure_ms_requested
                    .map_or_else(|| "0".to_owned(), |v| v.to_string());
                format!("give --exposure-ms {flag}, or {SAME_SETTINGS}")
            };
            return Err(self.refuse(
                format!(
                    "it was exposed {}, and the camera now applies {}",
                    ms(c.exposure_ms_applied),
                    ms(camera.exposure_ms_applied)
                ),
                &fix,
            ));
        }
        if (c.gain - camera.gain).abs() > 1e-9 {
            let asked = c.gain_requested.unwrap_or(c.gain);
            let fix = if camera.gain_requested == Some(asked) {
                format!(
                    "set the camera's own gain back so that it applies {}",
                    c.gain
                )
            } else {
                format!("give --gain {asked}, or {SAME_SETTINGS}")
            };
            return Err(self.refuse(
                format!(
                    "it was taken at gain {}, and the camera now applies gain {}",
                    c.gain, camera.gain
                ),
                &fix,
            ));
        }
        if c.f_number != camera.f_number {
            let f = |v: Option<f64>| v.map_or_else(|| "unknown".to_owned(), |v| format!("f/{v}"));
            let fix = match c.f_number_requested {
                Some(v) if camera.f_number_requested != Some(v) => {
                    format!("give --f-number {v}, or {SAME_SETTINGS}")
                }
                _ => format!("set the lens back to {}", f(c.f_number)),
            };
            return Err(self.refuse(
                format!(
                    "it was taken at aperture {}, and the lens is now at {}",
                    f(c.f_number),
                    f(camera.f_number)
                ),
                &fix,
            ));
        }
        Ok(())
    }
}

/// Re-verifies every saved frame, in parallel, and marks those that fail
/// for retaking; returns how many frames are kept.
fn reverify(m: &mut Manifest, out: &Path, events: &mut dyn FnMut(Event)) -> usize {
    let saved: Vec<usize> = m
        .frames
        .iter()
        .filter(|f| matches!(f.state, FrameState::Ok | FrameState::Dark))
        .map(|f| f.led)
        .collect();
    let failures: Vec<(usize, String)> = saved
        .par_iter()
        .filter_map(|&led| m.verify_frame(out, led).err().map(|e| (led, e)))
        .collect();
    for (led, why) in failures {
        events(Event::Warning(format!("LED {led} will be retaken: {why}")));
        let f = &mut m.frames[led];
        f.state = FrameState::Pending;
        f.sha256 = None;
        f.bytes = None;
    }
    let kept = m
        .frames
        .iter()
        .filter(|f| f.state != FrameState::Pending)
        .count();
    if kept < m.frames.len() {
        m.state = CaptureState::InProgress;
    }
    kept
}

/// The devices as the manifest records them, read once at the start.
struct Devices {
    directions: Vec<[f64; 3]>,
    dome: DomeRecord,
    camera: CameraRecord,
}

impl Devices {
    /// Asks the dome and the camera who they are, and configures the camera.
    fn open<C, D>(camera: &mut C, dome: &mut D, opts: &SessionOptions) -> Result<Self, SessionError>
    where
        C: Camera<Error = DeviceError> + ?Sized,
        D: Dome<Error = DeviceError> + ?Sized,
    {
        let setup = |e: DeviceError| device_error(&e, &opts.out, 0, 0);
        let identity = dome.identity().map_err(setup)?;
        let directions = dome.directions().map_err(setup)?;
        let caps = camera.capabilities().map_err(setup)?;
        let applied = camera
            .configure(&CameraSettings {
                exposure_ms: opts.exposure_ms,
                gain: opts.gain,
                pixel_format: opts.pixel_format,
                f_number: opts.f_number,
            })
            .map_err(|e| SessionError {
                kind: Some(e.kind),
                aborted: false,
                message: format!("{e}"),
            })?;
        // Near-light geometry, when the dome knows where its LEDs are and the
        // camera the width of its field.
        let geometry = match (
            dome.positions_mm().map_err(setup)?,
            camera.field_width_mm().map_err(setup)?,
        ) {
            (Some(p), Some(w)) if p.len() == identity.led_count && w > 0.0 => {
                Some(wedgelight_processing::dome::NearGeometry {
                    leds_mm: p
                        .iter()
                        .map(|q| Vec3::new(q[0] as f32, q[1] as f32, q[2] as f32))
                        .collect(),
                    image_width_mm: w,
                })
            }
            _ => None,
        };
        let dome = DomeRecord {
            spec: opts.dome_spec.clone(),
            model: identity.model.clone(),
            firmware: identity.firmware.clone(),
            led_count: identity.led_count,
            geometry,
        };
        let camera = CameraRecord {
            spec: opts.camera_spec.clone(),
            name: caps.name.clone(),
            width: applied.width,
            height: applied.height,
            pixel_format: applied.pixel_format.name().to_owned(),
            bits: applied.bits,
            exposure_ms_requested: opts.exposure_ms,
            exposure_ms_applied: applied.exposure_ms,
            auto_exposure: applied.auto_exposure,
            gain: applied.gain,
            gain_requested: Some(opts.gain),
            f_number: applied.f_number,
            f_number_requested: opts.f_number,
            // Sensor-linear for most cameras; sRGB for webcams. Recorded, so
            // that processing guesses nothing.
            transfer: Some(caps.transfer.name().to_owned()),
        };
        Ok(Self {
            directions,
            dome,
            camera,
        })
    }
}

/// The calibration to record with the capture, checked against the dome's
/// LEDs before anything is written: a wrong one must leave no folder behind.
fn check_calibration(
    opts: &SessionOptions,
    directions: &[[f64; 3]],
    events: &mut dyn FnMut(Event),
) -> Result<Option<LightCalibration>, SessionError> {
    let Some(path) = &opts.calibration else {
        return Ok(None);
    };
    let cal = LightCalibration::load(path).map_err(|e| folder_err(e.to_string()))?;
    let dirs: Vec<Vec3> = directions
        .iter()
        .map(|d| Vec3::new(d[0] as f32, d[1] as f32, d[2] as f32))
        .collect();
    let matched = cal.match_lights(&dirs);
    let used = matched.iter().flatten().count();
    if used < cal.lights.len() {
        return Err(folder_err(format!(
            "calibration {} has {} lights and only {used} match this dome's LEDs (within 1 degree); it belongs to another dome",
            path.display(),
            cal.lights.len()
        )));
    }
    let missing: Vec<usize> = matched
        .iter()
        .enumerate()
        .filter(|(_, m)| m.is_none())
        .map(|(i, _)| i)
        .collect();
    if !missing.is_empty() {
        events(Event::Warning(format!(
            "calibration {} has no entry for LEDs {missing:?} (they failed during calibration); processing will leave them out",
            path.display()
        )));
    }
    Ok(Some(cal))
}

/// Copies the calibration into the capture (it travels with it), adds the
/// metadata, and saves the manifest before the first frame.
fn record_start(
    manifest: &mut Manifest,
    opts: &SessionOptions,
    calibration: Option<&LightCalibration>,
) -> Result<(), SessionError> {
    let out = &opts.out;
    if let (Some(path), Some(cal)) = (&opts.calibration, calibration) {
        let text = cal.to_json();
        let copy = out.join(capture::CALIBRATION_NAME);
        capture::write_atomic(&copy, text.as_bytes())
            .map_err(|e| folder_err(format!("cannot write {}: {e}", copy.display())))?;
        manifest.calibration = Some(CalibrationRecord {
            source: path.display().to_string(),
            file: capture::CALIBRATION_NAME.into(),
            sha256: capture::sha256_hex(text.as_bytes()),
        });
    }
    manifest.metadata.extend(opts.metadata.clone());
    manifest
        .write(out)
        .map_err(|e| folder_err(format!("cannot save the manifest: {e}")))
}

/// Runs a capture session against any dome and camera.
pub fn run<C, D>(
    camera: &mut C,
    dome: &mut D,
    opts: &SessionOptions,
    control: &Control,
    events: &mut dyn FnMut(Event),
) -> Result<Summary, SessionError>
where
    C: Camera<Error = DeviceError> + ?Sized,
    D: Dome<Error = DeviceError> + ?Sized,
{
    let t0 = Instant::now();
    let devices = Devices::open(camera, dome, opts)?;
    let calibration = check_calibration(opts, &devices.directions, events)?;
    let (mut manifest, kept) = prepare(opts, &devices, events)?;
    record_start(&mut manifest, opts, calibration.as_ref())?;
    let total = manifest.frames.len();
    let pending: Vec<usize> = manifest
        .frames
        .iter()
        .filter(|f| f.state == FrameState::Pending)
        .map(|f| f.led)
        .collect();
    events(Event::Started { total, done: kept });
    let mut leds = LedLoop {
        opts,
        control,
        tally: Tally {
            total,
            kept,
            done: kept,
            taken: 0,
            sent: 0,
            t_loop: Instant::now(),
        },
        dark_mean: 0.0,
        lit_signals: Vec::new(),
        warnings: Vec::new(),
    };
    // A dark frame first: the reference for spotting LEDs that give no light.
    if !pending.is_empty() {
        leds.dark_mean = leds
            .dark_frame(camera, dome, events)
            .map_err(|e| device_error(&e, &opts.out, kept, total))?;
    }
    leds.lit_signals = manifest
        .frames
        .iter()
        .filter(|f| f.state == FrameState::Ok)
        .filter_map(|f| f.mean_level.map(|m| m - leds.dark_mean))
        .collect();
    let writer = FrameWriter::start(&opts.out, manifest)?;
    leds.tally.t_loop = Instant::now();
    let outcome = leds.run(camera, dome, &writer, &pending, events);
    let manifest = leds.finish(writer, outcome, events)?;
    complete(manifest, leds, t0)
}

/// Frames counted as the writer acknowledges them.
struct Tally {
    total: usize,
    /// Frames kept from before (verified).
    kept: usize,
    /// Complete, of `total`.
    done: usize,
    /// Saved in this run.
    taken: usize,
    /// Handed to the writer in this run.
    sent: usize,
    /// When the LED loop began, for the ETA.
    t_loop: Instant,
}

impl Tally {
    /// Counts one acknowledgement of the writer and reports the frame saved.
    fn ack(&mut self, ack: Ack, events: &mut dyn FnMut(Event)) -> Result<(), SessionError> {
        let (led, state) = ack.map_err(folder_err)?;
        self.done += 1;
        self.taken += 1;
        let per_frame = self.t_loop.elapsed().as_secs_f64() / self.taken as f64;
        let eta_s = Some(per_frame * (self.total - self.done) as f64);
        events(Event::Saved {
            led,
            state,
            done: self.done,
            total: self.total,
            eta_s,
        });
        Ok(())
    }
}

/// The writer thread and its two queues: frames in (bounded, so that a
/// slow disk holds the capture back rather than filling memory), answers out.
struct FrameWriter {
    jobs: mpsc::SyncSender<Job>,
    acks: mpsc::Receiver<Ack>,
    thread: std::thread::JoinHandle<Manifest>,
}

impl FrameWriter {
    fn start(out: &Path, manifest: Manifest) -> Result<Self, SessionError> {
        let (job_tx, job_rx) = mpsc::sync_channel::<Job>(4);
        let (ack_tx, ack_rx) = mpsc::channel::<Ack>();
        let dir = out.to_path_buf();
        let thread = std::thread::Builder::new()
            .name("capture-writer".into())
            .spawn(move || writer(&dir, manifest, job_rx, ack_tx))
            .map_err(|e| folder_err(format!("cannot start the frame writer: {e}")))?;
        Ok(Self {
            jobs: job_tx,
            acks: ack_rx,
            thread,
        })
    }
}

/// The LED loop's state between its steps.
struct LedLoop<'a> {
    opts: &'a SessionOptions,
    control: &'a Control,
    tally: Tally,
    /// Mean of the dark frame, fraction of full scale.
    dark_mean: f64,
    /// Signals above the dark frame of the lit frames so far.
    lit_signals: Vec<f64>,
    warnings: Vec<String>,
}

/// What one LED's turn came to.
enum Turn {
    /// Handed to the writer.
    Sent,
    /// The writer has stopped (it failed; its answer says why).
    WriterGone,
}

impl LedLoop<'_> {
    /// The dark frame's mean level, with every LED off.
    fn dark_frame<C, D>(
        &self,
        camera: &mut C,
        dome: &mut D,
        events: &mut dyn FnMut(Event),
    ) -> Result<f64, DeviceError>
    where
        C: Camera<Error = DeviceError> + ?Sized,
        D: Dome<Error = DeviceError> + ?Sized,
    {
        dome.all_off()?;
        let dark = CaptureRequest {
            led: None,
            level: 0,
        };
        let frame = take_frame(
            camera,
            &dark,
            self.opts.frame_attempts,
            &self.opts.camera_spec,
            self.control,
            &mut |w| {
                events(Event::Warning(w));
            },
        )?;
        Ok(frame.mean_fraction())
    }

    /// Every pending LED in turn, until one fails, the writer stops or the
    /// session is aborted.
    fn run<C, D>(
        &mut self,
        camera: &mut C,
        dome: &mut D,
        writer: &FrameWriter,
        pending: &[usize],
        events: &mut dyn FnMut(Event),
    ) -> Result<(), Stop>
    where
        C: Camera<Error = DeviceError> + ?Sized,
        D: Dome<Error = DeviceError> + ?Sized,
    {
        for &led in pending {
            // Acknowledge what the writer has finished.
            while let Ok(ack) = writer.acks.try_recv() {
                self.tally.ack(ack, events).map_err(Stop::Session)?;
            }
            if self.control.is_paused() {
                self.pause(writer, events).map_err(Stop::Session)?;
            }
            if self.control.is_aborted() {
                return Err(Stop::Aborted);
            }
            match self.one_led(camera, dome, writer, led, events)? {
                Turn::Sent => self.tally.sent += 1,
                Turn::WriterGone => break,
            }
        }
        Ok(())
    }

    /// Paused means everything taken so far is saved: waits for the writer,
    /// then for the resume (or an abort).
    fn pause(
        &mut self,
        writer: &FrameWriter,
        events: &mut dyn FnMut(Event),
    ) -> Result<(), SessionError> {
        while self.tally.taken < self.tally.sent {
            let Ok(ack) = writer.acks.recv() else { break };
            self.tally.ack(ack, events)?;
        }
        events(Event::Paused);
        while self.control.is_paused() && !self.control.is_aborted() {
            std::thread::sleep(Duration::from_millis(20));
        }
        events(Event::Resumed);
        Ok(())
    }

    /// Light, settle, capture, switch off, and hand the frame to the writer.
    fn one_led<C, D>(
        &mut self,
        camera: &mut C,
        dome: &mut D,
        writer: &FrameWriter,
        led: usize,
        events: &mut dyn FnMut(Event),
    ) -> Result<Turn, Stop>
    where
        C: Camera<Error = DeviceError> + ?Sized,
        D: Dome<Error = DeviceError> + ?Sized,
    {
        match dome.light(led, self.opts.level) {
            Ok(()) => {}
            Err(e) if e.led_fault.is_some() => {
                let note = e.message.clone();
                self.warnings
                    .push(format!("LED {led} is faulty and was skipped ({note})"));
                events(Event::Warning(format!(
                    "LED {led} is faulty and was skipped"
                )));
                return Ok(match writer.jobs.send(Job::Faulty { led, note }) {
                    Ok(()) => Turn::Sent,
                    Err(_) => Turn::WriterGone,
                });
            }
            Err(e) => return Err(Stop::Device(e)),
        }
        events(Event::Lit { led });
        if self.opts.settle_ms > 0 {
            std::thread::sleep(Duration::from_millis(self.opts.settle_ms));
        }
        let request = CaptureRequest {
            led: Some(led),
            level: self.opts.level,
        };
        let frame = take_frame(
            camera,
            &request,
            self.opts.frame_attempts,
            &self.opts.camera_spec,
            self.control,
            &mut |w| {
                events(Event::Warning(w));
            },
        );
        let off = dome.all_off();
        let frame = match frame {
            Ok(f) => f,
            Err(_) if self.control.is_aborted() => return Err(Stop::Aborted),
            Err(e) => return Err(Stop::Device(e)),
        };
        off.map_err(Stop::Device)?;
        let job = self.judge(led, frame, events);
        Ok(match writer.jobs.send(job) {
            Ok(()) => Turn::Sent,
            Err(_) => Turn::WriterGone,
        })
    }

    /// Ok, or dark when the LED gave no light: its signal above the dark
    /// frame against the typical lit frame's.
    fn judge(&mut self, led: usize, frame: Frame, events: &mut dyn FnMut(Event)) -> Job {
        let mean_level = frame.mean_fraction();
        let signal = mean_level - self.dark_mean;
        let typical = median(&self.lit_signals);
        let is_dark = match typical {
            Some(t) if self.lit_signals.len() >= 3 => signal < DARK_SHARE * t,
            _ => signal < DARK_FLOOR,
        };
        let (state, note) = if is_dark {
            self.warnings.push(format!("LED {led} gave no light (its frame is as dark as the dark frame); it is left out of processing"));
            events(Event::Warning(format!("LED {led} gave no light")));
            (
                FrameState::Dark,
                Some(format!(
                    "signal {signal:.5} of full scale above the dark frame"
                )),
            )
        } else {
            self.lit_signals.push(signal);
            (FrameState::Ok, None)
        };
        Job::Frame {
            led,
            frame,
            mean_level,
            state,
            note,
        }
    }

    /// Lets the writer finish what it was given (even after a failure),
    /// counts its last answers, and turns how the loop stopped into the
    /// session's error.
    fn finish(
        &mut self,
        writer: FrameWriter,
        mut outcome: Result<(), Stop>,
        events: &mut dyn FnMut(Event),
    ) -> Result<Manifest, SessionError> {
        let FrameWriter { jobs, acks, thread } = writer;
        drop(jobs);
        let joined = thread.join();
        for ack in acks.try_iter() {
            if let Err(e) = self.tally.ack(ack, events) {
                if outcome.is_ok() {
                    outcome = Err(Stop::Session(e));
                }
            }
        }
        let out = &self.opts.out;
        let Ok(manifest) = joined else {
            return Err(folder_err(format!(
                "the frame writer failed; the frames saved so far in {} are intact; run the same command with --resume",
                out.display()
            )));
        };
        // Counted now that the writer has saved everything it was handed.
        let (done, total) = (self.tally.done, self.tally.total);
        match outcome {
            Ok(()) => Ok(manifest),
            Err(Stop::Device(e)) => Err(device_error(&e, out, done, total)),
            Err(Stop::Session(e)) => Err(e),
            Err(Stop::Aborted) => Err(SessionError {
                kind: None,
                aborted: true,
                message: format!(
                    "the capture was aborted; {done} of {total} frames are saved in {}; run the same command with --resume to finish it",
                    out.display()
                ),
            }),
        }
    }
}

/// Marks a capture with every frame taken complete and writes its light
/// file; refuses one with frames still missing.
fn complete(
    mut manifest: Manifest,
    leds: LedLoop<'_>,
    t0: Instant,
) -> Result<Summary, SessionError> {
    let out = &leds.opts.out;
    let mut warnings = leds.warnings;
    let (ok, _, _, left) = manifest.counts();
    if left > 0 {
        return Err(folder_err(format!(
            "{left} frames are still missing in {}; run the same command with --resume",
            out.display()
        )));
    }
    manifest.state = CaptureState::Complete;
    manifest
        .write_lp(out)
        .map_err(|e| folder_err(e.to_string()))?;
    manifest
        .write(out)
        .map_err(|e| folder_err(format!("cannot save the manifest: {e}")))?;
    if ok < 3 {
        warnings.push(format!(
            "only {ok} LEDs gave usable frames; photometric stereo needs at least 3"
        ));
    }
    let leds_in = |state: FrameState| -> Vec<usize> {
        manifest
            .frames
            .iter()
            .filter(|f| f.state == state)
            .map(|f| f.led)
            .collect()
    };
    Ok(Summary {
        folder: out.clone(),
        total: leds.tally.total,
        taken: leds.tally.taken,
        kept: leds.tally.kept,
        dark_leds: leds_in(FrameState::Dark),
        faulty_leds: leds_in(FrameState::Faulty),
        warnings,
        elapsed_s: t0.elapsed().as_secs_f64(),
    })
}

/// Takes one frame, again when the camera gives a short one or fails in a
/// way that a retry may mend (lost packets, a late frame), up to `attempts`
/// tries; no further try once the session is aborted. A failure keeps the
/// kind of the last error; `warn` hears of each retake.
pub fn take_frame<C>(
    camera: &mut C,
    request: &CaptureRequest,
    attempts: u32,
    device: &str,
    control: &Control,
    warn: &mut dyn FnMut(String),
) -> Result<Frame, DeviceError>
where
    C: Camera<Error = DeviceError> + ?Sized,
{
    let what = request
        .led
        .map_or_else(|| "the dark frame".to_owned(), |l| format!("LED {l}"));
    let attempts = attempts.max(1);
    let mut last = None;
    for _ in 0..attempts {
        if control.is_aborted() {
            break;
        }
        let e = match camera.capture(request) {
            Ok(f) if f.is_consistent() => return Ok(f),
            Ok(f) => DeviceError::new(
                ErrorKind::Corrupt,
                device,
                format!(
                    "the camera sent a short frame ({} samples for {}x{} {})",
                    f.data.len(),
                    f.width,
                    f.height,
                    f.format.name()
                ),
            ),
            Err(e) if e.kind.is_transient() => e,
            Err(e) => return Err(e),
        };
        warn(format!("{e}; taking the frame of {what} again"));
        last = Some(e);
    }
    Err(match last {
        Some(e) => DeviceError::new(
            e.kind,
            device,
            format!(
                "no good frame of {what} in {attempts} tries (the last: {})",
                e.message
            ),
        ),
        None => DeviceError::new(ErrorKind::Other, device, "the capture was aborted"),
    })
}

fn median(v: &[f64]) -> Option<f64> {
    wedgelight_processing::stats::median_in_place(&mut v.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc::channel;
    use wedgelight_hal::sim::{DomeFaults, GreyCard, SimBench, SimCameraConfig};

    fn bench_devices(
        leds: usize,
    ) -> (wedgelight_hal::sim::SimCamera, wedgelight_hal::sim::SimDome) {
        let bench = SimBench::new();
        let dirs = wedgelight_hal::geodesic::hemisphere(leds);
        let dome = bench.dome(dirs.clone(), DomeFaults::default());
        let scene = Arc::new(GreyCard {
            width: 16,
            height: 12,
            directions: dirs,
            albedo: 0.5,
        });
        // `realtime` with 2 ms exposures: slow enough to pause mid-way.
        let camera = bench.camera(
            scene,
            SimCameraConfig {
                realtime: true,
                ..SimCameraConfig::default()
            },
        );
        (camera, dome)
    }

    #[test]
    fn pause_holds_the_capture_and_abort_keeps_what_was_saved() {
        let dir = tempfile::tempdir().expect("tmp");
        let out = dir.path().join("cap");
        let opts = SessionOptions {
            out: out.clone(),
            exposure_ms: Some(2.0),
            ..SessionOptions::default()
        };
        let control = Control::new();
        let (tx, rx) = channel();
        let worker = {
            let control = Arc::clone(&control);
            let opts = opts.clone();
            std::thread::spawn(move || {
                let (mut cam, mut dome) = bench_devices(64);
                run(&mut cam, &mut dome, &opts, &control, &mut |e| {
                    let _ = tx.send(e);
                })
            })
        };
        // Pause after 10 frames are saved.
        let mut saved = 0;
        while saved < 10 {
            if let Ok(Event::Saved { done, .. }) = rx.recv() {
                saved = done;
            }
        }
        control.pause();
        let mut paused = false;
        for e in rx.iter() {
            if e == Event::Paused {
                paused = true;
                break;
            }
        }
        assert!(paused);
        let held = Manifest::read(&out).expect("manifest").counts().0;
        std::thread::sleep(Duration::from_millis(200));
        let still = Manifest::read(&out).expect("manifest").counts().0;
        assert_eq!(held, still, "no frame is taken while paused");
        assert!(held < 64);
        control.abort();
        let err = worker.join().expect("thread").expect_err("aborted");
        assert!(err.aborted);
        assert!(err.message.contains("--resume"), "{}", err.message);
        let m = Manifest::read(&out).expect("manifest");
        let (ok, _, _, pending) = m.counts();
        assert!(ok >= 10 && pending > 0);
        for led in m.usable_leds() {
            m.verify_frame(&out, led).expect("verified");
        }
        // Resume finishes it, retaking nothing already saved.
        let (mut cam, mut dome) = bench_devices(64);
        let resumed = SessionOptions {
            resume: true,
            ..opts
        };
        let s = run(
            &mut cam,
            &mut dome,
            &resumed,
            &Control::default(),
            &mut |_| {},
        )
        .expect("resume");
        assert_eq!((s.kept, s.taken), (ok, 64 - ok));
    }

    #[test]
    fn eta_is_reported_and_shrinks() {
        let dir = tempfile::tempdir().expect("tmp");
        let opts = SessionOptions {
            out: dir.path().join("cap"),
            exposure_ms: Some(2.0),
            ..SessionOptions::default()
        };
        let (mut cam, mut dome) = bench_devices(32);
        let mut etas = Vec::new();
        run(&mut cam, &mut dome, &opts, &Control::default(), &mut |e| {
            if let Event::Saved { eta_s: Some(t), .. } = e {
                etas.push(t);
            }
        })
        .expect("capture");
        assert_eq!(etas.len(), 32);
        assert!(etas[0] > etas[31] && etas[31] == 0.0, "{etas:?}");
    }

    #[test]
    fn resume_refuses_other_devices() {
        let dir = tempfile::tempdir().expect("tmp");
        let out = dir.path().join("cap");
        let opts = SessionOptions {
            out: out.clone(),
            ..SessionOptions::default()
        };
        let (mut cam, mut dome) = bench_devices(16);
        run(&mut cam, &mut dome, &opts, &Control::default(), &mut |_| {}).expect("capture");
        let (mut cam, mut dome) = bench_devices(20);
        let resumed = SessionOptions {
            resume: true,
            ..opts
        };
        let e = run(
            &mut cam,
            &mut dome,
            &resumed,
            &Control::default(),
            &mut |_| {},
        )
        .expect_err("other dome");
        assert!(e.message.contains("cannot resume"), "{}", e.message);
    }
}

//! The tethered-camera backend (`gphoto2:MODEL`, `gphoto2:first`): DSLR and
//! mirrorless cameras over USB (PTP), through libgphoto2. No gphoto2 type
//! appears in a public signature.
//!
//! libgphoto2 (`libgphoto2.so.6`, Debian's and Ubuntu's package
//! `libgphoto2-6`) is opened at run time (module `ffi`), so that a build
//! needs no `-dev` package; without it there are no tethered cameras, and
//! opening one says what to install ([`library_status`]).
//!
//! Settings go through the camera's own configuration widgets, whose names
//! differ by maker; each setting tries the names libgphoto2's drivers use:
//! - exposure mode to manual (`autoexposuremode`, `expprogram`), focus to
//!   manual (`focusmode`), where the camera lets software set them; a mode
//!   dial that is not on M is refused with the fix;
//! - shutter speed (`shutterspeed`, `shutterspeed2`), the nearest choice;
//! - ISO (`iso`): gain 1 is the lowest ISO, gain 2 twice it, and so on;
//! - aperture (`aperture`, `f-number`, `fnumber`), the nearest choice;
//! - RAW files (`imageformat`, `imagequality`) into the camera's RAM
//!   (`capturetarget`).
//!
//! Each frame is one capture, downloaded and deleted from the camera, with
//! a bounded wait. RAW files are decoded by the app's [`FileDecoder`]
//! (`processing`'s RAW path); without one, JPEG through the sRGB curve.

mod ffi;

use std::ffi::c_int;
use std::panic::AssertUnwindSafe;
use std::sync::{mpsc, Arc, Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant};

use crate::camera::{
    AppliedSettings, Camera, CameraCapabilities, CameraSettings, CaptureRequest, DecodedFile,
    FileDecoder, Frame, FrameData, FrameMeta, PixelFormat,
};
use crate::dynlib::LoadError;
use crate::error::{DeviceError, ErrorKind, ErrorType};
use crate::spec::CameraInfo;

/// How long one capture and download may take beyond its exposure.
const CAPTURE_SLACK: Duration = Duration::from_secs(20);
/// How long a configuration read or write may take.
const CONFIG_WAIT: Duration = Duration::from_secs(10);

const MODE_KEYS: [&str; 3] = ["autoexposuremode", "expprogram", "exposureprogram"];
const MANUAL_MODES: [&str; 3] = ["manual", "m", "m (manual)"];
const FOCUS_KEYS: [&str; 2] = ["focusmode", "focusmode2"];
const MANUAL_FOCUS: [&str; 3] = ["manual", "mf", "manual focus"];
const SHUTTER_KEYS: [&str; 3] = ["shutterspeed", "shutterspeed2", "eosshutterspeed"];
const ISO_KEYS: [&str; 2] = ["iso", "isospeed"];
const APERTURE_KEYS: [&str; 3] = ["aperture", "f-number", "fnumber"];
const FORMAT_KEYS: [&str; 2] = ["imageformat", "imagequality"];

// Bounded waits. libgphoto2's calls block, and a driver waiting on a camera
// that stopped answering may block for minutes (or for good); its USB
// timeouts bound single transfers, not a call. So every call runs on one
// worker thread and the caller waits for it at most its deadline: that bound
// holds whatever the driver does. One thread, because libgphoto2 allows one
// call at a time per camera and shares state (its driver and port lists)
// between cameras; a late call keeps the worker, and the calls after it
// queue behind it, as the camera itself would make them. Each context also
// has a cancel function that answers "cancel" once the deadline has passed,
// so that a late call gives up at the driver's next check rather than hold
// the worker, and a call whose caller gave up before it started is skipped.

type Job = Box<dyn FnOnce() + Send>;

/// The worker thread's queue; `None` if the thread could not be started.
fn worker() -> Option<&'static mpsc::Sender<Job>> {
    static WORKER: OnceLock<Option<mpsc::Sender<Job>>> = OnceLock::new();
    WORKER
        .get_or_init(|| {
            let (tx, rx) = mpsc::channel::<Job>();
            std::thread::Builder::new()
                .name("gphoto2".into())
                .spawn(move || {
                    for job in rx {
                        // A panicking call must not take the worker with it;
                        // its caller sees its channel close.
                        let _ = std::panic::catch_unwind(AssertUnwindSafe(job));
                    }
                })
                .ok()?;
            Some(tx)
        })
        .as_ref()
}

/// Runs `job` on the worker, handing it the caller's deadline, and waits
/// for it at most `wait`: `None` when it is late (it goes on, its result is
/// dropped on the worker), or when its deadline passed before it started
/// (it is skipped).
fn on_worker<T: Send + 'static>(
    wait: Duration,
    job: impl FnOnce(Instant) -> T + Send + 'static,
) -> Option<T> {
    let deadline = Instant::now() + wait;
    let (tx, rx) = mpsc::sync_channel(1);
    worker()?
        .send(Box::new(move || {
            if Instant::now() < deadline {
                let _ = tx.send(job(deadline));
            }
        }))
        .ok()?;
    rx.recv_timeout(deadline.saturating_duration_since(Instant::now()))
        .ok()
}

/// Runs `drop` of `value` on the worker, without waiting: after the calls
/// queued before it, and never beside one.
fn drop_on_worker<T: Send + 'static>(value: T) {
    if let Some(worker) = worker() {
        // If the worker is gone, the value comes back and drops here.
        let _ = worker.send(Box::new(move || drop(value)));
    }
}

/// A call cancelled at its deadline counts as late.
fn in_time<T>(r: Option<Result<T, ffi::GpError>>) -> Option<Result<T, ffi::GpError>> {
    match r {
        Some(Err(e)) if e.cancelled() => None,
        r => r,
    }
}

/// What to tell a person whose machine lacks libgphoto2.
fn not_installed(e: &LoadError) -> String {
    format!("libgphoto2 is not installed on this machine (install the package libgphoto2-6; {e})")
}

/// `Ok` when libgphoto2 loads (tethered cameras can be used), else one
/// sentence saying what to install.
pub fn library_status() -> Result<(), String> {
    ffi::library().map(drop).map_err(not_installed)
}

/// The attached cameras as (model, port); `None` when libgphoto2 is
/// missing or detection timed out.
fn detect() -> Option<Result<Vec<(String, String)>, ffi::GpError>> {
    let gp = ffi::library().ok()?;
    in_time(on_worker(CONFIG_WAIT, move |deadline| {
        let context = ffi::Context::new(gp)?;
        context.set_deadline(Some(deadline));
        context.autodetect()
    }))
}

/// The cameras libgphoto2 detects; empty when there are none (or when
/// libgphoto2 is not installed: see [`library_status`]).
#[must_use]
pub fn list_cameras() -> Vec<CameraInfo> {
    match detect() {
        Some(Ok(list)) => list
            .into_iter()
            .map(|(model, port)| CameraInfo {
                spec: format!("gphoto2:{model}"),
                backend: "gphoto2".into(),
                name: model,
                description: format!("tethered on {port}"),
            })
            .collect(),
        _ => Vec::new(),
    }
}

/// Parses a shutter-speed choice (`1/125`, `0.5`, `30"`, `2s`) into ms.
fn shutter_ms(choice: &str) -> Option<f64> {
    let t = choice.trim().trim_end_matches(['"', 's']).trim();
    let seconds = match t.split_once('/') {
        Some((a, b)) => a.trim().parse::<f64>().ok()? / b.trim().parse::<f64>().ok()?,
        None => t.parse::<f64>().ok()?,
    };
    (seconds.is_finite() && seconds > 0.0).then_some(seconds * 1000.0)
}

/// Parses an aperture choice (`5.6`, `f/5.6`, `F5.6`).
fn f_number(choice: &str) -> Option<f64> {
    let t = choice
        .trim()
        .trim_start_matches(['f', 'F'])
        .trim_start_matches('/');
    t.parse::<f64>().ok().filter(|f| *f > 0.0)
}

/// Parses an ISO choice (`100`; not `Auto`).
fn iso(choice: &str) -> Option<f64> {
    choice.trim().parse::<f64>().ok().filter(|v| *v > 0.0)
}

/// The least and greatest value among the choices that have one.
fn span(choices: &[String], value: fn(&str) -> Option<f64>) -> Option<(f64, f64)> {
    choices
        .iter()
        .filter_map(|c| value(c))
        .fold(None, |acc, v| {
            Some(acc.map_or((v, v), |(lo, hi): (f64, f64)| (lo.min(v), hi.max(v))))
        })
}

/// The choice whose value is nearest `want` on a log scale.
fn nearest(choices: &[String], want: f64, value: fn(&str) -> Option<f64>) -> Option<(&str, f64)> {
    choices
        .iter()
        .filter_map(|c| value(c).map(|v| (c.as_str(), v)))
        .min_by(|a, b| (a.1 / want).ln().abs().total_cmp(&(b.1 / want).ln().abs()))
}

/// The choice meaning RAW alone (not RAW + JPEG).
fn raw_choice(choices: &[String]) -> Option<&str> {
    choices.iter().map(String::as_str).find(|c| {
        let l = c.to_ascii_lowercase();
        (l.contains("raw") || l.contains("nef") || l.contains("arw")) && !l.contains('+')
    })
}

/// Linearises an 8-bit sRGB JPEG into left-aligned 16-bit samples.
fn jpeg_linear(bytes: &[u8]) -> Result<DecodedFile, String> {
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Jpeg)
        .map_err(|e| format!("the camera sent a JPEG that does not decode ({e})"))?
        .to_rgb8();
    let lut: Vec<u16> = (0..256)
        .map(|c| {
            let v = f64::from(c) / 255.0;
            let lin = if v <= 0.04045 {
                v / 12.92
            } else {
                ((v + 0.055) / 1.055).powf(2.4)
            };
            (lin * 65535.0).round() as u16
        })
        .collect();
    let (w, h) = img.dimensions();
    Ok(DecodedFile {
        width: w,
        height: h,
        format: PixelFormat::Rgb16,
        bits: 16,
        data: FrameData::U16(
            img.into_raw()
                .iter()
                .map(|&c| lut[usize::from(c)])
                .collect(),
        ),
    })
}

/// The opened camera, shared with the worker's calls and dropped on the
/// worker (closing a camera is a libgphoto2 call like any other).
struct OnWorker(Option<Arc<Mutex<ffi::Camera>>>);

impl OnWorker {
    /// Runs `call` on the camera on the worker, waiting at most `wait`
    /// (`None`: late).
    fn call<R: Send + 'static>(
        &self,
        wait: Duration,
        call: impl FnOnce(&ffi::Camera) -> R + Send + 'static,
    ) -> Option<R> {
        let camera = Arc::clone(self.0.as_ref()?);
        on_worker(wait, move |deadline| {
            let camera = camera.lock().unwrap_or_else(PoisonError::into_inner);
            camera.context().set_deadline(Some(deadline));
            call(&camera)
        })
    }
}

impl Drop for OnWorker {
    fn drop(&mut self) {
        if let Some(camera) = self.0.take() {
            drop_on_worker(camera);
        }
    }
}

/// An opened tethered camera.
pub struct TetheredCamera {
    device: String,
    camera: OnWorker,
    files: Option<FileDecoder>,
    caps: CameraCapabilities,
    applied: AppliedSettings,
    /// The lowest ISO the camera offers: gain 1.
    base_iso: Option<f64>,
    sequence: u64,
}

impl std::fmt::Debug for TetheredCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TetheredCamera")
            .field("device", &self.device)
            .field("caps", &self.caps)
            .finish_non_exhaustive()
    }
}

/// The kind of a libgphoto2 result code.
fn gp_kind(code: c_int) -> ErrorKind {
    match code {
        ffi::GP_ERROR_TIMEOUT => ErrorKind::Timeout,
        // Another program (a desktop's automounter) holds the camera.
        ffi::GP_ERROR_CAMERA_BUSY | ffi::GP_ERROR_IO_USB_CLAIM | ffi::GP_ERROR_IO_LOCK => {
            ErrorKind::Busy
        }
        ffi::GP_ERROR_IO_USB_FIND | ffi::GP_ERROR_MODEL_NOT_FOUND | ffi::GP_ERROR_UNKNOWN_PORT => {
            ErrorKind::Disconnected
        }
        ffi::GP_ERROR_CORRUPTED_DATA => ErrorKind::Corrupt,
        ffi::GP_ERROR_IO
        | ffi::GP_ERROR_IO_READ
        | ffi::GP_ERROR_IO_WRITE
        | ffi::GP_ERROR_IO_USB_CLEAR_HALT
        | ffi::GP_ERROR_IO_UPDATE => ErrorKind::Io,
        ffi::GP_ERROR_NOT_SUPPORTED | ffi::GP_ERROR_BAD_PARAMETERS => {
            ErrorKind::InvalidConfiguration
        }
        _ => ErrorKind::Other,
    }
}

impl TetheredCamera {
    /// Opens camera `model` (as libgphoto2 names it), or the first detected.
    pub fn open(model: Option<&str>, files: Option<FileDecoder>) -> Result<Self, DeviceError> {
        let device = format!("gphoto2:{}", model.unwrap_or("first"));
        let gp = ffi::library()
            .map_err(|e| DeviceError::new(ErrorKind::Unsupported, &device, not_installed(e)))?;
        let none_found = |why: String| {
            DeviceError::new(
                ErrorKind::Disconnected,
                &device,
                format!("no camera was found ({why}); connect it by USB, switch it on, and close any program that mounts it"),
            )
        };
        let opened = match model {
            None => in_time(on_worker(CONFIG_WAIT, move |deadline| {
                let context = ffi::Context::new(gp)?;
                context.set_deadline(Some(deadline));
                let camera = ffi::Camera::autodetected(context)?;
                let name = camera.model().unwrap_or_default();
                Ok((camera, name))
            })),
            Some(m) => {
                let listed = detect()
                    .ok_or_else(|| none_found("detection timed out".into()))?
                    .map_err(|e| none_found(e.to_string()))?;
                let Some((model, port)) = listed
                    .into_iter()
                    .find(|(model, _)| model.eq_ignore_ascii_case(m))
                else {
                    return Err(none_found(format!("none named `{m}` is attached")));
                };
                in_time(on_worker(CONFIG_WAIT, move |deadline| {
                    let context = ffi::Context::new(gp)?;
                    context.set_deadline(Some(deadline));
                    let camera = ffi::Camera::at(context, &model, &port)?;
                    let name = camera.model().unwrap_or(model);
                    Ok((camera, name))
                }))
            }
        };
        let (camera, name) = opened
            .ok_or_else(|| none_found("opening timed out".into()))?
            .map_err(|e| none_found(e.to_string()))?;
        let caps = CameraCapabilities {
            name,
            // Learnt from the first frame, in `configure`.
            width: 0,
            height: 0,
            formats: vec![PixelFormat::Rgb16],
            sensor_bits: 16,
            exposure_ms_range: None,
            gain_range: None,
            transfer: crate::camera::SampleTransfer::Linear,
        };
        let applied = AppliedSettings {
            exposure_ms: None,
            auto_exposure: true,
            gain: 1.0,
            pixel_format: PixelFormat::Rgb16,
            width: 0,
            height: 0,
            bits: 16,
            f_number: None,
        };
        let mut cam = Self {
            device,
            camera: OnWorker(Some(Arc::new(Mutex::new(camera)))),
            files,
            caps,
            applied,
            base_iso: None,
            sequence: 0,
        };
        cam.learn_ranges();
        cam.prepare_files()?;
        Ok(cam)
    }

    fn fail(&self, kind: ErrorKind, message: impl Into<String>) -> DeviceError {
        DeviceError::new(kind, &self.device, message)
    }

    /// A libgphoto2 failure of `what`. An I/O error from a camera that is no
    /// longer detected is a pulled cable or a camera switched off.
    fn gp_fail(&self, what: &str, e: &ffi::GpError) -> DeviceError {
        let mut kind = gp_kind(e.code);
        if kind == ErrorKind::Io {
            let still_there = detect()
                .and_then(Result::ok)
                .is_some_and(|l| l.iter().any(|(model, _)| *model == self.caps.name));
            if !still_there {
                kind = ErrorKind::Disconnected;
            }
        }
        self.fail(kind, format!("{what}: {e}"))
    }

    /// A wait that ran out. libgphoto2 runs one call at a time, and the
    /// late one still holds the camera: it must be reopened.
    fn gone_quiet(&self, what: &str, waited: Duration) -> DeviceError {
        self.fail(
            ErrorKind::Disconnected,
            format!(
                "{what}: the camera did not answer within {} s; switch it off and on, then reconnect",
                waited.as_secs()
            ),
        )
    }

    /// The first of `keys` the camera has, as a menu.
    fn radio(&self, keys: &[&str]) -> Option<(String, ffi::Menu)> {
        let keys: Vec<String> = keys.iter().map(|k| (*k).to_owned()).collect();
        let found = self.camera.call(CONFIG_WAIT, move |camera| {
            keys.into_iter()
                .find_map(|k| camera.menu(&k).ok().flatten().map(|w| (k, w)))
        });
        found.flatten()
    }

    /// Sets menu `key` to `choice` and writes it to the camera.
    fn set(&self, key: &str, choice: &str) -> Result<(), DeviceError> {
        let (k, c) = (key.to_owned(), choice.to_owned());
        match self
            .camera
            .call(CONFIG_WAIT, move |camera| camera.set_menu(&k, &c))
        {
            None => Err(self.gone_quiet(&format!("setting {key}"), CONFIG_WAIT)),
            Some(Err((_, e))) if e.cancelled() => {
                Err(self.gone_quiet(&format!("setting {key}"), CONFIG_WAIT))
            }
            Some(Err((ffi::SetStep::Value, e))) => Err(self.fail(
                ErrorKind::InvalidConfiguration,
                format!("{key} = {choice}: {e}"),
            )),
            Some(Err((ffi::SetStep::Write, e))) => {
                Err(self.gp_fail(&format!("setting {key} to {choice}"), &e))
            }
            Some(Ok(())) => Ok(()),
        }
    }

    fn learn_ranges(&mut self) {
        if let Some((_, w)) = self.radio(&SHUTTER_KEYS) {
            self.caps.exposure_ms_range = span(&w.choices, shutter_ms);
        }
        if let Some((lo, hi)) = self
            .radio(&ISO_KEYS)
            .and_then(|(_, w)| span(&w.choices, iso))
        {
            self.base_iso = Some(lo);
            self.caps.gain_range = Some((1.0, hi / lo));
        }
    }

    /// RAW files (when they can be decoded) into the camera's RAM, and one
    /// frame to learn their size: a camera knows it only by taking one.
    fn prepare_files(&mut self) -> Result<(), DeviceError> {
        if let Some((key, w)) = self.radio(&["capturetarget"]) {
            if let Some(ram) = w
                .choices
                .iter()
                .find(|c| c.to_ascii_lowercase().contains("ram"))
            {
                self.set(&key, ram)?;
            }
        }
        if self.files.is_some() {
            if let Some((key, w)) = self.radio(&FORMAT_KEYS) {
                if let Some(raw) = raw_choice(&w.choices) {
                    self.set(&key, raw)?;
                }
            }
        }
        let probe = self.shoot()?;
        self.caps.width = probe.width;
        self.caps.height = probe.height;
        self.caps.formats = vec![probe.format];
        self.caps.sensor_bits = probe.bits;
        self.applied.width = probe.width;
        self.applied.height = probe.height;
        self.applied.pixel_format = probe.format;
        self.applied.bits = probe.bits;
        Ok(())
    }

    /// One capture into the camera's RAM, downloaded, deleted there and decoded.
    fn shoot(&self) -> Result<DecodedFile, DeviceError> {
        let wait = CAPTURE_SLACK
            + Duration::from_secs_f64(self.applied.exposure_ms.unwrap_or(1000.0) / 1000.0);
        let (folder, name) = match in_time(self.camera.call(wait, ffi::Camera::capture)) {
            None => return Err(self.gone_quiet("capturing", wait)),
            Some(Err(e)) => return Err(self.gp_fail("capturing", &e)),
            Some(Ok(p)) => p,
        };
        let (f, n) = (folder.clone(), name.clone());
        let downloaded = self.camera.call(wait, move |camera| {
            camera.download(&f, &n).map(|file| file.data())
        });
        let bytes = match in_time(downloaded) {
            None => return Err(self.gone_quiet(&format!("downloading {name}"), wait)),
            Some(Err(e)) => return Err(self.gp_fail(&format!("downloading {name}"), &e)),
            // A transfer cut short: taking the frame again may mend it.
            Some(Ok(Err(e))) => {
                return Err(self.fail(ErrorKind::Corrupt, format!("reading {name}: {e}")))
            }
            Some(Ok(Ok(b))) => b,
        };
        // The card or RAM must not fill up over 256 frames.
        let n = name.clone();
        let _ = self
            .camera
            .call(CONFIG_WAIT, move |camera| camera.delete(&folder, &n));
        let decoded = match &self.files {
            Some(decode) => decode(&bytes, &name),
            None if name.to_ascii_lowercase().ends_with(".jpg") => jpeg_linear(&bytes),
            None => Err(format!(
                "{name} is a RAW file and this program has no RAW decoder; set the camera to JPEG"
            )),
        };
        // A file that does not decode will not decode when taken again.
        decoded.map_err(|why| self.fail(ErrorKind::InvalidConfiguration, why))
    }
}

impl ErrorType for TetheredCamera {
    type Error = DeviceError;
}

impl Camera for TetheredCamera {
    fn capabilities(&self) -> Result<CameraCapabilities, DeviceError> {
        Ok(self.caps.clone())
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<AppliedSettings, DeviceError> {
        let delivered = self.applied.pixel_format;
        if let Some(f) = settings.pixel_format.filter(|f| *f != delivered) {
            return Err(self.fail(
                ErrorKind::InvalidConfiguration,
                format!(
                    "this camera's decoded frames are {}, not {}",
                    delivered.name(),
                    f.name()
                ),
            ));
        }
        // Manual exposure and focus for the whole capture.
        if let Some((key, w)) = self.radio(&MODE_KEYS) {
            let manual = w
                .choices
                .iter()
                .find(|c| MANUAL_MODES.contains(&c.to_ascii_lowercase().as_str()));
            let now_manual = MANUAL_MODES.contains(&w.choice.to_ascii_lowercase().as_str());
            match manual {
                Some(m) if !now_manual && !w.readonly => self.set(&key, m)?,
                _ if now_manual => {}
                _ => {
                    return Err(self.fail(
                        ErrorKind::InvalidConfiguration,
                        format!(
                            "the camera is in {} mode; turn its mode dial to M (manual)",
                            w.choice
                        ),
                    ))
                }
            }
        }
        if let Some((key, w)) = self.radio(&FOCUS_KEYS) {
            let mf = w
                .choices
                .iter()
                .find(|c| MANUAL_FOCUS.contains(&c.to_ascii_lowercase().as_str()));
            // Many lenses set focus with a switch that software cannot move.
            if let (Some(mf), false) = (mf, w.readonly) {
                let _ = self.set(&key, mf);
            }
        }
        match (settings.exposure_ms, self.radio(&SHUTTER_KEYS)) {
            (Some(ms), Some((key, w))) => {
                let Some((choice, got)) = nearest(&w.choices, ms, shutter_ms) else {
                    return Err(self.fail(
                        ErrorKind::InvalidConfiguration,
                        "the camera lists no shutter speeds",
                    ));
                };
                if let Some((lo, hi)) = self.caps.exposure_ms_range {
                    if ms < lo * 0.99 || ms > hi * 1.01 {
                        return Err(self.fail(
                            ErrorKind::InvalidConfiguration,
                            format!("exposure {ms} ms is outside the camera's {lo} to {hi} ms"),
                        ));
                    }
                }
                self.set(&key, choice)?;
                self.applied.exposure_ms = Some(got);
                self.applied.auto_exposure = false;
            }
            (Some(_), None) => {
                return Err(self.fail(
                    ErrorKind::InvalidConfiguration,
                    "the camera has no shutter-speed setting",
                ))
            }
            (None, shutter) => {
                // Manual mode: the shutter speed set on the camera stands.
                self.applied.exposure_ms = shutter.and_then(|(_, w)| shutter_ms(&w.choice));
                self.applied.auto_exposure = false;
            }
        }
        if !(settings.gain.is_finite() && settings.gain > 0.0) {
            return Err(self.fail(
                ErrorKind::InvalidConfiguration,
                format!("gain {} is not a positive factor", settings.gain),
            ));
        }
        if let Some((lo, hi)) = self.caps.gain_range {
            if settings.gain < lo * 0.99 || settings.gain > hi * 1.01 {
                return Err(self.fail(
                    ErrorKind::InvalidConfiguration,
                    format!(
                        "gain {} is outside the camera's {lo} to {hi:.1} (ISO {} to {})",
                        settings.gain,
                        self.base_iso.unwrap_or(0.0) * lo,
                        self.base_iso.unwrap_or(0.0) * hi
                    ),
                ));
            }
        }
        if let (Some(base), Some((key, w))) = (self.base_iso, self.radio(&ISO_KEYS)) {
            if let Some((choice, got)) = nearest(&w.choices, base * settings.gain, iso) {
                self.set(&key, choice)?;
                self.applied.gain = got / base;
            }
        } else if (settings.gain - 1.0).abs() > 1e-9 {
            return Err(self.fail(
                ErrorKind::InvalidConfiguration,
                "the camera has no ISO setting; ask for gain 1",
            ));
        }
        if let Some(want) = settings.f_number {
            let Some((key, w)) = self.radio(&APERTURE_KEYS) else {
                return Err(self.fail(
                    ErrorKind::InvalidConfiguration,
                    "the camera cannot set its aperture (a manual lens?); set it on the lens and leave --f-number out",
                ));
            };
            let Some((choice, got)) = nearest(&w.choices, want, f_number) else {
                return Err(self.fail(
                    ErrorKind::InvalidConfiguration,
                    "the camera lists no apertures",
                ));
            };
            self.set(&key, choice)?;
            self.applied.f_number = Some(got);
        } else {
            self.applied.f_number = self
                .radio(&APERTURE_KEYS)
                .and_then(|(_, w)| f_number(&w.choice));
        }
        Ok(self.applied)
    }

    fn capture(&mut self, request: &CaptureRequest) -> Result<Frame, DeviceError> {
        let d = self.shoot()?;
        let frame = Frame {
            width: d.width,
            height: d.height,
            format: d.format,
            bits: d.bits,
            data: d.data,
            meta: FrameMeta::now(&self.applied, self.sequence, request.led),
        };
        self.sequence += 1;
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widget_choices_parse() {
        assert_eq!(shutter_ms("1/125"), Some(8.0));
        assert_eq!(shutter_ms("0.5"), Some(500.0));
        assert_eq!(shutter_ms("30\""), Some(30000.0));
        assert_eq!(shutter_ms("2s"), Some(2000.0));
        assert_eq!(shutter_ms("bulb"), None);
        assert_eq!(f_number("f/5.6"), Some(5.6));
        assert_eq!(f_number("8"), Some(8.0));
        assert_eq!(f_number("implicit auto"), None);
        let isos: Vec<String> = ["Auto", "200", "100", "6400"]
            .iter()
            .map(|s| (*s).to_owned())
            .collect();
        assert_eq!(span(&isos, iso), Some((100.0, 6400.0)));
        let choices: Vec<String> = ["bulb", "1/250", "1/125", "1/60"]
            .iter()
            .map(|s| (*s).to_owned())
            .collect();
        assert_eq!(
            nearest(&choices, 10.0, shutter_ms).map(|c| c.0),
            Some("1/125")
        );
        let formats: Vec<String> = ["Large Fine JPEG", "RAW + Large Fine JPEG", "RAW"]
            .iter()
            .map(|s| (*s).to_owned())
            .collect();
        assert_eq!(raw_choice(&formats), Some("RAW"));
    }

    #[test]
    fn no_camera_here_is_a_clean_error() {
        // The build machines have no camera attached.
        if library_status().is_err() {
            let e = TetheredCamera::open(None, None).expect_err("no libgphoto2");
            assert_eq!(e.kind, ErrorKind::Unsupported);
            assert!(e.to_string().starts_with("gphoto2:first: "), "{e}");
            assert!(list_cameras().is_empty());
        } else if list_cameras().is_empty() {
            let e = TetheredCamera::open(None, None).expect_err("no camera");
            assert_eq!(e.kind, ErrorKind::Disconnected);
            assert!(e.to_string().starts_with("gphoto2:first: "), "{e}");
            let e = TetheredCamera::open(Some("Nikon DSC D850"), None).expect_err("no camera");
            assert!(e.to_string().starts_with("gphoto2:Nikon DSC D850: "), "{e}");
        }
    }

    #[test]
    fn jpeg_fallback_is_linear() {
        let img = image::RgbImage::from_pixel(4, 2, image::Rgb([128, 128, 128]));
        let mut bytes = Vec::new();
        image::DynamicImage::ImageRgb8(img)
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Jpeg,
            )
            .expect("encode");
        let d = jpeg_linear(&bytes).expect("decode");
        let FrameData::U16(v) = d.data else {
            panic!("16-bit")
        };
        // sRGB 128 is 21.6 % linear.
        assert!((f64::from(v[0]) / 65535.0 - 0.216).abs() < 0.01, "{}", v[0]);
        assert!(jpeg_linear(b"not a jpeg").is_err());
    }

    /// Whether libgphoto2 is here; when it is not, the test that needs it
    /// says so and passes, unless `WEDGELIGHT_REQUIRE_GPHOTO2` is set.
    fn gphoto2_here(test: &str) -> bool {
        match library_status() {
            Ok(()) => true,
            Err(why) => {
                assert!(
                    std::env::var_os("WEDGELIGHT_REQUIRE_GPHOTO2").is_none(),
                    "WEDGELIGHT_REQUIRE_GPHOTO2 is set: {why}"
                );
                println!("{test}: skipped: {why}");
                false
            }
        }
    }

    #[test]
    fn the_system_libgphoto2_loads_and_finds_no_camera() {
        if !gphoto2_here("the_system_libgphoto2_loads_and_finds_no_camera") {
            return;
        }
        assert_eq!(library_status(), Ok(()));
        if !list_cameras().is_empty() {
            println!("a camera is attached: the no-camera half is skipped");
            return;
        }
        let started = Instant::now();
        let e = TetheredCamera::open(None, None).expect_err("no camera");
        println!("{e}");
        assert!(e.to_string().starts_with("gphoto2:first: "), "{e}");
        assert_eq!(e.kind, ErrorKind::Disconnected, "{e}");
        assert!(e.message.starts_with("no camera was found ("), "{e}");
        assert!(started.elapsed() < CONFIG_WAIT, "{:?}", started.elapsed());
        let e = TetheredCamera::open(Some("Nikon DSC D850"), None).expect_err("no camera");
        assert!(
            e.message
                .contains("none named `Nikon DSC D850` is attached"),
            "{e}"
        );
    }

    #[test]
    fn a_missing_library_says_what_to_install() {
        let e = LoadError {
            tried: vec!["libgphoto2.so.6"],
            reason: "libgphoto2.so.6: cannot open shared object file".into(),
        };
        assert_eq!(
            not_installed(&e),
            "libgphoto2 is not installed on this machine (install the package libgphoto2-6; \
             libgphoto2.so.6 could not be loaded (libgphoto2.so.6: cannot open shared object file))"
        );
    }

    #[test]
    fn result_codes_map_to_kinds() {
        assert_eq!(gp_kind(ffi::GP_ERROR_TIMEOUT), ErrorKind::Timeout);
        assert_eq!(gp_kind(ffi::GP_ERROR_IO_USB_CLAIM), ErrorKind::Busy);
        assert_eq!(gp_kind(ffi::GP_ERROR_CAMERA_BUSY), ErrorKind::Busy);
        assert_eq!(
            gp_kind(ffi::GP_ERROR_MODEL_NOT_FOUND),
            ErrorKind::Disconnected
        );
        assert_eq!(gp_kind(ffi::GP_ERROR_CORRUPTED_DATA), ErrorKind::Corrupt);
        assert_eq!(gp_kind(ffi::GP_ERROR_IO_READ), ErrorKind::Io);
        assert_eq!(
            gp_kind(ffi::GP_ERROR_NOT_SUPPORTED),
            ErrorKind::InvalidConfiguration
        );
        assert_eq!(gp_kind(ffi::GP_ERROR_CANCEL), ErrorKind::Other);
        assert_eq!(gp_kind(-1), ErrorKind::Other);
    }

    #[test]
    fn a_late_call_is_given_up_and_a_stale_one_skipped() {
        let started = Instant::now();
        let late = on_worker(Duration::from_millis(50), |_| {
            std::thread::sleep(Duration::from_millis(300));
        });
        assert_eq!(late, None);
        assert!(
            started.elapsed() < Duration::from_millis(250),
            "{:?}",
            started.elapsed()
        );
        // Queued behind the late call, past its own deadline when it starts.
        let ran = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = Arc::clone(&ran);
        let stale = on_worker(Duration::from_millis(10), move |_| {
            flag.store(true, std::sync::atomic::Ordering::SeqCst);
        });
        assert_eq!(stale, None);
        assert_eq!(
            on_worker(CONFIG_WAIT, |deadline| deadline > Instant::now()),
            Some(true)
        );
        assert!(!ran.load(std::sync::atomic::Ordering::SeqCst));
    }
}

//! The GenICam camera backend (`genicam:ID`, `genicam:first`): GigE Vision
//! and USB3 Vision machine-vision cameras, through Aravis 0.8, which is
//! opened at run time ([`ffi`]): the build needs no Aravis, and a machine
//! without it gets one sentence saying what to install. No Aravis type
//! appears in a public signature.
//!
//! - Exposure (`ExposureTime`, µs) and gain (`Gain` or `GainAbs`, in dB
//!   unless the camera names another unit) are set with their automatic
//!   modes off, and read back; a camera with only `GainRaw` keeps its gain.
//! - Pixel formats: Mono8/10/12/14/16, RGB8 and the Bayer ones (8 to 16
//!   bits), demosaiced here; deeper samples are left-aligned in 16 bits.
//! - Each frame is a software trigger into a running stream of a few
//!   buffers, popped with a timeout. A camera without software trigger is
//!   read one single-frame acquisition at a time.
//! - A buffer that arrives incomplete (lost packets the resend could not
//!   recover) is a `Corrupt` error, which the capture session retakes. A
//!   timeout is `Disconnected` when the camera no longer answers a register
//!   read, `Timeout` otherwise.

use std::sync::Mutex;
use std::time::Duration;

mod ffi;

use ffi::{ArvBuffer, ArvCamera, ArvError, ArvStream};

use crate::bayer::{self, BayerPattern};
use crate::camera::{
    AppliedSettings, Camera, CameraCapabilities, CameraSettings, CaptureRequest, Frame, FrameData,
    FrameMeta, PixelFormat,
};
use crate::error::{DeviceError, ErrorKind, ErrorType};

/// Buffers queued on the stream: enough to absorb a late resend.
const STREAM_BUFFERS: usize = 4;
/// How long a frame may take beyond its exposure before it is a timeout.
const FRAME_SLACK: Duration = Duration::from_secs(3);

/// Serialises every use of Aravis's global device list.
static DEVICE_LIST: Mutex<()> = Mutex::new(());

/// The Debian package that holds the library.
const RUNTIME_PACKAGE: &str = "libaravis-0.8-0";

/// Whether Aravis can be used here: `Err` says what to install.
pub fn library_status() -> Result<(), String> {
    ffi::library().map(|_| ()).map_err(|e| {
        format!(
            "Aravis is not installed on this machine (install the package {RUNTIME_PACKAGE}; {e})"
        )
    })
}

/// For tests that drive Debian's fake GigE Vision camera
/// (`arv-fake-gv-camera-0.8`, package aravis-tools): whether it and Aravis
/// are here. When they are not, it prints why and returns `false`, so the
/// test can skip; with `WEDGELIGHT_REQUIRE_GENICAM=1` (CI sets it) it
/// panics instead, so that a test cannot pass by skipping.
#[must_use]
pub fn fake_camera_can_run() -> bool {
    let why = match library_status() {
        Err(why) => why,
        Ok(()) => {
            let on_path = std::env::var_os("PATH").is_some_and(|path| {
                std::env::split_paths(&path).any(|dir| dir.join(FAKE_CAMERA).is_file())
            });
            if on_path {
                return true;
            }
            format!("{FAKE_CAMERA} is not installed (Debian package aravis-tools)")
        }
    };
    assert!(
        std::env::var("WEDGELIGHT_REQUIRE_GENICAM").as_deref() != Ok("1"),
        "WEDGELIGHT_REQUIRE_GENICAM=1 but {why}"
    );
    eprintln!("skipped: {why}");
    false
}

/// Aravis's fake GigE Vision camera program.
pub const FAKE_CAMERA: &str = "arv-fake-gv-camera-0.8";

/// A camera Aravis lists.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct GenicamInfo {
    pub spec: String,
    pub id: String,
    pub vendor: String,
    pub model: String,
    /// `GigEVision` or `USB3Vision`.
    pub protocol: String,
    /// The IP address of a GigE Vision camera, the bus path of a USB one.
    pub address: String,
}

/// The GenICam cameras present; empty when there are none.
#[must_use]
pub fn list_cameras() -> Vec<GenicamInfo> {
    let Ok(lib) = ffi::library() else {
        return Vec::new();
    };
    let _list = DEVICE_LIST
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    ffi::device_list(lib)
        .into_iter()
        .map(|d| GenicamInfo {
            spec: format!("genicam:{}", d.id),
            id: d.id,
            vendor: d.vendor,
            model: d.model,
            protocol: d.protocol,
            address: d.address,
        })
        .collect()
}

/// How a camera format's samples are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    Mono,
    Rgb,
    Bayer(BayerPattern),
}

/// A pixel format of the camera's that this backend reads.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Native {
    /// The GenICam name (`BayerRG12`).
    name: String,
    layout: Layout,
    /// Significant bits of a sample.
    bits: u8,
}

impl Native {
    /// Parses the SFNC names this backend supports; packed formats are not.
    fn parse(name: &str) -> Option<Self> {
        let (layout, depth) = if let Some(d) = name.strip_prefix("Mono") {
            (Layout::Mono, d)
        } else if let Some(d) = name.strip_prefix("RGB") {
            (Layout::Rgb, d.strip_suffix("Packed").unwrap_or(d))
        } else if let Some(rest) = name.strip_prefix("Bayer") {
            let pattern = match rest.get(..2)? {
                "RG" => BayerPattern::Rggb,
                "BG" => BayerPattern::Bggr,
                "GR" => BayerPattern::Grbg,
                "GB" => BayerPattern::Gbrg,
                _ => return None,
            };
            (Layout::Bayer(pattern), &rest[2..])
        } else {
            return None;
        };
        let bits: u8 = depth.parse().ok()?;
        let ok = match layout {
            Layout::Rgb => bits == 8,
            Layout::Mono | Layout::Bayer(_) => matches!(bits, 8 | 10 | 12 | 14 | 16),
        };
        ok.then(|| Self {
            name: name.to_owned(),
            layout,
            bits,
        })
    }

    /// The format frames are delivered in.
    fn ours(&self) -> PixelFormat {
        match (self.layout, self.bits > 8) {
            (Layout::Mono, false) => PixelFormat::Grey8,
            (Layout::Mono, true) => PixelFormat::Grey16,
            (_, false) => PixelFormat::Rgb8,
            (_, true) => PixelFormat::Rgb16,
        }
    }

    /// Bytes of one pixel in the buffer.
    fn bytes_per_pixel(&self) -> usize {
        let sample = if self.bits > 8 { 2 } else { 1 };
        match self.layout {
            Layout::Rgb => 3 * sample,
            Layout::Mono | Layout::Bayer(_) => sample,
        }
    }
}

/// For each format we deliver, the camera format that gives it best: the
/// most bits, and RGB over a mosaic. Our formats in order of preference:
/// depth first, because the solver works on linear signal.
fn choose_natives(names: &[String]) -> Vec<(PixelFormat, Native)> {
    let natives: Vec<Native> = names.iter().filter_map(|n| Native::parse(n)).collect();
    [
        PixelFormat::Rgb16,
        PixelFormat::Grey16,
        PixelFormat::Rgb8,
        PixelFormat::Grey8,
    ]
    .into_iter()
    .filter_map(|ours| {
        natives
            .iter()
            .filter(|n| n.ours() == ours)
            .max_by_key(|n| (n.bits, n.layout == Layout::Rgb))
            .map(|n| (ours, n.clone()))
    })
    .collect()
}

/// Turns one buffer's bytes into a frame's samples.
fn samples(
    native: &Native,
    bytes: &[u8],
    width: usize,
    height: usize,
) -> Result<FrameData, String> {
    let expected = width * height * native.bytes_per_pixel();
    if bytes.len() < expected {
        return Err(format!(
            "{} bytes for a {width}x{height} {} image of {expected}",
            bytes.len(),
            native.name
        ));
    }
    let bytes = &bytes[..expected];
    if native.bits <= 8 {
        return Ok(FrameData::U8(match native.layout {
            Layout::Bayer(p) => bayer::demosaic(bytes, width, height, p, 255)
                .ok_or("the mosaic does not match the image size")?,
            Layout::Mono | Layout::Rgb => bytes.to_vec(),
        }));
    }
    // Unpacked deeper samples are little-endian and right-aligned; ours
    // are left-aligned, so that full scale is near 65535 at any depth.
    let shift = 16 - u32::from(native.bits);
    // Bits above the depth are noise on some cameras: clamp, do not wrap.
    let max = ((1u32 << native.bits) - 1) as u16;
    let wide: Vec<u16> = bytes
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]).min(max) << shift)
        .collect();
    Ok(FrameData::U16(match native.layout {
        Layout::Bayer(p) => bayer::demosaic(&wide, width, height, p, max << shift)
            .ok_or("the mosaic does not match the image size")?,
        Layout::Mono | Layout::Rgb => wide,
    }))
}

/// What one stream buffer held, copied out so the buffer can be requeued.
#[derive(Debug)]
struct Grabbed {
    /// An `ArvBufferStatus`.
    status: i32,
    bytes: Vec<u8>,
    width: i32,
    height: i32,
    frame_id: u64,
    timestamp_ns: u64,
}

/// A buffer's contents. The image is read only from a complete buffer
/// (Aravis holds none in another).
fn read_buffer(buffer: &ArvBuffer) -> Grabbed {
    let status = buffer.status();
    // Chunk data (when chunk mode is on) travels beside the image.
    let complete = status == ffi::BUFFER_STATUS_SUCCESS
        && matches!(
            buffer.payload_type(),
            ffi::PAYLOAD_IMAGE | ffi::PAYLOAD_EXTENDED_CHUNK_DATA
        );
    let (bytes, width, height) = if complete {
        (
            buffer.image_data(),
            buffer.image_width(),
            buffer.image_height(),
        )
    } else {
        (Vec::new(), 0, 0)
    };
    Grabbed {
        status,
        bytes,
        width,
        height,
        frame_id: buffer.frame_id(),
        timestamp_ns: buffer.timestamp_ns(),
    }
}

/// A stream with its acquisition running.
struct Streaming {
    stream: ArvStream,
}

/// An opened GenICam camera.
pub struct GenicamCamera {
    device: String,
    camera: ArvCamera,
    caps: CameraCapabilities,
    /// The camera format behind each of ours.
    natives: Vec<(PixelFormat, Native)>,
    native: Native,
    applied: AppliedSettings,
    /// The feature that sets the gain; `None` when only raw device units
    /// (`GainRaw`) or nothing are offered, and the gain is left as it is.
    gain_feature: Option<GainFeature>,
    software_trigger: bool,
    streaming: Option<Streaming>,
    sequence: u64,
}

impl std::fmt::Debug for GenicamCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GenicamCamera")
            .field("device", &self.device)
            .field("caps", &self.caps)
            .finish_non_exhaustive()
    }
}

fn err(kind: ErrorKind, device: &str, what: &str, e: &ArvError) -> DeviceError {
    DeviceError::new(kind, device, format!("{what}: {}", e.message()))
}

/// The float feature that sets the camera's gain: SFNC `Gain`, or the older
/// `GainAbs`. Both are in dB unless the camera names another unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct GainFeature {
    name: &'static str,
    db: bool,
}

impl GainFeature {
    fn find(camera: &ArvCamera) -> Option<Self> {
        ["Gain", "GainAbs"].into_iter().find_map(|name| {
            if !camera.is_feature_available(name).unwrap_or(false) {
                return None;
            }
            let unit = camera.float_unit(name)?;
            let db =
                unit.is_none_or(|u| u.trim().is_empty() || u.trim().eq_ignore_ascii_case("db"));
            Some(Self { name, db })
        })
    }

    /// Our factor (1 = unity) in the feature's units, and back.
    fn to_camera(self, factor: f64) -> f64 {
        if self.db {
            20.0 * factor.log10()
        } else {
            factor
        }
    }

    fn to_factor(self, value: f64) -> f64 {
        if self.db {
            10f64.powf(value / 20.0)
        } else {
            value
        }
    }
}

impl GenicamCamera {
    /// Opens the camera with Aravis id (or address) `id`, or the first one.
    pub fn open(id: Option<&str>) -> Result<Self, DeviceError> {
        let device = format!("genicam:{}", id.unwrap_or("first"));
        let lib = ffi::library().map_err(|e| {
            DeviceError::new(
                ErrorKind::Unsupported,
                &device,
                format!("Aravis is not installed on this machine (install the package {RUNTIME_PACKAGE}; {e})"),
            )
        })?;
        // The device list must be current for an id to resolve.
        let listed = list_cameras();
        if id.is_none() && listed.is_empty() {
            return Err(DeviceError::new(
                ErrorKind::Disconnected,
                &device,
                "no GenICam camera was found (check its cable or network, and that it is on this machine's subnet)",
            ));
        }
        // Aravis's device list is global: no discovery may update it meanwhile.
        let guard = DEVICE_LIST
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let camera = ArvCamera::new(lib, id).map_err(|e| {
            DeviceError::new(
                ErrorKind::Disconnected,
                &device,
                format!("no GenICam camera answers to this id ({})", e.message()),
            )
        });
        drop(guard);
        let camera = camera?;
        let dev = device.as_str();
        let names: Vec<String> = camera
            .available_pixel_formats()
            .map_err(|e| err(ErrorKind::Io, dev, "listing pixel formats", &e))?;
        let natives = choose_natives(&names);
        let Some((_, preferred)) = natives.first().cloned() else {
            return Err(DeviceError::new(
                ErrorKind::InvalidConfiguration,
                dev,
                format!(
                    "the camera offers none of the pixel formats this backend reads (it has {}; Mono8-16, RGB8 and Bayer8-16 are read)",
                    names.join(", ")
                ),
            ));
        };
        let (_, _, width, height) = camera
            .region()
            .map_err(|e| err(ErrorKind::Io, dev, "reading the image size", &e))?;
        let exposure_ms_range = camera
            .is_exposure_time_available()
            .unwrap_or(false)
            .then(|| camera.exposure_time_bounds().ok())
            .flatten()
            .map(|(lo, hi)| (lo / 1000.0, hi / 1000.0));
        let gain_feature = GainFeature::find(&camera);
        let gain_range = gain_feature.and_then(|g| {
            let (lo, hi) = camera.float_bounds(g.name).ok()?;
            Some((g.to_factor(lo), g.to_factor(hi)))
        });
        let vendor = camera.vendor_name().unwrap_or_default();
        let model = camera.model_name().unwrap_or_default();
        let caps = CameraCapabilities {
            name: format!("{vendor} {model}").trim().to_owned(),
            width: width.max(0) as u32,
            height: height.max(0) as u32,
            formats: natives.iter().map(|(f, _)| *f).collect(),
            sensor_bits: preferred.bits,
            exposure_ms_range,
            gain_range,
            transfer: crate::camera::SampleTransfer::Linear,
        };
        let applied = AppliedSettings {
            exposure_ms: None,
            auto_exposure: true,
            gain: 1.0,
            pixel_format: preferred.ours(),
            width: caps.width,
            height: caps.height,
            bits: preferred.bits,
            f_number: None,
        };
        Ok(Self {
            device,
            camera,
            caps,
            natives,
            native: preferred,
            applied,
            gain_feature,
            software_trigger: false,
            streaming: None,
            sequence: 0,
        })
    }

    fn stop(&mut self) {
        if let Some(s) = self.streaming.take() {
            let _ = self.camera.stop_acquisition();
            drop(s);
        }
    }

    fn fail(&self, kind: ErrorKind, message: impl Into<String>) -> DeviceError {
        DeviceError::new(kind, &self.device, message)
    }

    /// After a timeout: a camera that no longer answers a register read is gone.
    fn timeout_or_gone(&self, what: &str) -> DeviceError {
        match self.camera.region() {
            Ok(_) => self.fail(
                ErrorKind::Timeout,
                format!("{what}: no frame arrived in time"),
            ),
            Err(e) => self.fail(
                ErrorKind::Disconnected,
                format!("{what}: the camera stopped answering ({})", e.message()),
            ),
        }
    }

    fn frame_timeout(&self) -> Duration {
        let exposure = Duration::from_secs_f64(self.applied.exposure_ms.unwrap_or(1000.0) / 1000.0);
        exposure + FRAME_SLACK
    }

    fn start_stream(&mut self) -> Result<(), DeviceError> {
        let dev = self.device.clone();
        let payload = self
            .camera
            .payload()
            .map_err(|e| err(ErrorKind::Io, &dev, "reading the payload size", &e))?;
        let stream = self
            .camera
            .create_stream()
            .map_err(|e| err(ErrorKind::Disconnected, &dev, "opening the stream", &e))?;
        let lib = ffi::library().map_err(|e| self.fail(ErrorKind::Unsupported, e.to_string()))?;
        for _ in 0..STREAM_BUFFERS {
            let buffer = ArvBuffer::new_allocate(lib, payload as usize).ok_or_else(|| {
                self.fail(
                    ErrorKind::Io,
                    format!("no memory for a {payload}-byte frame buffer"),
                )
            })?;
            stream.push_buffer(buffer);
        }
        self.camera.start_acquisition().map_err(|e| {
            err(
                ErrorKind::Disconnected,
                &dev,
                "starting the acquisition",
                &e,
            )
        })?;
        self.streaming = Some(Streaming { stream });
        Ok(())
    }

    /// One buffer, triggered now; its data copied out and the buffer requeued.
    fn grab(&mut self) -> Result<Grabbed, DeviceError> {
        let timeout_us = self.frame_timeout().as_micros() as u64;
        if !self.software_trigger {
            let dev = self.device.clone();
            let buffer = self.camera.acquisition(timeout_us).map_err(|e| {
                let what = format!("acquiring a frame: {}", e.message());
                match self.camera.region() {
                    Ok(_) => self.fail(ErrorKind::Timeout, what),
                    Err(_) => DeviceError::new(ErrorKind::Disconnected, &dev, what),
                }
            })?;
            return Ok(read_buffer(&buffer));
        }
        if self.streaming.is_none() {
            self.start_stream()?;
        }
        let Some(s) = self.streaming.as_ref() else {
            return Err(self.fail(ErrorKind::Other, "the stream is not running"));
        };
        // Frames that arrived before this request belong to no LED.
        while let Some(stale) = s.stream.try_pop_buffer() {
            s.stream.push_buffer(stale);
        }
        if let Err(e) = self.camera.software_trigger() {
            return Err(match self.camera.region() {
                Ok(_) => err(ErrorKind::Io, &self.device, "triggering a frame", &e),
                Err(_) => self.fail(
                    ErrorKind::Disconnected,
                    format!(
                        "triggering a frame: the camera stopped answering ({})",
                        e.message()
                    ),
                ),
            });
        }
        let Some(buffer) = s.stream.timeout_pop_buffer(timeout_us) else {
            return Err(self.timeout_or_gone("waiting for a frame"));
        };
        let got = read_buffer(&buffer);
        s.stream.push_buffer(buffer);
        Ok(got)
    }
}

impl Drop for GenicamCamera {
    fn drop(&mut self) {
        self.stop();
        // Other programs expect a free-running camera.
        if self.software_trigger {
            let _ = self.camera.clear_triggers();
        }
    }
}

impl ErrorType for GenicamCamera {
    type Error = DeviceError;
}

impl Camera for GenicamCamera {
    fn capabilities(&self) -> Result<CameraCapabilities, DeviceError> {
        Ok(self.caps.clone())
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<AppliedSettings, DeviceError> {
        // Formats and triggers change only with the acquisition stopped.
        self.stop();
        let dev = self.device.clone();
        settings.refuse_f_number(&dev)?;
        let want = settings.pixel_format.unwrap_or(self.caps.formats[0]);
        let Some((_, native)) = self.natives.iter().find(|(f, _)| *f == want).cloned() else {
            return Err(self.fail(
                ErrorKind::InvalidConfiguration,
                format!(
                    "the camera cannot deliver {} (it delivers {})",
                    want.name(),
                    self.caps
                        .formats
                        .iter()
                        .map(|f| f.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        };
        self.camera
            .set_pixel_format_from_string(&native.name)
            .map_err(|e| {
                err(
                    ErrorKind::InvalidConfiguration,
                    &dev,
                    "setting the pixel format",
                    &e,
                )
            })?;
        match settings.exposure_ms {
            Some(ms) => {
                let Some((lo, hi)) = self.caps.exposure_ms_range else {
                    return Err(self.fail(
                        ErrorKind::InvalidConfiguration,
                        "the camera has no exposure time to set; use its automatic exposure (--exposure-ms 0)",
                    ));
                };
                if !(ms.is_finite() && ms >= lo * 0.999 && ms <= hi * 1.001) {
                    return Err(self.fail(
                        ErrorKind::InvalidConfiguration,
                        format!("exposure {ms} ms is outside the camera's {lo} to {hi} ms"),
                    ));
                }
                if self.camera.is_exposure_auto_available().unwrap_or(false) {
                    self.camera.set_exposure_time_auto(false).map_err(|e| {
                        err(
                            ErrorKind::InvalidConfiguration,
                            &dev,
                            "switching off automatic exposure",
                            &e,
                        )
                    })?;
                }
                self.camera
                    .set_exposure_time((ms * 1000.0).clamp(lo * 1000.0, hi * 1000.0))
                    .map_err(|e| {
                        err(
                            ErrorKind::InvalidConfiguration,
                            &dev,
                            "setting the exposure",
                            &e,
                        )
                    })?;
                let kept = self
                    .camera
                    .exposure_time()
                    .map_err(|e| err(ErrorKind::Io, &dev, "reading the exposure back", &e))?;
                self.applied.exposure_ms = Some(kept / 1000.0);
                self.applied.auto_exposure = false;
            }
            None => {
                let auto = self.camera.is_exposure_auto_available().unwrap_or(false)
                    && self.camera.set_exposure_time_auto(true).is_ok();
                self.applied.auto_exposure = auto;
                // Without an automatic mode, the camera's own setting stands.
                self.applied.exposure_ms = if auto {
                    None
                } else {
                    self.camera.exposure_time().ok().map(|us| us / 1000.0)
                };
            }
        }
        let gain = settings.gain;
        match (self.gain_feature, self.caps.gain_range) {
            (Some(feature), Some((lo, hi))) => {
                if !(gain.is_finite() && gain >= lo * 0.999 && gain <= hi * 1.001) {
                    return Err(self.fail(
                        ErrorKind::InvalidConfiguration,
                        format!("gain {gain} is outside the camera's {lo:.3} to {hi:.3}"),
                    ));
                }
                if self.camera.is_gain_auto_available().unwrap_or(false) {
                    self.camera.set_gain_auto_off().map_err(|e| {
                        err(
                            ErrorKind::InvalidConfiguration,
                            &dev,
                            "switching off automatic gain",
                            &e,
                        )
                    })?;
                }
                let value = feature
                    .to_camera(gain)
                    .clamp(feature.to_camera(lo), feature.to_camera(hi));
                self.camera.set_float(feature.name, value).map_err(|e| {
                    err(
                        ErrorKind::InvalidConfiguration,
                        &dev,
                        "setting the gain",
                        &e,
                    )
                })?;
                let kept = self
                    .camera
                    .float(feature.name)
                    .map_err(|e| err(ErrorKind::Io, &dev, "reading the gain back", &e))?;
                self.applied.gain = feature.to_factor(kept);
            }
            _ if (gain - 1.0).abs() > 1e-9 => {
                let why = if self.camera.is_feature_available("GainRaw").unwrap_or(false) {
                    "the camera's gain is in raw device units (GainRaw), which this backend leaves as they are; ask for gain 1"
                } else {
                    "the camera has no gain to set; ask for gain 1"
                };
                return Err(self.fail(ErrorKind::InvalidConfiguration, why));
            }
            // Gain 1: the camera's own gain stands.
            _ => self.applied.gain = 1.0,
        }
        // One frame per trigger, when the camera can be triggered by software.
        // (`is_software_trigger_supported` asserts in debug builds when the
        // camera simply lacks the feature; asking for the feature does not.)
        self.software_trigger = self
            .camera
            .is_feature_available("TriggerSoftware")
            .unwrap_or(false)
            && self.camera.set_trigger("Software").is_ok();
        if !self.software_trigger {
            // A half-applied trigger setup would leave it waiting for a
            // hardware trigger: free-running single frames instead.
            let _ = self.camera.clear_triggers();
        }
        let (_, _, w, h) = self
            .camera
            .region()
            .map_err(|e| err(ErrorKind::Disconnected, &dev, "reading the image size", &e))?;
        self.applied.width = w.max(0) as u32;
        self.applied.height = h.max(0) as u32;
        self.applied.pixel_format = native.ours();
        self.applied.bits = native.bits;
        self.native = native;
        Ok(self.applied)
    }

    fn capture(&mut self, request: &CaptureRequest) -> Result<Frame, DeviceError> {
        let Grabbed {
            status,
            bytes,
            width: w,
            height: h,
            frame_id,
            timestamp_ns,
        } = self.grab()?;
        if status != ffi::BUFFER_STATUS_SUCCESS {
            return Err(self.fail(
                ErrorKind::Corrupt,
                format!(
                    "frame {frame_id} arrived incomplete ({})",
                    ffi::buffer_status_name(status)
                ),
            ));
        }
        let (width, height) = (w.max(0) as u32, h.max(0) as u32);
        let data =
            samples(&self.native, &bytes, width as usize, height as usize).map_err(|why| {
                self.fail(
                    ErrorKind::Corrupt,
                    format!("frame {frame_id} is damaged: {why}"),
                )
            })?;
        let frame = Frame {
            width,
            height,
            format: self.native.ours(),
            bits: self.native.bits,
            data,
            meta: FrameMeta {
                camera_frame_id: Some(frame_id),
                camera_timestamp_ns: Some(timestamp_ns),
                ..FrameMeta::now(&self.applied, self.sequence, request.led)
            },
        };
        self.sequence += 1;
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_parse_and_the_deepest_is_preferred() {
        let names: Vec<String> = [
            "Mono8",
            "Mono12",
            "Mono12Packed",
            "BayerRG8",
            "BayerRG12",
            "RGB8",
            "YUV422_8",
        ]
        .iter()
        .map(|s| (*s).to_owned())
        .collect();
        let chosen = choose_natives(&names);
        let view: Vec<(PixelFormat, &str)> =
            chosen.iter().map(|(f, n)| (*f, n.name.as_str())).collect();
        assert_eq!(
            view,
            vec![
                (PixelFormat::Rgb16, "BayerRG12"),
                (PixelFormat::Grey16, "Mono12"),
                (PixelFormat::Rgb8, "RGB8"),
                (PixelFormat::Grey8, "Mono8"),
            ]
        );
        assert!(Native::parse("BayerXY8").is_none() && Native::parse("Mono9").is_none());
    }

    #[test]
    fn deep_samples_are_left_aligned_and_short_buffers_refused() {
        let mono12 = Native::parse("Mono12").expect("format");
        // 4095 (full scale) and 1, little-endian.
        let FrameData::U16(v) = samples(&mono12, &[0xff, 0x0f, 0x01, 0x00], 2, 1).expect("ok")
        else {
            panic!("16-bit")
        };
        assert_eq!(v, vec![65520, 16]);
        assert!(samples(&mono12, &[0xff, 0x0f, 0x01], 2, 1).is_err());
        let bayer = Native::parse("BayerGR8").expect("format");
        let FrameData::U8(rgb) = samples(&bayer, &[10, 20, 30, 40], 2, 2).expect("ok") else {
            panic!("8-bit")
        };
        assert_eq!(rgb.len(), 12);
        // (0, 0) is green in GRBG: its own 10, red from (1, 0), blue from (0, 1).
        assert_eq!(&rgb[..3], &[20, 10, 30]);
    }

    #[test]
    fn no_camera_by_this_id_is_a_clean_error() {
        let e = GenicamCamera::open(Some("Wedgelight-No-Such-Camera")).expect_err("absent");
        let expected = if library_status().is_ok() {
            ErrorKind::Disconnected
        } else {
            ErrorKind::Unsupported
        };
        assert_eq!(e.kind, expected, "{e}");
        assert!(
            e.to_string()
                .starts_with("genicam:Wedgelight-No-Such-Camera: "),
            "{e}"
        );
    }
}

//! The camera role.

use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use crate::error::ErrorType;

/// How a frame's samples are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PixelFormat {
    Grey8,
    Rgb8,
    /// 16-bit containers; the significant bits are given by [`Frame::bits`],
    /// left-aligned (a 12-bit sensor's full scale is 65520).
    Grey16,
    Rgb16,
}

impl PixelFormat {
    #[must_use]
    pub fn channels(self) -> usize {
        match self {
            Self::Grey8 | Self::Grey16 => 1,
            Self::Rgb8 | Self::Rgb16 => 3,
        }
    }

    #[must_use]
    pub fn is_16bit(self) -> bool {
        matches!(self, Self::Grey16 | Self::Rgb16)
    }

    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Grey8 => "grey8",
            Self::Rgb8 => "rgb8",
            Self::Grey16 => "grey16",
            Self::Rgb16 => "rgb16",
        }
    }

    /// Parses `grey8`, `rgb8`, `grey16` or `rgb16`.
    #[must_use]
    pub fn parse(s: &str) -> Option<Self> {
        [Self::Grey8, Self::Rgb8, Self::Grey16, Self::Rgb16]
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(s))
    }
}

/// How a camera's samples relate to light.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SampleTransfer {
    /// Proportional to light, as sensors and decoded RAW give them.
    #[default]
    Linear,
    /// sRGB-encoded, as webcams deliver their 8-bit frames.
    Srgb,
}

impl SampleTransfer {
    /// The name a capture manifest records (`linear`, `srgb`).
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Linear => "linear",
            Self::Srgb => "srgb",
        }
    }
}

/// What a camera can do, learnt when it is opened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCapabilities {
    /// Model or product name.
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// Supported formats, the preferred one first.
    pub formats: Vec<PixelFormat>,
    /// Significant bits per sample of the sensor in 16-bit formats.
    pub sensor_bits: u8,
    /// Range of manual exposure; `None` when the camera has only automatic exposure.
    pub exposure_ms_range: Option<(f64, f64)>,
    /// Range of analogue gain (1 = unity); `None` when fixed.
    pub gain_range: Option<(f64, f64)>,
    /// How the samples relate to light.
    #[serde(default)]
    pub transfer: SampleTransfer,
}

/// What the host asks for.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraSettings {
    /// Exposure time; `None` leaves the camera's automatic exposure on.
    pub exposure_ms: Option<f64>,
    pub gain: f64,
    /// `None` takes the camera's preferred format.
    pub pixel_format: Option<PixelFormat>,
    /// Lens aperture as an f-number, for cameras that set it (DSLRs);
    /// `None` leaves it as it is.
    pub f_number: Option<f64>,
}

impl Default for CameraSettings {
    fn default() -> Self {
        Self {
            exposure_ms: None,
            gain: 1.0,
            pixel_format: None,
            f_number: None,
        }
    }
}

impl CameraSettings {
    /// The error of a camera that has no aperture to set, when one is asked.
    pub(crate) fn refuse_f_number(&self, device: &str) -> Result<(), crate::DeviceError> {
        match self.f_number {
            Some(f) => Err(crate::DeviceError::new(
                crate::ErrorKind::InvalidConfiguration,
                device,
                format!("the camera cannot set its aperture (asked f/{f}); set it on the lens and leave --f-number out"),
            )),
            None => Ok(()),
        }
    }
}

/// What the camera actually applied, which may differ from what was asked
/// (exposure is rounded to the sensor's steps, for example).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AppliedSettings {
    /// `None` when the exposure is automatic and the camera does not report it.
    pub exposure_ms: Option<f64>,
    pub auto_exposure: bool,
    pub gain: f64,
    pub pixel_format: PixelFormat,
    pub width: u32,
    pub height: u32,
    /// Significant bits per sample.
    pub bits: u8,
    /// The aperture the camera reports, when it sets one.
    pub f_number: Option<f64>,
}

/// One frame request. It names the lit LED so that a simulated camera can
/// render the right light with any dome, real or emulated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CaptureRequest {
    /// The LED lit for this frame, `None` for none (a dark frame).
    pub led: Option<usize>,
    /// Its drive level, 0..=255.
    pub level: u8,
}

/// Samples of one frame, row 0 at the top, channels interleaved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameData {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

impl FrameData {
    #[must_use]
    pub fn len(&self) -> usize {
        match self {
            Self::U8(v) => v.len(),
            Self::U16(v) => v.len(),
        }
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Metadata that comes back with every frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMeta {
    pub exposure_ms: Option<f64>,
    pub gain: f64,
    pub timestamp: SystemTime,
    /// Counts frames since the camera was opened, from 0.
    pub sequence: u64,
    pub led: Option<usize>,
    /// The camera's own frame id (GenICam block id), when it numbers frames.
    pub camera_frame_id: Option<u64>,
    /// The camera's own timestamp, in ns of its clock, when it gives one.
    pub camera_timestamp_ns: Option<u64>,
}

impl FrameMeta {
    /// The metadata of a frame taken now under `applied`, the `sequence`-th
    /// since the camera was opened. A camera that numbers and stamps its
    /// own frames sets the `camera_*` fields after.
    #[must_use]
    pub fn now(applied: &AppliedSettings, sequence: u64, led: Option<usize>) -> Self {
        Self {
            exposure_ms: applied.exposure_ms,
            gain: applied.gain,
            timestamp: SystemTime::now(),
            sequence,
            led,
            camera_frame_id: None,
            camera_timestamp_ns: None,
        }
    }
}

/// A captured frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// Significant bits per sample (8 for 8-bit formats).
    pub bits: u8,
    pub data: FrameData,
    pub meta: FrameMeta,
}

impl Frame {
    /// Whether the sample buffer matches the frame's size and format; a
    /// camera can hand back a short buffer when a transfer is cut.
    #[must_use]
    pub fn is_consistent(&self) -> bool {
        let expected = self.width as usize * self.height as usize * self.format.channels();
        let depth_ok = matches!(
            (&self.data, self.format.is_16bit()),
            (FrameData::U8(_), false) | (FrameData::U16(_), true)
        );
        expected > 0 && depth_ok && self.data.len() == expected
    }

    /// Mean sample as a fraction of full scale: the dead-LED check uses it.
    #[must_use]
    pub fn mean_fraction(&self) -> f64 {
        match &self.data {
            FrameData::U8(v) if !v.is_empty() => {
                v.iter().map(|&x| f64::from(x)).sum::<f64>() / (v.len() as f64 * 255.0)
            }
            FrameData::U16(v) if !v.is_empty() => {
                v.iter().map(|&x| f64::from(x)).sum::<f64>() / (v.len() as f64 * 65535.0)
            }
            _ => 0.0,
        }
    }
}

/// A camera, opened by its backend's constructor, which also checks its
/// capabilities. Every method is fallible.
pub trait Camera: ErrorType {
    /// What the camera can do (learnt at open).
    fn capabilities(&self) -> Result<CameraCapabilities, Self::Error>;

    /// Applies settings and reports what was actually applied. Settings
    /// outside the capabilities fail with `InvalidConfiguration`.
    fn configure(&mut self, settings: &CameraSettings) -> Result<AppliedSettings, Self::Error>;

    /// Captures one frame with the current settings.
    fn capture(&mut self, request: &CaptureRequest) -> Result<Frame, Self::Error>;

    /// Width in mm of the field the frames show, when the camera knows it
    /// (a fixed mount and lens); with the dome's LED positions it gives the
    /// near-light geometry.
    fn field_width_mm(&self) -> Result<Option<f64>, Self::Error> {
        Ok(None)
    }
}

impl<T: Camera + ?Sized> Camera for Box<T> {
    fn capabilities(&self) -> Result<CameraCapabilities, Self::Error> {
        (**self).capabilities()
    }
    fn configure(&mut self, settings: &CameraSettings) -> Result<AppliedSettings, Self::Error> {
        (**self).configure(settings)
    }
    fn capture(&mut self, request: &CaptureRequest) -> Result<Frame, Self::Error> {
        (**self).capture(request)
    }
    fn field_width_mm(&self) -> Result<Option<f64>, Self::Error> {
        (**self).field_width_mm()
    }
}

/// A camera file (RAW or JPEG, as a tethered camera downloads it) decoded
/// into linear samples.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodedFile {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// Significant bits per sample, left-aligned in 16-bit formats.
    pub bits: u8,
    pub data: FrameData,
}

/// Decodes a downloaded camera file from its bytes and its file name (whose
/// extension names the format). The app supplies it: the RAW decoder lives
/// in `processing`, which `hal` does not depend on. The message of an error
/// is one sentence.
pub type FileDecoder =
    std::sync::Arc<dyn Fn(&[u8], &str) -> Result<DecodedFile, String> + Send + Sync>;

//! The UVC camera backend (`uvc:INDEX`), through nokhwa's V4L2 input. No
//! nokhwa type appears in a public signature.
//!
//! Manual exposure uses the UVC controls `exposure_auto` (set to manual)
//! and `exposure_absolute` (units of 100 µs), where the device has them.

use std::time::SystemTime;

use nokhwa::pixel_format::RgbFormat;
use nokhwa::utils::{
    ApiBackend, CameraIndex, ControlValueDescription, ControlValueSetter, FrameFormat,
    KnownCameraControl, RequestedFormat, RequestedFormatType,
};
use nokhwa::NokhwaError;

use crate::camera::{
    AppliedSettings, Camera, CameraCapabilities, CameraSettings, CaptureRequest, Frame, FrameData,
    FrameMeta, PixelFormat,
};
use crate::error::{DeviceError, ErrorKind, ErrorType};

/// V4L2_CID_EXPOSURE_AUTO: a menu, 1 = manual, 3 = aperture priority (auto).
const CID_EXPOSURE_AUTO: u128 = 0x009a_0901;
/// V4L2_CID_EXPOSURE_ABSOLUTE, in 100 µs units.
const CID_EXPOSURE_ABSOLUTE: u128 = 0x009a_0902;

use crate::spec::CameraInfo;

/// The V4L2 cameras present; empty when there are none (or no V4L2).
#[must_use]
pub fn list_cameras() -> Vec<CameraInfo> {
    nokhwa::query(ApiBackend::Video4Linux)
        .unwrap_or_default()
        .into_iter()
        .filter_map(|c| match c.index() {
            CameraIndex::Index(i) => Some(CameraInfo {
                spec: format!("uvc:{i}"),
                backend: "uvc".into(),
                name: c.human_name(),
                description: c.description().to_owned(),
            }),
            CameraIndex::String(_) => None,
        })
        .collect()
}

/// An opened UVC camera.
pub struct UvcCamera {
    device: String,
    camera: nokhwa::Camera,
    caps: CameraCapabilities,
    applied: AppliedSettings,
    sequence: u64,
}

impl std::fmt::Debug for UvcCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UvcCamera")
            .field("device", &self.device)
            .field("caps", &self.caps)
            .finish_non_exhaustive()
    }
}

fn map_err(device: &str, what: &str, e: &NokhwaError) -> DeviceError {
    let kind = match e {
        NokhwaError::OpenDeviceError(..)
        | NokhwaError::OpenStreamError(_)
        | NokhwaError::ReadFrameError(_) => ErrorKind::Disconnected,
        NokhwaError::SetPropertyError { .. } | NokhwaError::UnsupportedOperationError(_) => {
            ErrorKind::InvalidConfiguration
        }
        _ => ErrorKind::Other,
    };
    DeviceError::new(kind, device, format!("{what}: {e}"))
}

fn integer_range(d: &ControlValueDescription) -> Option<(i64, i64, i64)> {
    match *d {
        ControlValueDescription::IntegerRange {
            min, max, value, ..
        } => Some((min, max, value)),
        _ => None,
    }
}

impl UvcCamera {
    /// Opens camera `index` at its highest resolution and learns its controls.
    pub fn open(index: u32) -> Result<Self, DeviceError> {
        let device = format!("uvc:{index}");
        let requested =
            RequestedFormat::new::<RgbFormat>(RequestedFormatType::AbsoluteHighestResolution);
        let camera = nokhwa::Camera::new(CameraIndex::Index(index), requested).map_err(|e| {
            DeviceError::new(
                ErrorKind::Disconnected,
                &device,
                format!("no camera could be opened at this index ({e})"),
            )
        })?;
        let exposure_ms_range = camera
            .camera_control(KnownCameraControl::Other(CID_EXPOSURE_ABSOLUTE))
            .ok()
            .and_then(|c| integer_range(c.description()))
            .map(|(min, max, _)| (min as f64 / 10.0, max as f64 / 10.0));
        let res = camera.resolution();
        let caps = CameraCapabilities {
            name: camera.info().human_name(),
            width: res.width(),
            height: res.height(),
            formats: vec![PixelFormat::Rgb8],
            sensor_bits: 8,
            exposure_ms_range,
            gain_range: None,
            transfer: crate::camera::SampleTransfer::Srgb,
        };
        let applied = AppliedSettings {
            exposure_ms: None,
            auto_exposure: true,
            gain: 1.0,
            pixel_format: PixelFormat::Rgb8,
            width: caps.width,
            height: caps.height,
            bits: 8,
            f_number: None,
        };
        Ok(Self {
            device,
            camera,
            caps,
            applied,
            sequence: 0,
        })
    }
}

impl ErrorType for UvcCamera {
    type Error = DeviceError;
}

impl Camera for UvcCamera {
    fn capabilities(&self) -> Result<CameraCapabilities, DeviceError> {
        Ok(self.caps.clone())
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<AppliedSettings, DeviceError> {
        let dev = self.device.clone();
        settings.refuse_f_number(&dev)?;
        if let Some(f) = settings.pixel_format {
            if !self.caps.formats.contains(&f) {
                return Err(DeviceError::new(
                    ErrorKind::InvalidConfiguration,
                    &dev,
                    format!("the camera delivers only rgb8, not {}", f.name()),
                ));
            }
        }
        if (settings.gain - 1.0).abs() > 1e-9 {
            return Err(DeviceError::new(
                ErrorKind::InvalidConfiguration,
                &dev,
                "this backend leaves the camera's gain as it is; ask for gain 1",
            ));
        }
        match settings.exposure_ms {
            None => {
                // Aperture priority is the "auto" most UVC cameras accept; some want 0.
                let auto = [3, 0].into_iter().any(|v| {
                    self.camera
                        .set_camera_control(
                            KnownCameraControl::Other(CID_EXPOSURE_AUTO),
                            ControlValueSetter::Integer(v),
                        )
                        .is_ok()
                });
                self.applied.auto_exposure = auto || self.caps.exposure_ms_range.is_none();
                self.applied.exposure_ms = None;
            }
            Some(ms) => {
                let Some((lo, hi)) = self.caps.exposure_ms_range else {
                    return Err(DeviceError::new(
                        ErrorKind::InvalidConfiguration,
                        &dev,
                        "the camera has no manual exposure; use its automatic exposure (--exposure-ms 0)",
                    ));
                };
                if !(lo..=hi).contains(&ms) {
                    return Err(DeviceError::new(
                        ErrorKind::InvalidConfiguration,
                        &dev,
                        format!("exposure {ms} ms is outside the camera's {lo} to {hi} ms"),
                    ));
                }
                self.camera
                    .set_camera_control(
                        KnownCameraControl::Other(CID_EXPOSURE_AUTO),
                        ControlValueSetter::Integer(1),
                    )
                    .map_err(|e| map_err(&dev, "switching to manual exposure", &e))?;
                self.camera
                    .set_camera_control(
                        KnownCameraControl::Other(CID_EXPOSURE_ABSOLUTE),
                        ControlValueSetter::Integer((ms * 10.0).round() as i64),
                    )
                    .map_err(|e| map_err(&dev, "setting the exposure", &e))?;
                // Read back what the driver kept (it rounds to its steps).
                let kept = self
                    .camera
                    .camera_control(KnownCameraControl::Other(CID_EXPOSURE_ABSOLUTE))
                    .ok()
                    .and_then(|c| integer_range(c.description()))
                    .map_or(ms, |(_, _, v)| v as f64 / 10.0);
                self.applied.exposure_ms = Some(kept);
                self.applied.auto_exposure = false;
            }
        }
        Ok(self.applied)
    }

    fn capture(&mut self, request: &CaptureRequest) -> Result<Frame, DeviceError> {
        let dev = self.device.clone();
        if !self.camera.is_stream_open() {
            self.camera
                .open_stream()
                .map_err(|e| map_err(&dev, "starting the stream", &e))?;
        }
        let buffer = self
            .camera
            .frame()
            .map_err(|e| map_err(&dev, "reading a frame", &e))?;
        let timestamp = SystemTime::now();
        let res = buffer.resolution();
        let rgb: Vec<u8> = if buffer.source_frame_format() == FrameFormat::MJPEG {
            image::load_from_memory_with_format(buffer.buffer(), image::ImageFormat::Jpeg)
                .map_err(|e| {
                    DeviceError::new(
                        ErrorKind::Corrupt,
                        &dev,
                        format!("the camera sent a corrupt JPEG frame: {e}"),
                    )
                })?
                .to_rgb8()
                .into_raw()
        } else {
            buffer
                .decode_image::<RgbFormat>()
                .map_err(|e| map_err(&dev, "decoding a frame", &e))?
                .into_raw()
        };
        let frame = Frame {
            width: res.width(),
            height: res.height(),
            format: PixelFormat::Rgb8,
            bits: 8,
            data: FrameData::U8(rgb),
            meta: FrameMeta {
                // When the frame arrived, not when it was decoded.
                timestamp,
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
    fn no_camera_here_is_a_clean_error() {
        // The build machines have no camera: an empty list, and an error (not a panic) on open.
        if list_cameras().is_empty() {
            let e = UvcCamera::open(0).expect_err("no camera");
            assert_eq!(e.kind, ErrorKind::Disconnected);
            assert!(e.to_string().starts_with("uvc:0: "), "{e}");
        }
    }
}

//! The simulated bench: a dome and a camera that share one scene, with
//! fault injection. Always compiled, so every feature runs in CI.
//!
//! The camera photographs a [`Scene`] (the app gives it the virtual tablet
//! of `processing`, with exact ground truth) through a sensor model:
//! exposure and gain scale the signal, shot and read noise are added, and
//! samples are quantised to the sensor's bits and clipped at full scale.
//! Noise depends only on the LED, its level and the settings, so a retaken
//! frame is identical to the first: an interrupted and resumed capture
//! equals an uninterrupted one.
//!
//! When the camera and dome come from one [`SimBench`], the camera renders
//! the LED the dome really lit (a dead LED gives a dark frame); alone, it
//! renders the LED named in the capture request, so it works with any dome.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use crate::camera::{
    AppliedSettings, Camera, CameraCapabilities, CameraSettings, CaptureRequest, Frame, FrameData,
    FrameMeta, PixelFormat,
};
use crate::dome::{Dome, DomeIdentity, DomeStatus};
use crate::error::{DeviceError, ErrorKind, ErrorType};

/// What is under the dome.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Subject {
    #[default]
    Tablet,
    /// The diffuse white sheet of a light calibration.
    WhiteSheet,
}

/// What the simulated camera sees.
pub trait Scene: Send + Sync {
    /// Image size in pixels.
    fn size(&self) -> (u32, u32);

    /// Linear samples (RGB interleaved, row 0 at the top) with LED `led`
    /// lit at full level, at the nominal exposure and unity gain: 1.0 is
    /// full scale. Deterministic.
    fn render(&self, subject: Subject, led: usize) -> Vec<f32>;

    /// Width in mm of the field the scene spans, if it models one.
    fn field_width_mm(&self) -> Option<f64> {
        None
    }
}

/// The simulated dome's radius: its LEDs are point sources this far from
/// the centre of the field.
pub const SIM_DOME_RADIUS_MM: f64 = 500.0;

/// A Lambertian grey card lit by the dome: the scene of the HAL's own
/// tests. Full scale is reached by a light straight overhead.
#[derive(Debug, Clone)]
pub struct GreyCard {
    pub width: u32,
    pub height: u32,
    pub directions: Vec<[f64; 3]>,
    pub albedo: f32,
}

impl Scene for GreyCard {
    fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    fn render(&self, subject: Subject, led: usize) -> Vec<f32> {
        let lz = self
            .directions
            .get(led)
            .map_or(0.0, |d| d[2].max(0.0) as f32);
        let albedo = match subject {
            Subject::Tablet => self.albedo,
            Subject::WhiteSheet => 0.85,
        };
        vec![albedo * lz; self.width as usize * self.height as usize * 3]
    }
}

/// Bench state the dome and camera share.
#[derive(Debug, Default)]
struct Shared {
    lit: Mutex<Option<(usize, u8)>>,
    subject: Mutex<Subject>,
    dome_present: AtomicBool,
}

/// One simulated dome and camera, sharing a scene.
#[derive(Debug, Clone, Default)]
pub struct SimBench {
    shared: Arc<Shared>,
}

impl SimBench {
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Puts the tablet or the white sheet under the dome.
    pub fn set_subject(&self, subject: Subject) {
        *self
            .shared
            .subject
            .lock()
            .unwrap_or_else(PoisonError::into_inner) = subject;
    }

    #[must_use]
    pub fn subject(&self) -> Subject {
        *self
            .shared
            .subject
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// The bench's dome.
    #[must_use]
    pub fn dome(&self, directions: Vec<[f64; 3]>, faults: DomeFaults) -> SimDome {
        self.shared.dome_present.store(true, Ordering::SeqCst);
        SimDome {
            directions,
            faults,
            commands: 0,
            shared: Arc::clone(&self.shared),
        }
    }

    /// The bench's camera, looking at `scene`.
    #[must_use]
    pub fn camera(&self, scene: Arc<dyn Scene>, config: SimCameraConfig) -> SimCamera {
        let (width, height) = scene.size();
        SimCamera {
            scene,
            config,
            width,
            height,
            applied: None,
            sequence: 0,
            shared: Arc::clone(&self.shared),
        }
    }
}

// ---------------------------------------------------------------- the dome

/// Faults of the simulated dome.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DomeFaults {
    /// LEDs that stay dark when lit, and say nothing (a burnt-out LED).
    pub dead_leds: Vec<usize>,
    /// LEDs whose driver reports a fault (`ERR 3` on the wire).
    pub faulty_leds: Vec<usize>,
    /// Stop answering after this many commands.
    pub silent_after: Option<usize>,
}

pub const SIM_DOME_DEVICE: &str = "mock dome";

/// The simulated dome.
#[derive(Debug)]
pub struct SimDome {
    directions: Vec<[f64; 3]>,
    faults: DomeFaults,
    commands: usize,
    shared: Arc<Shared>,
}

impl SimDome {
    fn command(&mut self, what: &str) -> Result<(), DeviceError> {
        self.commands += 1;
        if self.faults.silent_after.is_some_and(|n| self.commands > n) {
            // What the serial backend reports for a dome that stopped answering.
            std::thread::sleep(Duration::from_millis(50));
            return Err(DeviceError::new(
                ErrorKind::Timeout,
                SIM_DOME_DEVICE,
                format!("the dome did not answer `{what}` in 3 tries of 500 ms"),
            ));
        }
        Ok(())
    }

    fn set_lit(&self, lit: Option<(usize, u8)>) {
        *self
            .shared
            .lit
            .lock()
            .unwrap_or_else(PoisonError::into_inner) = lit;
    }
}

impl ErrorType for SimDome {
    type Error = DeviceError;
}

impl Dome for SimDome {
    fn identity(&self) -> Result<DomeIdentity, DeviceError> {
        Ok(DomeIdentity {
            model: "Wedgelight-sim".into(),
            firmware: env!("CARGO_PKG_VERSION").into(),
            led_count: self.directions.len(),
        })
    }

    fn directions(&self) -> Result<Vec<[f64; 3]>, DeviceError> {
        Ok(self.directions.clone())
    }

    fn positions_mm(&self) -> Result<Option<Vec<[f64; 3]>>, DeviceError> {
        Ok(Some(
            self.directions
                .iter()
                .map(|d| {
                    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-12);
                    d.map(|c| c / n * SIM_DOME_RADIUS_MM)
                })
                .collect(),
        ))
    }

    fn light(&mut self, led: usize, level: u8) -> Result<(), DeviceError> {
        self.command(&format!("ON {led} {level}"))?;
        if led >= self.directions.len() {
            return Err(DeviceError::new(
                ErrorKind::InvalidConfiguration,
                SIM_DOME_DEVICE,
                format!(
                    "LED {led} does not exist; the dome has {}",
                    self.directions.len()
                ),
            ));
        }
        if self.faults.faulty_leds.contains(&led) {
            self.set_lit(None);
            return Err(DeviceError::led_fault(
                SIM_DOME_DEVICE,
                led,
                format!("the dome reports LED {led} faulty (open circuit)"),
            ));
        }
        let dead = self.faults.dead_leds.contains(&led);
        self.set_lit((!dead).then_some((led, level)));
        Ok(())
    }

    fn all_off(&mut self) -> Result<(), DeviceError> {
        self.command("OFF")?;
        self.set_lit(None);
        Ok(())
    }

    fn status(&mut self) -> Result<DomeStatus, DeviceError> {
        self.command("PING")?;
        Ok(DomeStatus {
            responsive: true,
            lit: *self
                .shared
                .lit
                .lock()
                .unwrap_or_else(PoisonError::into_inner),
        })
    }
}

// -------------------------------------------------------------- the camera

/// The simulated camera's sensor and faults.
#[derive(Debug, Clone, PartialEq)]
pub struct SimCameraConfig {
    /// Significant bits of the sensor (16-bit formats are left-aligned).
    pub sensor_bits: u8,
    /// Exposure at which the scene's 1.0 is full scale; automatic exposure uses it.
    pub nominal_exposure_ms: f64,
    /// Read noise, as a fraction of full scale.
    pub read_sigma: f32,
    /// Shot noise at full scale; scales with the square root of the signal.
    pub shot_sigma_at_full_scale: f32,
    /// Sleep for the exposure time, like a real sensor (off: as fast as possible).
    pub realtime: bool,
    pub seed: u64,
    /// Frames after which the camera is gone (a pulled cable).
    pub disconnect_after: Option<u64>,
    /// Sequence numbers of frames that come back truncated.
    pub corrupt_frames: Vec<u64>,
    /// Sequence numbers of frames lost in transfer: a `Corrupt` error, as a
    /// network camera gives for a frame that missed packets.
    pub lost_frames: Vec<u64>,
}

impl Default for SimCameraConfig {
    fn default() -> Self {
        Self {
            sensor_bits: 12,
            nominal_exposure_ms: 200.0,
            read_sigma: 0.0015,
            shot_sigma_at_full_scale: 0.005,
            realtime: false,
            seed: 1,
            disconnect_after: None,
            corrupt_frames: Vec::new(),
            lost_frames: Vec::new(),
        }
    }
}

pub const SIM_CAMERA_DEVICE: &str = "mock camera";

/// The simulated camera.
pub struct SimCamera {
    scene: Arc<dyn Scene>,
    config: SimCameraConfig,
    width: u32,
    height: u32,
    applied: Option<AppliedSettings>,
    sequence: u64,
    shared: Arc<Shared>,
}

impl std::fmt::Debug for SimCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimCamera")
            .field("config", &self.config)
            .field("size", &(self.width, self.height))
            .field("sequence", &self.sequence)
            .finish_non_exhaustive()
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Standard normal from a hash (Box-Muller).
fn gaussian(h: u64) -> f32 {
    let u1 = ((h >> 40) as f32 + 1.0) / ((1u64 << 24) as f32 + 1.0);
    let u2 = (h & 0xFF_FFFF) as f32 / (1u64 << 24) as f32;
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

const EXPOSURE_MS_RANGE: (f64, f64) = (0.01, 60_000.0);
const GAIN_RANGE: (f64, f64) = (1.0, 16.0);

impl SimCamera {
    fn err(kind: ErrorKind, msg: impl Into<String>) -> DeviceError {
        DeviceError::new(kind, SIM_CAMERA_DEVICE, msg)
    }

    /// The sensor: scale, noise, quantise, clip.
    fn expose(
        &self,
        signal: &[f32],
        applied: &AppliedSettings,
        led: Option<usize>,
        level: u8,
    ) -> FrameData {
        let exposure_ms = applied
            .exposure_ms
            .unwrap_or(self.config.nominal_exposure_ms);
        let scale = (exposure_ms / self.config.nominal_exposure_ms * applied.gain) as f32
            * f32::from(level)
            / 255.0;
        let key = splitmix(
            self.config.seed
                ^ splitmix(led.map_or(u64::MAX, |l| l as u64))
                ^ splitmix(
                    u64::from(level) << 32
                        ^ exposure_ms.to_bits()
                        ^ applied.gain.to_bits().rotate_left(17),
                ),
        );
        let gain = applied.gain as f32;
        let (read, shot) = (self.config.read_sigma, self.config.shot_sigma_at_full_scale);
        let grey = applied.pixel_format.channels() == 1;
        let n = self.width as usize * self.height as usize;
        let levels = if applied.pixel_format.is_16bit() {
            ((1u32 << applied.bits) - 1) as f32
        } else {
            255.0
        };
        let shift = if applied.pixel_format.is_16bit() {
            16 - u32::from(applied.bits)
        } else {
            0
        };
        let sample = |i: usize, v: f32| -> u32 {
            let v = v * scale;
            // Shot noise grows with the signal; read noise is amplified by the gain.
            let sigma = (read * read * gain * gain + shot * shot * v.max(0.0) * gain).sqrt();
            let noisy = v + sigma * gaussian(splitmix(key ^ (i as u64)));
            ((noisy.clamp(0.0, 1.0) * levels).round() as u32) << shift
        };
        let value_at = |p: usize, c: usize| -> f32 {
            if signal.is_empty() {
                0.0
            } else if grey {
                (signal[3 * p] + signal[3 * p + 1] + signal[3 * p + 2]) / 3.0
            } else {
                signal[3 * p + c]
            }
        };
        let channels = applied.pixel_format.channels();
        let samples = (0..n * channels).map(|i| sample(i, value_at(i / channels, i % channels)));
        if applied.pixel_format.is_16bit() {
            FrameData::U16(samples.map(|s| s as u16).collect())
        } else {
            FrameData::U8(samples.map(|s| s as u8).collect())
        }
    }
}

impl ErrorType for SimCamera {
    type Error = DeviceError;
}

impl Camera for SimCamera {
    fn field_width_mm(&self) -> Result<Option<f64>, DeviceError> {
        Ok(self.scene.field_width_mm())
    }

    fn capabilities(&self) -> Result<CameraCapabilities, DeviceError> {
        Ok(CameraCapabilities {
            name: "Wedgelight simulated camera".into(),
            width: self.width,
            height: self.height,
            formats: vec![
                PixelFormat::Rgb16,
                PixelFormat::Rgb8,
                PixelFormat::Grey16,
                PixelFormat::Grey8,
            ],
            sensor_bits: self.config.sensor_bits,
            exposure_ms_range: Some(EXPOSURE_MS_RANGE),
            gain_range: Some(GAIN_RANGE),
            transfer: crate::camera::SampleTransfer::Linear,
        })
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<AppliedSettings, DeviceError> {
        settings.refuse_f_number(SIM_CAMERA_DEVICE)?;
        if let Some(ms) = settings.exposure_ms {
            if !(EXPOSURE_MS_RANGE.0..=EXPOSURE_MS_RANGE.1).contains(&ms) {
                return Err(Self::err(
                    ErrorKind::InvalidConfiguration,
                    format!(
                        "exposure {ms} ms is outside the camera's {} to {} ms",
                        EXPOSURE_MS_RANGE.0, EXPOSURE_MS_RANGE.1
                    ),
                ));
            }
        }
        if !(GAIN_RANGE.0..=GAIN_RANGE.1).contains(&settings.gain) {
            return Err(Self::err(
                ErrorKind::InvalidConfiguration,
                format!("gain {} is outside the camera's 1 to 16", settings.gain),
            ));
        }
        let format = settings.pixel_format.unwrap_or(PixelFormat::Rgb16);
        let bits = if format.is_16bit() {
            self.config.sensor_bits.clamp(9, 16)
        } else {
            8
        };
        // Exposure in whole microseconds, as sensors count it.
        let exposure_ms = settings
            .exposure_ms
            .map(|ms| (ms * 1000.0).round() / 1000.0);
        let applied = AppliedSettings {
            exposure_ms: Some(exposure_ms.unwrap_or(self.config.nominal_exposure_ms)),
            auto_exposure: exposure_ms.is_none(),
            gain: settings.gain,
            pixel_format: format,
            width: self.width,
            height: self.height,
            bits,
            f_number: None,
        };
        self.applied = Some(applied);
        Ok(applied)
    }

    fn capture(&mut self, request: &CaptureRequest) -> Result<Frame, DeviceError> {
        if self
            .config
            .disconnect_after
            .is_some_and(|n| self.sequence >= n)
        {
            return Err(Self::err(
                ErrorKind::Disconnected,
                format!(
                    "the camera is gone (it was unplugged after frame {})",
                    self.sequence
                ),
            ));
        }
        let applied = match self.applied {
            Some(a) => a,
            None => self.configure(&CameraSettings::default())?,
        };
        // With the bench's dome, what is really lit; alone, what the host says is lit.
        let lit = if self.shared.dome_present.load(Ordering::SeqCst) {
            *self
                .shared
                .lit
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
        } else {
            request.led.map(|l| (l, request.level))
        };
        let subject = *self
            .shared
            .subject
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let signal = match lit {
            Some((led, _)) => self.scene.render(subject, led),
            None => Vec::new(),
        };
        let expected = self.width as usize * self.height as usize * 3;
        if !signal.is_empty() && signal.len() != expected {
            return Err(Self::err(
                ErrorKind::Other,
                format!(
                    "the scene rendered {} samples, not {expected}",
                    signal.len()
                ),
            ));
        }
        if self.config.realtime {
            if let Some(ms) = applied.exposure_ms {
                std::thread::sleep(Duration::from_secs_f64(ms / 1000.0));
            }
        }
        if self.config.lost_frames.contains(&self.sequence) {
            self.sequence += 1;
            return Err(Self::err(
                ErrorKind::Corrupt,
                format!(
                    "frame {} arrived incomplete (lost packets)",
                    self.sequence - 1
                ),
            ));
        }
        let (led, level) = lit.map_or((None, 0), |(l, v)| (Some(l), v));
        let mut data = self.expose(&signal, &applied, led, level);
        if self.config.corrupt_frames.contains(&self.sequence) {
            // A transfer cut short: the buffer is half what it should be.
            match &mut data {
                FrameData::U8(v) => v.truncate(v.len() / 2),
                FrameData::U16(v) => v.truncate(v.len() / 2),
            }
        }
        let frame = Frame {
            width: self.width,
            height: self.height,
            format: applied.pixel_format,
            bits: applied.bits,
            data,
            meta: FrameMeta::now(&applied, self.sequence, request.led),
        };
        self.sequence += 1;
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn card(bench: &SimBench) -> SimCamera {
        let scene = Arc::new(GreyCard {
            width: 8,
            height: 6,
            directions: vec![[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]],
            albedo: 0.5,
        });
        bench.camera(
            scene,
            SimCameraConfig {
                read_sigma: 0.0,
                shot_sigma_at_full_scale: 0.0,
                ..SimCameraConfig::default()
            },
        )
    }

    #[test]
    fn camera_renders_what_the_bench_dome_lit() {
        let bench = SimBench::new();
        let mut dome = bench.dome(
            vec![[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]],
            DomeFaults {
                dead_leds: vec![1],
                ..DomeFaults::default()
            },
        );
        let mut cam = card(&bench);
        cam.configure(&CameraSettings {
            pixel_format: Some(PixelFormat::Rgb8),
            ..CameraSettings::default()
        })
        .expect("cfg");
        dome.light(0, 255).expect("on");
        let f = cam
            .capture(&CaptureRequest {
                led: Some(0),
                level: 255,
            })
            .expect("frame");
        assert!(f.is_consistent());
        assert_eq!(f.data, FrameData::U8(vec![128; 8 * 6 * 3]));
        dome.light(1, 255).expect("a dead LED says nothing");
        let f = cam
            .capture(&CaptureRequest {
                led: Some(1),
                level: 255,
            })
            .expect("frame");
        assert_eq!(f.mean_fraction(), 0.0, "dead LED, dark frame");
        assert_eq!(f.meta.sequence, 1);
    }

    #[test]
    fn exposure_gain_and_bits_follow_the_sensor_model() {
        let bench = SimBench::new();
        let mut cam = card(&bench);
        let a = cam
            .configure(&CameraSettings {
                exposure_ms: Some(100.0),
                gain: 1.0,
                pixel_format: None,
                f_number: None,
            })
            .expect("cfg");
        assert_eq!(
            (a.pixel_format, a.bits, a.auto_exposure),
            (PixelFormat::Rgb16, 12, false)
        );
        let f = cam
            .capture(&CaptureRequest {
                led: Some(0),
                level: 255,
            })
            .expect("frame");
        // 0.5 albedo, half the nominal exposure: a quarter of full scale, 12 bits left-aligned.
        assert_eq!(
            f.data,
            FrameData::U16(vec![((0.25f32 * 4095.0).round() as u16) << 4; 8 * 6 * 3])
        );
        cam.configure(&CameraSettings {
            exposure_ms: Some(800.0),
            gain: 2.0,
            pixel_format: Some(PixelFormat::Grey16),
            f_number: None,
        })
        .expect("cfg");
        let f = cam
            .capture(&CaptureRequest {
                led: Some(0),
                level: 255,
            })
            .expect("frame");
        assert_eq!(f.data, FrameData::U16(vec![4095 << 4; 8 * 6]), "saturated");
        assert!(cam
            .configure(&CameraSettings {
                exposure_ms: Some(-1.0),
                ..CameraSettings::default()
            })
            .is_err());
        assert!(cam
            .configure(&CameraSettings {
                gain: 100.0,
                ..CameraSettings::default()
            })
            .is_err());
    }

    #[test]
    fn noise_is_repeatable_per_led_so_retakes_match() {
        let bench = SimBench::new();
        let scene = Arc::new(GreyCard {
            width: 16,
            height: 16,
            directions: vec![[0.0, 0.0, 1.0]],
            albedo: 0.4,
        });
        let mut a = bench.camera(scene.clone(), SimCameraConfig::default());
        let mut b = bench.camera(scene, SimCameraConfig::default());
        let req = CaptureRequest {
            led: Some(0),
            level: 255,
        };
        let fa = a.capture(&req).expect("a");
        let _ = b
            .capture(&CaptureRequest {
                led: None,
                level: 0,
            })
            .expect("dark");
        let fb = b.capture(&req).expect("b");
        assert_eq!(fa.data, fb.data);
        let FrameData::U16(v) = &fa.data else {
            panic!("16-bit")
        };
        assert!(v.iter().any(|&x| x != v[0]), "noise present");
    }

    #[test]
    fn faults_disconnect_corrupt_silent() {
        let bench = SimBench::new();
        let scene = Arc::new(GreyCard {
            width: 4,
            height: 4,
            directions: vec![[0.0, 0.0, 1.0]],
            albedo: 0.4,
        });
        let mut cam = bench.camera(
            scene,
            SimCameraConfig {
                disconnect_after: Some(3),
                corrupt_frames: vec![1],
                ..SimCameraConfig::default()
            },
        );
        let req = CaptureRequest {
            led: Some(0),
            level: 255,
        };
        assert!(cam.capture(&req).expect("0").is_consistent());
        assert!(!cam.capture(&req).expect("1").is_consistent());
        assert!(cam.capture(&req).expect("2").is_consistent());
        let e = cam.capture(&req).expect_err("gone");
        assert_eq!(e.kind, ErrorKind::Disconnected);
        let mut dome = bench.dome(
            vec![[0.0, 0.0, 1.0]],
            DomeFaults {
                silent_after: Some(1),
                faulty_leds: vec![0],
                ..DomeFaults::default()
            },
        );
        assert_eq!(dome.light(0, 255).expect_err("faulty").led_fault, Some(0));
        assert_eq!(dome.all_off().expect_err("silent").kind, ErrorKind::Timeout);
    }

    #[test]
    fn white_sheet_subject() {
        let bench = SimBench::new();
        let mut cam = card(&bench);
        cam.configure(&CameraSettings {
            pixel_format: Some(PixelFormat::Rgb8),
            ..CameraSettings::default()
        })
        .expect("cfg");
        bench.set_subject(Subject::WhiteSheet);
        let f = cam
            .capture(&CaptureRequest {
                led: Some(0),
                level: 255,
            })
            .expect("frame");
        assert_eq!(f.data, FrameData::U8(vec![217; 8 * 6 * 3]));
    }
}

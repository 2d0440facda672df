//! What a session is asked to do and what it reports: its options, the
//! pause and abort it obeys, its progress events, its summary and its errors.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use wedgelight_hal::{DeviceError, ErrorKind, PixelFormat};
use wedgelight_processing::capture::{FrameState, Subject};

use crate::{Sentence, Setting};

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
    /// Its advice names settings (`--resume` on the command line).
    pub message: Sentence,
}

impl std::fmt::Display for SessionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for SessionError {}

impl From<SessionError> for crate::Error {
    fn from(e: SessionError) -> Self {
        Self::new(e.message)
    }
}

pub(super) fn folder_err(message: impl Into<Sentence>) -> SessionError {
    SessionError {
        kind: None,
        aborted: false,
        message: message.into(),
    }
}

pub(super) fn device_error(e: &DeviceError, out: &Path, done: usize, total: usize) -> SessionError {
    let fix = if e.kind == ErrorKind::InvalidConfiguration {
        "fix the settings".to_owned()
    } else {
        e.kind.advice().to_owned()
    };
    SessionError {
        kind: Some(e.kind),
        aborted: false,
        message: crate::sentence!(
            format!(
                "{e}; {done} of {total} frames are saved in {}; {fix}, then run the same command with ",
                out.display()
            ),
            Setting::Resume,
        ),
    }
}

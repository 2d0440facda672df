//! The one error type of the CLI: a plain sentence and an exit status.

use std::fmt;

use wedgelight_core::Setting;

/// A user-facing failure: one sentence naming the file or device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CliError {
    message: String,
    code: u8,
}

impl CliError {
    /// A failure caused by the input (status 1).
    #[must_use]
    pub fn new(message: impl Into<String>) -> Self {
        Self {
            message: message.into(),
            code: 1,
        }
    }

    /// A command-line usage error (status 2).
    #[must_use]
    pub fn usage(message: impl Into<String>) -> Self {
        Self {
            message: message.into(),
            code: 2,
        }
    }

    #[must_use]
    pub fn exit_code(&self) -> u8 {
        self.code
    }

    #[must_use]
    pub fn message(&self) -> &str {
        &self.message
    }
}

impl fmt::Display for CliError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let m = self.message.trim_end();
        // Keep it one sentence: flatten line breaks from underlying errors.
        let m = m.replace(['\n', '\r'], " ");
        if m.ends_with(['.', '!', '?']) {
            write!(f, "{m}")
        } else {
            write!(f, "{m}.")
        }
    }
}

impl std::error::Error for CliError {}

/// Processing's errors through the core, which words them (and adds the
/// advice that names a flag) for every front end alike.
macro_rules! through_core {
    ($($t:ty),*) => {$(
        impl From<$t> for CliError {
            fn from(e: $t) -> Self {
                wedgelight_core::Error::from(e).into()
            }
        }
    )*};
}

through_core!(
    wedgelight_processing::lp::LpError,
    wedgelight_processing::calibration::CalibrationError,
    wedgelight_processing::ps::PsError,
    wedgelight_processing::maps::MapError,
    wedgelight_processing::capture::CaptureFolderError,
    wedgelight_processing::dome::DomeError,
    wedgelight_processing::stack::StackError,
    wedgelight_processing::bands::BandError,
    wedgelight_core::capture::session::SessionError
);

impl From<wedgelight_core::Error> for CliError {
    fn from(e: wedgelight_core::Error) -> Self {
        let message = e.render(&|s| flag(s).to_owned());
        if e.is_options() {
            Self::usage(message)
        } else {
            Self::new(message)
        }
    }
}

/// The flag that sets a setting the core's advice names.
#[must_use]
pub fn flag(setting: Setting) -> &'static str {
    match setting {
        Setting::Out => "--out",
        Setting::Resume => "--resume",
        Setting::Force => "--force",
        Setting::ScratchDir => "--scratch-dir",
        Setting::ScratchLimit => "--scratch-limit",
        Setting::MemoryLimit => "--memory-limit",
        Setting::InputTransfer => "--input-transfer",
        Setting::DomeGeometry => "--dome-geometry",
        Setting::White => "--white",
        Setting::Mask => "--mask",
        Setting::Calibration => "--calibration",
        Setting::LightIntensities => "--light-intensities",
        Setting::PtmJpeg => "--ptm-jpeg",
        Setting::Level => "--level",
        Setting::PixelFormat => "--pixel-format",
        Setting::ExposureMs => "--exposure-ms",
        Setting::Gain => "--gain",
        Setting::FNumber => "--f-number",
        Setting::Gpu => "--gpu",
        Setting::Linear => "--linear",
    }
}

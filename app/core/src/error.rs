//! The one error type of the core: what went wrong, in one sentence naming
//! the file or device, and of which kind, so that each front end can answer
//! in its own words (the CLI with an exit status, the kiosk on its screen).

/// A failure of a core operation. What was saved before it is intact.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    /// A file, folder or device that the run was given is missing, damaged
    /// or unfit, or an output cannot be written.
    #[error("{}", one_sentence(.0))]
    Input(String),
    /// Options that do not go together, or a value outside its range: the
    /// request itself is wrong, whatever the files hold.
    #[error("{}", one_sentence(.0))]
    Options(String),
    /// The caller asked the run to stop.
    #[error("processing was cancelled.")]
    Cancelled,
}

impl Error {
    /// A failure caused by the input.
    #[must_use]
    pub fn new(message: impl Into<String>) -> Self {
        Self::Input(message.into())
    }

    /// A request whose options make no sense together.
    #[must_use]
    pub fn options(message: impl Into<String>) -> Self {
        Self::Options(message.into())
    }

    /// The sentence, as the front ends show it.
    #[must_use]
    pub fn message(&self) -> String {
        self.to_string()
    }

    /// True when the request, not its input, is at fault.
    #[must_use]
    pub fn is_options(&self) -> bool {
        matches!(self, Self::Options(_))
    }
}

/// Keeps a message one sentence: line breaks of underlying errors
/// flattened, and a full stop at its end.
fn one_sentence(message: &str) -> String {
    let m = message.trim_end().replace(['\n', '\r'], " ");
    if m.ends_with(['.', '!', '?']) {
        m
    } else {
        format!("{m}.")
    }
}

macro_rules! from_display {
    ($($t:ty),*) => {$(
        impl From<$t> for Error {
            fn from(e: $t) -> Self {
                Self::new(e.to_string())
            }
        }
    )*};
}

from_display!(
    wedgelight_processing::lp::LpError,
    wedgelight_processing::stack::StackError,
    wedgelight_processing::calibration::CalibrationError,
    wedgelight_processing::ps::PsError,
    wedgelight_processing::maps::MapError,
    wedgelight_processing::capture::CaptureFolderError,
    wedgelight_processing::bands::BandError,
    wedgelight_processing::dome::DomeError,
    wedgelight_formats::pyramid::PyramidError
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_becomes_one_sentence() {
        let e = Error::new("frame 3 cannot be read:\nit is truncated");
        assert_eq!(e.to_string(), "frame 3 cannot be read: it is truncated.");
        assert_eq!(Error::options("done!").to_string(), "done!");
        assert!(Error::options("x").is_options() && !Error::new("x").is_options());
    }
}

//! The error vocabulary every device shares, shaped like embedded-hal's:
//! each backend has its own error type, and each maps onto a small
//! [`ErrorKind`] so that the kiosk can decide "retry" or "reconnect" without
//! knowing the backend.

use std::fmt;

/// The small set of failure kinds every device error maps onto.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ErrorKind {
    /// The device is gone (cable pulled, powered off): reconnect.
    Disconnected,
    /// The device did not answer in time: retry.
    Timeout,
    /// The device is in use elsewhere: wait, then retry.
    Busy,
    /// The request does not fit what the device can do: change the settings.
    InvalidConfiguration,
    /// The device sent damaged data (lost packets, a cut transfer): take it again.
    Corrupt,
    /// This binary cannot drive the device here: its backend was left out of
    /// the build, or the system library it opens is not installed.
    Unsupported,
    /// The operating system failed to talk to the device.
    Io,
    Other,
}

impl ErrorKind {
    /// Whether repeating the same call may succeed.
    #[must_use]
    pub fn is_transient(self) -> bool {
        matches!(self, Self::Timeout | Self::Busy | Self::Corrupt)
    }

    /// What to tell a person, in a few words.
    #[must_use]
    pub fn advice(self) -> &'static str {
        match self {
            Self::Disconnected => "check the cable and reconnect the device",
            Self::Timeout => "retry; if it keeps happening, power-cycle the device",
            Self::Busy => "close the other program using the device, then retry",
            Self::InvalidConfiguration => "change the settings to ones the device supports",
            Self::Corrupt => "retry; if it keeps happening, check the cable and the network",
            Self::Unsupported => {
                "install what the message names, or choose a device this machine supports"
            }
            Self::Io => "reconnect the device; check its permissions",
            Self::Other => "retry; if it keeps happening, reconnect the device",
        }
    }

    /// What to tell a person at the kiosk, who has no manual: the same
    /// advice as [`advice`](Self::advice), in whole sentences naming the
    /// kiosk's buttons and screens.
    #[must_use]
    pub fn kiosk_advice(self) -> &'static str {
        match self {
            Self::Disconnected => {
                "Reconnect the dome and the camera (check both cables), then press Resume capture. Nothing already saved is lost."
            }
            Self::Timeout => {
                "The device did not answer in time. Press Retry; if it happens again, switch the dome off and on."
            }
            Self::Busy => "Another program is using the device. Close it, then press Retry.",
            Self::Unsupported => {
                "This kiosk cannot drive that device yet: the message says what to install. Choose another on the Hardware screen."
            }
            Self::Corrupt => {
                "The camera kept sending damaged frames. Check its cable (or network link), then press Retry."
            }
            Self::InvalidConfiguration => {
                "The settings do not suit this device. Go back to Hardware or Calibration and change them."
            }
            Self::Io | Self::Other => {
                "Press Retry. If it happens again, restart the kiosk: it reopens where it was."
            }
        }
    }
}

impl fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Disconnected => "disconnected",
            Self::Timeout => "timeout",
            Self::Busy => "busy",
            Self::InvalidConfiguration => "invalid configuration",
            Self::Corrupt => "corrupt data",
            Self::Unsupported => "unsupported",
            Self::Io => "I/O error",
            Self::Other => "other",
        })
    }
}

/// Implemented by every backend's error type.
pub trait Error: std::error::Error + Send + Sync + 'static {
    fn kind(&self) -> ErrorKind;
}

/// Like embedded-hal's `ErrorType`: ties a device to its error type.
pub trait ErrorType {
    type Error: Error;
}

impl<T: ErrorType + ?Sized> ErrorType for Box<T> {
    type Error = T::Error;
}

/// The error of every backend in this crate: a kind, the device it concerns
/// (its spec, such as `serial:/dev/ttyACM0`) and one sentence of detail.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceError {
    pub kind: ErrorKind,
    pub device: String,
    pub message: String,
    /// Set when a dome reports that one LED is faulty (the rest still work).
    pub led_fault: Option<usize>,
}

impl DeviceError {
    pub fn new(kind: ErrorKind, device: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            kind,
            device: device.into(),
            message: message.into(),
            led_fault: None,
        }
    }

    /// A dome's report that LED `led` is faulty.
    pub fn led_fault(device: impl Into<String>, led: usize, message: impl Into<String>) -> Self {
        Self {
            led_fault: Some(led),
            ..Self::new(ErrorKind::Other, device, message)
        }
    }

    /// Maps an OS error, keeping timeouts and vanished devices apart.
    pub fn from_io(device: impl Into<String>, what: &str, e: &std::io::Error) -> Self {
        use std::io::ErrorKind as K;
        let kind = match e.kind() {
            K::TimedOut | K::WouldBlock => ErrorKind::Timeout,
            K::NotFound
            | K::BrokenPipe
            | K::NotConnected
            | K::ConnectionReset
            | K::UnexpectedEof => ErrorKind::Disconnected,
            K::PermissionDenied => ErrorKind::Io,
            K::ResourceBusy => ErrorKind::Busy,
            _ if e.raw_os_error() == Some(5) || e.raw_os_error() == Some(19) => {
                // EIO / ENODEV: what Linux returns once a USB serial adapter is unplugged.
                ErrorKind::Disconnected
            }
            _ => ErrorKind::Io,
        };
        Self::new(kind, device, format!("{what}: {e}"))
    }
}

impl fmt::Display for DeviceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.device, self.message)
    }
}

impl std::error::Error for DeviceError {}

impl Error for DeviceError {
    fn kind(&self) -> ErrorKind {
        self.kind
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_has_both_sentences_of_advice() {
        use ErrorKind as K;
        let all = [
            K::Disconnected,
            K::Timeout,
            K::Busy,
            K::InvalidConfiguration,
            K::Corrupt,
            K::Unsupported,
            K::Io,
            K::Other,
        ];
        for k in all {
            assert!(!k.advice().is_empty(), "{k}");
            assert!(k.kiosk_advice().ends_with('.'), "{k}");
        }
        assert!(K::Disconnected.kiosk_advice().contains("Resume capture"));
    }

    #[test]
    fn transient_kinds() {
        assert!(ErrorKind::Timeout.is_transient());
        assert!(!ErrorKind::Disconnected.is_transient());
    }

    #[test]
    fn io_errors_map_to_kinds() {
        let e = std::io::Error::from(std::io::ErrorKind::TimedOut);
        assert_eq!(
            DeviceError::from_io("d", "read", &e).kind(),
            ErrorKind::Timeout
        );
        let e = std::io::Error::from_raw_os_error(5);
        assert_eq!(
            DeviceError::from_io("d", "read", &e).kind(),
            ErrorKind::Disconnected
        );
        let shown = DeviceError::from_io("serial:/dev/x", "read", &e).to_string();
        assert!(shown.starts_with("serial:/dev/x: read: "), "{shown}");
    }
}

//! Hardware abstraction of Wedgelight: one trait per device role.
//!
//! The device traits (camera, dome) and their backends arrive with the HAL
//! issue. What is here already is the error vocabulary they share, so that
//! the kiosk can decide "retry" or "reconnect" without knowing the backend.

/// The small set of failure kinds every device error maps onto.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The device is gone (cable pulled, powered off): reconnect.
    Disconnected,
    /// The device did not answer in time: retry.
    Timeout,
    /// The device is in use elsewhere: wait, then retry.
    Busy,
    /// The request does not fit what the device can do: change the settings.
    InvalidConfiguration,
    /// The operating system failed to talk to the device.
    Io,
    Other,
}

impl ErrorKind {
    /// Whether repeating the same call may succeed.
    #[must_use]
    pub fn is_transient(self) -> bool {
        matches!(self, Self::Timeout | Self::Busy)
    }
}

/// Implemented by every backend's error type.
pub trait Error: std::error::Error {
    fn kind(&self) -> ErrorKind;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transient_kinds() {
        assert!(ErrorKind::Timeout.is_transient());
        assert!(!ErrorKind::Disconnected.is_transient());
    }
}

//! Errors across the boundary: a `processing` error becomes the
//! [`PluginError`] a plugin returns (its status says cancelled, bad input
//! or failed); a failed call becomes the sentence the host shows.

use wedgelight_plugin_api::{CallError, LoadedPlugin, PluginError};
use wedgelight_processing::calibration::CalibrationError;
use wedgelight_processing::hsh::HshError;
use wedgelight_processing::ps::PsError;
use wedgelight_processing::ptm::PtmError;
use wedgelight_processing::relight::RelightError;

/// A `processing` error as a plugin returns it, keeping its sentence.
pub trait ToPluginError {
    /// The error, with the status that says what went wrong.
    fn to_plugin_error(&self) -> PluginError;
}

impl ToPluginError for PsError {
    fn to_plugin_error(&self) -> PluginError {
        match self {
            Self::Cancelled => PluginError::cancelled(),
            other => PluginError::failed(other.to_string()),
        }
    }
}

impl ToPluginError for PtmError {
    fn to_plugin_error(&self) -> PluginError {
        match self {
            Self::Cancelled => PluginError::cancelled(),
            Self::OutputSize(m) => PluginError::bad_input(m.clone()),
            other => PluginError::failed(other.to_string()),
        }
    }
}

impl ToPluginError for HshError {
    fn to_plugin_error(&self) -> PluginError {
        PluginError::failed(self.to_string())
    }
}

/// A style or a setup the filter cannot render is the host's input.
impl ToPluginError for RelightError {
    fn to_plugin_error(&self) -> PluginError {
        PluginError::bad_input(self.to_string())
    }
}

/// The host's calibration, refused.
impl ToPluginError for CalibrationError {
    fn to_plugin_error(&self) -> PluginError {
        PluginError::bad_input(self.to_string())
    }
}

/// Host side: the sentence for a call that failed, naming the plugin, its
/// file and its role ("solver", "PTM fitter", "filter"...):
/// `solver plugin ps-robust (/path/libwedgelight_plugin_ps.so) failed: ...`.
#[must_use]
pub fn call_failed(role: &str, plugin: &LoadedPlugin, e: &CallError) -> String {
    format!(
        "{role} plugin {} ({}) failed: {}",
        plugin.id,
        plugin.path.display(),
        e.message
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use wedgelight_plugin_api::Status;

    #[test]
    fn each_error_keeps_its_sentence_and_gets_its_status() {
        assert_eq!(
            PsError::Cancelled.to_plugin_error(),
            PluginError::cancelled()
        );
        assert_eq!(
            PtmError::Cancelled.to_plugin_error().status,
            Status::Cancelled
        );
        let e = PtmError::OutputSize("6 per pixel".into()).to_plugin_error();
        assert_eq!(
            (e.status, e.message.as_str()),
            (Status::BadInput, "6 per pixel")
        );
        let e = PtmError::TooFewLights(3).to_plugin_error();
        assert_eq!(e.status, Status::Failed);
        assert_eq!(e.message, PtmError::TooFewLights(3).to_string());
    }
}

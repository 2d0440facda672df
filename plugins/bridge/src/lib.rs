//! The bridge between `wedgelight-processing`'s types and the plugin API's,
//! used by both sides of the boundary: the host (`app/core/src/plugins.rs`) and
//! the plugin shims (`plugins/ps`, `ptm`, `npr`).
//!
//! - [`stack`]: `StackView` ⇄ `StackRef`;
//! - [`maps`]: the host's per-pixel maps ⇄ the flat buffers of a call;
//! - [`lights`]: directions (`&[Vec3]` ⇄ flat `f32`), masks, the light
//!   calibration as JSON;
//! - [`progress`]: `processing::Progress` ⇄ the call's progress and cancel;
//! - [`options`]: the versioned JSON documents, and their one parser;
//! - [`errors`]: processing errors → [`PluginError`], a failed call → the
//!   host's sentence.
//!
//! Everything here is a conversion: no algorithm, no I/O.

pub mod errors;
pub mod lights;
pub mod maps;
pub mod options;
pub mod progress;
pub mod stack;

pub use errors::{call_failed, ToPluginError};
pub use options::{parse_versioned, Versioned, Wording};

#[doc(no_inline)]
pub use wedgelight_plugin_api::PluginError;

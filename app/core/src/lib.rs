//! Wedgelight's headless core: what every front end (the CLI, batch, the
//! kiosk, the benchmarks) runs.
//!
//! - [`pipeline`]: a capture folder or `.lp` to maps, fits, depth and the
//!   report, in typed stages; progress goes to the caller's
//!   [`pipeline::ProgressSink`].
//! - [`capture`]: capture sessions on any `hal` devices, resumable, and the
//!   simulated bench's tablet.
//! - [`outputs`]: the one way results are written (staged, journaled,
//!   never over a file Wedgelight did not write or over an input).
//! - [`plugins`]: the process's plugin host and the calls through it.
//! - [`store`], [`w3c`], [`csv`]: the annotation database's client and its
//!   exchange formats.
//!
//! It has no clap, egui, wgpu or terminal code, and its errors ([`Error`])
//! name no command-line flag's spelling of their own: a front end words them.

pub mod calibration;
pub mod capture;
pub mod csv;
pub mod error;
pub mod outputs;
pub mod pipeline;
pub mod plugins;
pub mod store;
pub mod w3c;

pub use error::{Error, Sentence, Setting};

/// What a panic said: its `&str` or `String` payload.
#[must_use]
pub fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown failure".to_owned())
}

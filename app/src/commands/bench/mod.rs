//! `wedgelight bench`: the speed and memory bars on a realistic stack.
//!
//! Generates (once, then reuses) a simulated capture of 256 RGB 8-bit PNGs
//! of 1600x1200, then times `wedgelight process` on it in a child process, so
//! that the wall time and peak memory are those a user sees.
//!
//! That default benchmark is `process.rs`, on the set `dataset.rs` makes;
//! the others, each a flag of `bench`, are one a file beside them. All share
//! [`BenchArgs`], the machine's name and the median held here.

use std::path::PathBuf;

mod dataset;
mod decode;
mod depth;
mod plugins;
mod preview;
mod process;
mod relight;

pub use decode::decoders;
pub use depth::{depth_at_size, ptm_and_depth};
pub use plugins::plugin_overhead;
pub use preview::preview_latency;
pub use process::{run, BenchResult};
pub use relight::relight_fps;

#[derive(Debug, Clone)]
pub struct BenchArgs {
    pub dir: PathBuf,
    pub images: usize,
    pub width: usize,
    pub height: usize,
    pub solver: String,
    /// 8 or 16 bits per sample.
    pub bits: u32,
    /// `process --memory-limit`, passed through.
    pub memory_limit: Option<String>,
    /// `process --ptm`.
    pub ptm: bool,
    /// Save the frames as a camera does (sRGB JPEG at this quality) instead of linear PNG.
    pub jpeg: Option<u8>,
    /// Near lights (a 50 cm dome over a 100 mm field), processed with the
    /// dome's `.dome` and, on the same frames, as distant lights.
    pub near: bool,
    pub regenerate: bool,
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned())
}

/// NaN for no rounds (none are run with fewer than one).
fn median(v: &mut [f64]) -> f64 {
    wedgelight_processing::stats::median_in_place(v).unwrap_or(f64::NAN)
}

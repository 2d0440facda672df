//! Progress reporting and cancellation for long computations.
//!
//! Algorithms take a `&Progress` so that the CLI can draw a bar and the kiosk
//! can show progress and cancel, without this crate knowing about either.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

type Callback<'a> = dyn Fn(&str, usize, usize) + Sync + 'a;

/// Shared progress state: a callback for `(stage, done, total)` and a cancel flag.
pub struct Progress<'a> {
    callback: Option<&'a Callback<'a>>,
    cancel: Option<&'a AtomicBool>,
    done: AtomicUsize,
}

impl std::fmt::Debug for Progress<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Progress")
            .field("done", &self.done.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

impl<'a> Progress<'a> {
    /// No reporting and no cancellation.
    #[must_use]
    pub fn none() -> Self {
        Self {
            callback: None,
            cancel: None,
            done: AtomicUsize::new(0),
        }
    }

    #[must_use]
    pub fn new(callback: &'a Callback<'a>) -> Self {
        Self {
            callback: Some(callback),
            cancel: None,
            done: AtomicUsize::new(0),
        }
    }

    /// Cancel the computation when `flag` becomes true.
    #[must_use]
    pub fn with_cancel(mut self, flag: &'a AtomicBool) -> Self {
        self.cancel = Some(flag);
        self
    }

    /// Starts a stage of `total` units.
    pub fn start(&self, stage: &str, total: usize) {
        self.done.store(0, Ordering::Relaxed);
        if let Some(cb) = self.callback {
            cb(stage, 0, total);
        }
    }

    /// Adds `units` finished units to the current stage.
    pub fn advance(&self, stage: &str, units: usize, total: usize) {
        let done = self.done.fetch_add(units, Ordering::Relaxed) + units;
        if let Some(cb) = self.callback {
            cb(stage, done.min(total), total);
        }
    }

    /// Reports an absolute position (for progress relayed from elsewhere,
    /// such as a plugin).
    pub fn set(&self, stage: &str, done: usize, total: usize) {
        self.done.store(done, Ordering::Relaxed);
        if let Some(cb) = self.callback {
            cb(stage, done.min(total), total);
        }
    }

    #[must_use]
    pub fn is_cancelled(&self) -> bool {
        self.cancel.is_some_and(|c| c.load(Ordering::Relaxed))
    }
}

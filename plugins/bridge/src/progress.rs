//! Progress and cancel across the boundary. `processing` reports through a
//! [`Progress`] (`usize` units, an `AtomicBool` to cancel); a call carries
//! `(stage, done, total)` callbacks in `u64` and a cancel query.

use std::sync::atomic::{AtomicBool, Ordering};

use wedgelight_plugin_api::{CancelFn, Context, ProgressFn};
use wedgelight_processing::Progress;

/// Plugin side: runs `f` with a [`Progress`] that relays to the host's
/// context and stops the computation once the host asks to cancel (checked
/// at each report, from any thread).
pub fn with_progress<R>(ctx: &Context<'_>, f: impl FnOnce(&Progress<'_>) -> R) -> R {
    let cancel = AtomicBool::new(false);
    let callback = |stage: &str, done: usize, total: usize| {
        ctx.progress(stage, done as u64, total as u64);
        if ctx.is_cancelled() {
            cancel.store(true, Ordering::Relaxed);
        }
    };
    let progress = Progress::new(&callback).with_cancel(&cancel);
    f(&progress)
}

/// Host side: runs `f` with the callbacks a plugin call takes, relaying the
/// plugin's progress to `progress` and its cancel queries to `progress`'s flag.
pub fn with_host_progress<R>(
    progress: &Progress<'_>,
    f: impl FnOnce(ProgressFn<'_>, CancelFn<'_>) -> R,
) -> R {
    let on_progress =
        |stage: &str, done: u64, total: u64| progress.set(stage, done as usize, total as usize);
    let cancelled = || progress.is_cancelled();
    f(&on_progress, &cancelled)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[test]
    fn progress_and_cancel_cross_both_ways() {
        let seen = Mutex::new(Vec::new());
        let record = |stage: &str, done: usize, total: usize| {
            seen.lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .push((stage.to_owned(), done, total));
        };
        let flag = AtomicBool::new(false);
        let host = Progress::new(&record).with_cancel(&flag);
        // Host → call callbacks → a plugin's context → processing's progress.
        with_host_progress(&host, |on_progress, cancelled| {
            wedgelight_plugin_api::in_process(Some(on_progress), Some(cancelled), |ctx| {
                with_progress(ctx, |p| {
                    p.set("solve", 3, 10);
                    assert!(!p.is_cancelled());
                    flag.store(true, Ordering::Relaxed);
                    p.set("solve", 4, 10);
                    assert!(p.is_cancelled(), "the host's cancel reaches processing");
                });
            });
        });
        let seen = seen
            .into_inner()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        assert_eq!(
            seen,
            vec![("solve".to_owned(), 3, 10), ("solve".to_owned(), 4, 10)]
        );
    }
}

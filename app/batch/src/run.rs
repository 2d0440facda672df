//! Running units: the local batch's `--jobs` slots and a Slurm task's slice
//! alike. Each unit is checked again just before it runs (its inputs may
//! have changed since the plan, or another run may have done it), then
//! processed with the pipeline's staged, all-or-nothing write.

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;
use wedgelight_processing::capture::sha256_hex;

use super::fingerprint;
use super::plan::{self, Plan, Standing};
use super::state::{Outcome, Writer};
use wedgelight_core::pipeline::report::BatchStamp;
use wedgelight_core::pipeline::Options;
use wedgelight_core::Error;

/// Counts of a run of units.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    pub done: usize,
    pub skipped: usize,
    pub failed: usize,
}

/// How one unit ended: the outcome, why when not done, and how many
/// warnings its report holds.
fn run_unit(plan: &Plan, index: usize) -> (Outcome, Option<String>, usize) {
    let unit = &plan.units[index];
    let out = match plan.unit_dir(index) {
        Ok(out) => out,
        Err(why) => return (Outcome::Failed, Some(why), 0),
    };
    let fp = fingerprint::of_unit(&unit.input, unit.kind);
    if !plan.redo && plan::standing(&out, &fp.digest, &plan.options_digest) == Standing::UpToDate {
        return (Outcome::Skipped, Some("up to date".to_owned()), 0);
    }
    // No progress: many units run at once, and the batch draws its own bar.
    let mut opts = Options::new(&unit.input, &out, plan.process.clone());
    opts.process.memory_limit_bytes = Some(plan.memory_limit_bytes);
    // Units running at once must not share a band store (a run removes
    // the stale stores it finds in its scratch folder): each has a folder
    // of its own, named flat (by its result's path) so no tree is left.
    let scratch = match plan
        .process
        .scratch_dir
        .as_deref()
        .map(scratch_root)
        .transpose()
    {
        Ok(root) => root.map(|r| {
            let key = sha256_hex(unit.result.to_string_lossy().as_bytes());
            r.join(format!("wedgelight-unit-{}", &key[..16]))
        }),
        Err(e) => return (Outcome::Failed, Some(e), 0),
    };
    // The pipeline makes the folder, and says so when it cannot.
    opts.process.scratch_dir.clone_from(&scratch);
    opts.batch = Some(BatchStamp {
        input_fingerprint: fp.digest,
        options_digest: plan.options_digest.clone(),
    });
    let ran = std::panic::catch_unwind(AssertUnwindSafe(|| wedgelight_core::pipeline::run(&opts)));
    if let Some(dir) = &scratch {
        // Empty once the run has removed its band store.
        let _ = std::fs::remove_dir(dir);
    }
    match ran {
        Ok(Ok(outcome)) => (Outcome::Done, None, outcome.report.warnings.len()),
        Ok(Err(e)) => {
            let mut why = e.to_string();
            // The pipeline's advice names the unit's share, not the flag.
            if (why.contains("--memory-limit")
                || e.settings()
                    .contains(&wedgelight_core::Setting::MemoryLimit))
                && plan.process.memory_limit_bytes != Some(plan.memory_limit_bytes)
            {
                why.push_str(&format!(
                    " (in this batch each unit gets {} MiB, its share of the budget)",
                    plan.memory_limit_bytes >> 20
                ));
            }
            (Outcome::Failed, Some(why), 0)
        }
        Err(panic) => {
            let what = wedgelight_core::panic_text(panic.as_ref());
            (
                Outcome::Failed,
                Some(format!(
                    "internal error while processing {} ({what}); please report this",
                    unit.input.display()
                )),
                0,
            )
        }
    }
}

/// The scratch folder as the plan gives it: a path, or `$NAME` for a
/// folder the task's environment names (`$TMPDIR` on a node), expanded
/// where the unit runs.
fn scratch_root(given: &Path) -> Result<PathBuf, String> {
    let text = given.to_string_lossy();
    let Some(name) = text.strip_prefix('$') else {
        return Ok(given.to_path_buf());
    };
    match std::env::var_os(name) {
        Some(v) if !v.is_empty() => Ok(PathBuf::from(v)),
        _ => Err(format!(
            "--scratch-dir ${name} names an environment variable that is not set where the unit ran"
        )),
    }
}

/// What a caller sees as units end.
pub trait Watch: Sync {
    fn ended(&self, index: usize, outcome: Outcome, reason: Option<&str>);
}

/// Runs `units` (indices into the plan) on `slots` at once, each slot with
/// a pool of `plan.threads` threads, appending a record per unit to
/// `writer`. A failed unit is recorded and the rest go on; only a record
/// that cannot be written stops the run (its result would be lost).
pub fn run_units(
    plan: &Plan,
    units: &[usize],
    slots: usize,
    writer: &mut Writer,
    watch: &dyn Watch,
) -> Result<Counts, Error> {
    let next = AtomicUsize::new(0);
    let shared = Mutex::new((writer, Counts::default(), None::<Error>));
    let slots = slots.clamp(1, units.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..slots {
            scope.spawn(|| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(plan.threads.max(1))
                    .build();
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&index) = units.get(i) else { break };
                    let started = Instant::now();
                    let (outcome, reason, warnings) = match &pool {
                        Ok(pool) => pool.install(|| run_unit(plan, index)),
                        Err(_) => run_unit(plan, index),
                    };
                    let seconds = started.elapsed().as_secs_f64();
                    let Ok(mut guard) = shared.lock() else { break };
                    let (writer, counts, error) = &mut *guard;
                    if error.is_some() {
                        break;
                    }
                    match outcome {
                        Outcome::Done => counts.done += 1,
                        Outcome::Skipped => counts.skipped += 1,
                        Outcome::Failed => counts.failed += 1,
                    }
                    if let Err(e) = writer.record(index, outcome, reason.clone(), seconds, warnings)
                    {
                        *error = Some(e);
                        break;
                    }
                    drop(guard);
                    watch.ended(index, outcome, reason.as_deref());
                }
            });
        }
    });
    let (_, counts, error) = shared
        .into_inner()
        .map_err(|_| Error::new("a batch worker stopped unexpectedly".to_owned()))?;
    match error {
        Some(e) => Err(e),
        None => Ok(counts),
    }
}

//! Where a batch stands: `batch --status`, and the checks that keep two
//! batches from planning over each other in one results folder.

use std::path::Path;

use super::plan::Plan;
use super::slurm;
use super::state::Summary;
use wedgelight_core::Error;

/// Held by the batch that plans and runs in a results folder.
pub const LOCK_NAME: &str = "batch.lock";

/// Takes `RESULTS/batch.lock`, or says that another batch holds it.
pub fn lock(results: &Path) -> Result<std::fs::File, Error> {
    let path = results.join(LOCK_NAME);
    let file = std::fs::File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| Error::new(format!("{} cannot be opened: {e}", path.display())))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(Error::new(format!(
            "another `wedgelight batch` is planning or running in {}; wait for it to end",
            results.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(Error::new(format!(
            "{} cannot be locked: {e}",
            path.display()
        ))),
    }
}

/// A new plan must not change the slices of an array still in the queue,
/// nor clear its records: refused unless the last job is known to be gone.
pub fn refuse_if_array_runs(results: &Path) -> Result<(), Error> {
    let Some(job) = slurm::Job::read(results) else {
        return Ok(());
    };
    let record = results.join(slurm::JOB_NAME);
    let busy = |what: String| {
        Error::new(format!(
            "{what}; wait for it (`wedgelight batch --status {}`) or cancel it (scancel {}), and delete {} if it is gone",
            slurm::shell_quote(&results.display().to_string()),
            job.job_ids().join(" "),
            record.display()
        ))
    };
    for id in job.job_ids() {
        match slurm::queued_tasks(&id, job.cluster.as_deref()) {
            Some(0) => {}
            Some(n) => {
                return Err(busy(format!(
                    "job {id} of the last batch in {} still has {n} tasks queued or running",
                    results.display()
                )))
            }
            None => {
                return Err(busy(format!(
                    "squeue cannot tell whether job {id} of the last batch in {} has ended",
                    results.display()
                )))
            }
        }
    }
    Ok(())
}

/// Whether a batch holds the results folder's lock now.
fn running_here(results: &Path) -> bool {
    std::fs::File::open(results.join(LOCK_NAME))
        .is_ok_and(|f| matches!(f.try_lock_shared(), Err(std::fs::TryLockError::WouldBlock)))
}

/// `batch --status RESULTS`: the summary of the last batch, and where its
/// Slurm jobs stand.
pub fn print(results: &Path) -> Result<(), Error> {
    let plan = Plan::read(&Plan::path(results))?;
    let job = slurm::Job::read(&plan.results).filter(|j| j.run_id == plan.run_id);
    let running = running_here(&plan.results);
    let not_run: Option<String> = match &job {
        Some(j) => {
            let tasks = slurm::queue(&j.job_id, j.cluster.as_deref());
            let queued = tasks.as_ref().map(Vec::len);
            match queued {
                Some(0) => println!("Job array {} has ended.", j.job_id),
                Some(n) => {
                    println!(
                        "Job array {}: {n} of {} tasks still queued or running.",
                        j.job_id, j.tasks
                    );
                    let tasks = tasks.as_deref().unwrap_or_default();
                    if let Some(line) = slurm::pending_text(&j.job_id, tasks) {
                        println!("{line}");
                    }
                    if let Some((reason, advice)) = tasks
                        .iter()
                        .filter(|t| t.state == "PENDING")
                        .find_map(|t| slurm::never_clears(&t.reason).map(|a| (&t.reason, a)))
                    {
                        println!(
                            "Slurm can never start it as submitted (Reason={reason}): cancel it with scancel {}; {advice}.",
                            j.job_id
                        );
                    }
                }
                None => println!(
                    "Job array {}: squeue cannot tell where it stands.",
                    j.job_id
                ),
            }
            if let Some(p) = &j.publish_job_id {
                match slurm::queued_tasks(p, j.cluster.as_deref()) {
                    Some(0) => println!("Publishing job {p} has ended."),
                    Some(_) => println!("Publishing job {p} is queued or running."),
                    None => println!("Publishing job {p}: squeue cannot tell where it stands."),
                }
            }
            (queued == Some(0)).then(|| slurm::not_run_note(j))
        }
        None if plan.slurm && !running => {
            println!("This plan was made for Slurm and not submitted (sbatch refused it, or was not reached): nothing of it ran.");
            Some("the plan was not submitted".to_owned())
        }
        None if running => {
            println!("A batch is running in {} now.", plan.results.display());
            None
        }
        None => Some(LOCAL_NOT_RUN.to_owned()),
    };
    report(&plan, not_run.as_deref(), job.as_ref())
}

/// Why units of a local batch that stopped are not done.
pub const LOCAL_NOT_RUN: &str = "the batch stopped before them; run it again to do them";

/// Prints the summary of the run (and, where an array ended with units
/// unrecorded, its tasks' logs; and the web editions' outcome); an error
/// when a unit failed, or did not run and nothing more will (`not_run`),
/// or a web edition could not be published.
pub fn report(plan: &Plan, not_run: Option<&str>, job: Option<&slurm::Job>) -> Result<(), Error> {
    let summary = Summary::of(plan);
    print!("{}", summary.text(&plan.results, not_run));
    if let (Some(j), Some(_)) = (job, not_run) {
        print!("{}", slurm::early_logs(plan, j, &summary.pending_units));
    }
    let published = match super::publish::last_outcome(plan) {
        Some(outcome) => {
            print!("{}", outcome.text());
            if outcome.failed.is_empty() {
                Ok(())
            } else {
                Err(Error::new(format!(
                    "{} web editions of the batch in {} could not be published",
                    outcome.failed.len(),
                    plan.results.display()
                )))
            }
        }
        None => Ok(()),
    };
    summary.verdict(&plan.results, not_run.is_some())?;
    published
}

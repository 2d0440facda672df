//! Slurm: the plan's units as one job array. The script asks for each
//! task's cores and memory from the plan's budget; each task runs
//! `wedgelight batch --plan RESULTS/batch.json --task $SLURM_ARRAY_TASK_ID`
//! on its slice. We only speak to Slurm through `sbatch` and `squeue`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::plan::Plan;
use crate::CliError;

pub const SCRIPT_NAME: &str = "batch.sbatch";
pub const JOB_NAME: &str = "batch-slurm.json";
pub const LOG_DIR: &str = "batch-slurm";
/// Slurm's default `MaxArraySize` is 1001: indices 0 to 1000.
pub const MAX_TASKS: usize = 1000;

/// The memory a task asks for: the unit's budget, a quarter more for what
/// the pipeline does not plan (decoders, the allocator), and 512 MiB for
/// the process and its plugins.
#[must_use]
pub fn task_memory_mib(memory_limit_bytes: u64) -> u64 {
    (memory_limit_bytes + memory_limit_bytes / 4).div_ceil(1 << 20) + 512
}

/// How many array tasks for `todo` units: one per `units_per_task`, at
/// most [`MAX_TASKS`], at least one.
#[must_use]
pub fn task_count(todo: usize, units_per_task: usize) -> usize {
    todo.div_ceil(units_per_task.max(1)).clamp(1, MAX_TASKS)
}

/// The sbatch script for `plan`, `parallel` tasks at once at most.
#[must_use]
pub fn script(plan: &Plan, exe: &Path, parallel: usize, sbatch_args: &[String]) -> String {
    let results = &plan.results;
    let plan_path = Plan::path(results);
    let quote = |p: &Path| shell_quote(&p.display().to_string());
    // The --slurm-arg options go on sbatch's command line too; here they
    // keep the script whole for a resubmission by hand.
    let extra: String = sbatch_args
        .iter()
        .filter(|a| a.starts_with('-'))
        .map(|a| format!("#SBATCH {a}\n"))
        .collect();
    let tasks = plan.tasks.max(1);
    format!(
        "#!/bin/bash\n\
         # Written by `wedgelight batch --slurm`: {units} units, {todo} to do, in {tasks} array tasks.\n\
         # Task i processes the units to do numbered i, i+{tasks}, i+{twice}, ..., one at a time.\n\
         # RESULTS must be on a filesystem every node sees; so must the wedgelight binary.\n\
         #SBATCH --job-name=wedgelight-batch\n\
         #SBATCH --array=0-{last}%{parallel}\n\
         #SBATCH --cpus-per-task={cpus}\n\
         #SBATCH --mem={mem}M\n\
         #SBATCH --output={log}/%A_%a.out\n\
         {extra}\
         set -eu\n\
         exec {exe} batch --plan {plan} --run-id {run} --task \"$SLURM_ARRAY_TASK_ID\"\n",
        units = plan.units.len(),
        todo = plan.todo().len(),
        twice = 2 * tasks,
        last = tasks - 1,
        parallel = parallel.max(1),
        cpus = plan.threads.max(1),
        mem = task_memory_mib(plan.memory_limit_bytes),
        log = quote(&results.join(LOG_DIR)),
        exe = quote(exe),
        plan = quote(&plan_path),
        run = shell_quote(&plan.run_id),
    )
}

fn shell_quote(s: &str) -> String {
    if s.chars()
        .all(|c| c.is_ascii_alphanumeric() || "/._-+=:,".contains(c))
    {
        s.to_owned()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

/// The submitted job, kept beside the plan for `--status` and `--wait`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Job {
    pub job_id: String,
    pub run_id: String,
    pub tasks: usize,
    pub submitted: String,
    pub sbatch_args: Vec<String>,
}

impl Job {
    pub fn read(results: &Path) -> Option<Self> {
        let bytes = std::fs::read(results.join(JOB_NAME)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }
}

/// Writes the script and submits it: `sbatch --parsable ARGS SCRIPT`.
pub fn submit(plan: &Plan, script_text: &str, sbatch_args: &[String]) -> Result<Job, CliError> {
    let results = &plan.results;
    let script_path = results.join(SCRIPT_NAME);
    wedgelight_processing::capture::write_atomic(&script_path, script_text.as_bytes())
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", script_path.display())))?;
    let logs = results.join(LOG_DIR);
    std::fs::create_dir_all(&logs)
        .map_err(|e| CliError::new(format!("{} cannot be created: {e}", logs.display())))?;
    let out = Command::new("sbatch")
        .arg("--parsable")
        .args(sbatch_args)
        .arg(&script_path)
        .current_dir(results)
        .output()
        .map_err(|e| {
            CliError::new(format!(
                "sbatch cannot be run ({e}); is this a Slurm login node? The script is in {}",
                script_path.display()
            ))
        })?;
    if !out.status.success() {
        let said = String::from_utf8_lossy(&out.stderr);
        return Err(CliError::new(format!(
            "sbatch refused {}: {}",
            script_path.display(),
            one_line(&said)
        )));
    }
    // `--parsable` prints `ID` or `ID;CLUSTER`.
    let text = String::from_utf8_lossy(&out.stdout);
    let job_id = text
        .trim()
        .split(';')
        .next()
        .filter(|id| !id.is_empty() && id.chars().all(|c| c.is_ascii_digit()))
        .ok_or_else(|| {
            CliError::new(format!(
                "sbatch answered {:?}, not a job id",
                one_line(&text)
            ))
        })?
        .to_owned();
    let job = Job {
        job_id,
        run_id: plan.run_id.clone(),
        tasks: plan.tasks,
        submitted: wedgelight_processing::time::now_rfc3339(),
        sbatch_args: sbatch_args.to_vec(),
    };
    let path = results.join(JOB_NAME);
    let json = serde_json::to_vec_pretty(&job)
        .map_err(|e| CliError::new(format!("the job record cannot be encoded: {e}")))?;
    wedgelight_processing::capture::write_atomic(&path, &json)
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", path.display())))?;
    Ok(job)
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The job's array tasks that Slurm still holds (pending or running), or
/// `None` when squeue cannot tell.
#[must_use]
pub fn queued_tasks(job_id: &str) -> Option<usize> {
    let out = Command::new("squeue")
        .args(["-h", "-r", "-j", job_id, "-o", "%i"])
        .output()
        .ok()?;
    if !out.status.success() {
        // A job Slurm has already forgotten: "Invalid job id specified".
        let said = String::from_utf8_lossy(&out.stderr);
        return said.contains("Invalid job id").then_some(0);
    }
    Some(
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter(|l| !l.trim().is_empty())
            .count(),
    )
}

/// Waits until the job has no task left in the queue, calling `tick`
/// between looks (every `every`). Gives up after `squeue` has failed to
/// answer 30 times in a row.
pub fn wait(job: &Job, every: Duration, tick: &mut dyn FnMut()) -> Result<(), CliError> {
    let mut failures = 0;
    loop {
        tick();
        match queued_tasks(&job.job_id) {
            Some(0) => return Ok(()),
            Some(_) => failures = 0,
            None => {
                failures += 1;
                if failures >= 30 {
                    return Err(CliError::new(format!(
                        "squeue stopped answering about job {}; follow it with `wedgelight batch --status`",
                        job.job_id
                    )));
                }
            }
        }
        std::thread::sleep(every);
    }
}

/// Where a task's log goes, for messages.
#[must_use]
pub fn log_path(results: &Path, job_id: &str, task: usize) -> PathBuf {
    results.join(LOG_DIR).join(format!("{job_id}_{task}.out"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_and_memory_come_from_the_budget() {
        assert_eq!(task_count(0, 8), 1);
        assert_eq!(task_count(17, 8), 3);
        assert_eq!(task_count(100_000, 1), MAX_TASKS);
        assert_eq!(task_memory_mib(1 << 30), 1280 + 512);
        assert_eq!(shell_quote("/a/b_c.json"), "/a/b_c.json");
        assert_eq!(shell_quote("/a b/it's"), r"'/a b/it'\''s'");
    }
}

//! Slurm: the plan's units as one job array. The script asks for each
//! task's cores and memory from the plan's budget; each task runs
//! `wedgelight batch --plan RESULTS/batch.json --task $SLURM_ARRAY_TASK_ID`
//! on its slice. We only speak to Slurm through `sbatch` and `squeue`.

use std::path::Path;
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
/// most `max_tasks`, at least one.
#[must_use]
pub fn task_count(todo: usize, units_per_task: usize, max_tasks: usize) -> usize {
    todo.div_ceil(units_per_task.max(1))
        .clamp(1, max_tasks.max(1))
}

/// The most array tasks to use here: [`MAX_TASKS`], or fewer where the
/// site's `MaxArraySize` (from `scontrol show config`) is smaller.
#[must_use]
pub fn max_tasks() -> usize {
    let site = Command::new("scontrol")
        .args(["show", "config"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| {
            String::from_utf8_lossy(&o.stdout).lines().find_map(|l| {
                let (key, value) = l.split_once('=')?;
                (key.trim() == "MaxArraySize")
                    .then(|| value.trim().parse::<usize>().ok())
                    .flatten()
            })
        });
    // Indices run from 0 to MaxArraySize - 1.
    site.map_or(MAX_TASKS, |n| n.saturating_sub(1).clamp(1, MAX_TASKS))
}

/// The sbatch script for `plan`, `parallel` tasks at once at most.
#[must_use]
pub fn script(plan: &Plan, exe: &Path, parallel: usize, sbatch_args: &[String]) -> String {
    let results = &plan.results;
    let plan_path = Plan::path(results);
    let quote = |p: &Path| shell_quote(&p.display().to_string());
    // The --slurm-arg options go on sbatch's command line, where an option
    // and its value may be two words; here they are a note for a
    // resubmission by hand.
    let submitted = std::iter::once("sbatch --parsable".to_owned())
        .chain(sbatch_args.iter().map(|a| shell_quote(a)))
        .chain(std::iter::once(SCRIPT_NAME.to_owned()))
        .collect::<Vec<_>>()
        .join(" ");
    let tasks = plan.tasks.max(1);
    format!(
        "#!/bin/bash\n\
         # Written by `wedgelight batch --slurm`: {units} units, {todo} to do, in {tasks} array tasks.\n\
         # Task i processes the units to do numbered i, i+{tasks}, i+{twice}, ..., one at a time.\n\
         # RESULTS must be on a filesystem every node sees; so must the wedgelight binary.\n\
         # Submitted from RESULTS as: {submitted}\n\
         #SBATCH --job-name=wedgelight-batch\n\
         #SBATCH --array=0-{last}%{parallel}\n\
         #SBATCH --cpus-per-task={cpus}\n\
         #SBATCH --mem={mem}M\n\
         #SBATCH --output={log}/%A_%a.out\n\
         set -eu\n\
         exec {exe} batch --plan {plan} --run-id {run} --task \"$SLURM_ARRAY_TASK_ID\"\n",
        units = plan.units.len(),
        todo = plan.todo().len(),
        twice = 2 * tasks,
        last = tasks - 1,
        parallel = parallel.max(1),
        cpus = plan.threads.max(1),
        mem = task_memory_mib(plan.memory_limit_bytes),
        // `%` starts a pattern in Slurm's file names.
        log = shell_quote(&results.join(LOG_DIR).display().to_string().replace('%', "%%")),
        exe = quote(exe),
        plan = quote(&plan_path),
        run = shell_quote(&plan.run_id),
    )
}

pub(crate) fn shell_quote(s: &str) -> String {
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
    /// The cluster sbatch named (`ID;CLUSTER`, with `--clusters`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cluster: Option<String>,
    pub run_id: String,
    pub tasks: usize,
    pub submitted: String,
    pub sbatch_args: Vec<String>,
    /// With `--publish` and no `--wait`: the job that refreshes the web editions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub publish_job_id: Option<String>,
}

impl Job {
    pub fn read(results: &Path) -> Option<Self> {
        let bytes = std::fs::read(results.join(JOB_NAME)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    /// Writes the record atomically.
    pub fn write(&self, results: &Path) -> Result<(), CliError> {
        let path = results.join(JOB_NAME);
        let json = serde_json::to_vec_pretty(self)
            .map_err(|e| CliError::new(format!("the job record cannot be encoded: {e}")))?;
        wedgelight_processing::capture::write_atomic(&path, &json)
            .map_err(|e| CliError::new(format!("{} cannot be written: {e}", path.display())))
    }

    /// The array's id, and the publishing job's when there is one.
    #[must_use]
    pub fn job_ids(&self) -> Vec<String> {
        std::iter::once(self.job_id.clone())
            .chain(self.publish_job_id.clone())
            .collect()
    }
}

/// The logs of the tasks that ended with units unrecorded, and how many
/// each left: where to read why (a time limit, memory, a cancel).
#[must_use]
pub fn early_logs(plan: &Plan, job: &Job, pending_units: &[usize]) -> String {
    let tasks = plan.tasks.max(1);
    let mut left: std::collections::BTreeMap<usize, usize> = std::collections::BTreeMap::new();
    for (position, index) in plan.todo().into_iter().enumerate() {
        if pending_units.binary_search(&index).is_ok() {
            *left.entry(position % tasks).or_default() += 1;
        }
    }
    left.iter()
        .map(|(task, n)| {
            format!(
                "Task {task} left {n} unit{} unrecorded; its log: {}/{}/{}_{task}.out\n",
                if *n == 1 { "" } else { "s" },
                plan.results.display(),
                LOG_DIR,
                job.job_id
            )
        })
        .collect()
}

/// Why the units of an array that ended are not done, for the summary.
#[must_use]
pub fn not_run_note(job: &Job) -> String {
    format!(
        "their task ended without recording them, killed or cancelled; its log is {}/{}_TASK.out",
        LOG_DIR, job.job_id
    )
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
    let mut args = vec!["--parsable".to_owned()];
    args.extend(sbatch_args.iter().cloned());
    args.push(script_path.display().to_string());
    let what = script_path.display().to_string();
    let (job_id, cluster) = sbatch(&args, results, &what)?;
    let job = Job {
        job_id,
        cluster,
        run_id: plan.run_id.clone(),
        tasks: plan.tasks,
        submitted: wedgelight_processing::time::now_rfc3339(),
        sbatch_args: sbatch_args.to_vec(),
        publish_job_id: None,
    };
    job.write(results)?;
    Ok(job)
}

/// Runs `sbatch ARGS` (which must hold `--parsable`) in `dir`: the job id
/// and the cluster it names (`ID` or `ID;CLUSTER`), or one sentence on
/// what went wrong with `what`.
pub(crate) fn sbatch(
    args: &[String],
    dir: &Path,
    what: &str,
) -> Result<(String, Option<String>), CliError> {
    let out = Command::new("sbatch")
        .args(args)
        .current_dir(dir)
        .output()
        .map_err(|e| {
            CliError::new(format!(
                "sbatch cannot be run ({e}); is this a Slurm login node? {what} was not submitted"
            ))
        })?;
    if !out.status.success() {
        let said = String::from_utf8_lossy(&out.stderr);
        return Err(CliError::new(format!(
            "sbatch refused {what}: {}",
            one_line(&said)
        )));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut parts = text.trim().split(';');
    let job_id = parts
        .next()
        .filter(|id| !id.is_empty() && id.chars().all(|c| c.is_ascii_digit()))
        .ok_or_else(|| {
            CliError::new(format!(
                "sbatch answered {:?} for {what}, not a job id",
                one_line(&text)
            ))
        })?
        .to_owned();
    let cluster = parts
        .next()
        .map(str::trim)
        .filter(|c| !c.is_empty())
        .map(str::to_owned);
    Ok((job_id, cluster))
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The job's array tasks that Slurm still holds (pending or running), or
/// `None` when squeue cannot tell.
#[must_use]
pub fn queued_tasks(job_id: &str, cluster: Option<&str>) -> Option<usize> {
    let mut cmd = Command::new("squeue");
    cmd.args(["-h", "-r", "-j", job_id, "-o", "%i"]);
    if let Some(c) = cluster {
        cmd.args(["-M", c]);
    }
    let out = cmd.output().ok()?;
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
/// every 2 s (the bar reads the records). squeue is asked after 2 s, then
/// less and less often, to every 30 s: a long array must not load the
/// controller. A controller that does not answer (a failover) is waited
/// for up to 15 minutes.
pub fn wait(job: &Job, results: &Path, tick: &mut dyn FnMut()) -> Result<(), CliError> {
    const TICK: Duration = Duration::from_secs(2);
    let mut every = TICK;
    let mut next_look = std::time::Instant::now() + TICK;
    let mut failing_since: Option<std::time::Instant> = None;
    loop {
        tick();
        std::thread::sleep(TICK);
        if std::time::Instant::now() < next_look {
            continue;
        }
        match queued_tasks(&job.job_id, job.cluster.as_deref()) {
            Some(0) => return Ok(()),
            Some(_) => failing_since = None,
            None => {
                let since = *failing_since.get_or_insert_with(std::time::Instant::now);
                if since.elapsed() > Duration::from_secs(15 * 60) {
                    return Err(CliError::new(format!(
                        "squeue has not answered about job {} for 15 minutes; follow it with `wedgelight batch --status {}`",
                        job.job_id,
                        shell_quote(&results.display().to_string())
                    )));
                }
            }
        }
        every = (every * 2).min(Duration::from_secs(30));
        next_look = std::time::Instant::now() + every;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_and_memory_come_from_the_budget() {
        assert_eq!(task_count(0, 8, MAX_TASKS), 1);
        assert_eq!(task_count(17, 8, MAX_TASKS), 3);
        assert_eq!(task_count(100_000, 1, MAX_TASKS), MAX_TASKS);
        assert_eq!(task_count(100_000, 1, 500), 500);
        assert_eq!(task_memory_mib(1 << 30), 1280 + 512);
        assert_eq!(shell_quote("/a/b_c.json"), "/a/b_c.json");
        assert_eq!(shell_quote("/a b/it's"), r"'/a b/it'\''s'");
    }
}

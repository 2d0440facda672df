//! Slurm: the plan's units as one job array. The script asks for each
//! task's cores and memory from the plan's budget; each task runs
//! `wedgelight batch --plan RESULTS/batch.json --task $SLURM_ARRAY_TASK_ID`
//! on its slice. We only speak to Slurm through `sbatch` and `squeue`.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::plan::Plan;
use wedgelight_core::Error;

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
    (memory_limit_bytes + memory_limit_bytes / 4).div_ceil(1 << 20) + PROCESS_MIB
}

/// What a task's process keeps for itself and its plugins, in MiB.
pub const PROCESS_MIB: u64 = 512;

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

/// What the nodes a job may go to offer one task: each node's CPUs and
/// memory, within its partition's per-node caps.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Offer {
    /// The partitions looked at, for the sentences (the default one marked).
    pub partitions: Vec<String>,
    pub nodes: Vec<NodeOffer>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NodeOffer {
    pub cpus: usize,
    pub memory_mib: u64,
}

/// What the `--slurm-arg` options say about the request: they go on
/// sbatch's command line, where they override the script's `#SBATCH` lines.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SbatchRequest {
    pub partitions: Option<Vec<String>>,
    pub cpus_per_task: Option<usize>,
    /// `--mem`, or `--mem-per-cpu` times the CPUs; `Some(0)`: the whole node.
    pub memory_mib: Option<u64>,
    memory_per_cpu_mib: Option<u64>,
    pub clusters: Option<String>,
}

/// Reads the options of `args` that decide where a task fits, in sbatch's
/// spellings (`--partition=P`, `--partition P`, `-p P`, `-pP`, and so on).
#[must_use]
pub fn sbatch_request(args: &[String]) -> SbatchRequest {
    let mut r = SbatchRequest::default();
    let mut i = 0;
    while i < args.len() {
        let arg = args[i].as_str();
        let next = args.get(i + 1).map(String::as_str);
        // (long name, short letter); the value after `=`, glued to the
        // short letter, or in the next word.
        let value = |long: &str, short: Option<char>| -> Option<(&str, usize)> {
            if let Some(v) = arg.strip_prefix(long) {
                if let Some(v) = v.strip_prefix('=') {
                    return Some((v, 1));
                }
                if v.is_empty() {
                    return next.map(|n| (n, 2));
                }
                return None;
            }
            let short = short?;
            let v = arg.strip_prefix('-')?.strip_prefix(short)?;
            if v.is_empty() {
                next.map(|n| (n, 2))
            } else {
                Some((v.strip_prefix('=').unwrap_or(v), 1))
            }
        };
        let mut used = 1;
        if let Some((v, n)) = value("--partition", Some('p')) {
            r.partitions = Some(split_list(v));
            used = n;
        } else if let Some((v, n)) = value("--cpus-per-task", Some('c')) {
            r.cpus_per_task = v.trim().parse().ok();
            used = n;
        } else if let Some((v, n)) = value("--mem-per-cpu", None) {
            r.memory_per_cpu_mib = memory_mib(v);
            used = n;
        } else if let Some((v, n)) = value("--mem", None) {
            r.memory_mib = memory_mib(v);
            used = n;
        } else if let Some((v, n)) = value("--clusters", Some('M')) {
            r.clusters = Some(v.to_owned());
            used = n;
        }
        i += used;
    }
    r
}

fn split_list(v: &str) -> Vec<String> {
    v.split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(str::to_owned)
        .collect()
}

/// sbatch's memory sizes: a number, in MiB unless K, M, G or T follows.
#[must_use]
pub fn memory_mib(v: &str) -> Option<u64> {
    let v = v.trim();
    let (digits, unit) = match v.char_indices().find(|(_, c)| !c.is_ascii_digit()) {
        Some((at, _)) => v.split_at(at),
        None => (v, ""),
    };
    let n: u64 = digits.parse().ok()?;
    match unit.to_ascii_uppercase().as_str() {
        "K" | "KB" => Some(n.div_ceil(1024)),
        "" | "M" | "MB" => Some(n),
        "G" | "GB" => n.checked_mul(1024),
        "T" | "TB" => n.checked_mul(1 << 20),
        _ => None,
    }
}

/// The nodes of `wanted` partitions (none: the default partition, marked
/// `*`) from `sinfo -h -N -o '%P|%c|%m'`, within the per-node caps of
/// `scontrol show partition -o`.
#[must_use]
pub fn parse_offer(sinfo: &str, scontrol: &str, wanted: Option<&[String]>) -> Offer {
    let caps = parse_partition_caps(scontrol);
    let rows: Vec<(&str, bool, usize, u64)> = sinfo
        .lines()
        .filter_map(|l| {
            let mut f = l.trim().split('|');
            let part = f.next()?.trim();
            let cpus = f.next()?.trim().parse().ok()?;
            let mem = f.next()?.trim().trim_end_matches('+').parse().ok()?;
            let (name, default) = match part.strip_suffix('*') {
                Some(n) => (n, true),
                None => (part, false),
            };
            (!name.is_empty()).then_some((name, default, cpus, mem))
        })
        .collect();
    let any_default = rows.iter().any(|r| r.1);
    let chosen = |name: &str, default: bool| match wanted {
        Some(w) => w.iter().any(|p| p == name),
        None => default || !any_default,
    };
    let mut offer = Offer::default();
    for &(name, default, cpus, memory_mib) in &rows {
        if !chosen(name, default) {
            continue;
        }
        if !offer.partitions.iter().any(|p| p == name) {
            offer.partitions.push(name.to_owned());
        }
        let (max_cpus, max_mib) = caps.get(name).copied().unwrap_or((None, None));
        let node = NodeOffer {
            cpus: max_cpus.map_or(cpus, |m| cpus.min(m)),
            memory_mib: max_mib.map_or(memory_mib, |m| memory_mib.min(m)),
        };
        if !offer.nodes.contains(&node) {
            offer.nodes.push(node);
        }
    }
    offer
}

/// Each partition's MaxCPUsPerNode and MaxMemPerNode (MiB), where set.
fn parse_partition_caps(
    text: &str,
) -> std::collections::HashMap<String, (Option<usize>, Option<u64>)> {
    let mut caps = std::collections::HashMap::new();
    for line in text.lines() {
        let mut name = None;
        let (mut cpus, mut mem) = (None, None);
        for field in line.split_whitespace() {
            match field.split_once('=') {
                Some(("PartitionName", v)) => name = Some(v.to_owned()),
                Some(("MaxCPUsPerNode", v)) => cpus = v.parse().ok(),
                Some(("MaxMemPerNode", v)) => mem = v.parse().ok(),
                _ => {}
            }
        }
        if let Some(n) = name {
            caps.insert(n, (cpus, mem));
        }
    }
    caps
}

/// What the nodes offer, from `sinfo` and `scontrol` on this login node;
/// empty when Slurm cannot tell (the request is then submitted as it is).
#[must_use]
pub fn offer(request: &SbatchRequest) -> Offer {
    let run = |program: &str, args: &[&str]| -> Option<String> {
        let mut cmd = Command::new(program);
        if let Some(c) = &request.clusters {
            cmd.args(["-M", c]);
        }
        let out = cmd.args(args).output().ok()?;
        out.status
            .success()
            .then(|| String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let wanted = request.partitions.clone().or_else(|| {
        std::env::var("SBATCH_PARTITION")
            .ok()
            .map(|p| split_list(&p))
            .filter(|p| !p.is_empty())
    });
    let mut sinfo_args = vec!["-h", "-N", "-o", "%P|%c|%m"];
    let joined = wanted.as_ref().map(|w| w.join(","));
    if let Some(p) = &joined {
        sinfo_args.extend(["-p", p]);
    }
    let Some(sinfo) = run("sinfo", &sinfo_args) else {
        return Offer::default();
    };
    let scontrol = run("scontrol", &["show", "partition", "-o"]).unwrap_or_default();
    parse_offer(&sinfo, &scontrol, wanted.as_deref())
}

/// A task's request, as the flags made it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ask {
    pub threads: usize,
    /// `--threads` was given: it is not lowered to fit.
    pub threads_given: bool,
    pub memory_limit_bytes: u64,
    /// `--memory-limit` was given: it is not lowered to fit.
    pub memory_given: bool,
}

/// The request fitted to the nodes, and what was changed, to say so.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fitted {
    pub threads: usize,
    pub memory_limit_bytes: u64,
    pub note: Option<String>,
}

/// The smallest budget a task is given: below it every unit would refuse.
const MIN_FITTED_BUDGET_MIB: u64 = 64;

/// Fits the default request (`--threads` 4, the default memory limit) to
/// the nodes `offer` lists, and refuses, in one sentence, a request that
/// no node can meet. The `--slurm-arg` options, which override the
/// script's lines, are checked as given.
pub fn fit(ask: Ask, sbatch: &SbatchRequest, offer: &Offer) -> Result<Fitted, String> {
    let mut fitted = Fitted {
        threads: ask.threads,
        memory_limit_bytes: ask.memory_limit_bytes,
        note: None,
    };
    if offer.nodes.is_empty() {
        return Ok(fitted);
    }
    let most_cpus = offer.nodes.iter().map(|n| n.cpus).max().unwrap_or(0);
    let most_mib = offer.nodes.iter().map(|n| n.memory_mib).max().unwrap_or(0);
    // The most memory of a node with at least `cpus` CPUs.
    let room_for = |cpus: usize| {
        offer
            .nodes
            .iter()
            .filter(|n| n.cpus >= cpus)
            .map(|n| n.memory_mib)
            .max()
    };
    let mut changed = Vec::new();
    if !ask.threads_given && sbatch.cpus_per_task.is_none() && ask.threads > most_cpus {
        fitted.threads = most_cpus.max(1);
        changed.push(format!("{} CPUs (not {})", fitted.threads, ask.threads));
    }
    let cpus = sbatch.cpus_per_task.unwrap_or(fitted.threads);
    let memory_wanted = sbatch.memory_mib.or_else(|| {
        sbatch
            .memory_per_cpu_mib
            .map(|m| m.saturating_mul(cpus as u64))
    });
    if !ask.memory_given && memory_wanted.is_none() {
        // With no node of enough CPUs the request is refused for those
        // alone: its memory is still fitted to the largest node.
        let room = room_for(cpus).unwrap_or(most_mib);
        let asked = task_memory_mib(ask.memory_limit_bytes);
        if asked > room && room >= PROCESS_MIB + MIN_FITTED_BUDGET_MIB {
            // The largest budget whose request (a quarter more, plus the
            // process's share) fits in `room`.
            let mut budget_mib = (room - PROCESS_MIB) * 4 / 5;
            while budget_mib > MIN_FITTED_BUDGET_MIB && task_memory_mib(budget_mib << 20) > room {
                budget_mib -= 1;
            }
            fitted.memory_limit_bytes = budget_mib << 20;
            changed.push(format!(
                "{} MiB (not {asked})",
                task_memory_mib(fitted.memory_limit_bytes)
            ));
        }
    }
    let memory = memory_wanted.unwrap_or_else(|| task_memory_mib(fitted.memory_limit_bytes));
    let cpus_short = room_for(cpus).is_none();
    let memory_short = room_for(cpus).map_or(memory > most_mib, |room| memory > room);
    if cpus_short || memory_short {
        let mut less = Vec::new();
        if cpus_short {
            less.push(if sbatch.cpus_per_task.is_some() {
                "fewer CPUs in --slurm-arg=--cpus-per-task"
            } else {
                "fewer --threads"
            });
        }
        if memory_short {
            less.push(if memory_wanted.is_some() {
                "less memory in --slurm-arg=--mem"
            } else {
                "a smaller --memory-limit"
            });
        }
        return Err(format!(
            "no node of {} can run a task of {cpus} CPU{} and {memory} MiB (its nodes have at most {most_cpus} CPUs and {most_mib} MiB), so nothing was submitted; ask for {}, or for another partition with --slurm-arg=--partition=NAME",
            partitions_text(&offer.partitions),
            if cpus == 1 { "" } else { "s" },
            less.join(" and ")
        ));
    }
    if !changed.is_empty() {
        fitted.note = Some(format!(
            "The nodes of {} offer less than the default request: each task asks for {}.",
            partitions_text(&offer.partitions),
            changed.join(" and ")
        ));
    }
    Ok(fitted)
}

fn partitions_text(partitions: &[String]) -> String {
    match partitions {
        [one] => format!("partition {one}"),
        many => format!("partitions {}", many.join(", ")),
    }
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
    pub fn write(&self, results: &Path) -> Result<(), Error> {
        let path = results.join(JOB_NAME);
        let json = serde_json::to_vec_pretty(self)
            .map_err(|e| Error::new(format!("the job record cannot be encoded: {e}")))?;
        wedgelight_processing::capture::write_atomic(&path, &json)
            .map_err(|e| Error::new(format!("{} cannot be written: {e}", path.display())))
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
pub fn submit(plan: &Plan, script_text: &str, sbatch_args: &[String]) -> Result<Job, Error> {
    let results = &plan.results;
    let script_path = results.join(SCRIPT_NAME);
    wedgelight_processing::capture::write_atomic(&script_path, script_text.as_bytes())
        .map_err(|e| Error::new(format!("{} cannot be written: {e}", script_path.display())))?;
    let logs = results.join(LOG_DIR);
    std::fs::create_dir_all(&logs)
        .map_err(|e| Error::new(format!("{} cannot be created: {e}", logs.display())))?;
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
) -> Result<(String, Option<String>), Error> {
    let out = Command::new("sbatch")
        .args(args)
        .current_dir(dir)
        .output()
        .map_err(|e| {
            Error::new(format!(
                "sbatch cannot be run ({e}); is this a Slurm login node? {what} was not submitted"
            ))
        })?;
    if !out.status.success() {
        let said = String::from_utf8_lossy(&out.stderr);
        return Err(Error::new(format!(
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
            Error::new(format!(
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

/// One array task in the queue, as squeue shows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Queued {
    pub task: String,
    /// PENDING, RUNNING, COMPLETING...
    pub state: String,
    /// Why a pending task waits (Resources, Priority, PartitionConfig...).
    pub reason: String,
}

/// The job's array tasks that Slurm still holds (pending or running), or
/// `None` when squeue cannot tell.
#[must_use]
pub fn queue(job_id: &str, cluster: Option<&str>) -> Option<Vec<Queued>> {
    let mut cmd = Command::new("squeue");
    cmd.args(["-h", "-r", "-j", job_id, "-o", "%i|%T|%r"]);
    if let Some(c) = cluster {
        cmd.args(["-M", c]);
    }
    let out = cmd.output().ok()?;
    if !out.status.success() {
        // A job Slurm has already forgotten: "Invalid job id specified".
        let said = String::from_utf8_lossy(&out.stderr);
        return said.contains("Invalid job id").then(Vec::new);
    }
    Some(parse_queue(&String::from_utf8_lossy(&out.stdout)))
}

/// squeue's `%i|%T|%r` lines; others (the `CLUSTER:` line of `-M`) are not tasks.
#[must_use]
pub fn parse_queue(text: &str) -> Vec<Queued> {
    text.lines()
        .filter_map(|l| {
            let mut f = l.trim().splitn(3, '|');
            Some(Queued {
                task: f.next()?.trim().to_owned(),
                state: f.next()?.trim().to_owned(),
                reason: f.next()?.trim().to_owned(),
            })
        })
        .filter(|q| !q.task.is_empty())
        .collect()
}

/// How many of the job's array tasks Slurm still holds.
#[must_use]
pub fn queued_tasks(job_id: &str, cluster: Option<&str>) -> Option<usize> {
    queue(job_id, cluster).map(|q| q.len())
}

/// Where the pending tasks stand, for a person: `None` when none pends.
#[must_use]
pub fn pending_text(job_id: &str, queue: &[Queued]) -> Option<String> {
    let mut reasons: std::collections::BTreeMap<&str, usize> = std::collections::BTreeMap::new();
    for q in queue.iter().filter(|q| q.state == "PENDING") {
        *reasons.entry(q.reason.as_str()).or_default() += 1;
    }
    if reasons.is_empty() {
        return None;
    }
    let running = queue.iter().filter(|q| q.state != "PENDING").count();
    let pending: usize = reasons.values().sum();
    let why = reasons
        .iter()
        .map(|(r, n)| format!("{n} {}", reason_text(r)))
        .collect::<Vec<_>>()
        .join(", ");
    Some(format!(
        "Job {job_id}: {running} task{} running, {pending} pending: {why}.",
        if running == 1 { "" } else { "s" }
    ))
}

/// A reason as squeue names it, with what it means for the common ones.
fn reason_text(reason: &str) -> String {
    let meaning = match reason {
        "Resources" => "waiting for a node to free up",
        "Priority" => "behind jobs of higher priority",
        "JobArrayTaskLimit" => "held back by --slurm-parallel",
        "BeginTime" => "not to start yet",
        "Dependency" => "waiting for another job",
        "JobHeldUser" | "JobHeldAdmin" => "held until released with scontrol release",
        r if r.starts_with("ReqNodeNotAvail") => "its nodes are down, drained or reserved",
        "None" => "not looked at by the scheduler yet",
        _ => return format!("({reason})"),
    };
    format!("({reason}: {meaning})")
}

/// What to change when Slurm holds a job for `reason`, or `None` when the
/// reason can clear by itself (nodes freeing up, returning or leaving a
/// reservation, other jobs ending, a hold released) and waiting is right.
///
/// These are final: the scheduler re-evaluates them on every pass and
/// finds the same answer until the job or the cluster's configuration
/// changes. PartitionConfig (more CPUs, memory or tasks than the
/// partition's nodes or limits allow), PartitionTimeLimit (a --time beyond
/// the partition's MaxTime), BadConstraints (no node has the features
/// asked for), DependencyNeverSatisfied (a dependency that failed),
/// InvalidAccount, InvalidQOS, AccountNotAllowed and QOSNotAllowed, and an
/// association's or QOS's limits per job or per node (…PerJob…, …PerNode…)
/// and minimums (QOSMin…): the job itself exceeds them. Not final:
/// PartitionNodeLimit and ReqNodeNotAvail (also shown while nodes are down
/// or reserved for maintenance), PartitionDown, NodeDown, the group and
/// per-user limits (AssocGrp…, …PerUser…, …PerAccount…), holds.
#[must_use]
pub fn never_clears(reason: &str) -> Option<&'static str> {
    let advice = match reason {
        "PartitionConfig" => "the partition's nodes or limits cannot meet the request; ask for less (--threads, --memory-limit, --slurm-arg) or for another partition with --slurm-arg=--partition=NAME",
        "PartitionTimeLimit" => "its time limit is beyond the partition's; ask for less with --slurm-arg=--time=MINUTES or for another partition with --slurm-arg=--partition=NAME",
        "BadConstraints" => "no node has the features asked for; change or drop --slurm-arg=--constraint",
        "DependencyNeverSatisfied" => "the job it depends on did not end as required; change or drop --slurm-arg=--dependency",
        "InvalidAccount" | "AccountNotAllowed" => "the account may not use this partition; name another with --slurm-arg=--account=NAME or --slurm-arg=--partition=NAME",
        "InvalidQOS" | "QOSNotAllowed" => "the QOS may not be used here; name another with --slurm-arg=--qos=NAME",
        r if (r.starts_with("Assoc") || r.starts_with("QOS"))
            && (r.contains("PerJob") || r.contains("PerNode"))
            || r.starts_with("QOSMin") =>
        {
            "a task exceeds a per-job limit of the account or QOS; ask for less (--threads, --memory-limit, --slurm-arg=--time) or use another account or QOS"
        }
        _ => return None,
    };
    Some(advice)
}

/// A task's request as sbatch gets it (the `--slurm-arg` options override
/// the script's), for the sentences: "2 CPUs and 1228 MiB".
#[must_use]
pub fn request_text(plan: &Plan, sbatch_args: &[String]) -> String {
    let r = sbatch_request(sbatch_args);
    let cpus = r.cpus_per_task.unwrap_or(plan.threads.max(1));
    let memory = r
        .memory_mib
        .or_else(|| r.memory_per_cpu_mib.map(|m| m.saturating_mul(cpus as u64)))
        .unwrap_or_else(|| task_memory_mib(plan.memory_limit_bytes));
    format!(
        "{cpus} CPU{} and {memory} MiB",
        if cpus == 1 { "" } else { "s" }
    )
}

/// `scancel JOB`: `Err` with what scancel said.
fn cancel(job: &Job) -> Result<(), String> {
    let mut cmd = Command::new("scancel");
    if let Some(c) = &job.cluster {
        cmd.args(["-M", c]);
    }
    let out = cmd.arg(&job.job_id).output().map_err(|e| e.to_string())?;
    if out.status.success() {
        Ok(())
    } else {
        Err(one_line(&String::from_utf8_lossy(&out.stderr)))
    }
}

/// Waits until the job has no task left in the queue, calling `tick`
/// every 2 s (the bar reads the records), and `say` with the pending
/// reasons each time they change. squeue is asked after 2 s, then less and
/// less often, to every 30 s: a long array must not load the controller. A
/// controller that does not answer (a failover) is waited for up to 15
/// minutes. A task pending for a reason that never clears (seen twice, a
/// look apart) cancels the job: the error says why and what to change.
pub fn wait(
    job: &Job,
    results: &Path,
    request: &str,
    tick: &mut dyn FnMut(),
    say: &mut dyn FnMut(&str),
) -> Result<(), Error> {
    const TICK: Duration = Duration::from_secs(2);
    let mut every = TICK;
    let mut next_look = std::time::Instant::now() + TICK;
    let mut failing_since: Option<std::time::Instant> = None;
    let mut said = String::new();
    let mut final_seen: Option<String> = None;
    loop {
        tick();
        std::thread::sleep(TICK);
        if std::time::Instant::now() < next_look {
            continue;
        }
        match queue(&job.job_id, job.cluster.as_deref()) {
            Some(q) if q.is_empty() => return Ok(()),
            Some(q) => {
                failing_since = None;
                // Said when the reasons change, not at every look.
                let reasons: Vec<&str> = q
                    .iter()
                    .filter(|t| t.state == "PENDING")
                    .map(|t| t.reason.as_str())
                    .collect::<std::collections::BTreeSet<_>>()
                    .into_iter()
                    .collect();
                let reasons = reasons.join(",");
                if reasons != said {
                    if let Some(t) = pending_text(&job.job_id, &q) {
                        say(&t);
                    }
                    said = reasons;
                }
                let stuck = q
                    .iter()
                    .filter(|t| t.state == "PENDING")
                    .find_map(|t| never_clears(&t.reason).map(|a| (t.reason.clone(), a)));
                match stuck {
                    Some((reason, advice)) if final_seen.as_deref() == Some(reason.as_str()) => {
                        let cancelled = match cancel(job) {
                            Ok(()) => "so it was cancelled".to_owned(),
                            Err(e) => format!(
                                "and scancel {} failed ({e}): cancel it yourself",
                                job.job_id
                            ),
                        };
                        return Err(Error::new(format!(
                            "Slurm can never start job {} as submitted (Reason={reason}, for tasks of {request}), {cancelled}; {advice}",
                            job.job_id
                        )));
                    }
                    Some((reason, _)) => {
                        // Looked at again at the next tick, to be sure.
                        final_seen = Some(reason);
                        next_look = std::time::Instant::now();
                        continue;
                    }
                    None => final_seen = None,
                }
            }
            None => {
                let since = *failing_since.get_or_insert_with(std::time::Instant::now);
                if since.elapsed() > Duration::from_secs(15 * 60) {
                    return Err(Error::new(format!(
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

    const SINFO: &str = "debug*|2|3000\nbig|64|256000\nbig|64|256000\n";
    const SCONTROL: &str =
        "PartitionName=debug AllowGroups=ALL MaxCPUsPerNode=UNLIMITED MaxMemPerNode=UNLIMITED\n\
                            PartitionName=big MaxCPUsPerNode=32 MaxMemPerNode=128000 State=UP\n";

    fn ask(threads: usize, threads_given: bool, gib: u64, memory_given: bool) -> Ask {
        Ask {
            threads,
            threads_given,
            memory_limit_bytes: gib << 30,
            memory_given,
        }
    }

    #[test]
    fn the_offer_is_the_default_partition_or_the_named_ones_within_their_caps() {
        let default = parse_offer(SINFO, SCONTROL, None);
        assert_eq!(default.partitions, ["debug"]);
        assert_eq!(
            default.nodes,
            [NodeOffer {
                cpus: 2,
                memory_mib: 3000
            }]
        );
        let big = parse_offer(SINFO, SCONTROL, Some(&["big".to_owned()]));
        assert_eq!(
            big.nodes,
            [NodeOffer {
                cpus: 32,
                memory_mib: 128_000
            }]
        );
        // -M adds a CLUSTER: line; no default marked means any partition.
        let any = parse_offer("CLUSTER: c1\nx|4|1000\n", "", None);
        assert_eq!(any.partitions, ["x"]);
    }

    #[test]
    fn sbatch_options_are_read_in_each_spelling() {
        let args =
            |a: &[&str]| sbatch_request(&a.iter().map(|s| (*s).to_owned()).collect::<Vec<_>>());
        let r = args(&["-p", "big,debug", "--mem=2G", "-c8", "--time=10"]);
        assert_eq!(
            r.partitions,
            Some(vec!["big".to_owned(), "debug".to_owned()])
        );
        assert_eq!((r.cpus_per_task, r.memory_mib), (Some(8), Some(2048)));
        let r = args(&[
            "--partition=short",
            "--cpus-per-task",
            "3",
            "--mem",
            "700M",
            "-M",
            "c2",
        ]);
        assert_eq!(r.partitions, Some(vec!["short".to_owned()]));
        assert_eq!((r.cpus_per_task, r.memory_mib), (Some(3), Some(700)));
        assert_eq!(r.clusters.as_deref(), Some("c2"));
        // --mem-per-cpu is not --mem; a value is not an option.
        let r = args(&["--mem-per-cpu=100", "--comment", "-p"]);
        assert_eq!((r.memory_mib, r.memory_per_cpu_mib), (None, Some(100)));
        assert_eq!(r.partitions, None);
        assert_eq!(memory_mib("1T"), Some(1 << 20));
        assert_eq!(memory_mib("12x"), None);
    }

    #[test]
    fn the_default_request_is_fitted_to_the_nodes_and_an_impossible_one_refused() {
        let two = parse_offer(SINFO, SCONTROL, None);
        let none = SbatchRequest::default();
        // The defaults: 4 threads and 3 GiB (4352 MiB asked) on 2 CPUs and 3000 MB.
        let f = fit(ask(4, false, 3, false), &none, &two).unwrap();
        assert_eq!(f.threads, 2);
        assert!(task_memory_mib(f.memory_limit_bytes) <= 3000, "{f:?}");
        assert!(task_memory_mib(f.memory_limit_bytes) >= 2990, "{f:?}");
        let note = f.note.unwrap();
        assert!(
            note.contains("2 CPUs (not 4)") && note.contains("(not 4352)"),
            "{note}"
        );
        // What fits is left alone.
        let f = fit(ask(1, false, 1, false), &none, &two).unwrap();
        assert_eq!(
            (f.threads, f.memory_limit_bytes, f.note),
            (1, 1 << 30, None)
        );
        // Given flags are not lowered: refused, naming what to change.
        let e = fit(ask(64, true, 1, false), &none, &two).unwrap_err();
        assert!(
            e.starts_with("no node of partition debug can run a task of 64 CPUs"),
            "{e}"
        );
        assert!(
            e.contains("fewer --threads") && !e.contains("memory-limit"),
            "{e}"
        );
        let e = fit(ask(64, true, 3, false), &none, &two).unwrap_err();
        assert!(
            e.contains("64 CPUs and 3000 MiB") && !e.contains("memory-limit"),
            "{e}"
        );
        let e = fit(ask(1, false, 64, true), &none, &two).unwrap_err();
        assert!(
            e.contains("a smaller --memory-limit") && !e.contains("threads"),
            "{e}"
        );
        assert_eq!(e.matches(". ").count(), 0, "one sentence: {e}");
        // --slurm-arg overrides the script: checked as given.
        let cpus = SbatchRequest {
            cpus_per_task: Some(4),
            ..SbatchRequest::default()
        };
        let e = fit(ask(4, false, 1, false), &cpus, &two).unwrap_err();
        assert!(e.contains("--slurm-arg=--cpus-per-task"), "{e}");
        let mem = SbatchRequest {
            memory_mib: Some(700),
            ..SbatchRequest::default()
        };
        let f = fit(ask(4, false, 3, false), &mem, &two).unwrap();
        assert_eq!((f.threads, f.memory_limit_bytes), (2, 3 << 30));
        // Slurm cannot tell: submitted as it is.
        let f = fit(ask(64, true, 64, true), &none, &Offer::default()).unwrap();
        assert_eq!(f.threads, 64);
    }

    #[test]
    fn reasons_that_never_clear_are_told_from_those_that_do() {
        for r in [
            "PartitionConfig",
            "BadConstraints",
            "PartitionTimeLimit",
            "DependencyNeverSatisfied",
            "InvalidAccount",
            "AssocMaxCpuPerJobLimit",
            "QOSMaxMemoryPerJob",
            "AssocMaxWallDurationPerJobLimit",
            "QOSMinCpuNotSatisfied",
        ] {
            assert!(never_clears(r).is_some(), "{r}");
        }
        for r in [
            "Resources",
            "Priority",
            "JobArrayTaskLimit",
            "Dependency",
            "ReqNodeNotAvail, UnavailableNodes:",
            "PartitionNodeLimit",
            "AssocGrpCpuLimit",
            "QOSMaxJobsPerUserLimit",
            "QOSMaxSubmitJobPerUserLimit",
            "AssocMaxJobsLimit",
            "JobHeldUser",
            "None",
        ] {
            assert!(never_clears(r).is_none(), "{r}");
        }
        let q = parse_queue("CLUSTER: c\n7_0|RUNNING|None\n7_1|PENDING|JobArrayTaskLimit\n7_2|PENDING|JobArrayTaskLimit\n");
        assert_eq!(q.len(), 3);
        assert_eq!(
            pending_text("7", &q).unwrap(),
            "Job 7: 1 task running, 2 pending: 2 (JobArrayTaskLimit: held back by --slurm-parallel)."
        );
        assert_eq!(pending_text("7", &q[..1]), None);
    }
}

//! One Slurm array task: its slice of the plan, one unit at a time, with
//! the cores and memory Slurm gave it.

use super::plan::{Plan, PlanUnit};
use super::state::{self, Outcome};
use wedgelight_core::Error;

/// What the process of a task keeps for itself besides the units' budget:
/// the same headroom `--mem` was asked with.
const PROCESS_MIB: u64 = 512;

/// The memory Slurm granted this task, in MiB, from its environment.
fn granted_mib() -> Option<u64> {
    let var = |name: &str| {
        std::env::var(name)
            .ok()
            .and_then(|v| v.trim().parse::<u64>().ok())
    };
    var("SLURM_MEM_PER_NODE").or_else(|| {
        let cpus = var("SLURM_CPUS_PER_TASK").or_else(|| var("SLURM_CPUS_ON_NODE"))?;
        Some(var("SLURM_MEM_PER_CPU")? * cpus)
    })
}

/// Runs task `task` of `plan`; an error when a unit of its slice failed.
pub fn run(plan: &Plan, task: usize, read_s: f64) -> Result<(), Error> {
    if task >= plan.tasks {
        return Err(Error::options(format!(
            "task {task} is not in the plan, which has tasks 0 to {}",
            plan.tasks.saturating_sub(1)
        )));
    }
    let mut plan = plan.clone();
    if let Some(cpus) = std::env::var("SLURM_CPUS_PER_TASK")
        .ok()
        .and_then(|c| c.trim().parse::<usize>().ok())
    {
        plan.threads = cpus.max(1);
    }
    // A site's limits or a --slurm-arg=--mem may grant less than the plan
    // asked for: plan the bands within what this task may use.
    if let Some(mib) = granted_mib() {
        let usable = (mib.saturating_sub(PROCESS_MIB) * 4 / 5) << 20;
        plan.memory_limit_bytes = plan.memory_limit_bytes.min(usable.max(64 << 20));
    }
    let units = plan.slice(task);
    println!(
        "Task {task} of {}: {} units, {} thread{} each, memory limit {} MiB.",
        plan.tasks,
        units.len(),
        plan.threads,
        if plan.threads == 1 { "" } else { "s" },
        plan.memory_limit_bytes >> 20
    );
    struct Lines<'a>(&'a Plan);
    impl super::run::Watch for Lines<'_> {
        fn ended(&self, index: usize, outcome: Outcome, reason: Option<&str>) {
            let unit: &PlanUnit = &self.0.units[index];
            println!(
                "{outcome:?}: {}{}",
                unit.result.display(),
                reason.map(|r| format!(": {r}")).unwrap_or_default()
            );
        }
    }
    let mut writer = state::Writer::open(&plan, &task.to_string())?;
    let started = std::time::Instant::now();
    let counts = super::run::run_units(&plan, &units, 1, &mut writer, &Lines(&plan))?;
    // What a cluster's admin sizes a slice by.
    println!(
        "Task {task} ended in {:.1} s: {} done, {} skipped, {} failed; the plan took {read_s:.2} s to read.",
        started.elapsed().as_secs_f64(),
        counts.done,
        counts.skipped,
        counts.failed
    );
    if counts.failed > 0 {
        return Err(Error::new(format!(
            "{} of the {} units of task {task} failed",
            counts.failed,
            units.len()
        )));
    }
    Ok(())
}

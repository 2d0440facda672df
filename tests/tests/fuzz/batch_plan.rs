//! A batch plan (`RESULTS/batch.json`): its parser and the checks of format
//! and version, then what a task and `--status` derive from a plan that
//! passed them (its slices, the logs of tasks that left units).

use std::path::Path;

use wedgelight_batch::plan::Plan;
use wedgelight_batch::slurm::{early_logs, not_run_note, Job};

pub fn target(data: &[u8]) {
    let Ok(plan) = Plan::parse(data, Path::new("results/batch.json")) else {
        return;
    };
    let todo = plan.todo();
    let tasks = plan.tasks.max(1);
    for task in [0, 1, tasks - 1, tasks, usize::MAX] {
        assert!(plan.slice(task).iter().all(|&i| i < plan.units.len()));
    }
    // The tasks share the units out: none is taken twice.
    let sliced: usize = (0..tasks.min(2)).map(|t| plan.slice(t).len()).sum();
    assert!(sliced <= todo.len());
    let job = Job {
        job_id: "1".to_owned(),
        cluster: None,
        run_id: plan.run_id.clone(),
        tasks: plan.tasks,
        submitted: String::new(),
        sbatch_args: Vec::new(),
        publish_job_id: None,
    };
    let _ = early_logs(&plan, &job, &todo);
    let _ = not_run_note(&job);
}

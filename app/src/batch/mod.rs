//! `wedgelight batch`: an archive of captures processed again, here on
//! `--jobs` slots or on a cluster as a Slurm job array.
//!
//! A batch is planned (units found, fingerprinted, compared with their
//! results' reports), the plan written to `RESULTS/batch.json`, and the
//! units to do run with `process`'s staged write. Each unit's report
//! records the fingerprint and options digest it was made from, so a rerun
//! skips what is up to date and a killed batch resumes by being run again.

pub mod discover;
pub mod fingerprint;
pub mod plan;
pub mod publish;
pub mod run;
pub mod slurm;
pub mod state;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::commands::batch::BatchArgs;
use crate::term::Bar;
use crate::CliError;
use plan::{Plan, PlanUnit};
use state::{Outcome, Summary};

/// Held by the batch that plans and runs in a results folder.
pub const LOCK_NAME: &str = "batch.lock";

/// Cores per Slurm task unless `--threads` says otherwise.
pub const SLURM_DEFAULT_THREADS: usize = 4;

/// Runs `wedgelight batch` as its flags ask.
pub fn run(args: &BatchArgs) -> Result<(), CliError> {
    if let Some(results) = &args.status {
        return status(results);
    }
    if let Some(plan_path) = &args.plan {
        let read_started = std::time::Instant::now();
        let plan = Plan::read(plan_path)?;
        let read_s = read_started.elapsed().as_secs_f64();
        return match args.task {
            Some(task) => {
                if let Some(run) = args.run_id.as_deref().filter(|r| *r != plan.run_id) {
                    return Err(CliError::new(format!(
                        "batch plan {} is of run {}, not {run}: a newer batch was planned after this job was submitted, so this task does nothing",
                        plan_path.display(),
                        plan.run_id
                    )));
                }
                run_task(&plan, task, read_s)
            }
            None if args.publish => publish::refresh(&plan, &mut |line| println!("{line}")),
            None => Err(CliError::usage(
                "--plan needs --task N (or --publish): it runs one array task of a plan",
            )),
        };
    }
    let Some(out) = &args.out else {
        return Err(CliError::usage("batch needs --out RESULTS"));
    };
    let started = std::time::Instant::now();
    let plan = make_plan(args, out)?;
    if args.dry_run {
        return print_dry_run(&plan, args, started.elapsed().as_secs_f64());
    }
    std::fs::create_dir_all(&plan.results).map_err(|e| {
        CliError::new(format!(
            "results folder {} cannot be created: {e}",
            plan.results.display()
        ))
    })?;
    // Held until this process ends: one batch plans and runs at a time.
    let _lock = lock(&plan.results)?;
    refuse_if_array_runs(&plan.results)?;
    let path = plan.write()?;
    state::start_run(&plan.results, &plan.run_id)?;
    let todo = plan.todo().len();
    println!(
        "Planned {} units in {}: {} to process, {} up to date.",
        plan.units.len(),
        path.display(),
        todo,
        plan.units.len() - todo
    );
    if args.slurm {
        return on_slurm(&plan, args);
    }
    locally(&plan, args.jobs as usize)
}

/// Takes `RESULTS/batch.lock`, or says that another batch holds it.
fn lock(results: &Path) -> Result<std::fs::File, CliError> {
    let path = results.join(LOCK_NAME);
    let file = std::fs::File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| CliError::new(format!("{} cannot be opened: {e}", path.display())))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(CliError::new(format!(
            "another `wedgelight batch` is planning or running in {}; wait for it to end",
            results.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(CliError::new(format!(
            "{} cannot be locked: {e}",
            path.display()
        ))),
    }
}

/// A new plan must not change the slices of an array still in the queue.
fn refuse_if_array_runs(results: &Path) -> Result<(), CliError> {
    let Some(job) = slurm::Job::read(results) else {
        return Ok(());
    };
    let planned = Plan::read(&Plan::path(results)).ok();
    if planned.is_none_or(|p| p.run_id != job.run_id) {
        return Ok(());
    }
    match slurm::queued_tasks(&job.job_id) {
        Some(n) if n > 0 => Err(CliError::new(format!(
            "job array {} of the last batch in {} still has {n} tasks queued or running; wait for it (`wedgelight batch --status {}`) or cancel it with scancel {}",
            job.job_id,
            results.display(),
            results.display(),
            job.job_id
        ))),
        _ => Ok(()),
    }
}

/// Finds the units, fingerprints them and writes nothing.
fn make_plan(args: &BatchArgs, out: &Path) -> Result<Plan, CliError> {
    let results = std::path::absolute(out).map_err(|e| {
        CliError::new(format!(
            "results folder {} cannot be found: {e}",
            out.display()
        ))
    })?;
    if results.exists() && !results.is_dir() {
        return Err(CliError::new(format!(
            "results folder {} is a file",
            results.display()
        )));
    }
    let process = plan::normalised(&args.process)?;
    let host = process.plugins.host();
    let options_digest = plan::options_digest(&process, &host);
    let (found, ignored) = discover::find(&args.roots, &results)?;
    if found.is_empty() {
        return Err(CliError::new(format!(
            "no capture folder (manifest.json) or .lp light file was found under {}",
            args.roots
                .iter()
                .map(|r| r.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    let units = plan::assess(found, &results, &options_digest);
    let jobs = args.jobs.max(1) as usize;
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let threads = match (args.threads, args.slurm) {
        (Some(t), _) => t as usize,
        (None, true) => SLURM_DEFAULT_THREADS,
        (None, false) => (cores / jobs).max(1),
    };
    // The budget is the whole batch's here, a task's on Slurm.
    let budget = process
        .memory_limit
        .unwrap_or_else(crate::pipeline::default_memory_limit);
    let memory_limit_bytes = if args.slurm {
        budget
    } else {
        budget / jobs as u64
    };
    let todo = units.iter().filter(|u| u.todo).count();
    let tasks = if args.slurm {
        let per_task = args
            .units_per_task
            .map_or_else(|| todo.div_ceil(slurm::MAX_TASKS), |n| n as usize);
        slurm::task_count(todo, per_task)
    } else {
        1
    };
    let created = wedgelight_processing::time::now_rfc3339();
    Ok(Plan {
        format: plan::FORMAT.to_owned(),
        version: plan::VERSION,
        run_id: format!(
            "{}-{}",
            created.replace([':', '-', '+'], "").replace('.', "_"),
            std::process::id()
        ),
        created,
        wedgelight_version: plan::WEDGELIGHT_VERSION.to_owned(),
        roots: args
            .roots
            .iter()
            .map(|r| std::path::absolute(r).unwrap_or_else(|_| r.clone()))
            .collect(),
        results,
        process,
        options_digest,
        memory_limit_bytes: memory_limit_bytes.max(64 << 20),
        threads,
        tasks,
        publish: args.publish,
        units,
        ignored,
    })
}

fn print_dry_run(plan: &Plan, args: &BatchArgs, planned_s: f64) -> Result<(), CliError> {
    let stdout = std::io::stdout();
    let mut w = std::io::BufWriter::new(stdout.lock());
    let fail = |e: std::io::Error| CliError::new(format!("the plan cannot be printed: {e}"));
    for u in &plan.units {
        let verb = if u.todo { "process" } else { "skip   " };
        let problem = u
            .problem
            .as_deref()
            .map(|p| format!("; will fail: {p}"))
            .unwrap_or_default();
        writeln!(w, "{verb} {} ({}{problem})", u.result.display(), u.why).map_err(fail)?;
    }
    for i in &plan.ignored {
        writeln!(w, "ignore  {} ({})", i.path.display(), i.reason).map_err(fail)?;
    }
    let todo = plan.todo().len();
    let files: usize = plan.units.iter().map(|u| u.files).sum();
    let bytes: u64 = plan.units.iter().map(|u| u.bytes).sum();
    let peak = crate::pipeline::peak_memory_bytes()
        .map(|b| format!(", peak memory {} MB", b / 1_000_000))
        .unwrap_or_default();
    writeln!(
        w,
        "Dry run: {} units ({files} input files, {:.1} GB) in {}: {todo} would be processed, {} skipped as up to date; nothing was written (planned in {planned_s:.1} s{peak}).",
        plan.units.len(),
        bytes as f64 / 1e9,
        plan.results.display(),
        plan.units.len() - todo
    )
    .map_err(fail)?;
    if args.slurm {
        let exe = std::env::current_exe().unwrap_or_else(|_| PathBuf::from("wedgelight"));
        writeln!(
            w,
            "The sbatch script ({} array tasks):\n{}",
            plan.tasks,
            slurm::script(plan, &exe, args.slurm_parallel as usize, &args.slurm_args)
        )
        .map_err(fail)?;
    }
    w.flush().map_err(fail)
}

/// Shows units ending on a bar with an ETA, and failures as lines.
struct Progress<'a> {
    bar: &'a Bar,
    plan: &'a Plan,
    total: usize,
    ended: std::sync::atomic::AtomicUsize,
}

impl run::Watch for Progress<'_> {
    fn ended(&self, index: usize, outcome: Outcome, reason: Option<&str>) {
        let n = self
            .ended
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
            + 1;
        self.bar.update("batch", n, self.total);
        if outcome == Outcome::Failed {
            self.bar.println(&format!(
                "failed: {}: {}",
                self.plan.units[index].result.display(),
                reason.unwrap_or("no reason given")
            ));
        }
    }
}

fn locally(plan: &Plan, jobs: usize) -> Result<(), CliError> {
    let todo = plan.todo();
    let mut writer = state::Writer::open(plan, "local")?;
    let bar = Bar::new(false);
    bar.update("batch", 0, todo.len());
    let progress = Progress {
        bar: &bar,
        plan,
        total: todo.len(),
        ended: 0.into(),
    };
    run::run_units(plan, &todo, jobs, &mut writer, &progress)?;
    bar.finish();
    finish(plan, true)
}

/// Refreshes the web editions when asked, prints the summary; an error
/// when any unit failed (or did not run) or a tablet could not be published.
fn finish(plan: &Plan, stopped: bool) -> Result<(), CliError> {
    let published = if plan.publish {
        publish::refresh(plan, &mut |line| println!("{line}"))
    } else {
        Ok(())
    };
    let summary = Summary::of(plan);
    print!("{}", summary.text(&plan.results, stopped));
    if !summary.failed.is_empty() || (stopped && !summary.pending.is_empty()) {
        return Err(CliError::new(format!(
            "{} of {} units of the batch in {} failed or did not run; the summary above names them",
            summary.failed.len() + summary.pending.len(),
            summary.units,
            plan.results.display()
        )));
    }
    published
}

/// One array task: its slice of the plan, one unit at a time, with the
/// cores Slurm gave it.
fn run_task(plan: &Plan, task: usize, read_s: f64) -> Result<(), CliError> {
    if task >= plan.tasks {
        return Err(CliError::usage(format!(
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
    let units = plan.slice(task);
    println!(
        "Task {task} of {}: {} units, {} threads each, memory limit {} MiB.",
        plan.tasks,
        units.len(),
        plan.threads,
        plan.memory_limit_bytes >> 20
    );
    struct Lines<'a>(&'a Plan);
    impl run::Watch for Lines<'_> {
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
    let counts = run::run_units(&plan, &units, 1, &mut writer, &Lines(&plan))?;
    // What a cluster's admin sizes a slice by.
    println!(
        "Task {task} ended in {:.1} s: {} done, {} skipped, {} failed; the plan took {read_s:.2} s to read.",
        started.elapsed().as_secs_f64(),
        counts.done,
        counts.skipped,
        counts.failed
    );
    if counts.failed > 0 {
        return Err(CliError::new(format!(
            "{} of the {} units of task {task} failed",
            counts.failed,
            units.len()
        )));
    }
    Ok(())
}

fn on_slurm(plan: &Plan, args: &BatchArgs) -> Result<(), CliError> {
    if plan.todo().is_empty() {
        println!("Nothing to submit: every unit is up to date.");
        return finish(plan, true);
    }
    let exe = std::env::current_exe()
        .map_err(|e| CliError::new(format!("this program's own path cannot be found: {e}")))?;
    let text = slurm::script(plan, &exe, args.slurm_parallel as usize, &args.slurm_args);
    let job = slurm::submit(plan, &text, &args.slurm_args)?;
    println!(
        "Submitted job array {} ({} tasks, at most {} at once) from {}; follow it with `wedgelight batch --status {}`.",
        job.job_id,
        job.tasks,
        args.slurm_parallel,
        plan.results.join(slurm::SCRIPT_NAME).display(),
        plan.results.display()
    );
    if plan.publish && !args.wait {
        let id = publish::submit_after(plan, &exe, &job, &args.slurm_args)?;
        println!("The web editions are refreshed by job {id} when the array has ended.");
    }
    if !args.wait {
        return Ok(());
    }
    let bar = Bar::new(false);
    let total = plan.todo().len();
    slurm::wait(&job, Duration::from_secs(2), &mut || {
        let s = Summary::of(plan);
        bar.update("batch", total - s.pending.len().min(total), total);
    })?;
    bar.finish();
    finish(plan, true)
}

/// `batch --status RESULTS`.
fn status(results: &Path) -> Result<(), CliError> {
    let plan = Plan::read(&Plan::path(results))?;
    let job = slurm::Job::read(&plan.results).filter(|j| j.run_id == plan.run_id);
    let queued = job.as_ref().and_then(|j| slurm::queued_tasks(&j.job_id));
    if let Some(j) = &job {
        match queued {
            Some(0) => println!("Job array {} has ended.", j.job_id),
            Some(n) => println!(
                "Job array {}: {n} of {} tasks still queued or running.",
                j.job_id, j.tasks
            ),
            None => println!(
                "Job array {}: squeue cannot tell where it stands.",
                j.job_id
            ),
        }
    }
    if let Ok(file) = std::fs::File::open(plan.results.join(LOCK_NAME)) {
        if matches!(file.try_lock(), Err(std::fs::TryLockError::WouldBlock)) {
            println!("A batch is running in {} now.", plan.results.display());
        }
    }
    let summary = Summary::of(&plan);
    let stopped = match &job {
        Some(_) => queued == Some(0),
        // A local run: its records are all there is.
        None => false,
    };
    print!("{}", summary.text(&plan.results, stopped));
    let not_run = if stopped { summary.pending.len() } else { 0 };
    if summary.failed.is_empty() && not_run == 0 {
        Ok(())
    } else {
        Err(CliError::new(format!(
            "{} of {} units of the batch in {} failed or did not run",
            summary.failed.len() + not_run,
            summary.units,
            plan.results.display()
        )))
    }
}

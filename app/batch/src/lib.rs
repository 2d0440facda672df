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
mod plan_v1;
pub mod publish;
pub mod run;
pub mod slurm;
pub mod state;
pub mod status;
mod task;

use std::io::Write as _;
use std::path::{Path, PathBuf};

use std::sync::Arc;

use plan::Plan;
use state::{Outcome, Summary};
use wedgelight_core::pipeline::{ProcessOptions, ProgressSink};
use wedgelight_core::Error;

/// A batch as the CLI's `batch` flags ask for it.
#[derive(Clone, Default)]
pub struct BatchArgs {
    /// Folders searched for capture folders and `.lp` light files.
    pub roots: Vec<PathBuf>,
    /// The results folder (and the plan's).
    pub out: Option<PathBuf>,
    /// What every unit is processed with.
    pub process: ProcessOptions,
    /// Units processed at once here.
    pub jobs: u32,
    /// Cores per unit; `None`: the cores divided by `jobs` (4 per task on Slurm).
    pub threads: Option<u32>,
    /// Submit the units as a Slurm job array instead of running them here.
    pub slurm: bool,
    /// Options passed to sbatch.
    pub slurm_args: Vec<String>,
    /// Array tasks running at once at most.
    pub slurm_parallel: u32,
    /// Units per array task; `None`: as few as keep the array within 1000 tasks.
    pub units_per_task: Option<u32>,
    /// Wait for the array to end, then print the summary.
    pub wait: bool,
    /// Process every unit, even those up to date.
    pub redo: bool,
    /// Print the plan and what would be skipped; write and run nothing.
    pub dry_run: bool,
    /// Refresh the web edition of each tablet whose units are done.
    pub publish: bool,
    /// Run one array task of this plan (what the sbatch script runs).
    pub plan: Option<PathBuf>,
    /// With `plan`: the array task's number.
    pub task: Option<usize>,
    /// With `plan`: the run the task was submitted for.
    pub run_id: Option<String>,
    /// Print where the batch in this results folder stands.
    pub status: Option<PathBuf>,
    /// Where the units' progress goes (the CLI's bar), and the lines of
    /// failures; `None`: the lines go to stderr, the progress nowhere.
    pub progress: Option<Arc<dyn ProgressSink>>,
}

impl std::fmt::Debug for BatchArgs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BatchArgs")
            .field("roots", &self.roots)
            .field("out", &self.out)
            .field("plan", &self.plan)
            .field("status", &self.status)
            .finish_non_exhaustive()
    }
}

/// Progress of units and lines of failures, to the request's sink.
struct Bar(Option<Arc<dyn ProgressSink>>);

impl Bar {
    fn update(&self, stage: &str, done: usize, total: usize) {
        if let Some(sink) = &self.0 {
            sink.update(stage, done, total);
        }
    }

    fn println(&self, line: &str) {
        match &self.0 {
            Some(sink) => sink.note(line),
            None => eprintln!("{line}"),
        }
    }

    fn finish(&self) {
        if let Some(sink) = &self.0 {
            sink.solved();
        }
    }
}

/// Cores per Slurm task unless `--threads` says otherwise.
pub const SLURM_DEFAULT_THREADS: usize = 4;

/// Runs `wedgelight batch` as its flags ask.
pub fn run(args: &BatchArgs) -> Result<(), Error> {
    if let Some(results) = &args.status {
        return status::print(results);
    }
    if let Some(plan_path) = &args.plan {
        let read_started = std::time::Instant::now();
        let plan = Plan::read(plan_path)?;
        let read_s = read_started.elapsed().as_secs_f64();
        if let Some(run) = args.run_id.as_deref().filter(|r| *r != plan.run_id) {
            return Err(Error::new(format!(
                "batch plan {} is of run {}, not {run}: a newer batch was planned after this job was submitted, so this job does nothing",
                plan_path.display(),
                plan.run_id
            )));
        }
        return match args.task {
            Some(task) => task::run(&plan, task, read_s),
            None if args.publish => publish::refresh(&plan, &mut |line| println!("{line}")),
            None => Err(Error::options(
                "--plan needs --task N (or --publish): it runs one array task of a plan",
            )),
        };
    }
    let Some(out) = &args.out else {
        return Err(Error::options("batch needs --out RESULTS"));
    };
    let started = std::time::Instant::now();
    let results = results_folder(out)?;
    if args.dry_run {
        let plan = make_plan(args, results)?;
        return print_dry_run(&plan, args, started.elapsed().as_secs_f64());
    }
    std::fs::create_dir_all(&results).map_err(|e| {
        Error::new(format!(
            "results folder {} cannot be created: {e}",
            results.display()
        ))
    })?;
    // Held until this process ends: one batch plans and runs at a time.
    let _lock = status::lock(&results)?;
    status::refuse_if_array_runs(&results)?;
    let plan = make_plan(args, results)?;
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
    for i in &plan.ignored {
        println!("Ignored {}: {}.", i.path.display(), i.reason);
    }
    let bar = Bar(args.progress.clone());
    if args.slurm {
        return on_slurm(&plan, args, &bar);
    }
    locally(&plan, args.jobs as usize, &bar)
}

fn results_folder(out: &Path) -> Result<PathBuf, Error> {
    std::path::absolute(out).map_err(|e| {
        Error::new(format!(
            "results folder {} cannot be found: {e}",
            out.display()
        ))
    })
}

/// Finds the units, fingerprints them and writes nothing.
fn make_plan(args: &BatchArgs, results: PathBuf) -> Result<Plan, Error> {
    if results.exists() && !results.is_dir() {
        return Err(Error::new(format!(
            "results folder {} is a file",
            results.display()
        )));
    }
    let process = plan::normalised(&args.process)?;
    let host = process.plugins.host();
    let options_digest = plan::options_digest(&process, &host);
    let (found, ignored) = discover::find(&args.roots, &results)?;
    if found.is_empty() {
        return Err(Error::new(format!(
            "no capture folder (manifest.json) or .lp light file was found under {}",
            args.roots
                .iter()
                .map(|r| r.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    let mut units = plan::assess(found, &results, &options_digest);
    if args.redo {
        for u in units.iter_mut().filter(|u| !u.todo) {
            u.todo = true;
            "asked to redo (--redo)".clone_into(&mut u.why);
        }
    }
    let jobs = args.jobs.max(1) as usize;
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let threads = match (args.threads, args.slurm) {
        (Some(t), _) => t as usize,
        (None, true) => SLURM_DEFAULT_THREADS,
        (None, false) => (cores / jobs).max(1),
    };
    // The budget is the whole batch's here, a task's on Slurm.
    // A batch machine runs nothing else: half its memory (the kiosk's
    // default of at most 3 GiB would starve --jobs on a large one). A
    // Slurm task asks for the kiosk's default unless told.
    let budget = process.memory_limit_bytes.unwrap_or_else(|| {
        match (args.slurm, wedgelight_processing::stack::total_memory()) {
            (false, Some(total)) => total / 2,
            _ => wedgelight_core::pipeline::default_memory_limit(),
        }
    });
    let (threads, memory_limit_bytes) = if args.slurm {
        fit_to_slurm(args, threads, budget, process.memory_limit_bytes.is_some())?
    } else {
        (threads, budget / jobs as u64)
    };
    let todo = units.iter().filter(|u| u.todo).count();
    let tasks = if args.slurm {
        let most = slurm::max_tasks();
        let per_task = args
            .units_per_task
            .map_or_else(|| todo.div_ceil(most), |n| n as usize);
        let tasks = slurm::task_count(todo, per_task, most);
        if tasks * per_task < todo {
            println!(
                "At most {most} array tasks here: each takes {} units, not {per_task}.",
                todo.div_ceil(tasks)
            );
        }
        tasks
    } else {
        1
    };
    let created = wedgelight_processing::time::now_rfc3339();
    Ok(Plan {
        format: plan::FORMAT.to_owned(),
        version: plan::VERSION,
        // The time to the nanosecond and the pid: two runs in one second
        // (in a container, where pids repeat) still differ.
        run_id: format!(
            "{}-{:09}-{}",
            created.replace([':', '-', '+'], "").replace('.', "_"),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.subsec_nanos()),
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
        // Too small a share is refused by each unit in one sentence.
        memory_limit_bytes: memory_limit_bytes.max(1 << 20),
        threads,
        tasks,
        publish: args.publish,
        slurm: args.slurm,
        redo: args.redo,
        units,
        ignored,
    })
}

/// The task's cores and budget fitted to the partition's nodes, or the
/// sentence that no node can run it: nothing is submitted then.
fn fit_to_slurm(
    args: &BatchArgs,
    threads: usize,
    budget: u64,
    memory_given: bool,
) -> Result<(usize, u64), Error> {
    let sbatch = slurm::sbatch_request(&args.slurm_args);
    let ask = slurm::Ask {
        threads,
        threads_given: args.threads.is_some(),
        memory_limit_bytes: budget,
        memory_given,
    };
    let fitted = slurm::fit(ask, &sbatch, &slurm::offer(&sbatch)).map_err(Error::new)?;
    if let Some(note) = &fitted.note {
        println!("{note}");
    }
    Ok((fitted.threads, fitted.memory_limit_bytes))
}

fn print_dry_run(plan: &Plan, args: &BatchArgs, planned_s: f64) -> Result<(), Error> {
    let stdout = std::io::stdout();
    let mut w = std::io::BufWriter::new(stdout.lock());
    let fail = |e: std::io::Error| Error::new(format!("the plan cannot be printed: {e}"));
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
    let peak = wedgelight_core::pipeline::report::peak_memory_note();
    writeln!(
        w,
        "Dry run: {} units ({files} input files, {:.1} GB) in {}: {todo} would be processed, {} skipped as up to date; nothing was written (planned in {planned_s:.1} s{peak}).",
        plan.units.len(),
        bytes as f64 / 1e9,
        plan.results.display(),
        plan.units.len() - todo
    )
    .map_err(fail)?;
    if plan.publish {
        // Of the results there now; units processed by the run join theirs.
        for t in publish::tablets(plan)? {
            writeln!(
                w,
                "publish {} ({} side{}: {})",
                t.site.display(),
                t.sides.len(),
                if t.sides.len() == 1 { "" } else { "s" },
                t.sides
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
            .map_err(fail)?;
        }
    }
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

fn locally(plan: &Plan, jobs: usize, bar: &Bar) -> Result<(), Error> {
    let todo = plan.todo();
    let mut writer = state::Writer::open(plan, "local")?;
    bar.update("batch", 0, todo.len());
    let progress = Progress {
        bar,
        plan,
        total: todo.len(),
        ended: 0.into(),
    };
    run::run_units(plan, &todo, jobs, &mut writer, &progress)?;
    bar.finish();
    finish(plan, Some(status::LOCAL_NOT_RUN), None)
}

/// Refreshes the web editions when asked, then prints the summary as
/// `--status` does; an error when any unit failed (or did not run) or a
/// tablet could not be published.
fn finish(plan: &Plan, not_run: Option<&str>, job: Option<&slurm::Job>) -> Result<(), Error> {
    let published = if plan.publish {
        publish::refresh(plan, &mut |line| println!("{line}"))
    } else {
        Ok(())
    };
    status::report(plan, not_run, job)?;
    published
}

fn on_slurm(plan: &Plan, args: &BatchArgs, bar: &Bar) -> Result<(), Error> {
    if plan.todo().is_empty() {
        println!("Nothing to submit: every unit is up to date.");
        return finish(plan, Some(status::LOCAL_NOT_RUN), None);
    }
    let exe = std::env::current_exe()
        .map_err(|e| Error::new(format!("this program's own path cannot be found: {e}")))?;
    let text = slurm::script(plan, &exe, args.slurm_parallel as usize, &args.slurm_args);
    let mut job = slurm::submit(plan, &text, &args.slurm_args)?;
    let results_arg = slurm::shell_quote(&plan.results.display().to_string());
    println!(
        "Submitted job array {} ({} tasks, at most {} at once) from {}; follow it with `wedgelight batch --status {results_arg}`.",
        job.job_id,
        job.tasks,
        args.slurm_parallel,
        plan.results.join(slurm::SCRIPT_NAME).display(),
    );
    if plan.publish && !args.wait {
        let id = publish::submit_after(plan, &exe, &job, &args.slurm_args)?;
        job.publish_job_id = Some(id.clone());
        job.write(&plan.results)?;
        println!("The web editions are refreshed by job {id} when the array has ended.");
    }
    if !args.wait {
        return Ok(());
    }
    let total = plan.todo().len();
    let request = slurm::request_text(plan, &args.slurm_args);
    let waited = slurm::wait(
        &job,
        &plan.results,
        &request,
        &mut || {
            let s = Summary::of(plan);
            bar.update("batch", total - s.pending.len().min(total), total);
        },
        &mut |line| bar.println(line),
    );
    bar.finish();
    waited?;
    finish(plan, Some(&slurm::not_run_note(&job)), Some(&job))
}

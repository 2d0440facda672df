//! `wedgelight batch ROOT... --out RESULTS`: reprocesses an archive, locally
//! or as a Slurm job array. Parses the flags; the work is [`wedgelight_batch`].

use std::path::PathBuf;

use super::process::ProcessFlags;
use crate::CliError;

#[derive(Debug, Clone, clap::Args)]
pub struct BatchArgs {
    /// Folders searched for capture folders (manifest.json) and .lp light files.
    #[arg(value_name = "ROOT", required_unless_present_any = ["plan", "status"])]
    pub roots: Vec<PathBuf>,
    /// The results folder: a unit's result goes to RESULTS/<its path under ROOT>/,
    /// and the plan to RESULTS/batch.json.
    #[arg(long, value_name = "RESULTS", required_unless_present_any = ["plan", "status"])]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub process: ProcessFlags,
    /// Units processed at once here, each with its share of the cores and of --memory-limit.
    #[arg(long, default_value_t = 1, conflicts_with = "slurm", value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub jobs: u32,
    /// Cores per unit (default: the cores divided by --jobs; 4 per task on Slurm).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub threads: Option<u32>,
    /// Submit the units as a Slurm job array (sbatch) instead of running them here.
    #[arg(long)]
    pub slurm: bool,
    /// An option passed to sbatch, such as --slurm-arg=--partition=short (repeatable).
    #[arg(
        long = "slurm-arg",
        value_name = "ARG",
        allow_hyphen_values = true,
        requires = "slurm"
    )]
    pub slurm_args: Vec<String>,
    /// Array tasks running at once at most (the %P of --array).
    #[arg(long = "slurm-parallel", default_value_t = 50, requires = "slurm", value_parser = clap::value_parser!(u32).range(1..))]
    pub slurm_parallel: u32,
    /// Units per array task (default: as few as keep the array within 1000 tasks).
    #[arg(long = "units-per-task", requires = "slurm", value_parser = clap::value_parser!(u32).range(1..))]
    pub units_per_task: Option<u32>,
    /// With --slurm: wait for the array to end, then print the summary.
    #[arg(long, requires = "slurm")]
    pub wait: bool,
    /// Process every unit, even those up to date (after a fix that kept the version number).
    #[arg(long)]
    pub redo: bool,
    /// Print the plan and what would be skipped; write and run nothing.
    #[arg(long = "dry-run")]
    pub dry_run: bool,
    /// Also refresh the web edition (`wedgelight publish`) of each tablet whose units are done.
    #[arg(long)]
    pub publish: bool,
    /// Run one array task of a plan: what the sbatch script runs.
    #[arg(long, value_name = "PLAN", conflicts_with_all = ["roots", "out", "status"])]
    pub plan: Option<PathBuf>,
    /// With --plan: the array task's number.
    #[arg(long, requires = "plan")]
    pub task: Option<usize>,
    /// With --plan: the run the task was submitted for; a plan of a later
    /// batch is refused rather than sliced differently.
    #[arg(long = "run-id", requires = "plan")]
    pub run_id: Option<String>,
    /// Print where the batch in RESULTS stands.
    #[arg(long, value_name = "RESULTS", conflicts_with_all = ["roots", "out"])]
    pub status: Option<PathBuf>,
}

impl BatchArgs {
    /// The batch these flags ask for, its progress on the terminal's bar.
    pub fn request(&self) -> Result<wedgelight_batch::BatchArgs, CliError> {
        Ok(wedgelight_batch::BatchArgs {
            roots: self.roots.clone(),
            out: self.out.clone(),
            process: self.process.to_process()?,
            jobs: self.jobs,
            threads: self.threads,
            slurm: self.slurm,
            slurm_args: self.slurm_args.clone(),
            slurm_parallel: self.slurm_parallel,
            units_per_task: self.units_per_task,
            wait: self.wait,
            redo: self.redo,
            dry_run: self.dry_run,
            publish: self.publish,
            plan: self.plan.clone(),
            task: self.task,
            run_id: self.run_id.clone(),
            status: self.status.clone(),
            progress: Some(std::sync::Arc::new(crate::term::Bar::new(
                self.process.quiet,
            ))),
        })
    }
}

/// Runs `wedgelight batch` as its flags ask.
pub fn run(args: &BatchArgs) -> Result<(), CliError> {
    Ok(wedgelight_batch::run(&args.request()?)?)
}

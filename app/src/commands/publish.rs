//! `wedgelight publish RESULT_DIR... --out SITE`: the tablet's web edition
//! (see `crate::publish`), with its annotations from the database.

use std::path::PathBuf;

use crate::cli::PluginArgs;
use crate::CliError;
use wedgelight_publish::edition::{self, EditionRequest};

#[derive(Debug, Clone, clap::Args)]
pub struct PublishArgs {
    /// Result folders of `wedgelight process`, one per side; NAME=FOLDER
    /// names the side (obverse=..., reverse=..., top=...), else the
    /// capture's side or the folder's name does.
    #[arg(required = true, value_name = "RESULT_DIR")]
    pub results: Vec<String>,
    /// The site's folder (made; refused when not empty, unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// The annotation database whose annotations of --tablet are published.
    #[arg(long, requires = "tablet")]
    pub db: Option<PathBuf>,
    /// The tablet in --db, by museum number or id.
    #[arg(long, requires = "db")]
    pub tablet: Option<String>,
    /// The page's title (default: the museum number).
    #[arg(long)]
    pub title: Option<String>,
    /// Replace what is in --out (the new site is built beside it first).
    #[arg(long)]
    pub force: bool,
    /// Leave out Relight's web format of the PTM and HSH fits (for
    /// OpenLIME); it needs the whole fit in memory.
    #[arg(long = "no-relight-web")]
    pub no_relight_web: bool,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

pub fn run(args: &PublishArgs) -> Result<PathBuf, CliError> {
    let req = EditionRequest {
        results: args.results.clone(),
        out: args.out.clone(),
        annotations_of: args.db.clone().zip(args.tablet.clone()),
        title: args.title.clone(),
        force: args.force,
        relight_web: !args.no_relight_web,
        plugins: args.plugins.dirs(),
    };
    let started = std::time::Instant::now();
    let published = edition::build(&req, &mut |what| eprintln!("{what}"))?;
    let names: Vec<&str> = published.sides.iter().map(|s| s.name.as_str()).collect();
    let peak = wedgelight_core::pipeline::report::peak_memory_note();
    println!(
        "Published {} ({}) to {}: {} tiles, {:.1} MB, {} annotations, in {:.1} s{peak}. Open it with `wedgelight serve {}`.",
        names.len(),
        names.join(", "),
        published.out.display(),
        published.tiles,
        published.bytes as f64 / 1e6,
        published.annotations,
        started.elapsed().as_secs_f64(),
        published.out.display()
    );
    Ok(published.out)
}

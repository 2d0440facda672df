//! `wedgelight publish RESULT_DIR... --out SITE`: the tablet's web edition
//! (see `crate::publish`), with its annotations from the database.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::cli::PluginArgs;
use crate::publish::{self, PublishOptions, SideInput};
use crate::CliError;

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

/// `NAME=FOLDER` or `FOLDER` (named by its capture's side, else its own name).
fn side_input(arg: &str) -> SideInput {
    if let Some((name, dir)) = arg.split_once('=') {
        if !name.is_empty() && !name.contains(['/', '\\']) && !dir.is_empty() {
            return SideInput {
                name: name.to_owned(),
                results: PathBuf::from(dir),
            };
        }
    }
    let results = PathBuf::from(arg);
    let from_capture = std::fs::read_to_string(results.join("report.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .and_then(|r| {
            publish::capture_metadata(&r)
                .get("side")
                .and_then(Value::as_str)
                .filter(|s| !s.trim().is_empty())
                .map(str::to_owned)
        });
    let name = from_capture.unwrap_or_else(|| {
        std::fs::canonicalize(&results)
            .unwrap_or_else(|_| results.clone())
            .file_name()
            .map_or_else(|| "side".into(), |n| n.to_string_lossy().into_owned())
    });
    SideInput { name, results }
}

fn same_folder(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// The tablet's annotations as W3C items, each aimed at its published side:
/// matched by result folder, else by the folder of the image they target,
/// else by side name.
fn annotations(
    args: &PublishArgs,
    sides: &[SideInput],
) -> Result<(Vec<Value>, Option<String>), CliError> {
    let (Some(db), Some(tablet)) = (&args.db, &args.tablet) else {
        return Ok((Vec::new(), None));
    };
    let host = args.plugins.host();
    let (t, db_sides) = crate::commands::db::tablet_sides(&host, db, tablet)?;
    let mut items = Vec::new();
    let mut unplaced = 0usize;
    for (side, records) in &db_sides {
        let by_folder = side
            .get("results")
            .and_then(Value::as_str)
            .and_then(|r| sides.iter().find(|s| same_folder(&s.results, Path::new(r))));
        let by_name = || {
            side.get("side").and_then(Value::as_str).and_then(|n| {
                sides
                    .iter()
                    .find(|s| publish::slug(&s.name) == publish::slug(n))
            })
        };
        let by_source = || {
            side.get("source").and_then(Value::as_str).and_then(|src| {
                let p = Path::new(src.strip_prefix("file://").unwrap_or(src));
                let dir = if p.is_file() { p.parent()? } else { p };
                sides.iter().find(|s| same_folder(&s.results, dir))
            })
        };
        match by_folder.or_else(by_source).or_else(by_name) {
            Some(s) => {
                let source = format!("{}/albedo.dzi", publish::slug(&s.name));
                // The region as the database holds it, beside the selector as
                // imported: the viewer draws that, whatever the SVG's spelling.
                items.extend(records.iter().map(|a| {
                    let mut item = wedgelight_core::w3c::to_w3c(a, &source);
                    if let (Some(region), Some(obj)) = (a.get("region"), item.as_object_mut()) {
                        let ours = obj
                            .entry("wedgelight")
                            .or_insert_with(|| Value::Object(serde_json::Map::new()));
                        if let Some(ours) = ours.as_object_mut() {
                            ours.insert("region".into(), region.clone());
                        }
                    }
                    item
                }));
            }
            None => unplaced += records.len(),
        }
    }
    if unplaced > 0 {
        eprintln!(
            "warning: {unplaced} annotations of tablet {tablet} are on sides not published here; they were left out"
        );
    }
    let museum = t
        .get("museum_number")
        .and_then(Value::as_str)
        .map(str::to_owned);
    Ok((items, museum))
}

pub fn run(args: &PublishArgs) -> Result<PathBuf, CliError> {
    let sides: Vec<SideInput> = args.results.iter().map(|a| side_input(a)).collect();
    let (items, museum_number) = annotations(args, &sides)?;
    let opts = PublishOptions {
        sides,
        out: args.out.clone(),
        title: args.title.clone(),
        museum_number,
        annotations: items,
        force: args.force,
        relight_web: !args.no_relight_web,
    };
    let started = std::time::Instant::now();
    let published = publish::publish(&opts, &mut |what| eprintln!("{what}"))?;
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

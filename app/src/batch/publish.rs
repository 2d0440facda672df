//! `batch --publish`: the web edition of each tablet whose units are done,
//! refreshed with `wedgelight publish` after the units have run.
//!
//! A tablet is the result folders that share a parent folder and a museum
//! number (from their captures' manifests); a result without a museum
//! number is a tablet of its own. The sites sit side by side, one folder
//! of the collection's web editions: `RESULTS/web-editions/NAME/`, NAME the
//! museum number's slug, else the result path's (`-2`, `-3` after a name
//! that is taken).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

use super::plan::Plan;
use super::slurm::Job;
use super::state::{read_records, Outcome};
use crate::commands::publish::PublishArgs;
use crate::CliError;

/// The folder of the web editions, in the results folder.
pub const WEB_DIR: &str = "web-editions";

/// One tablet: its sides' result folders (relative), and whether one of
/// them was processed in this run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tablet {
    pub sides: Vec<PathBuf>,
    pub site: PathBuf,
    pub changed: bool,
}

/// The tablets of the plan's finished results.
#[must_use]
pub fn tablets(plan: &Plan) -> Vec<Tablet> {
    let records = read_records(plan);
    // (parent, museum number or the side's own path) -> sides
    let mut groups: BTreeMap<(PathBuf, String), (Vec<PathBuf>, bool)> = BTreeMap::new();
    for (unit, record) in plan.units.iter().zip(records) {
        let dir = plan.results.join(&unit.result);
        let Some(report) = std::fs::read(dir.join("report.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
        else {
            continue;
        };
        let museum = crate::publish::capture_metadata(&report)
            .get("museum-number")
            .and_then(Value::as_str)
            .map(str::trim)
            .filter(|m| !m.is_empty())
            .map(str::to_owned);
        let parent = unit.result.parent().unwrap_or(Path::new("")).to_path_buf();
        let key = museum.unwrap_or_else(|| format!("\u{0}{}", unit.result.display()));
        let entry = groups.entry((parent, key)).or_default();
        entry.0.push(unit.result.clone());
        entry.1 |= record.is_some_and(|r| r.outcome == Outcome::Done);
    }
    let mut taken = std::collections::BTreeSet::new();
    groups
        .into_iter()
        .map(|((_, key), (sides, changed))| {
            let name = crate::publish::slug(key.trim_start_matches('\u{0}'));
            let mut site = name.clone();
            let mut n = 1;
            while !taken.insert(site.clone()) {
                n += 1;
                site = format!("{name}-{n}");
            }
            Tablet {
                sides,
                site: Path::new(WEB_DIR).join(site),
                changed,
            }
        })
        .collect()
}

/// Publishes every tablet with a side processed in this run or no site yet.
/// A tablet that cannot be published is named, and the rest go on.
pub fn refresh(plan: &Plan, say: &mut dyn FnMut(String)) -> Result<(), CliError> {
    let mut failed = Vec::new();
    let mut published = 0;
    for tablet in tablets(plan) {
        let site = plan.results.join(&tablet.site);
        if !tablet.changed && site.join("index.html").is_file() {
            continue;
        }
        let args = PublishArgs {
            results: tablet
                .sides
                .iter()
                .map(|s| plan.results.join(s).display().to_string())
                .collect(),
            out: site.clone(),
            db: None,
            tablet: None,
            title: None,
            force: true,
            no_relight_web: false,
            plugins: plan.process.plugins.clone(),
        };
        match crate::commands::publish::run(&args) {
            Ok(_) => published += 1,
            Err(e) => {
                say(format!("failed to publish {}: {e}", site.display()));
                failed.push(site);
            }
        }
    }
    say(format!("Refreshed {published} web editions."));
    if failed.is_empty() {
        Ok(())
    } else {
        Err(CliError::new(format!(
            "{} web editions could not be published; the lines above say why",
            failed.len()
        )))
    }
}

/// With `--slurm --publish` and no `--wait`: a job that refreshes the web
/// editions once the array has ended, whatever its tasks' outcomes.
pub fn submit_after(
    plan: &Plan,
    exe: &Path,
    array: &Job,
    sbatch_args: &[String],
) -> Result<String, CliError> {
    let log = plan
        .results
        .join(super::slurm::LOG_DIR)
        .join("publish-%j.out");
    let out = Command::new("sbatch")
        .arg("--parsable")
        .arg(format!("--dependency=afterany:{}", array.job_id))
        .arg("--job-name=wedgelight-publish")
        .arg(format!("--output={}", log.display()))
        .args(sbatch_args)
        .arg("--wrap")
        .arg(format!(
            "'{}' batch --plan '{}' --publish",
            exe.display(),
            Plan::path(&plan.results).display()
        ))
        .output()
        .map_err(|e| CliError::new(format!("sbatch cannot be run: {e}")))?;
    let text = String::from_utf8_lossy(&out.stdout);
    match text.trim().split(';').next() {
        Some(id) if out.status.success() && !id.is_empty() => Ok(id.to_owned()),
        _ => Err(CliError::new(format!(
            "sbatch refused the publishing job: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ))),
    }
}

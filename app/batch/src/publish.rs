//! `batch --publish`: the web edition of each tablet whose units are done,
//! refreshed with `wedgelight publish` after the units have run.
//!
//! A tablet is the result folders that share a parent folder and a museum
//! number (from their captures' manifests); a result without a museum
//! number is a tablet of its own. The sites sit side by side, one folder
//! of the collection's web editions: `RESULTS/web-editions/NAME/`.
//!
//! A site's name, once given, never moves, since people link to it:
//! `web-editions/sites.json` records each tablet's. A new tablet gets the
//! slug of its museum number (else of its result path), or, when another
//! tablet has that name, the slug and the start of its key's SHA-256.
//! Names of tablets that are gone stay taken, so that a link never shows
//! another tablet. Each refresh records its outcome for `--status` in
//! `batch-state/RUN/publish.json`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::plan::Plan;
use super::slurm::{shell_quote, task_memory_mib, Job};
use super::state::{read_records, run_dir, Outcome};
use wedgelight_core::Error;
use wedgelight_publish::edition::{self, EditionRequest};

/// The folder of the web editions, in the results folder.
pub const WEB_DIR: &str = "web-editions";
/// The registry of site names, in [`WEB_DIR`].
pub const SITES_NAME: &str = "sites.json";
pub const SITES_FORMAT: &str = "wedgelight-web-editions";
pub const SITES_VERSION: u32 = 1;
/// A refresh's outcome, in the run's record folder.
pub const OUTCOME_NAME: &str = "publish.json";

/// One tablet: its sides' result folders (relative), and whether it is to
/// be published (a side processed in this run, or a name just given).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tablet {
    pub sides: Vec<PathBuf>,
    pub site: PathBuf,
    pub changed: bool,
}

/// `web-editions/sites.json`: tablet key → site name.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Sites {
    format: String,
    version: u32,
    sites: BTreeMap<String, String>,
}

impl Sites {
    fn path(results: &Path) -> PathBuf {
        results.join(WEB_DIR).join(SITES_NAME)
    }

    /// The registry, empty when there is none yet. A damaged one is an
    /// error: guessing would give sites new names.
    fn read(results: &Path) -> Result<Self, Error> {
        let path = Self::path(results);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(Self {
                    format: SITES_FORMAT.to_owned(),
                    version: SITES_VERSION,
                    sites: BTreeMap::new(),
                })
            }
            Err(e) => {
                return Err(Error::new(format!(
                    "{} cannot be read: {e}",
                    path.display()
                )))
            }
        };
        let damaged = |why: String| {
            Error::new(format!(
                "{} is damaged ({why}); restore it from a backup, since without it the web editions would get new names",
                path.display()
            ))
        };
        let sites: Self = serde_json::from_slice(&bytes).map_err(|e| damaged(e.to_string()))?;
        if sites.format != SITES_FORMAT || sites.version != SITES_VERSION {
            return Err(damaged(format!(
                "it is not {SITES_FORMAT} version {SITES_VERSION}"
            )));
        }
        let mut seen = BTreeSet::new();
        for name in sites.sites.values() {
            if !is_site_name(name) || !seen.insert(name) {
                return Err(damaged(format!(
                    "the site name {name:?} is not a plain folder name or is given twice"
                )));
            }
        }
        Ok(sites)
    }

    fn write(&self, results: &Path) -> Result<(), Error> {
        let path = Self::path(results);
        let fail = |e: &dyn std::fmt::Display| {
            Error::new(format!("{} cannot be written: {e}", path.display()))
        };
        let mut json = serde_json::to_vec_pretty(self).map_err(|e| fail(&e))?;
        json.push(b'\n');
        std::fs::create_dir_all(results.join(WEB_DIR)).map_err(|e| fail(&e))?;
        wedgelight_processing::capture::write_atomic(&path, &json).map_err(|e| fail(&e))
    }
}

/// A folder name directly in [`WEB_DIR`], and not the registry's own.
fn is_site_name(name: &str) -> bool {
    !name.is_empty() && !name.starts_with('.') && !name.contains(['/', '\\']) && name != SITES_NAME
}

/// The name for a tablet the registry does not know: `wanted`, else
/// `wanted-HASH` with ever more of its key's SHA-256 while that is taken.
fn new_name(key: &str, wanted: &str, taken: &BTreeSet<String>) -> String {
    if !taken.contains(wanted) {
        return wanted.to_owned();
    }
    let hash = wedgelight_processing::capture::sha256_hex(key.as_bytes());
    for len in [6, 12, 18, 24, 32, 64] {
        let name = format!("{wanted}-{}", &hash[..len.min(hash.len())]);
        if !taken.contains(&name) {
            return name;
        }
    }
    // Only a registry edited by hand gets here.
    (2..)
        .map(|n| format!("{wanted}-{hash}-{n}"))
        .find(|name| !taken.contains(name))
        .unwrap_or_default()
}

/// The site name of `key`: the registry's, else a new one, which is
/// recorded (`true`).
fn site_name(
    sites: &mut BTreeMap<String, String>,
    taken: &mut BTreeSet<String>,
    key: &str,
    wanted: &str,
) -> (String, bool) {
    if let Some(name) = sites.get(key) {
        return (name.clone(), false);
    }
    let name = new_name(key, wanted, taken);
    taken.insert(name.clone());
    sites.insert(key.to_owned(), name.clone());
    (name, true)
}

/// One tablet as found in the results: key, the name it would like, its
/// sides, and whether one was processed in this run.
struct Found {
    wanted: String,
    sides: Vec<PathBuf>,
    done: bool,
}

/// The plan's finished results grouped into tablets, by tablet key: the
/// parent folder and `\u{1f}` and the museum number, or the result path
/// for a result without one.
fn found_tablets(plan: &Plan) -> BTreeMap<String, Found> {
    let records = read_records(plan);
    let mut found: BTreeMap<String, Found> = BTreeMap::new();
    for (unit, record) in plan.units.iter().zip(records) {
        let dir = plan.results.join(&unit.result);
        let Some(report) = std::fs::read(dir.join("report.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
        else {
            continue;
        };
        let museum = wedgelight_publish::capture_metadata(&report)
            .get("museum-number")
            .and_then(Value::as_str)
            .map(str::trim)
            .filter(|m| !m.is_empty())
            .map(str::to_owned);
        let parent = unit.result.parent().unwrap_or(Path::new(""));
        let (key, wanted) = match museum {
            Some(m) => (format!("{}\u{1f}{m}", parent.display()), m),
            None => {
                let path = unit.result.display().to_string();
                (path.clone(), path)
            }
        };
        let entry = found.entry(key).or_insert_with(|| Found {
            wanted: wedgelight_publish::slug(&wanted),
            sides: Vec::new(),
            done: false,
        });
        entry.sides.push(unit.result.clone());
        entry.done |= record.is_some_and(|r| r.outcome == Outcome::Done);
    }
    found
}

/// The tablets with their site names, and the registry with the names
/// given now (`true` when it changed). Writes nothing.
fn named_tablets(plan: &Plan) -> Result<(Vec<Tablet>, Sites, bool), Error> {
    let mut sites = Sites::read(&plan.results)?;
    let mut taken: BTreeSet<String> = sites.sites.values().cloned().collect();
    let mut changed = false;
    let mut tablets = Vec::new();
    for (key, found) in found_tablets(plan) {
        let (name, new) = site_name(&mut sites.sites, &mut taken, &key, &found.wanted);
        changed |= new;
        tablets.push(Tablet {
            sides: found.sides,
            site: Path::new(WEB_DIR).join(name),
            // Whatever sits in a folder just named is not this tablet's site.
            changed: found.done || new,
        });
    }
    Ok((tablets, sites, changed))
}

/// The tablets of the plan's finished results, with their site names
/// (those not given yet as they would be); writes nothing, so a dry run
/// may call it. An error when `web-editions/sites.json` is damaged.
pub fn tablets(plan: &Plan) -> Result<Vec<Tablet>, Error> {
    named_tablets(plan).map(|(tablets, _, _)| tablets)
}

/// A refresh's outcome, as `--status` shows it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PublishOutcome {
    /// Sites published in that refresh.
    pub published: usize,
    pub failed: Vec<FailedSite>,
    /// When it ended (RFC 3339).
    pub ended: String,
}

/// A site that could not be published, and why (one sentence).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FailedSite {
    /// Relative to the results folder, e.g. `web-editions/bm-1`.
    pub site: String,
    pub reason: String,
}

impl PublishOutcome {
    /// E.g. `Web editions: 3 refreshed, 1 failed:` and a line per failure.
    #[must_use]
    pub fn text(&self) -> String {
        if self.failed.is_empty() {
            return format!("Web editions: {} refreshed, none failed.\n", self.published);
        }
        let mut out = format!(
            "Web editions: {} refreshed, {} failed:\n",
            self.published,
            self.failed.len()
        );
        for f in &self.failed {
            out.push_str(&format!("  {}: {}\n", f.site, f.reason));
        }
        out
    }
}

/// The outcome of this run's last refresh, if one ended.
#[must_use]
pub fn last_outcome(plan: &Plan) -> Option<PublishOutcome> {
    let path = run_dir(&plan.results, &plan.run_id).join(OUTCOME_NAME);
    serde_json::from_slice(&std::fs::read(path).ok()?).ok()
}

fn record_outcome(plan: &Plan, outcome: &PublishOutcome) -> Result<(), Error> {
    let dir = run_dir(&plan.results, &plan.run_id);
    let path = dir.join(OUTCOME_NAME);
    let fail = |e: &dyn std::fmt::Display| {
        Error::new(format!("{} cannot be written: {e}", path.display()))
    };
    let json = serde_json::to_vec_pretty(outcome).map_err(|e| fail(&e))?;
    std::fs::create_dir_all(&dir).map_err(|e| fail(&e))?;
    wedgelight_processing::capture::write_atomic(&path, &json).map_err(|e| fail(&e))
}

/// Publishes every tablet with a side processed in this run or no site
/// yet, and records the outcome for `--status`. A tablet that cannot be
/// published is named, and the rest go on.
pub fn refresh(plan: &Plan, say: &mut dyn FnMut(String)) -> Result<(), Error> {
    let (outcome, stopped) = match publish_all(plan, say) {
        Ok(outcome) => (outcome, None),
        // Nothing was published: the registry cannot be read or written.
        Err(e) => {
            let failed = vec![FailedSite {
                site: format!("{WEB_DIR}/{SITES_NAME}"),
                reason: e.to_string(),
            }];
            let outcome = PublishOutcome {
                published: 0,
                failed,
                ended: wedgelight_processing::time::now_rfc3339(),
            };
            (outcome, Some(e))
        }
    };
    let recorded = record_outcome(plan, &outcome);
    if let Some(e) = stopped {
        if let Err(r) = recorded {
            say(r.to_string());
        }
        return Err(e);
    }
    recorded?;
    if outcome.failed.is_empty() {
        Ok(())
    } else {
        Err(Error::new(format!(
            "{} web editions could not be published; the lines above say why",
            outcome.failed.len()
        )))
    }
}

fn publish_all(plan: &Plan, say: &mut dyn FnMut(String)) -> Result<PublishOutcome, Error> {
    let (tablets, sites, changed) = named_tablets(plan)?;
    // Before publishing: a name given is kept even if its site fails.
    if changed {
        sites.write(&plan.results)?;
    }
    let mut failed = Vec::new();
    let mut published = 0;
    for tablet in tablets {
        let site = plan.results.join(&tablet.site);
        if !tablet.changed && site.join("index.html").is_file() {
            continue;
        }
        let req = EditionRequest {
            results: tablet
                .sides
                .iter()
                .map(|s| plan.results.join(s).display().to_string())
                .collect(),
            out: site.clone(),
            annotations_of: None,
            title: None,
            force: true,
            relight_web: true,
            plugins: plan.process.plugins.clone(),
        };
        match edition::build(&req, &mut |line| say(line)) {
            Ok(_) => published += 1,
            Err(e) => {
                say(format!("failed to publish {}: {e}", site.display()));
                failed.push(FailedSite {
                    site: tablet.site.display().to_string(),
                    reason: e.to_string(),
                });
            }
        }
    }
    say(format!("Refreshed {published} web editions."));
    Ok(PublishOutcome {
        published,
        failed,
        ended: wedgelight_processing::time::now_rfc3339(),
    })
}

/// With `--slurm --publish` and no `--wait`: a job that refreshes the web
/// editions once the array has ended, whatever its tasks' outcomes.
pub fn submit_after(
    plan: &Plan,
    exe: &Path,
    array: &Job,
    sbatch_args: &[String],
) -> Result<String, Error> {
    let args = publish_job_args(plan, exe, array, sbatch_args);
    super::slurm::sbatch(&args, &plan.results, "the publishing job").map(|(id, _)| id)
}

/// sbatch's arguments for the publishing job. Its cores and memory are an
/// array task's (Deep Zoom tiling of a large tablet needs them); the
/// user's args come after them, so that theirs win as they do for the
/// array, and the dependency on the array comes last, so that it is kept.
fn publish_job_args(plan: &Plan, exe: &Path, array: &Job, sbatch_args: &[String]) -> Vec<String> {
    // Slurm reads `%` in a log path as a pattern.
    let logs = plan.results.join(super::slurm::LOG_DIR);
    let log = format!(
        "{}/publish-%j.out",
        logs.display().to_string().replace('%', "%%")
    );
    let (rest, theirs) = take_dependency(sbatch_args);
    let mut dependency = format!("--dependency=afterany:{}", array.job_id);
    // `?` (any of) cannot be joined to ours with `,` (all of); the array
    // itself waits for it, and so, through it, does this job.
    for d in theirs.iter().filter(|d| !d.is_empty() && !d.contains('?')) {
        dependency.push(',');
        dependency.push_str(d);
    }
    let wrap = format!(
        "exec {} batch --plan {} --run-id {} --publish",
        shell_quote(&exe.display().to_string()),
        shell_quote(&Plan::path(&plan.results).display().to_string()),
        shell_quote(&plan.run_id)
    );
    let mut args = vec![
        "--parsable".to_owned(),
        "--job-name=wedgelight-publish".to_owned(),
        format!("--output={log}"),
        format!("--mem={}M", task_memory_mib(plan.memory_limit_bytes)),
        format!("--cpus-per-task={}", plan.threads.max(1)),
    ];
    args.extend(rest);
    args.extend([dependency, "--wrap".to_owned(), wrap]);
    args
}

/// The user's own dependencies taken out of the sbatch args: the other
/// args, and the dependency values. sbatch keeps only the last
/// `--dependency`, and would drop ours. Takes `--dependency=D`,
/// `--dependency D`, `-d D`, `-dD` and the prefixes sbatch accepts (`--dep=D`).
fn take_dependency(args: &[String]) -> (Vec<String>, Vec<String>) {
    let is_long = |name: &str| name.len() >= 3 && "dependency".starts_with(name);
    let mut rest = Vec::new();
    let mut deps = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if let Some(long) = a.strip_prefix("--") {
            match long.split_once('=') {
                Some((name, d)) if is_long(name) => deps.push(d.to_owned()),
                None if is_long(long) => deps.extend(it.next().cloned()),
                _ => rest.push(a.clone()),
            }
        } else if a == "-d" {
            deps.extend(it.next().cloned());
        } else if let Some(d) = a.strip_prefix("-d") {
            deps.push(d.to_owned());
        } else {
            rest.push(a.clone());
        }
    }
    (rest, deps)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(results: &Path) -> Plan {
        Plan {
            format: crate::plan::FORMAT.into(),
            version: crate::plan::VERSION,
            run_id: "run 1".into(),
            created: String::new(),
            wedgelight_version: crate::plan::WEDGELIGHT_VERSION.into(),
            roots: vec![],
            results: results.to_path_buf(),
            process: wedgelight_core::pipeline::ProcessOptions::default(),
            options_digest: String::new(),
            memory_limit_bytes: 1 << 30,
            threads: 3,
            tasks: 1,
            publish: true,
            slurm: true,
            redo: false,
            units: vec![],
            ignored: vec![],
        }
    }

    /// The names `keys` (key, wanted) get, in key order as a refresh
    /// takes them, against `sites`.
    fn assign(sites: &mut BTreeMap<String, String>, keys: &[(&str, &str)]) -> Vec<String> {
        let mut taken: BTreeSet<String> = sites.values().cloned().collect();
        let mut keys = keys.to_vec();
        keys.sort_unstable();
        keys.iter()
            .map(|(key, wanted)| site_name(sites, &mut taken, key, wanted).0)
            .collect()
    }

    #[test]
    fn a_name_once_given_stays_when_a_clashing_tablet_comes_first() {
        let mut sites = BTreeMap::new();
        assert_eq!(assign(&mut sites, &[("b\u{1f}BM 2", "bm-2")]), ["bm-2"]);
        // "a" sorts before "b": it would have taken bm-2 under the old rule.
        let names = assign(
            &mut sites,
            &[("a\u{1f}BM 2", "bm-2"), ("b\u{1f}BM 2", "bm-2")],
        );
        let hash = wedgelight_processing::capture::sha256_hex("a\u{1f}BM 2".as_bytes());
        assert_eq!(names, [format!("bm-2-{}", &hash[..6]), "bm-2".to_owned()]);
        // The same again: nothing moves.
        let again = assign(
            &mut sites,
            &[("a\u{1f}BM 2", "bm-2"), ("b\u{1f}BM 2", "bm-2")],
        );
        assert_eq!(again, names);
    }

    #[test]
    fn a_removed_tablet_shifts_no_name_and_its_name_stays_taken() {
        let mut sites = BTreeMap::new();
        let all = [("a\u{1f}BM 2", "bm-2"), ("b\u{1f}BM 2", "bm-2"), ("c", "c")];
        let names = assign(&mut sites, &all);
        assert_eq!(names[0], "bm-2");
        assert_eq!(assign(&mut sites, &all[1..]), names[1..]);
        // A new tablet never gets the removed one's name.
        let later = assign(&mut sites, &[("d\u{1f}BM 2", "bm-2")]);
        assert!(!names.contains(&later[0]), "{later:?}");
        assert!(later[0].starts_with("bm-2-"));
    }

    #[test]
    fn tablets_keep_their_registered_names_and_only_new_ones_are_to_publish() {
        let dir = tempfile::tempdir().unwrap();
        let unit = |name: &str| {
            std::fs::create_dir_all(dir.path().join(name)).unwrap();
            std::fs::write(dir.path().join(name).join("report.json"), "{}").unwrap();
            crate::plan::PlanUnit {
                input: dir.path().join("in").join(name),
                kind: crate::discover::UnitKind::Lp,
                result: PathBuf::from(name),
                files: 1,
                bytes: 1,
                fingerprint: String::new(),
                todo: false,
                why: String::new(),
                problem: None,
            }
        };
        let mut plan = plan(dir.path());
        plan.units = vec![unit("a-x")];
        let (first, sites, changed) = named_tablets(&plan).unwrap();
        assert!(changed && first[0].changed);
        assert_eq!(first[0].site, Path::new("web-editions/a-x"));
        sites.write(dir.path()).unwrap();
        // "a x" has the same slug and sorts first; a dry run writes nothing.
        plan.units.insert(0, unit("a x"));
        let names = tablets(&plan).unwrap();
        let hash = wedgelight_processing::capture::sha256_hex(b"a x");
        assert_eq!(
            names[0].site,
            Path::new(WEB_DIR).join(format!("a-x-{}", &hash[..6]))
        );
        assert_eq!(names[1].site, Path::new("web-editions/a-x"));
        assert_eq!((names[0].changed, names[1].changed), (true, false));
        assert_eq!(Sites::read(dir.path()).unwrap(), sites);
    }

    #[test]
    fn the_registry_is_read_back_and_a_damaged_one_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let mut sites = Sites::read(dir.path()).unwrap();
        assert!(sites.sites.is_empty());
        sites.sites.insert("BM 1\u{1f}BM 1".into(), "bm-1".into());
        sites.write(dir.path()).unwrap();
        assert_eq!(Sites::read(dir.path()).unwrap(), sites);
        let path = Sites::path(dir.path());
        for bad in [
            "{\"format\":\"wedgelight-web-editions\",\"version\":1,\"sites\":",
            r#"{"format":"other","version":1,"sites":{}}"#,
            r#"{"format":"wedgelight-web-editions","version":1,"sites":{"a":"../x"}}"#,
            r#"{"format":"wedgelight-web-editions","version":1,"sites":{"a":"x","b":"x"}}"#,
        ] {
            std::fs::write(&path, bad).unwrap();
            let e = Sites::read(dir.path()).unwrap_err().to_string();
            assert!(e.contains("sites.json is damaged"), "{e}");
        }
        // A refresh records that it could not go on.
        let plan = plan(dir.path());
        let mut said = Vec::new();
        assert!(refresh(&plan, &mut |l| said.push(l)).is_err());
        let outcome = last_outcome(&plan).unwrap();
        assert_eq!(outcome.failed[0].site, "web-editions/sites.json");
        assert!(outcome
            .text()
            .contains("0 refreshed, 1 failed:\n  web-editions/sites.json: "));
    }

    #[test]
    fn a_refresh_records_its_outcome() {
        let dir = tempfile::tempdir().unwrap();
        let plan = plan(dir.path());
        assert_eq!(last_outcome(&plan), None);
        refresh(&plan, &mut |_| {}).unwrap();
        let outcome = last_outcome(&plan).unwrap();
        assert_eq!((outcome.published, outcome.failed.len()), (0, 0));
        assert_eq!(outcome.text(), "Web editions: 0 refreshed, none failed.\n");
        let failed = PublishOutcome {
            published: 3,
            failed: vec![FailedSite {
                site: "web-editions/bm-1".into(),
                reason: "its two sides are both named obverse.".into(),
            }],
            ended: String::new(),
        };
        assert_eq!(
            failed.text(),
            "Web editions: 3 refreshed, 1 failed:\n  web-editions/bm-1: its two sides are both named obverse.\n"
        );
    }

    #[test]
    fn the_publishing_job_waits_for_the_array_and_the_users_dependency() {
        let plan = plan(Path::new("/data/it's 100%"));
        let array = Job {
            job_id: "17".into(),
            cluster: None,
            publish_job_id: None,
            run_id: plan.run_id.clone(),
            tasks: 1,
            submitted: String::new(),
            sbatch_args: vec![],
        };
        let user: Vec<String> = [
            "--time=10",
            "--dependency=afterok:5",
            "-p",
            "debug",
            "-d",
            "afterok:6",
            "--dep=singleton",
            "-dafterany:7?afterok:8",
        ]
        .map(str::to_owned)
        .to_vec();
        let args = publish_job_args(&plan, Path::new("/opt/wl bin/wedgelight"), &array, &user);
        let n = args.len();
        assert_eq!(
            args[..n - 3],
            [
                "--parsable",
                "--job-name=wedgelight-publish",
                "--output=/data/it's 100%%/batch-slurm/publish-%j.out",
                "--mem=1792M",
                "--cpus-per-task=3",
                "--time=10",
                "-p",
                "debug",
            ]
        );
        assert_eq!(
            args[n - 3],
            "--dependency=afterany:17,afterok:5,afterok:6,singleton"
        );
        assert_eq!(args[n - 2], "--wrap");
        assert_eq!(
            args[n - 1],
            r"exec '/opt/wl bin/wedgelight' batch --plan '/data/it'\''s 100%/batch.json' --run-id 'run 1' --publish"
        );
    }
}
